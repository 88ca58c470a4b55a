"""Export defaults that follow the scene (atlasgs_ns/export/scene_defaults.py, mesh_export.resolve_fusion_settings)."""

import numpy as np
import pytest

from atlasgs_ns.export.mesh_export import ExportSettingsError, check_positive, resolve_fusion_settings
from atlasgs_ns.export.scene_defaults import (
    SceneBox,
    default_crop_margin,
    default_depth_trunc,
    default_voxel_size,
    exclude_outside_box,
    input_scene_box,
    sfm_scene_box,
)
from atlasgs_ns.fusion.frames import DepthFrame

# the small presets' training resolution: 160 x 120 at fx = fy = 114.25 (320 x 240, 70 deg, downscale 2)
K_HALF = np.array([[114.25, 0.0, 80.0], [0.0, 114.25, 60.0], [0.0, 0.0, 1.0]])


def ramp_frame(near: float, far: float, x_offset: float = 0.0) -> DepthFrame:
    """A camera at (x_offset, 0, 0) looking along +z at depth rising linearly from `near` (top) to `far` (bottom)."""
    depth = np.repeat(np.linspace(near, far, 120, dtype=np.float32)[:, None], 160, axis=1)
    viewmat = np.eye(4)
    viewmat[0, 3] = -x_offset
    return DepthFrame(depth=depth, K=K_HALF, viewmat=viewmat)


def frames_of(near: float, far: float, n: int = 4):
    return [ramp_frame(near, far, x_offset=0.5 * i) for i in range(n)]


def extent(frames) -> float:
    pts = np.concatenate([f.backproject(np.inf) for f in frames])
    return float(np.max(np.percentile(pts, 99.5, axis=0) - np.percentile(pts, 0.5, axis=0)))


def test_a_room_keeps_one_centimetre_voxels_and_a_short_truncation():
    # the small indoor scene's rendered depth range (1.8 - 5.9 m at the training resolution)
    room = frames_of(1.8, 5.9)
    trunc = default_depth_trunc(room)
    assert 5.9 < trunc <= 1.1 * 5.9 + 1e-6
    assert default_voxel_size(extent(room)) == pytest.approx(0.01)


def test_a_far_range_depth_set_gives_a_larger_truncation_and_voxel():
    room, block = frames_of(1.8, 5.9), frames_of(4.3, 36.0)
    assert default_depth_trunc(block) > 36.0 > 4 * default_depth_trunc(room)
    voxel = default_voxel_size(extent(block))
    assert voxel > 0.02 > default_voxel_size(extent(room))
    assert voxel == pytest.approx(extent(block) / 1024)


def test_finer_views_of_the_same_block_keep_its_voxel():
    # 4x the focal length (a pixel a quarter the size on the surface) of the same depth range: the voxel follows
    # the scene box, not the pixels (half a pixel's footprint, 1.2 cm on urban-full, gave a mesh whose plane fits
    # did not finish), so the mesh size stays bounded by 1024 voxels across
    coarse = frames_of(4.3, 36.0)
    fine = [DepthFrame(depth=f.depth, K=K_HALF * np.array([[4.0], [4.0], [1.0]]), viewmat=f.viewmat) for f in coarse]
    auto_coarse = resolve_fusion_settings(coarse, None, None)["voxel_size"][0]
    auto_fine = resolve_fusion_settings(fine, None, None)["voxel_size"][0]
    assert auto_fine == pytest.approx(extent(fine) / 1024, rel=0.05)
    assert auto_coarse == pytest.approx(extent(coarse) / 1024, rel=0.05)
    half_fine_pixel = np.median(np.linspace(4.3, 36.0, 120)) / (4 * 114.25) / 2
    assert auto_fine > 1.3 * half_fine_pixel


def test_explicit_values_win_and_are_named_as_the_source():
    block = frames_of(4.3, 36.0)
    auto = resolve_fusion_settings(block, None, None)
    assert auto["voxel_size"][0] > 0.02 and auto["depth_trunc"][0] > 36.0
    assert "percentile" in auto["depth_trunc"][1] and "/ 1024" in auto["voxel_size"][1]
    given = resolve_fusion_settings(block, 0.05, 12.0)
    assert given == {"depth_trunc": (12.0, "--depth-trunc"), "voxel_size": (0.05, "--voxel-size")}


