"""The procedural scenes (box_room, cluttered_room, l_room, two_rooms, s2d3d_office, ...) and
`build`, which turns a scene into its mesh arrays and analytic truth."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from v360.errors import SourceError

from ..building import UNLABELLED
from ..tables import mp3d_category_index_by_raw, s2d3d_classes
from .real_rooms import REAL_ROOMS, build_real_room
from .scan_like import build_scan_like
from .furnished import build_bedroom
from .room_kinds import ROOM_KINDS, build_room_kind
from .geometry import (BUILDINGS, DEFAULT_CELL_M, GENERATOR_VERSION, MP3D_RAW, Box, Truth, Mesher,
                       outline_edges)

# --------------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------------
class MeshArrays(NamedTuple):
    """A scene's mesh as arrays (see _mesh_arrays); unpacks as (V, UV, F, FS, VS, surf_mat, colors, perm)."""
    V: np.ndarray
    UV: np.ndarray
    F: np.ndarray
    FS: np.ndarray
    VS: np.ndarray
    surf_mat: np.ndarray
    colors: dict
    perm: np.ndarray


@dataclass
class Scene:
    name: str
    format: str
    mesher: Mesher
    rooms: list[Box]
    regions: list[dict]  # {"label", "lo", "hi", "outline" [(x, y)...]}
    scan_xyz: np.ndarray
    scan_region: list[int]
    openings: list[Box] = field(default_factory=list)
    portals: list[tuple[int, int, Box]] = field(default_factory=list)
    obstacles: list[tuple[str, Box]] = field(default_factory=list)
    markers: dict[str, int] = field(default_factory=dict)
    walls: list[tuple[tuple, tuple, float]] = field(default_factory=list)  # outline edges (p, q, floor z)
    frame: np.ndarray = field(default_factory=lambda: np.eye(4))  # local -> world of rooms/obstacles/walls
    special_views: dict[str, int] = field(default_factory=dict)
    colour_cell: float | None = None  # textured-OBJ grid cell, when it differs from the PLY's
    arrays: MeshArrays | None = None  # the house PLY's mesh (set by build_scene)
    obj_arrays: MeshArrays | None = None  # the textured OBJ's mesh (set by build_scene; may be `arrays`)
    vertex_normals: np.ndarray | None = None  # PLY vertex normals (None: each vertex's surface normal)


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


