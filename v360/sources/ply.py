"""Reader and writer for the Matterport3D house PLY (`house_segmentations/<house>.ply`).

The file is binary little endian with two elements (see the shared formats reference):

    element vertex N : float x y z nx ny nz tx ty ; uchar red green blue
    element face M   : list uchar int vertex_indices ; int material_id ; int segment_id ; int category_id

The header is validated strictly: the format line, the element names and their order, and the
name and type of every required property. Property *order* inside an element is taken from the
header (a numpy structured dtype is built from it), and extra scalar properties are tolerated
(read and ignored). Every face must be a triangle (list count 3). Every problem raises
`SourceError` with the file path and the problem.

Nothing here imports Blender.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .building import SourceError

# PLY scalar type names -> little-endian numpy type.
_PLY_TYPES: dict[str, str] = {
    "char": "<i1", "int8": "<i1",
    "uchar": "<u1", "uint8": "<u1",
    "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2",
    "int": "<i4", "int32": "<i4",
    "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4",
    "double": "<f8", "float64": "<f8",
}

# Required properties of the Matterport3D house PLY and their (numpy) types.
VERTEX_PROPERTIES: dict[str, str] = {
    "x": "<f4", "y": "<f4", "z": "<f4",
    "nx": "<f4", "ny": "<f4", "nz": "<f4",
    "tx": "<f4", "ty": "<f4",
    "red": "<u1", "green": "<u1", "blue": "<u1",
}
FACE_SCALAR_PROPERTIES: dict[str, str] = {"material_id": "<i4", "segment_id": "<i4", "category_id": "<i4"}
FACE_LIST_PROPERTY = "vertex_indices"

_MAX_HEADER_BYTES = 1 << 16


@dataclass
class PlyMesh:
    """A parsed Matterport3D house PLY.

    vertices: float64 (N, 3) x y z, metres, z up (stored as float32 in the file).
    normals: float32 (N, 3) nx ny nz.
    uv: float32 (N, 2) tx ty.
    colors: uint8 (N, 3) red green blue (sRGB).
    faces: int64 (M, 3) vertex indices (all triangles, all in range).
    material_id: int32 (M,) (= segment id of the E lines).
    segment_id: int32 (M,) (= object index of the O lines).
    category_id: int32 (M,) category_mapping.tsv `index` (1-based); -1 = unlabelled.
    """

    vertices: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    colors: np.ndarray
    faces: np.ndarray
    material_id: np.ndarray
    segment_id: np.ndarray
    category_id: np.ndarray


def _err(path: os.PathLike | str, problem: str) -> SourceError:
    return SourceError(f"{path}: {problem}")


def _parse_header(path: Path, head: bytes) -> tuple[int, list[tuple[str, int, list[tuple]]]]:
    """Parse the ASCII header. Returns (data offset, [(element, count, [property specs])]).

    A property spec is ("scalar", name, dtype) or ("list", name, count_dtype, item_dtype).
    """
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        if not head.startswith(b"ply"):
            raise _err(path, "not a PLY file (does not start with 'ply')")
        raise _err(path, "bad PLY header: no 'end_header' line in the first 64 KiB")
    nl = head.find(b"\n", end)
    if nl < 0:
        raise _err(path, "bad PLY header: 'end_header' is not followed by a newline (file truncated?)")
    offset = nl + 1
    try:
        text = head[:end].decode("ascii")
    except UnicodeDecodeError:
        raise _err(path, "bad PLY header: non-ASCII bytes in the header") from None
    lines = [ln.strip() for ln in text.replace("\r", "").split("\n")]
    if lines[0] != "ply":
        raise _err(path, f"bad PLY header: first line is {lines[0]!r}, expected 'ply'")
    elements: list[tuple[str, int, list[tuple]]] = []
    fmt = None
    for ln in lines[1:]:
        if not ln or ln.startswith("comment") or ln.startswith("obj_info"):
            continue
        tok = ln.split()
        if tok[0] == "format":
            if len(tok) != 3:
                raise _err(path, f"bad PLY header: malformed format line {ln!r}")
            fmt = (tok[1], tok[2])
        elif tok[0] == "element":
            if len(tok) != 3:
                raise _err(path, f"bad PLY header: malformed element line {ln!r}")
            try:
                count = int(tok[2])
            except ValueError:
                raise _err(path, f"bad PLY header: element count {tok[2]!r} is not an integer") from None
            if count < 0:
                raise _err(path, f"bad PLY header: negative element count in {ln!r}")
            elements.append((tok[1], count, []))
        elif tok[0] == "property":
            if not elements:
                raise _err(path, f"bad PLY header: property before any element: {ln!r}")
            props = elements[-1][2]
            if len(tok) == 3:
                if tok[1] not in _PLY_TYPES:
                    raise _err(path, f"bad PLY header: unknown property type {tok[1]!r} in {ln!r}")
                props.append(("scalar", tok[2], _PLY_TYPES[tok[1]]))
            elif len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise _err(path, f"bad PLY header: unknown list types in {ln!r}")
                props.append(("list", tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            else:
                raise _err(path, f"bad PLY header: malformed property line {ln!r}")
        else:
            raise _err(path, f"bad PLY header: unexpected line {ln!r}")
    if fmt is None:
        raise _err(path, "bad PLY header: no format line")
    if fmt != ("binary_little_endian", "1.0"):
        raise _err(path, f"unsupported PLY format {' '.join(fmt)!r}; expected 'binary_little_endian 1.0'")
    return offset, elements


def _check_props(path: Path, element: str, props: list[tuple], required: dict[str, str]) -> None:
    seen: dict[str, str] = {}
    for p in props:
        if p[1] in seen:
            raise _err(path, f"bad PLY header: property {p[1]!r} of element {element!r} is declared twice")
        seen[p[1]] = p[2] if p[0] == "scalar" else "list"
    for name, dt in required.items():
        if name not in seen:
            raise _err(path, f"bad PLY header: element {element!r} lacks required property {name!r}")
        if seen[name] != dt:
            raise _err(path, f"bad PLY header: property {element}.{name} has type {_type_name(seen[name])}, expected "
                             f"{_type_name(dt)}")


_TYPE_NAMES = {"<i1": "char", "<u1": "uchar", "<i2": "short", "<u2": "ushort", "<i4": "int", "<u4": "uint",
               "<f4": "float", "<f8": "double"}


def _type_name(dt: str) -> str:
    return _TYPE_NAMES.get(dt, dt)


def read_house_ply(path: os.PathLike | str) -> PlyMesh:
    """Read and validate a Matterport3D house PLY. Raises SourceError naming `path` and the problem.

    Errors: missing file, bad header (format, element/property names or types, non-triangle list
    spec), truncated data (file shorter than the header promises), a face that is not a
    triangle, non-finite vertex coordinates, zero vertices or faces, vertex index out of range.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(_MAX_HEADER_BYTES)
    except FileNotFoundError:
        raise _err(path, "file not found") from None
    except OSError as e:
        raise _err(path, f"cannot read: {e.strerror or e}") from None
    offset, elements = _parse_header(path, head)
    names = [e[0] for e in elements]
    if names != ["vertex", "face"]:
        raise _err(path, f"bad PLY header: elements are {names}, expected ['vertex', 'face']")
    (_, n_v, vprops), (_, n_f, fprops) = elements
    vdtype, fdtype = _element_dtypes(path, vprops, fprops)

    need = n_v * vdtype.itemsize + n_f * fdtype.itemsize
    have = size - offset
    if have < need:
        raise _err(path, f"truncated: the header promises {n_v} vertices and {n_f} triangles "
                         f"({need} data bytes), the file has only {have} data bytes")
    if n_v == 0:
        raise _err(path, "no vertices (element vertex 0)")
    if n_f == 0:
        raise _err(path, "no faces (element face 0)")

    raw = np.fromfile(path, dtype=np.uint8, count=offset + need)
    if raw.size < offset + need:  # file shrank while reading
        raise _err(path, "truncated while reading")
    vert = np.frombuffer(raw, dtype=vdtype, count=n_v, offset=offset)
    face = np.frombuffer(raw, dtype=fdtype, count=n_f, offset=offset + n_v * vdtype.itemsize)

    xyz, faces = _checked_geometry(path, vert, face, n_v)
    return PlyMesh(
        vertices=xyz,
        normals=np.stack([vert["nx"], vert["ny"], vert["nz"]], axis=1).astype(np.float32),
        uv=np.stack([vert["tx"], vert["ty"]], axis=1).astype(np.float32),
        colors=np.stack([vert["red"], vert["green"], vert["blue"]], axis=1).astype(np.uint8),
        faces=faces,
        material_id=face["material_id"].astype(np.int32),
        segment_id=face["segment_id"].astype(np.int32),
        category_id=face["category_id"].astype(np.int32),
    )


