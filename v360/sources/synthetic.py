"""Procedural buildings written in the real Matterport3D / Stanford2D3D file formats.

The generator meshes simple Manhattan rooms (walls, floor, ceiling as subdivided, triangulated
quads with UVs and flat-colour PNG textures), furniture boxes and wall decals, then WRITES them:

Matterport3D format (`<out_dir>/<name>/...`, flattened layout, or `<out_dir>/<name>/<name>/...`):
    house_segmentations/<name>.house    H, L, R, P (portals), S, V, P (panoramas), I, C, O, E lines
    house_segmentations/<name>.ply      binary PLY, category_id = category_mapping.tsv `index`
    matterport_mesh/<hash>/<hash>.obj   + .mtl + <hash>_NNN.png; same triangulation as the PLY but
                                        faces grouped by material and vertices in reverse order
Stanford2D3D format (`<out_dir>/<name>/...`):
    3d/rgb.obj + rgb.mtl + rgb_textures/  y-up, `f v/vt/vn` faces grouped by colour material
    3d/semantic.obj + semantic.mtl        y-up, quads with negative indices, one material per
                                          instance `class_instance_roomType_roomNum_areaNum`
    pano/pose/camera_<uuid>_<room>_frame_equirectangular_domain_pose.json   camera_location (z-up)

Buildings: box_room, cluttered_room, l_room, two_rooms (Matterport3D format), s2d3d_office and
s2d3d_box_room (the box_room geometry, markers and scans in the Stanford2D3D format, for the
golden tests through that adapter), large_room (~1M faces, `generate_large`).

`generate(name, out_dir) -> Truth` writes a building and returns its analytic truth; `truth(name)`
returns the truth without writing. The adapters in this package read the files back, so tests
and the demo use the same code path as real data. Nothing here imports Blender.

Conventions of the geometry: metres, z up; every face's normal (right-hand rule on its vertex
order) points to the side it is seen from: room surfaces inward, box faces outward. Decals sit
DECAL_OFFSET_M in front of their wall. In `box_room` the two markers are *insets*: separate faces
in the wall plane (the wall is meshed around them), labelled wall, so depth stays the analytic
ray-box distance everywhere.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .building import UNLABELLED
from .obj import write_mtl, write_obj, z_up_to_y_up
from .ply import write_house_ply
from .tables import mp3d_categories, mp3d_category_index_by_raw, s2d3d_classes

GENERATOR_VERSION = "2"
BUILDINGS: tuple[str, ...] = ("box_room", "cluttered_room", "l_room", "two_rooms", "s2d3d_office", "s2d3d_box_room",
                               "large_room")
DEMO_BUILDINGS: tuple[str, ...] = ("box_room", "cluttered_room", "l_room", "two_rooms", "s2d3d_office")
FORMATS = {n: ("stanford2d3d" if n.startswith("s2d3d_") else "matterport3d") for n in BUILDINGS}
DECAL_OFFSET_M = 0.0015
DEFAULT_CELL_M = 0.5
TEXTURE_SIZE = 4

# Generator label -> Matterport3D raw_category (looked up in category_mapping.tsv by name).
MP3D_RAW = {"wall": "wall", "floor": "floor", "ceiling": "ceiling", "door": "door", "window": "window",
            "picture": "picture", "light": "light", "cabinet": "cabinet", "table": "table", "chair": "chair",
            "sofa": "couch", "bookshelf": "bookshelf", "column": "column", "beam": "beam"}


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


# --------------------------------------------------------------------------------------------
# Mesher
# --------------------------------------------------------------------------------------------
@dataclass
class _Inset:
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


class _Mesher:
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
              region: int = 0, offset: float = 0.0, insets: tuple[_Inset, ...] = (),
              holes: tuple[tuple[float, float, float, float], ...] = ()) -> None:
        """Mesh the rectangle origin + [0,1] u + [0,1] v (normal u x v), with in-plane insets and holes
        given in metres along u (s) and v (t)."""
        origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
        U, V = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        uh, vh = u / U, v / V
        n = np.cross(uh, vh)
        n /= np.linalg.norm(n)
        origin = origin + offset * n
        rects = list(insets) + [_Inset("", None, (0, 0, 0), *h) for h in holes]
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
        d = hi - lo
        X, Y, Z = np.eye(3)
        faces = {
            "+x": ((hi[0], lo[1], lo[2]), d[1] * Y, d[2] * Z),
            "-x": ((lo[0], hi[1], lo[2]), -d[1] * Y, d[2] * Z),
            "+y": ((hi[0], hi[1], lo[2]), -d[0] * X, d[2] * Z),
            "-y": ((lo[0], lo[1], lo[2]), d[0] * X, d[2] * Z),
            "+z": ((lo[0], lo[1], hi[2]), d[0] * X, d[1] * Y),
            "-z": ((lo[0], hi[1], lo[2]), d[0] * X, -d[1] * Y),
        }
        for side, (o, u, v) in faces.items():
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

        ins = tuple(_Inset(n, lab, col, *s_range(a0, a1), zl - z0, zh - z0) for n, lab, col, a0, a1, zl, zh in insets)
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


def _outline_edges(lo2, hi2):
    """Counter-clockwise outline of a rectangle: edges named by the wall they make."""
    (x0, y0), (x1, y1) = lo2, hi2
    return {"-y": ((x0, y0), (x1, y0)), "+x": ((x1, y0), (x1, y1)), "+y": ((x1, y1), (x0, y1)),
            "-x": ((x0, y1), (x0, y0))}


# --------------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------------
@dataclass
class _Scene:
    name: str
    format: str
    mesher: _Mesher
    rooms: list[Box]
    regions: list[dict]  # {"label", "lo", "hi", "outline" [(x, y)...]}
    scan_xyz: np.ndarray
    scan_region: list[int]
    openings: list[Box] = field(default_factory=list)
    portals: list[tuple[int, int, Box]] = field(default_factory=list)
    obstacles: list[tuple[str, Box]] = field(default_factory=list)
    markers: dict[str, int] = field(default_factory=dict)
    walls: list[tuple[tuple, tuple, float]] = field(default_factory=list)  # outline edges (p, q, floor z)


def _mp3d_label_id(label: str | None) -> int:
    if label is None:
        return UNLABELLED
    return mp3d_category_index_by_raw()[MP3D_RAW[label]]


def _s2d3d_label_id(label: str | None) -> int:
    if label is None or label == "<UNK>":
        return UNLABELLED
    return s2d3d_classes()[label]


WALL = (205, 195, 180)
FLOOR = (150, 110, 70)
CEIL = (235, 235, 228)


def _box_room(cell: float, fmt: str = "matterport3d") -> _Scene:
    m = _Mesher(cell, _mp3d_label_id if fmt == "matterport3d" else _s2d3d_label_id)
    lo, hi = np.array([-1.3, -0.8, 0.2]), np.array([3.7, 3.2, 2.9])
    e = _outline_edges(lo[:2], hi[:2])
    colors = {"-y": (190, 210, 170), "+x": (210, 190, 170), "+y": (200, 175, 205), "-x": (170, 190, 210)}
    insets = {"+x": (("marker_+x", "wall", (230, 40, 40), 0.1, 2.3, 0.9, 2.2),),
              "+y": (("marker_+y", "wall", (40, 70, 230), 0.3, 2.9, 0.9, 2.2),)}
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, lo[2], hi[2], colors[side], insets=insets.get(side, ()))
    m.floor("floor", lo[:2], hi[:2], lo[2], FLOOR)
    m.ceiling("ceiling", lo[:2], hi[:2], hi[2], CEIL)
    sc = _Scene("box_room", fmt, m, [Box(lo, hi)],
                [{"label": "l" if fmt == "matterport3d" else "office", "lo": lo, "hi": hi,
                  "outline": [e[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                np.array([[0.9, 0.6, 1.6], [2.4, 1.9, 1.35]]), [0, 0])
    sc.markers = {k: next(i for i, s in enumerate(m.surfaces) if s.name == f"marker_{k}") for k in ("+x", "+y")}
    sc.walls = [(p, q, lo[2]) for p, q in e.values()]
    return sc


def _cluttered_room(cell: float) -> _Scene:
    m = _Mesher(cell, _mp3d_label_id)
    lo, hi = np.array([0.5, -1.0, 0.0]), np.array([6.5, 4.0, 2.8])
    e = _outline_edges(lo[:2], hi[:2])
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, lo[2], hi[2], WALL)
    m.floor("floor", lo[:2], hi[:2], lo[2], FLOOR)
    m.ceiling("ceiling", lo[:2], hi[:2], hi[2], CEIL)
    obst = [
        ("cabinet", m.box("cabinet_0", "cabinet", (120, 80, 50), (0.9, -1.0, 0.0), (5.4, -0.4, 0.9),
                          skip=("-z", "-y"))),
        ("sofa", m.box("sofa_0", "sofa", (60, 100, 60), (1.0, 3.1, 0.0), (3.4, 4.0, 0.8), skip=("-z", "+y"))),
        ("bookshelf", m.box("bookshelf_0", "bookshelf", (100, 60, 40), (4.2, 3.6, 0.0), (5.8, 4.0, 2.0),
                            skip=("-z", "+y"))),
        ("table", m.box("table_0", "table", (170, 120, 60), (0.5, 0.2, 0.0), (1.3, 2.2, 0.75), skip=("-z", "-x"))),
        ("cabinet", m.box("cabinet_1", "cabinet", (110, 90, 70), (5.9, 0.0, 0.0), (6.5, 2.2, 1.0), skip=("-z", "+x"))),
        ("chair", m.box("chair_0", "chair", (140, 40, 40), (2.5, 1.5, 0.0), (3.0, 2.0, 0.5))),
        # a flush ceiling light: only its down-facing panel, 1.5 mm below the ceiling (a ceiling object
        # the CRF must fill with ceiling, as pictures and windows are filled with wall)
        ("light", m.box("lamp_0", "light", (250, 250, 200), (3.3, 1.3, 2.7985), (3.7, 1.7, 2.8),
                        skip=("+z", "+x", "-x", "+y", "-y"))),
        ("unlabelled", m.box("misc_0", None, (90, 90, 160), (1.2, -0.9, 0.9), (1.5, -0.6, 1.1))),
    ]
    m.decal("door_0", "door", (150, 100, 60), *e["+x"], 2.6, 3.5, 0.0, 2.1)
    m.decal("window_0", "window", (150, 200, 240), *e["-x"], 2.6, 3.8, 1.0, 2.2)
    m.decal("picture_0", "picture", (200, 60, 160), *e["-y"], 2.0, 3.5, 1.4, 2.1)
    sc = _Scene("cluttered_room", "matterport3d", m, [Box(lo, hi)],
                [{"label": "l", "lo": lo, "hi": hi, "outline": [e[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                np.array([[2.0, 1.0, 1.5], [4.5, 2.0, 1.55]]), [0, 0])
    sc.obstacles = obst
    sc.walls = [(p, q, lo[2]) for p, q in e.values()]
    return sc


def _l_room(cell: float) -> _Scene:
    m = _Mesher(cell, _mp3d_label_id)
    off = np.array([-2.0, 1.0])
    z0, z1 = 0.0, 2.6
    pts = [np.array(p, float) + off for p in ((0, 0), (6, 0), (6, 3), (3, 3), (3, 6), (0, 6))]
    colors = [(200, 190, 175), (185, 200, 175), (175, 190, 205), (205, 180, 195), (195, 205, 185), (180, 180, 200)]
    walls = []
    for k in range(6):
        p, q = pts[k], pts[(k + 1) % 6]
        m.wall(f"wall_{k}", p, q, z0, z1, colors[k])
        walls.append((tuple(p), tuple(q), z0))
    rects = [(off + (0, 0), off + (6, 3)), (off + (0, 3), off + (3, 6))]
    for k, (a, b) in enumerate(rects):
        m.floor(f"floor_{k}", a, b, z0, FLOOR)
        m.ceiling(f"ceiling_{k}", a, b, z1, CEIL)
    col = m.box("column_0", "column", (160, 160, 150), (*(off + (1.2, 1.2)), z0), (*(off + (1.6, 1.6)), z1),
                skip=("-z", "+z"))
    beam = m.box("beam_0", "beam", (150, 140, 120), (*(off + (4.3, 0.0)), 2.3), (*(off + (4.6, 3.0)), z1),
                 skip=("+z", "-y", "+y"))
    sc = _Scene("l_room", "matterport3d", m,
                [Box(np.r_[a, z0], np.r_[b, z1]) for a, b in rects],
                [{"label": "l", "lo": np.r_[off, z0], "hi": np.r_[off + 6, z1], "outline": [tuple(p) for p in pts]}],
                np.array([[1.0, 4.5, 1.5], [4.0, 1.5, 1.5], [2.2, 2.2, 1.6]]) + np.r_[off, 0.0], [0, 0, 0])
    sc.obstacles = [("column", col), ("beam", beam)]
    sc.walls = walls
    return sc


def _two_rooms(cell: float) -> _Scene:
    m = _Mesher(cell, _mp3d_label_id)
    t = 0.12
    a_lo, a_hi = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.5, 2.7])
    b_lo, b_hi = np.array([4.0 + t, -0.5, 0.0]), np.array([8.0 + t, 4.0, 2.7])
    y0, y1, zd = 1.2, 2.1, 2.1
    ea, eb = _outline_edges(a_lo[:2], a_hi[:2]), _outline_edges(b_lo[:2], b_hi[:2])
    for side, (p, q) in ea.items():
        m.wall(f"A_wall_{side}", p, q, 0.0, 2.7, (205, 195, 180), region=0,
               holes=((y0, y1, 0.0, zd),) if side == "+x" else ())
    for side, (p, q) in eb.items():
        m.wall(f"B_wall_{side}", p, q, 0.0, 2.7, (180, 195, 210), region=1,
               holes=((y0, y1, 0.0, zd),) if side == "-x" else ())
    m.floor("A_floor", a_lo[:2], a_hi[:2], 0.0, FLOOR, region=0)
    m.ceiling("A_ceiling", a_lo[:2], a_hi[:2], 2.7, CEIL, region=0)
    m.floor("B_floor", b_lo[:2], b_hi[:2], 0.0, (120, 120, 130), region=1)
    m.ceiling("B_ceiling", b_lo[:2], b_hi[:2], 2.7, CEIL, region=1)
    # Door opening reveal through the wall thickness (x in [4, 4 + t], y in [y0, y1], z in [0, zd]).
    X, Y, Z = np.eye(3)
    jamb = (170, 130, 90)
    m.panel("door_jamb_-y", "door", jamb, (4.0 + t, y0, 0.0), -t * X, zd * Z, obj="doorway")  # normal +y
    m.panel("door_jamb_+y", "door", jamb, (4.0, y1, 0.0), t * X, zd * Z, obj="doorway")  # normal -y
    m.panel("door_head", "door", jamb, (4.0, y0, zd), (y1 - y0) * Y, t * X, obj="doorway")  # normal -z
    m.floor("door_threshold", (4.0, y0), (4.0 + t, y1), 0.0, FLOOR)
    m.decal("picture_0", "picture", (200, 60, 160), *eb["+x"], 1.0, 2.5, 1.3, 2.0, region=1)
    m.decal("window_0", "window", (150, 200, 240), *ea["-y"], 1.0, 2.6, 1.0, 2.1, region=0)
    cab = m.box("cabinet_0", "cabinet", (120, 80, 50), (6.5, 3.4, 0.0), (8.0 + t, 4.0, 0.9), skip=("-z", "+y", "+x"),
                region=1)
    sc = _Scene("two_rooms", "matterport3d", m, [Box(a_lo, a_hi), Box(b_lo, b_hi)],
                [{"label": "l", "lo": a_lo, "hi": a_hi, "outline": [ea[k][0] for k in ("-y", "+x", "+y", "-x")]},
                 {"label": "o", "lo": b_lo, "hi": b_hi, "outline": [eb[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                np.array([[1.2, 1.0, 1.5], [2.8, 2.5, 1.5], [5.0, 1.7, 1.5], [5.5, 0.5, 1.55], [6.8, 2.6, 1.5]]),
                [0, 0, 1, 1, 1])
    door = Box(np.array([4.0, y0, 0.0]), np.array([4.0 + t, y1, zd]))
    sc.openings = [door]
    sc.portals = [(0, 1, door)]
    sc.obstacles = [("cabinet", cab)]
    sc.walls = [(p, q, 0.0) for p, q in list(ea.values()) + list(eb.values())]
    return sc


def _s2d3d_office(cell: float) -> _Scene:
    m = _Mesher(cell, _s2d3d_label_id)
    lo, hi = np.array([-3.0, 1.0, -0.1]), np.array([2.5, 5.5, 3.0])
    e = _outline_edges(lo[:2], hi[:2])
    colors = {"-y": (200, 195, 185), "+x": (195, 200, 185), "+y": (185, 195, 200), "-x": (200, 185, 195)}
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, lo[2], hi[2], colors[side])
    m.floor("floor", lo[:2], hi[:2], lo[2], (130, 130, 140))
    m.ceiling("ceiling", lo[:2], hi[:2], hi[2], CEIL)
    z = lo[2]
    obst = [
        ("table", m.box("table_0", "table", (170, 120, 60), (-1.0, 2.6, z), (0.6, 3.6, z + 0.75))),
        ("chair", m.box("chair_0", "chair", (60, 60, 140), (-0.6, 2.0, z), (-0.1, 2.45, z + 0.5))),
        ("chair", m.box("chair_1", "chair", (60, 60, 140), (0.0, 3.75, z), (0.5, 4.2, z + 0.5))),
        ("bookcase", m.box("bookcase_0", "bookcase", (100, 60, 40), (0.4, 5.1, z), (2.0, 5.5, z + 2.1),
                           skip=("-z", "+y"))),
        ("sofa", m.box("sofa_0", "sofa", (60, 110, 60), (-2.9, 4.6, z), (-1.2, 5.5, z + 0.8), skip=("-z", "+y"))),
        ("column", m.box("column_0", "column", (170, 170, 160), (2.1, 1.0, z), (2.5, 1.4, hi[2]),
                         skip=("-z", "+z", "+x", "-y"))),
        ("beam", m.box("beam_0", "beam", (150, 140, 120), (-3.0, 3.1, 2.7), (2.5, 3.4, hi[2]),
                       skip=("+z", "-x", "+x"))),
        ("clutter", m.box("clutter_0", "clutter", (220, 180, 40), (-0.5, 2.9, z + 0.75), (-0.2, 3.2, z + 0.95))),
        ("<UNK>", m.box("unknown_0", "<UNK>", (90, 90, 90), (1.6, 2.0, z), (1.9, 2.3, z + 0.3))),
    ]
    m.decal("board_0", "board", (245, 245, 245), *e["-x"], 1.8, 3.8, 0.9, 2.0)
    m.decal("door_0", "door", (150, 100, 60), *e["-y"], -2.5, -1.6, z, z + 2.1)
    m.decal("window_0", "window", (150, 200, 240), *e["+x"], 2.5, 4.5, 1.0, 2.2)
    sc = _Scene("s2d3d_office", "stanford2d3d", m, [Box(lo, hi)],
                [{"label": "office", "lo": lo, "hi": hi, "outline": []}],
                np.array([[-1.8, 2.0, 1.45], [1.2, 3.0, 1.5], [-0.5, 4.6, 1.55]]), [0, 0, 0])
    sc.obstacles = obst
    sc.walls = [(p, q, z) for p, q in e.values()]
    return sc


_SCENES = {"box_room": _box_room, "cluttered_room": _cluttered_room, "l_room": _l_room, "two_rooms": _two_rooms,
           "s2d3d_office": _s2d3d_office, "s2d3d_box_room": lambda cell: _box_room(cell, "stanford2d3d"),
           "large_room": _cluttered_room}


def _hidden_fraction(sc: _Scene) -> float:
    """Fraction of the floor-wall boundary covered by boxes standing on the floor flush against a wall."""
    total = covered = 0.0
    for p, q, zf in sc.walls:
        axis = 0 if abs(q[0] - p[0]) > abs(q[1] - p[1]) else 1
        other = 1 - axis
        a0, a1 = sorted((p[axis], q[axis]))
        c = p[other]
        total += a1 - a0
        ivs = []
        for _, b in sc.obstacles:
            if abs(b.lo[2] - zf) > 1e-6:
                continue
            if abs(b.lo[other] - c) < 1e-6 or abs(b.hi[other] - c) < 1e-6:
                lo_, hi_ = max(a0, b.lo[axis]), min(a1, b.hi[axis])
                if hi_ > lo_:
                    ivs.append((lo_, hi_))
        ivs.sort()
        cur = None
        for x0, x1 in ivs:
            if cur is None or x0 > cur[1]:
                if cur:
                    covered += cur[1] - cur[0]
                cur = [x0, x1]
            else:
                cur[1] = max(cur[1], x1)
        if cur:
            covered += cur[1] - cur[0]
    return covered / total if total else 0.0


def _uuid(*parts: str) -> str:
    return hashlib.md5(":".join(("v360-synthetic", GENERATOR_VERSION) + parts).encode()).hexdigest()


def _mesh_hash(name: str) -> str:
    return hashlib.sha1(f"v360-synthetic-mesh:{name}".encode()).hexdigest()[:32]


def _build(name: str, cell: float | None = None) -> tuple[_Scene, Truth]:
    if name not in _SCENES:
        raise ValueError(f"unknown synthetic building {name!r}; known: {', '.join(BUILDINGS)}")
    sc = _SCENES[name](DEFAULT_CELL_M if cell is None else cell)
    sc.name = name
    m = sc.mesher
    m.objects = {k: o for k, o in m.objects.items() if o["surfaces"]}
    V, UV, F, FS, VS = m.arrays()
    label_ids = np.array([s.label_id for s in m.surfaces], dtype=np.int32)
    # Colour materials: one per distinct colour, in order of first use.
    colors: dict[tuple, int] = {}
    for s in m.surfaces:
        colors.setdefault(s.color, len(colors))
    surf_mat = np.array([colors[s.color] for s in m.surfaces], dtype=np.int32)
    perm = np.argsort(surf_mat[FS], kind="stable")  # colour-mesh face order: grouped by material
    if sc.format == "matterport3d":
        names = [_uuid(name, "pano", str(i)) for i in range(len(sc.scan_xyz))]
        scan_xyz = sc.scan_xyz.copy()
    else:
        uu = [_uuid(name, "pano", str(i)) for i in range(len(sc.scan_xyz))]
        stems = [f"camera_{u}_{sc.regions[r]['label']}_1" for u, r in zip(uu, sc.scan_region)]
        order = sorted(range(len(stems)), key=lambda i: stems[i] + "_frame_equirectangular_domain_pose.json")
        names = [stems[i] for i in order]
        scan_xyz = sc.scan_xyz[order]
    used = {}
    for s in m.surfaces:
        if s.label is not None and s.label_id != UNLABELLED:
            used[s.label] = s.label_id
    truth = Truth(
        name=name, building_id=name, format=sc.format,
        label_space="mp3d_category" if sc.format == "matterport3d" else "s2d3d_class",
        rooms=sc.rooms, openings=sc.openings, obstacles=sc.obstacles, surfaces=m.surfaces,
        markers={k: m.surfaces[i] for k, i in sc.markers.items()}, scan_names=names, scan_xyz=scan_xyz,
        category_index=used, texel_colors={s.name: s.color for s in m.surfaces},
        face_label=label_ids[FS][perm], face_surface=FS[perm].astype(np.int32), n_vertices=len(V), n_faces=len(F),
        floor_wall_hidden_fraction=_hidden_fraction(sc))
    sc._arrays = (V, UV, F, FS, VS, surf_mat, colors, perm)  # type: ignore[attr-defined]
    return sc, truth


def truth(name: str) -> Truth:
    """The analytic truth of a synthetic building, without writing anything."""
    return _build(name)[1]


# --------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------
def _write_texture(path: Path, color) -> None:
    import cv2  # local import: only the generator needs OpenCV

    img = np.empty((TEXTURE_SIZE, TEXTURE_SIZE, 3), dtype=np.uint8)
    img[:] = (color[2], color[1], color[0])  # BGR
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cv2.imwrite failed for {path}")


def _fmt(x: float) -> str:
    return f"{x:.6f}"


def _write_house(path: Path, sc: _Scene, truth_: Truth, V: np.ndarray) -> None:
    m = sc.mesher
    surfaces = m.surfaces
    lo_all, hi_all = V.min(axis=0), V.max(axis=0)
    regions = sc.regions
    lines_L = [f"L  0 {len(regions)} -  " + " ".join(map(_fmt, (lo_all + hi_all) / 2)) + "  "
               + " ".join(map(_fmt, lo_all)) + "  " + " ".join(map(_fmt, hi_all)) + "  0 0 0 0 0"]
    lines_R, lines_S, lines_V = [], [], []
    nverts = 0
    for ri, r in enumerate(regions):
        lo, hi = np.asarray(r["lo"], float), np.asarray(r["hi"], float)
        c = (lo + hi) / 2
        lines_R.append(f"R  {ri} 0 0 0 {r['label']}  " + " ".join(map(_fmt, c)) + "  " + " ".join(map(_fmt, lo))
                       + "  " + " ".join(map(_fmt, hi)) + f"  {hi[2] - lo[2]:.6f}  0 0 0 0")
        outline = r["outline"] or [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
        lines_S.append(f"S  {ri} {ri} 0 floor  {c[0]:.6f} {c[1]:.6f} {lo[2]:.6f}  0 0 1  " + " ".join(map(_fmt, lo))
                       + "  " + " ".join(map(_fmt, (hi[0], hi[1], lo[2]))) + "  0 0 0 0 0")
        for x, y in outline:
            lines_V.append(f"V  {nverts} {ri} -  {x:.6f} {y:.6f} {lo[2]:.6f}  0 0 1  0 0 0")
            nverts += 1
    lines_Pt = []
    for k, (r0, r1, b) in enumerate(sc.portals):
        lines_Pt.append(f"P  {k} {r0} {r1} door  " + " ".join(map(_fmt, b.lo)) + "  " + " ".join(map(_fmt, b.hi))
                        + "  0 0 0 0")
    lines_P, lines_I = [], []
    n_img = 0
    for i, (nm, p) in enumerate(zip(truth_.scan_names, truth_.scan_xyz)):
        lines_P.append(f"P  {nm}  {i} {sc.scan_region[i]}  0  " + " ".join(map(_fmt, p)) + "  0 0 0 0 0")
        for cam in range(3):
            for yaw in range(6):
                a = yaw * math.pi / 3
                R = np.array([[math.cos(a), math.sin(a), 0], [0, 0, -1], [-math.sin(a), math.cos(a), 0]])
                cz = p + np.array([0.0, 0.0, (cam - 1) * 0.2])
                E = np.eye(4)
                E[:3, :3], E[:3, 3] = R, -R @ cz
                K = [1075.0, 0, 640.0, 0, 1075.0, 512.0, 0, 0, 1]
                lines_I.append(f"I  {n_img} {i}  {nm}_i{cam}_{yaw}.jpg  {cam} {yaw}  "
                               + " ".join(f"{x:.6f}" for x in E.ravel()) + "  " + " ".join(f"{x:g}" for x in K)
                               + "  1280 1024  " + " ".join(map(_fmt, cz)) + "  0 0 0 0 0")
                n_img += 1
    # Categories: one C line per used mapping index.
    cats = mp3d_categories()
    used_ids = sorted({s.label_id for s in surfaces if s.label_id != UNLABELLED})
    c_index = {cid: k for k, cid in enumerate(used_ids)}
    lines_C = []
    for cid in used_ids:
        row = cats[cid]
        lines_C.append(f"C  {c_index[cid]}  {cid} {row['category'].replace(' ', '#')}  {row['mpcat40index']} "
                       f"{row['mpcat40'].replace(' ', '#')}  0 0 0 0 0")
    lines_O, lines_E = [], []
    obj_names = list(m.objects)
    for oi, on in enumerate(obj_names):
        o = m.objects[on]
        sids = o["surfaces"]
        cidx = c_index.get(surfaces[sids[0]].label_id, -1)
        pts = np.concatenate([[s.origin, s.origin + s.u + s.v] for s in (surfaces[i] for i in sids)])
        c, half = (pts.min(0) + pts.max(0)) / 2, (pts.max(0) - pts.min(0)) / 2
        lines_O.append(f"O  {oi} {o['region']} {cidx}  " + " ".join(map(_fmt, c)) + "  1 0 0  0 1 0  "
                       + " ".join(map(_fmt, half)) + "  0 0 0 0 0 0 0 0")
    for si, s in enumerate(surfaces):
        oi = obj_names.index(s.object_name)
        p0, p1 = s.origin, s.origin + s.u + s.v
        area = float(np.linalg.norm(np.cross(s.u, s.v)))
        lines_E.append(f"E  {si} {oi} {si} {area:.6f}  " + " ".join(map(_fmt, (p0 + p1) / 2)) + "  "
                       + " ".join(map(_fmt, np.minimum(p0, p1))) + "  " + " ".join(map(_fmt, np.maximum(p0, p1)))
                       + "  0 0 0 0 0")
    n_obj = len(lines_O)
    head = (f"H  {sc.name} -  {len(lines_I)} {len(lines_P)} {len(lines_V)} {len(lines_S)} {len(lines_E)} {n_obj} "
            f"{len(lines_C)} {len(lines_R)} {len(lines_Pt)} {len(lines_L)}  0 0 0 0 0  " + " ".join(map(_fmt, lo_all))
            + "  " + " ".join(map(_fmt, hi_all)) + "  0 0 0 0 0")
    body = ["ASCII 1.1", head] + lines_L + lines_R + lines_Pt + lines_S + lines_V + lines_P + lines_I + lines_C \
        + lines_O + lines_E
    path.write_text("\n".join(body) + "\n", encoding="ascii")


def _write_mp3d(sc: _Scene, truth_: Truth, out_dir: Path, layout: str) -> dict[str, str]:
    V, UV, F, FS, VS, surf_mat, colors, perm = sc._arrays  # type: ignore[attr-defined]
    surfaces = sc.mesher.surfaces
    base = out_dir / sc.name / sc.name if layout == "nested" else out_dir / sc.name
    hs = base / "house_segmentations"
    hs.mkdir(parents=True, exist_ok=True)
    normals = np.array([s.normal for s in surfaces])[VS]
    vcol = np.array([s.color for s in surfaces], dtype=np.uint8)[VS]
    label_ids = np.array([s.label_id for s in surfaces], dtype=np.int32)
    obj_index = {n: i for i, n in enumerate(sc.mesher.objects)}
    seg_of_surface = np.arange(len(surfaces), dtype=np.int32)
    obj_of_surface = np.array([obj_index[s.object_name] for s in surfaces], dtype=np.int32)
    ply_path = hs / f"{sc.name}.ply"
    write_house_ply(ply_path, V, F, normals=normals, uv=UV, colors=vcol, material_id=seg_of_surface[FS],
                    segment_id=obj_of_surface[FS], category_id=label_ids[FS],
                    comment=f"v360 synthetic generator {GENERATOR_VERSION}")
    house_path = hs / f"{sc.name}.house"
    _write_house(house_path, sc, truth_, V)
    h = _mesh_hash(sc.name)
    md = base / "matterport_mesh" / h
    md.mkdir(parents=True, exist_ok=True)
    mats = []
    for col, k in colors.items():
        tex = f"{h}_{k:03d}.png"
        _write_texture(md / tex, col)
        mats.append((f"{h}_{k:03d}", tuple(c / 255.0 for c in col), tex))
    write_mtl(md / f"{h}.mtl", mats)
    # Textured OBJ: same triangles, faces grouped by material, vertices in reverse order.
    n = len(V)
    rev = n - 1 - np.arange(n)
    obj_faces = rev[F[perm]]
    write_obj(md / f"{h}.obj", V[::-1], obj_faces, uv=UV[::-1], face_uv=obj_faces,
              face_material=surf_mat[FS][perm], material_names=[m[0] for m in mats], mtllib=f"{h}.mtl",
              header=f"v360 synthetic {sc.name} (generator {GENERATOR_VERSION})")
    return {"house": str(house_path), "ply": str(ply_path), "obj": str(md / f"{h}.obj"), "mtl": str(md / f"{h}.mtl"),
            "house_dir": str(base)}


def _write_s2d3d(sc: _Scene, truth_: Truth, out_dir: Path) -> dict[str, str]:
    V, UV, F, FS, VS, surf_mat, colors, perm = sc._arrays  # type: ignore[attr-defined]
    surfaces = sc.mesher.surfaces
    area = out_dir / sc.name
    d3 = area / "3d"
    (d3 / "rgb_textures").mkdir(parents=True, exist_ok=True)
    mats = []
    for col, k in colors.items():
        tex = f"rgb_textures/tex_{k:03d}.png"
        _write_texture(d3 / tex, col)
        mats.append((f"rgb_material_{k:03d}", tuple(c / 255.0 for c in col), tex))
    write_mtl(d3 / "rgb.mtl", mats)
    normals = np.array([s.normal for s in surfaces])[VS]
    write_obj(d3 / "rgb.obj", V, F[perm], uv=UV, face_uv=F[perm], normals=normals, face_material=surf_mat[FS][perm],
              material_names=[m[0] for m in mats], mtllib="rgb.mtl", up="y")
    # semantic.obj: one material per object instance; per-instance vertex blocks, quads, negative indices.
    counters: dict[str, int] = {}
    inst_names = {}
    for on, o in sc.mesher.objects.items():
        if not o["surfaces"]:
            continue
        lab = o["label"]
        k = counters.get(lab, 0)
        counters[lab] = k + 1
        nm = f"{lab}_{k}_office_1_1" if lab != "<UNK>" else "<UNK>_0_<UNK>_0_0"
        if lab == "ceiling" and k == 0:
            nm += ".001"  # Blender-style duplicate suffix: the reader must strip it
        inst_names[on] = nm
    Vy = z_up_to_y_up(V)
    out = ["# v360 synthetic semantic mesh\n", "mtllib semantic.mtl\n"]
    for on, nm in inst_names.items():
        fsel = np.flatnonzero(np.isin(FS, sc.mesher.objects[on]["surfaces"]))
        vsel = np.unique(F[fsel])
        local = np.full(len(V), -1, dtype=np.int64)
        local[vsel] = np.arange(len(vsel))
        out.append(f"o {nm}\n")
        out.append("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in Vy[vsel]))
        out.append(f"usemtl {nm}\n")
        tri = local[F[fsel]] - len(vsel)  # negative (relative) indices, -1 = last vertex of this block
        # faces come in cell pairs (c00,c10,c11),(c00,c11,c01) -> one quad c00 c10 c11 c01
        pairs = tri.reshape(-1, 2, 3)
        quads = np.stack([pairs[:, 0, 0], pairs[:, 0, 1], pairs[:, 0, 2], pairs[:, 1, 2]], axis=1)
        out.append("".join(f"f {a} {b} {c} {e}\n" for a, b, c, e in quads.tolist()))
    (d3 / "semantic.obj").write_text("".join(out), encoding="utf-8")
    rng = np.random.default_rng(0)
    write_mtl(d3 / "semantic.mtl", [(nm, tuple(rng.random(3)), None) for nm in inst_names.values()])
    pose = area / "pano" / "pose"
    pose.mkdir(parents=True, exist_ok=True)
    for nm, p in zip(truth_.scan_names, truth_.scan_xyz):
        uuid = nm.split("_")[1]
        R = np.eye(3)
        data = {"camera_uuid": uuid, "room": "office_1", "camera_location": [float(x) for x in p],
                "camera_rt_matrix": np.c_[R, -R @ p].tolist(), "final_camera_rotation": [math.pi / 2, 0.0, 0.0],
                "camera_original_rotation": [math.pi / 2, 0.0, 0.0], "frame_num": 0,
                "camera_k_matrix": [[1024.0, 0.0, 1024.0], [0.0, 1024.0, 512.0], [0.0, 0.0, 1.0]]}
        (pose / f"{nm}_frame_equirectangular_domain_pose.json").write_text(json.dumps(data, indent=1))
    return {"rgb": str(d3 / "rgb.obj"), "semantic": str(d3 / "semantic.obj"), "pose_dir": str(pose),
            "area_dir": str(area)}


def _write(sc: _Scene, truth_: Truth, out_dir: os.PathLike | str, layout: str) -> Truth:
    out_dir = Path(out_dir)
    if layout not in ("flat", "nested"):
        raise ValueError("layout must be 'flat' or 'nested'")
    if sc.format == "matterport3d":
        truth_.files = _write_mp3d(sc, truth_, out_dir, layout)
    else:
        truth_.files = _write_s2d3d(sc, truth_, out_dir)
    return truth_


def generate(name: str, out_dir: os.PathLike | str, *, layout: str = "flat") -> Truth:
    """Write synthetic building `name` under `out_dir` (a data root) and return its Truth.

    Matterport3D-format buildings go to `<out_dir>/<name>/...` (layout "flat") or
    `<out_dir>/<name>/<name>/...` (layout "nested", the zips unpacked under a house folder);
    Stanford2D3D-format buildings (`s2d3d_*`) go to `<out_dir>/<name>/{3d,pano}`. `large_room` = generate_large.
    """
    if name == "large_room":
        return generate_large(out_dir, layout=layout)
    sc, tr = _build(name)
    return _write(sc, tr, out_dir, layout)


def _area(sc: _Scene) -> float:
    return float(sum(np.linalg.norm(np.cross(s.u, s.v)) for s in sc.mesher.surfaces))


def generate_large(out_dir: os.PathLike | str, n_faces: int = 1_000_000, *, name: str = "large_room",
                   layout: str = "flat") -> Truth:
    """Write the cluttered room finely subdivided to about `n_faces` triangles (render benchmark) as
    Matterport3D building `name` under `out_dir`. Returns its Truth."""
    cell = math.sqrt(2.0 * _area(_SCENES["large_room"](DEFAULT_CELL_M)) / max(int(n_faces), 100))
    sc, tr = _build("large_room", cell=cell)
    sc.name, tr.name, tr.building_id = name, name, name
    return _write(sc, tr, out_dir, layout)


# --------------------------------------------------------------------------------------------
# Cache used by the `synthetic` source adapter
# --------------------------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME` (or `~/.cache`) + `/v360/synthetic-<GENERATOR_VERSION>`."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "v360" / f"synthetic-{GENERATOR_VERSION}"


def ensure_generated(name: str, root: os.PathLike | str | None = None) -> Path:
    """Make sure `<root>/<name>` holds building `name`, generating it if absent. Generation writes into a
    temporary folder inside root and renames it into place, so readers never see a partial building and
    concurrent workers are safe. Returns the data root."""
    if name not in BUILDINGS:
        raise ValueError(f"unknown synthetic building {name!r}; known: {', '.join(BUILDINGS)}")
    root = Path(root) if root is not None else default_cache_dir()
    final = root / name
    stamp = final / "v360_synthetic.json"
    if final.exists() or final.is_symlink():
        try:
            generator = json.loads(stamp.read_text()).get("generator")
        except (OSError, ValueError, AttributeError):
            generator = None
        if generator == GENERATOR_VERSION:
            return root
        if generator is None:  # not written by this generator (the stamp is renamed in with the folder)
            raise ValueError(f"synthetic building folder {final}: exists but was not written by v360's synthetic "
                             f"generator (no valid {stamp.name}); v360 never deletes it: move it away or "
                             "choose another --data-root synthetic=DIR")
        # written by another generator version: move it aside, then regenerate
        old = root / f".{name}.old-{os.getpid()}-{time.time_ns()}"
        try:
            os.rename(final, old)
        except OSError:
            pass
        shutil.rmtree(old, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=root))
    try:
        generate(name, tmp)
        (tmp / name / "v360_synthetic.json").write_text(json.dumps({"name": name, "generator": GENERATOR_VERSION}))
        try:
            os.rename(tmp / name, final)
        except OSError:
            if not final.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root
