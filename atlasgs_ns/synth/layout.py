"""Atlanta-world scene geometry: rooms and urban blocks as labelled triangle meshes.

Everything here lives in the *canonical* frame (z up, floor/ground at z = 0). The optional world
rotation is applied later (`world.py`), so the generators stay simple.

Classes follow the contract: 0 other, 1 wall, 2 floor, 3 ceiling.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import Delaunay

OTHER, WALL, FLOOR, CEILING = 0, 1, 2, 3
CLASS_COLORS = np.array(
    [[0.85, 0.35, 0.20], [0.20, 0.45, 0.85], [0.30, 0.75, 0.30], [0.90, 0.85, 0.30]], dtype=np.float64
)


@dataclass
class Surface:
    """One planar surface with its texture parameters.

    `origin`, `u_axis`, `v_axis` span the plane (canonical frame); texture coordinates are
    (p - origin) . u_axis and (p - origin) . v_axis, in metres, so textures are view-consistent.
    """

    label: int
    texture: str  # wall | ceiling | floor | object | ground | facade | roof
    color: np.ndarray  # [3] base albedo in [0, 1]
    seed: int
    origin: np.ndarray  # [3]
    u_axis: np.ndarray  # [3] unit
    v_axis: np.ndarray  # [3] unit
    part: int = -1  # object this surface belongs to (a box's sides and top share one); -1: its own object


@dataclass
class SceneGeometry:
    """A labelled triangle mesh in the canonical frame.

    vertices [V, 3] float64, triangles [F, 3] int64, face_labels [F] uint8,
    face_surface [F] int64 index into `surfaces`.
    """

    kind: str  # indoor | urban
    vertices: np.ndarray
    triangles: np.ndarray
    face_labels: np.ndarray
    face_surface: np.ndarray
    surfaces: list[Surface]
    floor_polygon: np.ndarray | None  # [N, 2] room outline (CCW) or None for urban
    ceiling_height: float | None
    wall_directions_deg: list[float]  # horizontal wall directions, canonical frame, in [0, 180)
    obstacles: list[np.ndarray] = field(default_factory=list)  # [M, 2] convex footprints (CCW)
    obstacle_heights: list[float] = field(default_factory=list)
    building_count: int = 0  # urban: obstacles[:building_count] are the buildings, the rest street objects
    extent: float = 0.0  # half size of the ground (urban) or room radius (indoor)

    def face_objects(self) -> np.ndarray:
        """[F] int64 object id per face: the surface's part, or a distinct id for a surface that is its own object."""
        ids = np.array([s.part if s.part >= 0 else 1_000_000 + k for k, s in enumerate(self.surfaces)], np.int64)
        return ids[self.face_surface]


class _MeshBuilder:
    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.surface_ids: list[np.ndarray] = []
        self.surfaces: list[Surface] = []
        self._num_vertices = 0

    def add(self, verts: np.ndarray, tris: np.ndarray, surface: Surface) -> None:
        self.surfaces.append(surface)
        self.vertices.append(verts)
        self.triangles.append(tris + self._num_vertices)
        self.labels.append(np.full(len(tris), surface.label, dtype=np.uint8))
        self.surface_ids.append(np.full(len(tris), len(self.surfaces) - 1, dtype=np.int64))
        self._num_vertices += len(verts)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self.vertices).astype(np.float64),
            np.concatenate(self.triangles).astype(np.int64),
            np.concatenate(self.labels),
            np.concatenate(self.surface_ids),
        )


def tessellate_rectangle(
    origin: np.ndarray, u_vec: np.ndarray, v_vec: np.ndarray, max_edge: float
) -> tuple[np.ndarray, np.ndarray]:
    """Grid-tessellate the rectangle origin + a*u_vec + b*v_vec, a, b in [0, 1].

    Returns vertices [V, 3] and triangles [F, 3] whose normal is u_vec x v_vec.
    """
    nu = max(1, int(np.ceil(np.linalg.norm(u_vec) / max_edge)))
    nv = max(1, int(np.ceil(np.linalg.norm(v_vec) / max_edge)))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = origin + a.reshape(-1, 1) * u_vec + b.reshape(-1, 1) * v_vec
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    v00, v10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    v01, v11 = idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return verts, tris


