"""The scene suite: named synthetic scenes that vary what real captures vary, plus any converted real captures.

Each entry fixes everything `make_scene` needs (shape, path, views, world rotation, prior and SfM error
models, seed), so `atlasgs-make-scene OUT --suite cpu` writes the same files on every run. Entries marked
`held_out` are the third that nobody tunes on: benchmarks report them apart. The "gpu" suite is the same
scenes at full size (640x480, 120 views, covisible matching).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import List, Optional

from .priors import PriorErrorModel
from .sfm_errors import SfmErrorModel

SUITES = ("cpu", "gpu")
DEFAULT_EXTRA_SCENES = Path("scenes/real")
"""Folder of converted real captures that joins the suite when present (each sub-folder one scene)."""

# prior error models (beyond the default affine warp of PriorErrorModel())
WARP_LARGE = PriorErrorModel(depth_warp=0.10)
OBJECTS = PriorErrorModel(depth_warp=0.06, depth_object_range=0.08)
EDGES = PriorErrorModel(depth_warp=0.06, depth_edge_blur_px=3.0, label_blobs=4, label_blob_radius=0.12)
MIXED = PriorErrorModel(depth_warp=0.08, depth_object_range=0.06, depth_edge_blur_px=2.0)
# SfM error models: real COLMAP output leaves bare walls and ceilings near empty and has a tail off the surface
SFM_REAL = SfmErrorModel(keep_wall=0.5, keep_ceiling=0.3, keep_floor=0.8, outlier_fraction=0.08,
                         outlier_scale=0.04, outlier_dof=1.5)
SFM_SPARSE = SfmErrorModel(keep_other=0.7, keep_wall=0.2, keep_ceiling=0.0, keep_floor=0.5,
                           outlier_fraction=0.15, outlier_scale=0.06, outlier_dof=1.2)


@dataclass(frozen=True)
class SuiteScene:
    """One suite member: the arguments of `make_scene` at the CPU size (the gpu suite scales them up)."""

    name: str
    what: str  # one line: what this scene varies
    seed: int
    kind: str = "indoor"  # indoor | urban
    room: str = "convex"
    trajectory: Optional[str] = None
    num_views: int = 32
    rotate_world: bool = False
    disparity: bool = False
    num_objects: Optional[int] = None
    num_buildings: Optional[int] = None
    errors: PriorErrorModel = field(default_factory=PriorErrorModel)
    sfm_errors: SfmErrorModel = field(default_factory=SfmErrorModel)
    held_out: bool = False

    def preset(self, suite: str) -> str:
        size = "small" if suite == "cpu" else "full"
        return size if self.kind == "indoor" else f"urban-{size}"

    def make_scene_kwargs(self, suite: str) -> dict:
        """Keyword arguments of make_scene (besides the output folder) for this entry in `suite`."""
        return dict(
            preset=self.preset(suite), seed=self.seed, rotate_world=self.rotate_world, disparity=self.disparity,
            num_views=self.num_views if suite == "cpu" else 120, error_model=self.errors, room=self.room,
            trajectory=self.trajectory, sfm_errors=self.sfm_errors, num_objects=self.num_objects,
            num_buildings=self.num_buildings,
            suite={"suite": suite, "name": self.name, "held_out": self.held_out, "what": self.what},
        )

    def record(self) -> dict:
        return {**asdict(self), "errors": self.errors.to_dict(), "sfm_errors": self.sfm_errors.to_dict()}


CPU_SCENES: List[SuiteScene] = [
    SuiteScene("box-rot", "convex oblique room, rotated world, real-like SfM", 101, rotate_world=True,
               sfm_errors=SFM_REAL),
    SuiteScene("l-room", "L-shaped room, larger smooth warp", 102, room="l", rotate_world=True, errors=WARP_LARGE,
               sfm_errors=SFM_REAL),
    SuiteScene("u-room", "U-shaped room, relative disparity with per-object errors", 103, room="u", num_views=36,
               disparity=True, errors=OBJECTS, sfm_errors=SFM_REAL),
    SuiteScene("two-rooms", "two rooms joined by a doorway, 40 views", 104, room="two-rooms", num_views=40,
               rotate_world=True, sfm_errors=SFM_REAL),
    SuiteScene("corridor", "a corridor with a bend, blur across depth edges, wrong-class blobs", 105,
               room="corridor", num_objects=1, errors=EDGES, sfm_errors=SFM_REAL),
    SuiteScene("skewed-l", "L room with walls not at right angles, sparse SfM with a heavy tail", 106,
               room="skewed-l", rotate_world=True, sfm_errors=SFM_SPARSE),
    SuiteScene("close-walls", "U room seen from close to bare walls and up at the ceiling", 107, room="u",
               trajectory="close", num_views=36, rotate_world=True, errors=WARP_LARGE, sfm_errors=SFM_REAL),
    SuiteScene("urban-a", "urban block, six buildings", 108, kind="urban", errors=WARP_LARGE, sfm_errors=SFM_REAL),
    # held out: nobody tunes on these
    SuiteScene("ho-l-close", "L room, close to walls, rotated, relative disparity, sparse SfM", 201, room="l",
               trajectory="close", num_views=28, rotate_world=True, disparity=True, errors=MIXED,
               sfm_errors=SFM_SPARSE, held_out=True),
    SuiteScene("ho-two-rooms", "two rooms, rotated, per-object errors and edge blur", 202, room="two-rooms",
               num_views=36, rotate_world=True, errors=MIXED, sfm_errors=SFM_REAL, held_out=True),
    SuiteScene("ho-box-24", "convex room from 24 views, relative disparity, sparse SfM", 203, num_views=24,
               disparity=True, errors=OBJECTS, sfm_errors=SFM_SPARSE, held_out=True),
    SuiteScene("ho-urban-b", "urban block, eight buildings, rotated, relative disparity", 204, kind="urban",
               num_buildings=8, rotate_world=True, disparity=True, errors=OBJECTS, sfm_errors=SFM_SPARSE,
               held_out=True),
]


def suite_scenes(suite: str) -> List[SuiteScene]:
    """The entries of a suite ("cpu" or "gpu": the same scenes at two sizes)."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {list(SUITES)}")
    return list(CPU_SCENES)


def select(scenes: List[SuiteScene], names: Optional[str]) -> List[SuiteScene]:
    """The entries named in the comma-separated `names` (None or empty: all), in suite order."""
    if not names:
        return scenes
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = {s.name for s in scenes}
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise ValueError(f"unknown suite scene(s) {unknown}; the suite has {sorted(known)}")
    return [s for s in scenes if s.name in wanted]


@dataclass(frozen=True)
class ExtraScene:
    """A scene folder that joins the suite as it is (a converted real capture; reported in its own group)."""

    name: str
    path: Path


def extra_scenes(root: Optional[Path]) -> List[ExtraScene]:
    """Every scene folder (one with a scene.json or a sparse/ model) directly under `root`, sorted by name;
    none where root is None or absent, so the suite runs the same without the copies."""
    if root is None or not Path(root).is_dir():
        return []
    found = [p for p in sorted(Path(root).iterdir()) if p.is_dir() and ((p / "scene.json").is_file() or (p / "sparse").is_dir())]
    return [ExtraScene(f"real-{p.name}", p) for p in found]


def default_extra_root() -> Optional[Path]:
    return DEFAULT_EXTRA_SCENES if DEFAULT_EXTRA_SCENES.is_dir() else None

