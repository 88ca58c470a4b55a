"""measure_fps: frames timed, views cycled, modes restored, bad frame counts refused."""

import pytest
import torch

from atlasgs_ns.bench.render_speed import measure_fps


class _Cameras:
    def __init__(self, n: int):
        self.index = torch.arange(n)
        self.width = torch.full((n,), 64)
        self.height = torch.full((n,), 48)

    def __getitem__(self, item):
        cams = _Cameras(0)
        cams.index, cams.width, cams.height = self.index[item], self.width[item], self.height[item]
        return cams

    def to(self, device):
        return self


class _Pipeline:
    def __init__(self, views: int):
        self.device = "cpu"
        self.training = True
        self.datamanager = type("DM", (), {})()
        self.datamanager.train_dataset = type("DS", (), {"__len__": lambda s: views})()
        self.datamanager.train_dataset.cameras = _Cameras(views)
        self.rendered, self.modes = [], []
        self.model = type("M", (), {})()
        self.model.get_outputs_for_camera = self._render

    def eval(self):
        self.training = False

    def train(self):
        self.training = True

    def _render(self, camera):
        self.modes.append(self.training)
        self.rendered.append(int(camera.index[0]))
        return {}


def test_measure_fps_times_frames_after_one_warm_up_and_cycles_views():
    pipeline = _Pipeline(views=3)
    result = measure_fps(pipeline, frames=5)
    assert pipeline.rendered == [0, 1, 2, 0, 1, 2]  # warm-up + 5 timed frames, views cycled
    assert pipeline.modes == [False] * 6 and pipeline.training
    assert result["frames"] == 5 and result["resolution"] == "64x48"
    assert result["fps"] > 0 and result["ms_per_frame"] == pytest.approx(1e3 / result["fps"], abs=0.01)


def test_measure_fps_refuses_no_frames():
    with pytest.raises(ValueError, match="frames must be >= 1"):
        measure_fps(_Pipeline(views=2), frames=0)