def tessellate_convex_polygon(polygon: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a convex CCW polygon [N, 2] with edges <= ~max_edge.

    Boundary points sampled at <= max_edge plus an interior grid, then Delaunay (exact for a
    convex point set whose hull is the polygon). Returns points [V, 2] and CCW triangles [F, 3].
    """
    boundary = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / max_edge)))
        boundary.append(a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a))
    boundary = np.concatenate(boundary)
    lo, hi = polygon.min(0), polygon.max(0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], max_edge), np.arange(lo[1], hi[1], max_edge), indexing="ij")
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    grid = grid[signed_distance_inside(grid, polygon) > 0.35 * max_edge]
    points = np.concatenate([boundary, grid])
    tris = Delaunay(points).simplices.astype(np.int64)
    e1, e2 = points[tris[:, 1]] - points[tris[:, 0]], points[tris[:, 2]] - points[tris[:, 0]]
    cw = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < 0
    tris[cw] = tris[cw][:, [0, 2, 1]]
    return points, tris


def is_convex(polygon: np.ndarray) -> bool:
    """Whether a CCW polygon [N, 2] turns left (or goes straight) at every corner."""
    e1 = np.roll(polygon, -1, 0) - polygon
    e2 = np.roll(polygon, -2, 0) - np.roll(polygon, -1, 0)
    return bool(np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] >= -1e-12))


def polygon_contains(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """[N] bool: points [N, 2] strictly inside the simple polygon [M, 2] (even-odd rule; any orientation)."""
    x, y = points[:, 0:1], points[:, 1:2]
    a, b = polygon[None], np.roll(polygon, -1, 0)[None]
    crosses = (a[..., 1] > y) != (b[..., 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    return (np.sum(crosses & (x < x_cross), axis=1) % 2) == 1


def segment_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """[N] Euclidean distance from points [N, 2] to the closed outline of the polygon [M, 2]."""
    a, b = polygon[None], np.roll(polygon, -1, 0)[None]
    ab = b - a
    t = np.clip(np.sum((points[:, None] - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(1)


def inside_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Signed distance [N] from points [N, 2] to the boundary of a simple CCW polygon, > 0 inside: the
    half-plane form of `signed_distance_inside` for convex outlines, the distance to the nearest edge with
    the even-odd inside test for the others (the half-plane form is wrong at a reflex corner)."""
    if is_convex(polygon):
        return signed_distance_inside(points, polygon)
    distance = segment_distance(points, polygon)
    return np.where(polygon_contains(points, polygon), distance, -distance)


def triangulate_simple_polygon(polygon: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation [N - 2, 3] (CCW, indices into the CCW simple polygon [N, 2]); corners on a
    straight line are clipped without a triangle."""
    index = list(range(len(polygon)))
    triangles = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    scale = float(np.ptp(polygon, axis=0).max()) ** 2
    while len(index) > 3:
        for k in range(len(index)):
            i0, i1, i2 = index[k - 1], index[k], index[(k + 1) % len(index)]
            p0, p1, p2 = polygon[i0], polygon[i1], polygon[i2]
            turn = cross(p0, p1, p2)
            if abs(turn) <= 1e-12 * scale:  # a straight corner: drop it
                index.pop(k)
                break
            if turn < 0:
                continue
            others = [polygon[j] for j in index if j not in (i0, i1, i2)]
            if any(cross(p0, p1, q) >= 0 and cross(p1, p2, q) >= 0 and cross(p2, p0, q) >= 0 for q in others):
                continue
            triangles.append((i0, i1, i2))
            index.pop(k)
            break
        else:
            raise ValueError("polygon is not simple (no ear left to clip)")
    if len(index) == 3 and abs(cross(*polygon[index])) > 1e-12 * scale:
        triangles.append(tuple(index))
    return np.array(triangles, dtype=np.int64).reshape(-1, 3)


def subdivide_triangle(a: np.ndarray, b: np.ndarray, c: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Split the CCW triangle a, b, c [2] into k^2 similar ones with edges <= max_edge. Returns points [V, 2]
    and CCW triangles [k^2, 3]."""
    longest = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
    k = max(1, int(np.ceil(longest / max_edge)))
    ij = [(i, j) for i in range(k + 1) for j in range(k + 1 - i)]
    row = {key: n for n, key in enumerate(ij)}
    points = np.array([a + (i / k) * (b - a) + (j / k) * (c - a) for i, j in ij])
    tris = []
    for i, j in ij:
        if i + j < k:
            tris.append((row[i, j], row[i + 1, j], row[i, j + 1]))
        if i + j < k - 1:
            tris.append((row[i + 1, j], row[i + 1, j + 1], row[i, j + 1]))
    return points, np.array(tris, dtype=np.int64)


def tessellate_polygon(polygon: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a simple CCW polygon [N, 2] with edges <= ~max_edge: `tessellate_convex_polygon` for a convex
    one, else ear clipping with each ear split uniformly (Delaunay of a non-convex point set fills the notches).
    Returns points [V, 2] and CCW triangles [F, 3]."""
    if is_convex(polygon):
        return tessellate_convex_polygon(polygon, max_edge)
    points, tris, offset = [], [], 0
    for ear in triangulate_simple_polygon(polygon):
        p, t = subdivide_triangle(*polygon[ear], max_edge)
        points.append(p)
        tris.append(t + offset)
        offset += len(p)
    return np.concatenate(points), np.concatenate(tris)


def signed_distance_inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance [N] from points [N, 2] to the boundary of a convex CCW polygon; > 0 inside."""
    dist = np.full(len(points), np.inf)
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        edge = (b - a) / np.linalg.norm(b - a)
        inward = np.array([-edge[1], edge[0]])
        dist = np.minimum(dist, (points - a) @ inward)
    return dist


def _rotate2d(points: np.ndarray, angle: float) -> np.ndarray:
    """Rotate points [N, 2] counter-clockwise by angle (radians)."""
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def _add_prism(
    builder: _MeshBuilder,
    footprint: np.ndarray,
    z0: float,
    z1: float,
    side_label: int,
    side_texture: str,
    top_label: int,
    top_texture: str,
    color: np.ndarray,
    seed: int,
    max_edge: float,
    top_color: np.ndarray | None = None,
    part: int = -1,
) -> None:
    """Extrude a convex CCW footprint [N, 2] from z0 to z1: outward side faces and a top (no bottom), all
    surfaces of object `part`."""
    for i in range(len(footprint)):
        a, b = footprint[i], footprint[(i + 1) % len(footprint)]
        a3, b3 = np.array([a[0], a[1], z0]), np.array([b[0], b[1], z0])
        up = np.array([0.0, 0.0, z1 - z0])
        verts, tris = tessellate_rectangle(a3, b3 - a3, up, max_edge)  # normal (b-a) x z: outward for CCW
        builder.add(verts, tris, Surface(side_label, side_texture, color, seed * 101 + i, a3, _unit(b3 - a3), _unit(up),
                                         part))
    pts, tris = tessellate_convex_polygon(footprint, max_edge)
    verts = np.concatenate([pts, np.full((len(pts), 1), z1)], 1)
    origin = np.array([0.0, 0.0, z1])
    builder.add(
        verts,
        tris,
        Surface(top_label, top_texture, color if top_color is None else top_color, seed * 101 + 99, origin,
                np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), part),
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _direction_deg(a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    return float(np.degrees(np.arctan2(d[1], d[0])) % 180.0)


def room_polygon(rng: np.random.Generator) -> np.ndarray:
    """A convex 5-7-sided room outline [N, 2] (CCW): a rectangle with 1-3 corners cut at random angles,
    rotated by a random yaw, so it has both right-angled and oblique corners."""
    width, depth = rng.uniform(5.0, 6.8), rng.uniform(4.2, 5.6)
    corners = np.array([[-width / 2, -depth / 2], [width / 2, -depth / 2], [width / 2, depth / 2], [-width / 2, depth / 2]])
    num_cuts = int(rng.integers(1, 4))
    cut_corners = set(rng.choice(4, size=num_cuts, replace=False).tolist())
    limit = 0.3 * min(width, depth)
    outline = []
    for i, corner in enumerate(corners):
        if i not in cut_corners:
            outline.append(corner)
            continue
        prev_c, next_c = corners[i - 1], corners[(i + 1) % 4]
        a, b = rng.uniform(0.7, limit), rng.uniform(0.7, limit)
        while abs(a - b) < 0.25:  # avoid exactly 45-degree cuts: keep the angles arbitrary
            b = rng.uniform(0.7, limit)
        outline.append(corner + a * _unit(prev_c - corner))
        outline.append(corner + b * _unit(next_c - corner))
    return _rotate2d(np.array(outline), rng.uniform(0, np.pi))


def _centred(outline: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The outline [N, 2] moved so its vertex mean is at the origin and turned by a random yaw."""
    return _rotate2d(outline - outline.mean(0), rng.uniform(0, np.pi))


def l_room_polygon(rng: np.random.Generator) -> np.ndarray:
    """An L-shaped room [6, 2] (CCW): a rectangle without one corner rectangle."""
    width, depth = rng.uniform(6.0, 7.5), rng.uniform(5.0, 6.5)
    notch_w, notch_d = width * rng.uniform(0.35, 0.5), depth * rng.uniform(0.35, 0.5)
    outline = np.array([[0, 0], [width, 0], [width, depth - notch_d], [width - notch_w, depth - notch_d],
                        [width - notch_w, depth], [0, depth]])
    return _centred(outline, rng)


def u_room_polygon(rng: np.random.Generator) -> np.ndarray:
    """A U-shaped room [8, 2] (CCW): a rectangle with a notch cut into the middle of one long side."""
    width, depth = rng.uniform(7.0, 8.5), rng.uniform(5.5, 6.5)
    notch_w, notch_d = width * rng.uniform(0.28, 0.36), depth * rng.uniform(0.4, 0.5)
    x1 = (width - notch_w) / 2 + rng.uniform(-0.3, 0.3)
    x2 = x1 + notch_w
    outline = np.array([[0, 0], [width, 0], [width, depth], [x2, depth], [x2, depth - notch_d],
                        [x1, depth - notch_d], [x1, depth], [0, depth]])
    return _centred(outline, rng)


DOOR_WIDTH, WALL_THICKNESS = 0.9, 0.15


def two_rooms_polygon(rng: np.random.Generator) -> np.ndarray:
    """Two rectangular rooms side by side [12, 2] (CCW), joined by a doorway through the wall between them
    (DOOR_WIDTH wide, WALL_THICKNESS deep, open up to the ceiling)."""
    wa, da = rng.uniform(4.0, 5.0), rng.uniform(4.0, 5.0)
    wb, db = rng.uniform(3.6, 4.6), rng.uniform(3.8, 4.8)
    yb = rng.uniform(-0.8, 0.8)
    low, high = max(0.0, yb) + 0.4, min(da, yb + db) - 0.4 - DOOR_WIDTH
    y0 = rng.uniform(low, high)
    xb = wa + WALL_THICKNESS
    outline = np.array([[0, 0], [wa, 0], [wa, y0], [xb, y0], [xb, yb], [xb + wb, yb], [xb + wb, yb + db],
                        [xb, yb + db], [xb, y0 + DOOR_WIDTH], [wa, y0 + DOOR_WIDTH], [wa, da], [0, da]])
    return _centred(outline, rng)


def corridor_polygon(rng: np.random.Generator) -> np.ndarray:
    """A corridor with one right-angled bend [6, 2] (CCW): 2.0-2.4 m wide, legs of 7.5-9.5 and 5-6.5 m."""
    width, leg1, leg2 = rng.uniform(2.0, 2.4), rng.uniform(7.5, 9.5), rng.uniform(5.0, 6.5)
    outline = np.array([[0, 0], [leg1, 0], [leg1, leg2], [leg1 - width, leg2], [leg1 - width, width], [0, width]])
    return _centred(outline, rng)


def skewed_l_polygon(rng: np.random.Generator) -> np.ndarray:
    """An L room sheared by 15-25 degrees: two wall directions that are not at right angles."""
    outline = l_room_polygon(rng)
    shear = np.tan(np.radians(rng.uniform(15.0, 25.0)))
    return outline @ np.array([[1.0, 0.0], [shear, 1.0]])


ROOM_SHAPES = {
    "convex": room_polygon,
    "l": l_room_polygon,
    "u": u_room_polygon,
    "two-rooms": two_rooms_polygon,
    "corridor": corridor_polygon,
    "skewed-l": skewed_l_polygon,
}
"""Room outline generators by name (`make_room(shape=...)`); all but convex are non-convex."""


def _box_footprint(center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    half = size / 2
    local = np.array([[-half[0], -half[1]], [half[0], -half[1]], [half[0], half[1]], [-half[0], half[1]]])
    return _rotate2d(local, yaw) + center


def _footprints_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test for two convex CCW polygons, with a clearance margin."""
    for poly in (a, b):
        for i in range(len(poly)):
            edge = _unit(poly[(i + 1) % len(poly)] - poly[i])
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


def make_room(rng: np.random.Generator, num_objects: int = 3, max_edge: float = 0.25,
              shape: str = "convex") -> SceneGeometry:
    """Indoor Atlanta-world room: an outline from ROOM_SHAPES[shape], floor, ceiling and furniture boxes
    (rotated about gravity, standing on the floor, near the walls)."""
    if shape not in ROOM_SHAPES:
        raise ValueError(f"unknown room shape {shape!r}; choose one of {sorted(ROOM_SHAPES)}")
    polygon = ROOM_SHAPES[shape](rng)
    height = float(rng.uniform(2.6, 3.0))
    builder = _MeshBuilder()
    wall_color = np.array([0.80, 0.78, 0.74]) * rng.uniform(0.92, 1.05) + rng.uniform(-0.04, 0.04, 3)
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        a3 = np.array([a[0], a[1], 0.0])
        b3 = np.array([b[0], b[1], 0.0])
        up = np.array([0.0, 0.0, height])
        verts, tris = tessellate_rectangle(a3, up, b3 - a3, max_edge)  # normal z x (b-a): inward for CCW
        tint = wall_color * rng.uniform(0.95, 1.03)
        builder.add(verts, tris, Surface(WALL, "wall", np.clip(tint, 0, 1), int(rng.integers(1 << 30)), a3, _unit(b3 - a3), np.array([0, 0, 1.0])))
    pts, tris = tessellate_polygon(polygon, max_edge)
    floor_color = np.array([0.55, 0.38, 0.24]) if rng.random() < 0.5 else np.array([0.62, 0.60, 0.56])
    floor_texture = "floor_wood" if floor_color[0] < 0.6 else "floor_tiles"
    yaw0 = np.arctan2(*(polygon[1] - polygon[0])[::-1])
    floor_u = np.array([np.cos(yaw0), np.sin(yaw0), 0.0])
    floor_v = np.array([-np.sin(yaw0), np.cos(yaw0), 0.0])
    builder.add(np.concatenate([pts, np.zeros((len(pts), 1))], 1), tris,
                Surface(FLOOR, floor_texture, floor_color, int(rng.integers(1 << 30)), np.zeros(3), floor_u, floor_v))
    builder.add(np.concatenate([pts, np.full((len(pts), 1), height)], 1), tris[:, [0, 2, 1]],
                Surface(CEILING, "ceiling", np.array([0.90, 0.90, 0.88]), int(rng.integers(1 << 30)),
                        np.array([0, 0, height]), floor_u, floor_v))

    obstacles, heights = [], []
    for _ in range(num_objects):
        for _attempt in range(200):
            k = int(rng.integers(len(polygon)))
            a, b = polygon[k], polygon[(k + 1) % len(polygon)]
            if np.linalg.norm(b - a) < 1.6:
                continue
            along = _unit(b - a)
            inward = np.array([-along[1], along[0]])
            size = np.array([rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.75)])
            yaw = np.arctan2(along[1], along[0]) + rng.uniform(-0.35, 0.35)
            center = a + rng.uniform(0.25, 0.75) * (b - a) + inward * (size[1] / 2 + rng.uniform(0.15, 0.35))
            foot = _box_footprint(center, size, yaw)
            if inside_distance(foot, polygon).min() < 0.05:
                continue
            if (signed_distance_inside(polygon, foot) > -0.05).any():  # a reflex corner of the room in the box
                continue
            if any(_footprints_overlap(foot, other, 0.3) for other in obstacles):
                continue
            obstacles.append(foot)
            heights.append(float(rng.uniform(0.45, 1.1)))
            break
    for j, (foot, h) in enumerate(zip(obstacles, heights)):
        color = rng.uniform(0.15, 0.9, 3)
        _add_prism(builder, foot, 0.0, h, OTHER, "object", OTHER, "object", color, int(rng.integers(1 << 30)), max_edge,
                   part=j)

    vertices, triangles, labels, surface_ids = builder.arrays()
    walls = [_direction_deg(polygon[i], polygon[(i + 1) % len(polygon)]) for i in range(len(polygon))]
    return SceneGeometry(
        kind="indoor", vertices=vertices, triangles=triangles, face_labels=labels, face_surface=surface_ids,
        surfaces=builder.surfaces, floor_polygon=polygon, ceiling_height=height,
        wall_directions_deg=sorted(set(round(w, 3) for w in walls)), obstacles=obstacles,
        obstacle_heights=heights, extent=float(np.linalg.norm(polygon, axis=1).max()),
    )


def make_urban_block(
    rng: np.random.Generator, num_buildings: int = 6, num_objects: int = 3, max_edge: float = 0.25
) -> SceneGeometry:
    """Urban Atlanta world: a ground plane (floor), buildings with rotated box or chamfered
    footprints and different heights around a plaza (walls; roofs labelled other because they are
    horizontal), and a few small street objects (other). No ceiling."""
    plaza_radius, ground_half = 7.0, 24.0
    builder = _MeshBuilder()
    corner = np.array([-ground_half, -ground_half, 0.0])
    verts, tris = tessellate_rectangle(corner, np.array([2 * ground_half, 0, 0]), np.array([0, 2 * ground_half, 0]), max_edge)
    builder.add(verts, tris, Surface(FLOOR, "ground", np.array([0.45, 0.44, 0.42]), int(rng.integers(1 << 30)),
                                     np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    obstacles, heights, directions = [], [], []
    base_angle = rng.uniform(0, 2 * np.pi)
    for i in range(num_buildings):
        for _attempt in range(200):
            angle = base_angle + 2 * np.pi * i / num_buildings + rng.uniform(-0.25, 0.25)
            size = np.array([rng.uniform(4.0, 8.0), rng.uniform(4.0, 7.0)])
            yaw = rng.uniform(0, np.pi)
            dist = plaza_radius + rng.uniform(0.5, 2.5) + np.linalg.norm(size) / 2
            center = dist * np.array([np.cos(angle), np.sin(angle)])
            foot = _box_footprint(center, size, yaw)
            if rng.random() < 0.5:  # chamfer one corner: a pentagonal footprint with an oblique facade
                c = int(rng.integers(4))
                p, q, r = foot[c - 1], foot[c], foot[(c + 1) % 4]
                cut = rng.uniform(1.0, 0.4 * size.min())
                foot = np.insert(np.delete(foot, c, 0), c, [q + cut * _unit(p - q), q + 0.8 * cut * _unit(r - q)], 0)
            if np.linalg.norm(foot, axis=1).min() < plaza_radius or np.abs(foot).max() > ground_half - 1.0:
                continue
            if any(_footprints_overlap(foot, other, 1.0) for other in obstacles):
                continue
            obstacles.append(foot)
            heights.append(float(rng.uniform(5.0, 14.0)))
            break
    building_count = len(obstacles)
    for k, (foot, h) in enumerate(zip(obstacles, heights)):
        color = np.clip(np.array([0.70, 0.62, 0.52]) * rng.uniform(0.7, 1.15, 3), 0, 1)
        _add_prism(builder, foot, 0.0, h, WALL, "facade", OTHER, "roof", color, int(rng.integers(1 << 30)), max_edge,
                   top_color=np.array([0.35, 0.33, 0.32]), part=k)
        directions += [_direction_deg(foot[i], foot[(i + 1) % len(foot)]) for i in range(len(foot))]
    for j in range(num_objects):
        angle = base_angle + 2 * np.pi * (j + 0.5) / max(num_objects, 1)
        center = (plaza_radius - 1.2) * np.array([np.cos(angle), np.sin(angle)])
        foot = _box_footprint(center, np.array([rng.uniform(0.8, 1.4), rng.uniform(0.6, 1.0)]), rng.uniform(0, np.pi))
        h = float(rng.uniform(0.8, 1.8))
        obstacles.append(foot)
        heights.append(h)
        _add_prism(builder, foot, 0.0, h, OTHER, "object", OTHER, "object", rng.uniform(0.15, 0.9, 3), int(rng.integers(1 << 30)), max_edge,
                   part=building_count + j)
    vertices, triangles, labels, surface_ids = builder.arrays()
    return SceneGeometry(
        kind="urban", vertices=vertices, triangles=triangles, face_labels=labels, face_surface=surface_ids,
        surfaces=builder.surfaces, floor_polygon=None, ceiling_height=None,
        wall_directions_deg=sorted(set(round(d, 3) for d in directions)), obstacles=obstacles,
        obstacle_heights=heights, building_count=building_count, extent=ground_half,
    )
