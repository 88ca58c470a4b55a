"""Unit tests of the model's parts: voxel grid, optimizer surgery, anchor growth/pruning, losses, decoding."""

from __future__ import annotations

import pytest
import torch

from atlasgs_ns.model import losses
from atlasgs_ns.model.anchor_field import decode_surfels, frustum_anchor_mask, init_anchor_params
from atlasgs_ns.model.anchor_growth import AnchorStatistics, refine_anchors
from atlasgs_ns.model.growth_strategy import GrowthStrategy
from atlasgs_ns.model.decoders import SurfelDecoders
from atlasgs_ns.model.optimizer_ops import append_rows, keep_rows, sync_optimizer_params
from atlasgs_ns.model.voxel_grid import occupied_mask, unique_voxel_centres


def test_unique_voxel_centres_and_occupancy():
    points = torch.tensor([[0.01, 0.01, 0.01], [0.04, 0.02, 0.03], [0.12, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    centres = unique_voxel_centres(points, 0.05)
    assert centres.shape == (3, 3)
    assert torch.allclose(centres, torch.tensor([[-0.025, 0.025, 0.025], [0.025, 0.025, 0.025], [0.125, 0.025, 0.025]]))
    cand = torch.tensor([[0.02, 0.02, 0.02], [0.3, 0.3, 0.3]])
    assert occupied_mask(cand, centres, 0.05).tolist() == [True, False]


def _params_and_optimizers(n=6):
    params = init_anchor_params(torch.rand(n, 3), 0.05, feature_dim=4, semantic_dim=4, offsets_per_anchor=2)
    optimizers = {name: torch.optim.Adam([p], lr=0.1) for name, p in params.items() if name != "anchors"}
    loss = sum((p**2).sum() for name, p in params.items() if name != "anchors")
    loss.backward()
    for opt in optimizers.values():
        opt.step()
    return params, optimizers


def test_keep_and_append_rows_keep_adam_state_consistent():
    params, optimizers = _params_and_optimizers()
    before = optimizers["offsets"].state[params["offsets"]]["exp_avg"].clone()
    keep = torch.tensor([True, False, True, True, False, True])
    keep_rows(params, optimizers, keep)
    assert params["offsets"].shape[0] == 4
    state = optimizers["offsets"].state[params["offsets"]]
    assert optimizers["offsets"].param_groups[0]["params"][0] is params["offsets"]
    torch.testing.assert_close(state["exp_avg"], before[keep])
    rows = {name: torch.ones((2,) + tuple(p.shape[1:])) for name, p in params.items()}
    append_rows(params, optimizers, rows)
    state = optimizers["offsets"].state[params["offsets"]]
    assert params["offsets"].shape[0] == 6 and state["exp_avg"].shape[0] == 6
    assert torch.all(state["exp_avg"][4:] == 0) and torch.all(params["offsets"][4:] == 1)
    # the optimizer keeps stepping on the new tensors
    params["offsets"].grad = torch.ones_like(params["offsets"])
    optimizers["offsets"].step()


def test_sync_optimizer_params_moves_loaded_state_to_new_tensors():
    params, optimizers = _params_and_optimizers()
    stale = params["scaling"]
    saved = optimizers["scaling"].state_dict()
    params["scaling"] = torch.nn.Parameter(torch.zeros_like(stale))
    optimizers["scaling"].load_state_dict(saved)  # lands on the stale object, as after a resume
    sync_optimizer_params(params, optimizers)
    assert optimizers["scaling"].param_groups[0]["params"][0] is params["scaling"]
    assert params["scaling"] in optimizers["scaling"].state


def test_refine_grows_where_gradients_are_large_and_prunes_faded_anchors():
    voxel = 0.1
    anchors = torch.tensor([[0.05, 0.05, 0.05], [1.05, 0.05, 0.05], [2.05, 0.05, 0.05]])
    params = init_anchor_params(anchors, voxel, 4, 4, offsets_per_anchor=2)
    optimizers = {name: torch.optim.Adam([p], lr=0.01) for name, p in params.items() if name != "anchors"}
    config = GrowthStrategy(grad_threshold=1e-3, min_opacity=0.005, levels=1, min_visible_fraction=0.5, interval=8)
    stats = AnchorStatistics(3, k=2, device="cpu")
    slots = torch.arange(6)
    grads = torch.tensor([5e-3, 0.0, 0.0, 0.0, 0.0, 0.0])  # only slot 0 (anchor 0) is pushed
    for _ in range(4):
        stats.accumulate(slots, grads, torch.ones(6, dtype=torch.bool), torch.arange(3),
                         torch.tensor([0.5, 0.5, 0.001]))  # anchor 2 has faded
    positions = torch.tensor([[0.33, 0.05, 0.05], [0.05, 0.05, 0.05], [1.05, 0.05, 0.05], [1.0, 0, 0],
                              [2.05, 0.05, 0.05], [2.0, 0, 0]])
    result = refine_anchors(params, optimizers, stats, positions, voxel, config, grow=True)
    assert result == {"grown": 1, "pruned": 1, "anchors": 3}
    new = params["anchors"][-1]
    torch.testing.assert_close(new, torch.tensor([0.35, 0.05, 0.05]))  # voxel centre of the pushed surfel
    assert not torch.isclose(params["anchors"][:, 0], torch.tensor(2.05)).any()  # faded anchor removed
    torch.testing.assert_close(params["geometry_features"][-1], params["geometry_features"][0])  # inherits parent
    assert stats.anchor_count.shape[0] == 3 and torch.all(stats.anchor_count == 0)  # all were judged


def test_grown_anchors_start_with_the_scaling_of_their_level_cell():
    voxel = 0.1
    params = init_anchor_params(torch.tensor([[0.05, 0.05, 0.05]]), voxel, 4, 4, offsets_per_anchor=2)
    # levels of 4 and 1 voxels; slot 0 passes only the coarse threshold, slot 1 both
    config = GrowthStrategy(grad_threshold=1e-3, levels=2, level_size_factor=4, interval=1)
    far = torch.tensor([[1.05, 0.05, 0.05], [2.05, 0.05, 0.05]])

    def grow():
        p = init_anchor_params(torch.tensor([[0.05, 0.05, 0.05]]), voxel, 4, 4, offsets_per_anchor=2)
        stats = AnchorStatistics(1, k=2, device="cpu")
        stats.accumulate(torch.arange(2), torch.tensor([1.5e-3, 5e-3]), torch.ones(2, dtype=torch.bool),
                         torch.tensor([0]), torch.tensor([0.5]))
        refine_anchors(p, {}, stats, far, voxel, config, grow=True)
        return p

    grown = grow()
    # coarse level (0.4 m cells): anchors centred at x = 1.0 and 2.2 for both surfels; fine level (0.1 m cells,
    # threshold 2e-3): slot 1 only, whose 0.1 m cell (x = 2.05) is still free
    sizes = torch.exp(grown["scaling"][1:, 0]).tolist()
    assert sorted(round(x, 6) for x in sizes) == [0.1, 0.4, 0.4]
    assert torch.all(grown["scaling"][1:] == grown["scaling"][1:, :1])  # all five scalings of a row agree
    assert params["anchors"].shape[0] == 1


def test_refine_never_grows_into_occupied_voxels():
    voxel = 0.1
    params = init_anchor_params(torch.tensor([[0.05, 0.05, 0.05]]), voxel, 4, 4, offsets_per_anchor=1)
    stats = AnchorStatistics(1, k=1, device="cpu")
    stats.accumulate(torch.tensor([0]), torch.tensor([1.0]), torch.tensor([True]), torch.tensor([0]), torch.tensor([0.5]))
    result = refine_anchors(params, {}, stats, torch.tensor([[0.06, 0.04, 0.02]]), voxel,
                            GrowthStrategy(grad_threshold=1e-3, levels=1, interval=1), grow=True)
    assert result["grown"] == 0 and result["anchors"] == 1
    # the same push lands in a free voxel once the surfel has moved out of its anchor's voxel
    stats.accumulate(torch.tensor([0]), torch.tensor([1.0]), torch.tensor([True]), torch.tensor([0]), torch.tensor([0.5]))
    result = refine_anchors(params, {}, stats, torch.tensor([[0.16, 0.04, 0.02]]), voxel,
                            GrowthStrategy(grad_threshold=1e-3, levels=1, interval=1), grow=True)
    assert result["grown"] == 1 and result["anchors"] == 2


def test_statistics_of_rarely_seen_slots_accumulate_until_judged():
    voxel = 0.1
    params = init_anchor_params(torch.tensor([[0.05, 0.05, 0.05]]), voxel, 4, 4, offsets_per_anchor=1)
    config = GrowthStrategy(grad_threshold=1e-3, levels=1, interval=10, min_visible_fraction=0.4)  # 4 views needed
    stats = AnchorStatistics(1, k=1, device="cpu")
    far = torch.tensor([[0.35, 0.05, 0.05]])
    for refinement in range(2):  # seen twice per interval: judged only at the second refinement
        for _ in range(2):
            stats.accumulate(torch.tensor([0]), torch.tensor([1.0]), torch.tensor([True]), torch.tensor([0]),
                             torch.tensor([0.5]))
        result = refine_anchors(params, {}, stats, far, voxel, config, grow=True)
        assert result["grown"] == refinement
    assert stats.slot_count.tolist() == [0.0, 0.0]


def test_depth_loss_is_scale_and_shift_invariant():
    depth = 1.0 + torch.rand(32, 32, 1)
    valid = torch.ones(32, 32, 1, dtype=torch.bool)

    def loss(prior, **kwargs):
        return losses.mono_depth_loss(depth, prior, valid, valid, **kwargs)

    assert loss(3.0 * depth + 0.7) < 1e-10
    assert loss(2.0 / depth + 0.1, prior_kind="disparity") < 1e-10
    warped = 3.0 * depth + 0.7 + 0.3 * torch.rand_like(depth)
    assert loss(warped) > 1e-4
    # a disparity prior read as depth does not fit
    assert loss(2.0 / depth) > 1e-3


def test_depth_loss_gradient_pulls_towards_the_prior():
    depth = (1.0 + torch.rand(16, 16, 1, generator=torch.Generator().manual_seed(0))).requires_grad_(True)
    prior = depth.detach().clone()
    prior[:2] += 0.5
    valid = torch.ones(16, 16, 1, dtype=torch.bool)
    losses.mono_depth_loss(depth, prior, valid, valid, fixed_scale_shift=torch.tensor([1.0, 0.0]),
                           fixed_usable=torch.tensor(True)).backward()
    assert depth.grad[:2].mean() < 0  # rows whose prior lies farther are pushed back
    assert depth.grad[2:].abs().max() == 0  # with the fixed alignment the agreeing rows are left alone


def test_normal_prior_and_consistency_losses():
    n = torch.nn.functional.normalize(torch.randn(8, 8, 3), dim=-1)
    valid = torch.ones(8, 8, 1, dtype=torch.bool)
    assert losses.normal_prior_loss(n * 0.7, n, n, valid, valid) < 1e-6  # rendered normals need not be unit
    assert losses.normal_prior_loss(n, n, -n, valid, valid) == pytest.approx(4.0, abs=1e-5)
    assert losses.normal_consistency_loss(n * 0.5, n, torch.ones(8, 8, 1)) < 1e-6


def test_semantic_loss_prefers_correct_labels():
    labels = torch.randint(0, 4, (8, 8), dtype=torch.uint8)
    right = torch.nn.functional.one_hot(labels.long(), 4).float()
    wrong = torch.roll(right, 1, dims=-1)
    assert losses.semantic_loss(right, labels) < 0.01 < 1.0 < losses.semantic_loss(wrong, labels)
    labels_ignored = torch.full_like(labels, 255)
    assert losses.semantic_loss(wrong, labels_ignored) == 0
    assert losses.semantic_loss(right, soft_labels=right) < 0.01


def _reference_depth_loss(depth, prior, mask, kind):
    """The straightforward boolean-indexing form the sync-free loss must equal."""
    d, p = depth.reshape(-1)[mask.reshape(-1)].double(), prior.reshape(-1)[mask.reshape(-1)].double()
    if kind == "disparity":
        d = 1.0 / d.clamp_min(1e-6)
    a = ((p - p.mean()) * (d - d.mean())).sum() / ((p - p.mean()) ** 2).sum()
    b = d.mean() - a * p.mean()
    return (((d - (a * p + b)) / d.abs().mean()) ** 2).mean()


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_masked_losses_equal_the_indexing_forms_and_ignore_invalid_values(kind):
    g = torch.Generator().manual_seed(3)
    depth = 1.0 + torch.rand(24, 20, 1, generator=g, dtype=torch.float64)
    prior = 2.0 * depth + 0.1 * torch.rand(24, 20, 1, generator=g, dtype=torch.float64)
    prior_valid = torch.rand(24, 20, 1, generator=g) > 0.3
    render_valid = torch.rand(24, 20, 1, generator=g) > 0.2
    prior_with_nan = torch.where(prior_valid, prior, torch.full_like(prior, float("nan")))
    depth_with_zeros = torch.where(render_valid, depth, torch.zeros_like(depth)).requires_grad_(True)
    loss = losses.mono_depth_loss(depth_with_zeros, prior_with_nan, prior_valid, render_valid, prior_kind=kind)
    expected = _reference_depth_loss(depth, prior, prior_valid & render_valid, kind)
    assert float(loss) == pytest.approx(float(expected), rel=1e-6)
    loss.backward()
    assert torch.isfinite(depth_with_zeros.grad).all()
    assert depth_with_zeros.grad[~(prior_valid & render_valid)].abs().max() == 0
    few = torch.zeros_like(prior_valid)
    few.view(-1)[:15] = True
    assert float(losses.mono_depth_loss(depth, prior, few, few)) == 0.0

    n = torch.nn.functional.normalize(torch.randn(24, 20, 3, generator=g, dtype=torch.float64), dim=-1)
    normal_prior = torch.nn.functional.normalize(torch.randn(24, 20, 3, generator=g, dtype=torch.float64), dim=-1)
    m = (prior_valid & render_valid)[..., 0]
    expected_normal = (1 - (n[m] * normal_prior[m]).sum(-1)).mean() * 2
    prior_nan = torch.where(m[..., None], normal_prior, torch.full_like(normal_prior, float("nan")))
    got = losses.normal_prior_loss(n, n, prior_nan, prior_valid, render_valid)
    assert float(got) == pytest.approx(float(expected_normal), rel=1e-9)

    labels = torch.randint(0, 4, (24, 20), generator=g)
    labels[~m] = 255
    probs = torch.softmax(torch.randn(24, 20, 4, generator=g, dtype=torch.float64), -1)
    ref = -torch.log((probs[m] + 1e-4) / (1 + 4e-4)).gather(-1, labels[m][:, None])[:, 0].mean()
    assert float(losses.semantic_loss(probs, labels)) == pytest.approx(float(ref), rel=1e-9)


def test_decode_surfels_shapes_and_frustum_selection():
    anchors = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [10.0, 0.0, 2.0]])
    viewmat, K = torch.eye(4), torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    selected = frustum_anchor_mask(anchors, viewmat, K, 64, 48, near=0.01)
    assert selected.tolist() == [True, False, False]
    params = init_anchor_params(anchors, 0.05, 8, 8, offsets_per_anchor=3)
    decoders = SurfelDecoders(8, 8, 3, 16)
    surfels = decode_surfels(params, decoders, torch.zeros(3), selected)
    n = surfels.means.shape[0]
    assert 0 < n <= 3 and surfels.quats.shape == (n, 4) and surfels.scales.shape == (n, 2)
    assert torch.all(surfels.opacities > 0) and torch.all(surfels.anchor_index == 0)
    assert surfels.semantic_logits.shape == (n, 4) and torch.all((surfels.colors >= 0) & (surfels.colors <= 1))
    assert torch.all(surfels.slot_index < 3)


def test_decode_keeps_exactly_the_positive_opacity_surfels_in_order():
    g = torch.Generator().manual_seed(3)
    anchors = torch.rand(40, 3, generator=g) + torch.tensor([0.0, 0.0, 2.0])
    params = init_anchor_params(anchors, 0.05, 8, 8, offsets_per_anchor=5, seed=1)
    with torch.no_grad():
        params["offsets"].normal_(0.0, 1.0, generator=g)
    decoders = SurfelDecoders(8, 8, 5, 16)
    with torch.no_grad():  # about half of the surfels get a negative opacity
        decoders.opacity[-1].bias.normal_(0.0, 1.0, generator=g)
    selected = torch.rand(40, generator=g) > 0.3
    surfels = decode_surfels(params, decoders, torch.zeros(3), selected)
    ids = torch.nonzero(selected).squeeze(1)
    attrs = decoders(params["geometry_features"][ids], params["semantic_features"][ids],
                     torch.nn.functional.normalize(anchors[ids], dim=-1))
    keep = attrs.opacity > 0
    assert 0 < int(keep.sum()) < keep.numel()
    slots = (ids[:, None] * 5 + torch.arange(5)[None])[keep]
    assert torch.equal(surfels.slot_index, slots) and torch.equal(surfels.anchor_index, slots // 5)
    assert torch.allclose(surfels.opacities, attrs.opacity[keep]) and torch.allclose(surfels.quats, attrs.quats[keep])
    scaling = torch.exp(params["scaling"][ids])
    means = (anchors[ids][:, None] + params["offsets"][ids] * scaling[:, None, :3])[keep]
    assert torch.allclose(surfels.means, means)
    surfels.means.sum().backward()  # gradient reaches only the kept slots' offsets
    grad_slots = params["offsets"].grad.abs().sum(-1).reshape(-1).nonzero().squeeze(1)
    assert torch.equal(grad_slots, slots)


def test_initial_scaling_follows_neighbour_spacing_with_optional_cap():
    anchors = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    free = init_anchor_params(anchors, 0.05, 4, 4, offsets_per_anchor=2)
    capped = init_anchor_params(anchors, 0.05, 4, 4, offsets_per_anchor=2, max_scale_voxels=3.0)
    spacing = (1.0 + 1.0 + 2**0.5) / 3.0  # mean distance to the 3 other corners of a unit square
    torch.testing.assert_close(torch.exp(free["scaling"]), torch.full((4, 5), spacing))
    torch.testing.assert_close(torch.exp(capped["scaling"]), torch.full((4, 5), 0.15))


def test_fused_adam_config_steps_like_adam_and_falls_back_off_cuda():
    from atlasgs_ns.engine.optimizers import FusedAdamOptimizerConfig

    a, b = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(3))
    ours = FusedAdamOptimizerConfig(lr=0.1, eps=1e-15).setup([a])
    reference = torch.optim.Adam([b], lr=0.1, eps=1e-15)
    assert not ours.defaults.get("fused")  # CPU parameters: the default implementation
    for _ in range(3):
        for p, opt in ((a, ours), (b, reference)):
            opt.zero_grad()
            (p * torch.tensor([1.0, -2.0, 3.0])).sum().backward()
            opt.step()
    torch.testing.assert_close(a.data, b.data)
