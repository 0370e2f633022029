"""Analytic equirectangular renderer of Manhattan rooms, for tests (numpy only, no Blender).

A scene is a room made of axis-aligned air boxes (their union is the interior: one box is a
cuboid room, two overlapping boxes an L-shaped room), optional solid axis-aligned boxes inside
(furniture, columns), and optional label patches on surfaces (thin boxes: pictures, windows,
ceiling lamps) or holes (patch label None: rays through them hit nothing). Rays are cast exactly
through pixel centres (conventions.pixel_directions) for depth, normal and the hard label, and
through s x s sub-rays per pixel for Cryptomatte-like matte ranks (labels sorted by coverage).

All room boxes must share one floor height and one ceiling height (Manhattan, flat ceiling).
Analytic layout boundaries come from a 2D cast in the floor plan (walls and structural solids):
theta_top = atan2(r, h_ceiling), theta_bottom = pi - atan2(r, h_floor) at each column's
pixel-centre longitude, r = horizontal distance to the first wall.

Source labels are Matterport3D category indices by default (MP3D below); any int labels work.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from v360.conventions import lon_lat_to_direction, pixel_directions, pixel_lon_lat, rig_offsets

# Matterport3D category_mapping `index` values used by the test scenes.
MP3D = {"wall": 1, "door": 2, "ceiling": 3, "floor": 4, "picture": 5, "window": 6, "chair": 7,
        "light": 12, "cabinet": 13, "table": 15, "couch": 24, "column": 30}
# Stanford2D3D class ids.
S2D3D = {"ceiling": 1, "floor": 2, "wall": 3, "beam": 4, "column": 5, "window": 6, "door": 7,
         "table": 8, "chair": 9, "sofa": 10, "bookcase": 11, "board": 12, "clutter": 13}

MISS = -1000  # internal label of a ray that hits nothing
EPS = 1e-9


@dataclass(frozen=True)
class Box:
    """Axis-aligned box [lo, hi] (metres). label: source label of all its faces (solids, patches);
    None for a patch = hole. structural: a solid that belongs to the layout (a column)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    label: int | None = 0
    structural: bool = False


@dataclass(frozen=True)
class Scene:
    rooms: tuple[Box, ...]
    wall_label: int = MP3D["wall"]
    floor_label: int = MP3D["floor"]
    ceiling_label: int = MP3D["ceiling"]
    solids: tuple[Box, ...] = ()
    patches: tuple[Box, ...] = ()

    @property
    def floor_z(self) -> float:
        return float(self.rooms[0].lo[2])

    @property
    def ceiling_z(self) -> float:
        return float(self.rooms[0].hi[2])

    def structure_only(self) -> "Scene":
        """The same room without furniture and patches (structural solids kept)."""
        return replace(self, solids=tuple(s for s in self.solids if s.structural), patches=())


def _safe(d):
    """Directions with zero components nudged to +-1e-12 (slab divisions stay finite)."""
    return np.where(np.abs(d) < 1e-12, np.where(d < 0, -1e-12, 1e-12), d)


def _exit_t(lo, hi, o, d):
    """Exit distance from a box along rays d (N, k) whose origin side is inside. -> t (N,), axis (N,)."""
    t = (np.where(d > 0, hi, lo) - o) / _safe(d)
    return t.min(axis=1), t.argmin(axis=1)


def _entry_t(lo, hi, o, d):
    """Slab entry of a box seen from outside (origin outside). -> t_near (N,) (inf = no hit), axis (N,)."""
    inv = 1.0 / _safe(d)
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    tmin = np.minimum(t1, t2)
    near = tmin.max(axis=1)
    far = np.maximum(t1, t2).min(axis=1)
    hit = (near <= far) & (near > 1e-9)
    return np.where(hit, near, np.inf), tmin.argmax(axis=1)


def _inside(lo, hi, p, tol=1e-7):
    return np.all((p >= np.asarray(lo) - tol) & (p <= np.asarray(hi) + tol), axis=-1)


