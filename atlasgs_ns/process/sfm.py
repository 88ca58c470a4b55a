"""Structure from motion on unposed images with pycolmap 4.2.1: SIFT features, matching, incremental
mapping (largest model kept), undistortion to PINHOLE.

Matching: "exhaustive" matches every pair; "sequential" matches each image with its `overlap` successors
in name order and with those 2, 4, 8, ... 2^(overlap-1) images ahead (pycolmap's SequentialPairGenerator,
linear and quadratic overlap) plus loop candidates. Without a
vocabulary tree the loop candidates are every `loop_stride`-th image matched with every other one of
them, so a walk that comes back to its start closes the loop; with `vocab_tree` COLMAP's own
vocabulary-tree loop detection is used instead.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Sequence, Tuple

import pycolmap

from atlasgs_ns.data.contract import SceneDataError
from atlasgs_ns.process.progress import count_files, count_rows, run_with_progress

Matching = Literal["auto", "exhaustive", "sequential"]
EXHAUSTIVE_MAX_PHOTOS = 150


@dataclass
class SfmOptions:
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = True
    """One camera for every image (a video, or photos from one phone at one zoom)."""
    sift_peak_threshold: float = 0.002
    max_num_features: int = 8192
    matching: Matching = "auto"
    overlap: int = 10
    loop_stride: int = 10
    vocab_tree: Optional[Path] = None
    num_threads: int = -1
    """pycolmap's CPU threads (-1: all; 1 makes the result reproducible)."""
    seed: int = 0
    min_registered_fraction: float = 0.5


@dataclass
class MappingReport:
    num_images: int
    registered: List[str]
    dropped: List[str]
    num_models: int
    model_sizes: List[int]
    num_points3D: int
    mean_reprojection_error: float
    num_verified_pairs: int = 0
    matching: str = ""
    extra: Dict[str, object] = field(default_factory=dict)

    def lines(self) -> List[str]:
        lines = [f"mapping: {len(self.registered)} of {self.num_images} images registered, {self.num_points3D} points, "
                 f"mean reprojection error {self.mean_reprojection_error:.2f} px ({self.matching} matching, "
                 f"{self.num_verified_pairs} verified pairs)"]
        if self.num_models > 1:
            lines.append(f"  {self.num_models} models of {self.model_sizes} images: the largest is kept")
        if self.dropped:
            shown = ", ".join(self.dropped[:10]) + (f", ... ({len(self.dropped) - 10} more)" if len(self.dropped) > 10 else "")
            lines.append(f"  dropped (not registered): {shown}")
        return lines


def choose_matching(requested: Matching, source: str, num_images: int) -> str:
    """auto: sequential for a video, exhaustive for up to EXHAUSTIVE_MAX_PHOTOS photos, else sequential."""
    if requested != "auto":
        return requested
    if source == "video" or num_images > EXHAUSTIVE_MAX_PHOTOS:
        return "sequential"
    return "exhaustive"


def extract(database: Path, image_dir: Path, names: Sequence[str], options: SfmOptions, progress: Callable) -> int:
    """SIFT keypoints and descriptors of `names` into a fresh database -> number of keypoints."""
    database.unlink(missing_ok=True)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.use_gpu = False
    extraction.sift.peak_threshold = options.sift_peak_threshold
    extraction.sift.max_num_features = options.max_num_features
    mode = pycolmap.CameraMode.SINGLE if options.single_camera else pycolmap.CameraMode.AUTO
    run_with_progress(
        lambda: pycolmap.extract_features(database, image_dir, image_names=list(names), camera_mode=mode,
                                          reader_options=reader, extraction_options=extraction,
                                          device=pycolmap.Device.cpu),
        lambda: count_rows(database, "keypoints"), len(names), "features", "img", progress)
    return _database_count(database, "num_keypoints")


def _database_count(database: Path, method: str) -> int:
    """One of pycolmap.Database's counters (num_keypoints, num_verified_image_pairs, ...)."""
    db = pycolmap.Database.open(database)
    try:
        return int(getattr(db, method)())
    finally:
        db.close()


def _loop_pairs(ids: Sequence[int], stride: int) -> List[Tuple[int, int]]:
    keyframes = list(ids)[::max(stride, 1)]
    return [(a, b) for i, a in enumerate(keyframes) for b in keyframes[i + 1:]]


