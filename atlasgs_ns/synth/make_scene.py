"""`atlasgs-make-scene`: write a synthetic Atlanta-world scene in the scene contract (docs/data.md)
plus ground truth (docs/interfaces.md), with real COLMAP triangulation from the known poses."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Tuple

import cv2
import numpy as np
import pycolmap
import tyro

from atlasgs_ns.file_modes import use_umask

from .cameras import TRAJECTORIES, indoor_trajectory, intrinsics, roam_trajectory, urban_trajectory
from .layout import CEILING, FLOOR, OTHER, ROOM_SHAPES, WALL, SceneGeometry, is_convex, make_room, make_urban_block
from .presets import get_preset
from .priors import PriorErrorModel, depth_prior, normal_prior, pseudo_labels
from .raycast import SceneRenderer
from .sfm import covisible_pairs, triangulate_known_poses
from .sfm_errors import SfmErrorModel, degrade_sfm
from .world import WorldTransform
from .writer import (
    dir_size,
    encode_normals_png,
    planes_record,
    write_gt_mesh,
    write_jpg_rgb,
    write_json,
    write_png_gray,
    write_png_rgb,
)

CLASS_NAMES = {OTHER: "other", WALL: "wall", FLOOR: "floor", CEILING: "ceiling"}
# independent random streams, so e.g. --rotate-world does not change the room or the cameras
_LAYOUT, _CAMERAS, _WORLD, _RENDER, _PRIORS, _SFM_ERRORS = range(6)
CLOSE_FRACTION = 0.4
"""Trajectory "close": the fraction of views that stand close to a wall (half of them looking at the ceiling)."""


@dataclass
class SceneSummary:
    out_dir: Path
    preset: str
    seed: int
    kind: str
    num_views: int
    width: int
    height: int
    num_faces: int
    num_points3D: int
    points_per_class: dict[str, int]
    points_per_m2: dict[str, float]  # SfM points per m^2 of GT surface of that class
    num_keypoints: int
    size_bytes: int
    seconds: float
    compact_dir: Optional[Path] = None
    compact_bytes: Optional[int] = None
    timings: dict[str, float] = field(default_factory=dict)

    def format(self) -> str:
        per_class = ", ".join(f"{k} {v} ({self.points_per_m2[k]:.1f}/m2)" for k, v in self.points_per_class.items())
        lines = [
            f"scene {self.out_dir} ({self.kind}, preset {self.preset}, seed {self.seed})",
            f"  views {self.num_views} at {self.width}x{self.height}, GT mesh {self.num_faces} faces, "
            f"size {self.size_bytes / 1e6:.1f} MB",
            f"  SfM: {self.num_points3D} points from {self.num_keypoints} keypoints; per ground-truth class "
            f"(label of the GT face nearest to each point): {per_class}",
            f"  time {self.seconds:.1f} s (" + ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items()) + ")",
        ]
        if self.compact_dir is not None:
            lines.append(f"  compact copy {self.compact_dir}: {self.compact_bytes / 1e6:.1f} MB")
        return "\n".join(lines)


def _check_target(path: Path, overwrite: bool) -> None:
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"{path} exists and is not a folder; choose another output folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise FileExistsError(f"{path} exists and is not empty; pass --overwrite to replace it")


def move_into_place(tmp: Path, target: Path) -> None:
    """Rename the finished temp folder onto target; an old target is moved aside first and removed last."""
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
        os.replace(target, old / "content")
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old)


def _stream(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([seed, *keys])


def _face_areas(geometry: SceneGeometry, world: WorldTransform) -> np.ndarray:
    v = world.apply(geometry.vertices)[geometry.triangles]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def make_scene(
    out_dir: Path,
    preset: str = "small",
    seed: int = 0,
    rotate_world: bool = False,
    rotation_deg: Optional[Tuple[float, float, float]] = None,
    disparity: bool = False,
    compact_copy: Optional[Path] = None,
    overwrite: bool = False,
    num_views: Optional[int] = None,
    width: Optional[int] = None,
    height: Optional[int] = None,
    supersample: Optional[int] = None,
    num_threads: int = 1,
    error_model: PriorErrorModel = PriorErrorModel(),
    verbose: bool = False,
    room: str = "convex",
    trajectory: Optional[str] = None,
    sfm_errors: SfmErrorModel = SfmErrorModel(),
    num_objects: Optional[int] = None,
    num_buildings: Optional[int] = None,
    suite: Optional[dict] = None,
) -> SceneSummary:
    """Generate a scene into out_dir (built in a temp folder beside it, renamed at the end).

    rotate_world: random world rotation and shift from the seed; rotation_deg: given xyz Euler angles
    instead (shift still from the seed). num_views / width / height / supersample / num_objects /
    num_buildings override the preset. room: indoor outline (layout.ROOM_SHAPES); trajectory: indoor camera
    path (cameras.TRAJECTORIES; None: loop for a convex room, roam otherwise); sfm_errors: thinning and
    outliers applied to the triangulated model; suite: the suite entry this scene is (recorded in scene.json).
    """
    t_start = time.perf_counter()
    out_dir, timings = Path(out_dir), {}
    cfg = get_preset(preset).with_overrides(num_views=num_views, width=width, height=height, supersample=supersample,
                                            num_objects=num_objects, num_buildings=num_buildings)
    if room not in ROOM_SHAPES:
        raise ValueError(f"unknown room shape {room!r}; choose one of {sorted(ROOM_SHAPES)}")
    trajectory = trajectory or ("loop" if room == "convex" else "roam")
    if trajectory not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {trajectory!r}; choose one of {list(TRAJECTORIES)}")
    _check_target(out_dir, overwrite)
    if compact_copy is not None:
        compact_copy = Path(compact_copy)
        if compact_copy.resolve() == out_dir.resolve():
            raise ValueError(f"--compact-copy {compact_copy} must differ from the output folder")
        _check_target(compact_copy, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
    use_umask(tmp, directory=True)
    tmp_compact = None
    try:
        layout_rng = _stream(seed, _LAYOUT)
        if cfg.kind == "indoor":
            geometry = make_room(layout_rng, cfg.num_objects, cfg.max_edge, room)
            if trajectory == "loop":
                if not is_convex(geometry.floor_polygon):
                    raise ValueError(f"trajectory loop needs a convex room; room {room!r} is not: use roam or close")
                poses_canonical = indoor_trajectory(geometry, cfg.num_views, _stream(seed, _CAMERAS))
            else:
                poses_canonical = roam_trajectory(geometry, cfg.num_views, _stream(seed, _CAMERAS),
                                                  CLOSE_FRACTION if trajectory == "close" else 0.0)
        else:
            geometry = make_urban_block(layout_rng, cfg.num_buildings, cfg.num_objects, cfg.max_edge)
            poses_canonical = urban_trajectory(geometry, cfg.num_views, _stream(seed, _CAMERAS))
        world_rng = _stream(seed, _WORLD)
        if rotation_deg is not None:
            world = WorldTransform.from_euler_deg(tuple(rotation_deg), world_rng.uniform(-2.0, 2.0, 3))
        elif rotate_world:
            world = WorldTransform.random(world_rng)
        else:
            world = WorldTransform.identity()
        cams_to_world = np.einsum("ij,njk->nik", world.matrix, poses_canonical)
        K = intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
        renderer = SceneRenderer(geometry, world)

        for sub in ("images", "semantics", "depth_priors", "normal_priors", "gt/depth", "gt/semantics", "sparse/0"):
            (tmp / sub).mkdir(parents=True)
        stems = [f"frame_{i:04d}" for i in range(cfg.num_views)]
        depths, prior_params = [], {}
        t0 = time.perf_counter()
        for i, stem in enumerate(stems):
            view = renderer.render(K, cams_to_world[i], cfg.width, cfg.height, cfg.supersample, _stream(seed, _RENDER, i))
            prior_rng = _stream(seed, _PRIORS, i)
            depth_p, params = depth_prior(view.depth, prior_rng, error_model, disparity, view.objects)
            prior_params[stem] = params
            write_png_rgb(tmp / "images" / f"{stem}.png", view.rgb)
            write_png_gray(tmp / "semantics" / f"{stem}.png", pseudo_labels(view.labels, prior_rng, error_model))
            np.save(tmp / "depth_priors" / f"{stem}.npy", depth_p)
            np.save(tmp / "normal_priors" / f"{stem}.npy", normal_prior(view.normals, K, prior_rng, error_model))
            np.save(tmp / "gt/depth" / f"{stem}.npy", view.depth)
            write_png_gray(tmp / "gt/semantics" / f"{stem}.png", view.labels)
            depths.append(view.depth)
        timings["render+priors"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        cams_from_world = [np.linalg.inv(c) for c in cams_to_world]
        names = [f"{s}.png" for s in stems]
        pairs = covisible_pairs(depths, K, cams_from_world, names) if cfg.matching == "covisible" else None
        work = tmp / "_sfm_work"
        work.mkdir()
        sfm = triangulate_known_poses(tmp / "images", dict(zip(names, cams_from_world)), K, work, pairs,
                                      num_threads=num_threads, seed=seed, quiet=not verbose)
        shutil.rmtree(work)
        timings["colmap"] = time.perf_counter() - t0

        point_labels = _point_labels(sfm.reconstruction, geometry, renderer)
        if not sfm_errors.is_identity():
            record = degrade_sfm(sfm.reconstruction, point_labels, sfm_errors, _stream(seed, _SFM_ERRORS))
            write_json(tmp / "gt/sfm_errors.json", {
                "model": sfm_errors.to_dict(),
                "dropped_per_class": {CLASS_NAMES[k]: v for k, v in record["dropped"].items()},
                "outlier_offsets_m": {str(k): v for k, v in record["outliers"].items()},
            })
            point_labels = _point_labels(sfm.reconstruction, geometry, renderer)
        sfm.reconstruction.write_binary(str(tmp / "sparse/0"))
        points = np.array([p.xyz for p in sfm.reconstruction.points3D.values()]).reshape(-1, 3)
        point_labels = np.array(list(point_labels.values()), np.uint8)
        areas = _face_areas(geometry, world)
        classes = [c for c in (OTHER, WALL, FLOOR, CEILING) if (geometry.face_labels == c).any()]
        per_class = {CLASS_NAMES[c]: int((point_labels == c).sum()) for c in classes}
        per_m2 = {CLASS_NAMES[c]: per_class[CLASS_NAMES[c]] / float(areas[geometry.face_labels == c].sum()) for c in classes}

        write_gt_mesh(tmp / "gt", geometry, world)
        write_json(tmp / "gt/planes.json", planes_record(geometry, world))
        write_json(tmp / "gt/depth_prior_params.json", prior_params)
        write_json(tmp / "scene.json", _scene_json(preset, cfg, seed, world, rotate_world or rotation_deg is not None,
                                                   disparity, error_model, K, per_class, per_m2, room, trajectory,
                                                   sfm_errors, suite))
        if compact_copy is not None:
            compact_copy.parent.mkdir(parents=True, exist_ok=True)
            tmp_compact = Path(tempfile.mkdtemp(dir=compact_copy.parent, prefix=f".{compact_copy.name}.tmp-"))
            use_umask(tmp_compact, directory=True)
            write_compact_copy(tmp, tmp_compact)
        seconds = time.perf_counter() - t_start
        size = dir_size(tmp)
        compact_bytes = dir_size(tmp_compact) if tmp_compact is not None else None
        move_into_place(tmp, out_dir)
        if tmp_compact is not None:
            move_into_place(tmp_compact, compact_copy)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if tmp_compact is not None:
            shutil.rmtree(tmp_compact, ignore_errors=True)
        raise
    return SceneSummary(
        out_dir=out_dir, preset=preset, seed=seed, kind=cfg.kind, num_views=cfg.num_views, width=cfg.width,
        height=cfg.height, num_faces=len(geometry.triangles), num_points3D=len(points), points_per_class=per_class,
        points_per_m2=per_m2, num_keypoints=sfm.num_keypoints, size_bytes=size, seconds=seconds,
        compact_dir=compact_copy, compact_bytes=compact_bytes, timings=timings,
    )


def _point_labels(rec: pycolmap.Reconstruction, geometry: SceneGeometry, renderer: SceneRenderer) -> dict:
    """Point id -> class of the ground-truth face nearest to the point (ids in the model's order)."""
    ids = list(rec.points3D.keys())
    if not ids:
        return {}
    points = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3)
    return dict(zip(ids, geometry.face_labels[renderer.closest_faces(points)].tolist()))