def cast(boxes: tuple[Box, ...], solids: tuple[Box, ...], o: np.ndarray, d: np.ndarray):
    """Cast rays from o (k,) along d (N, k) (k = 3, or 2 for the floor plan).

    Returns t (N,) distance to the first surface, axis (N,) of its face normal, and source
    (N,) = -1 for a room face or the index of the solid hit.
    """
    k = d.shape[1]
    t = np.zeros(d.shape[0])
    axis = np.zeros(d.shape[0], np.int64)
    for _ in range(len(boxes) + 1):  # march through the union of air boxes
        for b in boxes:
            lo, hi = np.asarray(b.lo[:k]), np.asarray(b.hi[:k])
            p = o + (t + 1e-7)[:, None] * d
            inside = _inside(lo, hi, p)
            te, ax = _exit_t(lo, hi, o, d)
            upd = inside & (te > t)
            t = np.where(upd, te, t)
            axis = np.where(upd, ax, axis)
    src = np.full(d.shape[0], -1, np.int64)
    for i, s in enumerate(solids):
        tn, ax = _entry_t(np.asarray(s.lo[:k]), np.asarray(s.hi[:k]), o, d)
        closer = tn < t
        t = np.where(closer, tn, t)
        axis = np.where(closer, ax, axis)
        src = np.where(closer, i, src)
    return t, axis, src


def _shade(scene: Scene, o: np.ndarray, d: np.ndarray):
    """-> depth (N,), normal (N, 3) towards the camera, label (N,) (MISS = no surface)."""
    t, axis, src = cast(scene.rooms, scene.solids, o, d)
    n = d.shape[0]
    normal = np.zeros((n, 3))
    sign = -np.sign(d[np.arange(n), axis])
    normal[np.arange(n), axis] = sign
    label = np.full(n, scene.wall_label, np.int64)
    room = src < 0
    label[room & (axis == 2) & (d[:, 2] > 0)] = scene.ceiling_label
    label[room & (axis == 2) & (d[:, 2] < 0)] = scene.floor_label
    for i, s in enumerate(scene.solids):
        label[src == i] = s.label
    p = o + t[:, None] * d
    hole = np.zeros(n, bool)
    for pt in scene.patches:
        on = _inside(pt.lo, pt.hi, p, tol=1e-6)
        if pt.label is None:
            hole |= on
        else:
            label[on] = pt.label
    depth = t.copy()
    depth[hole] = 0.0
    normal[hole] = 0.0
    label[hole] = MISS
    return depth, normal, label


