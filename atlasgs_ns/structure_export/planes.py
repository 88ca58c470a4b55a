"""Planes fitted to the class-labelled faces of a semantic mesh: wall segments, and the floor and ceiling.

A mesh with more than FitConfig.sample_faces faces is first sampled (`fit_sample`: that many faces drawn at
random, each standing for its area times the sampling ratio), so that the fits cost the same on any mesh of a
surface however finely it was fused. The (sampled) faces are then pooled into cells (`pool_faces`): per cell and class the area-weighted centroid and the
area, with the cell's normal estimated from the neighbouring cells (PCA over a KD-tree neighbourhood), so that a fit
sees the surface at the scale of a few voxels rather than single TSDF triangles, whose normals scatter on a
rough surface. Cells stand for their centroids, weighted by area. Wall segments come
from repeated robust plane fits (`atlanta.ransac.fit_plane_ransac`: RANSAC plus a least-squares refit) on the near-vertical wall faces; each plane's inliers are split into runs along the
wall where they leave a gap, so two collinear walls stay two segments. A plane is n.p + d = 0, |n| = 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import List, Optional

import numpy as np
from jaxtyping import Bool, Float
from scipy.spatial import cKDTree

from atlasgs_ns.atlanta.ransac import Backend, fit_plane_ransac
from atlasgs_ns.fusion.mesh import TriangleMesh

OTHER, WALL, FLOOR, CEILING = 0, 1, 2, 3


REFERENCE_VOXEL = 0.01
"""The TSDF voxel (metres) the lengths of FitConfig() are written for: the indoor export's default."""


@dataclass
class FitConfig:
    """Thresholds of the plane fits (metres and degrees), for a mesh fused at REFERENCE_VOXEL; `for_voxel`
    scales the lengths (and areas) to another voxel."""

    distance: float = 0.03
    """RANSAC inlier distance."""
    cell: float = 0.03
    """Size of the cells the faces are pooled into."""
    normal_radius_cells: float = 4.0
    max_normal_neighbours: int = 40
    """A cell's normal: PCA of the cells of its class within normal_radius_cells cells (at most this many)."""
    max_wall_tilt_deg: float = 10.0
    """Walls: plane normal within this of horizontal (faces: within 2x this)."""
    max_horizontal_tilt_deg: float = 10.0
    """Floor and ceiling: plane normal within this of gravity."""
    max_face_angle_deg: float = 30.0
    """A face joins a plane only if its normal is within this of the plane's."""
    min_area: float = 0.2
    """Smallest inlier area (m^2) of a wall segment."""
    gap: float = 0.3
    """Inliers further apart than this along the wall start a new segment."""
    merge_angle_deg: float = 5.0
    merge_distance: float = 0.2
    """Runs of faces this parallel and this close to a wall's plane are layers of that wall and join it: a short
    training leaves second sheets a few cm beside its walls, which would otherwise be drawn as doubled walls."""
    max_planes: int = 32
    iterations: int = 2000
    sample: int = 20000
    """RANSAC hypotheses are scored on at most this many faces of the pool (inliers: all of them)."""
    patience: int = 30
    """Stop after this many plane fits in a row that yield no segment: on a mesh whose walls are several layers
    thick, fragments of the big walls' layers win RANSAC many times before a small wall's plane does."""
    refine_iterations: int = 3
    refine_band: float = 2.0
    """Each RANSAC plane is refitted (area-weighted least squares) this often to the cells within refine_band x
    distance of it before its inliers are taken: the plane moves to the middle of a surface thicker than the
    inlier band instead of staying on the slice the hypothesis cut."""
    consume_band: float = 3.0
    """Each wall run takes out of the pool, besides its members, the cells within consume_band x distance of its
    plane that face it and lie along it: the rest of the wall's thickness. They do not join its fit. Left in the
    pool, they win later fits as slanted second segments of the same wall. The plane stays on its slice of the
    slab, which costs the walls' offsets a little. 1 takes the members only."""
    direction_band: float = 3.0
    direction_trim: float = 1.0
    """Each segment's normal is refitted to its wall's slab: the wall cells within direction_band x distance of
    its plane that face it, along its extent less `gap` at each end (the corners, where the neighbouring walls'
    cells lie), then twice to those within direction_trim x distance of the refitted plane; the offset stays the
    members'. The members are one inlier slice of a slab a few bands thick, which can cross it diagonally; the
    slab's direction is the wall's. 0 = off."""
    direction_merge_deg: float = 3.0
    """Wall segments of one wall group whose azimuths lie within this of a wall direction's count towards it
    (structure.json 'wall_directions'); the rest start directions of their own."""
    group_link: float = 0.3
    """Wall segments whose floor lines come within this of each other belong to one wall group (a room's walls
    meet at its corners; the buildings of a block stand apart, each at its own yaw)."""
    group_merge_deg: float = 1.0
    """Directions of different wall groups within this of each other are one direction (the buildings of a
    street grid); further apart they stay two (buildings a couple of degrees apart are two directions)."""
    square_deg: float = 10.0
    """A wall direction within this of square to a direction of its own wall group with square_support times its
    support or more is set square to it: a building's or room's walls mostly meet at right angles, and a side seen
    end-on or through a few metres of mesh takes its direction from the well-seen side it meets. Chamfers and cut
    corners (further than square_deg off square) keep their own. 0 = off."""
    square_support: float = 4.0
    """How much more support the direction a weak one is squared to needs: a lower ratio lets a well-fitted side
    be squared to a larger but badly fitted slab."""
    sample_faces: int = 200_000
    """The fits run on at most this many faces of the mesh, drawn uniformly at random (seeded) and each weighted
    by its area times faces / sample_faces: an unbiased sample of the surface whose size, and so the fits' time
    and memory, does not grow with the face count of a finely fused mesh. Meshes with fewer faces are used whole."""
    seed: int = 0
    ransac_backend: Backend = "numpy"
    """atlanta.ransac's backend of the wall and plane fits: numpy (the same fit on machines with and without
    open3d, and faster than open3d's segment_plane on one thread), or "open3d" / "auto" (open3d where it imports)."""

    def for_voxel(self, voxel: float) -> "FitConfig":
        """These thresholds for a mesh fused at `voxel`: lengths scaled by voxel / REFERENCE_VOXEL, areas by
        its square."""
        k = voxel / REFERENCE_VOXEL
        return replace(self, distance=self.distance * k, cell=self.cell * k, gap=self.gap * k,
                       merge_distance=self.merge_distance * k, group_link=self.group_link * k,
                       min_area=self.min_area * k * k)


