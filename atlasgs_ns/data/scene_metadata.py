"""What the `atlasgs-data` dataparser hands the model and the dataset: one typed object per split.

It travels in `DataparserOutputs.metadata[SCENE_METADATA_KEY]`; the only other keys are nerfstudio's own
`points3D_xyz` / `points3D_rgb`, which nerfstudio's pipeline turns into the model's seed points (splatfacto
reads them too). Everything the model needs from the scene is here, already read and voted: the model reads
no file and no untyped key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Literal, Mapping, Optional

from jaxtyping import Bool, Float, Int64, UInt8
from torch import Tensor

from atlasgs_ns.data.contract import SceneKind

SCENE_METADATA_KEY = "atlasgs_scene"


@dataclass(frozen=True)
class TrackObservations:
    """SfM track observations of the split's images: which point is seen where."""

    point_index: Int64[Tensor, "M"]
    """Row of the point in `SfMPoints`."""
    image_index: Int64[Tensor, "M"]
    """Index of the image in the split."""
    xy: Float[Tensor, "M 2"]
    """Keypoint pixel positions in the (downscaled) maps, COLMAP convention (pixel centres at +0.5)."""


@dataclass(frozen=True)
class SfMPoints:
    """The COLMAP model's 3D points, in nerfstudio's normalised frame."""

    xyz: Float[Tensor, "P 3"]
    rgb: UInt8[Tensor, "P 3"]
    ids: Int64[Tensor, "P"]
    """COLMAP point ids, ascending."""
    error: Float[Tensor, "P"]
    """Reprojection errors (pixels)."""
    observations: TrackObservations
    labels: Optional[Int64[Tensor, "P"]]
    """Majority class of the `semantics/` labels over each point's track (-1: no vote). None without
    semantics, and on the held-out splits (only the training split initialises the model)."""


@dataclass(frozen=True)
class PriorFiles:
    """The per-image map files of the split, in its image order; None where the folder is absent or not loaded
    (its loss is then off)."""

    semantics: Optional[List[Path]]
    depth: Optional[List[Path]]
    normals: Optional[List[Path]]

    @property
    def has_semantics(self) -> bool:
        return self.semantics is not None

    @property
    def has_depth(self) -> bool:
        return self.depth is not None

    @property
    def has_normals(self) -> bool:
        return self.normals is not None


@dataclass(frozen=True)
class PriorSeeds:
    """Anchor seeds back-projected from the depth priors (`depth_seed_stride` > 0, training split only)."""

    xyz: Float[Tensor, "S 3"]
    """Normalised frame."""
    rgb: UInt8[Tensor, "S 3"]


@dataclass(frozen=True)
class PriorPlanePoints:
    """Floor and ceiling pixels of the training images' aligned depth priors, back-projected and labelled by the
    pseudo-labels (training split with depth priors and semantics only): the planes' evidence where SfM has no
    points on them (bare ceilings)."""

    xyz: Float[Tensor, "S 3"]
    """Normalised frame."""
    labels: Int64[Tensor, "S"]
    """2 floor, 3 ceiling (the contract's classes)."""


@dataclass(frozen=True)
class PriorDepthAlignment:
    """Per training image, the scale and shift that map its affine-invariant depth prior to the metric depth
    of the SfM points it observes (or, for views with too few, of the other views' aligned priors), converted
    to the normalised frame: a * prior + b is the z-depth there, or its inverse for disparity priors."""

    scale_shift: Float[Tensor, "N 2"]
    usable: Bool[Tensor, "N"]
    """Whether the image has an alignment within the dataparser's `depth_seed_max_error`."""


@dataclass(frozen=True)
class SceneMetadata:
    scene_dir: Path
    scene_json: Path
    """SCENE/scene.json (it may not exist): the file that error messages about the scene's kind name."""
    scene_kind: Optional[SceneKind]
    """scene.json's "kind"; None when the scene does not say (the method's own kind applies)."""
    units: str
    depth_prior_kind: Literal["depth", "disparity"]
    downscale_factor: int
    dataparser_scale: float
    """Normalised length per scene unit."""
    dataparser_transform: Float[Tensor, "3 4"]
    """Original (`sparse/0`) frame -> normalised frame, before the scale."""
    camera_centres: Float[Tensor, "N 3"]
    """Camera centres of the split, normalised frame."""
    image_stems: List[str]
    points: SfMPoints
    priors: PriorFiles
    prior_seeds: Optional[PriorSeeds] = None
    prior_alignment: Optional[PriorDepthAlignment] = None
    """Training split with depth priors only."""
    prior_plane_points: Optional[PriorPlanePoints] = None


def scene_metadata(metadata: Optional[Mapping]) -> SceneMetadata:
    """The SceneMetadata of a dataparser's (or dataset's) metadata; a clear error for any other dataparser."""
    found = (metadata or {}).get(SCENE_METADATA_KEY)
    if not isinstance(found, SceneMetadata):
        raise ValueError("atlasgs needs the atlasgs-data dataparser (its scene metadata is missing): "
                         "train with `ns-train atlasgs --data SCENE` or add `atlasgs-data` after the method's options")
    return found
