"""Input images for SfM: photos copied (resized) from a folder, or frames picked from a video.

Video frames are picked at a target count or rate, then blurry ones are dropped: the sharpness of a
frame is the variance of its Laplacian (on the grey frame at output size); a frame is blurry when it is
below `blur_ratio` times the median sharpness of its neighbouring picks (a local median, so that a bare
wall seen for a while is not mistaken for blur).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from jaxtyping import UInt8

from atlasgs_ns.data.contract import IMAGE_EXTENSIONS, SceneDataError, read_image
from atlasgs_ns.data.resize import resize_image
from atlasgs_ns.file_modes import replace_atomically

VIDEO_EXTENSIONS: Tuple[str, ...] = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
FRAME_PREFIX = "frame_"


@dataclass
class FrameReport:
    """What the image stage wrote into the SfM image folder."""

    names: List[str]
    source: str
    """"photos" or "video"."""
    size_hw: Dict[str, Tuple[int, int]] = field(default_factory=dict)
    original_hw: Dict[str, Tuple[int, int]] = field(default_factory=dict)
    """(H, W) of each image before resizing (the input photo or video frame)."""
    dropped_blurry: Dict[str, float] = field(default_factory=dict)
    """Video frames dropped as blurry -> their sharpness."""
    sharpness: Dict[str, float] = field(default_factory=dict)
    blur_ratio: float = 0.0
    video_frames: int = 0
    video_fps: float = 0.0

    def lines(self) -> List[str]:
        sizes = sorted({f"{w}x{h}" for h, w in self.size_hw.values()})
        lines = [f"images: {len(self.names)} from {self.source} ({', '.join(sizes)} WxH)"]
        if self.source == "video":
            lines.append(f"  video: {self.video_frames} frames at {self.video_fps:.2f} fps, "
                         f"{len(self.names) + len(self.dropped_blurry)} picked")
            if self.blur_ratio > 0:
                text = ", ".join(f"{n} ({s:.1f})" for n, s in sorted(self.dropped_blurry.items())) or "none"
                median = float(np.median(list(self.sharpness.values()))) if self.sharpness else 0.0
                lines.append(f"  blur filter (variance of Laplacian < {self.blur_ratio:g} x local median; median "
                             f"{median:.1f}): dropped {len(self.dropped_blurry)}: {text}")
        return lines


def fit_size(hw: Tuple[int, int], max_size: int) -> Tuple[int, int]:
    """(H, W) scaled so that the longer side is at most max_size (never enlarged); max_size <= 0 keeps it."""
    h, w = hw
    if max_size <= 0 or max(h, w) <= max_size:
        return h, w
    s = max_size / max(h, w)
    return max(1, round(h * s)), max(1, round(w * s))


def sharpness(rgb: UInt8[np.ndarray, "H W 3"]) -> float:
    """Variance of the Laplacian of the grey image (higher = sharper)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def blurry_mask(values: Sequence[float], ratio: float, window: int = 4) -> np.ndarray:
    """bool [N]: value < ratio * median of the values within `window` picks on either side (itself included)."""
    values = np.asarray(values, dtype=np.float64)
    if ratio <= 0 or len(values) == 0:
        return np.zeros(len(values), dtype=bool)
    local = np.array([np.median(values[max(0, i - window):i + window + 1]) for i in range(len(values))])
    return values < ratio * local


def list_photos(folder: Path) -> List[Path]:
    """The images of `folder` (png/jpg/jpeg, not hidden), sorted by name; errors name the folder."""
    if not any(True for _ in folder.iterdir()):
        raise SceneDataError(folder, "the input folder is empty: put the photos (png/jpg) in it")
    photos = sorted(p for p in folder.iterdir()
                    if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not photos:
        others = sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))[:5]
        raise SceneDataError(folder, f"no {'/'.join(IMAGE_EXTENSIONS)} images in the input folder (found e.g. {others})")
    stems: Dict[str, Path] = {}
    for photo in photos:
        if photo.stem in stems:
            raise SceneDataError(photo, f"same name as {stems[photo.stem].name} apart from the extension; keep one")
        stems[photo.stem] = photo
    return photos


