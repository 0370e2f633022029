"""Room kinds that issue 25 names and the other synthetic rooms lack, in the Matterport3D format,
with analytic truth (every surface a planar rectangle, so the tests ray-cast the truth):

- `ceiling_holes_room`: a 6 x 5 x 2.7 m box whose ceiling has three holes where no sensor looked
  (nothing meshed, nothing behind): one along the +x wall (x 5.2-6, y 1.5-3.5), one in the
  (-x, +y) corner (1 x 1 m) and one along the -y wall (x 2-3.5, y 0-0.6). Where a hole meets a
  wall the ceiling-wall line is gone, the floor line below it is in plain view;
- `corridor_room`: a narrow corridor, 9 x 1.2 x 2.5 m, scanned on its centre line (the side
  walls 0.6 m from every rig camera, the end walls 2.5-6.5 m away);
- `pentagon_room`: a 6 x 5 x 2.7 m plan with its (+x, +y) corner cut by a wall at 45 degrees (from
  (6, 3) to (4, 5)): one wall that is not on the Manhattan axes. The floor and ceiling are the
  6 x 5 rectangles (their part beyond the cut wall is never seen from inside, as the walls'
  parts above a sloped ceiling in real_rooms); the room boxes are the two rectangles whose
  union lies inside the plan (survey positions stay inside);
- `kitchen_room`: a 6 x 5 x 2.7 m room with kitchen units along the -y wall (base cabinets 0.6 m
  deep and 0.86 m high under a 4 cm worktop, x 1-4.6; wall cabinets 0.35 m deep from 1.5 m up
  to the ceiling) and tall wardrobe units flush to the +x wall, floor to ceiling (y 1-4). They
  hide the floor line (and the wall cabinets and tall units the ceiling line) where they stand.
The truth boundaries are those of the room shell wherever nothing stands in front.
"""
from __future__ import annotations

import numpy as np

from .geometry import Box, Mesher, outline_edges

ROOM_KINDS: tuple[str, ...] = ("ceiling_holes_room", "corridor_room", "pentagon_room", "kitchen_room")
# Matterport3D region labels: h hallway, k kitchen, l living room
REGION_LABEL = {"corridor_room": "h", "kitchen_room": "k"}
WALL_COLORS = ((200, 190, 175), (185, 200, 175), (175, 190, 205), (205, 180, 195), (195, 205, 185))


def _shell(m: Mesher, pts, z0: float, z1: float) -> list:
    """Walls along the counter-clockwise outline pts (facing in); returns the scene's walls list."""
    walls = []
    for k, p in enumerate(pts):
        q = pts[(k + 1) % len(pts)]
        m.wall(f"wall_{k}", p, q, z0, z1, WALL_COLORS[k % len(WALL_COLORS)])
        walls.append((tuple(p), tuple(q), z0))
    return walls


def _ceiling_with_holes(m: Mesher, lo2, hi2, z: float, color, holes_xy) -> None:
    """A ceiling rectangle with holes given as (x0, x1, y0, y1) in world coordinates."""
    (x0, y0), (x1, y1) = lo2, hi2
    # Mesher.ceiling's frame: s = x - x0 along u, t = y1 - y along v (normal down)
    holes = tuple((hx0 - x0, hx1 - x0, y1 - hy1, y1 - hy0) for hx0, hx1, hy0, hy1 in holes_xy)
    m.panel("ceiling", "ceiling", color, (x0, y1, z), (x1 - x0, 0, 0), (0, y0 - y1, 0), holes=holes)


def _kitchen_units(m: Mesher, z_top: float) -> list:
    """The kitchen's units (see the module doc): [(label, Box)]."""
    base = ((1.0, 0.0, 0.0), (4.6, 0.6, 0.86))
    top = ((0.98, 0.0, 0.86), (4.62, 0.63, 0.90))
    upper = ((1.0, 0.0, 1.5), (4.6, 0.35, z_top))
    tall = ((5.4, 1.0, 0.0), (6.0, 4.0, z_top))
    return [("kitchen cabinet", m.box("cabinet_base", "kitchen cabinet", (230, 225, 215), *base, skip=("-z", "-y", "+z"))),
            ("countertop", m.box("worktop", "countertop", (60, 60, 65), *top, skip=("-y",))),
            ("kitchen cabinet", m.box("cabinet_wall", "kitchen cabinet", (230, 225, 215), *upper, skip=("-y", "+z"))),
            ("wardrobe", m.box("tall_units", "wardrobe", (150, 110, 80), *tall, skip=("-z", "+x", "+z")))]


def build_room_kind(name: str, cell: float, label_id, scene_cls, colors: dict):
    """The scene `name` (one of ROOM_KINDS). label_id: generator label -> id; scene_cls: the scenes
    module's Scene; colors: {"wall", "floor", "ceiling"} sRGB."""
    m = Mesher(cell, label_id)
    fl, ce = colors["floor"], colors["ceiling"]
    z0, z1 = 0.0, 2.7
    lo2, hi2 = (0.0, 0.0), (6.0, 5.0)
    scans = np.array([[2.0, 1.6, 1.5], [4.3, 3.4, 1.4]])
    boxes = None
    obstacles = []
    if name == "ceiling_holes_room":
        _ceiling_with_holes(m, lo2, hi2, z1, ce, ((5.2, 6.0, 1.5, 3.5), (0.0, 1.0, 4.0, 5.0), (2.0, 3.5, 0.0, 0.6)))
    elif name == "corridor_room":
        z1, hi2 = 2.5, (9.0, 1.2)
        scans = np.array([[2.5, 0.6, 1.5], [6.0, 0.6, 1.45]])
        m.ceiling("ceiling", lo2, hi2, z1, ce)
    elif name == "pentagon_room":
        m.ceiling("ceiling", lo2, hi2, z1, ce)
        boxes = [Box(np.array([0.0, 0.0, z0]), np.array([6.0, 3.0, z1])),
                 Box(np.array([0.0, 3.0, z0]), np.array([4.0, 5.0, z1]))]
    elif name == "kitchen_room":
        m.ceiling("ceiling", lo2, hi2, z1, ce)
        obstacles = _kitchen_units(m, z1)
        scans = np.array([[2.5, 2.2, 1.5], [4.0, 3.2, 1.45]])
    else:
        raise ValueError(f"unknown room kind {name!r}")
    m.floor("floor", lo2, hi2, z0, fl)
    if name == "pentagon_room":
        pts = [(0.0, 0.0), (6.0, 0.0), (6.0, 3.0), (4.0, 5.0), (0.0, 5.0)]
    else:
        e = outline_edges(lo2, hi2)
        pts = [e[k][0] for k in ("-y", "+x", "+y", "-x")]
    walls = _shell(m, pts, z0, z1)
    lo3, hi3 = np.array([*lo2, z0]), np.array([*hi2, z1])
    sc = scene_cls(name, "matterport3d", m, boxes or [Box(lo3, hi3)],
                   [{"label": REGION_LABEL.get(name, "l"), "lo": lo3, "hi": hi3, "outline": pts}], scans, [0] * len(scans))
    sc.obstacles = obstacles
    sc.walls = walls
    return sc
