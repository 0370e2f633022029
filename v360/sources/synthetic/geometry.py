"""Geometry of the synthetic buildings: the analytic truth records (Box, Surface, Truth) and the
mesher that turns planar rectangles into triangles (vertices per surface, UVs, face -> surface)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GENERATOR_VERSION = "3"
BUILDINGS: tuple[str, ...] = ("box_room", "cluttered_room", "l_room", "two_rooms", "s2d3d_office", "s2d3d_box_room",
                               "large_room", "scan_like", "sloped_x_room", "sloped_y_room", "vaulted_room",
                               "soffit_room", "beam_room", "platform_room", "sunken_room", "stairwell_room",
                               "curtain_rail_room", "pendant_lamp_room", "bedroom", "ceiling_holes_room", "corridor_room",
                               "pentagon_room", "kitchen_room")
DEMO_BUILDINGS: tuple[str, ...] = ("box_room", "cluttered_room", "l_room", "two_rooms", "s2d3d_office")
FORMATS = {n: ("stanford2d3d" if n.startswith("s2d3d_") else "matterport3d") for n in BUILDINGS}
DECAL_OFFSET_M = 0.0015
DEFAULT_CELL_M = 0.5
TEXTURE_SIZE = 4

# Generator label -> Matterport3D raw_category (looked up in category_mapping.tsv by name).
MP3D_RAW = {"wall": "wall", "floor": "floor", "ceiling": "ceiling", "door": "door", "window": "window",
            "picture": "picture", "light": "light", "cabinet": "cabinet", "table": "table", "chair": "chair",
            "sofa": "couch", "bookshelf": "bookshelf", "column": "column", "beam": "beam", "step": "step",
            "bed": "bed", "nightstand": "nightstand", "wardrobe": "wardrobe",
            "kitchen cabinet": "kitchen cabinet", "countertop": "countertop"}


# --------------------------------------------------------------------------------------------
# Truth
# --------------------------------------------------------------------------------------------
@dataclass
class Box:
    """Axis-aligned box. lo, hi: float64 (3,)."""

    lo: np.ndarray
    hi: np.ndarray

    def contains(self, p: np.ndarray, eps: float = 0.0) -> bool:
        p = np.asarray(p)
        return bool(((p >= self.lo - eps) & (p <= self.hi + eps)).all())


@dataclass
class Surface:
    """A planar rectangle of the building.

    The rectangle is {origin + a u + b v : a, b in [0, 1]}; origin, u, v float64 (3,); normal
    float64 (3,) = unit(u x v), the side it is seen from. label: generator class name; label_id:
    the id written to the files (MP3D category index, S2D3D class id; -1 = unlabelled).
    color: sRGB uint8 texel colour of its (flat) texture. kind: "room" (wall/floor/ceiling/opening
    reveal), "inset" (in the plane of a room surface, the room surface has a hole there), "decal"
    (DECAL_OFFSET_M in front of a wall), "object" (furniture/column/beam/lamp box face).
    holes: [(a0, a1, b0, b1)] fractions of u, v not meshed (insets and openings).
    """

    name: str
    label: str | None
    label_id: int
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    color: tuple[int, int, int]
    kind: str
    object_name: str
    region: int = 0
    holes: list[tuple[float, float, float, float]] = field(default_factory=list)
    n_faces: int = 0


@dataclass
class Truth:
    """Analytic truth of a generated building (z-up frame of the written files, metres).

    name / building_id: the building name (= folder name = house id). format: "matterport3d" or
    "stanford2d3d". label_space: "mp3d_category" or "s2d3d_class".
    rooms: list[Box] free-space boxes of the rooms (l_room: the 2 boxes whose union is the L).
    openings: list[Box] door openings through walls (two_rooms).
    obstacles: list[(label, Box)] furniture, columns, beams, lamps.
    surfaces: list[Surface]. markers: {"+x": Surface, "+y": Surface} (box_room).
    scan_names: list[str]; scan_xyz: float64 (V, 3), in the order the adapter returns them.
    category_index: {label: id written} for every label used. texel_colors: {surface name: rgb}.
    face_label: int32 (M,) expected `RenderMesh.face_label` of the colour mesh in file order;
    face_surface: int32 (M,) index into `surfaces` of each colour-mesh face.
    n_vertices, n_faces: colour-mesh sizes. floor_wall_hidden_fraction: fraction of the floor-wall
    boundary length covered by boxes standing on the floor flush against a wall.
    files: {"kind": path} written by generate() (empty from truth()).
    frame: float64 (4, 4) local -> world transform of `rooms`, `openings`, `obstacles` (the boxes
    are axis-aligned in the local frame; identity except for rotated buildings such as scan_like).
    Surfaces, scan_xyz and the files are in the world frame.
    special_views: {role: view index} of views built to test one thing (scan_like: "table" = the
    view whose nadir sees a table top, "tripod_hole" = the view whose nadir is a hole).
    """

    name: str
    building_id: str
    format: str
    label_space: str
    rooms: list[Box]
    openings: list[Box]
    obstacles: list[tuple[str, Box]]
    surfaces: list[Surface]
    markers: dict[str, Surface]
    scan_names: list[str]
    scan_xyz: np.ndarray
    category_index: dict[str, int]
    texel_colors: dict[str, tuple[int, int, int]]
    face_label: np.ndarray
    face_surface: np.ndarray
    n_vertices: int
    n_faces: int
    floor_wall_hidden_fraction: float
    files: dict[str, str] = field(default_factory=dict)
    frame: np.ndarray = field(default_factory=lambda: np.eye(4))
    special_views: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Mesher
# --------------------------------------------------------------------------------------------
@dataclass
class Inset:
    name: str
    label: str | None
    color: tuple[int, int, int]
    s0: float
    s1: float
    t0: float
    t1: float


def _breaks(length: float, cell: float, cuts: list[float]) -> np.ndarray:
    n = max(1, int(math.ceil(length / cell - 1e-9)))
    b = np.unique(np.concatenate([np.linspace(0.0, length, n + 1), np.clip(np.asarray(cuts, float), 0, length)]))
    keep = np.r_[True, np.diff(b) > 1e-9]
    b = b[keep]
    b[-1] = length
    return b


def box_faces(lo, hi) -> dict:
    """{side: (origin, u, v)} of an axis box's six outward faces ('+x', '-x', '+y', '-y', '+z', '-z')."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = hi - lo
    X, Y, Z = np.eye(3)
    return {
        "+x": ((hi[0], lo[1], lo[2]), d[1] * Y, d[2] * Z),
        "-x": ((lo[0], hi[1], lo[2]), -d[1] * Y, d[2] * Z),
        "+y": ((hi[0], hi[1], lo[2]), -d[0] * X, d[2] * Z),
        "-y": ((lo[0], lo[1], lo[2]), d[0] * X, d[2] * Z),
        "+z": ((lo[0], lo[1], hi[2]), d[0] * X, d[1] * Y),
        "-z": ((lo[0], hi[1], lo[2]), d[0] * X, -d[1] * Y),
    }


