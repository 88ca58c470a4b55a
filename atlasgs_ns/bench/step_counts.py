"""Kernel launches and host synchronisations of a training step, per phase, counted on the CPU.

A GPU training step of this size is bound by the host: it queues a few thousand small kernels and waits
for the GPU whenever it needs a value back. Both are countable on the CPU, with compiled code running as it
would on the GPU:

- launches: torch.profiler (CPU) records every dispatched aten operator and, with the inductor switch
  `cpp.enable_kernel_profile` (set by `enable_compiled_kernel_events`), every C++ kernel that torch.compile
  generated. A launch is a generated kernel or a *leaf* aten operator that computes something (an operator
  whose aten children all launch nothing, minus views, allocations and metadata: NO_KERNEL). On CUDA each
  is about one kernel launch (a generated C++ kernel stands for one Triton kernel). Profiled on CUDA
  (`count_step(..., cuda=True)`), the CUDA runtime's launch and copy calls are counted instead.
- host synchronisations: operators whose value or output size the host reads back on CUDA (SYNC_OPS: `.item()`
  and `float(t)`, `nonzero` and boolean-mask indexing, `unique`, ...), and the Python-level reads that are
  no-ops on the CPU (`.tolist()`, `.cpu()`, `.numpy()` of a tensor: `watch_host_reads` marks them).
- phases: `phase(name)` brackets (torch.profiler.record_function ranges) set by the caller; an event
  belongs to its innermost phase. Backward events belong to the forward phase whose operator created
  their autograd node (matched by the profiler's sequence numbers), as "backward: <phase>".
"""

from __future__ import annotations

import contextlib
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Tuple

import torch
from torch.autograd.profiler_util import FunctionEvent

PHASE_PREFIX = "phase::"
HOST_READ_PREFIX = "host_read::"
BACKWARD_NODE = "autograd::engine::evaluate_function: "
COMPILED_KERNEL = re.compile(r"^(graph_\d+_)?cpp_fused_")
PYTHON_FRAME = re.compile(r"\.py\(\d+\): ")
CUDA_LAUNCH = re.compile(r"^(cudaLaunchKernel|cuLaunchKernel|cudaLaunchKernelExC|cudaMemcpyAsync|cudaMemsetAsync|"
                         r"cudaGraphLaunch|cuLaunchKernelEx)")
"""CUDA runtime calls that put work on the GPU (profiled with CUDA activity: counted instead of leaf operators)."""
MULTI_TENSOR = ("aten::_foreach_", "aten::_fused_")
CUDA_SYNC = frozenset({"cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize"})

SYNC_OPS = frozenset({
    "aten::_local_scalar_dense",  # .item(), float(t), int(t), bool(t), `if t:`
    "aten::nonzero",  # also what boolean-mask indexing (aten::index, index_put_) runs
    "aten::nonzero_static",
    "aten::nonzero_numpy",
    "aten::masked_select",
    "aten::unique",
    "aten::_unique",
    "aten::_unique2",
    "aten::unique_dim",
    "aten::unique_consecutive",
    "aten::bincount",  # CUDA reads the maximum back to size its output; the CPU kernel does it inside
    "aten::histc",
})
"""Operators whose output size or value the host must read back on CUDA. (aten::repeat_interleave without
output_size reads its total back through a nested aten::_local_scalar_dense, counted as such.)"""