def _scene_json(preset, cfg, seed, world, rotated, disparity, error_model, K, per_class, per_m2, room, trajectory,
                sfm_errors, suite) -> dict:
    record = {
        "kind": cfg.kind,
        "units": "meters",
        "depth_prior": "disparity" if disparity else "depth",
        "synthetic": {
            "generator": "atlasgs-make-scene",
            "preset": preset,
            "seed": seed,
            "num_views": cfg.num_views,
            "width": cfg.width,
            "height": cfg.height,
            "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
            "rotated_world": bool(rotated),
            "rotation_euler_xyz_deg": world.euler_deg(),
            "translation": world.translation.tolist(),
            "matching": cfg.matching,
            "note": "semantics/, depth_priors/ and normal_priors/ are simulated from the exact render (gt/) with "
            "the error model below: depth = scale * x * (1 + warp) + shift per image (x = depth or 1/depth), "
            "normals with a smooth and a per-pixel angular error, labels with boundary jitter and wrong-class "
            "blobs. sparse/0 is a real COLMAP triangulation of the rendered images from the known poses.",
            "error_model": error_model.to_dict(),
            "sfm_points_per_class": per_class,
            "sfm_points_per_m2": {k: round(v, 3) for k, v in per_m2.items()},
        },
    }
    if cfg.kind == "indoor":
        record["synthetic"].update(room=room, trajectory=trajectory)
    if not sfm_errors.is_identity():
        record["synthetic"]["sfm_errors"] = sfm_errors.to_dict()
    if suite is not None:
        record["synthetic"]["suite"] = suite
    return record


