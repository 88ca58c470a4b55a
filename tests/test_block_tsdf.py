"""Block-sparse torch TSDF: block index, allocation, seams between blocks, feature channels, scaling."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from atlasgs_ns.fusion import DepthFrame, TriangleMesh
from atlasgs_ns.fusion.block_index import BlockIndex, pack_keys, unpack_keys
from atlasgs_ns.fusion.block_mesh import extract_block_mesh
from atlasgs_ns.fusion.block_tsdf import BlockTSDFVolume
from atlasgs_ns.fusion.tsdf_torch import build_block_volume, fused_bounds, volume_mesh

CPU = torch.device("cpu")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tilted_viewmat(eye, yaw_pitch_roll_deg) -> np.ndarray:
    """[4, 4] world->camera for a camera at eye, rotated so that its axes are oblique to the grid."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("zyx", yaw_pitch_roll_deg, degrees=True).as_matrix()  # camera -> world
    viewmat = np.eye(4)
    viewmat[:3, :3] = R.T
    viewmat[:3, 3] = -R.T @ np.asarray(eye, dtype=np.float64)
    return viewmat


def _plane_frame(eye=(2.0, 2.0, 1.2), angles=(27.0, 31.0, 13.0), depth=1.5, size=(120, 160)) -> DepthFrame:
    """A camera seeing a plane at constant depth: in the world an oblique rectangle of about 1.8 x 1.35 m."""
    H, W = size
    K = np.array([[120.0, 0, W / 2], [0, 120.0, H / 2], [0, 0, 1]])
    return DepthFrame(np.full(size, depth, np.float32), K, _tilted_viewmat(eye, angles))


def _box_keys(volume: BlockTSDFVolume, lo: np.ndarray, hi: np.ndarray) -> torch.Tensor:
    """Keys of every block meeting the box [lo, hi]: what a dense grid over that box holds."""
    b0 = np.floor(lo / volume.block_length).astype(int)
    b1 = np.floor(hi / volume.block_length).astype(int)
    axes = [torch.arange(b0[a], b1[a] + 1) for a in range(3)]
    coords = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return pack_keys(coords)


def _edge_face_counts(mesh: TriangleMesh) -> np.ndarray:
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def _coincident_vertices(mesh: TriangleMesh) -> int:
    return mesh.num_vertices - len(np.unique(np.round(mesh.vertices * 1e9), axis=0))


