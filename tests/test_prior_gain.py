"""The smooth gain on the aligned depth prior: its fit, its field, its use in the alignment and the depth loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atlasgs_ns.data.prior_gain import fit_log_gain, gain_field, gain_field_np, hat_weights
from atlasgs_ns.data.prior_seeds import align_prior
from atlasgs_ns.model import losses

H, W = 60, 80


def _smooth_log_gain(rng: np.random.Generator, nodes: int = 5, amplitude: float = 0.03) -> np.ndarray:
    return amplitude * rng.standard_normal((nodes, nodes))


def _plane_depth() -> np.ndarray:
    """[H, W] z-depth of a slanted wall, 4 to 8 m away."""
    u = (np.arange(W) + 0.5) / W
    return np.broadcast_to(4.0 + 4.0 * u[None, :], (H, W)) + 0.5 * ((np.arange(H) + 0.5) / H)[:, None]


def test_hat_weights_interpolate_linearly_and_sum_to_one():
    t = np.array([0.0, 0.125, 0.5, 0.9, 1.0])
    weights = hat_weights(torch.from_numpy(t), 5).numpy()
    np.testing.assert_allclose(weights.sum(1), 1.0)
    np.testing.assert_allclose(weights @ np.arange(5.0), t * 4)  # the node positions are reproduced exactly


def test_the_fit_recovers_a_bilinear_field_from_its_samples():
    rng = np.random.default_rng(0)
    truth = _smooth_log_gain(rng)
    xy = rng.uniform([0, 0], [W, H], (400, 2))
    wx, wy = (hat_weights(torch.from_numpy(v), 5).numpy() for v in (xy[:, 0] / W, xy[:, 1] / H))
    samples = np.einsum("mi,ij,mj->m", wy, truth, wx)
    fitted = fit_log_gain(xy, samples, W, H, nodes=5, smoothness=1e-4)
    np.testing.assert_allclose(fitted, truth, atol=2e-3)


def test_too_few_references_or_nodes_give_no_gain():
    rng = np.random.default_rng(1)
    xy, values = rng.uniform([0, 0], [W, H], (20, 2)), rng.normal(0, 0.03, 20)
    assert not fit_log_gain(xy, values, W, H, nodes=5, smoothness=0.1).any()  # 20 < 2 per node x 25 nodes
    assert fit_log_gain(xy, values, W, H, nodes=0, smoothness=0.1).shape == (1, 1)
    torch.testing.assert_close(gain_field(torch.zeros(1, 1), H, W), torch.ones(H, W))


def test_the_field_is_exp_of_the_bilinear_interpolation_at_pixel_centres():
    rng = np.random.default_rng(2)
    log_gain = _smooth_log_gain(rng)
    field = gain_field_np(log_gain, H, W)
    rows, cols = (hat_weights(torch.from_numpy((np.arange(n) + 0.5) / n), 5).numpy() for n in (H, W))
    np.testing.assert_allclose(field, np.exp(rows @ log_gain @ cols.T), rtol=1e-12)
    assert field.shape == (H, W)


@pytest.mark.parametrize("prior_kind", ["depth", "disparity"])
def test_the_gain_removes_most_of_a_smooth_warp_that_scale_and_shift_leave(prior_kind):
    """A prior warped by a smooth few-per-cent field: scale and shift alone leave the warp, the gain fitted to
    the same sparse references takes most of it out; the alignment's error (its usability) stays the same."""
    rng = np.random.default_rng(3)
    true = _plane_depth()
    warp = gain_field_np(_smooth_log_gain(rng, amplitude=0.03), H, W)
    x = true * warp if prior_kind == "depth" else 1.0 / (true * warp)
    prior, valid = 0.3 * x + 0.8, np.ones((H, W), dtype=bool)
    xy = rng.uniform([1, 1], [W - 1, H - 1], (150, 2))  # sparse SfM references at their true depth
    z = true[xy[:, 1].astype(int), xy[:, 0].astype(int)]
    plain = align_prior(prior, valid, xy, z, prior_kind, "sfm")
    gained = align_prior(prior, valid, xy, z, prior_kind, "sfm", gain_nodes=5, gain_smoothness=0.1)
    assert plain.log_gain is None and gained.log_gain.shape == (5, 5)
    assert gained.relative_error == plain.relative_error
    error_plain = np.median(np.abs(plain.depth(prior, prior_kind) / true - 1))
    error_gained = np.median(np.abs(gained.depth(prior, prior_kind) / true - 1))
    assert error_plain > 0.005 and error_gained < 0.4 * error_plain


@pytest.mark.parametrize("prior_kind", ["depth", "disparity"])
def test_the_depth_loss_holds_the_render_to_the_gained_target(prior_kind):
    """With a usable fixed alignment the target is the aligned prior times the gain (disparity: divided), so
    a render equal to it has no loss; without the gain the same render has one. An image without a usable
    alignment ignores the gain (the per-step fit)."""
    true = torch.from_numpy(_plane_depth().copy())[..., None]
    gain = torch.from_numpy(gain_field_np(_smooth_log_gain(np.random.default_rng(4)), H, W))[..., None]
    x = true / gain if prior_kind == "depth" else gain / true  # the prior misses the truth by the gain
    prior, valid = 0.5 * x + 0.2, torch.ones_like(true, dtype=torch.bool)
    fixed, yes, no = torch.tensor([2.0, -0.4], dtype=true.dtype), torch.tensor(True), torch.tensor(False)
    for form in ("blended", "surfel"):
        extra = {}
        if form == "surfel":  # one opaque surfel per pixel at the render's depth
            extra = {"alpha": torch.ones_like(true), "inverse_depth": 1.0 / true,
                     "inverse_depth_square": 1.0 / true ** 2}
        kwargs = dict(prior_kind=prior_kind, fit="sfm", form=form, fixed_scale_shift=fixed, **extra)
        with_gain = losses.mono_depth_loss(true, prior, valid, valid, fixed_usable=yes, fixed_gain=gain, **kwargs)
        without = losses.mono_depth_loss(true, prior, valid, valid, fixed_usable=yes, **kwargs)
        assert float(with_gain) < 1e-10 and float(without) > 1e-5
        unusable = losses.mono_depth_loss(true, prior, valid, valid, fixed_usable=no, fixed_gain=gain, **kwargs)
        per_step = losses.mono_depth_loss(true, prior, valid, valid, fixed_usable=no, **kwargs)
        torch.testing.assert_close(unusable, per_step)
