"""Tiny, valid contract scenes for tests (a few milliseconds each; the full generator is atlasgs_ns.synth).

The scene is a box room x in [-2, 2], y in [-2, 2], z in [0, 2.5] (metres) with a cabinet
(class "other") against the +y wall. Cameras stand near y = -1 at eye height and look at that wall,
so every image shows floor, wall, ceiling and cabinet. Every map is rendered exactly by ray casting:
semantics are the true classes, depth priors an affine transform of the true z-depth (per-image scale
and shift) and normal priors the true camera-frame normals. SfM points are surface hits seen by at
least two cameras (depth-tested), with keypoints at their exact projections (COLMAP pixel convention).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Tuple, Union

import cv2
import numpy as np
import pycolmap

from atlasgs_ns.data.contract import IGNORE_LABEL, encode_normal_png

ROOM_MIN = np.array([-2.0, -2.0, 0.0])
ROOM_MAX = np.array([2.0, 2.0, 2.5])
CABINET_MIN = np.array([-0.6, 1.4, 0.0])
CABINET_MAX = np.array([0.6, 2.0, 0.9])
CLASS_OTHER, CLASS_WALL, CLASS_FLOOR, CLASS_CEILING = 0, 1, 2, 3
BASE_COLOURS = np.array([[180, 60, 40], [200, 200, 190], [120, 90, 60], [235, 235, 240]], dtype=np.float64)


def camera_poses(n_images: int) -> Tuple[np.ndarray, np.ndarray]:
    """World->camera rotations [N, 3, 3] and translations [N, 3] (OpenCV axes) looking along +y."""
    # camera axes in world coordinates for yaw 0: x right = +x, y down = -z, z forward = +y
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]).T  # columns: camera axes
    rotations, translations = [], []
    for i in range(n_images):
        s = i / max(n_images - 1, 1)
        yaw = np.radians(-12.0 + 24.0 * s)
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        cam_to_world = rz @ base
        centre = np.array([-0.8 + 1.6 * s, -1.0 + 0.2 * np.sin(3.0 * i), 1.25 + 0.1 * np.cos(2.0 * i)])
        rotation = cam_to_world.T
        rotations.append(rotation)
        translations.append(-rotation @ centre)
    return np.stack(rotations), np.stack(translations)


def intrinsics(hw: Tuple[int, int]) -> np.ndarray:
    height, width = hw
    focal = 0.5 * width  # 90 degree horizontal field of view
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def _slab_hit(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray, inside: bool):
    """Ray/box intersection for rays [N, 3]: (t [N], axis [N], positive side [N]) of the exit face
    (origin inside the box) or entry face (outside; t = inf when missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (lo - origin) / dirs
        t_hi = (hi - origin) / dirs
    t_near, t_far = np.minimum(t_lo, t_hi), np.maximum(t_lo, t_hi)
    if inside:
        axis = np.argmin(t_far, 1)
        t = t_far[np.arange(len(dirs)), axis]
        positive = dirs[np.arange(len(dirs)), axis] > 0
        return t, axis, positive
    axis = np.argmax(t_near, 1)
    t = t_near[np.arange(len(dirs)), axis]
    hit = (t <= t_far.min(1)) & (t > 1e-9)
    positive = dirs[np.arange(len(dirs)), axis] < 0  # entered through the face whose normal points to +axis
    return np.where(hit, t, np.inf), axis, positive


def render(rotation: np.ndarray, translation: np.ndarray, K: np.ndarray, hw: Tuple[int, int]):
    """Exact labels uint8 [H, W], z-depth float64 [H, W], camera-frame normals [H, W, 3], world hits [H, W, 3]."""
    height, width = hw
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], -1).reshape(-1, 3)
    origin = -rotation.T @ translation
    dirs = rays_cam @ rotation  # camera -> world (rows times R = R^T applied), z-component in camera is 1
    t_room, axis_room, pos_room = _slab_hit(origin, dirs, ROOM_MIN, ROOM_MAX, inside=True)
    t_cab, axis_cab, pos_cab = _slab_hit(origin, dirs, CABINET_MIN, CABINET_MAX, inside=False)
    on_cabinet = t_cab < t_room
    t = np.where(on_cabinet, t_cab, t_room)
    axis = np.where(on_cabinet, axis_cab, axis_room)
    # room faces: the inward normal points against the exit direction; cabinet faces point outward
    sign = np.where(on_cabinet, np.where(pos_cab, 1.0, -1.0), np.where(pos_room, -1.0, 1.0))
    normals_world = np.zeros_like(dirs)
    normals_world[np.arange(len(dirs)), axis] = sign
    labels = np.where(on_cabinet, CLASS_OTHER,
                      np.where(axis == 2, np.where(pos_room, CLASS_CEILING, CLASS_FLOOR), CLASS_WALL))
    hits = origin + t[:, None] * dirs
    normals_cam = normals_world @ rotation.T
    return (labels.reshape(hw).astype(np.uint8), t.reshape(hw), normals_cam.reshape(height, width, 3),
            hits.reshape(height, width, 3))