NO_KERNEL = frozenset({
    "aten::empty", "aten::empty_like", "aten::empty_strided", "aten::view", "aten::_unsafe_view", "aten::reshape",
    "aten::_reshape_alias", "aten::as_strided", "aten::as_strided_", "aten::t", "aten::transpose",
    "aten::permute", "aten::expand", "aten::expand_as", "aten::squeeze", "aten::unsqueeze", "aten::slice",
    "aten::select", "aten::unbind", "aten::split", "aten::split_with_sizes", "aten::chunk", "aten::narrow",
    "aten::detach", "aten::detach_", "aten::alias", "aten::lift_fresh", "aten::resolve_conj",
    "aten::resolve_neg", "aten::resize_", "aten::set_", "aten::numpy_T", "aten::movedim", "aten::unflatten",
    "aten::flatten", "aten::view_as", "aten::_to_dense", "aten::contiguous", "aten::to", "aten::type_as",
    "aten::result_type", "aten::is_nonzero", "aten::item", "aten::size", "aten::stride", "aten::dim",
    "aten::is_floating_point", "aten::is_complex", "aten::_has_compatible_shallow_copy_type",
    "aten::requires_grad_", "aten::retain_grad", "aten::_version", "aten::output_nr", "aten::diagonal",
    "aten::indices", "aten::values", "aten::real", "aten::imag", "aten::conj", "aten::_conj", "aten::_neg_view",
    "aten::align_as", "aten::refine_names", "aten::rename", "aten::record_stream", "aten::set_data",
    "aten::_local_scalar_dense_placeholder", "aten::sym_size", "aten::sym_stride", "aten::sym_numel",
    "aten::_assert_tensor_metadata", "aten::_functional_assert_async", "aten::unfold", "aten::swapaxes",
    "aten::swapdims", "aten::mT", "aten::mH", "aten::adjoint", "aten::matrix_H", "aten::view_as_real",
    "aten::view_as_complex", "aten::broadcast_to", "aten::broadcast_tensors", "aten::atleast_1d",
    "aten::atleast_2d", "aten::atleast_3d", "aten::_shape_as_tensor", "aten::ravel", "aten::squeeze_",
    "aten::unsqueeze_", "aten::t_", "aten::transpose_", "aten::is_same_size", "aten::dequantize",
    "aten::_nested_tensor_size", "aten::tensor_split", "aten::hsplit", "aten::vsplit",
})
"""Operators that launch no kernel of their own (views, allocation, metadata); their children may."""

HOST_ONLY = "torch/optim/"
CPU_ONLY_CALLERS = frozenset({"aten::linalg_lu_solve"})
PYTHON_DATA_CALLS = frozenset({"tensor", "new_tensor", "as_tensor"})
REPO_MARKER = "atlasgs_ns/"
SELF = "atlasgs_ns/bench/step_counts.py"
TORCH_MARKERS = ("torch/", "contextlib.py", "functools.py")
OUTSIDE = "outside phases"


def enable_compiled_kernel_events() -> None:
    """Makes every C++ kernel that torch.compile generates from now on record a profiler event (inductor's
    `cpp.enable_kernel_profile`; part of inductor's cache key, so cached kernels without events are not reused)."""
    import torch._inductor.config as inductor_config

    inductor_config.cpp.enable_kernel_profile = True


@contextlib.contextmanager
def phase(name: str) -> Iterator[None]:
    """Brackets the code it runs as phase `name` (nests: an event counts for the innermost phase)."""
    with torch.profiler.record_function(PHASE_PREFIX + name):
        yield


def wrap_in_phase(owner, attr: str, name: str) -> Callable[[], None]:
    """Replaces owner.attr (a function or method) by a version bracketed as phase `name`; returns the undo."""
    original = getattr(owner, attr)

    def bracketed(*args, **kwargs):
        with phase(name):
            return original(*args, **kwargs)

    setattr(owner, attr, bracketed)
    return lambda: setattr(owner, attr, original)


HOST_READ_METHODS = ("tolist", "cpu", "numpy", "__array__")


@contextlib.contextmanager
def watch_host_reads() -> Iterator[None]:
    """Marks every `.tolist()`, `.cpu()`, `.numpy()` and `__array__` of a tensor with a profiler range named
    after it (on CUDA a device->host copy; on the CPU a no-op that leaves no aten event)."""
    originals = {name: getattr(torch.Tensor, name) for name in HOST_READ_METHODS}

    def marked(name: str, method: Callable) -> Callable:
        def read(self, *args, **kwargs):
            with torch.profiler.record_function(HOST_READ_PREFIX + name):
                return method(self, *args, **kwargs)

        return read

    try:
        for name, method in originals.items():
            setattr(torch.Tensor, name, marked(name, method))
        yield
    finally:
        for name, method in originals.items():
            setattr(torch.Tensor, name, method)


@dataclass
class PhaseCounts:
    launches: int = 0
    syncs: int = 0


