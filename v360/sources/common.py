"""Helpers shared by the adapters: OBJ -> RenderMesh, face-label transfer between meshes, scan-position checks."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .building import UNLABELLED, Material, RenderMesh, SourceError
from .obj import lookup_material, read_mtl, read_obj

DEFAULT_LABEL_TOLERANCE_M = 0.05
DEFAULT_SCAN_MARGIN_M = 0.25


def face_centroids(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centroids float64 (M, 3) of triangles `faces` int (M, 3) over `vertices` float (N, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0


def transfer_face_labels(src_vertices: np.ndarray, src_faces: np.ndarray, src_labels: np.ndarray,
                         dst_vertices: np.ndarray, dst_faces: np.ndarray,
                         tolerance: float = DEFAULT_LABEL_TOLERANCE_M) -> tuple[np.ndarray, dict]:
    """Give each destination face the label of the source face with the nearest centroid.

    src_vertices float (Ns, 3), src_faces int (Ms, 3), src_labels int (Ms,);
    dst_vertices float (Nd, 3), dst_faces int (Md, 3). Destination faces whose nearest source
    centroid is farther than `tolerance` metres get UNLABELLED. Exact when both meshes are the
    same triangulation (in any face/vertex order): matching centroids are at distance ~0.

    Returns (labels int32 (Md,), stats) with stats = {"max_distance_m", "n_beyond_tolerance",
    "tolerance_m"} (JSON-ready).
    """
    src_c = face_centroids(src_vertices, src_faces)
    dst_c = face_centroids(dst_vertices, dst_faces)
    tree = cKDTree(src_c)
    dist, idx = tree.query(dst_c, k=1, workers=-1)
    labels = np.asarray(src_labels, dtype=np.int32)[idx]
    far = dist > tolerance
    labels = np.where(far, np.int32(UNLABELLED), labels).astype(np.int32)
    stats = {"max_distance_m": float(dist.max()) if len(dist) else 0.0,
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
    missing .mtl or a missing texture; a usemtl name with no MTL entry gets a grey material + warning."""
    mats = {}
    for lib in mtllibs:
        mats.update(read_mtl(obj_path.parent / lib.replace("\\", "/")))
    out = []
    for name in raw_names:
        m = lookup_material(mats, name)
        if m is None:
            warnings.append(f"{obj_path}: material {name!r} is not defined in {mtllibs or 'any .mtl'}; using grey")
            out.append(Material(name=name))
            continue
        if m.map_kd is not None and not Path(m.map_kd).is_file():
            raise SourceError(f"{m.map_kd}: texture of material {name!r} ({obj_path}) not found")
        kd = tuple(float(np.clip(c, 0.0, 1.0)) for c in m.kd)
        out.append(Material(name=name, texture=m.map_kd, color=kd))  # type: ignore[arg-type]
    return out


def render_mesh_from_obj(obj_path: Path, up: str, warnings: list[str]):
    """Read a textured OBJ into a RenderMesh (face_label all UNLABELLED; the caller fills it in).
    Returns (RenderMesh, ObjMesh)."""
    obj = read_obj(obj_path, up=up)
    materials = materials_from_obj(obj_path, obj.mtllibs, obj.raw_material_names, warnings)
    face_material = obj.face_material.copy()
    if (face_material < 0).any():
        face_material[face_material < 0] = len(materials)
        materials.append(Material(name="__default__"))
    face_uv = None
    if obj.uv.shape[0]:
        fu = obj.face_uv
        face_uv = obj.uv[np.clip(fu, 0, None)].astype(np.float32)
        face_uv[fu < 0] = 0.0
    mesh = RenderMesh(vertices=obj.vertices, faces=obj.faces, face_material=face_material.astype(np.int32),
                      materials=materials, face_label=np.full(len(obj.faces), UNLABELLED, dtype=np.int32),
                      face_uv=face_uv, color_source="texture")
    return mesh, obj
