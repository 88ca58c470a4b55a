"""Real COLMAP triangulation from known poses, through pycolmap 4.2.1.

SIFT extraction (one shared PINHOLE camera with the known intrinsics) -> matching (exhaustive, or an
explicit list of covisible pairs) -> a Reconstruction holding the known cameras and poses with the
database's image ids -> `pycolmap.triangulate_points` (COLMAP's point_triangulator: poses and
intrinsics stay fixed, points are triangulated, merged, filtered and bundle-adjusted).

Determinism: extraction and matching run single-threaded on the CPU and COLMAP's PRNG is seeded,
so the database and the model are reproducible on one machine and build; different CPUs / BLAS
builds may still change the last bits of the points.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap


@dataclass
class SfmResult:
    reconstruction: pycolmap.Reconstruction
    num_keypoints: int  # total SIFT keypoints over all images
    num_verified_pairs: int


def _extract(database: Path, image_dir: Path, names: list[str], K: np.ndarray, num_threads: int) -> None:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{v:.10g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
    )


def _match(database: Path, pairs: list[tuple[str, str]] | None, work_dir: Path, num_threads: int) -> None:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    if pairs is None:
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
        return
    pair_file = work_dir / "pairs.txt"
    pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pair_file
    pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)


def _rigid(cam_from_world: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])


def known_pose_reconstruction(database: Path, cams_from_world: dict[str, np.ndarray]) -> pycolmap.Reconstruction:
    """A Reconstruction with the database's camera, rigs, frames and images, every frame registered
    at its known pose. cams_from_world: image name -> [4, 4] world->camera."""
    db = pycolmap.Database.open(database)
    try:
        cameras, rigs = db.read_all_cameras(), db.read_all_rigs()
        frames, images = db.read_all_frames(), db.read_all_images()
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    for camera in cameras:
        rec.add_camera(camera)
    for rig in rigs:
        rec.add_rig(rig)
    image_by_id = {im.image_id: im for im in images}
    for frame in frames:
        ids = [d.id for d in frame.data_ids if d.sensor_id.type == pycolmap.SensorType.CAMERA]
        if len(ids) != 1:
            raise RuntimeError(f"frame {frame.frame_id} holds {len(ids)} images; expected one (trivial rig)")
        name = image_by_id[ids[0]].name
        frame.rig_from_world = _rigid(cams_from_world[name])  # trivial rig: rig frame == camera frame
        rec.add_frame(frame)
    for image in images:
        rec.add_image(image)
    for frame in frames:
        rec.register_frame(frame.frame_id)
    if rec.num_reg_images() != len(cams_from_world):
        raise RuntimeError(f"registered {rec.num_reg_images()} of {len(cams_from_world)} images")
    return rec


def triangulate_known_poses(
    image_dir: Path,
    cams_from_world: dict[str, np.ndarray],
    K: np.ndarray,
    work_dir: Path,
    pairs: list[tuple[str, str]] | None = None,
    num_threads: int = 1,
    seed: int = 0,
    quiet: bool = True,
) -> SfmResult:
    """Run extraction, matching and known-pose triangulation; returns the triangulated model.

    image_dir holds the images named in cams_from_world (world->camera [4, 4]); K [3, 3] shared.
    pairs=None matches exhaustively. work_dir receives database.db and scratch output.
    """
    previous_level = pycolmap.logging.minloglevel
    if quiet:
        pycolmap.logging.minloglevel = 1  # glog: hide INFO lines
    try:
        return _run(image_dir, cams_from_world, K, work_dir, pairs, num_threads, seed)
    finally:
        pycolmap.logging.minloglevel = previous_level


def _run(image_dir, cams_from_world, K, work_dir, pairs, num_threads, seed) -> SfmResult:
    pycolmap.set_random_seed(seed)
    database = work_dir / "database.db"
    names = sorted(cams_from_world)
    _extract(database, image_dir, names, K, num_threads)
    _match(database, pairs, work_dir, num_threads)
    rec = known_pose_reconstruction(database, cams_from_world)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.random_seed = seed
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    options.mapper.num_threads = num_threads
    out_dir = work_dir / "triangulated"
    out_dir.mkdir(exist_ok=True)
    rec = pycolmap.triangulate_points(rec, database, image_dir, out_dir, clear_points=True, options=options,
                                      refine_intrinsics=False)
    db = pycolmap.Database.open(database)
    try:
        num_keypoints = int(db.num_keypoints())
        num_pairs = int(db.num_verified_image_pairs())
    finally:
        db.close()
    return SfmResult(rec, num_keypoints, num_pairs)


def covisible_pairs(
    depths: list[np.ndarray], K: np.ndarray, cams_from_world: list[np.ndarray], names: list[str],
    min_overlap: float = 0.1, max_per_image: int = 20, stride: int = 8,
) -> list[tuple[str, str]]:
    """Image pairs that see the same surface, from the exact depth maps and poses ("spatial" matching
    with known geometry): the fraction of i's pixels (subsampled by `stride`) that land inside j at
    a consistent depth. Keeps each image's `max_per_image` best partners above `min_overlap`."""
    n = len(depths)
    h, w = depths[0].shape
    jj, ii = np.meshgrid(np.arange(0, w, stride) + 0.5, np.arange(0, h, stride) + 0.5)
    overlap = np.zeros((n, n))
    K_inv = np.linalg.inv(K)
    for i in range(n):
        z = depths[i][::stride, ::stride]
        valid = z > 0
        pix = np.stack([jj[valid], ii[valid], np.ones(valid.sum())], 1)
        pts_cam = (pix @ K_inv.T) * z[valid][:, None]
        world_from_cam = np.linalg.inv(cams_from_world[i])
        pts = pts_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        for j in range(n):
            if i == j:
                continue
            pc = pts @ cams_from_world[j][:3, :3].T + cams_from_world[j][:3, 3]
            front = pc[:, 2] > 1e-3
            uv = pc[front] @ K.T
            uv = uv[:, :2] / uv[:, 2:3]
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            zj = depths[j][uv[inside, 1].astype(int), uv[inside, 0].astype(int)]
            consistent = np.abs(zj - pc[front][inside, 2]) < 0.05 * zj
            overlap[i, j] = consistent.sum() / max(valid.sum(), 1)
    sym = np.minimum(overlap, overlap.T)
    chosen = set()
    for i in range(n):
        for j in np.argsort(-sym[i])[:max_per_image]:
            if sym[i, j] >= min_overlap:
                chosen.add((min(i, j), max(i, j)))
    return [(names[a], names[b]) for a, b in sorted(chosen)]