@dataclass
class StepCounts:
    """Launches and syncs over `steps` profiled steps, per phase, with where each sync comes from."""

    steps: int
    phases: Dict[str, PhaseCounts] = field(default_factory=lambda: defaultdict(PhaseCounts))
    syncs: Counter = field(default_factory=Counter)
    """(operator, phase, origin) -> count over all steps; origin is 'file:line function' of the caller."""
    host_only: Counter = field(default_factory=Counter)
    """The same for reads only the CPU makes (not counted): torch's non-fused Adam reads its step counters,
    which live on the host (CUDA training uses the fused Adam); the CPU kernel of aten::linalg_lu_solve
    (inside linalg.inv_ex) checks its pivots, the CUDA kernel does not."""
    from_python_data: Counter = field(default_factory=Counter)
    """origin -> tensors made from Python data (torch.tensor, new_tensor: aten::lift_fresh). Made on the GPU,
    each is a blocking host->device copy; made on the CPU, none. Listed, not counted as syncs."""
    launch_origins: Counter = field(default_factory=Counter)
    """(phase, origin) -> launches over all steps (origin as for syncs; backward work has no Python caller)."""
    compiled_kernels: int = 0
    aten_events: int = 0

    def launches_per_step(self) -> float:
        return sum(p.launches for p in self.phases.values()) / self.steps

    def total_per_step(self) -> float:
        return sum(self.syncs.values()) / self.steps

    def by_operator(self) -> Dict[str, float]:
        totals: Counter = Counter()
        for (op, _, _), count in self.syncs.items():
            totals[op] += count
        return {op: count / self.steps for op, count in totals.most_common()}

    def per_step(self) -> List[Tuple[str, str, str, float]]:
        """(operator, phase, origin, count per step), most frequent first."""
        rows = [(op, ph, origin, n / self.steps) for (op, ph, origin), n in self.syncs.items()]
        return sorted(rows, key=lambda r: (-r[3], r[0], r[1], r[2]))

    def per_phase(self) -> Dict[str, Dict[str, float]]:
        return {name: {"launches": c.launches / self.steps, "syncs": c.syncs / self.steps}
                for name, c in sorted(self.phases.items(), key=lambda kv: -kv[1].launches)}

    def as_dict(self) -> Dict:
        return {
            "steps": self.steps,
            "launches_per_step": self.launches_per_step(),
            "syncs_per_step": self.total_per_step(),
            "compiled_kernels_per_step": self.compiled_kernels / self.steps,
            "aten_events_per_step": self.aten_events / self.steps,
            "phases": self.per_phase(),
            "syncs_by_operator": self.by_operator(),
            "syncs_by_origin": [{"op": op, "phase": ph, "origin": origin, "per_step": n}
                                for op, ph, origin, n in self.per_step()],
            "launches_by_origin": [{"phase": ph, "origin": origin, "per_step": n / self.steps}
                                   for (ph, origin), n in self.launch_origins.most_common(60)],
            "host_only_per_step": sum(self.host_only.values()) / self.steps,
            "from_python_data": {origin: n / self.steps for origin, n in self.from_python_data.most_common()},
        }


# ------------------------------------------------------------------------------------- event helpers
def _is_aten(event: FunctionEvent) -> bool:
    return event.name.startswith("aten::")


def _is_compiled_kernel(event: FunctionEvent) -> bool:
    return bool(COMPILED_KERNEL.match(event.name))


def _is_multi_tensor(event: FunctionEvent) -> bool:
    """torch's foreach / fused operators: one kernel over all their tensors on CUDA (a loop over them on the CPU)."""
    return event.name.startswith(MULTI_TENSOR)


def _computes(event: FunctionEvent) -> bool:
    return _is_compiled_kernel(event) or (_is_aten(event) and event.name not in NO_KERNEL)


def _python_frames(event: FunctionEvent) -> List[str]:
    """The Python frames enclosing an event, innermost first (with_stack=True records each Python call as an
    event of its own, named 'path(line of the def): function' or '<built-in ...>')."""
    frames, parent = [], event.cpu_parent
    while parent is not None:
        if PYTHON_FRAME.search(parent.name) or parent.name.startswith("<built-in"):
            frames.append(parent.name)
        parent = parent.cpu_parent
    return frames


