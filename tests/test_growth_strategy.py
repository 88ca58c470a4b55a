"""GrowthStrategy (model/growth_strategy.py): the pass handed over before backward is judged after it,
statistics follow the render's gradient, and refinement runs on its schedule."""

from __future__ import annotations

import torch

from atlasgs_ns.model.anchor_field import decode_surfels, init_anchor_params
from atlasgs_ns.model.decoders import SurfelDecoders
from atlasgs_ns.model.growth_strategy import GrowthPass, GrowthStrategy
from atlasgs_ns.render import RasterizerConfig, SurfelCamera, rasterize_surfels

K = 2
W, H = 40, 30


def _setup():
    torch.manual_seed(0)
    anchors = torch.tensor([[-0.2, 0.0, 2.0], [0.2, 0.1, 2.2], [0.0, -0.15, 1.8], [5.0, 0.0, -3.0]])  # last: behind
    params = init_anchor_params(anchors, 0.1, 4, 4, offsets_per_anchor=K)
    decoders = SurfelDecoders(4, 4, K, 8)
    optimizers = {name: torch.optim.Adam([p], lr=1e-3) for name, p in params.items() if name != "anchors"}
    camera = SurfelCamera(torch.eye(4), torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]]), W, H)
    return params, decoders, optimizers, camera


def _pass(params, decoders, camera, selected=None) -> GrowthPass:
    surfels = decode_surfels(params, decoders, torch.zeros(3), selected)
    render = rasterize_surfels(surfels.means, surfels.quats, surfels.scales, surfels.opacities, surfels.colors,
                               camera, config=RasterizerConfig(backend="torch"))
    render.features.square().sum().backward()
    return GrowthPass(surfels, render)


def test_post_backward_accumulates_the_pending_pass_once():
    params, decoders, optimizers, camera = _setup()
    strategy = GrowthStrategy(start_step=100, interval=10)
    state = strategy.initialize_state(4, K)
    assert strategy.step_post_backward(params, optimizers, state, 1, 0.1) is None  # nothing pending
    assert state.stats.steps == 0
    selected = torch.tensor([True, True, True, False])
    info = _pass(params, decoders, camera, selected)
    strategy.step_pre_backward(state, 1, info)
    assert state.pending is info
    strategy.step_post_backward(params, optimizers, state, 1, 0.1)
    assert state.pending is None and state.stats.steps == 1
    # gradient norm in NDC units per surfel slot, counted where the surfel reached the image
    surfels, render = info
    grad = (render.means2d.grad * torch.tensor([W / 2.0, H / 2.0])).norm(dim=-1)
    expected = torch.zeros(4 * K).index_add_(0, surfels.slot_index, grad * render.visible.float())
    assert torch.allclose(state.stats.grad_sum, expected)
    assert state.stats.grad_sum.sum() > 0
    # per decoded anchor: the largest opacity of its surfels; the undecoded anchor is not counted
    assert state.stats.anchor_count.tolist() == [1.0, 1.0, 1.0, 0.0]
    for anchor in range(3):
        mine = surfels.opacities.detach()[surfels.anchor_index == anchor]
        assert torch.isclose(state.stats.opacity_sum[anchor], mine.max() if mine.numel() else torch.tensor(0.0))
    strategy.step_post_backward(params, optimizers, state, 2, 0.1)  # the pass is not counted twice
    assert state.stats.steps == 1


def test_refinement_runs_every_interval_between_start_and_stop():
    params, decoders, optimizers, camera = _setup()
    params["offsets"].data.fill_(1.0)  # surfels away from their anchors' cells, where growth may add anchors
    strategy = GrowthStrategy(start_step=2, stop_step=6, interval=2, grad_threshold=0.0, min_visible_fraction=0.5)
    state = strategy.initialize_state(4, K)
    refined = []
    for step in range(1, 10):
        strategy.step_pre_backward(state, step, _pass(params, decoders, camera))
        if strategy.step_post_backward(params, optimizers, state, step, 0.1) is not None:
            refined.append(step)
        assert state.stats.anchor_count.numel() == params["anchors"].shape[0]
    assert refined == [2, 4]  # growth stops at stop_step: no statistics from there on
    assert state.totals["refinements"] == 2
    assert state.totals["grown"] > 0  # threshold 0: every judged slot grows where no anchor is yet
    assert state.stats.steps == 1  # step 5 accumulated after the refinement at 4; 6 and later did not
    assert optimizers["offsets"].param_groups[0]["params"][0] is params["offsets"]  # optimizers follow

