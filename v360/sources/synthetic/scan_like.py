"""`scan_like`: a room with the defects of real Matterport3D scans, with analytic truth.

What it has, and why (each one broke a stage on real scans, issue 8):
- the whole building is rotated ROTATION_DEG about z (walls are not axis-aligned) and shifted;
- tripod holes: square holes in the floor mesh under two scan positions (the floor grid is split
  at their edges); the nadir of the "tripod_hole" view looks into one;
- reversed winding on every third triangle (normals from the vertex order point away from the
  side the face is seen from on those faces);
- an unlabelled wall (the -x wall) and an unlabelled ceiling patch (an inset in the ceiling plane);
- furniture standing on the floor, meshed with its bottom faces, which lie in the floor plane;
- the "table" view: a scan position straight above a table, so its nadir sees the table top.

The boxes in the truth (rooms, obstacles) are axis-aligned in the local frame; `Truth.frame` maps
local to world. Surfaces, scan positions and the written files are in the world frame.
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import Box, Inset, Mesher, outline_edges

ROTATION_DEG = 17.0
SHIFT = np.array([0.7, -0.4, 0.05])
ROOM_LO, ROOM_HI = np.array([0.0, 0.0, 0.0]), np.array([6.0, 4.6, 2.7])
TRIPOD_HOLE_M = 0.3
REVERSED_EVERY = 3  # every third triangle has reversed winding
# local scan positions: [general view over a tripod hole, view above the table, view over a tripod hole]
SCANS_LOCAL = np.array([[4.4, 2.3, 1.55], [3.3, 1.2, 1.5], [2.9, 2.9, 1.45]])
HOLE_UNDER = (0, 2)
COLOUR_CELL_M = 0.7


def frame_matrix() -> np.ndarray:
    """float64 (4, 4) local -> world: rotation by ROTATION_DEG about z, then the shift."""
    a = math.radians(ROTATION_DEG)
    m = np.eye(4)
    m[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    m[:3, 3] = SHIFT
    return m


def _transform_mesher(m: Mesher, frame: np.ndarray) -> None:
    """Move every vertex and surface of `m` from the local to the world frame (in place)."""
    rot, t = frame[:3, :3], frame[:3, 3]
    m.v = [p @ rot.T + t for p in m.v]
    for s in m.surfaces:
        s.origin = rot @ s.origin + t
        s.u, s.v, s.normal = rot @ s.u, rot @ s.v, rot @ s.normal


def _reverse_some_windings(m: Mesher, every: int) -> None:
    """Reverse the vertex order of every `every`-th triangle (counted over the whole mesh)."""
    start = 0
    for k, f in enumerate(m.f):
        sel = (start + np.arange(len(f))) % every == 0
        f = f.copy()
        f[sel] = f[sel][:, ::-1]
        m.f[k] = f
        start += len(f)


def build_scan_like(cell: float, label_id, scene_cls, colors: dict):
    """The scan_like scene (Matterport3D format). label_id: generator label -> id; scene_cls: the
    scenes module's Scene; colors: {"wall", "floor", "ceiling"} sRGB."""
    m = Mesher(cell, label_id)
    lo, hi = ROOM_LO, ROOM_HI
    e = outline_edges(lo[:2], hi[:2])
    for side, (p, q) in e.items():
        m.wall(f"wall_{side}", p, q, lo[2], hi[2], colors["wall"], label=None if side == "-x" else "wall")
    h = TRIPOD_HOLE_M / 2
    holes = tuple((x - h, x + h, y - h, y + h) for x, y, _ in SCANS_LOCAL[list(HOLE_UNDER)])
    m.panel("floor", "floor", colors["floor"], (lo[0], lo[1], lo[2]), (hi[0] - lo[0], 0, 0), (0, hi[1] - lo[1], 0),
            holes=holes)
    # ceiling: origin at (lo x, hi y), u = +x, v = -y; the unlabelled patch is an inset at
    # x in [3.3, 4.3], y in [2.8, 3.6]
    patch = Inset("ceiling_patch", None, (225, 225, 215), 3.3, 4.3, hi[1] - 3.6, hi[1] - 2.8)
    m.panel("ceiling", "ceiling", colors["ceiling"], (lo[0], hi[1], hi[2]), (hi[0] - lo[0], 0, 0),
            (0, lo[1] - hi[1], 0), insets=(patch,))
    z0 = lo[2]
    tx, ty, _ = SCANS_LOCAL[1]
    obst = [
        # sofa against the +y wall; bottom face meshed (in the floor plane), back face not
        ("sofa", m.box("sofa_0", "sofa", (60, 100, 60), (2.0, 3.75, z0), (4.2, 4.6, z0 + 0.8), skip=("+y",))),
        # free-standing table right under scan 1, bottom face meshed
        ("table", m.box("table_0", "table", (170, 120, 60), (tx - 0.5, ty - 0.4, z0), (tx + 0.5, ty + 0.4, z0 + 0.75),
                        skip=())),
        # cabinet against the unlabelled wall
        ("cabinet", m.box("cabinet_0", "cabinet", (120, 80, 50), (0.0, 2.6, z0), (0.5, 4.0, z0 + 0.9), skip=("-x",))),
        ("chair", m.box("chair_0", "chair", (140, 40, 40), (5.0, 0.6, z0), (5.5, 1.1, z0 + 0.5), skip=())),
    ]
    frame = frame_matrix()
    _transform_mesher(m, frame)
    _reverse_some_windings(m, REVERSED_EVERY)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ frame[:3, :3].T + frame[:3, 3]
    outline_local = [e[k][0] for k in ("-y", "+x", "+y", "-x")]
    outline = [tuple((frame[:2, :2] @ np.asarray(p, float)) + frame[:2, 3]) for p in outline_local]
    scans = SCANS_LOCAL @ frame[:3, :3].T + frame[:3, 3]
    sc = scene_cls("scan_like", "matterport3d", m, [Box(lo.copy(), hi.copy())],
                   [{"label": "l", "lo": world.min(0), "hi": world.max(0), "outline": outline}], scans, [0, 0, 0])
    sc.obstacles = obst
    sc.walls = [(p, q, lo[2]) for p, q in e.values()]
    sc.frame = frame
    sc.special_views = {"tripod_hole": 2, "table": 1}
    # the textured OBJ triangulates the same surfaces on another grid than the house PLY, as in
    # real Matterport3D data (the label transfer between them is then not face-to-face)
    sc.colour_cell = COLOUR_CELL_M
    return sc
