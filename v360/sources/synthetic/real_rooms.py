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

Thin objects near a boundary (issue 25), each named `thin_*` so the tests' truth leaves them out
of the room (the boundaries are the room's lines; the objects may hide them, never move them):
- `stairwell_room`: a 2 x 2 m opening in the 2.7 m ceiling into a stair shaft up to 4.2 m, a
  handrail (5 x 5 cm, label handrail -> railing) along the shaft's +x wall 8 cm out from it,
  0.3 m under the shaft's ceiling (seen from below, right under its ceiling line); both scan
  positions under the opening (from outside its footprint a corner of the opening shows the
  shaft's wall as a sliver thinner than a pixel, which no column can see);
- `curtain_rail_room`: a curtain rod (3 x 3 cm, label curtain rod -> curtain) along the +y wall,
  10 cm out from it, 7 cm under the ceiling;
- `pendant_lamp_room`: three pendant lamps (30 x 30 x 15 cm shades, label lamp -> lighting, on
  2 cm cords up to the ceiling) 0.3-0.5 m from three walls, their shades 0.35 m under the ceiling.
"""
from __future__ import annotations

import numpy as np

from .geometry import Box, Mesher, box_faces, outline_edges

ROOM_LO2, ROOM_HI2 = (0.0, 0.0), (6.0, 5.0)
WALL_COLORS = {"-y": (200, 190, 175), "+x": (185, 200, 175), "+y": (175, 190, 205), "-x": (205, 180, 195)}
REAL_ROOMS: tuple[str, ...] = ("sloped_x_room", "sloped_y_room", "vaulted_room", "soffit_room", "beam_room",
                               "platform_room", "sunken_room", "stairwell_room", "curtain_rail_room",
                               "pendant_lamp_room")
# Matterport3D raw categories of the thin objects (not generator labels of the other scenes)
THIN_RAW = {"handrail": "handrail", "curtain rod": "curtain rod", "lamp": "lamp"}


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
    def thin_label_id(label):
        if label in THIN_RAW:
            from ..tables import mp3d_category_index_by_raw
            return mp3d_category_index_by_raw()[THIN_RAW[label]]
        return label_id(label)

    m = Mesher(cell, thin_label_id)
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
    elif name == "stairwell_room":
        ox0, ox1, oy0, oy1, z_shaft = 3.5, 5.5, 1.5, 3.5, 4.2
        for k, (a, b) in enumerate((((x0, y0), (x1, oy0)), ((x0, oy1), (x1, y1)), ((x0, oy0), (ox0, oy1)),
                                    ((ox1, oy0), (x1, oy1)))):
            m.ceiling(f"ceiling_{k}", a, b, z_top, ce)
        m.ceiling("ceiling_shaft", (ox0, oy0), (ox1, oy1), z_shaft, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
        for side, (p, q) in outline_edges((ox0, oy0), (ox1, oy1)).items():  # the shaft's walls face in
            m.wall(f"shaft_{side}", p, q, z_top, z_shaft, WALL_COLORS[side])
        rail = (np.array([ox1 - 0.16, oy0 + 0.1, 3.95]), np.array([ox1 - 0.08, oy1 - 0.1, 4.0]))
        m.box("thin_handrail", "handrail", (120, 90, 60), *rail, skip=())
        obstacles.append(("handrail", Box(*rail)))
        scans = np.array([[4.5, 2.5, 1.5], [3.9, 1.9, 1.45]])  # both under the opening
    elif name == "curtain_rail_room":
        m.ceiling("ceiling", (x0, y0), (x1, y1), z_top, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
        rod = (np.array([x0 + 0.3, y1 - 0.16, 2.62]), np.array([x1 - 0.3, y1 - 0.04, 2.66]))
        m.box("thin_curtain_rod", "curtain rod", (90, 90, 90), *rod, skip=())
        obstacles.append(("curtain rod", Box(*rod)))
    elif name == "pendant_lamp_room":
        m.ceiling("ceiling", (x0, y0), (x1, y1), z_top, ce)
        m.floor("floor", (x0, y0), (x1, y1), z_floor, fl)
        for k, (cx, cy) in enumerate(((x1 - 0.35, 2.5), (3.0, y1 - 0.3), (x0 + 0.4, 1.2))):
            shade = (np.array([cx - 0.25, cy - 0.25, 2.5]), np.array([cx + 0.25, cy + 0.25, 2.6]))
            m.box(f"thin_lamp_{k}", "lamp", (240, 230, 200), *shade, skip=())
            m.box(f"thin_lamp_{k}_cord", "lamp", (40, 40, 40), (cx - 0.01, cy - 0.01, 2.6), (cx + 0.01, cy + 0.01, z_top),
                  skip=("+z", "-z"))
            obstacles.append(("lamp", Box(*shade)))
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
