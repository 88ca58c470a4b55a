"""Data-parallel training with 2 processes on the CPU (torch.distributed, gloo).

Each worker does what nerfstudio's `_distributed_worker` does for `--machine.num-devices 2` (init the
process group, then `train_loop`) minus its CUDA assertion, so the code path under test is nerfstudio's
own trainer with our trainer/pipeline classes. Ranks see different views (seed + rank) and must still end
with identical anchors, decoders and plane indicators.
"""

from __future__ import annotations

import json
import socket
import warnings
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from atlasgs_ns.engine import distributed
from test_model_training import _config

pytestmark = pytest.mark.slow  # trains, exports, runs SfM or generates scenes

STEPS = 90


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, scene: str, out: str) -> None:
    from nerfstudio.scripts.train import train_loop

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", world_size=world, rank=rank)
    config = _config(Path(scene), Path(out) / "runs", steps=STEPS)
    config.timestamp = "fixed"
    config.steps_per_save = 10**6
    model = config.pipeline.model
    model.growth.start_step, model.growth.stop_step, model.growth.interval = 20, 80, 20
    model.structure.start_3d, model.structure.start_2d, model.structure.reinit_every = 40, 60, 30
    seen = []
    from atlasgs_ns.data.datamanager import AtlasGSDatamanager

    original = AtlasGSDatamanager.next_train

    def recording(self, step):
        camera, batch = original(self, step)
        seen.append(int(camera.metadata["cam_idx"]))
        return camera, batch

    AtlasGSDatamanager.next_train = recording
    import atlasgs_ns.engine.trainer as trainer_module

    trained = {}
    setup = trainer_module.AtlasGSTrainer.setup

    def keep(self, *args, **kwargs):
        setup(self, *args, **kwargs)
        trained["trainer"] = self

    trainer_module.AtlasGSTrainer.setup = keep
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train_loop(rank, world, config, global_rank=rank)
    trainer = trained["trainer"]
    model = trainer.pipeline.model
    state = {name: p.detach().double() for name, p in model.named_parameters()}
    torch.save({"state": state, "seen": seen, "anchors": model.num_anchors,
                "refine": dict(model.growth_state.totals)}, Path(out) / f"rank{rank}.pt")
    dist.barrier()
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    from scene_factory import write_tiny_scene

    root = tmp_path_factory.mktemp("ddp")
    scene = write_tiny_scene(root / "scene", n_images=6, hw=(48, 64))
    mp.spawn(_worker, args=(2, _free_port(), str(scene), str(root)), nprocs=2, join=True)
    return [torch.load(root / f"rank{r}.pt", weights_only=False) for r in range(2)]


def test_ranks_train_different_views(two_ranks):
    first, second = two_ranks[0]["seen"], two_ranks[1]["seen"]
    assert not set(first[:3]) & set(second[:3])  # each epoch of 6 views is split 3 + 3 between the ranks
    assert set(first[:3]) | set(second[:3]) == set(range(6))
    assert len(two_ranks[0]["seen"]) == len(two_ranks[1]["seen"]) == STEPS


def test_ranks_end_with_identical_parameters_and_anchor_sets(two_ranks):
    a, b = two_ranks
    assert a["anchors"] == b["anchors"]
    assert a["refine"] == b["refine"]
    assert a["refine"]["refinements"] >= 3
    assert a["refine"]["grown"] > 0, a["refine"]
    assert a["state"].keys() == b["state"].keys()
    for name in a["state"]:
        assert a["state"][name].shape == b["state"][name].shape, name
        assert torch.allclose(a["state"][name], b["state"][name], atol=1e-6, rtol=1e-5), name


def test_helpers_are_no_ops_in_one_process():
    p = torch.nn.Parameter(torch.ones(3))
    p.grad = torch.full((3,), 2.0)
    distributed.average_gradients([p])
    distributed.sum_over_ranks_([p.grad])
    distributed.broadcast_([p])
    distributed.check_same_shapes([("p", p)], "test")
    assert distributed.world_size() == 1 and distributed.rank() == 0
    assert p.grad.tolist() == [2.0, 2.0, 2.0] and distributed.any_rank(True) and not distributed.any_rank(False)


def _reduce_worker(rank: int, world: int, port: int, out: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", world_size=world, rank=rank)
    with_grad = torch.nn.Parameter(torch.zeros(2))
    with_grad.grad = torch.full((2,), float(rank + 1))
    only_rank0 = torch.nn.Parameter(torch.zeros(1))
    if rank == 0:
        only_rank0.grad = torch.tensor([4.0])
    never = torch.nn.Parameter(torch.zeros(1))
    distributed.average_gradients([with_grad, only_rank0, never])
    try:
        distributed.check_same_shapes([("x", torch.zeros(rank + 1))], "mismatch test")
        mismatch = "no error"
    except RuntimeError as error:
        mismatch = str(error)
    result = {"with_grad": with_grad.grad.tolist(), "only_rank0": only_rank0.grad.tolist(),
              "never": never.grad is None, "mismatch": mismatch}
    (Path(out) / f"reduce{rank}.json").write_text(json.dumps(result))
    dist.destroy_process_group()


def test_gradient_average_counts_missing_gradients_as_zero_and_shape_drift_raises(tmp_path):
    mp.spawn(_reduce_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    for r in range(2):
        result = json.loads((tmp_path / f"reduce{r}.json").read_text())
        assert result["with_grad"] == [1.5, 1.5]
        assert result["only_rank0"] == [2.0]
        assert result["never"] is True
        assert "ranks disagree" in result["mismatch"]