def _builtin_name(frame: str) -> str:
    match = re.match(r"<built-in (?:method|function) (\w+)", frame)
    return match.group(1) if match else ""


def _short_path(frame: str) -> str:
    location, _, function = frame.partition(": ")
    path, _, line = location.rpartition("(")
    for marker in (REPO_MARKER, "site-packages/"):
        if marker in path:
            path = path[path.index(marker):].replace("site-packages/", "")
            break
    return f"{path}:{line.rstrip(')')} {function}".strip()


def origin_of(frames: List[str]) -> str:
    """'file:line-of-def function' of the innermost Python function of the repository enclosing the
    operator (else the innermost one outside torch), with the torch call it made there ('-> nonzero')."""
    python = [f for f in frames if not f.startswith("<") and SELF not in f]
    chosen = next((f for f in python if REPO_MARKER in f), None)
    if chosen is None:
        chosen = next((f for f in python if not any(m in f for m in TORCH_MARKERS)), None)
    if chosen is None:
        return "(no Python caller: autograd backward or C++)"
    inner = frames[: frames.index(chosen)]
    call = next((_builtin_name(f) for f in reversed(inner) if _builtin_name(f)), "")
    return _short_path(chosen) + (f" -> {call}" if call else "")


def _ancestor(event: FunctionEvent, accept: Callable[[FunctionEvent], bool]) -> Optional[FunctionEvent]:
    parent = event.cpu_parent
    while parent is not None and not accept(parent):
        parent = parent.cpu_parent
    return parent


def _label(event: FunctionEvent) -> str:
    """The operator, with the outermost aten operator that called it (which says why: aten::index for a
    boolean mask, aten::is_nonzero for `if tensor:`, aten::item for float(tensor) or .item())."""
    outer, parent = None, event.cpu_parent
    while parent is not None and _is_aten(parent):
        outer, parent = parent, parent.cpu_parent
    return event.name if outer is None else f"{event.name} (in {outer.name})"


def _made_from_python_data(event: FunctionEvent) -> bool:
    builtin = next((_builtin_name(f) for f in _python_frames(event) if _builtin_name(f)), "")
    return builtin in PYTHON_DATA_CALLS


class _Phases:
    """Phase of an event: its innermost phase range, or for backward work the forward phase of its node."""

    def __init__(self, events: List[FunctionEvent]):
        # With gradients on, every forward operator records the sequence number the next autograd node will
        # get; the one that creates the node is the last to record it (later operators see the next number).
        self.forward_phase: Dict[int, str] = {}
        for event in sorted(events, key=lambda e: e.time_range.start):
            if event.sequence_nr >= 0 and not event.name.startswith(BACKWARD_NODE):
                if _ancestor(event, lambda e: e.name.startswith(BACKWARD_NODE)) is None:
                    self.forward_phase[event.sequence_nr] = self.innermost(event)

    @staticmethod
    def innermost(event: FunctionEvent) -> str:
        ph = _ancestor(event, lambda e: e.name.startswith(PHASE_PREFIX))
        return OUTSIDE if ph is None else ph.name[len(PHASE_PREFIX):]

    def of(self, event: FunctionEvent) -> str:
        node = _ancestor(event, lambda e: e.name.startswith(BACKWARD_NODE))
        if node is None:
            return self.innermost(event)
        if node.sequence_nr < 0:  # AccumulateGrad and other engine work
            return "backward: gradient accumulation"
        return "backward: " + self.forward_phase.get(node.sequence_nr, "(node made before profiling)")


def _is_cpu_launch(event: FunctionEvent, has_computing_child: set) -> bool:
    """A generated kernel, a foreach / fused operator (not its per-tensor work) or a leaf computing operator."""
    if not _computes(event) or _ancestor(event, _is_multi_tensor) is not None:
        return False
    return _is_multi_tensor(event) or id(event) not in has_computing_child


