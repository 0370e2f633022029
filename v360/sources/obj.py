"""Fast Wavefront OBJ + MTL reader and writer (numpy, no Blender).

Supported OBJ statements: `v` (x y z, extra w / colour values ignored), `vt` (u v, extra w
ignored), `vn` (skipped: normals are not needed), `f` with the `v`, `v/vt`, `v/vt/vn` and `v//vn`
forms and negative (relative) indices, polygons (fan-triangulated), `usemtl`, `mtllib`. Other
statements (o, g, s, l, p, comments) are ignored.

Speed: the file is read whole, lines are grouped by statement and each group is parsed with one
`np.fromstring` call; per-line Python work is limited to the line split and a 2-byte key. A
1M-face file parses in a few seconds. Lines that do not fit the fast path (mixed face forms,
odd value counts) fall back to a per-line parser for that group.

Axis handling: `up="z"` keeps coordinates (Matterport3D); `up="y"` maps a y-up file to the z-up
frame by (x, y, z) -> (x, -z, y) (Stanford2D3D, = Blender's default OBJ import). The writer applies
the inverse.

Material names: Blender-style numeric suffixes (`.001`) are stripped in `ObjMesh.material_names`
(the raw names are kept in `raw_material_names`).
"""
from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .building import SourceError

_SUFFIX = re.compile(r"\.\d{3,}$")


def strip_blender_suffix(name: str) -> str:
    """`wall_1_office_1_1.001` -> `wall_1_office_1_1` (Blender's duplicate-name suffix)."""
    return _SUFFIX.sub("", name)


def y_up_to_z_up(xyz: np.ndarray) -> np.ndarray:
    """(x, y, z) -> (x, -z, y) for (..., 3) arrays (y-up OBJ -> z-up area frame)."""
    xyz = np.asarray(xyz)
    return np.stack([xyz[..., 0], 0.0 - xyz[..., 2], xyz[..., 1]], axis=-1)


def z_up_to_y_up(xyz: np.ndarray) -> np.ndarray:
    """Inverse of `y_up_to_z_up`: (X, Y, Z) -> (X, Z, -Y)."""
    xyz = np.asarray(xyz)
    return np.stack([xyz[..., 0], xyz[..., 2], 0.0 - xyz[..., 1]], axis=-1)


@dataclass
class ObjMesh:
    """A parsed OBJ, triangulated.

    vertices: float64 (N, 3), in the z-up frame (after the `up` mapping).
    uv: float32 (T, 2) texture coordinates (T may be 0).
    faces: int64 (M, 3) 0-based vertex indices.
    face_uv: int64 (M, 3) 0-based indices into `uv`, -1 where a corner has none.
    face_material: int32 (M,) index into `material_names`, -1 for faces before any usemtl.
    material_names: list[str] usemtl names with Blender `.NNN` suffixes stripped (for labels).
    raw_material_names: list[str] the same materials as written in the file (for MTL look-up).
    mtllibs: list[str] mtllib file names as written (relative to the OBJ's folder).
    face_polygon: int64 (M,) index of the source `f` statement of each triangle.
    """

    vertices: np.ndarray
    uv: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray
    face_material: np.ndarray
    material_names: list[str]
    raw_material_names: list[str]
    mtllibs: list[str]
    face_polygon: np.ndarray


@dataclass
class MtlMaterial:
    """One `newmtl` of an MTL file. kd: sRGB diffuse colour in [0, 1]; map_kd: absolute path or None."""

    name: str
    kd: tuple[float, float, float] = (0.5, 0.5, 0.5)
    map_kd: str | None = None
    extra: dict = field(default_factory=dict)


def _err(path, problem: str) -> SourceError:
    return SourceError(f"{path}: {problem}")


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise _err(path, "file not found") from None
    except IsADirectoryError:
        raise _err(path, "is a directory, expected a file") from None
    except OSError as e:
        raise _err(path, f"cannot read: {e.strerror or e}") from None


def _normalise(data: bytes) -> bytes:
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if b"\\\n" in data:  # line continuation
        data = data.replace(b"\\\n", b" ")
    if b"\t" in data:
        data = data.replace(b"\t", b" ")
    return data


def _floats(blob: bytes) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.fromstring(blob, dtype=np.float64, sep=" ")


def _ints(blob: bytes) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.fromstring(blob, dtype=np.int64, sep=" ")


