"""Aligning affine-invariant depth priors: conditioning of one view's fit, and the joint multi-view refinement."""

from __future__ import annotations

import numpy as np
import pytest

from atlasgs_ns.data.prior_alignment import JointView, fit_conditioned, refine_jointly
from scene_factory import camera_poses, intrinsics, render

HW = (48, 64)


def _narrow_references(rng: np.random.Generator, n: int = 12, outliers: int = 3):
    """SfM depths of `n` points between 2.9 and 3.2 m seen through an exact prior (prior = depth): 0.7 cm noise,
    and `outliers` of them off by |N(0, 15 cm)| (COLMAP's heavy tail)."""
    z = rng.uniform(2.9, 3.2, n)
    measured = z + rng.normal(0.0, 0.007, n)
    bad = rng.choice(n, outliers, replace=False)
    measured[bad] += np.abs(rng.normal(0.0, 0.15, outliers)) * rng.choice([-1.0, 1.0], outliers)
    return z, measured


def test_a_narrow_depth_range_with_a_heavy_tail_gives_scale_only_not_a_wild_shift():
    """The view's prior spans 1.5-4.5 m but its 12 SfM points lie within 2.9-3.2 m: a line fitted to them turns
    about their mean depth (shift off by decimetres in some draws, exact at the points); the conditioned fit keeps
    the scale within 2 % and the shift within 2 cm in every draw."""
    plain_shift_errors = []
    for seed in range(60):
        prior, measured = _narrow_references(np.random.default_rng(seed))
        fit = fit_conditioned(prior, measured, (1.5, 4.5))
        assert fit is not None
        assert abs(fit.scale - 1.0) < 0.02 and abs(fit.shift) < 0.02, (seed, fit)
        plain_shift_errors.append(abs(np.polyfit(prior, measured, 1)[1]))
    assert max(plain_shift_errors) > 0.3  # the mechanism: an unconditioned affine fit is metres-prone


def test_a_wide_depth_range_keeps_the_fitted_shift():
    rng = np.random.default_rng(0)
    z = rng.uniform(1.5, 4.5, 60)
    prior = (z - 0.3) / 0.5  # z = 0.5 prior + 0.3
    measured = z + rng.normal(0.0, 0.005, 60)
    measured[:6] += 0.4  # outliers
    fit = fit_conditioned(prior, measured, (float(prior.min()), float(prior.max())))
    assert fit.shift_fitted and abs(fit.scale - 0.5) < 0.005 and abs(fit.shift - 0.3) < 0.01
    assert not fit.keep[:6].any()
    assert fit_conditioned(prior[:5], measured[:5], (1.0, 9.0)) is None  # too few references


def test_a_real_shift_the_references_show_is_kept_even_when_noisy():
    """A prior with a large true shift (z = 0.5 p + 1.0) seen by 40 references over 2-3.5 m with a 2 % scatter (a
    monocular prior's smooth error): the shift's standard error over 1-5 m exceeds MAX_PREDICTED_ERROR, but the
    shift lowers the residuals far beyond chance, so it is kept (scale only would be off by a fifth at 1 m)."""
    rng = np.random.default_rng(3)
    z = rng.uniform(2.0, 3.5, 40)
    prior = (z - 1.0) / 0.5
    measured = z * (1.0 + rng.normal(0.0, 0.02, 40))
    fit = fit_conditioned(prior, measured, ((1.0 - 1.0) / 0.5 + 0.2, (5.0 - 1.0) / 0.5))
    assert fit.shift_fitted and abs(fit.scale - 0.5) < 0.05 and abs(fit.shift - 1.0) < 0.15


def _views(n: int = 4, kind: str = "depth", seed: int = 0):
    """Views of the tiny test room with priors p = s z + t (or s / z + t) and their true alignments (1/s, -t/s)."""
    rng = np.random.default_rng(seed)
    rotations, translations = camera_poses(n)
    K = intrinsics(HW)
    out = []
    for R, t in zip(rotations, translations):
        _, depth, _, _ = render(R, t, K, HW)
        s, shift = rng.uniform(0.5, 2.0), rng.uniform(0.0, 0.5)
        prior = s * (depth if kind == "depth" else 1.0 / depth) + shift
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, t
        out.append(dict(w2c=w2c, K=K, depth=depth, prior=prior, truth=(1.0 / s, -shift / s)))
    return out


def _references(view, rng, count: int, noise: float = 0.003):
    rows, cols = rng.integers(0, HW[0], count), rng.integers(0, HW[1], count)
    xy = np.stack([cols + 0.5, rows + 0.5], axis=1)
    return xy, view["depth"][rows, cols] * (1.0 + rng.normal(0.0, noise, count))


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_a_view_without_sfm_points_is_aligned_through_its_overlap(kind):
    rng = np.random.default_rng(1)
    views = _views(kind=kind)
    joint = []
    for i, v in enumerate(views):
        xy, z = _references(v, rng, 0 if i == 1 else 60)
        a, b = v["truth"]
        init = (a * 1.15, b + 0.2 * abs(a)) if i == 1 else (a, b)  # view 1 starts 15 % and 20 cm off
        joint.append(JointView(v["w2c"], v["K"], v["prior"], np.ones(HW, bool), xy, z, init))
    results = refine_jointly(joint, kind)
    for v, r in zip(views, results):
        aligned = r.scale * v["prior"] + r.shift
        depth = aligned if kind == "depth" else 1.0 / aligned
        assert np.median(np.abs(depth - v["depth"])) < 0.01  # metres
    assert results[1].relative_error < 0.01 and results[1].references > 0  # judged by its overlap


def test_a_view_with_few_narrow_and_wrong_points_follows_its_overlap():
    """View 2 sees 10 SfM points of one depth band, 3 of them 20 cm off, and starts from the affine fit to them
    (ill-conditioned): the joint fit brings its scale within 2 % and its depth within 2 cm."""
    rng = np.random.default_rng(2)
    views = _views()
    joint = []
    for i, v in enumerate(views):
        if i == 2:
            near = np.argwhere((v["depth"] > np.percentile(v["depth"], 45)) & (v["depth"] < np.percentile(v["depth"], 55)))
            pick = near[rng.choice(len(near), 10, replace=False)]
            xy = pick[:, ::-1] + 0.5
            z = v["depth"][pick[:, 0], pick[:, 1]].copy()
            z[:3] += 0.2
            prior_at = v["prior"][pick[:, 0], pick[:, 1]]
            slope, intercept = np.polyfit(prior_at, z, 1)
            init = (max(slope, 1e-3), intercept)
        else:
            xy, z = _references(v, rng, 60)
            init = v["truth"]
        joint.append(JointView(v["w2c"], v["K"], v["prior"], np.ones(HW, bool), xy, z, init))
    r = refine_jointly(joint, "depth")[2]
    assert abs(r.scale / views[2]["truth"][0] - 1.0) < 0.02
    assert np.median(np.abs(r.scale * views[2]["prior"] + r.shift - views[2]["depth"])) < 0.02
