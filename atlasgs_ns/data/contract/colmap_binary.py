"""Bounds-checked walk over the records of COLMAP .bin files, so that a truncated model is an error naming
the file instead of a crash inside pycolmap. pycolmap is imported lazily (for the camera models' sizes;
nerfstudio's table where pycolmap is not installed)."""

from __future__ import annotations

import struct
from pathlib import Path

from atlasgs_ns.data.contract.errors import SceneDataError


class _BinaryCursor:
    """Bounds-checked little-endian reads over a COLMAP .bin file (pycolmap aborts on truncated files)."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.offset = 0

    def need(self, nbytes: int, what: str) -> None:
        if nbytes < 0 or self.offset + nbytes > len(self.data):
            raise SceneDataError(
                self.path,
                f"truncated or corrupt COLMAP binary: {what} needs {nbytes} bytes at byte {self.offset} "
                f"of {len(self.data)}",
            )

    def read(self, fmt: str, what: str):
        size = struct.calcsize("<" + fmt)
        self.need(size, what)
        values = struct.unpack_from("<" + fmt, self.data, self.offset)
        self.offset += size
        return values

    def skip(self, nbytes: int, what: str) -> None:
        self.need(nbytes, what)
        self.offset += nbytes

    def count(self, min_record_bytes: int, what: str) -> int:
        (n,) = self.read("Q", f"number of {what}")
        self.need(n * min_record_bytes, f"{n} {what}")
        return n

    def finish(self) -> None:
        if self.offset != len(self.data):
            raise SceneDataError(
                self.path, f"corrupt COLMAP binary: {len(self.data) - self.offset} unexpected bytes after the last record"
            )


def _camera_num_params(model_id: int, path: Path) -> int:
    try:
        import pycolmap
    except ImportError:  # nerfstudio's table knows the classic models (ids 0-10)
        from nerfstudio.data.utils.colmap_parsing_utils import CAMERA_MODEL_IDS

        if model_id not in CAMERA_MODEL_IDS:
            raise SceneDataError(path, f"corrupt COLMAP binary: unknown camera model id {model_id}") from None
        return CAMERA_MODEL_IDS[model_id].num_params
    try:
        camera = pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId(model_id), 1.0, 1, 1)
    except (ValueError, TypeError):
        raise SceneDataError(path, f"corrupt COLMAP binary: unknown camera model id {model_id}") from None
    return len(camera.params)


def check_colmap_binary(sparse_dir: Path) -> None:
    """Walks every record of the .bin files so truncation is reported instead of crashing pycolmap."""
    path = sparse_dir / "cameras.bin"
    cur = _BinaryCursor(path)
    for _ in range(cur.count(24, "cameras")):
        _, model_id, _, _ = cur.read("IiQQ", "camera record")
        cur.skip(8 * _camera_num_params(model_id, path), "camera parameters")
    cur.finish()

    cur = _BinaryCursor(sparse_dir / "images.bin")
    for _ in range(cur.count(73, "images")):
        cur.skip(64, "image pose record")
        end = cur.data.find(b"\0", cur.offset)
        if end < 0:
            cur.need(len(cur.data) + 1 - cur.offset, "image name")
        cur.offset = end + 1
        (num_points2d,) = cur.read("Q", "number of 2D points")
        cur.skip(24 * num_points2d, f"{num_points2d} 2D points")
    cur.finish()

    cur = _BinaryCursor(sparse_dir / "points3D.bin")
    for _ in range(cur.count(51, "3D points")):
        cur.skip(43, "3D point record")
        (track_length,) = cur.read("Q", "track length")
        cur.skip(8 * track_length, f"track of {track_length} elements")
    cur.finish()

    if (sparse_dir / "rigs.bin").is_file():
        cur = _BinaryCursor(sparse_dir / "rigs.bin")
        for _ in range(cur.count(8, "rigs")):
            _, num_sensors = cur.read("II", "rig record")
            if num_sensors > 0:
                cur.skip(8, "reference sensor")
            for _ in range(max(int(num_sensors) - 1, 0)):
                _, _, has_pose = cur.read("iIB", "rig sensor")
                cur.skip(56 if has_pose else 0, "sensor pose")
        cur.finish()
    if (sparse_dir / "frames.bin").is_file():
        cur = _BinaryCursor(sparse_dir / "frames.bin")
        for _ in range(cur.count(68, "frames")):
            cur.skip(64, "frame record")
            (num_data,) = cur.read("I", "number of frame data ids")
            cur.skip(16 * num_data, "frame data ids")
        cur.finish()