class _Lines:
    """Line index of a normalised OBJ byte string without making one Python object per line."""

    def __init__(self, data: bytes):
        self.data = data
        arr = np.frombuffer(data, dtype=np.uint8)
        nl = np.flatnonzero(arr == 10)
        self.starts = np.r_[0, nl + 1]
        self.ends = np.r_[nl, len(data)]
        pad = np.concatenate([arr, np.zeros(2, dtype=np.uint8)])
        self.c0 = pad[self.starts]
        self.c1 = pad[self.starts + 1]

    def select(self, c0: bytes, c1: bytes | None) -> np.ndarray:
        """Indices (int64) of lines whose first two bytes are c0 c1 (c1=None: any second byte)."""
        m = self.c0 == ord(c0)
        if c1 is not None:
            m &= self.c1 == ord(c1)
        return np.flatnonzero(m)

    def line(self, i: int) -> bytes:
        return self.data[int(self.starts[i]):int(self.ends[i])]

    def gather(self, idx: np.ndarray) -> bytes:
        """The lines `idx` (sorted) joined by newlines; consecutive lines are copied as one slice."""
        if len(idx) == 0:
            return b""
        brk = np.flatnonzero(np.diff(idx) != 1)
        first = idx[np.r_[0, brk + 1]]
        last = idx[np.r_[brk, len(idx) - 1]]
        d, st, en = self.data, self.starts, self.ends
        return b"\n".join(d[int(st[a]):int(en[b])] for a, b in zip(first.tolist(), last.tolist()))


def _tokens_per_line(blob: bytes) -> np.ndarray:
    """Whitespace-separated token count of each newline-separated line of `blob`, int64 (lines,)."""
    b = np.frombuffer(blob, dtype=np.uint8)
    is_nl = b == 10
    is_sep = is_nl | (b == 32)
    tok_start = ~is_sep
    tok_start[1:] &= is_sep[:-1]
    bounds = np.r_[0, np.flatnonzero(is_nl) + 1, len(b)]  # line i = bytes [bounds[i], bounds[i+1])
    return np.diff(np.searchsorted(np.flatnonzero(tok_start), bounds))


def _parse_values(path: Path, blob: bytes, n: int, strip: bytes, keep: int, allowed: tuple[int, ...],
                  what: str, line_no: np.ndarray) -> np.ndarray:
    """Parse n `v`/`vt` lines (joined in `blob`) into float64 (n, keep): the first `keep` values per line.

    strip: the statement letters to delete before number parsing (they never occur in numbers)."""
    if n == 0:
        return np.zeros((0, keep))
    vals = _floats(blob.translate(None, strip))
    if vals.size == n * allowed[0]:
        return vals.reshape(n, allowed[0])[:, :keep]
    counts = _tokens_per_line(blob) - 1  # minus the statement token
    k = int(counts[0]) if len(counts) == n else -1
    if k in allowed and vals.size == n * k and (counts == k).all():
        return vals.reshape(n, k)[:, :keep]
    out = np.empty((n, keep))
    for i, ln in enumerate(blob.split(b"\n")):  # slow path: mixed value counts
        tok = ln.split()[1:]
        if len(tok) < keep:
            raise _err(path, f"line {int(line_no[i]) + 1}: {what} needs {keep} values, got {len(tok)}")
        try:
            out[i] = [float(t) for t in tok[:keep]]
        except ValueError:
            raise _err(path, f"line {int(line_no[i]) + 1}: malformed {what} {ln.decode(errors='replace')!r}") \
                from None
    return out


def _parse_faces_slow(path: Path, lines: list[bytes], line_no: np.ndarray):
    counts = np.empty(len(lines), dtype=np.int64)
    vi: list[int] = []
    ti: list[int] = []
    for i, ln in enumerate(lines):
        tok = ln.split()[1:]
        counts[i] = len(tok)
        for t in tok:
            parts = t.split(b"/")
            try:
                vi.append(int(parts[0]))
                ti.append(int(parts[1]) if len(parts) > 1 and parts[1] else 0)
            except ValueError:
                raise _err(path, f"line {int(line_no[i]) + 1}: malformed face {ln.decode(errors='replace')!r}") \
                    from None
    return counts, np.asarray(vi, dtype=np.int64), np.asarray(ti, dtype=np.int64)