def write_compact_copy(src: Path, dst: Path) -> None:
    """A carry-size copy of scene src: JPEG (q95) images, float16 .npz depth priors (array 'arr_0'),
    8-bit PNG normal priors, PNG semantics, sparse/0, scene.json and gt/ without the per-view depth."""
    for sub in ("images", "semantics", "depth_priors", "normal_priors", "gt/semantics"):
        (dst / sub).mkdir(parents=True)
    shutil.copytree(src / "sparse", dst / "sparse")
    for name in ("mesh.ply", "face_labels.npy", "planes.json", "depth_prior_params.json"):
        shutil.copy2(src / "gt" / name, dst / "gt" / name)
    shutil.copy2(src / "scene.json", dst / "scene.json")
    for image in sorted((src / "images").glob("*.png")):
        stem = image.stem
        write_jpg_rgb(dst / "images" / f"{stem}.jpg", cv2.imread(str(image))[..., ::-1])
        shutil.copy2(src / "semantics" / f"{stem}.png", dst / "semantics" / f"{stem}.png")
        shutil.copy2(src / "gt/semantics" / f"{stem}.png", dst / "gt/semantics" / f"{stem}.png")
        np.savez_compressed(dst / "depth_priors" / f"{stem}.npz", np.load(src / "depth_priors" / f"{stem}.npy").astype(np.float16))
        write_png_rgb(dst / "normal_priors" / f"{stem}.png", encode_normals_png(np.load(src / "normal_priors" / f"{stem}.npy")))
    _rename_images_in_model(dst / "sparse/0", ".jpg")