def _element_dtypes(path: Path, vprops: list, fprops: list) -> tuple[np.dtype, np.dtype]:
    """The numpy dtypes of one vertex and one face record, in header order; a header that is not a
    Matterport3D house PLY's (properties, types, the face list) is a SourceError."""
    if any(p[0] == "list" for p in vprops):
        raise _err(path, "bad PLY header: list property in element 'vertex'")
    _check_props(path, "vertex", vprops, VERTEX_PROPERTIES)
    vdtype = np.dtype([(p[1], p[2]) for p in vprops])

    # Face dtype: the one list must be `list uchar int vertex_indices`; every face has 3 indices.
    lists = [p for p in fprops if p[0] == "list"]
    if len(lists) != 1 or lists[0][1] != FACE_LIST_PROPERTY:
        raise _err(path, f"bad PLY header: element 'face' must have exactly one list property "
                         f"{FACE_LIST_PROPERTY!r}, found {[p[1] for p in lists]}")
    if lists[0][2] != "<u1" or lists[0][3] != "<i4":
        raise _err(path, f"bad PLY header: face.{FACE_LIST_PROPERTY} must be 'list uchar int', found list "
                         f"{_type_name(lists[0][2])} {_type_name(lists[0][3])}")
    _check_props(path, "face", [p for p in fprops if p[0] == "scalar"], FACE_SCALAR_PROPERTIES)
    fields = []
    for p in fprops:
        if p[0] == "list":
            fields += [("__count", "<u1"), (p[1], "<i4", (3,))]
        else:
            fields.append((p[1], p[2]))
    return vdtype, np.dtype(fields)