def _parse_faces(path: Path, blob: bytes, n: int, line_no: np.ndarray):
    """Parse n `f` lines joined in `blob`. Returns (corner count per polygon (P,), vertex index per
    corner (C,), uv index per corner (C,)), indices as written (1-based, negative = relative, 0 = no uv)."""
    b = np.frombuffer(blob, dtype=np.uint8)
    bounds = np.r_[0, np.flatnonzero(b == 10) + 1, len(b)]  # line i = bytes [bounds[i], bounds[i+1])
    counts = _tokens_per_line(blob) - 1  # minus the leading "f" token
    slashes = np.diff(np.searchsorted(np.flatnonzero(b == 47), bounds))
    if len(counts) == n and n:
        k = int(slashes[0] // max(int(counts[0]), 1))
        if k in (0, 1, 2) and np.array_equal(slashes, counts * k):
            fast = blob.translate(None, b"f")
            if k == 2:
                fast = fast.replace(b"//", b"/0/")
            nums = _ints(fast.replace(b"/", b" "))
            per = k + 1
            if nums.size == int(counts.sum()) * per:
                nums = nums.reshape(-1, per)
                vi = nums[:, 0]
                ti = nums[:, 1] if per > 1 else np.zeros(len(nums), dtype=np.int64)
                return counts, vi, ti
    return _parse_faces_slow(path, blob.split(b"\n"), line_no)


def _resolve(path: Path, idx: np.ndarray, defined_before, total: int, what: str,
             corner_line: np.ndarray, allow_absent: bool) -> np.ndarray:
    """1-based / negative OBJ indices -> 0-based; absent (0) -> -1 when allowed."""
    out = np.where(idx > 0, idx - 1, defined_before + idx)
    absent = idx == 0
    if allow_absent:
        out[absent] = -1
        bad = ~absent & ((out < 0) | (out >= total))
    else:
        bad = absent | (out < 0) | (out >= total)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise _err(path, f"line {int(corner_line[i]) + 1}: face {what} index {int(idx[i])} out of range "
                         f"({total} {what}s defined before it)")
    return out


def read_obj(path: os.PathLike | str, *, up: str = "z") -> ObjMesh:
    """Read an OBJ file; polygons are fan-triangulated. See `ObjMesh` for the arrays.

    up: "z" (no rotation, Matterport3D) or "y" (y-up file -> z-up frame via (x, y, z) -> (x, -z, y)).
    Raises SourceError (naming the file) if it is missing, malformed, has non-finite vertices,
    no faces, or an index out of range.
    """
    if up not in ("z", "y"):
        raise ValueError(f"up must be 'z' or 'y', got {up!r}")
    path = Path(path)
    data = _normalise(_read_bytes(path))
    if data.startswith(b" ") or b"\n " in data:  # indented lines: strip them (rare, slower)
        data = b"\n".join(ln.lstrip() for ln in data.split(b"\n"))
    L = _Lines(data)
    v_idx = L.select(b"v", b" ")
    vt_idx = L.select(b"v", b"t")
    f_idx = L.select(b"f", b" ")
    um_idx = L.select(b"u", None)
    ml_idx = L.select(b"m", None)

    verts = _parse_values(path, L.gather(v_idx), len(v_idx), b"v", 3, (3, 4, 6, 7), "vertex", v_idx)
    if len(verts) and not np.isfinite(verts).all():
        bad = np.flatnonzero(~np.isfinite(verts).all(axis=1))
        raise _err(path, f"non-finite vertex coordinates: {bad.size} of {len(verts)} vertices "
                         f"(first at line {int(v_idx[bad[0]]) + 1})")
    uv = _parse_values(path, L.gather(vt_idx), len(vt_idx), b"vt", 2, (2, 3), "texture coordinate",
                       vt_idx).astype(np.float32)
    if len(f_idx) == 0:
        raise _err(path, "no faces (no 'f' lines)")
    counts, vi, ti = _parse_faces(path, L.gather(f_idx), len(f_idx), f_idx)
    if (counts < 3).any():
        i = int(np.flatnonzero(counts < 3)[0])
        raise _err(path, f"line {int(f_idx[i]) + 1}: face with {int(counts[i])} vertices (need >= 3)")
    corner_poly = np.repeat(np.arange(len(counts)), counts)
    corner_line = f_idx[corner_poly]
    before = np.searchsorted(v_idx, corner_line) if (vi < 0).any() else 0
    vi = _resolve(path, vi, before, len(verts), "vertex", corner_line, allow_absent=False)
    if uv.shape[0] or (ti != 0).any():
        before = np.searchsorted(vt_idx, corner_line) if (ti < 0).any() else 0
        ti = _resolve(path, ti, before, len(uv), "texture coordinate", corner_line, allow_absent=True)
    else:
        ti = np.full(len(ti), -1, dtype=np.int64)

    tri_poly, corners = _fan_triangles(counts)
    faces = vi[corners]
    face_uv = ti[corners]
    raw_names, poly_mat = _face_materials(L, um_idx, f_idx)
    mtllibs = _mtllibs(L, ml_idx, path)
    if up == "y":
        verts = y_up_to_z_up(verts)
    return ObjMesh(
        vertices=np.ascontiguousarray(verts, dtype=np.float64),
        uv=uv.reshape(-1, 2),
        faces=faces.astype(np.int64),
        face_uv=face_uv.astype(np.int64),
        face_material=poly_mat[tri_poly].astype(np.int32),
        material_names=[strip_blender_suffix(n) for n in raw_names],
        raw_material_names=raw_names,
        mtllibs=mtllibs,
        face_polygon=tri_poly.astype(np.int64),
    )


def _fan_triangles(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation of polygons of `counts` corners: polygon with corners c0..c(n-1) ->
    (c0, ci, ci+1), i = 1..n-2. Returns (polygon of each triangle, its three corner indices)."""
    ntri = counts - 2
    start = np.cumsum(counts) - counts
    tri_poly = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(len(tri_poly)) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    c0 = start[tri_poly]
    return tri_poly, np.stack([c0, c0 + k + 1, c0 + k + 2], axis=1)


def _face_materials(L: "_Lines", um_idx: np.ndarray, f_idx: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Materials: the last usemtl before each f line. Returns (material names in order of first
    use, material index int32 per polygon, -1 before any usemtl)."""
    raw_names: list[str] = []
    name_index: dict[str, int] = {}
    use_mat = np.empty(len(um_idx), dtype=np.int32)
    n_use = 0
    use_lines = []
    for i in um_idx.tolist():
        ln = L.line(i)
        if not ln.startswith(b"usemtl "):
            continue
        parts = ln.split(None, 1)
        name = parts[1].strip().decode("utf-8", errors="replace") if len(parts) > 1 else ""
        if name not in name_index:
            name_index[name] = len(raw_names)
            raw_names.append(name)
        use_mat[n_use] = name_index[name]
        use_lines.append(i)
        n_use += 1
    use_mat = use_mat[:n_use]
    use_pos = np.searchsorted(np.asarray(use_lines, dtype=np.int64), f_idx, side="right") - 1
    poly_mat = np.full(len(f_idx), -1, dtype=np.int32)
    if n_use:
        poly_mat[use_pos >= 0] = use_mat[use_pos[use_pos >= 0]]
    return raw_names, poly_mat


def _mtllibs(L: "_Lines", ml_idx: np.ndarray, path: Path) -> list[str]:
    """The material library names of the mtllib lines."""
    mtllibs = []
    for i in ml_idx.tolist():
        ln = L.line(i)
        if ln.startswith(b"mtllib "):
            parts = ln.split(None, 1)
            if len(parts) > 1:
                rest = parts[1].strip().decode("utf-8", errors="replace")
                # The spec allows several file names on one line; a single name with spaces that
                # exists as a file is kept whole.
                whole = (path.parent / rest.replace("\\", "/")).is_file()
                mtllibs.extend([rest] if whole or " " not in rest else rest.split())
    return mtllibs


# Options of map_Kd and how many numeric arguments each takes (at most).
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
                "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-type": 1}


def _map_filename(tokens: list[str]) -> str:
    i = 0
    while i < len(tokens) and tokens[i] in _MAP_OPTIONS:
        n = _MAP_OPTIONS[tokens[i]]
        i += 1
        j = 0
        while j < n and i < len(tokens) - 1:
            try:
                float(tokens[i])
            except ValueError:
                if tokens[i] not in ("on", "off") and tokens[i - 1] not in ("-imfchan", "-type"):
                    break
            i += 1
            j += 1
    return " ".join(tokens[i:])


def read_mtl(path: os.PathLike | str) -> dict[str, MtlMaterial]:
    """Read an MTL file: {newmtl name: MtlMaterial}. Texture paths are resolved relative to the
    MTL's folder (backslashes accepted). Raises SourceError if the file is missing."""
    path = Path(path)
    text = _normalise(_read_bytes(path)).decode("utf-8", errors="replace")
    mats: dict[str, MtlMaterial] = {}
    cur: MtlMaterial | None = None
    for no, raw in enumerate(text.split("\n"), 1):
        ln = raw.strip()
        if not ln or ln.startswith("#"):
            continue
        parts = ln.split(None, 1)
        key = parts[0]
        rest = parts[1].strip() if len(parts) > 1 else ""
        if key == "newmtl":
            cur = MtlMaterial(name=rest)
            mats[rest] = cur
        elif cur is None:
            continue
        elif key == "Kd":
            try:
                vals = [float(x) for x in rest.split()[:3]]
            except ValueError:
                raise _err(path, f"line {no}: malformed Kd {rest!r}") from None
            if len(vals) == 1:
                vals = vals * 3
            if len(vals) != 3:
                raise _err(path, f"line {no}: Kd needs 3 values, got {rest!r}")
            cur.kd = (vals[0], vals[1], vals[2])
        elif key == "map_Kd":
            name = _map_filename(rest.split()).replace("\\", "/")
            if name:
                cur.map_kd = os.path.normpath(os.path.join(os.path.abspath(path.parent), name))
        else:
            cur.extra[key] = rest
    return mats


def lookup_material(mats: dict[str, MtlMaterial], raw_name: str) -> MtlMaterial | None:
    """The MTL entry for a usemtl name: exact match first, then with the Blender suffix stripped."""
    if raw_name in mats:
        return mats[raw_name]
    return mats.get(strip_blender_suffix(raw_name))


def _fmt_rows(fmt: str, arr: np.ndarray) -> str:
    if len(arr) == 0:
        return ""
    return (fmt * len(arr)) % tuple(arr.ravel().tolist())


def write_obj(path: os.PathLike | str, vertices: np.ndarray, faces: np.ndarray, *,
              uv: np.ndarray | None = None, face_uv: np.ndarray | None = None,
              normals: np.ndarray | None = None,
              face_material: np.ndarray | None = None, material_names: list[str] | None = None,
              mtllib: str | None = None, up: str = "z", header: str | None = None) -> None:
    """Write an OBJ. vertices float (N, 3) in the z-up frame (mapped back to y-up if up="y");
    faces int (M, 3) 0-based; uv float (T, 2); face_uv int (M, 3) 0-based into uv; normals float
    (N, 3) per vertex (written as vn, indexed like the vertices: `v/vt/vn`); face_material int (M,)
    into material_names. Faces are written in the given order, with a usemtl line whenever the
    material changes.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if up == "y":
        vertices = z_up_to_y_up(vertices)
        if normals is not None:
            normals = z_up_to_y_up(normals)
    parts: list[str] = []
    if header:
        parts.append("".join(f"# {h}\n" for h in header.splitlines()))
    if mtllib:
        parts.append(f"mtllib {mtllib}\n")
    parts.append(_fmt_rows("v %.6f %.6f %.6f\n", vertices))
    if uv is not None:
        parts.append(_fmt_rows("vt %.6f %.6f\n", np.asarray(uv, dtype=np.float64)))
    if normals is not None:
        parts.append(_fmt_rows("vn %.6f %.6f %.6f\n", np.asarray(normals, dtype=np.float64)))
    f1 = faces + 1
    if uv is not None and face_uv is not None:
        t1 = np.asarray(face_uv, dtype=np.int64) + 1
        if normals is not None:
            cols = np.stack([f1, t1, f1], axis=2).reshape(len(f1), 9)
            fmt = "f %d/%d/%d %d/%d/%d %d/%d/%d\n"
        else:
            cols = np.stack([f1, t1], axis=2).reshape(len(f1), 6)
            fmt = "f %d/%d %d/%d %d/%d\n"
    elif normals is not None:
        cols = np.stack([f1, f1], axis=2).reshape(len(f1), 6)
        fmt = "f %d//%d %d//%d %d//%d\n"
    else:
        cols, fmt = f1, "f %d %d %d\n"
    if face_material is None or material_names is None:
        parts.append(_fmt_rows(fmt, cols))
    else:
        fm = np.asarray(face_material)
        change = np.flatnonzero(np.r_[True, fm[1:] != fm[:-1]]) if len(fm) else np.zeros(0, int)
        bounds = np.r_[change, len(fm)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            parts.append(f"usemtl {material_names[int(fm[a])]}\n")
            parts.append(_fmt_rows(fmt, cols[a:b]))
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("".join(parts))


def write_mtl(path: os.PathLike | str, materials: list[tuple[str, tuple[float, float, float], str | None]]) -> None:
    """Write an MTL: materials = [(name, kd rgb in [0, 1], map_Kd path relative to the MTL or None)]."""
    out = []
    for name, kd, tex in materials:
        out.append(f"newmtl {name}\nKa 0 0 0\nKd {kd[0]:.6f} {kd[1]:.6f} {kd[2]:.6f}\nKs 0 0 0\nd 1\nillum 1\n")
        if tex:
            out.append(f"map_Kd {tex}\n")
        out.append("\n")
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("".join(out))
