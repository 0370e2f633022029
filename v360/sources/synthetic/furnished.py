"""`bedroom`: a furnished bedroom (issue 25), in the Matterport3D format, with analytic truth.

A 5.0 x 4.2 x 2.6 m room with what makes a fused scan hard: a bed and a wardrobe flush against
walls (they hide the floor line), a table on four legs (the floor under it is seen only at a
grazing angle, so a fused scan has a hole there), a sofa with a back standing off the wall (the
floor behind it is seen by few sensors), a nightstand and a picture decal. Every piece is an
outward box; bottoms are not meshed (they lie on the floor). The room shell is a plain box, so
the truth boundaries are those of the box wherever nothing stands in front.
"""
from __future__ import annotations

import numpy as np

from .geometry import Box, Mesher, outline_edges

ROOM_LO, ROOM_HI = np.array([0.0, 0.0, 0.0]), np.array([5.0, 4.2, 2.6])
WALL_COLORS = {"-y": (205, 200, 185), "+x": (190, 205, 185), "+y": (185, 195, 210), "-x": (210, 190, 195)}
# scan positions: one between the bed and the table, one by the sofa
SCANS = np.array([[2.1, 1.5, 1.5], [3.7, 2.6, 1.45]])


def build_bedroom(cell: float, label_id, scene_cls, colors: dict):
    """The bedroom scene. label_id: generator label -> id; scene_cls: the scenes module's Scene;
    colors: {"wall", "floor", "ceiling"} sRGB."""
    m = Mesher(cell, label_id)
    lo, hi = ROOM_LO, ROOM_HI
    e = outline_edges(lo[:2], hi[:2])
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, lo[2], hi[2], WALL_COLORS[side])
    m.floor("floor", lo[:2], hi[:2], lo[2], colors["floor"])
    m.ceiling("ceiling", lo[:2], hi[:2], hi[2], colors["ceiling"])
    z = lo[2]
    obst = [
        # bed: head against the +y wall
        ("bed", m.box("bed_0", "bed", (200, 200, 230), (1.4, 2.2, z), (3.0, 4.2, z + 0.55), skip=("-z", "+y"))),
        ("nightstand", m.box("nightstand_0", "nightstand", (130, 90, 60), (3.1, 3.75, z), (3.55, 4.2, z + 0.5),
                             skip=("-z", "+y"))),
        # wardrobe against the -x wall, up to 0.4 m under the ceiling
        ("wardrobe", m.box("wardrobe_0", "wardrobe", (150, 110, 80), (0.0, 1.2, z), (0.6, 3.2, z + 2.2),
                           skip=("-z", "-x"))),
        # sofa: seat and back, 0.1 m off the +x wall
        ("sofa", m.box("sofa_0", "sofa", (70, 110, 90), (4.1, 0.5, z), (4.8, 2.3, z + 0.45), skip=("-z",))),
        ("sofa", m.box("sofa_1", "sofa", (70, 110, 90), (4.6, 0.5, z + 0.45), (4.8, 2.3, z + 0.9), skip=("-z",))),
    ]
    # table: a top on four legs, free-standing
    t0, t1, top = np.array([2.6, 0.35]), np.array([3.8, 1.0]), 0.74
    obst.append(("table", m.box("table_0", "table", (170, 120, 60), (*t0, z + top - 0.04), (*t1, z + top),
                                skip=())))
    leg = 0.05
    for k, (x, y) in enumerate(((t0[0], t0[1]), (t1[0] - leg, t0[1]), (t0[0], t1[1] - leg),
                                (t1[0] - leg, t1[1] - leg))):
        obst.append(("table", m.box(f"table_leg_{k}", "table", (150, 100, 50), (x, y, z),
                                    (x + leg, y + leg, z + top - 0.04), skip=("-z", "+z"))))
    m.decal("picture_0", "picture", (200, 60, 160), *e["-y"], 1.0, 2.2, 1.3, 1.9)
    sc = scene_cls("bedroom", "matterport3d", m, [Box(lo.copy(), hi.copy())],
                   [{"label": "s", "lo": lo, "hi": hi, "outline": [e[k][0] for k in ("-y", "+x", "+y", "-x")]}],
                   SCANS.copy(), [0] * len(SCANS))
    sc.obstacles = obst
    sc.walls = [(p, q, lo[2]) for p, q in e.values()]
    return sc