def image_pairs(database: Path, matching: str, options: SfmOptions) -> List[Tuple[str, str]]:
    """The image pairs to match, by name (see the module docstring)."""
    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        if matching == "exhaustive":
            pairs = pycolmap.ExhaustivePairGenerator(pycolmap.ExhaustivePairingOptions(), db).all_pairs()
        else:
            pairs = []
            for quadratic in (False, True):  # pycolmap's quadratic overlap replaces the linear one: use both
                pairing = pycolmap.SequentialPairingOptions()
                pairing.overlap = options.overlap
                pairing.quadratic_overlap = quadratic
                if options.vocab_tree is not None and quadratic:
                    pairing.loop_detection = True
                    pairing.vocab_tree_path = str(options.vocab_tree)
                pairs += list(pycolmap.SequentialPairGenerator(pairing, db).all_pairs())
            if options.vocab_tree is None:
                by_name = sorted(names, key=names.get)
                pairs = list(pairs) + _loop_pairs(by_name, options.loop_stride)
    finally:
        db.close()
    unique = {tuple(sorted(p)) for p in pairs if p[0] != p[1]}
    return [(names[a], names[b]) for a, b in sorted(unique)]


def match(database: Path, pairs: Sequence[Tuple[str, str]], work_dir: Path, options: SfmOptions,
          progress: Callable) -> int:
    """Matches and verifies `pairs` -> number of verified pairs."""
    pair_file = work_dir / "pairs.txt"
    pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.use_gpu = False
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pair_file
    run_with_progress(
        lambda: pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                                           device=pycolmap.Device.cpu),
        lambda: count_rows(database, "matches"), len(pairs), "matching", "pair", progress)
    return _database_count(database, "num_verified_image_pairs")


def map_images(database: Path, image_dir: Path, work_dir: Path, names: Sequence[str], options: SfmOptions,
               progress: Callable) -> Tuple[pycolmap.Reconstruction, MappingReport]:
    """Incremental mapping; the model with most registered images is kept. Raises SceneDataError when it
    registers fewer than max(3, min_registered_fraction * images)."""
    out = work_dir / "mapper"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.mapper.random_seed = options.seed
    pipeline.triangulation.random_seed = options.seed
    pipeline.mapper.num_threads = options.num_threads
    pipeline.min_model_size = 3
    pycolmap.set_random_seed(options.seed)
    with progress(total=len(names), desc="mapping", unit="img") as bar:
        models = pycolmap.incremental_mapping(database, image_dir, out, options=pipeline,
                                              next_image_callback=lambda: bar.update(1))
    sizes = sorted((rec.num_reg_images() for rec in models.values()), reverse=True)
    if not models:
        raise SceneDataError(image_dir, f"SfM found no model: none of the {len(names)} images could be registered "
                             "(too little overlap or texture between them; see `--sift-peak-threshold`, `--matching`)")
    best = max(models.values(), key=lambda rec: (rec.num_reg_images(), rec.num_points3D()))
    registered = sorted(best.images[i].name for i in best.reg_image_ids())
    dropped = sorted(set(names) - set(registered))
    report = MappingReport(num_images=len(names), registered=registered, dropped=dropped, num_models=len(models),
                           model_sizes=sizes, num_points3D=best.num_points3D(),
                           mean_reprojection_error=float(best.compute_mean_reprojection_error()))
    needed = max(3, int(round(options.min_registered_fraction * len(names))))
    if len(registered) < needed:
        raise SceneDataError(image_dir, f"too few images registered: {len(registered)} of {len(names)} (needed "
                             f"{needed}, --min-registered-fraction {options.min_registered_fraction:g}); models of "
                             f"{sizes} images. The views may not overlap enough, or lack texture")
    return best, report


def undistort(model_dir: Path, image_dir: Path, out_dir: Path, names: Sequence[str], num_threads: int,
              progress: Callable) -> None:
    """pycolmap.undistort_images to PINHOLE: out_dir/images and out_dir/sparse (COLMAP layout)."""
    shutil.rmtree(out_dir, ignore_errors=True)
    out_dir.mkdir(parents=True)
    run_with_progress(
        lambda: pycolmap.undistort_images(out_dir, model_dir, image_dir, image_names=list(names),
                                          output_type="COLMAP", num_threads=num_threads),
        count_files(out_dir / "images"), len(names), "undistortion", "img", progress)