def _texture(hits: np.ndarray, labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uint8 RGB [H, W, 3]: class colour times a world-anchored pattern, plus a little noise."""
    pattern = 0.75 + 0.25 * np.sin(7.0 * hits[..., 0]) * np.cos(5.0 * hits[..., 1] + 3.0 * hits[..., 2])
    rgb = BASE_COLOURS[labels] * pattern[..., None] + rng.normal(0.0, 4.0, hits.shape)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _build_reconstruction(rotations, translations, K, hw, depths, hits, rng, points_stride: int = 4):
    height, width = hw
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=width, height=height,
                             params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    rec.add_camera_with_trivial_rig(camera)

    # candidate points: surface hits on a jittered pixel grid of every camera
    candidates = [hits[i][points_stride // 2::points_stride, points_stride // 2::points_stride].reshape(-1, 3)
                  for i in range(len(rotations))]
    points = np.concatenate(candidates)
    points = points + rng.normal(0.0, 1e-4, points.shape)  # stay on the surface within depth-test tolerance

    keypoints = [[] for _ in rotations]
    tracks = []
    for p in points:
        track = []
        for i, (R, t) in enumerate(zip(rotations, translations)):
            pc = R @ p + t
            if pc[2] <= 1e-6:
                continue
            u, v = K[0, 0] * pc[0] / pc[2] + K[0, 2], K[1, 1] * pc[1] / pc[2] + K[1, 2]
            if not (0.0 <= u < width and 0.0 <= v < height):
                continue
            if abs(depths[i][int(v), int(u)] - pc[2]) > 0.02 * pc[2]:
                continue  # occluded (or on a depth edge)
            track.append((i, (u, v)))
        if len(track) >= 2:
            elements = []
            for i, uv in track:
                elements.append((i, len(keypoints[i])))
                keypoints[i].append(uv)
            tracks.append((p, elements))

    for i, (R, t) in enumerate(zip(rotations, translations)):
        observed = np.array(keypoints[i], dtype=np.float64).reshape(-1, 2)
        unmatched = rng.uniform([0, 0], [width, height], (3, 2))  # keypoints without a 3D point, as in real SfM
        xy = np.concatenate([observed, unmatched])
        image = pycolmap.Image(name=f"img_{i:03d}.png", keypoints=xy, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    for p, elements in tracks:
        point_id = rec.add_point3D(p, pycolmap.Track(), np.array([128, 128, 128], dtype=np.uint8))
        for i, idx in elements:
            rec.add_observation(point_id, pycolmap.TrackElement(i + 1, idx))
    return rec


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: cv2.imwrite failed")


def write_tiny_scene(
    root: Path,
    n_images: int = 4,
    hw: Tuple[int, int] = (24, 32),
    *,
    semantics: Optional[str] = "png",
    depth: Union[bool, str] = True,
    normals: Union[bool, str] = True,
    text_model: bool = False,
    colmap_layout: bool = False,
    depth_kind: str = "depth",
    scene_kind: str = "indoor",
    scene_json: bool = True,
    seed: int = 0,
) -> Path:
    """Writes a valid contract scene into `root` (created; must be absent or empty) and returns it.

    semantics: "png" (labels), "npy"/"npz" (soft probabilities) or None (folder absent).
    depth / normals: True (= "npy"), "npy", "npz", normals also "png"; False leaves the folder out.
    text_model writes sparse/0 as .txt instead of .bin; colmap_layout puts it in colmap/sparse/0.
    """
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root}: not empty, refusing to write a scene into it")
    if n_images < 2:
        raise ValueError("n_images must be >= 2 (SfM tracks need two views)")
    rng = np.random.default_rng(seed)
    K = intrinsics(hw)
    rotations, translations = camera_poses(n_images)
    renders = [render(R, t, K, hw) for R, t in zip(rotations, translations)]
    labels, depths, normal_maps, hits = (list(x) for x in zip(*renders))

    (root / "images").mkdir(parents=True, exist_ok=True)
    stems = [f"img_{i:03d}" for i in range(n_images)]
    for stem, hit, label in zip(stems, hits, labels):
        _write_rgb(root / "images" / f"{stem}.png", _texture(hit, label, rng))

    rec = _build_reconstruction(rotations, translations, K, hw, depths, hits, rng)
    sparse_dir = root / ("colmap/sparse/0" if colmap_layout else "sparse/0")
    sparse_dir.mkdir(parents=True)
    (rec.write_text if text_model else rec.write_binary)(str(sparse_dir))

    if semantics is not None:
        folder = root / "semantics"
        folder.mkdir()
        for stem, label in zip(stems, labels):
            if semantics == "png":
                label = label.copy()
                label[:2, :2] = IGNORE_LABEL  # a few ignore pixels, as real pseudo-labels have
                cv2.imwrite(str(folder / f"{stem}.png"), label)
            elif semantics in ("npy", "npz"):
                probs = np.full(label.shape + (4,), 0.05, dtype=np.float32)
                np.put_along_axis(probs, label[..., None].astype(np.int64), 0.85, axis=-1)
                _save_array(folder / f"{stem}.{semantics}", probs)
            else:
                raise ValueError(f"semantics must be 'png', 'npy', 'npz' or None, got {semantics!r}")

    if depth:
        fmt = "npy" if depth is True else depth
        folder = root / "depth_priors"
        folder.mkdir()
        for stem, z in zip(stems, depths):
            scale, shift = rng.uniform(0.5, 2.0), rng.uniform(0.0, 0.5)
            x = 1.0 / z if depth_kind == "disparity" else z
            _save_array(folder / f"{stem}.{fmt}", (scale * x + shift).astype(np.float32))

    if normals:
        fmt = "npy" if normals is True else normals
        folder = root / "normal_priors"
        folder.mkdir()
        for stem, n in zip(stems, normal_maps):
            if fmt == "png":
                _write_rgb(folder / f"{stem}.png", encode_normal_png(n))
            else:
                _save_array(folder / f"{stem}.{fmt}", n.astype(np.float32))

    if scene_json:
        meta = {"kind": scene_kind, "units": "meters", "depth_prior": depth_kind}
        (root / "scene.json").write_text(json.dumps(meta, indent=2) + "\n")
    return root


def _save_array(path: Path, array: np.ndarray) -> None:
    if path.suffix == ".npz":
        np.savez_compressed(path, data=array)
    elif path.suffix == ".npy":
        np.save(path, array)
    else:
        raise ValueError(f"{path}: expected .npy or .npz")
