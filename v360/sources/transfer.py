"""Helpers shared by the adapters: face-label transfer between meshes and scan-position checks."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .building import UNLABELLED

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
