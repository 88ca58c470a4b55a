"""The step counter (atlasgs_ns.bench.step_counts) counts exactly the operators that read back, and the kernels
that run, eager and compiled, in the phase they belong to."""

from __future__ import annotations

import pytest
import torch

from atlasgs_ns.bench.step_counts import count_step, enable_compiled_kernel_events, phase


def _one_item_one_mask() -> None:
    x = torch.arange(6.0)
    float(x.sum())  # .item(): one aten::_local_scalar_dense
    x[x > 2]  # boolean mask: one aten::nonzero inside aten::index
    torch.where(x > 2, x, torch.zeros_like(x)) * 2.0  # no sync


def test_counts_one_item_and_one_boolean_mask():
    counts = count_step(_one_item_one_mask)
    assert counts.by_operator() == {"aten::_local_scalar_dense (in aten::item)": 1.0,
                                    "aten::nonzero (in aten::index)": 1.0}
    origins = {origin for _, _, origin, _ in counts.per_step()}
    assert all("_one_item_one_mask" in origin for origin in origins), origins
    assert counts.as_dict()["aten_events_per_step"] > 2


def test_counts_per_step_and_nested_reads_once():
    def steps() -> None:
        for _ in range(2):
            flags = torch.tensor([True, False, True])
            if flags.any():  # bool(tensor): one read
                pass
            torch.repeat_interleave(torch.tensor([1, 2]))  # reads its total and a sign check back: two
            torch.repeat_interleave(torch.tensor([1, 2]), output_size=3)  # told the size: none

    counts = count_step(steps, steps=2)
    assert counts.total_per_step() == 3.0
    assert counts.by_operator() == {"aten::_local_scalar_dense (in aten::is_nonzero)": 1.0,
                                    "aten::_local_scalar_dense (in aten::repeat_interleave)": 2.0}


def test_optimizer_step_counters_are_host_only():
    param = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.Adam([param], foreach=False)
    param.grad = torch.ones(3)
    optimizer.step()  # creates the state
    counts = count_step(optimizer.step)
    assert counts.total_per_step() == 0.0


def test_inverse_reads_its_error_code_and_inv_ex_does_not():
    matrix = torch.eye(3) + 0.1
    with_check = count_step(lambda: torch.linalg.inv(matrix))
    without = count_step(lambda: torch.linalg.inv_ex(matrix))
    assert with_check.by_operator() == {"aten::_local_scalar_dense (in aten::linalg_inv)": 1.0}
    assert without.total_per_step() == 0.0 and sum(without.host_only.values()) > 0  # CPU-only pivot checks


def test_tensors_from_python_data_are_listed_not_counted():
    def make() -> None:
        x = torch.ones(2) * torch.tensor([1.0, 2.0])  # listed
        x[0] = 3.0  # a scalar written into a tensor: made on its device, not listed

    counts = count_step(make)
    assert counts.total_per_step() == 0.0
    assert sum(counts.from_python_data.values()) == 1


