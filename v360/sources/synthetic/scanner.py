"""A scanner simulator (issue 25): any synthetic room, swept by simulated RGB-D sensors, fused by
TSDF and meshed, written in the Matterport3D formats. The truth stays the clean room.

What a Matterport-style capture does, and what this does (parameters: `ScannerParams`):
- per position, three depth sensors tilted down, level and up (`tilts_deg`, mounted
  `tilt_offset_m` apart in height) turn in `yaw_steps` steps; each image is `width` x `height`
  pixels with focal length `focal_px` (a PrimeSense-class QVGA sensor, ~65 x 51 degrees);
- positions: the building's scan positions (the .house P lines) and `survey_per_room` extra
  survey positions per room box (seeded, in free space, never written as panoramas);
- returns between `range_m`; none where the ray meets the surface more obliquely than
  `grazing_deg`; `dropout` of the returns dropped at random; range noise sigma =
  noise_m[0] + noise_m[1] * d^2 (d in metres) along the ray; each image registered with a pose
  error (a shift of sigma `pose_m` per axis, a rotation of sigma `pose_deg` per axis);
- fusion: a numpy TSDF (projective distance to each voxel centre, truncated at
  `trunc_voxels` voxels, weight (sigma(1 m) / sigma)^2), updated only in the band +-trunc around
  each return, in a volume bounded by the building's mesh; meshed by scikit-image's marching
  cubes where every corner of a cube got >= `min_samples` samples;
- decimation by vertex clustering on a `cluster_m` grid (the cluster's mean position);
- labels and colours: each fused face takes the clean surface nearest to its centroid
  (scipy cKDTree over points sampled every `label_sample_m` on the clean surfaces; a wall's
  points behind a decal are left out, so the decal wins).
Seeded (`seed`) and deterministic. Cached: `ensure_fused` writes `<root>/<key>/fused_<room>/`
once per room and parameter hash; `$XDG_CACHE_HOME/v360/fused` by default. The stamp records the
clean room's digest (`scene_digest`): a cached room fused from another version of the room's
geometry is refused with its folder named, never served stale.

scikit-image is needed here only (the `test` extra installs it); the product never imports this
module. `python -m v360.sources.synthetic.scanner ROOM [--out DIR]` writes one fused room.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from v360.errors import SourceError

from .geometry import BUILDINGS, GENERATOR_VERSION, Truth
from .scenes import MeshArrays, Scene, build_scene
from .writers import write_scene

SCANNER_VERSION = "2"
STAMP = "v360_fused.json"


@dataclass(frozen=True)
class ScannerParams:
    width: int = 320
    height: int = 240
    focal_px: float = 250.0
    tilts_deg: tuple[float, ...] = (-45.0, 0.0, 45.0)
    tilt_offset_m: float = 0.2
    yaw_steps: int = 6
    survey_per_room: int = 3
    range_m: tuple[float, float] = (0.3, 6.0)
    noise_m: tuple[float, float] = (0.0015, 0.002)
    grazing_deg: float = 78.0
    dropout: float = 0.03
    pose_m: float = 0.002
    pose_deg: float = 0.05
    voxel_m: float = 0.02
    trunc_voxels: float = 2.5
    min_samples: int = 3
    cluster_m: float = 0.03
    label_sample_m: float = 0.01
    seed: int = 0

    def __post_init__(self):
        checks = [(self.width >= 8 and self.height >= 8, "width and height must be >= 8"),
                  (self.focal_px > 0, "focal_px must be > 0"), (len(self.tilts_deg) >= 1, "tilts_deg is empty"),
                  (self.yaw_steps >= 1, "yaw_steps must be >= 1"), (self.survey_per_room >= 0, "survey_per_room < 0"),
                  (0 < self.range_m[0] < self.range_m[1], "range_m must be (near, far) with 0 < near < far"),
                  (min(self.noise_m) >= 0, "noise_m must be >= 0"), (0 < self.grazing_deg <= 90, "grazing_deg"),
                  (0 <= self.dropout < 1, "dropout must be in [0, 1)"),
                  (self.pose_m >= 0 and self.pose_deg >= 0, "pose_m and pose_deg must be >= 0"), (0.002 <= self.voxel_m <= 0.1, "voxel_m"),
                  (self.trunc_voxels >= 1, "trunc_voxels must be >= 1"), (self.min_samples >= 1, "min_samples must be >= 1"),
                  (self.cluster_m >= 0, "cluster_m must be >= 0 (0: no decimation)"),
                  (self.label_sample_m > 0, "label_sample_m must be > 0")]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"ScannerParams: {what}")

    def key(self) -> str:
        """Hash of every parameter, the scanner and the generator version (the cache key)."""
        blob = json.dumps([SCANNER_VERSION, GENERATOR_VERSION, dataclasses.asdict(self)], sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class FusedRoom:
    """A fused room on disk. building_id: the house id (`fused_<room>`); data_root: the folder to
    give the Matterport3D adapter; truth: the CLEAN room's Truth (scan positions as written);
    stats: sizes, timings and parameters of the fusion (JSON-ready)."""

    room: str
    building_id: str
    data_root: Path
    truth: Truth
    stats: dict


# ------------------------------------------------------------------------------------ casting
def _surface_arrays(surfaces) -> dict:
    return {"origin": np.array([s.origin for s in surfaces], float), "u": np.array([s.u for s in surfaces], float),
            "v": np.array([s.v for s in surfaces], float), "normal": np.array([s.normal for s in surfaces], float),
            "holes": [list(s.holes) for s in surfaces]}


def cast_clean(S: dict, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest clean rectangle along rays o + t d (one origin, d (N, 3)) -> (surface index (N,), -1
    = none; t (N,), inf = none)."""
    best_t = np.full(len(d), np.inf)
    best = np.full(len(d), -1)
    for i in range(len(S["origin"])):
        nrm, org, u, v = S["normal"][i], S["origin"][i], S["u"][i], S["v"][i]
        den = d @ nrm
        num = (org - o) @ nrm
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        cand = np.flatnonzero((t > 1e-9) & (t < best_t))
        if not len(cand):
            continue
        p = o + t[cand, None] * d[cand] - org
        a, b = p @ u / (u @ u), p @ v / (v @ v)
        ok = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        for a0, a1, b0, b1 in S["holes"][i]:
            ok &= ~((a > a0) & (a < a1) & (b > b0) & (b < b1))
        cand = cand[ok]
        best_t[cand] = t[cand]
        best[cand] = i
    return best, best_t


