"""Unit and property tests of edge_scan, bottom_boundary and validity on small arrays."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from v360.conventions import pixel_lon_lat, row_to_theta
from v360.framework.stage import ConfigError
from v360.stages.bottom_boundary import (CEILING_SUPPORT, FLOOR_DISAGREE, FLOOR_SUPPORT, PLANE_OK,
                                         BottomBoundaryParams, fit_view_plane, plane_status_text,
                                         reconstruct_bottom, view_bottom_boundary)
from v360.stages.floor_checks import NO_FLOOR_PLANE, NO_WALL_DEPTH
from v360.stages.edge_scan import (EdgeScanParams, circular_neighbours, edge_scan, unlabelled_walls, reject_outliers,
                                   scan_boundaries)
from v360.stages.validity import ValidityParams, boundary_validity, depth_validity

H, W = 16, 8


def column_map(tops, bottoms, h=H):
    """Ceiling rows [0, top), floor rows [bottom, h), wall between; per column."""
    v = np.arange(h)[:, None]
    lay = np.full((h, len(tops)), 2, np.uint8)
    lay[v < np.asarray(tops)[None]] = 1
    lay[v >= np.asarray(bottoms)[None]] = 3
    return lay


def fractions_from_edges(e_top, e_bot, h):
    """Exact per-pixel ceiling / floor coverage for continuous edges -> (hard layout, fractions (h, w, 5))."""
    v = np.arange(h)[:, None].astype(np.float64)
    fc = np.clip(np.asarray(e_top)[None] - v, 0, 1)
    ff = np.clip(v + 1 - np.asarray(e_bot)[None], 0, 1)
    frac = np.zeros((h, len(e_top), 5), np.float32)
    frac[..., 1] = fc
    frac[..., 3] = ff
    frac[..., 2] = 1 - fc - ff
    lay = np.where(fc > 0.5, 1, np.where(ff > 0.5, 3, 2)).astype(np.uint8)
    return lay, frac


# ----------------------------------------------------------------------------- edge scan
def test_row_edge_transitions():
    lay = column_map([4, 4, 5, 3, 4, 4, 4, 4], [12, 11, 12, 12, 13, 12, 12, 12])
    yt, yb = scan_boundaries(lay)
    assert yt.tolist() == [4, 4, 5, 3, 4, 4, 4, 4]
    assert yb.tolist() == [12, 11, 12, 12, 13, 12, 12, 12]
    out = edge_scan(lay)
    assert all(v.dtype == np.float32 and v.shape == (W,) for k, v in out.items() if k != "boundary_top_status")
    assert out["boundary_top_status"].dtype == np.uint8 and out["boundary_top_status"].shape == (W,)
    np.testing.assert_allclose(out["boundary_top_raw"], row_to_theta(yt, H), rtol=1e-6)
    np.testing.assert_allclose(out["boundary_top"], out["boundary_top_raw"])


def test_empty_columns_are_nan():
    lay = column_map([4] * W, [12] * W)
    lay[:, 0] = 2  # all wall: no ceiling, no floor
    lay[:, 1] = 0  # no surface at all
    lay[:, 2] = np.where(np.arange(H) < 8, 1, 3)  # ceiling straight onto floor: no wall
    lay[6, 3] = 0  # a hole between ceiling and wall is no transition either
    lay[:4, 3] = 1
    lay[4, 3] = 0
    yt, yb = scan_boundaries(lay)
    assert np.isnan(yt[:4]).all() and np.isnan(yb[:3]).all()
    assert yb[3] == 12 and np.isfinite(yt[4:]).all()
    out = edge_scan(lay)
    assert np.isnan(out["boundary_top"][:4]).all()


def test_first_transition_wins_and_evidence():
    lay = column_map([4] * W, [12] * W)
    lay[7:9, 0] = 1  # a second ceiling run lower down (e.g. a soffit)
    unfilled = lay.copy()
    unfilled[:4, 1] = 4  # ceiling of column 1 was filled by the CRF only
    unfilled[:3, 2] = 4  # column 2 keeps one labelled ceiling pixel
    unfilled[12:, 3] = 4  # floor of column 3 filled only
    yt, yb = scan_boundaries(lay, unfilled)
    assert yt[0] == 4
    assert np.isnan(yt[1]) and yt[2] == 4 and np.isnan(yb[3])
    yt0, _ = scan_boundaries(lay, unfilled, params=EdgeScanParams(min_evidence_px=0, local_evidence_rows=0))
    assert yt0[1] == 4


def test_subpixel_from_coverage_and_fallback():
    e_top = np.array([4.3, 4.5, 4.7, 5.0, 3.62, 4.01, 4.99, 4.5])
    e_bot = np.array([11.2, 12.0, 11.9, 12.4, 12.5, 11.51, 12.3, 12.0])
    lay, frac = fractions_from_edges(e_top, e_bot, H)
    yt, yb = scan_boundaries(lay, None, frac)
    np.testing.assert_allclose(yt, e_top, atol=1e-5)
    np.testing.assert_allclose(yb, e_bot, atol=1e-5)
    # an unclean window (an object next to the edge) falls back to the row edge
    frac2 = frac.copy()
    frac2[2, 0, 1], frac2[2, 0, 4] = 0.0, 1.0
    yt2, _ = scan_boundaries(lay, None, frac2)
    assert yt2[0] == 4.0 and np.allclose(yt2[1:], e_top[1:], atol=1e-5)
    # near the image border the window does not fit: row edge
    lay3, frac3 = fractions_from_edges(np.full(W, 1.4), np.full(W, 15.3), H)
    yt3, yb3 = scan_boundaries(lay3, None, frac3)
    assert np.all(yt3 == 1.0) and np.all(yb3 == 15.0)
    # refinement off
    yt4, _ = scan_boundaries(lay, None, frac, EdgeScanParams(subpixel=False))
    assert np.all(yt4 == np.ceil(e_top - 0.5))


def test_mad_rejects_spikes_keeps_steps_and_never_replaces():
    w = 64
    y = 40 + 3 * np.sin(np.linspace(0, 2 * np.pi, w, endpoint=False))
    y[20:30] += 8.0  # a genuine step (an occluding wall), wider than the median window
    y[5] += 6.0  # a spike
    y[0] -= 6.0  # a spike at the seam
    y[40] = np.nan  # no transition
    kept, rejected = reject_outliers(y)
    assert rejected.tolist().count(True) == 2 and rejected[5] and rejected[0]
    assert np.isnan(kept[[0, 5, 40]]).all()
    ok = ~np.isnan(kept)
    assert np.array_equal(kept[ok], y[ok])  # accepted columns keep their own value


def test_circular_neighbours_wrap():
    x = np.arange(10, dtype=float)
    nb = circular_neighbours(x, 3)
    assert sorted(nb[:, 0]) == [1.0, 9.0] and sorted(nb[:, 9]) == [0.0, 8.0]  # the column itself left out
    assert circular_neighbours(x, 1).shape == (0, 10)


def test_mad_beside_void_uses_valid_neighbours_only():
    """Issue 8: beside a run of void columns, the window holds few valid neighbours. Columns that
    cannot be judged are rejected, never kept by default; outliers among valid columns still go."""
    w = 64
    y = np.full(w, 40.0) + 0.01 * np.arange(w)
    y[20:30] = np.nan  # an unlabelled wall: no transition
    y[30] += 30.0  # bad columns right beside the void run
    y[31] += 30.0
    kept, rejected = reject_outliers(y)
    assert rejected[30] and rejected[31]  # too few valid neighbours / outlier: never kept
    assert np.isnan(kept[20:32]).all()
    # column 32 has 31, 30 (bad) and 33..35 as valid neighbours: their median is good, it stays
    assert not rejected[32:].any() and not rejected[:19].any()
    assert rejected[19]  # 3 valid neighbours (16..18): cannot be judged
    # a lone valid column inside a void run cannot be judged
    z = np.full(w, np.nan)
    z[10] = 40.0
    z[11] = 40.0
    assert np.isnan(reject_outliers(z)[0]).all()
    with pytest.raises(ConfigError, match="min_neighbours"):
        EdgeScanParams(min_neighbours=7)


def test_transition_needs_its_own_evidence():
    """A ceiling->wall transition whose wall rows were all filled by the CRF (an unlabelled wall)
    has no evidence of its own: NaN, even with pre-fill ceiling above."""
    h, w = 32, 8
    lay = np.full((h, w), 2, np.uint8)
    lay[:10] = 1
    lay[24:] = 3
    unf = lay.copy()
    unf[10:24, 3:5] = 4  # unlabelled wall in columns 3, 4 (the fill made it wall)
    yt, _ = scan_boundaries(lay, unf, None, EdgeScanParams(subpixel=False))
    assert np.isnan(yt[3:5]).all() and (yt[[0, 1, 2, 5, 6, 7]] == 10).all()
    yt, _ = scan_boundaries(lay, unf, None, EdgeScanParams(subpixel=False, local_evidence_rows=0))
    assert (yt == 10).all()
    # an unlabelled face with a vertical-surface normal right at the transition is evidence...
    ml = np.full((h, w, 2), 1, np.int32)
    ml[10:24, 3:5, 0] = -1
    mc = np.zeros((h, w, 2), np.float32)
    mc[..., 0] = 1.0
    nrm = np.zeros((h, w, 3), np.float32)
    nrm[..., 0] = 1.0
    wl = unlabelled_walls(ml, mc, nrm, 0.1)
    assert wl[10:24, 3:5].all() and wl.sum() == 28
    yt, _ = scan_boundaries(lay, unf, None, EdgeScanParams(subpixel=False), wl)
    assert (yt == 10).all()
    # ... but not when it faces up or down (a table top), nor a labelled furniture front
    nrm[10:24, 3:5] = (0.0, 0.0, 1.0)
    assert not unlabelled_walls(ml, mc, nrm, 0.1)[10:24, 3:5].any()
    ml[10:24, 3:5, 0] = 7
    nrm[..., :] = (1.0, 0.0, 0.0)
    assert not unlabelled_walls(ml, mc, nrm, 0.1).any()
    unf[10:12, 3:5] = 2  # labelled wall right below the ceiling: evidence again
    yt, _ = scan_boundaries(lay, unf, None, EdgeScanParams(subpixel=False))
    assert (yt == 10).all()


def test_edge_scan_params_checked():
    with pytest.raises(ConfigError, match="median_window"):
        EdgeScanParams(median_window=4)
    with pytest.raises(ConfigError, match="edge_scan.mad_threshold"):
        EdgeScanParams(mad_threshold=0)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 24).flatmap(lambda w: st.tuples(
    hnp.arrays(np.float64, w, elements=st.floats(4.6, 27.4)),
    hnp.arrays(np.float64, w, elements=st.floats(36.6, 59.4)),
    st.integers(0, w - 1))))
def test_scan_properties(data):
    e_top, e_bot, shift = data
    h = 64
    lay, frac = fractions_from_edges(e_top, e_bot, h)
    # exact sub-pixel edges where the coverage is clean
    yt, yb = scan_boundaries(lay, lay, frac)
    np.testing.assert_allclose(yt, e_top, atol=1e-4)
    np.testing.assert_allclose(yb, e_bot, atol=1e-4)
    # hard edges: integer row edges within half a pixel
    ht, hb = scan_boundaries(lay)
    assert np.all(np.abs(ht - e_top) <= 0.5 + 1e-9) and np.all(np.abs(hb - e_bot) <= 0.5 + 1e-9)
    assert np.all(ht == np.round(ht))
    # rolling the columns commutes with the scan and the circular filter
    rt, rb = scan_boundaries(np.roll(lay, shift, 1), None, np.roll(frac, shift, 1))
    np.testing.assert_allclose(rt, np.roll(yt, shift), atol=1e-6)
    k1, _ = reject_outliers(yt)
    k2, _ = reject_outliers(np.roll(yt, shift))
    np.testing.assert_array_equal(np.isnan(k2), np.isnan(np.roll(k1, shift)))
    # upside down with ceiling and floor swapped: top and bottom swap
    flipped = np.where(lay == 1, 3, np.where(lay == 3, 1, lay))[::-1].astype(np.uint8)
    ff = frac[::-1][..., [0, 3, 2, 1, 4]]
    ft, fb = scan_boundaries(flipped, None, ff)
    np.testing.assert_allclose(ft, h - yb, atol=1e-6)
    np.testing.assert_allclose(fb, h - yt, atol=1e-6)
    # the filter only removes: every kept value is the raw value
    ok = np.isfinite(k1)
    assert np.array_equal(k1[ok], yt[ok])


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.uint8, (12, 6), elements=st.sampled_from([0, 1, 2, 3])))
def test_scan_any_map(lay):
    yt, yb = scan_boundaries(lay)
    for u in range(lay.shape[1]):
        col = lay[:, u]
        pairs = [v for v in range(11) if col[v] == 1 and col[v + 1] == 2]
        assert (np.isnan(yt[u]) and not pairs) or yt[u] == pairs[0] + 1
        pairs = [v for v in range(11, 0, -1) if col[v] == 3 and col[v - 1] == 2]
        assert (np.isnan(yb[u]) and not pairs) or yb[u] == pairs[0]


# ----------------------------------------------------------------------------- bottom boundary
@settings(max_examples=100, deadline=None)
@given(st.floats(0.2, 5.0), st.floats(0.2, 5.0), hnp.arrays(np.float64, 7, elements=st.floats(0.05, 40.0)))
def test_reconstruction_exact(hc, hf, r):
    top = np.arctan2(r, hc)
    bottom = reconstruct_bottom(top, hc, hf)
    np.testing.assert_allclose(bottom, np.pi - np.arctan2(r, hf), rtol=0, atol=1e-12)


def test_reconstruction_invalid_inputs():
    t = np.array([0.5, np.nan, 0.0, np.pi / 2, 2.0])
    b = reconstruct_bottom(t, 1.2, 1.4)
    assert np.isfinite(b[0]) and np.isnan(b[1:]).all()
    assert np.isnan(reconstruct_bottom(t, np.nan, 1.4)).all()
    assert np.isnan(reconstruct_bottom(t, 1.2, 0.0)).all()


def plane_view(h=32, w=64, zc=1.3, zf=-1.5, rig=None):
    """Depth of an infinite floor / ceiling pair seen by the 4 rig cameras, with pre-fill layout
    and normals: depth (4, H, W), layout (4, H, W), normal (4, H, W, 3), rig (4, 3)."""
    from v360.conventions import rig_offsets

    rig = rig_offsets(0.26) if rig is None else rig
    _, lat = pixel_lon_lat(h, w)
    s = np.sin(lat)[:, None] * np.ones((1, w))
    depth = np.stack([np.where(s > 0, (zc - r[2]) / np.where(s > 0, s, 1), (r[2] - zf) / np.where(s < 0, -s, 1))
                      for r in rig]).astype(np.float32)
    layout = np.broadcast_to(np.where(s > 0, 1, 3).astype(np.uint8), depth.shape).copy()
    normal = np.zeros(depth.shape + (3,), np.float32)
    normal[..., 2] = np.where(s > 0, -1, 1)
    return depth, layout, normal, rig


def test_plane_heights_from_the_whole_panorama():
    depth, layout, normal, rig = plane_view()
    z, sup, spread, enough, agree = fit_view_plane(depth, layout, normal, rig, False)
    assert z == pytest.approx(-1.5, abs=1e-6) and sup == pytest.approx(1.0) and spread < 1e-6 and enough and agree
    z, *_ = fit_view_plane(depth, layout, normal, rig, True)
    assert z == pytest.approx(1.3, abs=1e-6)
    d = depth.copy()
    d[:, -8:, :] = 0.0  # a tripod hole: no floor near the nadir at all
    lay = layout.copy()
    lay[:, 18:22, :] = 4  # a table top near the nadir is not floor before the fill
    d[:, 22:24, :] = np.nan
    top = np.full((4, 64), 0.7, np.float32)
    bottom, fit, status, col, level, _ = view_bottom_boundary(top, d, lay, normal, rig)
    assert status == PLANE_OK
    np.testing.assert_allclose(fit[:, 0], 1.3 - rig[:, 2], atol=1e-5)
    np.testing.assert_allclose(fit[:, 1], rig[:, 2] + 1.5, atol=1e-5)
    # planes without walls: no column has a wall to measure, so none is reconstructed
    assert (col == NO_WALL_DEPTH).all() and np.isnan(bottom).all()
    assert np.isnan(level[:, [2, 4]]).all()  # one floor level, one ceiling level
    # objects at another height labelled floor (a rug on a step): the mode ignores them
    d2 = depth.copy()
    d2[:, 17:20, :] *= 0.8
    d2[:, 20, :5] = 1e8  # absurd depths do not blow up the histogram
    z, *_ = fit_view_plane(d2, layout, normal, rig, False)
    assert z == pytest.approx(-1.5, abs=1e-6)
    n = normal.copy()
    n[:, 16:] = (1, 0, 0)  # geometry says vertical surfaces
    assert fit_view_plane(depth, layout, n, rig, False)[3] is False
    assert fit_view_plane(depth, layout, n, rig, False, BottomBoundaryParams(min_normal_z=0.0))[3]


def test_plane_support_and_disagreement_invalidate_the_view():
    depth, layout, normal, rig = plane_view()
    top = np.full((4, 64), 0.7, np.float32)
    lay = layout.copy()
    lay[:, 16:] = 4  # the floor is all "other" but half a row per camera: 32 of 1024 pixels
    lay[:, 31, :32] = 3
    bottom, fit, status, col, *_ = view_bottom_boundary(top, depth, lay, normal, rig)
    assert status == FLOOR_SUPPORT and (col == NO_FLOOR_PLANE).all() and np.isnan(bottom).all() and np.isnan(fit[:, 1]).all()
    np.testing.assert_allclose(fit[:, 0], 1.3 - rig[:, 2], atol=1e-5)  # the ceiling plane itself was fine
    assert plane_status_text(status, fit[0]) == "floor_height: 3% support"
    # one camera's depth is off (wrong rig offsets, a bad depth pass): the cameras disagree
    d = depth.copy()
    _, lat = pixel_lon_lat(32, 64)
    d[2, 16:] += (0.31 / np.abs(np.sin(lat[16:])))[:, None]
    bottom, fit, status, *_ = view_bottom_boundary(top, d, layout, normal, rig)
    assert status == FLOOR_DISAGREE and np.isnan(bottom).all()
    assert plane_status_text(status, fit[0]) == "floor_height: cameras disagree by 0.31 m"
    lay = layout.copy()
    lay[:, :16] = 4  # no ceiling labels
    assert view_bottom_boundary(top, depth, lay, normal, rig)[2] == CEILING_SUPPORT


# ----------------------------------------------------------------------------- validity
def test_depth_validity():
    d = np.array([[np.nan, np.inf, -1.0, 0.0], [0.05, 0.1, 49.0, 60.0]], np.float32)
    assert depth_validity(d).tolist() == [[False] * 4, [False, True, True, False]]
    assert depth_validity(d, ValidityParams(min_depth_m=0.0, max_depth_m=100.0)).tolist()[1] == [True] * 4
    with pytest.raises(ConfigError, match="validity.max_depth_m"):
        ValidityParams(min_depth_m=5.0, max_depth_m=1.0)


def test_boundary_validity_and_summary():
    top = np.array([0.8, 0.9, np.nan, 1.0, 1.7, 0.7], np.float32)
    bot = np.array([2.3, np.nan, 2.2, 1.2, 2.0, 2.4], np.float32)
    v = boundary_validity(top, bot)
    assert v["boundary_top_valid"].tolist() == [True, True, False, True, False, True]
    assert v["boundary_bottom_valid"].tolist() == [True, False, False, False, False, True]
    assert v["valid_top_fraction"].dtype == np.float32 and v["valid_top_fraction"] == pytest.approx(4 / 6)
    assert v["valid_bottom_fraction"] == pytest.approx(2 / 6)
    assert not v["layout_usable"]
    assert boundary_validity(top, bot, ValidityParams(min_valid_fraction=0.3))["layout_usable"]
    none = boundary_validity(np.full(4, np.nan, np.float32), np.full(4, np.nan, np.float32),
                             ValidityParams(min_valid_fraction=0.0))
    assert not none["layout_usable"] and none["valid_top_fraction"] == 0


def test_thin_object_filled_as_ceiling_never_moves_the_top():
    """Issue 25: a rail 5-15 cm under the ceiling, 10 cm out from the wall, filled as ceiling (its
    underside faces down), hides the ceiling line. Without depth the top lands on the rail's lower
    edge; with depth its pixels continue neither the ceiling nor the wall, and the gap is bridged
    at the line where the ceiling and the wall seen either side meet (exact here), or left NaN
    when wider than max_gap_rows."""
    h, w = 128, 8
    _, lat = pixel_lon_lat(h, w)
    t = np.tan(lat)
    depth = np.where(t > 0.5, 1.0 / np.sin(np.maximum(lat, 1e-3)), 2.0 / np.cos(lat))  # ceiling z = 1, wall r = 2
    lay = np.where(t > 0.5, 1, 2).astype(np.uint8)
    rail = (1.9 * t > 0.85) & (1.9 * t <= 0.95) & (t <= 0.5)  # its front at r = 1.9, under the ceiling line
    assert 1 <= rail.sum() <= 2
    depth = np.where(rail, 1.9 / np.cos(lat), depth)
    filled = np.where(rail, 1, lay).astype(np.uint8)  # the CRF fills it as ceiling
    unfilled = np.where(rail, 4, lay).astype(np.uint8)
    D, L, U = (np.repeat(a[:, None], w, axis=1) for a in (depth, filled, unfilled))
    truth_y = (np.pi / 2 - np.arctan(0.5)) * h / np.pi
    moved, _ = scan_boundaries(L, U)  # no depth: no continuity test
    assert np.all(moved - truth_y > 0.8)  # the rail's lower edge
    kept, _ = scan_boundaries(L, U, depth=D)
    np.testing.assert_allclose(kept, truth_y, atol=1e-6)
    none, _ = scan_boundaries(L, U, params=EdgeScanParams(max_gap_rows=0), depth=D)
    assert np.all(np.isnan(none))


def _wall_column_panorama(h: int, wall_rho: float, wall_normal, ceiling_z: float = 1.1):
    """A panorama whose every column sees a ceiling at ceiling_z above the camera down to its corner
    with a vertical wall at plan distance wall_rho (the wall's pixels carry wall_normal): layout,
    depth and normals as the render gives them. Returns (layout, depth, normal, y_top)."""
    w = 2 * h
    _, lat = pixel_lon_lat(h, w)
    y_top = h * np.arctan2(wall_rho, ceiling_z) / np.pi
    rows = np.arange(h)[:, None] + 0.5
    ceiling = np.broadcast_to(rows < y_top, (h, w))
    lay = np.where(ceiling, 1, 2).astype(np.uint8)
    sin_lat = np.sin(lat)[:, None]
    depth = np.where(ceiling, ceiling_z / np.maximum(sin_lat, 1e-9), wall_rho / np.cos(lat)[:, None])
    normal = np.zeros((h, w, 3), np.float32)
    normal[ceiling] = (0, 0, -1)
    normal[~ceiling] = wall_normal
    return lay, depth.astype(np.float32), normal, np.full(w, y_top)


def test_top_on_a_wall_grazing_past_the_camera_is_not_placeable():
    """A top boundary is kept only where a wall 1 cm off its plane would move it by at most
    max_offset_shift_px (edge_scan's placement test): a wall facing the column 2 m away is kept
    (shift ~0.2 rows), the same wall seen at 3 degrees (a beam's face 4 cm beside the camera), or a
    face labelled wall that faces down (a beam's underside), is refused with status 3."""
    from v360.stages.edge_scan import TOP_KEPT, TOP_UNPLACEABLE, top_offset_shift

    h = 64
    lon, _ = pixel_lon_lat(h, 2 * h)
    p = EdgeScanParams()
    for normal, rho, want in (("facing", 2.0, TOP_KEPT), ("grazing", 0.8, TOP_UNPLACEABLE),
                              ("down", 0.8, TOP_UNPLACEABLE)):
        cols = {"facing": None, "grazing": 0.05, "down": None}[normal]
        lay, depth, nrm, y_top = _wall_column_panorama(h, rho, (0.0, 0.0, 0.0))
        wall = lay == 2
        if normal == "down":
            nrm[wall] = (0.0, 0.0, -1.0)
        else:
            # per column: the wall's horizontal normal against the column's direction (cos = 1
            # facing, 0.05 grazing)
            c = 1.0 if cols is None else cols
            d = np.stack([np.sin(lon), np.cos(lon)], 1)
            side = np.stack([d[:, 1], -d[:, 0]], 1)
            n_h = -(c * d + np.sqrt(1 - c * c) * side)
            nrm[..., 0] = np.where(wall, n_h[None, :, 0], nrm[..., 0])
            nrm[..., 1] = np.where(wall, n_h[None, :, 1], nrm[..., 1])
        shift = top_offset_shift(y_top, lay, depth, nrm, None, p)
        out = edge_scan(lay, lay, None, p, None, depth, nrm)
        assert np.all(out["boundary_top_status"] == want), (normal, np.unique(out["boundary_top_status"]))
        assert np.isfinite(out["boundary_top"]).all() == (want == TOP_KEPT), normal
        assert np.isfinite(out["boundary_top_raw"]).all(), normal  # the raw scan keeps it
        if normal == "facing":
            assert shift.max() < 0.3
        # without normals there is no placement test
        assert np.isfinite(edge_scan(lay, lay, None, p, None, depth)["boundary_top"]).all()


def test_top_not_taken_below_a_hole_that_may_hide_the_first_line():
    """Issue 25 (the fused stairwell): a column whose shaft ceiling meets its shaft wall in a scan
    hole (ceiling, unseen rows, wall, then the lower ceiling and the room wall) has no top: the
    first ceiling-wall line is the top boundary, and it may lie in the hole; the lower line is not
    taken (status 4). Without the hole the first line is the top; a wall at the zenith row (a
    beam's underside overhead) is no hidden line."""
    from v360.stages.edge_scan import TOP_HIDDEN, TOP_KEPT, first_line_hidden

    h, w = 32, 16
    shaft = np.array([1] * 5 + [2] * 6 + [1] * 8 + [2] * 13, np.uint8)  # first line below row 4
    holed = shaft.copy()
    holed[5] = 0  # the shaft's top corner not scanned
    beam = np.array([2] * 3 + [1] * 12 + [2] * 17, np.uint8)  # beam underside at the zenith
    for col, want_row, want in ((shaft, 5, TOP_KEPT), (holed, None, TOP_HIDDEN), (beam, 15, TOP_KEPT)):
        lay = np.repeat(col[:, None], w, axis=1)
        out = edge_scan(lay, lay, None, EdgeScanParams(min_neighbours=1))
        assert np.all(out["boundary_top_status"] == want), (want, np.unique(out["boundary_top_status"]))
        if want_row is None:
            assert np.isnan(out["boundary_top"]).all()
            assert np.isfinite(out["boundary_top_raw"]).all()  # the raw scan found the lower line
            assert first_line_hidden(lay, np.full(w, 19.0)).all()
        else:
            np.testing.assert_allclose(out["boundary_top"], row_to_theta(np.full(w, float(want_row)), h), atol=1e-6)


def test_pure_pixels_ignore_sub_rays_that_hit_nothing():
    """Issue 25: a pixel of a far fused wall with pinholes (rank 0 wall covering 0.6-0.95 of it,
    the rest hitting nothing) is wholly that wall's: pure; two labels in a pixel (an object's side
    edge) are not; a pixel that sees nothing is not."""
    from v360.stages.bottom_boundary import pure_pixels

    mc = np.zeros((4, 3), np.float32)
    mc[0] = (1.0, 0.0, 0.0)
    mc[1] = (0.6, 0.0, 0.0)  # pinholes
    mc[2] = (0.9, 0.1, 0.0)  # a second surface
    assert pure_pixels(mc).tolist() == [True, True, False, False]
