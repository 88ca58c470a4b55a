"""The host-sync counter (atlasgs_ns.bench.sync_count) counts exactly the operators that read back."""

from __future__ import annotations

import torch

from atlasgs_ns.bench.sync_count import count_host_syncs


def _one_item_one_mask() -> None:
    x = torch.arange(6.0)
    float(x.sum())  # .item(): one aten::_local_scalar_dense
    x[x > 2]  # boolean mask: one aten::nonzero inside aten::index
    torch.where(x > 2, x, torch.zeros_like(x)) * 2.0  # no sync


def test_counts_one_item_and_one_boolean_mask():
    counts = count_host_syncs(_one_item_one_mask)
    assert counts.by_operator() == {"aten::_local_scalar_dense (in aten::item)": 1.0,
                                    "aten::nonzero (in aten::index)": 1.0}
    origins = {origin for _, origin, _ in counts.per_step()}
    assert all("_one_item_one_mask" in origin for origin in origins), origins
    assert counts.aten_events_per_step() > 2


def test_counts_per_step_and_nested_reads_once():
    def steps() -> None:
        for _ in range(2):
            flags = torch.tensor([True, False, True])
            if flags.any():  # bool(tensor): one read
                pass
            torch.repeat_interleave(torch.tensor([1, 2]))  # reads its total and a sign check back: two
            torch.repeat_interleave(torch.tensor([1, 2]), output_size=3)  # told the size: none

    counts = count_host_syncs(steps, steps=2)
    assert counts.total_per_step() == 3.0
    assert counts.by_operator() == {"aten::_local_scalar_dense (in aten::is_nonzero)": 1.0,
                                    "aten::_local_scalar_dense (in aten::repeat_interleave)": 2.0}


def test_optimizer_step_counters_are_host_only():
    param = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.Adam([param], foreach=False)
    param.grad = torch.ones(3)
    optimizer.step()  # creates the state
    counts = count_host_syncs(optimizer.step)
    assert counts.total_per_step() == 0.0


def test_inverse_reads_its_error_code_and_inv_ex_does_not():
    matrix = torch.eye(3) + 0.1
    with_check = count_host_syncs(lambda: torch.linalg.inv(matrix))
    without = count_host_syncs(lambda: torch.linalg.inv_ex(matrix))
    assert with_check.by_operator() == {"aten::_local_scalar_dense (in aten::linalg_inv)": 1.0}
    assert without.total_per_step() == 0.0 and sum(without.host_only.values()) > 0  # CPU-only pivot checks


def test_tensors_from_python_data_are_listed_not_counted():
    def make() -> None:
        x = torch.ones(2) * torch.tensor([1.0, 2.0])  # listed
        x[0] = 3.0  # a scalar written into a tensor: made on its device, not listed

    counts = count_host_syncs(make)
    assert counts.total_per_step() == 0.0
    assert sum(counts.from_python_data.values()) == 1


def test_surfel_camera_from_host_image_size_reads_nothing_back():
    from nerfstudio.cameras.cameras import Cameras

    from atlasgs_ns.model.cameras import HOST_IMAGE_SIZE, to_surfel_camera

    camera = Cameras(camera_to_worlds=torch.eye(4)[None, :3], fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    plain = count_host_syncs(lambda: to_surfel_camera(camera))
    camera.metadata = {HOST_IMAGE_SIZE: (64, 48)}
    cam = to_surfel_camera(camera)
    with_size = count_host_syncs(lambda: to_surfel_camera(camera))
    assert plain.total_per_step() == 2.0  # int(width), int(height)
    assert with_size.total_per_step() == 0.0
    assert (cam.width, cam.height) == (64, 48)