def test_sky_pixels_outside_the_sfm_box_are_not_fused():
    frame = ramp_frame(5.0, 20.0)
    depth = frame.depth.copy()
    depth[:40] = 400.0  # the top third: what the model paints the sky with, far behind the block
    depth[40:45, :10] = 0.0  # already invalid (low accumulation)
    frame = DepthFrame(depth=depth, K=K_HALF, viewmat=frame.viewmat)
    # SfM points only on the block (z 5 - 21 m in front of the camera, as wide as the view), the camera at the origin
    rng = np.random.default_rng(0)
    points = rng.uniform([-16, -12, 5], [16, 12, 21], size=(2000, 3))
    box = sfm_scene_box(points, np.zeros((1, 3)))
    kept, removed = exclude_outside_box(frame, box)
    assert removed == 40 * 160
    assert np.all(kept.depth[:40] == 0) and np.all(kept.depth[40:45, :10] == 0)
    assert np.array_equal(kept.depth[45:], depth[45:])
    assert frame.depth[0, 0] == 400.0  # the input frame is left as it was
    # with the sky gone the truncation follows the block, not the sky
    assert default_depth_trunc([kept]) < 23.0 < 400.0 < default_depth_trunc([frame])


def test_scene_box_margin_follows_the_scene_size():
    small = sfm_scene_box(np.array([[0, 0, 0], [4, 3, 2.5]] * 200, dtype=float), np.zeros((0, 3)))
    assert np.allclose(small.lo, [-0.5, -0.5, -0.5]) and np.allclose(small.hi, [4.5, 3.5, 3.0])
    big = sfm_scene_box(np.array([[-24, -24, 0], [24, 24, 11]] * 200, dtype=float), np.array([[0, 0, 30.0]]))
    assert np.allclose(big.lo, [-26.4, -26.4, -2.4]) and np.allclose(big.hi, [26.4, 26.4, 32.4])  # 5 % of 48 m
    assert big.contains(np.array([[0, 0, 31.0], [0, 0, 33.0]])).tolist() == [True, False]


def test_scene_box_takes_the_depth_priors_where_sfm_has_no_points():
    """A room whose SfM points lie on the floor and furniture (a bare ceiling gets next to none) and whose aligned
    depth priors see the 2.95 m ceiling: the box of both reaches it, the SfM box alone ends far below."""
    rng = np.random.default_rng(0)
    sfm = np.concatenate([rng.uniform([-3, -3, 0], [3, 3, 0.01], (300, 3)), rng.uniform([-1, -1, 0], [1, 1, 0.9], (200, 3))])
    ceiling = rng.uniform([-3, -3, 2.95], [3, 3, 2.96], (400, 3))
    cameras = rng.uniform([-1, -1, 1.4], [1, 1, 1.6], (20, 3))
    sfm_only = input_scene_box(sfm, None, cameras)
    assert sfm_only.hi[2] < 2.5 and not sfm_only.contains(ceiling).any()
    both = input_scene_box(sfm, ceiling, cameras)
    assert both.hi[2] > 2.95 and both.contains(ceiling).mean() > 0.99
    assert np.allclose(input_scene_box(sfm, np.zeros((0, 3)), cameras).hi, sfm_only.hi)


def test_crop_margin_follows_the_scene_size():
    assert default_crop_margin(4.0) == pytest.approx(0.5)  # a room keeps the floor of 0.5
    assert default_crop_margin(6.5) == pytest.approx(0.65)
    assert default_crop_margin(30.4) == pytest.approx(3.04)  # a city block: the outer buildings' far ends stay in
    with pytest.raises(ValueError, match="non-negative"):
        default_crop_margin(-1.0)


def test_bad_inputs_are_named():
    with pytest.raises(ExportSettingsError, match="--voxel-size must be positive, got 0"):
        check_positive(voxel_size=0.0)
    with pytest.raises(ExportSettingsError, match="--depth-trunc must be positive"):
        resolve_fusion_settings(frames_of(1.0, 2.0), None, -1.0)
    empty = [DepthFrame(depth=np.zeros((120, 160), np.float32), K=K_HALF, viewmat=np.eye(4))]
    with pytest.raises(ExportSettingsError, match="no rendered pixel has a valid depth"):
        resolve_fusion_settings(empty, None, None)
    with pytest.raises(ExportSettingsError, match="within --depth-trunc 1.0"):
        resolve_fusion_settings(frames_of(3.0, 4.0), None, 1.0)
    with pytest.raises(ValueError, match="at least one finite SfM point"):
        sfm_scene_box(np.full((3, 3), np.nan), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="scene box side must be positive"):
        default_voxel_size(0.0)
    assert isinstance(SceneBox(np.zeros(3), np.ones(3)).largest_side, float)


