"""Convert a real RGB-D capture with known poses into a contract scene (images, sparse/0, priors, pseudo-labels,
scene.json, gt/), so the method is scored on sensor data rather than on scenes the project made.

Input: a folder in the 7-Scenes / 3DMatch frame layout: camera-intrinsics.txt (3x3), and per frame
frame-NNNNNN.color.jpg|png, frame-NNNNNN.depth.png (uint16 millimetres, 0 or 65535 = no depth) and
frame-NNNNNN.pose.txt (4x4 camera-to-world, OpenCV axes, metres). The colour camera is taken to sit at the depth
camera's pose, with its own intrinsics where `--color-intrinsics` gives them.

Output, from every `stride`-th frame resized to width x height:
- images/ (PNG) and sparse/0: the given poses (world->camera) and SfM points that COLMAP triangulates from SIFT
  matches between covisible frames with those poses held fixed (`atlasgs_ns.synth.sfm`);
- gt/mesh.ply: the sensor depth of every `gt_stride`-th frame (default all) at full resolution fused by the project's
  TSDF (`atlasgs_ns.fusion`), with gt/face_labels.npy and gt/planes.json from `real_labels.label_structure`;
- gt/depth/, gt/semantics/: that mesh rendered into each view (z-depth, labels; 255 where it is not hit);
- depth_priors/, normal_priors/, semantics/: the rendered depth, normals and labels passed through the synthetic
  generator's error model (`atlasgs_ns.synth.priors`: per-image scale and shift with a smooth warp; smooth and
  per-pixel normal errors; label boundary jitter and wrong-class blobs);
- scene.json: kind indoor, metres, and a "real_capture" record of the source, the settings and the SfM points per
  class.

Fetch a capture (nothing fetched is committed; the copy lives outside the repository), e.g. the 1000 frames of a
7-Scenes kitchen that andyzeng/tsdf-fusion-python ships in its data/ folder:

    fetch github:andyzeng/tsdf-fusion-python            # the `fetch` tool: a bare mirror under /work/.mirror/
    mkdir -p /work/runs/real_src/tsdf_fusion_python
    git --git-dir=/work/.mirror/andyzeng+tsdf-fusion-python/repo archive HEAD data \\
        | tar -x -C /work/runs/real_src/tsdf_fusion_python

Convert it:

    OMP_NUM_THREADS=1 python benchmarks/real_capture.py /work/runs/real_src/tsdf_fusion_python/data \\
        /work/runs/shared/real/kitchen_7scenes --stride 10 --width 320 --height 240 \\
        --color-intrinsics 525 525 320 240 [--source-json SOURCE.json]
    atlasgs-check-data /work/runs/shared/real/kitchen_7scenes

(camera-intrinsics.txt there is the depth camera's, focal 585; 7-Scenes' colour images have focal 525.)
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

import cv2
import numpy as np
from jaxtyping import Float

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from atlasgs_ns.fusion import DepthFrame, TriangleMesh, fuse_tsdf, write_mesh  # noqa: E402
from atlasgs_ns.synth.make_scene import move_into_place  # noqa: E402
from atlasgs_ns.synth.priors import (  # noqa: E402
    IGNORE_LABEL, PriorErrorModel, depth_prior, normal_prior, pseudo_labels)
from atlasgs_ns.synth.sfm import covisible_pairs, triangulate_known_poses  # noqa: E402
from atlasgs_ns.synth.writer import write_json, write_png_gray, write_png_rgb  # noqa: E402
from benchmarks.real_labels import METHOD, StructureSettings, face_geometry, label_structure  # noqa: E402

CLASS_NAMES = ("other", "wall", "floor", "ceiling")
INVALID_DEPTH = (0, 65535)


@dataclass(frozen=True)
class ConvertSettings:
    """Every setting of the conversion (recorded in scene.json)."""

    stride: int = 10  # every stride-th frame becomes a view
    first: int = 0  # index of the first frame used
    max_views: Optional[int] = None
    width: int = 320
    height: int = 240
    gt_stride: int = 1  # every gt_stride-th frame is fused into the reference mesh
    voxel_size: float = 0.01  # metres, reference mesh TSDF
    max_depth: float = 4.0  # metres: sensor depth beyond this is dropped
    depth_scale: float = 1000.0  # sensor units per metre
    color_intrinsics: Optional[tuple] = None  # (fx, fy, cx, cy) of the colour images at source size; None: the depth's
    min_cluster_triangles: int = 500  # smaller connected components of the reference mesh are dropped
    seed: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class SourceFrame:
    index: int
    color: Path
    depth: Path
    world_from_cam: np.ndarray  # [4, 4]


def read_source(src: Path) -> tuple[np.ndarray, List[SourceFrame]]:
    """Intrinsics K [3, 3] (source resolution) and the frames of a 7-Scenes-layout folder, in index order."""
    src = Path(src)
    intrinsics = src / "camera-intrinsics.txt"
    if not intrinsics.is_file():
        raise FileNotFoundError(f"{intrinsics}: missing; expected the 7-Scenes / 3DMatch frame layout")
    K = np.loadtxt(intrinsics).reshape(3, 3)
    frames = []
    for pose in sorted(src.glob("frame-*.pose.txt")):
        match = re.fullmatch(r"frame-(\d+)\.pose\.txt", pose.name)
        if match is None:
            continue
        stem = pose.name[: -len(".pose.txt")]
        colors = [src / f"{stem}.color.{ext}" for ext in ("jpg", "png")]
        color = next((path for path in colors if path.is_file()), None)
        depth = src / f"{stem}.depth.png"
        if color is None or not depth.is_file():
            raise FileNotFoundError(f"{src}: {stem} has a pose but no colour image or no depth.png")
        world_from_cam = np.loadtxt(pose).reshape(4, 4)
        if not np.all(np.isfinite(world_from_cam)):
            continue  # 7-Scenes marks lost tracking with non-finite poses
        frames.append(SourceFrame(int(match.group(1)), color, depth, world_from_cam))
    if not frames:
        raise FileNotFoundError(f"{src}: no frame-*.pose.txt")
    return K, frames


def read_depth(path: Path, depth_scale: float, max_depth: float) -> np.ndarray:
    """float32 [H, W] metres, 0 where the sensor gave none or beyond max_depth."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise OSError(f"{path}: not a single-channel depth PNG")
    depth = raw.astype(np.float32) / depth_scale
    depth[np.isin(raw, INVALID_DEPTH) | (depth > max_depth)] = 0.0
    return depth


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise OSError(f"{path}: not an image")
    return bgr[..., ::-1]


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the image resized by (sx, sy), pixel centres at +0.5 (u' = sx u)."""
    out = K.astype(np.float64).copy()
    out[0] *= sx
    out[1] *= sy
    return out


class _LazyDepthFrames(Sequence):
    """The source frames as DepthFrames, read on access (a thousand full frames do not fit in memory)."""

    def __init__(self, frames: List[SourceFrame], K: np.ndarray, s: ConvertSettings):
        self.frames, self.K, self.s = frames, K, s

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        f = self.frames[i]
        return DepthFrame(read_depth(f.depth, self.s.depth_scale, self.s.max_depth), self.K,
                          np.linalg.inv(f.world_from_cam))


def fuse_reference(frames: List[SourceFrame], K: np.ndarray, s: ConvertSettings) -> TriangleMesh:
    """The reference mesh: TSDF of the sensor depth of every gt_stride-th frame, small pieces dropped."""
    mesh = fuse_tsdf(_LazyDepthFrames(frames[:: s.gt_stride], K, s), voxel_size=s.voxel_size,
                     depth_trunc=s.max_depth, backend="auto", device="cpu",
                     min_cluster_triangles=s.min_cluster_triangles, progress=False)
    if mesh.is_empty():
        raise RuntimeError("the sensor depth fused into an empty mesh")
    return mesh


@dataclass
class RenderedView:
    depth: np.ndarray  # float32 [H, W] z-depth, 0 = no hit
    normals: np.ndarray  # float32 [H, W, 3] unit, camera frame, facing the camera; 0 = no hit
    faces: np.ndarray  # int64 [H, W] face index, -1 = no hit


class MeshRenderer:
    """Ray casts a mesh (open3d RaycastingScene) into pinhole views; pixel centres at +0.5."""

    def __init__(self, mesh: TriangleMesh):
        import open3d as o3d

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.faces.astype(np.uint32)))

    def render(self, K: np.ndarray, cam_from_world: Float[np.ndarray, "4 4"], width: int, height: int) -> RenderedView:
        import open3d as o3d

        jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        dirs_cam = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj)], -1)  # z = 1
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        origin = -R.T @ t
        dirs = dirs_cam @ R  # R^T d, row-wise
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], -1).reshape(-1, 6).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hit["t_hit"].numpy().reshape(height, width)
        faces = hit["primitive_ids"].numpy().astype(np.int64).reshape(height, width)
        ok = np.isfinite(t_hit)
        faces[~ok] = -1
        depth = np.where(ok, t_hit, 0.0).astype(np.float32)  # the ray's z step is 1, so t is the z-depth
        n_world = hit["primitive_normals"].numpy().reshape(height, width, 3).astype(np.float64)
        n_cam = n_world @ R.T
        flip = np.sum(n_cam * dirs_cam, -1, keepdims=True) > 0
        n_cam = np.where(flip, -n_cam, n_cam)
        n_cam /= np.maximum(np.linalg.norm(n_cam, axis=-1, keepdims=True), 1e-12)
        normals = np.where(ok[..., None], n_cam, 0.0).astype(np.float32)
        return RenderedView(depth, normals, faces)

    def closest_faces(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Face index [P] and distance [P] of the mesh point closest to each of points [P, 3]."""
        import open3d as o3d

        if len(points) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        q = o3d.core.Tensor(points.astype(np.float32))
        closest = self.scene.compute_closest_points(q)
        ids = closest["primitive_ids"].numpy().astype(np.int64)
        dist = np.linalg.norm(closest["points"].numpy() - points, axis=1)
        return ids, dist


def select_views(frames: List[SourceFrame], s: ConvertSettings) -> List[SourceFrame]:
    chosen = [f for f in frames if f.index >= s.first][:: s.stride]
    return chosen if s.max_views is None else chosen[: s.max_views]


def convert(src: Path, out_dir: Path, settings: ConvertSettings = ConvertSettings(),
            structure: StructureSettings = StructureSettings(), error_model: PriorErrorModel = PriorErrorModel(),
            overwrite: bool = False, source_record: Optional[dict] = None) -> dict:
    """Write the scene (module docstring) into out_dir, built in a temp folder beside it; returns its summary."""
    s, t_start, timings = settings, time.perf_counter(), {}
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} exists and is not empty; pass --overwrite to replace it")
    K_src, frames = read_source(src)
    views = select_views(frames, s)
    if len(views) < 3:
        raise ValueError(f"{src}: {len(views)} views after --first {s.first} --stride {s.stride}; need at least 3")
    w_src, h_src = cv2.imread(str(views[0].color)).shape[1::-1]
    if s.color_intrinsics is None:
        K_color = K_src
    else:
        fx, fy, cx, cy = s.color_intrinsics
        K_color = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    K = scaled_intrinsics(K_color, s.width / w_src, s.height / h_src)

    t0 = time.perf_counter()
    mesh = fuse_reference(frames, K_src, s)
    timings["reference_tsdf_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    world_from_cams = np.stack([f.world_from_cam for f in frames])
    labels = label_structure(mesh, world_from_cams, structure)
    timings["labels_s"] = time.perf_counter() - t0

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
    try:
        for sub in ("images", "semantics", "depth_priors", "normal_priors", "gt/depth", "gt/semantics", "sparse/0"):
            (tmp / sub).mkdir(parents=True)
        renderer = MeshRenderer(mesh)
        stems = [f"frame_{v.index:06d}" for v in views]
        cams_from_world = [np.linalg.inv(v.world_from_cam) for v in views]
        depths, prior_params = [], {}
        t0 = time.perf_counter()
        for i, (stem, view) in enumerate(zip(stems, views)):
            rgb = cv2.resize(read_rgb(view.color), (s.width, s.height), interpolation=cv2.INTER_AREA)
            rendered = renderer.render(K, cams_from_world[i], s.width, s.height)
            true_labels = np.where(rendered.faces >= 0, labels.face_labels[np.maximum(rendered.faces, 0)],
                                   IGNORE_LABEL).astype(np.uint8)
            rng = np.random.default_rng([s.seed, i])
            prior, params = depth_prior(rendered.depth, rng, error_model, disparity=False)
            prior_params[stem] = params
            write_png_rgb(tmp / "images" / f"{stem}.png", rgb)
            np.save(tmp / "depth_priors" / f"{stem}.npy", prior)
            np.save(tmp / "normal_priors" / f"{stem}.npy", normal_prior(rendered.normals, K, rng, error_model))
            write_png_gray(tmp / "semantics" / f"{stem}.png", pseudo_labels(true_labels, rng, error_model))
            np.save(tmp / "gt/depth" / f"{stem}.npy", rendered.depth)
            write_png_gray(tmp / "gt/semantics" / f"{stem}.png", true_labels)
            depths.append(rendered.depth)
        timings["views_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        names = [f"{stem}.png" for stem in stems]
        pairs = covisible_pairs(depths, K, cams_from_world, names)
        work = tmp / "_sfm_work"
        work.mkdir()
        sfm = triangulate_known_poses(tmp / "images", dict(zip(names, cams_from_world)), K, work, pairs,
                                      num_threads=1, seed=s.seed)
        sfm.reconstruction.write_binary(str(tmp / "sparse/0"))
        shutil.rmtree(work)
        timings["sfm_s"] = time.perf_counter() - t0

        points = np.array([p.xyz for p in sfm.reconstruction.points3D.values()]).reshape(-1, 3)
        if len(points) == 0:
            raise RuntimeError(f"COLMAP triangulated no point from {sfm.num_verified_pairs} verified pairs of "
                               f"{len(pairs)} covisible ones; the poses may not match the images")
        ids, dist = renderer.closest_faces(points)
        point_labels = labels.face_labels[ids] if len(ids) else np.zeros(0, np.uint8)
        per_class = {name: int((point_labels == c).sum()) for c, name in enumerate(CLASS_NAMES)}
        face_area = face_geometry(mesh)[2]
        area = {name: round(float(face_area[labels.face_labels == c].sum()), 3) for c, name in enumerate(CLASS_NAMES)}
        points_per_view = _points_per_view(sfm.reconstruction, names)
        write_mesh(tmp / "gt" / "mesh.ply", mesh)
        np.save(tmp / "gt" / "face_labels.npy", labels.face_labels)
        write_json(tmp / "gt" / "planes.json", labels.planes_record())
        write_json(tmp / "gt" / "depth_prior_params.json", prior_params)
        summary = {
            "views": len(views),
            "width": s.width,
            "height": s.height,
            "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
            "reference_frames": len(frames[:: s.gt_stride]),
            "reference_faces": int(mesh.num_faces),
            "class_area_m2": area,
            "sfm_points": int(len(points)),
            "sfm_points_per_class": per_class,
            "sfm_distance_to_reference_cm": _percentiles_cm(dist),
            "views_with_fewer_than_10_points": int(sum(n < 10 for n in points_per_view)),
            "covisible_pairs": len(pairs),
            "verified_pairs": int(sfm.num_verified_pairs),
            "gravity_source": "floor plane of the reference mesh",
            "gravity": labels.up.tolist(),
            "gravity_to_camera_up_deg": round(labels.camera_up_angle_deg, 2),
            "floor_height": labels.floor_height,
            "ceiling_height": labels.ceiling_height,
            "walls": len(labels.walls),
            "timings": {k: round(v, 1) for k, v in timings.items()},
        }
        write_json(tmp / "scene.json", _scene_json(s, structure, error_model, summary, source_record))
        move_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary["seconds"] = round(time.perf_counter() - t_start, 1)
    return summary


def _percentiles_cm(dist: np.ndarray) -> dict:
    if len(dist) == 0:
        return {}
    p50, p90 = np.percentile(dist, [50, 90])
    return {"median": round(100 * float(p50), 2), "p90": round(100 * float(p90), 2)}


def _points_per_view(rec, names: List[str]) -> List[int]:
    counts = {image.name: sum(1 for p in image.points2D if p.has_point3D()) for image in rec.images.values()}
    return [counts.get(name, 0) for name in names]


def _scene_json(s: ConvertSettings, structure: StructureSettings, error_model: PriorErrorModel, summary: dict,
                source_record: Optional[dict]) -> dict:
    return {
        "kind": "indoor",
        "units": "meters",
        "depth_prior": "depth",
        "real_capture": {
            "converter": "benchmarks/real_capture.py",
            "source": source_record or {},
            "settings": s.to_dict(),
            "reference_mesh": "TSDF fusion (atlasgs_ns.fusion) of the sensor depth of every gt_stride-th source "
            "frame at full resolution, with the source poses; sensor depth is taken as registered to the colour image",
            "labels": METHOD,
            "label_settings": structure.to_dict(),
            "priors": "depth_priors/, normal_priors/ and semantics/ are the reference mesh rendered into each view "
            "(gt/depth, gt/semantics) passed through the synthetic generator's error model below; sparse/0 holds "
            "the source poses and COLMAP's triangulation of SIFT matches between covisible views",
            "error_model": error_model.to_dict(),
            **summary,
        },
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="folder in the 7-Scenes frame layout (module docstring)")
    parser.add_argument("out", type=Path, help="scene folder to write")
    d = ConvertSettings()
    parser.add_argument("--stride", type=int, default=d.stride)
    parser.add_argument("--first", type=int, default=d.first)
    parser.add_argument("--max-views", type=int, default=d.max_views)
    parser.add_argument("--width", type=int, default=d.width)
    parser.add_argument("--height", type=int, default=d.height)
    parser.add_argument("--gt-stride", type=int, default=d.gt_stride)
    parser.add_argument("--voxel-size", type=float, default=d.voxel_size)
    parser.add_argument("--max-depth", type=float, default=d.max_depth)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--color-intrinsics", type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"),
                        help="the colour camera's intrinsics at source size where camera-intrinsics.txt is not it")
    parser.add_argument("--source-json", type=Path, default=None,
                        help="JSON recorded as scene.json real_capture.source (repository, commit, licence)")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    settings = ConvertSettings(stride=args.stride, first=args.first, max_views=args.max_views, width=args.width,
                               height=args.height, gt_stride=args.gt_stride, voxel_size=args.voxel_size,
                               max_depth=args.max_depth, seed=args.seed,
                               color_intrinsics=None if args.color_intrinsics is None else tuple(args.color_intrinsics))
    record = json.loads(args.source_json.read_text()) if args.source_json else None
    summary = convert(args.source, args.out, settings, overwrite=args.overwrite, source_record=record)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