@dataclass
class FittedPlane:
    normal: Float[np.ndarray, "3"]
    offset: float
    inlier_area: float
    rms: float
    num_cells: int


@dataclass
class WallSegment(FittedPlane):
    """A planar wall: the plane, and its extent along the floor as a range of t = p . along."""

    along: Float[np.ndarray, "3"] = None  # horizontal unit vector in the wall plane (gravity x normal)
    t_range: tuple = (0.0, 0.0)
    height_range: tuple = (0.0, 0.0)
    """Range of p . gravity of the inlier faces."""
    tilt_deg: float = 0.0
    """Angle between the plane normal and the horizontal plane."""

    def endpoints(self, height: float, gravity: np.ndarray) -> Float[np.ndarray, "2 3"]:
        """The segment's two ends on the plane's line at `height` along gravity: p = t along + height g + s m,
        m the horizontal part of the normal."""
        g = np.asarray(gravity, dtype=np.float64)
        m = self.normal - (self.normal @ g) * g
        m /= np.linalg.norm(m)
        s = -(self.offset + height * float(self.normal @ g)) / float(self.normal @ m)
        return np.stack([t * self.along + height * g + s * m for t in self.t_range])

    @property
    def length(self) -> float:
        return float(self.t_range[1] - self.t_range[0])


@dataclass
class Faces:
    """What the fits need of a semantic mesh, computed once: per face (or pooled cell) [F] label, unit
    normal [F, 3], area [F] and centroid [F, 3]."""

    labels: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    centroids: np.ndarray
    cell: float = 0.0
    """0 for the mesh's own faces; else the size of the cells they were pooled into."""
    index: Optional[np.ndarray] = None
    """int [F] the mesh faces these are (a sample of the mesh, see `fit_sample`); None: all faces, in order."""