def _ranks(labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """labels (N, S) per sub-ray -> matte_label int32 (N, k), coverage float32 (N, k), rank 0 largest."""
    n, s = labels.shape
    eq = labels[:, :, None] == labels[:, None, :]
    count = eq.sum(axis=2)
    first = ~np.any(np.tril(np.ones((s, s), bool), -1)[None] & eq, axis=2)
    score = np.where(first & (labels != MISS), count, 0)
    order = np.argsort(-score, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(score, order, axis=1)
    lab = np.take_along_axis(labels, order, axis=1)
    out_l = np.where(top > 0, lab, -1).astype(np.int32)
    out_c = (top / s).astype(np.float32)
    if k > s:
        out_l = np.pad(out_l, ((0, 0), (0, k - s)), constant_values=-1)
        out_c = np.pad(out_c, ((0, 0), (0, k - s)))
    return out_l, out_c


def render(scene: Scene, cam: np.ndarray, height: int = 256, ss: int = 4, ranks: int = 6,
           chunk: int = 16384) -> dict[str, np.ndarray]:
    """Render one equirectangular view (camera at `cam`, world frame, not rotated).

    Returns depth float32 (H, W) (0 = miss), normal float32 (H, W, 3) (0 = miss), label int32
    (H, W) (pixel-centre source label, -1 for misses), matte_label int32 (H, W, K) and
    matte_coverage float32 (H, W, K) from ss x ss sub-rays per pixel.
    """
    h, w = height, 2 * height
    o = np.asarray(cam, np.float64)
    dirs = pixel_directions(h, w).reshape(-1, 3)
    depth, normal, label = _shade(scene, o, dirs)
    out = {
        "depth": depth.reshape(h, w).astype(np.float32),
        "normal": normal.reshape(h, w, 3).astype(np.float32),
        "label": np.where(label == MISS, -1, label).reshape(h, w).astype(np.int32),
    }
    # Sub-rays only where a label edge is near (2 px); elsewhere the pixel is one label, fully covered.
    lab_c = label.reshape(h, w)
    edge = np.zeros((h, w), bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            nb = np.roll(lab_c, du, axis=1)
            nb = np.roll(nb, dv, axis=0)
            edge |= nb != lab_c
    grow = edge.copy()
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            grow |= np.roll(np.roll(edge, du, axis=1), dv, axis=0)
    ml = np.full((h, w, ranks), -1, np.int32)
    mc = np.zeros((h, w, ranks), np.float32)
    whole = lab_c != MISS
    ml[..., 0] = np.where(whole, lab_c, -1)
    mc[..., 0] = whole.astype(np.float32)
    vv, uu = np.nonzero(grow)
    offs = (np.arange(ss) + 0.5) / ss
    for i0 in range(0, vv.size, chunk):
        v, u = vv[i0:i0 + chunk], uu[i0:i0 + chunk]
        x = u[:, None, None] + offs[None, None, :]  # (n, ss_y, ss_x)
        y = v[:, None, None] + offs[None, :, None]
        d = lon_lat_to_direction(2.0 * np.pi * (x / w - 0.5), np.pi * (0.5 - y / h)).reshape(-1, 3)
        _, _, lab = _shade(scene, o, d)
        l, c = _ranks(lab.reshape(v.size, ss * ss), ranks)
        ml[v, u], mc[v, u] = l, c
    out["matte_label"] = ml
    out["matte_coverage"] = mc
    return out


def plan_distance(scene: Scene, cam: np.ndarray, width: int = 512) -> np.ndarray:
    """Horizontal distance float64 (W,) from the camera to the first wall (room walls and
    structural solids) along each column's pixel-centre longitude."""
    lon, _ = pixel_lon_lat(width // 2, width)
    d2 = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    solids = tuple(s for s in scene.solids if s.structural)
    t, _, _ = cast(scene.rooms, solids, np.asarray(cam, np.float64)[:2], d2)
    return t


def analytic_boundaries(scene: Scene, cam: np.ndarray, width: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """True ceiling-wall and floor-wall boundaries, theta (radians from the zenith) float64 (W,)."""
    r = plan_distance(scene, cam, width)
    hc = scene.ceiling_z - cam[2]
    hf = cam[2] - scene.floor_z
    return np.arctan2(r, hc), np.pi - np.arctan2(r, hf)


def rig_cameras(scan_xyz, baseline: float = 0.26) -> np.ndarray:
    """Camera centres float64 (4, 3) in CAMERAS order (center, down, up, right)."""
    return np.asarray(scan_xyz, np.float64) + rig_offsets(baseline)


# ----------------------------------------------------------------------------- test scenes
def box_room() -> tuple[Scene, np.ndarray]:
    """A 5.0 x 4.0 x 2.8 m room; scan position off-centre at 1.55 m height."""
    scene = Scene(rooms=(Box((0.0, 0.0, 0.0), (5.0, 4.0, 2.8)),))
    return scene, np.array([1.9, 2.35, 1.55])


def furniture_room() -> tuple[Scene, np.ndarray]:
    """box_room with furniture along the walls (hiding most of the floor-wall boundary),
    pictures and a window on the walls, and lamps on the ceiling."""
    scene, cam = box_room()
    L = MP3D
    solids = (
        Box((0.05, 0.05, 0.0), (4.95, 0.65, 0.9), L["cabinet"]),     # long sideboard along y = 0
        Box((4.35, 0.7, 0.0), (4.95, 3.95, 0.75), L["couch"]),      # couch along x = 5
        Box((0.05, 3.35, 0.0), (3.0, 3.95, 1.1), L["cabinet"]),      # cabinet along y = 4
        Box((0.05, 0.7, 0.0), (0.6, 2.2, 0.45), L["table"]),         # low table along x = 0
        Box((2.6, 1.0, 0.0), (3.6, 1.8, 0.72), L["table"]),          # free-standing table
    )
    patches = (
        Box((1.0, 3.999, 1.5), (2.2, 4.001, 2.2), L["picture"]),     # picture above the cabinet
        Box((-0.001, 2.4, 1.2), (0.001, 3.2, 2.3), L["window"]),     # window on x = 0
        Box((4.999, 1.2, 1.4), (5.001, 2.2, 2.1), L["picture"]),     # picture on x = 5
        Box((1.6, 1.9, 2.799), (2.3, 2.6, 2.801), L["light"]),       # lamp near the zenith
        Box((3.6, 2.8, 2.799), (4.2, 3.4, 2.801), L["light"]),       # second ceiling lamp
    )
    return replace(scene, solids=solids, patches=patches), cam


def l_room() -> tuple[Scene, np.ndarray]:
    """An L-shaped room (two overlapping boxes) with a free-standing structural column."""
    scene = Scene(
        rooms=(Box((0.0, 0.0, 0.0), (6.0, 3.0, 2.6)), Box((0.0, 0.0, 0.0), (3.0, 6.5, 2.6))),
        solids=(Box((3.8, 1.1, 0.0), (4.2, 1.5, 2.6), MP3D["column"], structural=True),),
    )
    return scene, np.array([1.8, 2.2, 1.45])


# ----------------------------------------------------------------------------- stage harness
def render_rig(scene: Scene, scan_xyz, baseline: float = 0.26, height: int = 256, ss: int = 4,
               ranks: int = 6) -> dict[str, np.ndarray]:
    """Render the 4 rig cameras of one scan position as the render stage would store them:
    depth (1, 4, H, W), normal (1, 4, H, W, 3), matte_label / matte_coverage (1, 4, H, W, K),
    plus `label` (1, 4, H, W) (pixel-centre source labels, for checks)."""
    views = [render(scene, cam, height, ss, ranks) for cam in rig_cameras(scan_xyz, baseline)]
    return {k: np.stack([v[k] for v in views])[None] for k in views[0]}


class StoreContext:
    """In-memory TaskContext for stage wrappers: one shard holding every view of `arrays`.

    arrays: dict name -> array with leading (views, 4) axes, shared between stages (outputs are
    written into it, after checking dtype and shape against the stage's ArraySpecs).
    """

    def __init__(self, stage, arrays: dict, params=None, label_space: str = "mp3d_category"):
        self.stage = stage
        self.arrays = arrays
        self.params = params if params is not None else stage.params()
        self.all_params = {stage.name: self.params}
        first = arrays["depth"]
        self.views = range(first.shape[0])
        k = arrays["matte_label"].shape[-1] if "matte_label" in arrays else 6
        self.dims = {"H": first.shape[2], "W": first.shape[3], "K": k}
        self.source, self.building_id = "analytic", "test"
        self.label_space = label_space
        self.rig = rig_offsets(0.26)  # render_rig's default baseline
        self.warnings: list[tuple[str, int | None, int | None]] = []

    def read(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def write(self, name: str, data: np.ndarray) -> None:
        spec = {s.name: s for s in self.stage.outputs}[name]
        expect = spec.shape(len(self.views), self.dims)
        assert data.shape == expect, f"{name}: shape {data.shape} != {expect}"
        assert data.dtype == np.dtype(spec.dtype), f"{name}: dtype {data.dtype} != {spec.dtype}"
        self.arrays[name] = data

    def warn(self, message: str, view: int | None = None, camera: int | None = None) -> None:
        self.warnings.append((message, view, camera))

    def building_attrs(self) -> dict:
        return {"label_space": self.label_space}

    def load_building(self):
        raise NotImplementedError


def run_layout_stages(arrays: dict, label_space: str = "mp3d_category", params: dict | None = None,
                      rig: np.ndarray | None = None) -> list:
    """Run matte_labels ... validity on render-like `arrays` (in place). Returns the warnings.
    rig: camera offsets (4, 3) the cameras were rendered at (default: render_rig's)."""
    from v360.stages import bottom_boundary, crf, edge_scan, label_remap, matte_labels, validity

    params = params or {}
    warnings = []
    for mod in (matte_labels, label_remap, crf, edge_scan, bottom_boundary, validity):
        ctx = StoreContext(mod.STAGE, arrays, params.get(mod.STAGE.name), label_space)
        if rig is not None:
            ctx.rig = np.asarray(rig, np.float64)
        mod.STAGE.run(ctx)
        warnings += [(mod.STAGE.name, *w) for w in ctx.warnings]
    return warnings