class Mesher:
    """Accumulates surfaces and their triangles. Vertices are per surface (not shared across surfaces)."""

    def __init__(self, cell: float, label_id):
        self.cell = cell
        self.label_id = label_id
        self.surfaces: list[Surface] = []
        self.v: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.fs: list[np.ndarray] = []
        self.vs: list[np.ndarray] = []
        self.nv = 0
        self.objects: dict[str, dict] = {}

    def _obj(self, name: str, label: str | None, region: int) -> None:
        if name not in self.objects:
            self.objects[name] = {"label": label, "region": region, "surfaces": []}

    def panel(self, name: str, label: str | None, color, origin, u, v, *, kind: str = "room", obj: str | None = None,
              region: int = 0, offset: float = 0.0, insets: tuple[Inset, ...] = (),
              holes: tuple[tuple[float, float, float, float], ...] = ()) -> None:
        """Mesh the rectangle origin + [0,1] u + [0,1] v (normal u x v), with in-plane insets and holes
        given in metres along u (s) and v (t)."""
        origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
        U, V = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        uh, vh = u / U, v / V
        n = np.cross(uh, vh)
        n /= np.linalg.norm(n)
        origin = origin + offset * n
        rects = list(insets) + [Inset("", None, (0, 0, 0), *h) for h in holes]
        bu = _breaks(U, self.cell, [x for r in rects for x in (r.s0, r.s1)])
        bv = _breaks(V, self.cell, [x for r in rects for x in (r.t0, r.t1)])
        cu, cv = (bu[:-1] + bu[1:]) / 2, (bv[:-1] + bv[1:]) / 2
        owner = np.zeros((len(cu), len(cv)), dtype=np.int64)
        for k, r in enumerate(rects):
            m = ((cu > r.s0) & (cu < r.s1))[:, None] & ((cv > r.t0) & (cv < r.t1))[None, :]
            owner[m] = k + 1 if k < len(insets) else -1
        obj = obj or name
        self._obj(obj, label, region)
        specs = [(name, label, color, kind, 0.0, U, 0.0, V)]
        specs += [(r.name, r.label, r.color, "inset", r.s0, r.s1, r.t0, r.t1) for r in insets]
        nbv = len(bv)
        for k, (sname, slabel, scolor, skind, s0, s1, t0, t1) in enumerate(specs):
            cells = np.argwhere(owner == k)
            if len(cells) == 0:
                continue
            i, j = cells[:, 0], cells[:, 1]
            quads = np.stack([i * nbv + j, (i + 1) * nbv + j, (i + 1) * nbv + j + 1, i * nbv + j + 1], axis=1)
            uniq, inv = np.unique(quads, return_inverse=True)
            gi, gj = uniq // nbv, uniq % nbv
            pos = origin + bu[gi][:, None] * uh + bv[gj][:, None] * vh
            uvs = np.stack([(bu[gi] - s0) / (s1 - s0), (bv[gj] - t0) / (t1 - t0)], axis=1)
            q = inv.reshape(-1, 4)
            tris = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1).reshape(-1, 3)  # cell k -> faces 2k, 2k+1
            sid = len(self.surfaces)
            sobj = obj if k == 0 else f"{obj}/{sname}"
            self._obj(sobj, slabel, region)
            self.objects[sobj]["surfaces"].append(sid)
            frac_holes = [((r.s0 / U), (r.s1 / U), (r.t0 / V), (r.t1 / V)) for r in rects] if k == 0 else []
            self.surfaces.append(Surface(
                name=sname, label=slabel, label_id=self.label_id(slabel), origin=origin + s0 * uh + t0 * vh,
                u=(s1 - s0) * uh, v=(t1 - t0) * vh, normal=n, color=tuple(int(c) for c in scolor), kind=skind,
                object_name=sobj, region=region, holes=frac_holes, n_faces=len(tris)))
            self.v.append(pos)
            self.uv.append(uvs)
            self.f.append(tris + self.nv)
            self.fs.append(np.full(len(tris), sid, dtype=np.int32))
            self.vs.append(np.full(len(pos), sid, dtype=np.int32))
            self.nv += len(pos)

    def box(self, name: str, label: str | None, color, lo, hi, *, skip: tuple[str, ...] = ("-z",),
            region: int = 0) -> Box:
        """An outward-facing box; `skip` lists faces not meshed ('+x', '-x', '+y', '-y', '+z', '-z')."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        for side, (o, u, v) in box_faces(lo, hi).items():
            if side not in skip:
                self.panel(f"{name}{side}", label, color, o, u, v, kind="object", obj=name, region=region)
        return Box(lo, hi)

    def wall(self, name: str, p, q, z0: float, z1: float, color, *, label: str = "wall", region: int = 0,
             insets: tuple[tuple, ...] = (), holes: tuple[tuple[float, float, float, float], ...] = ()) -> None:
        """Wall on the outline edge p -> q (2D, counter-clockwise outline: interior on the left), facing the
        interior. insets: (name, label, color, a0, a1, zlo, zhi) and holes (a0, a1, zlo, zhi) in world
        coordinates (a along the wall's axis)."""
        p, q = np.asarray(p, float), np.asarray(q, float)
        axis = 0 if abs(q[0] - p[0]) > abs(q[1] - p[1]) else 1
        origin = (q[0], q[1], z0)
        u = (p[0] - q[0], p[1] - q[1], 0.0)
        v = (0.0, 0.0, z1 - z0)

        def s_range(a0, a1):
            s = sorted((abs(a0 - q[axis]), abs(a1 - q[axis])))
            return s[0], s[1]

        ins = tuple(Inset(n, lab, col, *s_range(a0, a1), zl - z0, zh - z0) for n, lab, col, a0, a1, zl, zh in insets)
        hol = tuple((*s_range(a0, a1), zl - z0, zh - z0) for a0, a1, zl, zh in holes)
        self.panel(name, label, color, origin, u, v, kind="room", region=region, insets=ins, holes=hol)

    def decal(self, name: str, label: str, color, p, q, a0: float, a1: float, zlo: float, zhi: float, *,
              region: int = 0) -> None:
        """A rectangle DECAL_OFFSET_M in front of the wall on outline edge p -> q, a in [a0, a1], z in [zlo, zhi]."""
        p, q = np.asarray(p, float), np.asarray(q, float)
        axis = 0 if abs(q[0] - p[0]) > abs(q[1] - p[1]) else 1
        uh = np.r_[(p - q) / np.linalg.norm(p - q), 0.0]
        s0, s1 = sorted((abs(a0 - q[axis]), abs(a1 - q[axis])))
        origin = np.r_[q, zlo] + s0 * uh
        self.panel(name, label, color, origin, (s1 - s0) * uh, (0, 0, zhi - zlo), kind="decal", region=region,
                   offset=DECAL_OFFSET_M)

    def floor(self, name: str, lo2, hi2, z: float, color, *, region: int = 0, label: str = "floor") -> None:
        self.panel(name, label, color, (lo2[0], lo2[1], z), (hi2[0] - lo2[0], 0, 0), (0, hi2[1] - lo2[1], 0),
                   region=region)

    def ceiling(self, name: str, lo2, hi2, z: float, color, *, region: int = 0, label: str = "ceiling") -> None:
        self.panel(name, label, color, (lo2[0], hi2[1], z), (hi2[0] - lo2[0], 0, 0), (0, lo2[1] - hi2[1], 0),
                   region=region)

    def arrays(self):
        """(vertices float64 (N,3), uv float64 (N,2), faces int64 (M,3), face_surface int32 (M,),
        vertex_surface int32 (N,))."""
        return (np.concatenate(self.v), np.concatenate(self.uv), np.concatenate(self.f).astype(np.int64),
                np.concatenate(self.fs), np.concatenate(self.vs))


def outline_edges(lo2, hi2):
    """Counter-clockwise outline of a rectangle: edges named by the wall they make."""
    (x0, y0), (x1, y1) = lo2, hi2
    return {"-y": ((x0, y0), (x1, y0)), "+x": ((x1, y0), (x1, y1)), "+y": ((x1, y1), (x0, y1)),
            "-x": ((x0, y1), (x0, y0))}

