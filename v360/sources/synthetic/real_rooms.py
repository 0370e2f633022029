"""Rooms that break the flat Manhattan box (issue 15), in the Matterport3D format, with analytic truth.

All walls are vertical; what varies is the ceiling and the floor:
- `sloped_x_room`, `sloped_y_room`: the ceiling rises from 2.2 m to 3.2 m along x (y);
- `vaulted_room`: two ceiling slopes meeting at a ridge (2.3 m at the walls, 3.1 m at x = 3);
- `soffit_room`: a flat 2.7 m ceiling with a 0.35 m lower band (0.6 m deep) along the +y wall,
  its face labelled wall and its underside ceiling;
- `beam_room`: a flat 2.7 m ceiling with a 0.3 x 0.3 m beam across the room (label beam);
- `platform_room`: a 0.40 m platform over the third x > 4 of the room, riser labelled step;
- `sunken_room`: a 0.40 m deep sunken area in the middle of the floor, risers labelled wall.
The room is x in [0, 6], y in [0, 5]. Walls are rectangles up to the highest ceiling (the parts
above a sloped ceiling or below a raised floor are never seen from inside). Surfaces that are not
room walls are named so the tests' truth can tell them apart: `soffit_*`, `beam_*` (objects that
do not reach the floor) and `riser_*` (the vertical faces of a floor step).
The room seen through a doorway is the existing `two_rooms`.
"""
from __future__ import annotations

import numpy as np

from .geometry import Box, Mesher, box_faces, outline_edges

ROOM_LO2, ROOM_HI2 = (0.0, 0.0), (6.0, 5.0)
WALL_COLORS = {"-y": (200, 190, 175), "+x": (185, 200, 175), "+y": (175, 190, 205), "-x": (205, 180, 195)}
REAL_ROOMS: tuple[str, ...] = ("sloped_x_room", "sloped_y_room", "vaulted_room", "soffit_room", "beam_room",
                               "platform_room", "sunken_room")


def _walls(m: Mesher, z0: float, z1: float) -> list:
    e = outline_edges(ROOM_LO2, ROOM_HI2)
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, z0, z1, WALL_COLORS[side])
    return [(p, q, z0) for p, q in e.values()]


def _sloped_ceiling(m: Mesher, name: str, x0: float, x1: float, y0: float, y1: float, z_lo: float, z_hi: float,
                    axis: int, color) -> None:
    """A plane rectangle over [x0, x1] x [y0, y1] rising from z_lo to z_hi along `axis` (0 x, 1 y;
    z_hi > z_lo rises towards +axis, z_hi < z_lo falls). Normal facing down."""
    if axis == 0:
        m.panel(name, "ceiling", color, (x0, y1, z_lo), (x1 - x0, 0.0, z_hi - z_lo), (0.0, y0 - y1, 0.0))
    else:
        m.panel(name, "ceiling", color, (x0, y0, z_lo), (0.0, y1 - y0, z_hi - z_lo), (x1 - x0, 0.0, 0.0))


def _panel_box_faces(m: Mesher, prefix: str, lo, hi, labels: dict, color) -> None:
    """Faces of an axis box, each with its own label (labels: side -> label; sides left out are not meshed)."""
    faces = box_faces(lo, hi)
    for side, label in labels.items():
        o, u, v = faces[side]
        m.panel(f"{prefix}{side}", label, color, o, u, v, kind="object", obj=prefix.rstrip("_"))


