"""Atlanta-world structure module: RANSAC, plane initialisation, frames, losses, wall directions.

Synthetic truth: a convex room with 7 non-orthogonal walls (normals 20-30 degrees apart), floor at
z = 0 and ceiling at 2.7 m in a canonical frame, placed in a world rotated by ~40 degrees of tilt;
5 mm noise, 5 % outliers and 10 % random labels. The model's normalised frame is a second rigid map
with scale 0.35, as the dataparser applies.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from atlasgs_ns.atlanta import (
    PlaneEstimate, PlaneIndicators, PlaneInitConfig, PlaneInitWarning, estimate_planes, estimate_wall_directions,
    fit_plane_ransac, footprint_weights, indicator_structure_loss_3d, init_from_sfm, maybe_reinitialise,
    planes_to_normalised, plane_offset_loss_2d, planes_to_original, structure_loss_2d, structure_loss_3d,
    vote_labels_from_observations,
)
from atlasgs_ns.atlanta.frames import directions_to_original, points_to_normalised
from atlasgs_ns.atlanta.ransac import open3d_available
from atlasgs_ns.data.tracks import vote_point_labels_from_views

CEILING_HEIGHT = 2.7
# room outline on a 3 m circle: 7 walls whose normals (mod 180) are 20-30 degrees apart, none orthogonal
VERTEX_DEG = np.array([0.0, 45.0, 100.0, 160.0, 205.0, 255.0, 310.0])
SCALE = 0.35  # dataparser_scale: normalised units per metre


def rotation(axis, deg) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


class Room:
    """Canonical room -> world (original, metric) -> normalised frame."""

    def __init__(self, seed=0, urban=False, n_floor=3000, n_ceiling=2000, n_wall=600):
        rng = np.random.default_rng(seed)
        self.world_R = rotation([0.3, -1.0, 0.4], 40.0)
        self.world_t = np.array([1.3, -0.7, 2.1])
        self.nerf_T = np.concatenate([rotation([1.0, 0.2, -0.5], 25.0), np.array([[0.4], [-0.2], [0.3]])], 1)
        self.urban = urban
        verts = 3.0 * np.stack([np.cos(np.radians(VERTEX_DEG)), np.sin(np.radians(VERTEX_DEG))], 1)
        edges = np.roll(verts, -1, 0) - verts
        self.wall_normals_canonical = np.stack([edges[:, 1], -edges[:, 0], np.zeros(len(VERTEX_DEG))], 1)
        self.wall_normals_canonical /= np.linalg.norm(self.wall_normals_canonical, axis=1, keepdims=True)

        def inside(xy):
            cross = edges[None, :, 0] * (xy[:, None, 1] - verts[None, :, 1]) - edges[None, :, 1] * (xy[:, None, 0] - verts[None, :, 0])
            return (cross > 0).all(1)

        def horizontal(n, z):
            xy = rng.uniform(-3, 3, (4 * n, 2))
            xy = xy[inside(xy)][:n]
            return np.column_stack([xy, np.full(len(xy), z)])

        parts, labels, normals = [horizontal(n_floor, 0.0)], [np.full(n_floor, 2)], [np.tile([0, 0, 1.0], (n_floor, 1))]
        if not urban:
            parts.append(horizontal(n_ceiling, CEILING_HEIGHT))
            labels.append(np.full(n_ceiling, 3))
            normals.append(np.tile([0, 0, -1.0], (n_ceiling, 1)))
        for k in range(len(VERTEX_DEG)):
            u, z = rng.uniform(0, 1, n_wall), rng.uniform(0, CEILING_HEIGHT, n_wall)
            xy = verts[k] + u[:, None] * edges[k]
            parts.append(np.column_stack([xy, z]))
            labels.append(np.full(n_wall, 1))
            normals.append(np.tile(self.wall_normals_canonical[k], (n_wall, 1)))
        self.clean_canonical = np.concatenate(parts)
        self.true_labels = np.concatenate(labels)
        self.normals_canonical = np.concatenate(normals)
        noisy = self.clean_canonical + rng.normal(0, 0.005, self.clean_canonical.shape)
        noisy_labels = self.true_labels.copy()
        flip = rng.uniform(size=len(noisy_labels)) < 0.10
        noisy_labels[flip] = rng.integers(0, 4, flip.sum())
        n_out = len(noisy) // 20
        outliers = np.column_stack([rng.uniform(-3, 3, (n_out, 2)), rng.uniform(-0.5, CEILING_HEIGHT + 0.5, n_out)])
        self.canonical = np.concatenate([noisy, outliers])
        self.labels = np.concatenate([noisy_labels, rng.integers(0, 4, n_out)])
        cams = np.column_stack([rng.uniform(-1.5, 1.5, (12, 2)), rng.uniform(1.2, 1.8, 12)])
        self.cameras_canonical = cams

    def to_world(self, p):
        return p @ self.world_R.T + self.world_t

    def to_normalised(self, p_world):
        return points_to_normalised(p_world, self.nerf_T, SCALE)

    @property
    def gravity(self):
        return self.world_R[:, 2]

    @property
    def floor_offset(self):
        return -float(self.gravity @ self.world_t)

    @property
    def ceiling_offset(self):
        return CEILING_HEIGHT + float(self.gravity @ self.world_t)

    def normalised_points(self):
        return self.to_normalised(self.to_world(self.canonical))

    def normalised_cameras(self):
        return self.to_normalised(self.to_world(self.cameras_canonical))


@pytest.fixture(scope="module")
def room():
    return Room()


def check_against_truth(est_original: PlaneEstimate, room: Room, has_ceiling=True):
    assert est_original.frame == "original"
    assert angle_deg(est_original.gravity, room.gravity) < 1.0
    assert est_original.gravity @ room.gravity > 0  # points up, not down
    assert abs(est_original.floor_offset - room.floor_offset) < 0.02
    if has_ceiling:
        assert abs(est_original.ceiling_offset - room.ceiling_offset) < 0.02
    else:
        assert est_original.ceiling_offset is None


# ------------------------------------------------------------------------------------------ RANSAC
def plane_cloud(seed=1, n=2000, outliers=400):
    rng = np.random.default_rng(seed)
    normal = np.array([0.2, -0.3, 0.93])
    normal /= np.linalg.norm(normal)
    basis = np.linalg.svd(normal[None])[2][1:]
    pts = rng.uniform(-2, 2, (n, 2)) @ basis + 0.7 * normal + rng.normal(0, 0.003, (n, 3))
    pts = np.concatenate([pts, rng.uniform(-2, 2, (outliers, 3))])
    return pts, normal, -0.7


def test_ransac_numpy_recovers_plane():
    pts, normal, d = plane_cloud()
    fit = fit_plane_ransac(pts, threshold=0.01, iterations=300, seed=3, backend="numpy")
    s = np.sign(fit.normal @ normal)
    assert angle_deg(fit.normal, normal) < 0.2
    assert abs(s * fit.offset - d) < 2e-3
    assert fit.inliers[:2000].mean() > 0.99 and fit.inliers[2000:].mean() < 0.05


@pytest.mark.skipif(not open3d_available(), reason="open3d does not import here")
def test_ransac_backends_agree():
    pts, normal, _ = plane_cloud(seed=2)
    a = fit_plane_ransac(pts, threshold=0.01, iterations=300, seed=0, backend="numpy")
    b = fit_plane_ransac(pts, threshold=0.01, iterations=300, seed=0, backend="open3d")
    assert b.backend == "open3d"
    s = np.sign(a.normal @ b.normal)
    assert angle_deg(a.normal, b.normal) < 0.05
    assert abs(a.offset - s * b.offset) < 5e-4
    assert (a.inliers != b.inliers).mean() < 0.005


def test_ransac_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        fit_plane_ransac(np.zeros((5, 2)), 0.01)
    with pytest.raises(ValueError, match="at least 3"):
        fit_plane_ransac(np.zeros((2, 3)), 0.01)
    with pytest.raises(ValueError, match="collinear"):
        fit_plane_ransac(np.outer(np.arange(10.0), [1, 2, 3]), 0.01, iterations=20, backend="numpy")


# ------------------------------------------------------------------------------------------ frames
def test_frame_conversion_round_trip_and_points_stay_on_planes(room):
    est = PlaneEstimate(gravity=room.gravity, floor_offset=room.floor_offset, ceiling_offset=room.ceiling_offset,
                        frame="original")
    normalised = planes_to_normalised(est, room.nerf_T, SCALE)
    floor_pts = room.to_normalised(room.to_world(room.clean_canonical[room.true_labels == 2]))
    ceil_pts = room.to_normalised(room.to_world(room.clean_canonical[room.true_labels == 3]))
    assert np.abs(normalised.floor_offset + floor_pts @ normalised.gravity).max() < 1e-9
    assert np.abs(normalised.ceiling_offset - ceil_pts @ normalised.gravity).max() < 1e-9
    back = planes_to_original(normalised, room.nerf_T, SCALE)
    np.testing.assert_allclose(back.gravity, room.gravity, atol=1e-12)
    assert back.floor_offset == pytest.approx(room.floor_offset, abs=1e-12)
    assert back.ceiling_offset == pytest.approx(room.ceiling_offset, abs=1e-12)
    # wall normals map back with the rotation
    walls_n = room.wall_normals_canonical @ room.world_R.T @ room.nerf_T[:, :3].T
    np.testing.assert_allclose(directions_to_original(walls_n, room.nerf_T), room.wall_normals_canonical @ room.world_R.T,
                               atol=1e-12)


# ----------------------------------------------------------------------------------- initialisation
def test_init_from_sfm_recovers_rotated_room(room):
    indicators = PlaneIndicators(has_ceiling=True)
    out = init_from_sfm(indicators, room.normalised_points(), room.labels, room.normalised_cameras(),
                        scale=SCALE, transform=room.nerf_T, config=PlaneInitConfig(ransac_backend="numpy"))
    check_against_truth(out["original"], room)
    check_against_truth(indicators.to_original(room.nerf_T, SCALE), room)
    assert indicators.floor_ok and indicators.ceiling_ok
    # the plain mean of the (label-noisy) ceiling points would be off by far more than 2 cm
    g = out["estimate"].gravity
    plain_mean = (room.normalised_points()[room.labels == 3] @ g).mean()
    assert abs(plain_mean - out["estimate"].ceiling_offset) / SCALE > 0.05


@pytest.mark.skipif(not open3d_available(), reason="open3d does not import here")
def test_init_open3d_backend_matches_truth(room):
    est = estimate_planes(room.normalised_points(), room.labels, room.normalised_cameras(), scale=SCALE,
                          config=PlaneInitConfig(ransac_backend="open3d"))
    check_against_truth(planes_to_original(est, room.nerf_T, SCALE), room)


def test_gravity_sign_follows_cameras():
    city = Room(seed=4, urban=True)
    cfg = PlaneInitConfig(ransac_backend="numpy")
    for mirror, expected in ((1.0, 1.0), (-1.0, -1.0)):  # cameras above, then below the ground
        cams = city.to_normalised(city.to_world(city.cameras_canonical * np.array([1.0, 1.0, mirror])))
        est = planes_to_original(estimate_planes(city.normalised_points(), city.labels, cams, has_ceiling=False,
                                                 scale=SCALE, config=cfg), city.nerf_T, SCALE)
        assert angle_deg(est.gravity, city.gravity) < 1.0 and np.sign(est.gravity @ city.gravity) == expected
        assert abs(expected * est.floor_offset - city.floor_offset) < 0.02  # the same plane, flipped sign
    # without cameras the bulk of the points decides (walls stand on the ground)
    est = planes_to_original(estimate_planes(city.normalised_points(), city.labels, None, has_ceiling=False,
                                             scale=SCALE, config=cfg), city.nerf_T, SCALE)
    assert est.gravity @ city.gravity > 0.999


def test_urban_runs_without_ceiling():
    city = Room(seed=5, urban=True)
    indicators = PlaneIndicators(has_ceiling=False)
    assert indicators.ceiling_offset is None
    assert len(indicators.param_groups()["plane_indicators"]) == 2
    # the noisy labels still hold a few stray 'ceiling' votes: urban mode ignores them
    assert (city.labels == 3).sum() > 0
    out = init_from_sfm(indicators, city.normalised_points(), city.labels, city.normalised_cameras(),
                        scale=SCALE, transform=city.nerf_T, config=PlaneInitConfig(ransac_backend="numpy"))
    check_against_truth(out["original"], city, has_ceiling=False)
    assert not indicators.ceiling_ok
    means = torch.tensor(city.normalised_points(), dtype=torch.float32)
    probs = torch.nn.functional.one_hot(torch.tensor(city.labels), 4).float()
    terms = indicator_structure_loss_3d(indicators, means, torch.nn.functional.normalize(torch.randn_like(means), dim=1), probs)
    assert "ceiling_plane" not in terms and "floor_plane" in terms
    state = indicators.state_dict()
    assert "ceiling_offset" not in state
    other = PlaneIndicators(has_ceiling=False)
    other.load_state_dict(state)
    assert torch.equal(other.gravity, indicators.gravity) and bool(other.valid_floor)
    assert other.gravity_ok and other.floor_ok and not other.ceiling_ok  # host mirrors follow the load
    holder = torch.nn.Module()  # also when a parent module loads the checkpoint
    holder.planes = PlaneIndicators(has_ceiling=False)
    assert not holder.planes.floor_ok
    holder.load_state_dict({f"planes.{k}": v for k, v in state.items()})
    assert holder.planes.floor_ok and holder.planes.gravity_ok
    holder.planes.valid_floor.fill_(False)  # a direct write (distributed broadcast) needs refresh_valid_flags
    holder.planes.refresh_valid_flags()
    assert not holder.planes.floor_ok


def test_too_few_points_warns_and_turns_terms_off(room):
    labels = room.labels.copy()
    floor_idx = np.flatnonzero(labels == 2)
    labels[floor_idx[10:]] = 0  # 10 floor points remain
    indicators = PlaneIndicators(has_ceiling=True)
    with pytest.warns(PlaneInitWarning, match="only 10 floor points"):
        init_from_sfm(indicators, room.normalised_points(), labels, room.normalised_cameras(), scale=SCALE,
                      config=PlaneInitConfig(ransac_backend="numpy"))
    # gravity falls back to the ceiling, the floor term is off, the ceiling term is on
    assert bool(indicators.valid_gravity) and not indicators.floor_ok and indicators.ceiling_ok
    est = indicators.to_original(room.nerf_T, SCALE)
    assert angle_deg(est.gravity, room.gravity) < 1.0 and est.gravity @ room.gravity > 0
    assert abs(est.ceiling_offset - room.ceiling_offset) < 0.02
    means = torch.tensor(room.normalised_points(), dtype=torch.float32)
    probs = torch.nn.functional.one_hot(torch.tensor(room.labels), 4).float()
    normals = torch.nn.functional.normalize(torch.randn_like(means), dim=1)
    terms = indicator_structure_loss_3d(indicators, means, normals, probs)
    assert "floor_plane" not in terms and "ceiling_plane" in terms

    labels[labels == 3] = 0  # and no ceiling either: nothing to estimate gravity from
    empty = PlaneIndicators(has_ceiling=True)
    with pytest.warns(PlaneInitWarning, match="gravity unknown"):
        init_from_sfm(empty, room.normalised_points(), labels, room.normalised_cameras(), scale=SCALE,
                      config=PlaneInitConfig(ransac_backend="numpy"))
    assert not bool(empty.valid_gravity)
    assert indicator_structure_loss_3d(empty, means, normals, probs) is None


def room_gaussians(room: Room, seed=7):
    """'Semantic Gaussians' of the room: its noisy points with soft probabilities (0.7 on the label)."""
    labels = torch.tensor(room.labels)
    probs = torch.full((len(labels), 4), 0.1)
    probs[torch.arange(len(labels)), labels] = 0.7
    return torch.tensor(room.normalised_points(), dtype=torch.float32), probs


def test_reinit_from_gaussians_fixes_a_wrong_estimate(room):
    cfg = PlaneInitConfig(ransac_backend="numpy")
    means, probs = room_gaussians(room)
    truth = planes_to_normalised(PlaneEstimate(room.gravity, room.floor_offset, room.ceiling_offset, frame="original"),
                                 room.nerf_T, SCALE)
    # wrong gravity (tilted 35 degrees)
    indicators = PlaneIndicators()
    wrong = PlaneEstimate(rotation(np.cross(truth.gravity, [1.0, 0, 0]), 35.0) @ truth.gravity, truth.floor_offset, truth.ceiling_offset)
    indicators.load_estimate(wrong)
    report = maybe_reinitialise(indicators, means, probs, room.normalised_cameras(), scale=SCALE, config=cfg)
    assert report["reinitialised"] and "gravity differs" in report["reasons"][0]
    check_against_truth(indicators.to_original(room.nerf_T, SCALE), room)
    # right gravity, floor 0.3 m too high
    indicators.load_estimate(PlaneEstimate(truth.gravity, truth.floor_offset - 0.3 * SCALE, truth.ceiling_offset))
    report = maybe_reinitialise(indicators, means, probs, room.normalised_cameras(), scale=SCALE, config=cfg)
    assert report["reinitialised"] and any("floor_offset differs by 0.3" in r for r in report["reasons"])
    check_against_truth(indicators.to_original(room.nerf_T, SCALE), room)
    # close enough: nothing changes
    before = {k: v.clone() for k, v in indicators.state_dict().items()}
    report = maybe_reinitialise(indicators, means, probs, room.normalised_cameras(), scale=SCALE, config=cfg)
    assert not report["reinitialised"] and report["discrepancy"]["angle_deg"] < 1.0
    assert all(torch.equal(before[k], v) for k, v in indicators.state_dict().items())


def test_reinit_supplies_a_missing_floor(room):
    indicators = PlaneIndicators()
    truth = planes_to_normalised(PlaneEstimate(room.gravity, room.floor_offset, room.ceiling_offset, frame="original"),
                                 room.nerf_T, SCALE)
    indicators.load_estimate(PlaneEstimate(truth.gravity, None, truth.ceiling_offset))
    assert not indicators.floor_ok
    means, probs = room_gaussians(room)
    report = maybe_reinitialise(indicators, means, probs, room.normalised_cameras(), scale=SCALE,
                                config=PlaneInitConfig(ransac_backend="numpy"))
    assert report["reinitialised"] and indicators.floor_ok
    check_against_truth(indicators.to_original(room.nerf_T, SCALE), room)


def test_vote_labels_from_observations_matches_tracks_module():
    rng = np.random.default_rng(0)
    num_points, num_images = 200, 5
    truth = rng.integers(0, 4, num_points)
    maps, point_index, image_index, xy = [], [], [], []
    for image in range(num_images):
        label_map = truth[None, :].astype(np.uint8).copy()  # [1, P]: point j is seen at column j
        if image == 0:
            label_map[0, :] = (label_map[0, :] + 1) % 4  # one view disagrees everywhere
        if image == 1:
            label_map[0, ::7] = 255  # ignore some pixels
        maps.append(label_map)
        point_index.append(np.arange(num_points))
        image_index.append(np.full(num_points, image))
        xy.append(np.column_stack([np.arange(num_points) + 0.5, np.full(num_points, 0.5)]))
    labels = vote_labels_from_observations(num_points, np.concatenate(point_index), np.concatenate(image_index),
                                           np.concatenate(xy), maps)
    np.testing.assert_array_equal(labels, truth)
    views = [(str(i), xy[i], np.arange(num_points) + 100) for i in range(num_images)]
    reference = vote_point_labels_from_views(np.arange(num_points) + 100, np.zeros((num_points, 3)), views,
                                             {str(i): maps[i] for i in range(num_images)})
    np.testing.assert_array_equal(labels, reference.labels)
    with pytest.raises(ValueError, match="outside 0-3"):
        vote_labels_from_observations(1, [0], [0], [[0.5, 0.5]], [np.array([[9]], np.uint8)])


# ------------------------------------------------------------------------------------ PlaneIndicators
def test_plane_indicators_state_dict_and_params(room):
    a = PlaneIndicators()
    a.load_estimate(PlaneEstimate(np.array([0.0, 2.0, 0.0]), -0.5, 1.2))
    assert torch.allclose(a.gravity, torch.tensor([0.0, 1.0, 0.0]))
    names = [id(p) for p in a.param_groups()["plane_indicators"]]
    assert names == [id(a.gravity_raw), id(a.floor_offset), id(a.ceiling_offset)]
    b = PlaneIndicators()
    b.load_state_dict(a.state_dict())
    assert b.floor_ok and b.ceiling_ok and float(b.ceiling_offset.detach()) == pytest.approx(1.2)
    # gradients reach the indicators through the normalisation
    loss = structure_loss_3d(a.gravity, a.floor_offset, a.ceiling_offset, torch.tensor([[0.0, 0.6, 0.0]]),
                             torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([[0.0, 0.0, 1.0, 0.0]]))["total"]
    loss.backward()
    assert a.floor_offset.grad is not None and float(a.floor_offset.grad) > 0
    assert a.gravity_raw.grad is not None


# ------------------------------------------------------------------------------------------ losses
def exact_surfels(room: Room):
    means = room.to_normalised(room.to_world(room.clean_canonical))
    normals = room.normals_canonical @ room.world_R.T @ room.nerf_T[:, :3].T
    sign = np.where(np.random.default_rng(0).uniform(size=len(normals)) < 0.5, -1.0, 1.0)  # arbitrary signs
    probs = np.full((len(means), 4), 0.05)
    probs[np.arange(len(means)), room.true_labels] = 0.85
    truth = planes_to_normalised(PlaneEstimate(room.gravity, room.floor_offset, room.ceiling_offset, frame="original"),
                                 room.nerf_T, SCALE)
    t = lambda x: torch.tensor(x, dtype=torch.float64)
    return t(means), t(normals * sign[:, None]), t(probs), t(truth.gravity), t(truth.floor_offset), t(truth.ceiling_offset)


def test_loss_3d_zero_on_planes_and_monotone(room):
    means, normals, probs, g, d_f, d_c = exact_surfels(room)
    terms = structure_loss_3d(g, d_f, d_c, means, normals, probs, length_unit=SCALE)
    assert set(terms) == {"wall_normal", "horizontal_normal", "floor_plane", "ceiling_plane", "total"}
    assert float(terms["total"]) < 1e-10
    # offset: move every floor/ceiling surfel by delta metres along gravity
    horizontal = (probs.argmax(1) >= 2)[:, None]
    values = []
    for delta in [0.01, 0.05, 0.2]:
        shifted = torch.where(horizontal, means + delta * SCALE * g, means)
        values.append(structure_loss_3d(g, d_f, d_c, shifted, normals, probs, length_unit=SCALE))
    plane = [float(v["floor_plane"] + v["ceiling_plane"]) for v in values]
    assert plane[0] > 0 and plane[0] < plane[1] < plane[2]
    frac = float((probs.argmax(1) >= 2).double().mean())
    assert plane[1] == pytest.approx(0.85 * 0.05 * frac, rel=1e-6)  # metres, mean over all surfels
    # angle: tilt every normal by theta about an axis orthogonal to it
    totals = []
    for theta in [2.0, 10.0, 30.0]:
        axis = torch.nn.functional.normalize(torch.cross(normals, torch.randn_like(normals), dim=1), dim=1)
        a = math.radians(theta)
        tilted = normals * math.cos(a) + torch.cross(axis, normals, dim=1) * math.sin(a)
        t = structure_loss_3d(g, d_f, d_c, means, tilted, probs, length_unit=SCALE)
        assert float(t["floor_plane"]) < 1e-10
        totals.append((float(t["wall_normal"]), float(t["horizontal_normal"])))
    for k in range(2):
        assert 0 < totals[0][k] < totals[1][k] < totals[2][k]
    # scale independence of the plane terms: same value in another normalisation
    s2 = structure_loss_3d(g, d_f * 3, d_c * 3, (torch.where(horizontal, means + 0.05 * SCALE * g, means)) * 3,
                           normals, probs, length_unit=SCALE * 3)
    assert float(s2["floor_plane"] + s2["ceiling_plane"]) == pytest.approx(plane[1], rel=1e-9)


def test_loss_3d_probabilities_get_no_gradient(room):
    means, normals, probs, g, d_f, d_c = exact_surfels(room)
    probs = probs.clone().requires_grad_(True)
    means = (means + 0.01).requires_grad_(True)
    structure_loss_3d(g, d_f, d_c, means, normals, probs)["total"].backward()
    assert probs.grad is None and means.grad is not None and float(means.grad.abs().sum()) > 0


def render_plane_normals(R_wc: np.ndarray, world_normal: np.ndarray, label: int, H=6, W=8):
    n_cam = R_wc @ world_normal
    normals = np.tile(n_cam, (H, W, 1))
    normals[0, :] = 0.0  # an invalid row
    probs = np.full((H, W, 4), 0.1)
    probs[..., label] = 0.7
    return torch.tensor(normals), torch.tensor(probs)


def test_loss_2d_zero_on_structure_and_monotone(room):
    g_world = room.gravity
    R_wc = rotation([0.2, 1.0, 0.1], 70.0)  # world -> camera
    wall_n = room.wall_normals_canonical[2] @ room.world_R.T
    g = torch.tensor(g_world)
    for label, normal in ((1, wall_n), (2, g_world), (3, -g_world)):
        n, p = render_plane_normals(R_wc, normal, label)
        out = structure_loss_2d(g, torch.tensor(R_wc), n, p)
        assert float(out["total"]) < 1e-12
    values = []
    for theta in [3.0, 15.0, 40.0]:
        tilt = rotation(np.cross(wall_n, g_world), theta)
        n_w, p_w = render_plane_normals(R_wc, tilt @ wall_n, 1)
        n_f, p_f = render_plane_normals(R_wc, tilt @ g_world, 2)
        a = structure_loss_2d(g, torch.tensor(R_wc), n_w, p_w)
        b = structure_loss_2d(g, torch.tensor(R_wc), n_f, p_f)
        assert float(a["wall_normal"]) == pytest.approx(0.7 * math.sin(math.radians(theta)), rel=1e-9)
        values.append((float(a["total"]), float(b["total"])))
    for k in range(2):
        assert 0 < values[0][k] < values[1][k] < values[2][k]
    with pytest.raises(ValueError, match=r"\[H, W, 4\]"):
        structure_loss_2d(g, torch.tensor(R_wc), n_w, p_w[..., :3])


def looking_down(height_m: float):
    """A camera [viewmat 4x4, K 3x3] at height_m above the origin looking straight down (normalised frame)."""
    viewmat = torch.eye(4, dtype=torch.float64)
    viewmat[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    viewmat[2, 3] = height_m * SCALE
    K = torch.tensor([[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return viewmat, K


def test_plane_offset_loss_2d_zero_on_the_rendered_plane_and_linear_off_it():
    g = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    points = torch.zeros(6, 8, 3, dtype=torch.float64)
    points[..., 2] = 2.5 * SCALE
    probs = torch.full((6, 8, 4), 0.1, dtype=torch.float64)
    probs[..., 3] = 0.7
    probs[:, :4] = torch.tensor([0.1, 0.1, 0.7, 0.1], dtype=torch.float64)
    points[:, :4, 2] = 0.0  # left half floor at 0, right half ceiling at 2.5 m
    valid = torch.ones(6, 8, dtype=torch.bool)
    valid[0] = False
    on = plane_offset_loss_2d(g, torch.tensor(0.0), torch.tensor(2.5 * SCALE), points, probs, valid, length_unit=SCALE)
    assert float(on["total"]) < 1e-12 and set(on) == {"floor_plane", "ceiling_plane", "total"}
    off = plane_offset_loss_2d(g, torch.tensor(-0.04 * SCALE), None, points, probs, valid, length_unit=SCALE)
    assert set(off) == {"floor_plane", "total"}
    assert float(off["floor_plane"]) == pytest.approx(0.7 * 0.04 * 20 / 40, rel=1e-6)  # 20 of 40 valid pixels
    with pytest.raises(ValueError, match=r"\[H, W, 4\]"):
        plane_offset_loss_2d(g, None, None, points, probs[..., :3], valid)


def test_footprint_weights_grow_with_the_squared_distance_and_average_one():
    camera_points = torch.zeros(1, 4, 3, dtype=torch.float64)
    camera_points[0, :, 2] = torch.tensor([1.0, 1.0, 3.0, 5.0])
    valid = torch.tensor([[True, True, True, False]])
    w = footprint_weights(camera_points, valid)
    assert w.shape == (1, 4)
    assert torch.allclose(w, torch.tensor([[1.0, 1.0, 9.0, 0.0]], dtype=torch.float64) / (11.0 / 3.0))


def test_area_weighted_ceiling_offset_follows_the_far_ceiling_that_covers_more_area():
    """Five near ceiling pixels (1 m from the camera) at 2.50 m and three far ones (3 m) at 2.60 m: the far ones
    cover 9x the area each, so the area-weighted L1 pulls an offset between the two up, the per-pixel one down."""
    g = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    points = torch.zeros(1, 8, 3, dtype=torch.float64)
    points[0, :5, 2], points[0, 5:, 2] = 2.50, 2.60
    camera_points = torch.zeros(1, 8, 3, dtype=torch.float64)
    camera_points[0, :5, 2], camera_points[0, 5:, 2] = 1.0, 3.0
    probs = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 8, 4)
    valid = torch.ones(1, 8, dtype=torch.bool)
    slopes = {}
    for name, weights in (("pixel", None), ("area", footprint_weights(camera_points, valid))):
        offset = torch.tensor(2.55, dtype=torch.float64, requires_grad=True)
        plane_offset_loss_2d(g, None, offset, points, probs, valid, pixel_weights=weights)["total"].backward()
        slopes[name] = float(offset.grad)
    assert slopes["pixel"] > 0 > slopes["area"]
    with pytest.raises(ValueError, match="pixel_weights"):
        plane_offset_loss_2d(g, None, offset, points, probs, valid, pixel_weights=torch.ones(2, 2))


@pytest.mark.parametrize("offsets_from", ["render", "surfels"])
def test_floor_offset_settles_on_the_rendered_floor_not_under_it(offsets_from):
    """200 floor surfels on the floor and 300 occluded ones 5 cm beneath it (invisible in the render): the
    paper's joint L_3D puts the floor at the surfels' median, under the floor; learning the offset from the
    rendered floor puts it on the floor, and L_3D then moves no offset."""
    from types import SimpleNamespace

    from atlasgs_ns.model.structure import StructureConfig, StructureTerms

    planes = PlaneIndicators(has_ceiling=False)
    planes.load_estimate(PlaneEstimate(gravity=np.array([0.0, 0.0, 1.0]), floor_offset=0.1 * SCALE, ceiling_offset=None))
    planes.double()
    terms = StructureTerms(planes, StructureConfig(plane_offsets_from=offsets_from),
                           SimpleNamespace(dataparser_scale=SCALE, dataparser_transform=None, camera_centres=torch.zeros(1, 3)))
    rng = np.random.default_rng(0)
    heights = np.concatenate([np.zeros(200), np.full(300, -0.05)])
    means = torch.tensor(np.stack([rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500), heights], 1) * SCALE)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(500, 4)  # normal along z
    probs = torch.tensor([[0.05, 0.05, 0.85, 0.05]], dtype=torch.float64).expand(500, 4)
    viewmat, K = looking_down(1.5)
    depth = torch.full((6, 8, 1), 1.5 * SCALE, dtype=torch.float64)  # every pixel sees the floor at 0
    pixel_probs = torch.tensor([0.05, 0.05, 0.85, 0.05], dtype=torch.float64).expand(6, 8, 4)
    valid = torch.ones(6, 8, dtype=torch.bool)

    if offsets_from == "render":
        terms.loss_3d(means, quats, probs).backward()
        assert planes.floor_offset.grad is None or float(planes.floor_offset.grad) == 0.0
    else:
        assert terms.loss_offsets(depth, viewmat, K, pixel_probs, valid) is None
    optimizer = torch.optim.Adam([planes.floor_offset], lr=1e-3)
    for _ in range(400):
        optimizer.zero_grad()
        loss = terms.loss_3d(means, quats, probs)
        offsets = terms.loss_offsets(depth, viewmat, K, pixel_probs, valid)
        (loss if offsets is None else loss + offsets).backward()
        optimizer.step()
    floor_height_m = -float(planes.floor_offset.detach()) / SCALE
    expected = 0.0 if offsets_from == "render" else -0.05
    assert floor_height_m == pytest.approx(expected, abs=0.004)


# ------------------------------------------------------------------------------------ wall directions
def test_wall_directions_non_orthogonal_rotated(room):
    means, normals, probs, g, *_ = exact_surfels(room)
    noisy = torch.nn.functional.normalize(normals + 0.02 * torch.randn_like(normals, generator=torch.Generator().manual_seed(0)), dim=1)
    found = estimate_wall_directions(noisy, probs, g)
    truth = room.wall_normals_canonical @ room.world_R.T @ room.nerf_T[:, :3].T
    assert len(found.directions) == len(VERTEX_DEG)
    for t in truth:
        assert min(angle_deg(t, d) for d in found.directions) < 1.0
    np.testing.assert_allclose(np.abs(found.directions @ g.numpy()), 0.0, atol=1e-12)
    assert found.shares.sum() > 0.95


# ------------------------------------------------------------------- real COLMAP points (synth scene)
@pytest.fixture(scope="module")
def synth_scene(tmp_path_factory):
    """The generator's small indoor preset in a rotated world, read through the dataparser (~30 s)."""
    from atlasgs_ns.data import contract
    from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig
    from atlasgs_ns.synth.make_scene import make_scene

    root = tmp_path_factory.mktemp("atlanta_synth") / "scene"
    make_scene(root, preset="small", seed=3, rotate_world=True)
    outputs = AtlasGSDataParserConfig(data=root, eval_mode="all").setup().get_dataparser_outputs("train")
    maps = [contract.read_semantics(p, contract.image_size(f))[0]
            for p, f in zip(outputs.metadata["atlasgs_scene"].priors.semantics, outputs.image_filenames)]
    with open(root / "gt/planes.json") as f:
        planes = json.load(f)
    return root, outputs, maps, planes