def test_sky_surfels_inside_the_box_are_dropped_by_the_surface_support_rule():
    from scipy.spatial import cKDTree

    from atlasgs_ns.export.scene_defaults import exclude_unsupported, support_radius

    # a facade 12 m ahead (rows 60..119) and, above it, the sky painted by surfels 15 m away (rows 0..59):
    # both inside the box, but only the facade has SfM / depth-prior points on it
    depth = np.full((120, 160), 12.0, np.float32)
    depth[:60] = 15.0
    frame = DepthFrame(depth=depth, K=K_HALF, viewmat=np.eye(4))
    facade = frame.backproject(np.inf)[60 * 160:][::7]  # a sparse sample of the facade's own points
    spread = np.random.default_rng(0).uniform([-20, -15, 0], [20, 15, 20], size=(2000, 3))
    box = sfm_scene_box(spread, np.zeros((1, 3)))
    assert box.contains(frame.backproject(np.inf)).all()  # the box rule alone keeps the sky
    radius = support_radius(box)
    assert radius == pytest.approx(box.largest_side / 64)
    kept, removed = exclude_unsupported(frame, cKDTree(facade), radius)
    assert removed == 60 * 160
    assert np.all(kept.depth[:60] == 0) and np.all(kept.depth[60:] == 12.0)
    with pytest.raises(ValueError, match="support radius must be positive"):
        exclude_unsupported(frame, cKDTree(facade), 0.0)


def test_backproject_every_is_the_strided_full_backprojection():
    """DepthFrame.backproject(t, every) back-projects only the pixels robust_depth_box keeps: the same points as
    backproject(t)[::every] (invalid and beyond-truncation pixels skipped first)."""
    from atlasgs_ns.fusion.frames import DepthFrame

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 6.0, (30, 40)).astype(np.float32)
    depth[rng.random((30, 40)) < 0.3] = 0.0
    depth[0, :5] = np.nan
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    viewmat = np.eye(4)
    viewmat[:3, :3], viewmat[:3, 3] = rotation * np.sign(np.linalg.det(rotation)), [0.3, -1.0, 2.0]
    frame = DepthFrame(depth=depth, K=np.array([[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]]), viewmat=viewmat)
    for every in (1, 3, 16):
        assert np.array_equal(frame.backproject(5.0, every), frame.backproject(5.0)[::every])
    assert len(frame.backproject(5.0, 16)) == -(-len(frame.backproject(5.0)) // 16)
    with pytest.raises(ValueError):
        frame.backproject(5.0, 0)


def test_exclude_points_rejects_the_backprojected_points_of_the_valid_pixels():
    """exclude_points hands `reject` the frame's backproject(inf) points, in np.nonzero's pixel order, and zeroes
    exactly the pixels it rejects."""
    from atlasgs_ns.export.scene_defaults import SceneBox, exclude_outside_box
    from atlasgs_ns.fusion.frames import DepthFrame

    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 6.0, (20, 30)).astype(np.float32)
    depth[rng.random((20, 30)) < 0.2] = 0.0
    frame = DepthFrame(depth=depth, K=np.array([[25.0, 0, 15], [0, 25.0, 10], [0, 0, 1]]), viewmat=np.eye(4))
    box = SceneBox(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 4.0]))
    kept, removed = exclude_outside_box(frame, box)
    points = frame.backproject(np.inf)
    outside = ~box.contains(points)
    rows, cols = np.nonzero(frame.clean_depth(np.inf) > 0)
    expected = frame.clean_depth(np.inf)
    expected[rows[outside], cols[outside]] = 0.0
    assert removed == int(outside.sum()) > 0 and np.array_equal(kept.depth, expected)


def test_the_voxel_default_and_the_crop_box_share_one_depth_box(monkeypatch):
    """memoised_depth_box computes robust_depth_box once per depth_trunc; resolve_fusion_settings takes it, so the
    exporter's crop box reuses the box the voxel default needed, with the same values."""
    import atlasgs_ns.export.mesh_export as mesh_export
    from atlasgs_ns.fusion.tsdf_torch import robust_depth_box

    rng = np.random.default_rng(2)
    frames = [DepthFrame(depth=rng.uniform(1.0, 3.0, (12, 16)).astype(np.float32),
                         K=np.array([[10.0, 0, 8], [0, 10.0, 6], [0, 0, 1]]), viewmat=np.eye(4)) for _ in range(3)]
    calls = []
    monkeypatch.setattr(mesh_export, "robust_depth_box", lambda *a: calls.append(a[1]) or robust_depth_box(*a))
    box = mesh_export.memoised_depth_box(frames)
    settings = resolve_fusion_settings(frames, None, None, box)
    trunc = settings["depth_trunc"][0]
    lo, hi = box(trunc)
    assert calls == [trunc]
    expected = robust_depth_box(frames, trunc, 0.0)
    assert np.array_equal(lo, expected[0]) and np.array_equal(hi, expected[1])
    assert resolve_fusion_settings(frames, None, None) == settings