def box_room(cell: float, fmt: str = "matterport3d") -> Scene:
    m = Mesher(cell, _mp3d_label_id if fmt == "matterport3d" else _s2d3d_label_id)
    lo, hi = np.array([-1.3, -0.8, 0.2]), np.array([3.7, 3.2, 2.9])
    e = outline_edges(lo[:2], hi[:2])
    colors = {"-y": (190, 210, 170), "+x": (210, 190, 170), "+y": (200, 175, 205), "-x": (170, 190, 210)}
    insets = {"+x": (("marker_+x", "wall", (230, 40, 40), 0.1, 2.3, 0.9, 2.2),),
              "+y": (("marker_+y", "wall", (40, 70, 230), 0.3, 2.9, 0.9, 2.2),)}
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, lo[2], hi[2], colors[side], insets=insets.get(side, ()))
    m.floor("floor", lo[:2], hi[:2], lo[2], FLOOR)
    m.ceiling("ceiling", lo[:2], hi[:2], hi[2], CEIL)
    sc = Scene("box_room", fmt, m, [Box(lo, hi)],
                [{"label": "l" if fmt == "matterport3d" else "office", "lo": lo, "hi": hi,
                  "outline": [e[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                np.array([[0.9, 0.6, 1.6], [2.4, 1.9, 1.35]]), [0, 0])
    sc.markers = {k: next(i for i, s in enumerate(m.surfaces) if s.name == f"marker_{k}") for k in ("+x", "+y")}
    sc.walls = [(p, q, lo[2]) for p, q in e.values()]
    return sc


def _cluttered_room(cell: float) -> Scene:
    m = Mesher(cell, _mp3d_label_id)
    lo, hi = np.array([0.5, -1.0, 0.0]), np.array([6.5, 4.0, 2.8])
    e = outline_edges(lo[:2], hi[:2])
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
    sc = Scene("cluttered_room", "matterport3d", m, [Box(lo, hi)],
                [{"label": "l", "lo": lo, "hi": hi, "outline": [e[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                np.array([[2.0, 1.0, 1.5], [4.5, 2.0, 1.55]]), [0, 0])
    sc.obstacles = obst
    sc.walls = [(p, q, lo[2]) for p, q in e.values()]
    return sc


def _l_room(cell: float) -> Scene:
    m = Mesher(cell, _mp3d_label_id)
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
    sc = Scene("l_room", "matterport3d", m,
                [Box(np.r_[a, z0], np.r_[b, z1]) for a, b in rects],
                [{"label": "l", "lo": np.r_[off, z0], "hi": np.r_[off + 6, z1], "outline": [tuple(p) for p in pts]}],
                np.array([[1.0, 4.5, 1.5], [4.0, 1.5, 1.5], [2.2, 2.2, 1.6]]) + np.r_[off, 0.0], [0, 0, 0])
    sc.obstacles = [("column", col), ("beam", beam)]
    sc.walls = walls
    return sc


def _two_rooms(cell: float) -> Scene:
    m = Mesher(cell, _mp3d_label_id)
    t = 0.12
    a_lo, a_hi = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.5, 2.7])
    b_lo, b_hi = np.array([4.0 + t, -0.5, 0.0]), np.array([8.0 + t, 4.0, 2.7])
    y0, y1, zd = 1.2, 2.1, 2.1
    ea, eb = outline_edges(a_lo[:2], a_hi[:2]), outline_edges(b_lo[:2], b_hi[:2])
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
    sc = Scene("two_rooms", "matterport3d", m, [Box(a_lo, a_hi), Box(b_lo, b_hi)],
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


def _s2d3d_office(cell: float) -> Scene:
    m = Mesher(cell, _s2d3d_label_id)
    lo, hi = np.array([-3.0, 1.0, -0.1]), np.array([2.5, 5.5, 3.0])
    e = outline_edges(lo[:2], hi[:2])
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
    sc = Scene("s2d3d_office", "stanford2d3d", m, [Box(lo, hi)],
                [{"label": "office", "lo": lo, "hi": hi, "outline": []}],
                np.array([[-1.8, 2.0, 1.45], [1.2, 3.0, 1.5], [-0.5, 4.6, 1.55]]), [0, 0, 0])
    sc.obstacles = obst
    sc.walls = [(p, q, z) for p, q in e.values()]
    return sc


SCENES = {"box_room": box_room, "cluttered_room": _cluttered_room, "l_room": _l_room, "two_rooms": _two_rooms,
           "s2d3d_office": _s2d3d_office, "s2d3d_box_room": lambda cell: box_room(cell, "stanford2d3d"),
           "large_room": _cluttered_room,
           "scan_like": lambda cell: build_scan_like(cell, _mp3d_label_id, Scene,
                                                     {"wall": WALL, "floor": FLOOR, "ceiling": CEIL}),
           "bedroom": lambda cell: build_bedroom(cell, _mp3d_label_id, Scene, {"wall": WALL, "floor": FLOOR, "ceiling": CEIL})}
SCENES.update({n: (lambda cell, n=n: build_real_room(n, cell, _mp3d_label_id, Scene,
                                                      {"wall": WALL, "floor": FLOOR, "ceiling": CEIL}))
                for n in REAL_ROOMS})
SCENES.update({n: (lambda cell, n=n: build_room_kind(n, cell, _mp3d_label_id, Scene,
                                                      {"wall": WALL, "floor": FLOOR, "ceiling": CEIL}))
               for n in ROOM_KINDS})


def _hidden_fraction(sc: Scene) -> float:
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


def mesh_hash(name: str) -> str:
    return hashlib.sha1(f"v360-synthetic-mesh:{name}".encode()).hexdigest()[:32]


def _mesh_arrays(sc: Scene) -> MeshArrays:
    """(V, UV, F, FS, VS, surf_mat, colors, perm) of a scene's mesher: colour materials are one per
    distinct colour in order of first use; perm is the colour-mesh face order (grouped by material)."""
    m = sc.mesher
    m.objects = {k: o for k, o in m.objects.items() if o["surfaces"]}
    V, UV, F, FS, VS = m.arrays()
    colors: dict[tuple, int] = {}
    for s in m.surfaces:
        colors.setdefault(s.color, len(colors))
    surf_mat = np.array([colors[s.color] for s in m.surfaces], dtype=np.int32)
    perm = np.argsort(surf_mat[FS], kind="stable")
    return MeshArrays(V, UV, F, FS, VS, surf_mat, colors, perm)


def build_scene(name: str, cell: float | None = None) -> tuple[Scene, Truth]:
    if name not in SCENES:
        raise SourceError(f"unknown synthetic building {name!r}; known: {', '.join(BUILDINGS)}")
    sc = SCENES[name](DEFAULT_CELL_M if cell is None else cell)
    sc.name = name
    m = sc.mesher
    sc.arrays = _mesh_arrays(sc)
    # The colour mesh (textured OBJ): the same triangles, or, for scan-like buildings, the same
    # surfaces triangulated on another grid (as Matterport's textured mesh and house PLY differ).
    if sc.colour_cell is not None:
        sc_obj = SCENES[name](sc.colour_cell)
        sc.obj_arrays = _mesh_arrays(sc_obj)
    else:
        sc.obj_arrays = sc.arrays
    V, UV, F, FS, VS, surf_mat, colors, perm = sc.obj_arrays
    label_ids = np.array([s.label_id for s in m.surfaces], dtype=np.int32)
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
        floor_wall_hidden_fraction=_hidden_fraction(sc), frame=sc.frame.copy(), special_views=dict(sc.special_views))
    return sc, truth


def truth(name: str) -> Truth:
    """The analytic truth of a synthetic building, without writing anything."""
    return build_scene(name)[1]

