"""Wall corners (v360.layout.corners) on analytic Manhattan rooms, against the analytic corners.

The panoramas come from tests/helpers/analytic.py (exact ray casting), the boundaries from the product's
layout stages (run_layout_stages), so "v360's boundaries" are the real stage outputs.
"""
import numpy as np
import pytest

from helpers import analytic as A
from v360.layout.corners import CornerError, corners_to_boundaries, wall_corners

H = 256
W = 2 * H


def _analytic_corners(plan_points, cam, scene):
    """Continuous column x, theta_top, theta_bottom of vertical edges at plan points (k, 2), sorted by x."""
    rel = np.asarray(plan_points, float) - cam[:2]
    lon = np.arctan2(rel[:, 0], rel[:, 1])
    x = (lon / (2 * np.pi) + 0.5) * W
    r = np.hypot(rel[:, 0], rel[:, 1])
    tt = np.arctan2(r, scene.ceiling_z - cam[2])
    tb = np.pi - np.arctan2(r, cam[2] - scene.floor_z)
    o = np.argsort(x)
    return x[o], tt[o], tb[o]


def _views(scene, scan):
    arr = A.render_rig(scene, scan, height=H, ss=2, ranks=4)
    A.run_layout_stages(arr)
    return arr, A.rig_cameras(scan)


def _check(scene, scan, polygon):
    arr, cams = _views(scene, scan)
    for c, cam in enumerate(cams):
        t, b = arr["boundary_top"][0, c], arr["boundary_bottom"][0, c]
        tv, bv = arr["boundary_top_valid"][0, c], arr["boundary_bottom_valid"][0, c]
        wc = wall_corners(t, b, arr["normal"][0, c], tv, bv)
        x, tt, tb = _analytic_corners(polygon, cam, scene)
        assert len(wc) == len(x), f"camera {c}: {len(wc)} corners, expected {len(x)}"
        assert not wc.occlusion.any()
        dx = (wc.x - x + W / 2) % W - W / 2
        assert np.abs(dx).max() < 1.0, f"camera {c}: column error {dx}"
        assert np.abs(wc.theta_top - tt).max() * H / np.pi < 1.0
        assert np.abs(wc.theta_bottom - tb).max() * H / np.pi < 1.0
        # corners back to 1D boundaries agree with v360's boundaries on valid columns
        ct, cb = corners_to_boundaries(wc, W)
        assert np.abs(ct - t)[tv].max() * H / np.pi < 1.0
        assert np.abs(cb - b)[bv].max() * H / np.pi < 1.0


def test_box_room_corners():
    scene, scan = A.box_room()
    _check(scene, scan, [(0, 0), (5, 0), (5, 4), (0, 4)])


def test_l_room_corners():
    scene, scan = A.l_room()
    walls_only = A.Scene(rooms=scene.rooms)
    _check(walls_only, scan, [(0, 0), (6, 0), (6, 3), (3, 3), (3, 6.5), (0, 6.5)])


def test_l_room_column_gives_occlusion_pairs():
    """The free-standing column: its two occluding edges each give a pair of corners at one column
    (near column face end, far wall start), its visible corner one ordinary corner. The column hides
    the room corner (6, 0) from the centre camera, so 5 room corners + 1 + 2 pairs."""
    scene, scan = A.l_room()
    arr, cams = _views(scene, scan)
    cam = cams[0]
    wc = wall_corners(arr["boundary_top"][0, 0], arr["boundary_bottom"][0, 0], arr["normal"][0, 0],
                      arr["boundary_top_valid"][0, 0], arr["boundary_bottom_valid"][0, 0])
    assert len(wc) == 5 + 1 + 2 * 2
    assert wc.occlusion.sum() == 4
    # the occluding edges (3.8, 1.1) and (4.2, 1.5) and the corner (3.8, 1.5) of the column
    x, tt, _ = _analytic_corners([(3.8, 1.1), (3.8, 1.5), (4.2, 1.5)], cam, scene)
    for xi, ti in zip(x, tt):
        d = np.abs((wc.x - xi + W / 2) % W - W / 2)
        assert d.min() < 1.0
        near = np.nonzero(d < 1.0)[0]
        assert np.abs(wc.theta_top[near] - ti).min() * H / np.pi < 1.0


def test_not_manhattan_is_refused():
    scene, scan = A.box_room()
    arr, _ = _views(scene, scan)
    normal = arr["normal"][0, 0].copy()
    lon = np.linspace(0, 6 * np.pi, W)  # walls turning everywhere
    normal[..., 0] = np.where(np.abs(normal[..., 2]) < 0.5, np.cos(lon)[None], normal[..., 0])
    normal[..., 1] = np.where(np.abs(normal[..., 2]) < 0.5, np.sin(lon)[None], normal[..., 1])
    with pytest.raises(CornerError, match="not a Manhattan room"):
        wall_corners(arr["boundary_top"][0, 0], arr["boundary_bottom"][0, 0], normal)


def test_l_room_seen_from_a_wing_gives_a_parallel_occlusion_pair():
    """From the north wing the reflex corner (3, 3) hides part of the east wing: the near wall x = 3
    ends there and the far wall x = 6 (same orientation) continues behind it: one occlusion pair."""
    scene, _ = A.l_room()
    walls_only = A.Scene(rooms=scene.rooms)
    scan = np.array([1.2, 4.5, 1.5])
    arr, cams = _views(walls_only, scan)
    cam = cams[0]
    t, b = arr["boundary_top"][0, 0], arr["boundary_bottom"][0, 0]
    tv, bv = arr["boundary_top_valid"][0, 0], arr["boundary_bottom_valid"][0, 0]
    wc = wall_corners(t, b, arr["normal"][0, 0], tv, bv)
    assert len(wc) == 6 and wc.occlusion.sum() == 2
    x, tt, tb = _analytic_corners([(6, 0), (0, 0), (0, 6.5), (3, 6.5)], cam, walls_only)
    assert np.abs(wc.x[~wc.occlusion] - x).max() < 1.0
    assert np.abs(wc.theta_top[~wc.occlusion] - tt).max() * H / np.pi < 1.0
    assert np.abs(wc.theta_bottom[~wc.occlusion] - tb).max() * H / np.pi < 1.0
    xo, tto, _ = _analytic_corners([(3, 3)], cam, walls_only)
    pair = np.nonzero(wc.occlusion)[0]
    assert wc.x[pair[0]] == wc.x[pair[1]] and abs(wc.x[pair[0]] - xo[0]) < 1.0
    assert abs(wc.theta_top[pair[0]] - tto[0]) * H / np.pi < 1.0  # the near wall's end is the reflex corner
    ct, cb = corners_to_boundaries(wc, W)
    assert np.abs(ct - t)[tv].max() * H / np.pi < 1.0
    assert np.abs(cb - b)[bv].max() * H / np.pi < 1.0