def _write_image(path: Path, rgb: UInt8[np.ndarray, "H W 3"]) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(path.suffix, np.ascontiguousarray(rgb[..., ::-1]), params)
    if not ok:
        raise OSError(f"could not encode {path}")
    replace_atomically(path, data.tobytes())


def copy_photos(folder: Path, out_dir: Path, max_size: int, progress: Callable) -> FrameReport:
    """Every photo of `folder` decoded (an unreadable one is an error naming it, raised before any is
    written), resized to `max_size` and written into out_dir under its own name."""
    photos = list_photos(folder)
    report = FrameReport(names=[], source="photos")
    decoded = []
    for photo in progress(photos, desc="reading photos", unit="img"):
        decoded.append((photo, read_image(photo)))
    for photo, rgb in progress(decoded, desc="writing images", unit="img"):
        hw = fit_size(rgb.shape[:2], max_size)
        _write_image(out_dir / photo.name, resize_image(rgb, hw))
        report.names.append(photo.name)
        report.original_hw[photo.name] = tuple(rgb.shape[:2])
        report.size_hw[photo.name] = hw
    return report


def open_video(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise SceneDataError(path, "OpenCV cannot open this video (unsupported container or codec, or not a video)")
    ok, _ = capture.read()
    if not ok:
        capture.release()
        raise SceneDataError(path, "OpenCV opened this video but cannot decode its first frame (corrupt or unsupported codec)")
    capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
    return capture


def pick_indices(num_frames: int, fps: float, num_target: Optional[int], rate: Optional[float]) -> List[int]:
    """Frame indices spread evenly over the video: `num_target` of them, or one every 1/rate seconds."""
    if num_frames <= 0:
        return []
    if rate is not None:
        step = max(fps / rate, 1.0) if fps > 0 else 1.0
        return sorted({int(round(i * step)) for i in range(int(np.floor((num_frames - 1) / step)) + 1)})
    count = min(num_target or num_frames, num_frames)
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, count)})


def extract_video_frames(video: Path, out_dir: Path, max_size: int, num_target: Optional[int], rate: Optional[float],
                         blur_ratio: float, progress: Callable) -> FrameReport:
    """Picks frames (pick_indices), drops blurry ones (blurry_mask) and writes the rest as
    out_dir/frame_<video index>.jpg, so that names sort in time order (sequential matching relies on it)."""
    capture = open_video(video)
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if total <= 0:  # some containers do not store the count: read through once
            while capture.grab():
                total += 1
            capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
        wanted = set(pick_indices(total, fps, num_target, rate))
        frames: Dict[int, np.ndarray] = {}
        original: Dict[int, Tuple[int, int]] = {}
        with progress(total=total, desc="reading video", unit="frame") as bar:
            index = 0
            while len(frames) < len(wanted) and capture.grab():
                if index in wanted:
                    ok, bgr = capture.retrieve()
                    if ok:
                        original[index] = bgr.shape[:2]
                        frames[index] = resize_image(bgr[..., ::-1].copy(), fit_size(bgr.shape[:2], max_size))
                index += 1
                bar.update(1)
    finally:
        capture.release()
    if not frames:
        raise SceneDataError(video, "no frame could be decoded from this video")
    order = sorted(frames)
    values = [sharpness(frames[i]) for i in order]
    blurry = blurry_mask(values, blur_ratio)
    report = FrameReport(names=[], source="video", blur_ratio=blur_ratio, video_frames=total, video_fps=fps)
    width = max(6, len(str(total)))
    for index, value, is_blurry in zip(order, values, blurry):
        name = f"{FRAME_PREFIX}{index:0{width}d}.jpg"
        report.sharpness[name] = value
        if is_blurry:
            report.dropped_blurry[name] = value
            continue
        _write_image(out_dir / name, frames[index])
        report.names.append(name)
        report.size_hw[name] = frames[index].shape[:2]
        report.original_hw[name] = original[index]
    return report
