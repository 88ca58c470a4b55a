"""PLY triangle-mesh reading and atomic writing, numpy only (the GPU machine has no open3d/plyfile).

Reads ascii, binary_little_endian and binary_big_endian PLY with a `vertex` element (x, y, z and
optionally red/green/blue as uchar or float, and class probabilities as float properties `prob_<class>`)
and an optional `face` element with a list property `vertex_indices` or `vertex_index`; polygons are
fan-triangulated. Writes binary little-endian PLY; a mesh with class probabilities gets `uchar label`
(most probable class) and one `float prob_<class>` per class.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from atlasgs_ns.file_modes import replace_atomically
from atlasgs_ns.fusion.mesh import TriangleMesh

PathLike = Union[str, Path]


class MeshFileError(ValueError):
    """A mesh file is missing, unreadable or malformed; the message names the file."""


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _parse_header(path: Path, raw: bytes) -> tuple[str, list[dict], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise MeshFileError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    fmt = None
    elements: list[dict] = []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if not elements:
                raise MeshFileError(f"{path}: property before any element in the PLY header")
            if tok[1] == "list":
                elements[-1]["props"].append(("list", tok[4], _ply_type(path, tok[2]), _ply_type(path, tok[3])))
            else:
                elements[-1]["props"].append(("scalar", tok[2], _ply_type(path, tok[1])))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFileError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, body_start


def _ply_type(path: Path, name: str) -> str:
    if name not in _PLY_TYPES:
        raise MeshFileError(f"{path}: unknown PLY property type {name!r}")
    return _PLY_TYPES[name]


def _triangulate(polys: list[np.ndarray]) -> np.ndarray:
    tris = [np.stack([np.full(len(p) - 2, p[0]), p[1:-1], p[2:]], axis=1) for p in polys if len(p) >= 3]
    return np.concatenate(tris, axis=0) if tris else np.zeros((0, 3), dtype=np.int64)


def _read_binary_element(path: Path, buf: bytes, offset: int, el: dict, endian: str) -> tuple[dict, int]:
    props = el["props"]
    count = el["count"]
    if all(p[0] == "scalar" for p in props):
        dtype = np.dtype([(p[1], endian + p[2]) for p in props])
        need = dtype.itemsize * count
        if offset + need > len(buf):
            raise MeshFileError(f"{path}: file ends inside element '{el['name']}' (truncated PLY)")
        arr = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
        return {p[1]: arr[p[1]] for p in props}, offset + need
    # Fast path: every list holds 3 entries (triangle meshes); checked afterwards.
    fields = []
    for p in props:
        if p[0] == "scalar":
            fields.append((p[1], endian + p[2]))
        else:
            fields.append((p[1] + "__n", endian + p[2]))
            fields.append((p[1], endian + p[3], (3,)))
    dtype = np.dtype(fields)
    if offset + dtype.itemsize * count <= len(buf):
        arr = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
        if all(np.all(arr[p[1] + "__n"] == 3) for p in props if p[0] == "list"):
            return {p[1]: arr[p[1]] for p in props}, offset + dtype.itemsize * count
    # Slow path: general polygons.
    out: dict = {p[1]: [] for p in props}
    for _ in range(count):
        for p in props:
            if p[0] == "scalar":
                dt = np.dtype(endian + p[2])
                if offset + dt.itemsize > len(buf):
                    raise MeshFileError(f"{path}: file ends inside element '{el['name']}' (truncated PLY)")
                out[p[1]].append(np.frombuffer(buf, dt, 1, offset)[0])
                offset += dt.itemsize
            else:
                dn, di = np.dtype(endian + p[2]), np.dtype(endian + p[3])
                if offset + dn.itemsize > len(buf):
                    raise MeshFileError(f"{path}: file ends inside element '{el['name']}' (truncated PLY)")
                n = int(np.frombuffer(buf, dn, 1, offset)[0])
                offset += dn.itemsize
                if offset + n * di.itemsize > len(buf):
                    raise MeshFileError(f"{path}: file ends inside element '{el['name']}' (truncated PLY)")
                out[p[1]].append(np.frombuffer(buf, di, n, offset).astype(np.int64))
                offset += n * di.itemsize
    return out, offset


def _read_ascii_elements(path: Path, text: str, elements: list[dict]) -> dict:
    lines = text.splitlines()
    pos = 0
    data = {}
    for el in elements:
        rows = lines[pos : pos + el["count"]]
        if len(rows) < el["count"]:
            raise MeshFileError(f"{path}: file ends inside element '{el['name']}' (truncated PLY)")
        pos += el["count"]
        props = el["props"]
        values: dict = {p[1]: [] for p in props}
        try:
            if all(p[0] == "scalar" for p in props):
                table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64).reshape(-1, len(props))
                values = {p[1]: table[:, i] for i, p in enumerate(props)}
            else:
                for r in rows:
                    tok = r.split()
                    k = 0
                    for p in props:
                        if p[0] == "scalar":
                            values[p[1]].append(float(tok[k]))
                            k += 1
                        else:
                            n = int(tok[k])
                            values[p[1]].append(np.array(tok[k + 1 : k + 1 + n], dtype=np.int64))
                            k += 1 + n
        except (ValueError, IndexError) as exc:
            raise MeshFileError(f"{path}: malformed ascii data in element '{el['name']}': {exc}") from exc
        data[el["name"]] = values
    return data


def read_mesh(path: PathLike) -> TriangleMesh:
    """Read a PLY triangle mesh. Raises MeshFileError naming the file when missing or malformed.

    A PLY without faces yields a mesh with zero faces (callers decide whether that is an error).
    """
    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"{path}: mesh file not found")
    if path.suffix.lower() != ".ply":
        raise MeshFileError(f"{path}: only .ply meshes are supported")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MeshFileError(f"{path}: cannot read mesh file: {exc}") from exc
    fmt, elements, body_start = _parse_header(path, raw)
    if fmt == "ascii":
        data = _read_ascii_elements(path, raw[body_start:].decode("ascii", errors="replace"), elements)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        data, offset = {}, body_start
        for el in elements:
            data[el["name"]], offset = _read_binary_element(path, raw, offset, el, endian)
    if "vertex" not in data:
        raise MeshFileError(f"{path}: PLY has no 'vertex' element")
    vert = data["vertex"]
    if not all(k in vert for k in ("x", "y", "z")):
        raise MeshFileError(f"{path}: PLY vertex element lacks x, y, z properties")
    vertices = np.stack([np.asarray(vert[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
    colors = None
    if all(k in vert for k in ("red", "green", "blue")):
        cols = [np.asarray(vert[k]) for k in ("red", "green", "blue")]
        colors = np.stack([c.astype(np.float64) for c in cols], axis=1)
        if np.issubdtype(cols[0].dtype, np.integer) or colors.max(initial=0.0) > 1.0:
            colors = colors / 255.0
    prob_keys = [p[1] for el in elements if el["name"] == "vertex" for p in el["props"] if p[1].startswith("prob_")]
    probs = np.stack([np.asarray(vert[k], dtype=np.float64) for k in prob_keys], axis=1) if prob_keys else None
    faces = np.zeros((0, 3), dtype=np.int64)
    if "face" in data:
        face = data["face"]
        key = "vertex_indices" if "vertex_indices" in face else "vertex_index" if "vertex_index" in face else None
        if key is None:
            raise MeshFileError(f"{path}: PLY face element lacks a 'vertex_indices' list")
        idx = face[key]
        if isinstance(idx, np.ndarray) and idx.ndim == 2:
            faces = idx.astype(np.int64)
        else:
            faces = _triangulate([np.asarray(p, dtype=np.int64) for p in idx])
    if not np.all(np.isfinite(vertices)):
        raise MeshFileError(f"{path}: mesh has non-finite vertex coordinates")
    try:
        return TriangleMesh(vertices, faces, colors, probs)
    except ValueError as exc:
        raise MeshFileError(f"{path}: {exc}") from exc


def ply_class_properties(num_classes: int, class_names: Optional[Sequence[str]] = None) -> list[str]:
    """Names of the per-class probability properties: prob_<name> (prob_<index> without names)."""
    if class_names is None:
        return [f"prob_{c}" for c in range(num_classes)]
    if len(class_names) != num_classes:
        raise ValueError(f"{len(class_names)} class names for {num_classes} probability channels")
    return [f"prob_{name}" for name in class_names]


def write_mesh(path: PathLike, mesh: TriangleMesh, overwrite: bool = False,
               class_names: Optional[Sequence[str]] = None) -> Path:
    """Write `mesh` as binary little-endian PLY (float32 xyz, uchar rgb, uchar label + float32 prob_<class>
    when the mesh has class probabilities, int32 faces) atomically.

    Refuses to replace an existing file unless `overwrite` is True.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: refusing to overwrite an existing file (pass overwrite=True)")
    path.parent.mkdir(parents=True, exist_ok=True)
    has_color = mesh.vertex_colors is not None
    header = ["ply", "format binary_little_endian 1.0", "comment written by atlasgs_ns",
              f"element vertex {mesh.num_vertices}", "property float x", "property float y", "property float z"]
    vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if has_color:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    prob_names = [] if mesh.vertex_probs is None else ply_class_properties(mesh.vertex_probs.shape[1], class_names)
    if prob_names:
        header.insert(2, "comment label = argmax of " + " ".join(prob_names))
        header += ["property uchar label"] + [f"property float {name}" for name in prob_names]
        vfields += [("label", "u1")] + [(name, "<f4") for name in prob_names]
    header += [f"element face {mesh.num_faces}", "property list uchar int vertex_indices", "end_header"]
    verts = np.empty(mesh.num_vertices, dtype=np.dtype(vfields))
    for i, k in enumerate("xyz"):
        verts[k] = mesh.vertices[:, i]
    if has_color:
        rgb = np.clip(np.round(mesh.vertex_colors * 255.0), 0, 255).astype(np.uint8)
        for i, k in enumerate(("red", "green", "blue")):
            verts[k] = rgb[:, i]
    if prob_names:
        verts["label"] = mesh.vertex_labels.astype(np.uint8)
        for i, name in enumerate(prob_names):
            verts[name] = mesh.vertex_probs[:, i]
    faces = np.empty(mesh.num_faces, dtype=np.dtype([("n", "u1"), ("idx", "<i4", (3,))]))
    faces["n"] = 3
    faces["idx"] = mesh.faces
    return replace_atomically(path, ("\n".join(header) + "\n").encode("ascii") + verts.tobytes() + faces.tobytes())