def _rename_images_in_model(model_dir: Path, suffix: str) -> None:
    """Point the COLMAP model's image names at the compact copy's files (same stems)."""
    rec = pycolmap.Reconstruction(str(model_dir))
    for image in rec.images.values():
        image.name = str(Path(image.name).with_suffix(suffix))
    rec.write_binary(str(model_dir))


@dataclass
class MakeSceneConfig:
    """Generate a synthetic Atlanta-world scene (images, priors, pseudo-labels, COLMAP model, ground truth)."""

    out_dir: tyro.conf.Positional[Path]
    """Output folder (must be empty or absent unless --overwrite)."""
    preset: Literal["small", "full", "urban-small", "urban-full"] = "small"
    seed: int = 0
    rotate_world: bool = False
    """Rotate (and shift) the whole world randomly from the seed, so gravity lies along no axis."""
    rotation_deg: Optional[Tuple[float, float, float]] = None
    """Rotate the world by these xyz Euler angles (degrees) instead of a random rotation."""
    disparity: bool = False
    """Write depth priors as affine-invariant disparity (scene.json depth_prior = disparity)."""
    compact_copy: Optional[Path] = None
    """Also write a compact copy (jpg, float16 npz, png normals) to this folder."""
    overwrite: bool = False
    num_views: Optional[int] = None
    width: Optional[int] = None
    height: Optional[int] = None
    num_threads: int = 1
    """COLMAP threads; 1 keeps the SfM output reproducible."""
    verbose: bool = False
    room: Literal["convex", "l", "u", "two-rooms", "corridor", "skewed-l"] = "convex"
    """Indoor room outline (all but convex are non-convex; skewed-l has walls not at right angles)."""
    trajectory: Optional[Literal["loop", "roam", "close"]] = None
    """Indoor camera path: loop (convex rooms), roam (any room), close (roam with views close to bare walls and
    up at the ceiling). Default: loop for a convex room, roam otherwise."""
    suite: Optional[Literal["cpu", "gpu"]] = None
    """Write the named scene suite into OUT/<scene> instead (cpu: 320x240, 24-40 views; gpu: the same scenes
    at 640x480, 120 views); scenes already there are kept unless --overwrite. Other scene options are ignored."""
    only: Optional[str] = None
    """With --suite: only these comma-separated scene names."""
    list_suite: bool = False
    """With --suite: print the suite's scenes (name, held out, what it varies) and write nothing."""


