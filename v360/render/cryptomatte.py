"""Material naming, Cryptomatte ids and decoding, and the per-pixel output conversions.

Pure Python / numpy: no Blender, tested without it. The scene names one material per (source label,
colour material) pair (`material_name`), so the Cryptomatte *material* matte identifies the source
label of every sample; `decode_cryptomatte` turns the EXR's (id, coverage) ranks back into labels.
"""
from __future__ import annotations

import numpy as np

from v360 import conventions
from v360.errors import SourceError
from v360.sources.building import UNLABELLED, RenderMesh


def material_name(label: int, color_material: int) -> str:
    """Blender material name of the (source label, colour material) pair; `color_material` -1 =
    colour from the vertex colours. The label is recovered with `label_from_material_name`."""
    cm = "vc" if color_material < 0 else str(int(color_material))
    return f"v360_L{int(label)}_M{cm}"


def label_from_material_name(name: str) -> int | None:
    """Source label encoded in a `material_name`, or None for any other name."""
    if not name.startswith("v360_L"):
        return None
    body = name[len("v360_L"):]
    lab, sep, _ = body.partition("_M")
    if not sep:
        return None
    try:
        return int(lab)
    except ValueError:
        return None


def murmurhash3_32(data: bytes, seed: int = 0) -> int:
    """MurmurHash3 x86 32-bit of `data` (the hash Cryptomatte uses for names)."""
    m32 = 0xFFFFFFFF
    c1, c2 = 0xCC9E2D51, 0x1B873593
    h = seed & m32
    n = len(data)
    nblocks = n // 4

    def rotl(x: int, r: int) -> int:
        return ((x << r) | (x >> (32 - r))) & m32

    for i in range(nblocks):
        k = int.from_bytes(data[4 * i:4 * i + 4], "little")
        k = rotl((k * c1) & m32, 15)
        h ^= (k * c2) & m32
        h = (rotl(h, 13) * 5 + 0xE6546B64) & m32
    tail = data[4 * nblocks:]
    k = 0
    if len(tail) >= 3:
        k ^= tail[2] << 16
    if len(tail) >= 2:
        k ^= tail[1] << 8
    if len(tail) >= 1:
        k ^= tail[0]
        k = rotl((k * c1) & m32, 15)
        h ^= (k * c2) & m32
    h ^= n
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & m32
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & m32
    h ^= h >> 16
    return h


def cryptomatte_id(name: str) -> int:
    """The uint32 bit pattern of the float32 Cryptomatte id of `name` (MurmurHash3 with the
    Cryptomatte fix that keeps the float finite and normal)."""
    h = murmurhash3_32(name.encode("utf-8"))
    exponent = (h >> 23) & 0xFF
    if exponent in (0, 255):
        h ^= 1 << 23
    return h