def _boundary_loops(mesh: TriangleMesh) -> int:
    """Number of closed loops formed by the edges that belong to one face only."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    border = uniq[counts == 1]
    verts = np.unique(border)
    remap = {v: i for i, v in enumerate(verts)}
    rows = np.array([remap[v] for v in border[:, 0]])
    cols = np.array([remap[v] for v in border[:, 1]])
    graph = scipy.sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(verts), len(verts)))
    return int(connected_components(graph, directed=False)[0])


def test_block_index_packs_negative_coordinates_and_grows():
    coords = torch.tensor([[0, 0, 0], [-5, 3, 1_000_000], [7, -1_000_000, -2], [1, 1, 1]])
    assert torch.equal(unpack_keys(pack_keys(coords)), coords)
    index = BlockIndex(CPU)
    slots = index.add_keys(index.missing(pack_keys(coords[:2])))
    assert slots.tolist() == [0, 1] and len(index) == 2
    assert index.missing(pack_keys(coords)).tolist() == sorted(pack_keys(coords[2:]).tolist())
    index.add_keys(index.missing(pack_keys(coords)))
    # slots follow insertion order; unknown and out-of-range coordinates map to -1
    found = index.lookup(torch.cat([coords, torch.tensor([[2, 2, 2], [1 << 22, 0, 0]])]))
    assert sorted(found[:4].tolist()) == [0, 1, 2, 3] and found[4:].tolist() == [-1, -1]
    assert torch.equal(index.coords[found[:4]], coords)


def test_band_allocation_covers_the_truncation_band_only():
    frame = _plane_frame()
    volume = BlockTSDFVolume(0.01, 0.05, 0, CPU)
    keys = volume.band_keys(frame, depth_trunc=10.0)
    volume.allocate(keys)
    assert volume.num_blocks == len(keys) and volume.allocate(keys) == 0  # allocating again adds nothing
    lo, hi = volume.block_bounds()
    pts = torch.from_numpy(frame.backproject(10.0))
    # every sample's +-sdf_trunc box lies inside allocated blocks (checked at its 8 corners)
    for corner in itertools.product((-0.05, 0.05), repeat=3):
        p = pts[::97] + torch.tensor(corner, dtype=torch.float64)
        inside = ((p[:, None] >= lo[None]) & (p[:, None] < hi[None])).all(-1).any(1)
        assert bool(inside.all())
    # and no block centre lies farther from the plane than a corner of a sample's box plus half a block diagonal
    n = torch.tensor(frame.viewmat[2, :3])
    offset = -float(frame.viewmat[2, 3]) + 1.5  # plane: n . x = offset
    centre_dist = ((lo + hi) / 2 @ n - offset).abs()
    assert float(centre_dist.max()) < np.sqrt(3) * (0.05 + 0.5 * volume.block_length) + 1e-9


@pytest.mark.slow  # fuses a large plane twice
def test_plane_across_many_blocks_is_watertight_and_matches_the_dense_grid():
    frame = _plane_frame()
    band = build_block_volume([frame], 0.01, 0.05, 10.0, device="cpu", progress=False)
    assert band.num_blocks > 600  # the plane crosses hundreds of 8 cm blocks
    # Dense reference: every block of the box a dense grid would cover, triangulated as one volume.
    lo, hi = fused_bounds([frame], 10.0, pad=0.06)
    dense = BlockTSDFVolume(0.01, 0.05, 0, CPU)
    dense.allocate(_box_keys(dense, lo, hi))
    assert dense.num_blocks > 4 * band.num_blocks
    dense.integrate(frame, 10.0)
    assert int(dense.index.coords.min()) >= 0 and int(dense.index.coords.max()) < 64
    v, f, _ = extract_block_mesh(dense, chunk_blocks=64)  # one chunk: no seams at all
    reference = TriangleMesh(v, f)
    for chunk_blocks in (1, 4):  # a seam at every block, and the default chunking
        v, f, _ = extract_block_mesh(band, chunk_blocks=chunk_blocks)
        mesh = TriangleMesh(v, f)
        assert abs(mesh.num_faces - reference.num_faces) <= 0.01 * reference.num_faces, (
            chunk_blocks, mesh.num_faces, reference.num_faces)
        assert abs(mesh.surface_area() - reference.surface_area()) < 1e-3 * reference.surface_area()
        counts = _edge_face_counts(mesh)
        assert counts.max() == 2  # no doubled faces, no non-manifold edges
        assert len(np.unique(np.sort(mesh.faces, axis=1), axis=0)) == mesh.num_faces
        n_edges = len(counts)
        assert mesh.num_vertices - n_edges + mesh.num_faces == 1  # a disk: Euler characteristic 1
        assert _boundary_loops(mesh) == 1  # one outer border, no holes along the block seams
        # no vertex left unwelded at a seam: as many coincident vertices as skimage makes in one volume
        # (where a voxel's tsdf is exactly 0, every edge through it gets its own vertex)
        assert _coincident_vertices(mesh) == _coincident_vertices(reference)
    z_cam = mesh.vertices @ frame.viewmat[2, :3] + frame.viewmat[2, 3]
    assert np.abs(z_cam - 1.5).max() < 1e-4


def test_feature_channels_average_with_the_tsdf_weights():
    # Two views of the same plane with different C = 5 per-pixel features: the mesh carries their mean.
    eye, angles = np.array([1.0, 1.0, 1.0]), (10.0, 5.0, 0.0)
    a = _plane_frame(eye=eye, angles=angles, size=(60, 80))
    b = _plane_frame(eye=eye, angles=angles, size=(60, 80))
    volume = BlockTSDFVolume(0.02, 0.1, 5, CPU)
    volume.allocate(volume.band_keys(a, 10.0))
    fa = torch.tensor([1.0, 0.0, 0.2, 0.4, 0.6]).expand(60, 80, 5)
    fb = torch.tensor([0.0, 1.0, 0.4, 0.8, 0.0]).expand(60, 80, 5)
    volume.integrate(a, 10.0, fa)
    volume.integrate(b, 10.0, fb)
    with pytest.raises(ValueError, match=r"features \[H, W, C\] = \[60, 80, 5\]"):
        volume.integrate(a, 10.0, fa[..., :3])
    v, f, feats = extract_block_mesh(volume)
    assert len(f) > 1000 and feats.shape == (len(v), 5)
    assert np.allclose(feats, [0.5, 0.5, 0.3, 0.6, 0.3], atol=1e-5)
    assert float(volume.weight.max()) == 2.0


def test_blocks_follow_the_surface_not_the_box():
    # The same plane, then with one small far patch (a floater) that blows up the bounding box over 100-fold.
    frame = _plane_frame()
    H, W = 40, 40
    far_depth = np.zeros((H, W), np.float32)
    far_depth[18:22, 18:22] = 2.0  # a 4 x 4 pixel patch, 6.7 cm wide
    floater = DepthFrame(far_depth, np.array([[120.0, 0, 20], [0, 120.0, 20], [0, 0, 1]]),
                         _tilted_viewmat((12.0, 12.0, 9.0), (0.0, 0.0, 0.0)))
    alone = build_block_volume([frame], 0.01, 0.05, 10.0, device="cpu", progress=False)
    both = build_block_volume([frame, floater], 0.01, 0.05, 10.0, device="cpu", progress=False)
    lo1, hi1 = fused_bounds([frame], 10.0, pad=0.05)
    lo2, hi2 = fused_bounds([frame, floater], 10.0, pad=0.05)
    assert np.prod(hi2 - lo2) > 100 * np.prod(hi1 - lo1)
    assert alone.num_blocks < both.num_blocks <= alone.num_blocks + 27
    plane_mesh = volume_mesh(alone)
    with_floater = volume_mesh(both)
    assert plane_mesh.num_faces < with_floater.num_faces < plane_mesh.num_faces + 600