def make_suite(root: Path, suite: str, only: Optional[str] = None, overwrite: bool = False,
               num_threads: int = 1, verbose: bool = False) -> list:
    """Generate the suite's scenes into root/<name> (atlasgs_ns.synth.suite); a complete scene already there
    (its scene.json written) is kept unless overwrite. Returns the summaries of the scenes made."""
    from .suite import select, suite_scenes

    made = []
    for entry in select(suite_scenes(suite), only):
        target = Path(root) / entry.name
        if (target / "scene.json").is_file() and not overwrite:
            print(f"{target}: exists, kept")
            continue
        summary = make_scene(target, overwrite=True, num_threads=num_threads, verbose=verbose,
                             **entry.make_scene_kwargs(suite))
        print(summary.format(), flush=True)
        made.append(summary)
    return made


def entrypoint() -> None:
    cfg = tyro.cli(MakeSceneConfig)
    if cfg.suite is not None:
        from .suite import select, suite_scenes

        if cfg.list_suite:
            for entry in select(suite_scenes(cfg.suite), cfg.only):
                print(f"{entry.name:14s} {'held out' if entry.held_out else 'tuning  '}  {entry.preset(cfg.suite):12s} "
                      f"{entry.what}")
            return
        try:
            make_suite(cfg.out_dir, cfg.suite, cfg.only, cfg.overwrite, cfg.num_threads, cfg.verbose)
        except ValueError as err:
            raise SystemExit(f"atlasgs-make-scene: {err}") from None
        return
    try:
        summary = make_scene(
            cfg.out_dir, cfg.preset, cfg.seed, cfg.rotate_world, cfg.rotation_deg, cfg.disparity, cfg.compact_copy,
            cfg.overwrite, cfg.num_views, cfg.width, cfg.height, num_threads=cfg.num_threads, verbose=cfg.verbose,
            room=cfg.room, trajectory=cfg.trajectory,
        )
    except (FileExistsError, ValueError) as err:
        raise SystemExit(f"atlasgs-make-scene: {err}") from None
    print(summary.format())


if __name__ == "__main__":
    entrypoint()