def face_material_groups(mesh: RenderMesh) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Group faces by (colour material, source label).

    Returns (group int32 (M,) index per face, groups [(colour material or -1, label)]), groups in
    sorted order. With `color_source == "vertex_color"` the colour material is -1 for every face.
    """
    labels = np.asarray(mesh.face_label, dtype=np.int64)
    if mesh.color_source == "vertex_color":
        mats = np.full(labels.shape, -1, dtype=np.int64)
    else:
        mats = np.asarray(mesh.face_material, dtype=np.int64)
    key = (mats + 1) * (1 << 32) + (labels + (1 << 31))
    uniq, inverse = np.unique(key, return_inverse=True)
    groups = [(int(k >> 32) - 1, int((k & 0xFFFFFFFF) - (1 << 31))) for k in uniq.tolist()]
    return inverse.astype(np.int32).reshape(-1), groups


def decode_cryptomatte(ids: np.ndarray, coverage: np.ndarray, id_to_label: dict[int, int],
                       k: int) -> tuple[np.ndarray, np.ndarray]:
    """Cryptomatte ranks -> source-label ranks.

    ids: float32 (H, W, R) rank ids (as rendered), coverage: float32 (H, W, R), R >= k.
    id_to_label: uint32 id bit pattern -> source label.
    Ranks of the same label are merged (coverage summed), sorted by coverage (descending) and cut
    to k. Returns (labels int32 (H, W, k), -1 where empty; coverage float32 (H, W, k)).
    """
    ids = np.ascontiguousarray(ids, dtype=np.float32)
    bits = ids.view(np.uint32)
    cov = np.array(coverage, dtype=np.float32)
    keys = np.array(sorted(id_to_label), dtype=np.uint32)
    vals = np.array([id_to_label[int(x)] for x in keys], dtype=np.int32)
    lab = np.full(bits.shape, UNLABELLED, dtype=np.int32)
    if len(keys):
        pos = np.clip(np.searchsorted(keys, bits), 0, len(keys) - 1)
        found = keys[pos] == bits
        lab[found] = vals[pos[found]]
    else:
        found = np.zeros(bits.shape, dtype=bool)
    # Samples of materials that are not ours (none exist in our scenes) and empty ranks count as none.
    cov[~found] = 0.0
    cov[~(cov > 0)] = 0.0
    r = bits.shape[-1]
    for i in range(1, r):
        for j in range(i):
            same = (lab[..., i] == lab[..., j]) & (cov[..., i] > 0) & (cov[..., j] > 0)
            if same.any():
                cov[..., j][same] += cov[..., i][same]
                cov[..., i][same] = 0.0
    order = np.argsort(-cov, axis=-1, kind="stable")
    cov = np.take_along_axis(cov, order, axis=-1)[..., :k]
    lab = np.take_along_axis(lab, order, axis=-1)[..., :k]
    lab[cov <= 0] = UNLABELLED
    if cov.shape[-1] < k:  # fewer rendered ranks than asked (cannot happen with our depth rule)
        pad = k - cov.shape[-1]
        cov = np.concatenate([cov, np.zeros(cov.shape[:-1] + (pad,), np.float32)], axis=-1)
        lab = np.concatenate([lab, np.full(lab.shape[:-1] + (pad,), UNLABELLED, np.int32)], axis=-1)
    return lab.astype(np.int32), cov.astype(np.float32)


def encode_color(linear_rgb: np.ndarray, gamma: float | None = None) -> np.ndarray:
    """Scene-linear float (..., 3) -> sRGB uint8 (..., 3), optionally raised to 1/gamma."""
    enc = conventions.srgb_encode(linear_rgb)
    if gamma is not None and gamma != 1.0:
        enc = np.power(enc, 1.0 / gamma)
    return np.clip(np.rint(enc * 255.0), 0, 255).astype(np.uint8)


def clean_depth(z: np.ndarray) -> np.ndarray:
    """Cycles Z pass float (H, W) -> depth float32 (H, W), 0 where nothing is hit."""
    z = np.asarray(z, dtype=np.float32)
    miss = ~np.isfinite(z) | (z >= conventions.BLENDER_DEPTH_MISS) | (z <= 0)
    return np.where(miss, np.float32(0.0), z).astype(np.float32)


def orient_normals(normal: np.ndarray, hit: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) facing the camera (n . d < 0), 0 where `hit` is False or the
    normal is degenerate."""
    n = np.asarray(normal, dtype=np.float64)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = hit[..., None] & (length > 1e-6)
    n = np.where(ok, n / np.where(length > 0, length, 1.0), 0.0)
    flip = np.sum(n * directions, axis=-1, keepdims=True) > 0
    n = np.where(flip, -n, n)
    return n.astype(np.float32)


def check_mesh(mesh: RenderMesh) -> None:
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise SourceError(f"render mesh: vertices {v.shape} / faces {f.shape} are not (N,3)/(M,3)")
    if len(f) == 0:
        raise SourceError("render mesh has no faces")
    if not np.isfinite(v).all():
        raise SourceError("render mesh has non-finite vertices")
    if f.min() < 0 or f.max() >= len(v):
        raise SourceError("render mesh: face vertex index out of range")
    m = len(f)
    if np.shape(mesh.face_label) != (m,) or np.shape(mesh.face_material) != (m,):
        raise SourceError("render mesh: face_label / face_material do not have one entry per face")
    if mesh.color_source == "vertex_color":
        if mesh.vertex_colors is None or np.shape(mesh.vertex_colors) != (len(v), 3):
            raise SourceError("render mesh: color_source is vertex_color but vertex_colors is not (N,3)")
    elif mesh.color_source != "texture":
        raise SourceError(f"render mesh: unknown color_source {mesh.color_source!r}")
    else:
        fm = np.asarray(mesh.face_material)
        if fm.min() < 0 or fm.max() >= len(mesh.materials):
            raise SourceError("render mesh: face_material index out of range")
        if mesh.face_uv is not None and np.shape(mesh.face_uv) != (m, 3, 2):
            raise SourceError(f"render mesh: face_uv {np.shape(mesh.face_uv)} is not (M,3,2)")