def _checked_geometry(path: Path, vert: np.ndarray, face: np.ndarray, n_v: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertex positions float64 (N, 3), faces int64 (M, 3)) once every face is a triangle, every
    position finite and every index in range (else a SourceError naming the first bad one)."""
    counts = face["__count"]
    bad = np.flatnonzero(counts != 3)
    if bad.size:
        raise _err(path, f"face {int(bad[0])} has {int(counts[bad[0]])} vertices; every face must be a "
                         f"triangle (list count 3)")
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        nbad = int((~finite).sum())
        raise _err(path, f"non-finite vertex coordinates: {nbad} of {n_v} vertices "
                         f"(first: vertex {int(np.flatnonzero(~finite)[0])})")
    faces = face[FACE_LIST_PROPERTY].astype(np.int64)
    oob = (faces < 0) | (faces >= n_v)
    if oob.any():
        fi = int(np.flatnonzero(oob.any(axis=1))[0])
        raise _err(path, f"vertex index out of range: face {fi} references {faces[fi].tolist()}, "
                         f"the file has {n_v} vertices")
    return xyz, faces


def write_house_ply(path: os.PathLike | str, vertices: np.ndarray, faces: np.ndarray, *,
                    normals: np.ndarray | None = None, uv: np.ndarray | None = None,
                    colors: np.ndarray | None = None, material_id: np.ndarray | None = None,
                    segment_id: np.ndarray | None = None, category_id: np.ndarray | None = None,
                    comment: str | None = None) -> None:
    """Write a Matterport3D-style house PLY (binary little endian, the property order of real files).

    vertices: (N, 3) float; faces: (M, 3) int; normals (N, 3), uv (N, 2) float; colors (N, 3) uint8;
    material_id / segment_id / category_id: (M,) int. Missing arrays are written as zeros
    (category_id: -1). No validation of contents: the writer is also used to make bad test files.
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    n, m = len(vertices), len(faces)
    vdt = np.dtype([(k, v) for k, v in VERTEX_PROPERTIES.items()])
    fdt = np.dtype([("__count", "<u1"), (FACE_LIST_PROPERTY, "<i4", (3,))]
                   + [(k, v) for k, v in FACE_SCALAR_PROPERTIES.items()])
    v = np.zeros(n, dtype=vdt)
    for i, k in enumerate("xyz"):
        v[k] = vertices[:, i]
    if normals is not None:
        for i, k in enumerate(("nx", "ny", "nz")):
            v[k] = np.asarray(normals)[:, i]
    if uv is not None:
        v["tx"], v["ty"] = np.asarray(uv)[:, 0], np.asarray(uv)[:, 1]
    if colors is not None:
        for i, k in enumerate(("red", "green", "blue")):
            v[k] = np.asarray(colors)[:, i]
    f = np.zeros(m, dtype=fdt)
    f["__count"] = 3
    f[FACE_LIST_PROPERTY] = faces.reshape(m, 3)
    f["material_id"] = 0 if material_id is None else material_id
    f["segment_id"] = 0 if segment_id is None else segment_id
    f["category_id"] = -1 if category_id is None else category_id
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header.append(f"comment {comment}")
    header.append(f"element vertex {n}")
    header += [f"property {_type_name(t)} {k}" for k, t in VERTEX_PROPERTIES.items()]
    header.append(f"element face {m}")
    header.append(f"property list uchar int {FACE_LIST_PROPERTY}")
    header += [f"property int {k}" for k in FACE_SCALAR_PROPERTIES]
    header.append("end_header")
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())
