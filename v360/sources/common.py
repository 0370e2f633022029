"""Helpers shared by the adapters: OBJ -> RenderMesh, face-label transfer between meshes, scan-position checks."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .building import UNLABELLED, Material, RenderMesh, SourceError
from .obj import lookup_material, read_mtl, read_obj

DEFAULT_LABEL_TOLERANCE_M = 0.05
DEFAULT_SCAN_MARGIN_M = 0.25


def check_root_dir(data_root, source: str) -> None:
    """Raise SourceError naming `data_root` unless it is an existing directory (a source's data root)."""
    p = Path(data_root)
    if not p.exists():
        raise SourceError(f"{p}: {source} data root not found")
    if not p.is_dir():
        raise SourceError(f"{p}: {source} data root is not a directory")


def face_centroids(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centroids float64 (M, 3) of triangles `faces` int (M, 3) over `vertices` float (N, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point float64 (..., 3) to each point p (..., 3) on triangle (a, b, c) (each (..., 3)).

    The region tests of Ericson, Real-Time Collision Detection, 5.1.5, vectorised; degenerate
    triangles fall back to their nearest vertex/edge through the same tests."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("...i,...i", ab, ap), np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("...i,...i", ab, bp), np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("...i,...i", ab, cp), np.einsum("...i,...i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in = np.where(denom != 0, vb / denom, 0.0)
        w_in = np.where(denom != 0, vc / denom, 0.0)
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    out = a + ab * v_in[..., None] + ac * w_in[..., None]  # interior
    cases = [  # applied from the last to the first, so the first matching region wins
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * t_bc[..., None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[..., None]),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[..., None]),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, value in cases:
        out = np.where(mask[..., None], np.broadcast_to(value, out.shape), out)
    return out


# Barycentric sample points of a face for the label transfer: the centroid first, then points
# near the vertices and the edge midpoints (so that a sliver of the face is seen) and in between.
_E = 0.02
_FACE_SAMPLES = np.array([[1 / 3, 1 / 3, 1 / 3],
                          [1 - 2 * _E, _E, _E], [_E, 1 - 2 * _E, _E], [_E, _E, 1 - 2 * _E],
                          [0.5 - _E / 2, 0.5 - _E / 2, _E], [_E, 0.5 - _E / 2, 0.5 - _E / 2],
                          [0.5 - _E / 2, _E, 0.5 - _E / 2],
                          [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])


def transfer_face_labels(src_vertices: np.ndarray, src_faces: np.ndarray, src_labels: np.ndarray,
                         dst_vertices: np.ndarray, dst_faces: np.ndarray,
                         tolerance: float = DEFAULT_LABEL_TOLERANCE_M, candidates: int = 16,
                         chunk: int = 20_000) -> tuple[np.ndarray, dict]:
    """Give each destination face the label of the source face nearest to its centroid.

    src_vertices float (Ns, 3), src_faces int (Ms, 3), src_labels int (Ms,);
    dst_vertices float (Nd, 3), dst_faces int (Md, 3). The `candidates` source faces with the
    nearest centroids are compared by the exact point-to-triangle distance from the destination
    face's centroid, so two different triangulations of one surface (Matterport's textured OBJ and
    its house PLY) still match where their faces differ in size. Where source surfaces overlap in one
    plane (a furniture box's bottom faces lying in the floor), a destination face's centroid can
    touch both: the label is then the one that covers most of the face's sample points
    (`_FACE_SAMPLES`), so a floor face reaching under a sofa stays floor. Destination faces farther
    than `tolerance` metres from every candidate get UNLABELLED. Exact for the same triangulation.

    Returns (labels int32 (Md,), stats) with stats = {"max_distance_m", "n_beyond_tolerance",
    "tolerance_m"} (JSON-ready).
    """
    sv = np.asarray(src_vertices, dtype=np.float64)
    sf = np.asarray(src_faces, dtype=np.int64)
    src_c = face_centroids(sv, sf)
    dst_c = face_centroids(dst_vertices, dst_faces)
    src_labels = np.asarray(src_labels, dtype=np.int32)
    labels = np.full(len(dst_c), UNLABELLED, np.int32)
    best = np.full(len(dst_c), np.inf)
    if len(src_c) and len(dst_c):
        k = int(min(max(1, candidates), len(src_c)))
        tree = cKDTree(src_c)
        # fast path: a face whose centroid coincides with a source centroid is the same face
        d0, i0 = tree.query(dst_c, k=1, workers=-1)
        same = d0 <= 1e-5  # 10 um: the same face written at float32 / text precision
        labels[same] = src_labels[i0[same]]
        best[same] = d0[same]
        rest = np.flatnonzero(~same)
        dv = np.asarray(dst_vertices, dtype=np.float64)
        df = np.asarray(dst_faces, dtype=np.int64)
        for lo in range(0, len(rest), chunk):
            sel = rest[lo:lo + chunk]
            # the face's sample points (centroid first), and per point the labels of the source
            # faces it touches (within 1e-7 m of the nearest: rounding)
            pts = np.einsum("sj,njc->nsc", _FACE_SAMPLES, dv[df[sel]])  # (n, S, 3)
            n, ns = pts.shape[:2]
            _, idx = tree.query(pts.reshape(-1, 3), k=k, workers=-1)
            idx = idx.reshape(n, ns, k)
            tri = sf[idx]  # (n, S, k, 3)
            cp = closest_points_on_triangles(pts[:, :, None, :], sv[tri[..., 0]], sv[tri[..., 1]], sv[tri[..., 2]])
            dist = np.linalg.norm(cp - pts[:, :, None, :], axis=-1)  # (n, S, k)
            dmin = dist.min(axis=2)
            touch = dist <= dmin[..., None] + 1e-7
            lab = src_labels[idx]  # (n, S, k)
            # centroid rule: among the faces the centroid touches, the nearest centroid wins, so a
            # face keeps its own label where another face meets it at an edge
            rows = np.arange(n)
            j = np.argmax(touch[:, 0], axis=1)
            chosen = lab[rows, 0, j]
            # Several labels touch the face where source surfaces overlap in one plane (furniture
            # bottoms lying in the floor): the label must then hold for the whole face, not for
            # one point of it. Score each touching label by the sample points it covers; the
            # centroid's label keeps ties.
            big = np.iinfo(np.int32).max
            lo_lab = np.where(touch, lab, big).min(axis=(1, 2))
            hi_lab = np.where(touch, lab, -big).max(axis=(1, 2))
            for f in np.flatnonzero(lo_lab != hi_lab):
                cands = np.unique(lab[f][touch[f]])
                score = np.array([(touch[f] & (lab[f] == c)).any(axis=1).sum() for c in cands])
                own = score[cands == chosen[f]][0]
                if score.max() > own:
                    chosen[f] = cands[np.argmax(score)]
            best[sel] = dmin[:, 0]
            labels[sel] = chosen
    far = best > tolerance
    labels[far] = UNLABELLED
    stats = {"max_distance_m": float(best.max()) if len(best) else 0.0,
             "n_beyond_tolerance": int(far.sum()), "tolerance_m": float(tolerance)}
    return labels, stats


def flag_scans_outside(names: list[str], xyz: np.ndarray, vertices: np.ndarray,
                       margin: float = DEFAULT_SCAN_MARGIN_M) -> tuple[list[int], list[str]]:
    """Scan positions xyz float (V, 3) outside the mesh bounding box (vertices float (N, 3)) grown by
    `margin` metres. Returns (flagged view indices, one warning string per flagged view)."""
    lo = np.asarray(vertices).min(axis=0) - margin
    hi = np.asarray(vertices).max(axis=0) + margin
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    out = ~(((xyz >= lo) & (xyz <= hi)).all(axis=1))
    flagged = [int(i) for i in np.flatnonzero(out)]
    msgs = [f"scan {i} ({names[i]}) at ({xyz[i, 0]:.3f}, {xyz[i, 1]:.3f}, {xyz[i, 2]:.3f}) is outside the mesh "
            f"bounding box [{lo[0] + margin:.3f}, {hi[0] - margin:.3f}] x [{lo[1] + margin:.3f}, {hi[1] - margin:.3f}]"
            f" x [{lo[2] + margin:.3f}, {hi[2] - margin:.3f}] (margin {margin} m); view flagged"
            for i in flagged]
    return flagged, msgs


def materials_from_obj(obj_path: Path, mtllibs: list[str], raw_names: list[str], warnings: list[str]) -> list[Material]:
    """Materials for the OBJ's usemtl names (same order), from its mtllib files. Raises SourceError for a
    missing .mtl or a missing texture; a usemtl name with no MTL entry gets a grey material + warning,
    and so does a texture whose alpha is below 1 somewhere (the renderer ignores alpha)."""
    mats = {}
    for lib in mtllibs:
        mats.update(read_mtl(obj_path.parent / lib.replace("\\", "/")))
    out = []
    checked: set[str] = set()  # textures already checked for alpha (one warning per texture)
    for name in raw_names:
        m = lookup_material(mats, name)
        if m is None:
            warnings.append(f"{obj_path}: material {name!r} is not defined in {mtllibs or 'any .mtl'}; using grey")
            out.append(Material(name=name))
            continue
        if m.map_kd is not None and not Path(m.map_kd).is_file():
            raise SourceError(f"{m.map_kd}: texture of material {name!r} ({obj_path}) not found")
        kd = tuple(float(np.clip(c, 0.0, 1.0)) for c in m.kd)
        if m.map_kd is not None and m.map_kd not in checked:
            checked.add(m.map_kd)
            see_through = translucent_texels(m.map_kd)
            if see_through:
                warnings.append(f"{m.map_kd}: texture of material {name!r} ({obj_path}) has alpha below 1 in "
                                f"{see_through[0]} of {see_through[1]} texels; the alpha is ignored (colour taken as is)")
        out.append(Material(name=name, texture=m.map_kd, color=kd))  # type: ignore[arg-type]
    return out


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_NO_ALPHA_SUFFIXES = (".jpg", ".jpeg", ".jpe")


def translucent_texels(path: str) -> tuple[int, int] | None:
    """(texels with alpha < 1, texels) of an image with an alpha channel, or None when it has none,
    every texel is opaque, or OpenCV cannot decode it (the renderer then names the file).

    Cheap for the common cases: a JPEG has no alpha, and a PNG says in its header (colour type 4 or
    6, or a tRNS chunk) whether it has one; only then is the image decoded."""
    if path.lower().endswith(_NO_ALPHA_SUFFIXES):
        return None
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
    except OSError:
        return None
    if head.startswith(_PNG_SIGNATURE) and len(head) > 25:
        idat = head.find(b"IDAT")
        has_trns = b"tRNS" in (head if idat < 0 else head[:idat])
        if head[25] not in (4, 6) and not has_trns:
            return None
    import cv2  # local import: only images that may carry alpha need decoding

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3 or img.shape[2] != 4:
        return None
    alpha = img[..., 3]
    opaque = np.iinfo(alpha.dtype).max if alpha.dtype.kind in "ui" else 1.0
    n = int(np.count_nonzero(alpha < opaque))
    return (n, int(alpha.size)) if n else None


def render_mesh_from_obj(obj_path: Path, up: str, warnings: list[str]):
    """Read a textured OBJ into a RenderMesh (face_label all UNLABELLED; the caller fills it in).
    Returns (RenderMesh, ObjMesh)."""
    obj = read_obj(obj_path, up=up)
    materials = materials_from_obj(obj_path, obj.mtllibs, obj.raw_material_names, warnings)
    face_material = obj.face_material.copy()
    if (face_material < 0).any():
        face_material[face_material < 0] = len(materials)
        materials.append(Material(name="__default__"))
    if not obj.raw_material_names:
        warnings.append(f"{obj_path}: no usemtl statement: every face gets the default grey material "
                        "(no colour or texture from the .mtl)")
    face_uv = None
    if obj.uv.shape[0]:
        fu = obj.face_uv
        face_uv = obj.uv[np.clip(fu, 0, None)].astype(np.float32)
        face_uv[fu < 0] = 0.0
        # A face without texture coordinates cannot sample its texture (every corner would read one
        # texel): it gets its material's flat colour instead, from a copy of the material without texture.
        no_uv = (fu < 0).any(axis=1)
        textured = np.array([m.texture is not None for m in materials] + [False], bool)
        flat_faces = no_uv & textured[face_material]
        if flat_faces.any():
            flat_of: dict[int, int] = {}
            for mi in np.unique(face_material[flat_faces]).tolist():
                flat_of[mi] = len(materials)
                src = materials[mi]
                materials.append(Material(name=src.name, texture=None, color=src.color))
            remap = np.arange(len(materials), dtype=face_material.dtype)
            for mi, fi in flat_of.items():
                remap[mi] = fi
            face_material = np.where(flat_faces, remap[face_material], face_material)
            warnings.append(f"{obj_path}: {int(flat_faces.sum())} of {len(flat_faces)} faces with a textured material "
                            "have no texture coordinates (no vt index); they get the material's flat colour (Kd)")
    mesh = RenderMesh(vertices=obj.vertices, faces=obj.faces, face_material=face_material.astype(np.int32),
                      materials=materials, face_label=np.full(len(obj.faces), UNLABELLED, dtype=np.int32),
                      face_uv=face_uv, color_source="texture")
    return mesh, obj