def test_surfel_camera_from_host_image_size_reads_nothing_back():
    from nerfstudio.cameras.cameras import Cameras

    from atlasgs_ns.model.cameras import HOST_IMAGE_SIZE, to_surfel_camera

    camera = Cameras(camera_to_worlds=torch.eye(4)[None, :3], fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    plain = count_step(lambda: to_surfel_camera(camera))
    camera.metadata = {HOST_IMAGE_SIZE: (64, 48)}
    cam = to_surfel_camera(camera)
    with_size = count_step(lambda: to_surfel_camera(camera))
    assert plain.total_per_step() == 1.0  # width and height in one read
    assert with_size.total_per_step() == 0.0
    assert (cam.width, cam.height) == (64, 48)


def test_host_reads_that_the_cpu_makes_for_free_are_counted():
    def reads() -> None:
        x = torch.arange(4.0)
        x.tolist()
        x.cpu()
        x.numpy()

    counts = count_step(reads)
    assert counts.by_operator() == {".tolist()": 1.0, ".cpu()": 1.0, ".numpy()": 1.0}


def test_launches_are_leaf_operators_that_compute_in_their_phase():
    x = torch.rand(8, 4)

    def step() -> None:
        with phase("a"):
            y = x * 2.0 + 1.0  # two kernels
            y.view(32).t() if y.dim() == 1 else y.reshape(32)  # views: none
        with phase("b"):
            torch.zeros(3)  # one fill
            with phase("inner"):
                y.sum()  # one reduction (its fill of the output is its only kernel here)

    counts = count_step(step)
    phases = counts.per_phase()
    assert phases["a"]["launches"] == 2
    assert phases["b"]["launches"] == 1
    assert phases["inner"]["launches"] == 1
    assert counts.total_per_step() == 0


def test_backward_work_is_charged_to_the_forward_phase_that_made_it():
    w = torch.rand(4, requires_grad=True)

    def step() -> None:
        with phase("first"):
            a = w.sin()
        with phase("second"):
            loss = (a * 3.0).sum()
        with phase("backward"):
            loss.backward()

    counts = count_step(step)
    phases = counts.per_phase()
    assert phases["backward: first"]["launches"] >= 2  # cos, mul
    assert phases["backward: second"]["launches"] >= 1


@pytest.mark.slow  # torch.compile builds kernels
def test_compiled_code_runs_and_its_generated_kernels_are_counted():
    enable_compiled_kernel_events()

    def f(x: torch.Tensor) -> torch.Tensor:
        return ((x * 2.0 + 1.0).sin() * x).sum()

    compiled = torch.compile(f)
    x = torch.rand(16, requires_grad=True)
    compiled(x).backward()  # compiles

    def step(fn) -> None:
        with phase("math"):
            loss = fn(x)
        with phase("backward"):
            loss.backward()

    eager, fused = count_step(lambda: step(f)), count_step(lambda: step(compiled))
    assert eager.compiled_kernels == 0 and fused.compiled_kernels >= 2  # forward and backward kernels
    assert fused.per_phase()["math"]["launches"] < eager.per_phase()["math"]["launches"]
    assert fused.per_phase()["backward: math"]["launches"] < eager.per_phase()["backward: math"]["launches"]


def test_backward_phase_follows_the_operator_that_made_the_node_not_earlier_ones():
    w = torch.rand(4, requires_grad=True)
    plain = torch.rand(4)

    def step() -> None:
        with phase("no node"):
            (plain * 2.0).sum()  # records the next sequence number too, but makes no autograd node
        with phase("node"):
            loss = (w * 3.0).sum()
        with phase("backward"):
            loss.backward()

    phases = count_step(step).per_phase()
    assert "backward: no node" not in phases and phases["backward: node"]["launches"] >= 1


def test_a_fused_optimizer_step_is_one_launch_per_multi_tensor_operator():
    params = [torch.nn.Parameter(torch.ones(3)) for _ in range(4)]
    optimizer = torch.optim.Adam(params, fused=True)
    for p in params:
        p.grad = torch.ones(3)
    optimizer.step()  # creates the state
    counts = count_step(optimizer.step)
    assert counts.launches_per_step() <= 3  # the fused Adam and the step counters' increment
    assert counts.total_per_step() == 0


def test_a_render_camera_on_the_host_keeps_its_size_and_reads_nothing_back_when_rendered():
    from nerfstudio.cameras.cameras import Cameras

    from atlasgs_ns.model.cameras import HOST_IMAGE_SIZE, on_device_with_host_size, to_surfel_camera

    camera = Cameras(camera_to_worlds=torch.eye(4)[None, :3], fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    moved = on_device_with_host_size(camera, "cpu")
    assert moved.metadata[HOST_IMAGE_SIZE] == (64, 48)
    assert count_step(lambda: to_surfel_camera(moved)).total_per_step() == 0.0