def build_real_room(name: str, cell: float, label_id, scene_cls, colors: dict):
    """The scene `name` (one of REAL_ROOMS). label_id: generator label -> id; scene_cls: the scenes
    module's Scene; colors: {"wall", "floor", "ceiling"} sRGB."""
    m = Mesher(cell, label_id)
    (x0, y0), (x1, y1) = ROOM_LO2, ROOM_HI2
    fl, ce = colors["floor"], colors["ceiling"]
    z_floor, z_top = 0.0, 2.7
    scans = np.array([[2.0, 1.6, 1.5], [4.3, 3.4, 1.4]])
    obstacles = []
    if name in ("sloped_x_room", "sloped_y_room"):
        axis = 0 if name == "sloped_x_room" else 1
        z_top = 3.2
        _sloped_ceiling(m, "ceiling", x0, x1, y0, y1, 2.2, 3.2, axis, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
    elif name == "vaulted_room":
        z_top = 3.1
        _sloped_ceiling(m, "ceiling_a", x0, 3.0, y0, y1, 2.3, 3.1, 0, ce)
        _sloped_ceiling(m, "ceiling_b", 3.0, x1, y0, y1, 3.1, 2.3, 0, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
    elif name == "soffit_room":
        m.ceiling("ceiling", (x0, y0), (x1, 4.4), z_top, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
        # the lower band: its face (normal -y) is wall, its underside (normal -z) ceiling
        _panel_box_faces(m, "soffit_0_", (x0, 4.4, 2.35), (x1, y1, z_top), {"-y": "wall", "-z": "ceiling"}, ce)
        obstacles.append(("soffit", Box(np.array([x0, 4.4, 2.35]), np.array([x1, y1, z_top]))))
    elif name == "beam_room":
        m.ceiling("ceiling", (x0, y0), (x1, y1), z_top, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
        lo, hi = (x0, 2.4, 2.4), (x1, 2.7, z_top)
        _panel_box_faces(m, "beam_0_", lo, hi, {"-y": "beam", "+y": "beam", "-z": "beam"}, (150, 140, 120))
        obstacles.append(("beam", Box(np.array(lo), np.array(hi))))
    elif name == "platform_room":
        m.ceiling("ceiling", (x0, y0), (x1, y1), z_top, ce)
        m.floor("floor", (x0, y0), (4.0, y1), z_floor, fl)
        m.floor("floor_platform", (4.0, y0), (x1, y1), 0.4, fl)
        m.panel("riser_platform", "step", (140, 120, 90), (4.0, y1, 0.0), (0.0, y0 - y1, 0.0), (0.0, 0.0, 0.4))
        obstacles.append(("platform", Box(np.array([4.0, y0, 0.0]), np.array([x1, y1, 0.4]))))
        scans = np.array([[2.0, 1.6, 1.5], [5.0, 3.4, 1.85]])  # the second on the platform
    elif name == "sunken_room":
        m.ceiling("ceiling", (x0, y0), (x1, y1), z_top, ce)
        px0, px1, py0, py1, zs = 2.0, 5.0, 1.5, 4.0, -0.4
        for k, (a, b) in enumerate((((x0, y0), (x1, py0)), ((x0, py1), (x1, y1)), ((x0, py0), (px0, py1)),
                                    ((px1, py0), (x1, py1)))):
            m.floor(f"floor_{k}", a, b, z_floor, fl)
        m.floor("floor_sunken", (px0, py0), (px1, py1), zs, fl)
        h = z_floor - zs
        # the pit's sides face into the pit
        m.panel("riser_-x", "wall", (190, 170, 150), (px0, py0, zs), (0.0, py1 - py0, 0.0), (0.0, 0.0, h))
        m.panel("riser_+x", "wall", (190, 170, 150), (px1, py1, zs), (0.0, py0 - py1, 0.0), (0.0, 0.0, h))
        m.panel("riser_-y", "wall", (190, 170, 150), (px1, py0, zs), (px0 - px1, 0.0, 0.0), (0.0, 0.0, h))
        m.panel("riser_+y", "wall", (190, 170, 150), (px0, py1, zs), (px1 - px0, 0.0, 0.0), (0.0, 0.0, h))
        obstacles.append(("sunken", Box(np.array([px0, py0, zs]), np.array([px1, py1, z_floor]))))
        scans = np.array([[1.2, 0.9, 1.5], [3.6, 2.9, 1.1]])  # the second in the pit
    else:
        raise ValueError(f"unknown real room {name!r}")
    walls = _walls(m, z_floor, z_top)
    lo3, hi3 = np.array([x0, y0, z_floor]), np.array([x1, y1, z_top])
    e = outline_edges(ROOM_LO2, ROOM_HI2)
    sc = scene_cls(name, "matterport3d", m, [Box(lo3, hi3)],
                   [{"label": "l", "lo": lo3, "hi": hi3, "outline": [e[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                   scans, [0] * len(scans))
    sc.obstacles = obstacles
    sc.walls = walls
    return sc