def _small_rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector w (radians), by Rodrigues' formula."""
    a = float(np.linalg.norm(w))
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _sensor_dirs(p: ScannerParams) -> np.ndarray:
    """Unit ray directions (height*width, 3) in the sensor frame (x right, y down, z forward)."""
    u = (np.arange(p.width) + 0.5 - p.width / 2) / p.focal_px
    v = (np.arange(p.height) + 0.5 - p.height / 2) / p.focal_px
    d = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((p.height, p.width))), -1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sensor_rotation(yaw: float, tilt: float) -> np.ndarray:
    """Sensor -> world rotation: forward = (cos tilt sin yaw, cos tilt cos yaw, sin tilt), z up."""
    fwd = np.array([math.cos(tilt) * math.sin(yaw), math.cos(tilt) * math.cos(yaw), math.sin(tilt)])
    right = np.array([math.cos(yaw), -math.sin(yaw), 0.0])
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def survey_positions(sc: Scene, p: ScannerParams, rng: np.random.Generator) -> np.ndarray:
    """Extra sensor positions (world, (M, 3)): per room box `survey_per_room` points spread along
    its long axis (one per equal slice, jittered), in free space (0.4 m inside the box, 0.3 m from
    every obstacle), 1.2-1.7 m above the floor under them."""
    out = []
    frame = sc.frame
    for room in sc.rooms:
        long_ax = int(np.argmax(room.hi[:2] - room.lo[:2]))
        span = np.maximum(room.hi[:2] - room.lo[:2] - 0.8, 0.0)
        for k in range(p.survey_per_room):
            for _ in range(100):
                f = rng.random(2)
                f[long_ax] = (k + f[long_ax]) / p.survey_per_room
                xy = room.lo[:2] + 0.4 + f * span
                low = [b.hi[2] for _, b in sc.obstacles if (b.lo[:2] <= xy).all() and (xy <= b.hi[:2]).all()
                       and room.lo[2] <= b.hi[2] < room.lo[2] + 0.5]
                floor = max(low + [room.lo[2]])
                q = np.r_[xy, floor + 1.2 + 0.5 * rng.random()]
                if q[2] <= room.hi[2] - 0.4 and not any(b.contains(q, 0.3) for _, b in sc.obstacles
                                                        if b.hi[2] > floor + 1e-9):
                    out.append(frame[:3, :3] @ q + frame[:3, 3])
                    break
    return np.array(out).reshape(-1, 3)