def faces_of(mesh, index: Optional[np.ndarray] = None, weight: float = 1.0) -> Faces:
    """Faces of a TriangleMesh (a Faces passes through): all of them, or those of `index` [K] with their areas
    times `weight`."""
    if isinstance(mesh, Faces):
        return mesh
    corners = mesh.faces if index is None else mesh.faces[index]
    tri = mesh.vertices[corners]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return Faces(face_probs(mesh, corners).argmax(axis=1), normals, 0.5 * weight * norm, tri.mean(axis=1),
                 index=index)


def fit_sample(mesh, config: FitConfig = FitConfig()) -> Faces:
    """Faces of a TriangleMesh for the fits: all of them up to config.sample_faces, else that many drawn without
    replacement (seeded by config.seed; `index` says which, sorted), each area scaled by faces / sample so that
    sums of area stay unbiased. A Faces passes through."""
    if isinstance(mesh, Faces) or mesh.num_faces <= config.sample_faces:
        return faces_of(mesh)
    rng = np.random.default_rng(config.seed)
    index = np.sort(rng.choice(mesh.num_faces, config.sample_faces, replace=False))
    return faces_of(mesh, index, mesh.num_faces / config.sample_faces)


def pool_faces(mesh, config: FitConfig = FitConfig()) -> Faces:
    """The faces (of a TriangleMesh or Faces) pooled into cells of config.cell per class and rough
    orientation: area-weighted centroid, summed area, and a PCA normal over the neighbouring cells of the same
    class and orientation (for class OTHER, which no fit uses, the faces' mean normal). A TriangleMesh is
    sampled first (`fit_sample`); faces already pooled at that size pass through."""
    faces = fit_sample(mesh, config)
    if faces.cell == config.cell:
        return faces
    keep = faces.areas > 0
    centroids, areas, labels = faces.centroids[keep], faces.areas[keep], faces.labels[keep].astype(np.int64)
    face_normals = faces.normals[keep]
    ijk = np.floor((centroids - centroids.min(0)) / config.cell).astype(np.int64)
    dims = ijk.max(0) + 1
    # faces of one class but of clearly different orientation (two walls at a corner) get cells of their own:
    # the normal rounded to one of 26 directions (within about 50 deg of each other)
    rounded = np.clip(np.rint(1.5 * face_normals), -1, 1).astype(np.int64) + 1
    orientation = (rounded[:, 0] * 3 + rounded[:, 1]) * 3 + rounded[:, 2]
    classes = labels.max(initial=0) + 1
    key = (((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]) * 27 + orientation) * classes + labels
    uniq, inverse = np.unique(key, return_inverse=True)
    area = np.bincount(inverse, weights=areas)
    centre = np.stack([np.bincount(inverse, weights=areas * centroids[:, k]) for k in range(3)], 1) / area[:, None]
    cell_labels = (uniq % classes).astype(np.int64)
    cell_groups = uniq % (27 * classes)  # class and rough orientation: a PCA neighbourhood stays on one wall
    mean_normals = np.stack([np.bincount(inverse, weights=areas * face_normals[:, k]) for k in range(3)], 1)
    mean_normals /= np.maximum(np.linalg.norm(mean_normals, axis=1, keepdims=True), 1e-12)
    normals = mean_normals.copy()
    for group in np.unique(cell_groups):
        if group % classes == OTHER:
            continue  # no fit uses the normals of cells of other things: they keep their faces' mean normal
        members = np.nonzero(cell_groups == group)[0]
        normals[members] = _pca_normals(centre[members], mean_normals[members], config)
    return Faces(cell_labels, normals, area, centre, config.cell)


