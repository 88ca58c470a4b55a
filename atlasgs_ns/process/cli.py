"""`atlasgs-process-data INPUT OUT`: a video or a folder of photos -> a trainable scene (contract v1)."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Optional, Sequence

import tyro

from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.priors.checkpoints import default_models_dir
from atlasgs_ns.process.pipeline import ProcessOptions, process
from atlasgs_ns.process.sfm import Matching, SfmOptions


@dataclass
class ProcessDataArgs:
    """Turn a video or a folder of photos into a scene: frames, pycolmap SfM, undistortion, up axis, metric
    scale, priors and a final atlasgs-check-data. Re-running resumes the finished stages; INPUT is never written."""

    # the command line of ProcessOptions and SfmOptions: their defaults come from there, the help text is here
    input: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="INPUT")]
    """A folder of photos (png/jpg) or a video file (mp4, mov, ...)."""
    out: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="OUT")]
    """Output scene folder (new or empty, or an earlier output of the same INPUT to resume)."""
    max_size: int = ProcessOptions.max_size
    """Longest image side in pixels after resizing (0 keeps the input size)."""
    num_frames: Optional[int] = None
    """Video: number of frames to pick, spread evenly (default 200 unless --fps)."""
    fps: Optional[float] = None
    """Video: pick this many frames per second instead of --num-frames."""
    blur_ratio: float = ProcessOptions.blur_ratio
    """Video: drop a frame whose variance of Laplacian is below this times the median of its neighbours (0: keep all)."""
    matching: Matching = SfmOptions.matching
    """auto: sequential (with loop candidates) for a video, exhaustive for up to 150 photos."""
    camera_model: Literal["SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE"] = SfmOptions.camera_model  # type: ignore[assignment]
    """COLMAP camera model estimated by SfM (the output is undistorted to PINHOLE; SIMPLE_PINHOLE stays as it is)."""
    camera_per_image: bool = not SfmOptions.single_camera
    """Photos with different zoom or phones: one camera per image size and EXIF instead of one shared camera."""
    sift_peak_threshold: float = SfmOptions.sift_peak_threshold
    """SIFT detection threshold; lower finds more keypoints on weakly textured walls (COLMAP's default is 0.0067)."""
    overlap: int = SfmOptions.overlap
    """Sequential matching: successors each image is matched with."""
    loop_stride: int = SfmOptions.loop_stride
    """Sequential matching without --vocab-tree: every n-th image is matched with every other n-th one."""
    vocab_tree: Optional[Path] = SfmOptions.vocab_tree
    """Sequential matching: a COLMAP vocabulary tree file for COLMAP's loop detection."""
    min_registered_fraction: float = SfmOptions.min_registered_fraction
    """Fail when SfM registers fewer than this fraction of the images."""
    up_axis: bool = ProcessOptions.up_axis
    """Rotate the model so that +z is up (floor plane, else camera up vectors)."""
    scale_from: Optional[str] = None
    """'metric-depth' (with --metric-depth DIR) or "IMG1:x,y IMG2:x,y METRES" (two points METRES apart, in input pixels)."""
    metric_depth: Optional[Path] = None
    """Folder of metric z-depth maps <stem>.npy|npz [H, W] of the input photos (0 = unknown), for --scale-from metric-depth."""
    scale: Optional[float] = None
    """Metres per SfM unit, when known."""
    kind: Literal["indoor", "urban"] = ProcessOptions.kind
    no_priors: bool = not ProcessOptions.priors
    """Skip atlasgs-priors (depth, normal and semantic priors)."""
    models_dir: Path = field(default_factory=default_models_dir)
    """Model folder for atlasgs-priors."""
    num_threads: int = SfmOptions.num_threads
    """CPU threads for pycolmap (-1: all; 1 makes the result reproducible)."""
    seed: int = SfmOptions.seed
    progress: bool = ProcessOptions.progress
    verbose: bool = ProcessOptions.verbose
    """Show pycolmap's log."""

    def options(self) -> ProcessOptions:
        return ProcessOptions(
            max_size=self.max_size, num_frames=self.num_frames, fps=self.fps, blur_ratio=self.blur_ratio,
            sfm=SfmOptions(camera_model=self.camera_model, single_camera=not self.camera_per_image,
                           sift_peak_threshold=self.sift_peak_threshold, matching=self.matching, overlap=self.overlap,
                           loop_stride=self.loop_stride, vocab_tree=self.vocab_tree, num_threads=self.num_threads,
                           seed=self.seed, min_registered_fraction=self.min_registered_fraction),
            up_axis=self.up_axis, scale_from=self.scale_from, metric_depth=self.metric_depth, scale=self.scale,
            kind=self.kind, priors=not self.no_priors, models_dir=self.models_dir, progress=self.progress,
            verbose=self.verbose)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = tyro.cli(ProcessDataArgs, args=list(argv) if argv is not None else None)
    try:
        result = process(args.input, args.out, args.options())
    except (SceneDataError, ValueError) as err:
        print(f"atlasgs-process-data: error: {err}", file=sys.stderr)
        return 1
    print(f"stages run: {', '.join(result.ran) or 'none'}; resumed (done before): {', '.join(result.skipped) or 'none'}")
    return result.check_code


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