def tally(events: Iterable[FunctionEvent], steps: int) -> StepCounts:
    """Counts launches (generated kernels and leaf computing aten operators; on a CUDA profile the runtime's
    kernel launches and copies instead) and syncs (the outermost sync operator, one inside another counting
    once; host reads marked by watch_host_reads; on CUDA also explicit stream / device synchronisations)."""
    events = list(events)
    phases = _Phases(events)
    cuda = any(CUDA_LAUNCH.match(e.name) for e in events)
    has_computing_child = set()  # aten operators with a computing aten descendant: their kernels are those
    for event in events:
        if _computes(event) and _ancestor(event, _is_multi_tensor) is None:
            parent = event.cpu_parent
            while parent is not None and (_is_aten(parent) or _is_compiled_kernel(parent)):
                has_computing_child.add(id(parent))
                parent = parent.cpu_parent
    counts = StepCounts(steps)
    for event in events:
        name = event.name
        if _is_aten(event):
            counts.aten_events += 1
            if name == "aten::lift_fresh" and _made_from_python_data(event):
                counts.from_python_data[origin_of(_python_frames(event))] += 1
        if _is_compiled_kernel(event):
            counts.compiled_kernels += 1
        launches = CUDA_LAUNCH.match(name) if cuda else _is_cpu_launch(event, has_computing_child)
        if launches:
            where = phases.of(event)
            counts.phases[where].launches += 1
            counts.launch_origins[(where, origin_of(_python_frames(event)))] += 1
        is_sync_op = name in SYNC_OPS and _ancestor(event, lambda e: e.name in SYNC_OPS) is None
        is_host_read = name.startswith(HOST_READ_PREFIX) and _ancestor(
            event, lambda e: e.name.startswith(HOST_READ_PREFIX)) is None
        is_cuda_sync = name in CUDA_SYNC and _ancestor(event, lambda e: e.name in SYNC_OPS) is None
        if not (is_sync_op or is_host_read or is_cuda_sync):
            continue
        frames = _python_frames(event)
        where = phases.of(event)
        key = (_label(event) if is_sync_op else "." + name[len(HOST_READ_PREFIX):] + "()", where, origin_of(frames))
        if any(HOST_ONLY in f for f in frames) or _ancestor(event, lambda e: e.name in CPU_ONLY_CALLERS) is not None:
            counts.host_only[key] += 1
        else:
            counts.syncs[key] += 1
            counts.phases[where].syncs += 1
    return counts


def count_step(run: Callable[[], object], steps: int = 1, cuda: bool = False) -> StepCounts:
    """Profiles `run()` (which runs `steps` steps) and counts its launches and syncs per phase; `cuda`: with
    CUDA activity, so that the runtime's own launch and synchronisation calls are counted."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with watch_host_reads(), profile(activities=activities, with_stack=True) as prof:
        run()
    return tally(prof.events(), steps)


def phase_table(columns: Dict[str, StepCounts]) -> str:
    """Markdown: one row per phase, launches and syncs per step of each labelled count."""
    names = sorted({p for c in columns.values() for p in c.phases},
                   key=lambda p: -max(c.phases[p].launches if p in c.phases else 0 for c in columns.values()))
    head = "| phase | " + " | ".join(f"{label} launches | {label} syncs" for label in columns) + " |"
    lines = [head, "|---|" + "---|---|" * len(columns)]

    def cell(c: StepCounts, p: str) -> str:
        v = c.phases.get(p, PhaseCounts())
        return f"{v.launches / c.steps:g} | {v.syncs / c.steps:g}"

    for p in names:
        lines.append(f"| {p} | " + " | ".join(cell(c, p) for c in columns.values()) + " |")
    lines.append("| **step** | " + " | ".join(f"**{c.launches_per_step():g}** | **{c.total_per_step():g}**"
                                             for c in columns.values()) + " |")
    return "\n".join(lines)


def sync_table(counts: StepCounts) -> str:
    lines = ["| operator | phase | per step | from |", "|---|---|---|---|"]
    for op, ph, origin, n in counts.per_step():
        lines.append(f"| {op} | {ph} | {n:g} | {origin} |")
    lines.append(f"| **all syncs** | | **{counts.total_per_step():g}** | |")
    for origin, n in counts.from_python_data.most_common():
        lines.append(f"| (tensor from Python data: a host->device copy if made on the GPU) | | {n / counts.steps:g} | {origin} |")
    return "\n".join(lines)