def _pca_normals(points: Float[np.ndarray, "n 3"], fallback: Float[np.ndarray, "n 3"], config: FitConfig,
                 chunk: int = 65536) -> Float[np.ndarray, "n 3"]:
    """Per point, the least-variance axis of its neighbours within normal_radius_cells cells (at most
    max_normal_neighbours), on the side of `fallback`; `fallback` where fewer than 3 neighbours (a mesh
    coarser than the cells)."""
    tree = cKDTree(points)
    out = np.array(fallback, dtype=np.float64, copy=True)
    k = min(config.max_normal_neighbours, len(points))
    for start in range(0, len(points), chunk):
        rows = slice(start, min(start + chunk, len(points)))
        dist, idx = tree.query(points[rows], k=k, distance_upper_bound=config.normal_radius_cells * config.cell)
        dist, idx = dist.reshape(len(dist), -1), idx.reshape(len(idx), -1)
        valid = np.isfinite(dist)
        count = valid.sum(1)
        # neighbours relative to the query point (small numbers: float32 is exact enough), 0 where missing;
        # the scatter matrix from sums: sum d d^T - count mean mean^T
        rel = (points[np.where(valid, idx, 0)] - points[rows][:, None]).astype(np.float32)
        rel *= valid[..., None]
        mean = rel.sum(1, dtype=np.float64) / np.maximum(count, 1)[:, None]
        cov = np.einsum("nki,nkj->nij", rel, rel, dtype=np.float64) - count[:, None, None] * (
            mean[:, :, None] * mean[:, None, :])
        axis = np.linalg.eigh(cov)[1][:, :, 0]
        axis *= np.where(np.sum(axis * out[rows], axis=1) < 0, -1.0, 1.0)[:, None]
        enough = count >= 3
        out[rows][enough] = axis[enough]  # out[rows] is a view: the rows are written in place
    return out


def face_probs(mesh: TriangleMesh, corners: Optional[np.ndarray] = None) -> Float[np.ndarray, "f c"]:
    """Mean of the three vertices' class probabilities per face (of `corners` [F, 3], default the mesh's faces)."""
    if mesh.vertex_probs is None:
        raise ValueError("the mesh has no class probabilities (export it with --semantic-mesh)")
    p, f = mesh.vertex_probs, mesh.faces if corners is None else corners
    return (p[f[:, 0]] + p[f[:, 1]] + p[f[:, 2]]) / 3.0


def _weighted_rms(dist: np.ndarray, weight: np.ndarray) -> float:
    return float(math.sqrt(np.sum(weight * dist**2) / max(np.sum(weight), 1e-12)))


def _runs(t: np.ndarray, gap: float) -> List[np.ndarray]:
    """Index arrays of the runs of sorted t with no gap wider than `gap`."""
    order = np.argsort(t)
    breaks = np.nonzero(np.diff(t[order]) > gap)[0] + 1
    return np.split(order, breaks)


def fit_class_plane(mesh, label: int, gravity: np.ndarray, config: FitConfig = FitConfig()
                    ) -> Optional[FittedPlane]:
    """The dominant horizontal plane of the faces (TriangleMesh or Faces) labelled `label` (floor or ceiling), normal along
    +gravity; None with too few such faces."""
    g = np.asarray(gravity, dtype=np.float64)
    faces = pool_faces(mesh, config)
    labels, normals, areas = faces.labels, faces.normals, faces.areas
    cos_max = math.cos(math.radians(2 * config.max_horizontal_tilt_deg))
    keep = (labels == label) & (np.abs(normals @ g) >= cos_max) & (areas > 0)
    if keep.sum() < 10:
        return None
    centroids = faces.centroids[keep]
    normal, offset = _ransac(centroids, config, np.random.default_rng(config.seed), config.seed)
    if normal @ g < 0:
        normal, offset = -normal, -offset
    if normal @ g < math.cos(math.radians(config.max_horizontal_tilt_deg)):
        return None
    inl = np.abs(centroids @ normal + offset) <= config.distance
    weights = areas[keep][inl]
    normal, offset = _weighted_plane(centroids[inl], weights, normal)
    dist = centroids[inl] @ normal + offset
    return FittedPlane(normal, float(offset), float(weights.sum()), _weighted_rms(dist, weights), int(inl.sum()))


def _ransac(points: np.ndarray, config: FitConfig, rng: np.random.Generator, seed: int) -> tuple[np.ndarray, float]:
    """RANSAC plane (normal, offset) of points [N, 3], hypotheses scored on at most `config.sample` of them."""
    sample = points if len(points) <= config.sample else points[rng.choice(len(points), config.sample, replace=False)]
    fit = fit_plane_ransac(sample, config.distance, config.iterations, seed, config.ransac_backend)
    return fit.normal, fit.offset


