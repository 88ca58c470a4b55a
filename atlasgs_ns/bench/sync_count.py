"""Counts the aten operators that make the host wait for the GPU (a CPU-measurable proxy of CUDA syncs).

On CUDA these operators copy a value the host needs (a scalar, an output size) back from the device, so
the host stops queueing kernels until the GPU has caught up. On the CPU they cost nothing, but the
profiler still records them, with the Python line that called them: run a training step on the CPU under
`count_host_syncs` and every sync the same step would make on CUDA shows up (except explicit `.cpu()` /
`.tolist()` copies, which are no-ops on the CPU and have to be found by reading the code).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, List, Optional, Tuple

from torch.autograd.profiler_util import FunctionEvent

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
})
"""Operators whose output size or value the host must read back on CUDA. (aten::repeat_interleave without
output_size reads its total back through a nested aten::_local_scalar_dense, counted as such.)"""

REPO_MARKER = "atlasgs_ns/"
HOST_ONLY = "torch/optim/"
CPU_ONLY_CALLERS = frozenset({"aten::linalg_lu_solve"})
PYTHON_DATA_CALLS = frozenset({"tensor", "new_tensor", "as_tensor"})
SELF = "atlasgs_ns/bench/sync_count.py"
TORCH_MARKERS = ("torch/", "contextlib.py", "functools.py")


@dataclass
class SyncCounts:
    """Sync operators seen while profiling `steps` steps: per (operator, origin), and every aten event."""

    steps: int
    syncs: Counter = field(default_factory=Counter)
    """(operator, origin) -> count over all steps; origin is 'file:line function' of the caller."""
    host_only: Counter = field(default_factory=Counter)
    """The same for reads that only the CPU runs (not counted as syncs): torch's non-fused Adam reads its
    step counters, which live on the host (CUDA training uses the fused Adam); the CPU kernel of
    aten::linalg_lu_solve (inside linalg.inv_ex) checks its pivots, the CUDA kernel does not."""
    from_python_data: Counter = field(default_factory=Counter)
    """origin -> tensors made from Python data (torch.tensor, new_tensor: aten::lift_fresh). Made on the
    GPU, each is a blocking host->device copy (it waits for the GPU); made on the CPU, none. Not counted
    as syncs: the CPU profile cannot tell which device they are made on, their origins can."""
    aten_events: int = 0

    def per_step(self) -> List[Tuple[str, str, float]]:
        """(operator, origin, count per step), most frequent first."""
        rows = [(op, origin, count / self.steps) for (op, origin), count in self.syncs.items()]
        return sorted(rows, key=lambda r: (-r[2], r[0], r[1]))

    def by_operator(self) -> Dict[str, float]:
        totals: Counter = Counter()
        for (op, _), count in self.syncs.items():
            totals[op] += count
        return {op: count / self.steps for op, count in totals.most_common()}

    def total_per_step(self) -> float:
        return sum(self.syncs.values()) / self.steps

    def aten_events_per_step(self) -> float:
        return self.aten_events / self.steps

    def as_dict(self) -> Dict:
        return {
            "steps": self.steps,
            "syncs_per_step": self.total_per_step(),
            "aten_events_per_step": self.aten_events_per_step(),
            "by_operator": self.by_operator(),
            "by_origin": [{"op": op, "origin": origin, "per_step": n} for op, origin, n in self.per_step()],
            "host_only_per_step": sum(self.host_only.values()) / self.steps,
            "from_python_data": {origin: n / self.steps for origin, n in self.from_python_data.most_common()},
        }


def _python_frames(event: FunctionEvent) -> List[str]:
    """The Python frames enclosing an aten event, innermost first: the profiler records each Python call
    (with_stack=True) as an event of its own, named 'path(line of the def): function' or '<built-in ...>'."""
    frames = []
    parent = event.cpu_parent
    while parent is not None:
        if not parent.name.startswith("aten::"):
            frames.append(parent.name)
        parent = parent.cpu_parent
    return frames


def _builtin_name(frame: str) -> str:
    """'<built-in method nonzero of Tensor object at 0x..>' -> 'nonzero'."""
    match = re.match(r"<built-in (?:method|function) (\w+)", frame)
    return match.group(1) if match else ""


def _short_path(frame: str) -> str:
    """'/x/atlasgs_ns/model/a.py(12): f' -> 'atlasgs_ns/model/a.py:12 f' (paths outside the repository
    from their package folder on)."""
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


def _ancestor(event: FunctionEvent, names: frozenset) -> Optional[FunctionEvent]:
    """The nearest enclosing operator of `event` named in `names`, or None."""
    parent = event.cpu_parent
    while parent is not None and parent.name not in names:
        parent = parent.cpu_parent
    return parent


def _label(event: FunctionEvent) -> str:
    """The operator, with the outermost aten operator that called it (which says why: aten::index for a
    boolean mask, aten::is_nonzero for `if tensor:`, aten::item for float(tensor) or .item())."""
    outer, parent = None, event.cpu_parent
    while parent is not None and parent.name.startswith("aten::"):
        outer, parent = parent, parent.cpu_parent
    return event.name if outer is None else f"{event.name} (in {outer.name})"


def _made_from_python_data(event: FunctionEvent) -> bool:
    """Whether an aten::lift_fresh comes from torch.tensor / new_tensor / as_tensor; the others (a Python
    scalar assigned into a tensor, t[i] = 1.0) make their value on the tensor's own device."""
    builtin = next((_builtin_name(f) for f in _python_frames(event) if _builtin_name(f)), "")
    return builtin in PYTHON_DATA_CALLS


def tally(events: Iterable[FunctionEvent], steps: int) -> SyncCounts:
    """Counts the outermost sync operators (one inside another counts once) and all aten events."""
    counts = SyncCounts(steps)
    for event in events:
        if not event.name.startswith("aten::"):
            continue
        counts.aten_events += 1
        if event.name == "aten::lift_fresh" and _made_from_python_data(event):
            counts.from_python_data[origin_of(_python_frames(event))] += 1
        if event.name in SYNC_OPS and _ancestor(event, SYNC_OPS) is None:
            frames = _python_frames(event)
            key = (_label(event), origin_of(frames))
            if any(HOST_ONLY in frame for frame in frames) or _ancestor(event, CPU_ONLY_CALLERS) is not None:
                counts.host_only[key] += 1
            else:
                counts.syncs[key] += 1
    return counts


def count_host_syncs(run: Callable[[], object], steps: int = 1) -> SyncCounts:
    """Profiles `run()` (which runs `steps` steps) on the CPU and counts its sync operators."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], with_stack=True) as prof:
        run()
    return tally(prof.events(), steps)


def markdown_table(counts: SyncCounts) -> str:
    lines = ["| operator | per step | from |", "|---|---|---|"]
    for op, origin, n in counts.per_step():
        lines.append(f"| {op} | {n:g} | {origin} |")
    lines.append(f"| **all syncs** | **{counts.total_per_step():g}** | |")
    lines.append(f"| aten events (all operators) | {counts.aten_events_per_step():g} | |")
    for origin, n in counts.from_python_data.most_common():
        lines.append(f"| (tensor from Python data: a host->device copy if made on the GPU) | {n / counts.steps:g} | {origin} |")
    return "\n".join(lines)