# ------------------------------------------------------------------------------------ fusion
class _Volume:
    """Weighted TSDF sums and sample counts over a bounded voxel grid (flat arrays)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, voxel: float):
        self.lo, self.voxel = lo, voxel
        self.shape = tuple(int(x) for x in np.ceil((hi - lo) / voxel))
        n = int(np.prod(self.shape))
        self.sdf_w = np.zeros(n)
        self.w = np.zeros(n)
        self.n = np.zeros(n, np.int32)

    def integrate(self, o: np.ndarray, d: np.ndarray, t: np.ndarray, wt: np.ndarray, trunc: float) -> None:
        """Rays o + s d (d (N, 3)) with measured ranges t (N,) and weights wt (N,): the voxels the
        band [t - trunc, t + trunc] passes (sampled every voxel) get the projective distance of
        their centre, clipped to +-trunc and divided by it."""
        offs = np.arange(-trunc, trunc + 1e-9, self.voxel, dtype=np.float32)
        d32, o32 = d.astype(np.float32), o.astype(np.float32)
        pts = (t.astype(np.float32)[:, None, None] + offs[None, :, None]) * d32[:, None, :] + o32
        ijk = np.floor((pts - self.lo.astype(np.float32)) / np.float32(self.voxel)).astype(np.int32)
        ok = np.all((ijk >= 0) & (ijk < np.array(self.shape, np.int32)), axis=2)
        centre = (ijk.astype(np.float32) + 0.5) * np.float32(self.voxel) + (self.lo - o).astype(np.float32)
        sdf = t.astype(np.float32)[:, None] - np.einsum("nkc,nc->nk", centre, d32)
        ok &= sdf > -trunc
        flat = np.ravel_multi_index(tuple(ijk[ok].T), self.shape)
        w = np.broadcast_to(wt[:, None], ok.shape)[ok]
        val = np.clip(sdf[ok] / trunc, -1.0, 1.0)
        # sums over the voxels this image touched only (not bincounts the size of the volume: those
        # were ~80 % of a room's fusion time); the same sums in the same order, so the same bytes
        touched, slot = np.unique(flat, return_inverse=True)
        self.sdf_w[touched] += np.bincount(slot, weights=w * val, minlength=len(touched))
        self.w[touched] += np.bincount(slot, weights=w, minlength=len(touched))
        self.n[touched] += np.bincount(slot, minlength=len(touched)).astype(np.int32)


def _sweep(S: dict, vol: _Volume, positions: np.ndarray, p: ScannerParams, rng: np.random.Generator) -> dict:
    dirs0 = _sensor_dirs(p)
    cos_max = math.cos(math.radians(p.grazing_deg))
    trunc = p.trunc_voxels * p.voxel_m
    a, b = p.noise_m
    counts = {"rays": 0, "returns": 0, "grazing": 0, "dropped": 0, "out_of_range": 0}
    for pos in positions:
        for k, tilt in enumerate(p.tilts_deg):
            o = np.asarray(pos, float) + np.array([0.0, 0.0, (k - (len(p.tilts_deg) - 1) / 2) * p.tilt_offset_m])
            d = np.concatenate([dirs0 @ _sensor_rotation(2 * math.pi * j / p.yaw_steps, math.radians(tilt)).T
                                for j in range(p.yaw_steps)])
            idx, t = cast_clean(S, o, d)
            hit = idx >= 0
            cos = np.abs(np.sum(S["normal"][np.maximum(idx, 0)] * d, axis=1))
            in_range = hit & (t >= p.range_m[0]) & (t <= p.range_m[1])
            grazing = in_range & (cos < cos_max)
            drop = rng.random(len(d)) < p.dropout
            keep = in_range & ~grazing & ~drop
            sigma = a + b * np.where(hit, t, 0.0) ** 2
            noisy = t + rng.standard_normal(len(d)) * sigma
            counts["rays"] += len(d)
            counts["returns"] += int(keep.sum())
            counts["grazing"] += int(grazing.sum())
            counts["dropped"] += int((in_range & ~grazing & drop).sum())
            counts["out_of_range"] += int((hit & ~in_range).sum())
            # each image is fused at its registered pose, which is off the true one by a small
            # rotation and shift (what makes fused planes wave and edges double)
            per = len(dirs0)
            for j in range(p.yaw_steps):
                err_rot = _small_rotation(rng.standard_normal(3) * math.radians(p.pose_deg))
                err_o = o + rng.standard_normal(3) * p.pose_m
                sel = j * per + np.flatnonzero(keep[j * per:(j + 1) * per])
                vol.integrate(err_o, d[sel] @ err_rot.T, noisy[sel], ((a + b) / sigma[sel]) ** 2, trunc)
    return counts


def _marching_cubes(vol: _Volume, p: ScannerParams) -> tuple[np.ndarray, np.ndarray]:
    from skimage.measure import marching_cubes  # the only scikit-image use

    seen = vol.n >= p.min_samples
    tsdf = np.where(seen, vol.sdf_w / np.maximum(vol.w, 1e-12), 1.0).reshape(vol.shape).astype(np.float32)
    seen = seen.reshape(vol.shape)
    # a cube is meshed only where all 8 corners were seen; scikit-image reads the mask of the cube
    # from index i to i + 1 at i + 1 (its far corner)
    cube = seen[:-1, :-1, :-1] & seen[1:, :-1, :-1] & seen[:-1, 1:, :-1] & seen[:-1, :-1, 1:] \
        & seen[1:, 1:, :-1] & seen[1:, :-1, 1:] & seen[:-1, 1:, 1:] & seen[1:, 1:, 1:]
    mask = np.zeros_like(seen)
    mask[1:, 1:, 1:] = cube
    if not (tsdf[seen] < 0).any():
        raise SourceError("scanner: the fused volume holds no surface (no sensor saw anything)")
    verts, faces, _, _ = marching_cubes(tsdf, level=0.0, spacing=(vol.voxel,) * 3, mask=mask,
                                        allow_degenerate=False)
    verts = verts + vol.lo + vol.voxel / 2
    return verts.astype(np.float64), faces.astype(np.int64)


def decimate(verts: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a `cell` grid: each cluster's vertices merge at their mean; faces that
    collapse (two corners in one cluster) and duplicates are dropped."""
    if cell <= 0:
        return verts, faces
    key = np.floor(verts / cell).astype(np.int64)
    _, cluster, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.ravel()
    v = np.zeros((len(counts), 3))
    np.add.at(v, cluster, verts)
    v /= counts[:, None]
    f = cluster[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used, f = np.unique(f, return_inverse=True)
    return v[used], f.reshape(-1, 3)


def _orient_outward(S: dict, verts: np.ndarray, faces: np.ndarray, surf: np.ndarray) -> np.ndarray:
    """Faces wound so their normals agree with the clean surface they took (seen side)."""
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    flip = np.sum(n * S["normal"][surf], axis=1) < 0
    if flip.mean() > 0.5:  # marching cubes winds all faces one way: flip the whole mesh
        faces = faces[:, ::-1].copy()
    return faces


# ------------------------------------------------------------------------------------ labels
def _surface_samples(S: dict, kinds: list[str], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `spacing` m on each clean surface (holes left out) and their surface index;
    points of a surface hidden 0.5 cm behind a decal are left out."""
    pts, owner = [], []
    for i in range(len(S["origin"])):
        u, v = S["u"][i], S["v"][i]
        nu, nv = (max(2, int(math.ceil(np.linalg.norm(x) / spacing)) + 1) for x in (u, v))
        a, b = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
        a, b = a.ravel(), b.ravel()
        ok = np.ones(a.size, bool)
        for a0, a1, b0, b1 in S["holes"][i]:
            ok &= ~((a > a0) & (a < a1) & (b > b0) & (b < b1))
        pts.append(S["origin"][i] + a[ok, None] * u + b[ok, None] * v)
        owner.append(np.full(int(ok.sum()), i))
    pts, owner = np.concatenate(pts), np.concatenate(owner)
    keep = np.ones(len(pts), bool)
    for i in (i for i, k in enumerate(kinds) if k == "decal"):
        q = pts - S["origin"][i]
        a = q @ S["u"][i] / (S["u"][i] @ S["u"][i])
        b = q @ S["v"][i] / (S["v"][i] @ S["v"][i])
        h = -(q @ S["normal"][i])
        keep &= ~((owner != i) & (a > 0) & (a < 1) & (b > 0) & (b < 1) & (h >= 0) & (h < 0.005))
    return pts[keep], owner[keep]


def transfer_surfaces(S: dict, kinds: list[str], verts: np.ndarray, faces: np.ndarray, spacing: float):
    """Clean surface index (M,) nearest to each fused face's centroid, and the distance (M,)."""
    from scipy.spatial import cKDTree

    pts, owner = _surface_samples(S, kinds, spacing)
    dist, i = cKDTree(pts).query(verts[faces].mean(axis=1), k=1, workers=-1)
    return owner[i].astype(np.int32), dist


# ------------------------------------------------------------------------------------ building
def _check_room(room: str) -> None:
    if room not in BUILDINGS or room == "large_room":
        raise SourceError(f"scanner: unknown synthetic room {room!r}; known: "
                          f"{', '.join(b for b in BUILDINGS if b != 'large_room')}")


def fuse_scene(room: str, p: ScannerParams) -> tuple[Scene, Truth, dict]:
    """Sweep and fuse synthetic room `room`: its clean Scene with `arrays` replaced by the fused
    mesh (face -> nearest clean surface), its clean Truth (face_label etc. stay the clean mesh's),
    and the stats."""
    _check_room(room)
    t0 = time.monotonic()
    sc, truth = build_scene(room)
    digest = scene_digest(sc)
    if sc.format != "matterport3d":
        raise SourceError(f"scanner: {room} is a Stanford2D3D-format room; fused rooms are written as Matterport3D")
    S = _surface_arrays(sc.mesher.surfaces)
    kinds = [s.kind for s in sc.mesher.surfaces]
    rng = np.random.default_rng([p.seed, zlib.crc32(room.encode())])
    survey = survey_positions(sc, p, rng)
    positions = np.concatenate([truth.scan_xyz, survey])
    V = sc.arrays.V
    margin = (p.trunc_voxels + 2) * p.voxel_m
    vol = _Volume(V.min(0) - margin, V.max(0) + margin, p.voxel_m)
    counts = _sweep(S, vol, positions, p, rng)
    t_sweep = time.monotonic()
    verts, faces = _marching_cubes(vol, p)
    n_mc = len(faces)
    verts, faces = decimate(verts, faces, p.cluster_m)
    t_mesh = time.monotonic()
    surf, dist = transfer_surfaces(S, kinds, verts, faces, p.label_sample_m)
    faces = _orient_outward(S, verts, faces, surf)
    vnorm = np.zeros_like(verts)
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    for c in range(3):
        np.add.at(vnorm, faces[:, c], fn)
    vnorm /= np.maximum(np.linalg.norm(vnorm, axis=1, keepdims=True), 1e-12)
    vsurf = np.zeros(len(verts), np.int32)
    vsurf[faces.ravel()] = np.repeat(surf, 3)
    colors: dict[tuple, int] = {}
    for s in sc.mesher.surfaces:
        colors.setdefault(s.color, len(colors))
    surf_mat = np.array([colors[s.color] for s in sc.mesher.surfaces], dtype=np.int32)
    perm = np.argsort(surf_mat[surf], kind="stable")
    uv = np.full((len(verts), 2), 0.5)  # every texture is one flat colour
    sc.arrays = sc.obj_arrays = MeshArrays(verts, uv, faces, surf, vsurf, surf_mat, colors, perm)
    sc.vertex_normals = vnorm
    stats = {"room": room, "params": dataclasses.asdict(p), "key": p.key(), "scene_digest": digest,
             "positions": len(positions),
             "survey_positions": survey.round(4).tolist(), "voxels": list(vol.shape),
             "voxels_seen": int((vol.n >= p.min_samples).sum()), "faces_marching_cubes": n_mc,
             "faces": len(faces), "vertices": len(verts), "label_distance_max_m": float(dist.max()),
             "label_distance_p99_m": float(np.quantile(dist, 0.99)), **counts,
             "seconds": {"sweep": t_sweep - t0, "mesh": t_mesh - t_sweep, "labels": time.monotonic() - t_mesh}}
    return sc, truth, json.loads(json.dumps(stats))  # as the stamp holds them (lists, not tuples)


def scene_digest(sc: Scene) -> str:
    """Hash of the clean room the sweep sees (its mesh, surface labels and colours, scan positions):
    a cached fused room swept from another version of the room's geometry is stale."""
    h = hashlib.sha256()
    V, _, F, FS = sc.arrays[:4]
    for a in (V, F, FS, sc.scan_xyz):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps([[s.label, s.label_id, list(s.color)] for s in sc.mesher.surfaces]).encode())
    return h.hexdigest()[:16]


def fused_id(room: str) -> str:
    return f"fused_{room}"


def write_fused(room: str, out_dir: os.PathLike | str, p: ScannerParams = ScannerParams()) -> FusedRoom:
    """Fuse `room` and write it as Matterport3D house `fused_<room>` under `out_dir` (a data root)."""
    sc, truth, stats = fuse_scene(room, p)
    sc.name = truth.name = truth.building_id = fused_id(room)
    write_scene(sc, truth, out_dir, "flat")
    (Path(out_dir) / sc.name / STAMP).write_text(json.dumps(stats, indent=1))
    return FusedRoom(room, sc.name, Path(out_dir), truth, stats)


def default_fused_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "v360" / "fused"


def ensure_fused(room: str, root: os.PathLike | str | None = None, p: ScannerParams = ScannerParams()) -> FusedRoom:
    """The fused room from the cache `<root>/<params key>/fused_<room>/`, fused and written first if
    absent (into a temporary folder renamed into place: readers never see a partial room)."""
    _check_room(room)
    base = (Path(root) if root is not None else default_fused_cache()) / p.key()
    final = base / fused_id(room)
    stamp = final / STAMP
    if stamp.is_file():
        stats = json.loads(stamp.read_text())
        sc, truth = build_scene(room)
        digest = scene_digest(sc)
        if stats.get("scene_digest") != digest:
            raise SourceError(f"{final}: fused from another version of room {room!r}'s geometry (scene digest "
                              f"{stats.get('scene_digest')}, now {digest}); remove that folder to fuse the room again")
        truth.name = truth.building_id = fused_id(room)
        return FusedRoom(room, fused_id(room), base, truth, stats)
    if final.exists():
        raise SourceError(f"{final}: exists without {STAMP}; not written by v360's scanner, left alone")
    base.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{fused_id(room)}.tmp-", dir=base))
    try:
        fr = write_fused(room, tmp, p)
        try:
            os.rename(tmp / fr.building_id, final)
        except OSError:
            if not stamp.is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    fr.data_root = base
    return fr


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Write a fused (simulated scan) synthetic room in the Matterport3D formats")
    ap.add_argument("room", choices=[b for b in BUILDINGS if b != "large_room"])
    ap.add_argument("--out", help="data root (default: the fused-room cache)")
    args = ap.parse_args(argv)
    fr = ensure_fused(args.room, args.out)
    print(json.dumps({"data_root": str(fr.data_root), "building_id": fr.building_id,
                      "faces": fr.stats["faces"], "seconds": fr.stats["seconds"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