def _weighted_centroid(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean [3] of points [N, 3] with weights [N]."""
    return (weights[:, None] * points).sum(0) / weights.sum()


def _weighted_plane(points: np.ndarray, weights: np.ndarray, like: np.ndarray) -> tuple[np.ndarray, float]:
    """Area-weighted total least-squares plane of points [N, 3], its normal on the side of `like`."""
    centroid = _weighted_centroid(points, weights)
    normal = np.linalg.svd((points - centroid) * np.sqrt(weights)[:, None], full_matrices=False)[2][-1]
    if normal @ like < 0:
        normal = -normal
    return normal, -float(normal @ centroid)


def fit_wall_segments(mesh, gravity: np.ndarray, inside: Optional[np.ndarray] = None,
                      config: FitConfig = FitConfig()) -> List[WallSegment]:
    """Planar wall segments of the wall-labelled, near-vertical faces (of a TriangleMesh or its Faces),
    largest inlier area first.

    inside: a point [3] on the room side (e.g. the mean camera centre); normals are oriented towards it.
    """
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    faces = pool_faces(mesh, config)
    labels, normals, areas = faces.labels, faces.normals, faces.areas
    sin_max = math.sin(math.radians(2 * config.max_wall_tilt_deg))
    keep = (labels == WALL) & (np.abs(normals @ g) <= sin_max) & (areas > 0)
    points = faces.centroids[keep]
    weights, face_normals = areas[keep], normals[keep]
    cos_face = math.cos(math.radians(config.max_face_angle_deg))
    free = np.ones(len(points), dtype=bool)
    groups: List[np.ndarray] = []
    sin_plane = math.sin(math.radians(config.max_wall_tilt_deg))
    rng = np.random.default_rng(config.seed)
    fruitless = 0
    for attempt in range(4 * config.max_planes):
        if (len(groups) >= config.max_planes or free.sum() < 10 or weights[free].sum() < config.min_area
                or fruitless >= config.patience):
            break
        pool = np.nonzero(free)[0]
        normal, offset = _ransac(points[pool], config, rng, config.seed + attempt)
        for _ in range(config.refine_iterations):
            band = pool[(np.abs(points[pool] @ normal + offset) <= config.refine_band * config.distance)
                        & (np.abs(face_normals[pool] @ normal) >= cos_face)]
            if len(band) < 3:
                break
            normal, offset = _weighted_plane(points[band], weights[band], normal)
        distance = np.abs(points[pool] @ normal + offset)
        # faces of a neighbouring wall near the corner are close to the plane but face elsewhere: they stay
        facing = np.abs(face_normals[pool] @ normal) >= cos_face
        near = distance <= config.distance
        members = pool[near & facing]
        fruitless += 1
        if len(members) < 3 or abs(normal @ g) > sin_plane:
            free[pool[near]] = False  # not a wall plane: its faces leave the pool
            continue
        free[members] = False
        along = np.cross(g, normal)
        along /= np.linalg.norm(along)
        member_t = points[members] @ along
        slab = pool[(distance <= config.consume_band * config.distance) & facing]  # see FitConfig.consume_band
        slab_t = points[slab] @ along
        for run in _runs(member_t, config.gap):
            idx = members[run]
            if weights[idx].sum() < config.min_area or len(idx) < 3:
                continue
            groups.append(idx)
            fruitless = 0
            free[slab[(slab_t >= member_t[run].min()) & (slab_t <= member_t[run].max())]] = False
    groups = _merge_layers(groups, points, weights, g, inside, config)
    segments = [_segment(points[idx], weights[idx], g, inside) for idx in groups]
    if config.direction_band > 0:  # see FitConfig.direction_band
        segments = [_refined_direction(seg, idx, points, weights, face_normals, g, cos_face, config)
                    for seg, idx in zip(segments, groups)]
    segments.sort(key=lambda s: -s.inlier_area)
    return segments


def _merge_layers(groups: List[np.ndarray], points: np.ndarray, weights: np.ndarray, g: np.ndarray,
                  inside: Optional[np.ndarray], config: FitConfig) -> List[np.ndarray]:
    """Joins the runs that are layers of one wall (a reconstructed wall is thicker than the RANSAC band):
    normals within merge_angle_deg, the run's centroid within merge_distance of the wall's plane, and
    overlapping (up to `gap`) along it. Largest first; each join refits the plane."""
    cos_merge = math.cos(math.radians(config.merge_angle_deg))
    merged: List[tuple] = []  # (segment, indices)
    for idx in sorted(groups, key=lambda i: -weights[i].sum()):
        seg = _segment(points[idx], weights[idx], g, inside)
        centroid = _weighted_centroid(points[idx], weights[idx])
        for k, (wall, members) in enumerate(merged):
            t = points[idx] @ wall.along
            if (seg.normal @ wall.normal >= cos_merge and abs(centroid @ wall.normal + wall.offset) <= config.merge_distance
                    and t.min() <= wall.t_range[1] + config.gap and t.max() >= wall.t_range[0] - config.gap):
                joined = np.concatenate([members, idx])
                merged[k] = (_segment(points[joined], weights[joined], g, inside), joined)
                break
        else:
            merged.append((seg, idx))
    return [members for _, members in merged]


def _segment(points: np.ndarray, weights: np.ndarray, g: np.ndarray, inside: Optional[np.ndarray]) -> WallSegment:
    """Least-squares plane (area-weighted) of one run of wall faces and its extent."""
    centroid = _weighted_centroid(points, weights)
    normal, offset = _weighted_plane(points, weights, np.asarray(inside) - centroid if inside is not None else
                                     np.ones(3))
    return _wall_segment(points, weights, normal, offset, g)


def _wall_segment(points: np.ndarray, weights: np.ndarray, normal: np.ndarray, offset: float,
                  g: np.ndarray) -> WallSegment:
    """One run of wall faces (points [n, 3], weights [n]) as a segment of the plane (normal, offset): its extent
    along the wall and in height, inlier area and RMS distance."""
    along = np.cross(g, normal)
    along /= np.linalg.norm(along)
    t = points @ along
    h = points @ g
    dist = points @ normal + offset
    lo, hi = np.percentile(t, [0.5, 99.5])
    return WallSegment(normal=normal, offset=offset, inlier_area=float(weights.sum()), rms=_weighted_rms(dist, weights),
                       num_cells=int(len(points)), along=along, t_range=(float(lo), float(hi)),
                       height_range=(float(h.min()), float(h.max())),
                       tilt_deg=float(math.degrees(math.asin(min(1.0, abs(normal @ g))))))


def _refined_direction(seg: WallSegment, idx: np.ndarray, points: np.ndarray, weights: np.ndarray,
                       face_normals: np.ndarray, g: np.ndarray, cos_face: float, config: FitConfig) -> WallSegment:
    """`seg` (the least-squares plane of its members, indices `idx` into the wall cells points [N, 3], weights [N],
    face_normals [N, 3]) with its normal refitted to its slab (FitConfig.direction_band); unchanged where its
    extent is shorter than two gaps or the slab has fewer than 3 cells."""
    lo, hi = seg.t_range[0] + config.gap, seg.t_range[1] - config.gap
    if hi <= lo:
        return seg
    t = points @ seg.along
    along_it = np.nonzero((t >= lo) & (t <= hi))[0]  # the bands below only look at these cells
    cells, cell_weights, cell_normals = points[along_it], weights[along_it], face_normals[along_it]
    normal, offset = seg.normal, seg.offset
    for band in (config.direction_band, config.direction_trim, config.direction_trim):
        slab = (np.abs(cells @ normal + offset) <= band * config.distance) & (np.abs(cell_normals @ normal) >= cos_face)
        if slab.sum() < 3:
            return seg
        normal, offset = _weighted_plane(cells[slab], cell_weights[slab], normal)
    members, w = points[idx], weights[idx]
    return _wall_segment(members, w, normal, -float(normal @ _weighted_centroid(members, w)), g)