@pytest.mark.slow
def test_synth_scene_sfm_init_and_ceiling_from_gaussians(synth_scene):
    root, outputs, maps, gt = synth_scene
    md, scale, transform = outputs.metadata, float(outputs.dataparser_scale), outputs.dataparser_transform
    obs = md["atlasgs_scene"].points.observations
    labels = vote_labels_from_observations(len(md["points3D_xyz"]), obs.point_index, obs.image_index, obs.xy, maps)
    np.testing.assert_array_equal(labels, md["atlasgs_scene"].points.labels.numpy())  # the dataparser's own vote
    cams = outputs.cameras.camera_to_worlds[:, :3, 3]
    indicators = PlaneIndicators(has_ceiling=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = init_from_sfm(indicators, md["points3D_xyz"], labels, cams, scale=scale, transform=transform)
    est = out["original"]
    assert angle_deg(est.gravity, gt["gravity"]) < 1.0 and np.dot(est.gravity, gt["gravity"]) > 0
    assert abs(est.floor_offset - gt["floor_offset"]) < 0.02
    # the textureless ceiling yields almost no SfM points (2 in this scene): its term waits for the Gaussians
    sfm_had_ceiling = indicators.ceiling_ok
    if sfm_had_ceiling:
        assert abs(est.ceiling_offset - gt["ceiling_offset"]) < 0.02
    else:
        assert any("ceiling" in str(w.message) for w in caught if issubclass(w.category, PlaneInitWarning))
    # 'semantic Gaussians': samples of the labelled GT mesh, in the normalised frame
    o3d = pytest.importorskip("open3d")
    mesh = o3d.io.read_triangle_mesh(str(root / "gt/mesh.ply"))
    v, tri = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    face_labels = np.load(root / "gt/face_labels.npy").astype(np.int64)
    rng = np.random.default_rng(0)
    area = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    faces = rng.choice(len(tri), 20000, p=area / area.sum())
    u = rng.uniform(size=(len(faces), 2))
    u = np.where(u.sum(1, keepdims=True) > 1, 1 - u, u)
    a, b, c = (v[tri[faces, k]] for k in range(3))
    samples = a + u[:, :1] * (b - a) + u[:, 1:] * (c - a) + rng.normal(0, 0.005, (len(faces), 3))
    probs = np.full((len(faces), 4), 0.1)
    probs[np.arange(len(faces)), face_labels[faces]] = 0.7
    means = points_to_normalised(samples, transform, scale)
    report = maybe_reinitialise(indicators, means, probs, cams, scale=scale)
    assert indicators.ceiling_ok
    if not sfm_had_ceiling:
        assert report["reinitialised"] and "indicators had no ceiling_offset" in report["reasons"]
    final = indicators.to_original(transform, scale)
    assert angle_deg(final.gravity, gt["gravity"]) < 1.0
    assert abs(final.floor_offset - gt["floor_offset"]) < 0.02
    assert abs(final.ceiling_offset - gt["ceiling_offset"]) < 0.02

    # wall directions from the wall faces' normals, reported in the original frame
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals_n = normals @ np.asarray(transform)[:3, :3].T
    found = estimate_wall_directions(normals_n, probs, indicators.gravity.detach().double())
    found_original = directions_to_original(found.directions, transform)
    assert len(found_original) == len(gt["wall_normals"])
    for truth in gt["wall_normals"]:
        assert min(angle_deg(truth, d) for d in found_original) < 1.0
