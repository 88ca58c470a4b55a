"""The compact mesh of an export (mesh_compact.ply): quadric decimation to a face budget that keeps the vertex
colours and class probabilities, and its errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from atlasgs_ns.export.compact import DecimationError, available_decimator, decimate
from atlasgs_ns.fusion import TriangleMesh, concatenate_meshes
from atlasgs_ns.fusion.primitives import box_mesh
from atlasgs_ns.fusion.tsdf_open3d import open3d_available


def _two_boxes(cell: float = 0.01) -> TriangleMesh:
    """Two finely tessellated boxes 1 m apart: the first red and wall-labelled, the second blue and floor-labelled."""
    a, b = box_mesh([0, 0, 0], [0.5, 0.4, 0.3], cell=cell), box_mesh([1.5, 0, 0], [2.0, 0.4, 0.3], cell=cell)
    parts = []
    for mesh, colour, label in ((a, [1.0, 0.0, 0.0], 1), (b, [0.0, 0.0, 1.0], 2)):
        probs = np.full((mesh.num_vertices, 4), 0.1)
        probs[:, label] = 0.7
        parts.append(TriangleMesh(mesh.vertices, mesh.faces, np.tile(colour, (mesh.num_vertices, 1)), probs))
    return concatenate_meshes(parts)


def _decimators() -> list:
    out = []
    try:
        import fast_simplification  # noqa: F401

        out.append("fast-simplification")
    except ImportError:
        pass
    if open3d_available():
        out.append("open3d")
    return out


@pytest.mark.parametrize("decimator", _decimators())
def test_decimation_meets_the_budget_and_keeps_colours_and_labels(decimator):
    mesh = _two_boxes()
    assert mesh.num_faces > 20_000
    small = decimate(mesh, 2_000, decimator)
    assert 1_500 <= small.num_faces <= 2_000
    assert small.vertex_colors.shape == (small.num_vertices, 3) and small.vertex_probs.shape == (small.num_vertices, 4)
    first = small.vertices[:, 0] < 1.0  # the boxes stay apart: every vertex keeps its own box's colour and class
    assert first.any() and (~first).any()
    np.testing.assert_allclose(small.vertex_colors[first], np.tile([1.0, 0.0, 0.0], (first.sum(), 1)))
    np.testing.assert_allclose(small.vertex_colors[~first], np.tile([0.0, 0.0, 1.0], ((~first).sum(), 1)))
    assert np.all(small.vertex_labels[first] == 1) and np.all(small.vertex_labels[~first] == 2)
    # the boxes' planar sides take few triangles: the shape is kept (vertices stay on the boxes' surfaces)
    lo, hi = small.vertices.min(0), small.vertices.max(0)
    np.testing.assert_allclose(lo, [0.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(hi, [2.0, 0.4, 0.3], atol=1e-3)
    assert small.surface_area() == pytest.approx(mesh.surface_area(), rel=0.03)
    assert len(np.unique(small.faces)) == small.num_vertices  # no unused vertices


def test_a_mesh_within_the_budget_is_returned_as_it_is():
    mesh = _two_boxes(cell=0.1)
    assert decimate(mesh, mesh.num_faces) is mesh


def test_a_tiny_budget_is_refused():
    with pytest.raises(DecimationError, match="at least 4"):
        decimate(_two_boxes(cell=0.1), 3)


def test_without_a_decimation_library_the_message_says_what_to_install(monkeypatch):
    import atlasgs_ns.atlanta.ransac as ransac

    monkeypatch.setitem(sys.modules, "fast_simplification", None)  # import fails
    monkeypatch.setattr(ransac, "open3d_available", lambda: False)
    with pytest.raises(DecimationError, match="pip install fast-simplification"):
        available_decimator()
    with pytest.raises(DecimationError, match="pip install fast-simplification"):
        decimate(_two_boxes(), 2_000)


def test_the_exporter_refuses_a_non_positive_face_budget(tmp_path, capsys):
    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh

    with pytest.raises(SystemExit) as exc:
        ExportAtlasGSMesh(load_config=tmp_path / "config.yml", output_dir=tmp_path / "out", target_faces=0).main()
    assert exc.value.code != 0
    assert "--target-faces must be positive, got 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_planar_snapping_makes_fitted_regions_flat_and_leaves_the_rest():
    """A noisy floor-labelled plane beside an equally rough 'other' box: planar_snapped puts the floor's vertices
    within the tolerance exactly onto the fitted floor and leaves the box; decimated to the same budget, the
    flattened floor then takes far fewer of the faces, and the box more."""
    from atlasgs_ns.export.compact import planar_snapped
    from atlasgs_ns.fusion.primitives import rectangle_mesh

    rng = np.random.default_rng(0)
    floor = rectangle_mesh([0, 0, 0], [2.0, 0, 0], [0, 2.0, 0], cell=0.01)
    v = floor.vertices + np.c_[np.zeros((floor.num_vertices, 2)), rng.normal(0, 0.003, floor.num_vertices)]
    box = box_mesh([2.5, 0, 0], [3.0, 0.5, 0.5], cell=0.01)
    box = TriangleMesh(box.vertices + rng.normal(0, 0.003, box.vertices.shape), box.faces)
    labels = np.r_[np.full(floor.num_vertices, 2), np.zeros(box.num_vertices, int)]
    mesh = concatenate_meshes([TriangleMesh(v, floor.faces), box])
    mesh = TriangleMesh(mesh.vertices, mesh.faces, None, np.eye(4)[labels])
    structure = {"gravity": [0.0, 0.0, 1.0], "wall_segments": [],
                 "mesh_planes": {"floor": {"normal": [0.0, 0.0, 1.0], "offset": 0.0}, "ceiling": None}}
    flat = planar_snapped(mesh, structure, 0.02)
    on_floor = labels == 2
    assert np.all(flat.vertices[on_floor, 2] == 0.0)  # all within 2 cm (0.3 cm noise): exactly on the plane
    np.testing.assert_array_equal(flat.vertices[~on_floor], mesh.vertices[~on_floor])
    budget = 4_000
    plain, planar = decimate(mesh, budget), decimate(flat, budget)

    def floor_faces(m):
        return int((m.vertices[m.faces][:, :, 0].max(1) < 2.2).sum())

    assert floor_faces(planar) < 0.5 * floor_faces(plain)
    assert planar.num_faces - floor_faces(planar) > plain.num_faces - floor_faces(plain)
    assert np.abs(planar.vertices[planar.vertices[:, 0] < 2.2, 2]).max() < 1e-6
