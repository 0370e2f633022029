"""Golden tests of the six label/layout stages against analytic truth (issue 4).

Analytic Manhattan rooms (tests/helpers/analytic.py) are rendered for the 4 rig cameras and pushed
through the stage wrappers (matte_labels -> label_remap -> crf -> edge_scan -> bottom_boundary
-> validity) with an in-memory TaskContext. Boundaries are compared in rows of the 256-row
panorama against the exact floor-plan boundaries.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from helpers.analytic import (MP3D, S2D3D, Box, analytic_boundaries, box_room, furniture_room, l_room, render,
                      render_rig, rig_cameras, run_layout_stages)
from v360.conventions import CAMERAS, theta_to_row
from v360.conventions import rig_offsets
from v360.stages.bottom_boundary import PURE_COVERAGE, BottomBoundaryParams, pure_pixels, view_bottom_boundary
from v360.stages.crf import CrfParams, normal_layout_class
from v360.stages.floor_checks import SOURCE_SEEN
from v360.stages.validity import bottom_reason_text

H = 256
FURNITURE = (MP3D["cabinet"], MP3D["table"], MP3D["couch"])
DECALS = (MP3D["picture"], MP3D["window"], MP3D["light"])


def rmse_px(theta, truth):
    d = theta_to_row(np.asarray(theta, np.float64), H) - theta_to_row(truth, H)
    return float(np.sqrt(np.nanmean(d ** 2)))


def truth_layout(label, scene):
    """Pixel-centre source labels of a structure-only render -> layout ids."""
    return np.select([label == scene.ceiling_label, label == scene.wall_label, label == scene.floor_label,
                      label == MP3D["column"]], [1, 2, 3, 2], 0).astype(np.uint8)


def truths(scene, scan):
    return [analytic_boundaries(scene, cam, 2 * H) for cam in rig_cameras(scan)]


@pytest.fixture(scope="module")
def box():
    scene, scan = box_room()
    arrays = render_rig(scene, scan)
    warnings = run_layout_stages(arrays)
    return scene, scan, arrays, warnings


@pytest.fixture(scope="module")
def furniture():
    scene, scan = furniture_room()
    arrays = render_rig(scene, scan)
    warnings = run_layout_stages(arrays)
    plain = render_rig(scene.structure_only(), scan)["label"]
    return scene, scan, arrays, warnings, plain


REPORT: dict[str, float] = {}


def test_box_room_semantic_exact_away_from_edges(box):
    scene, _, a, _ = box
    label = a["label"]  # pixel-centre analytic labels
    expect = np.select([label == scene.wall_label, label == scene.floor_label, label == scene.ceiling_label], [1, 2, 3], 0)
    edge = np.zeros(label.shape, bool)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            edge |= np.roll(np.roll(label, du, axis=-1), dv, axis=-2) != label
    assert np.array_equal(a["semantic"][~edge], expect[~edge])
    assert (a["semantic"] == expect).mean() > 0.995
    assert np.array_equal(a["nyu40"][~edge], np.select([expect == 1, expect == 2, expect == 3], [1, 2, 22], 0)[~edge])
    assert np.all(a["matte_confidence"][~edge] == 1.0)


def test_box_room_crf_leaves_clean_room_unchanged(box):
    _, _, a, _ = box
    assert np.array_equal(a["layout"], a["layout_unfilled"])
    assert set(np.unique(a["layout"])) == {1, 2, 3}
    # even when the CRF may relabel known pixels, a clean room stays as it is
    from v360.stages.crf import fill_layout
    for c in range(4):
        out = fill_layout(a["layout_unfilled"][0, c], a["normal"][0, c], CrfParams(keep_known=False))
        changed = (out != a["layout_unfilled"][0, c]).mean()
        assert changed < 0.002, changed


def test_box_room_boundaries_all_cameras(box):
    scene, scan, a, warnings = box
    for c, (tt, tb) in enumerate(truths(scene, scan)):
        top = rmse_px(a["boundary_top"][0, c], tt)
        bot = rmse_px(a["boundary_bottom"][0, c], tb)
        REPORT[f"box {CAMERAS[c]} top"], REPORT[f"box {CAMERAS[c]} bottom"] = top, bot
        assert top <= 0.35, (CAMERAS[c], top)
        assert bot <= 0.5, (CAMERAS[c], bot)
        assert rmse_px(a["boundary_bottom_raw"][0, c], tb) <= 0.35
    assert a["boundary_top_valid"].all() and a["boundary_bottom_valid"].all()
    assert a["layout_usable"].all()
    assert np.all(a["valid_top_fraction"] == 1.0) and np.all(a["valid_bottom_fraction"] == 1.0)
    assert a["depth_valid"].all()
    assert warnings == []


def test_reconstruction_exact_for_all_rig_heights(box):
    """Analytic top boundary + analytic depth -> analytic floor boundary within 0.01 px."""
    scene, scan, a, _ = box
    for c, (tt, tb) in enumerate(truths(scene, scan)):
        tops = np.stack([tt] * 4)
        bbs, fit, status, col, *_ = view_bottom_boundary(tops, a["depth"][0], a["layout_unfilled"][0], a["normal"][0],
                                                        rig_offsets(0.26), boundary_bottom_raw=a["boundary_bottom_raw"][0])
        assert status == 0 and (col[c] == 0).all()
        bb, hc, hf = bbs[c], fit[c, 0], fit[c, 1]
        cam = rig_cameras(scan)[c]
        assert abs(hc - (scene.ceiling_z - cam[2])) < 1e-5 and abs(hf - (cam[2] - scene.floor_z)) < 1e-5
        err = np.abs(theta_to_row(bb, H) - theta_to_row(tb, H))
        assert np.all(np.isfinite(err)) and err.max() < 0.01, (CAMERAS[c], err.max())


def test_furniture_room(furniture):
    scene, scan, a, warnings, plain = furniture
    for c, (tt, tb) in enumerate(truths(scene, scan)):
        lab = a["label"][0, c]
        layout = a["layout"][0, c]
        truth = truth_layout(plain[0, c], scene)
        # furniture hides at least half of the floor-wall boundary
        row = np.clip(np.floor(theta_to_row(tb, H) - 0.5).astype(int), 0, H - 1)
        cols = np.arange(2 * H)
        hidden = np.isin(lab[row, cols], FURNITURE) | np.isin(lab[np.minimum(row + 1, H - 1), cols], FURNITURE)
        assert hidden.mean() >= 0.5
        decal = np.isin(lab, DECALS)
        filled = (layout[decal] == truth[decal]).mean()
        furn = np.isin(lab, FURNITURE)
        consistent = (layout[furn] == normal_layout_class(a["normal"][0, c])[furn]).mean()
        top = rmse_px(a["boundary_top"][0, c], tt)
        bot = rmse_px(a["boundary_bottom"][0, c], tb)
        raw = rmse_px(a["boundary_bottom_raw"][0, c], tb)
        acc = (layout == truth).mean()
        name = CAMERAS[c]
        REPORT.update({f"furniture {name} decals filled": filled, f"furniture {name} furniture~normal": consistent,
                       f"furniture {name} top": top, f"furniture {name} bottom": bot,
                       f"furniture {name} raw bottom": raw, f"furniture {name} layout acc vs plain": acc,
                       f"furniture {name} hidden floor boundary": hidden.mean()})
        assert filled >= 0.99, (name, filled)
        assert consistent >= 0.95, (name, consistent)
        assert top <= 0.5, (name, top)
        assert bot <= 1.0, (name, bot)
        # the raw floor scan has no transition of its own where furniture hides the edge (the CRF
        # fills furniture fronts with wall, but they were not wall before the fill)
        raw_cover = np.isfinite(a["boundary_bottom_raw"][0, c]).mean()
        assert raw_cover <= 1.0 - hidden.mean() + 0.05, (name, raw_cover, hidden.mean())
        assert a["boundary_bottom_valid"][0, c].mean() > 0.95
        assert acc < 0.99  # furniture fronts look like walls: the layout map cannot match the plain room
    assert a["layout_usable"].all()
    assert set(np.unique(a["layout"])) <= {1, 2, 3}


def test_l_room_follows_non_cuboid_layout():
    scene, scan = l_room()
    a = render_rig(scene, scan)
    run_layout_stages(a)
    for c, (tt, tb) in enumerate(truths(scene, scan)):
        valid = a["boundary_top_valid"][0, c]
        assert valid.mean() > 0.98
        top = rmse_px(a["boundary_top"][0, c], tt)
        bot = rmse_px(a["boundary_bottom"][0, c], tb)
        REPORT[f"L {CAMERAS[c]} top"], REPORT[f"L {CAMERAS[c]} bottom"] = top, bot
        assert top <= 0.35 and bot <= 0.5, (CAMERAS[c], top, bot)
        # the layout really is non-cuboid: a cuboid fit (4 walls) would be far off somewhere
        r = np.tan(tt)
        assert np.ptp(r) > 0 and np.max(np.abs(np.diff(theta_to_row(tt, H)))) > 3.0  # occlusion jumps
    # the column is labelled wall and its top edge is part of the boundary
    assert (a["semantic"][a["label"] == MP3D["column"]] == 6).mean() > 0.99


def test_missing_ceiling_labels_invalidates_boundaries():
    scene, scan = box_room()
    a = render_rig(replace(scene, ceiling_label=-1), scan)
    warnings = run_layout_stages(a)
    assert not a["boundary_top_valid"].any()
    assert not a["layout_usable"].any()
    assert np.all(np.isnan(a["boundary_top"]))
    # issue 25: the floor edge is seen and checked on its own; the lost top does not veto it
    bv = a["boundary_bottom_valid"]
    assert np.all(a["bottom_source"][bv] == SOURCE_SEEN) and np.all(np.isnan(a["boundary_bottom"][~bv]))
    for c, (_, tb) in enumerate(truths(scene, scan)):
        assert bv[0, c].mean() > 0.9
        err = np.abs(theta_to_row(a["boundary_bottom"][0, c].astype(np.float64), H) - theta_to_row(tb, H))
        assert err[bv[0, c]].max() < 0.01
    assert set(np.unique(a["layout"])) <= {1, 2, 3}
    assert any(stage == "edge_scan" for stage, *_ in warnings)


def test_seen_floor_edge_on_a_wall_whose_normals_wave():
    """A fused wall's normals wave (|normal z| up to ~0.4 on walls 3-4 m away) while its depths
    stay on its plane: the seen floor edge is still taken (its wall is checked as one vertical
    plane on its depths), exactly. The ceiling is unlabelled so only seen edges can be valid; with
    the old rule (seen_wall_max_nz = max_wall_nz = 0.1) most of them are refused."""
    scene, scan = box_room()
    a = render_rig(replace(scene, ceiling_label=-1), scan)
    rng = np.random.default_rng(7)
    n = a["normal"]
    wall = np.abs(n[..., 2]) < 0.01
    n[..., 2] = np.where(wall, rng.uniform(-0.3, 0.3, wall.shape), n[..., 2])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    base = {k: v.copy() for k, v in a.items()}
    run_layout_stages(a)
    bv = a["boundary_bottom_valid"]
    assert np.all(a["bottom_source"][bv] == SOURCE_SEEN)
    for c, (_, tb) in enumerate(truths(scene, scan)):
        assert bv[0, c].mean() > 0.9, (CAMERAS[c], bv[0, c].mean())
        err = np.abs(theta_to_row(a["boundary_bottom"][0, c].astype(np.float64), H) - theta_to_row(tb, H))
        assert err[bv[0, c]].max() < 0.01
    run_layout_stages(base, params={"bottom_boundary": BottomBoundaryParams(seen_wall_max_nz=0.1)})
    assert base["boundary_bottom_valid"].mean() < 0.5 * bv.mean()


def test_ceiling_hole_at_a_wall_does_not_veto_the_seen_floor_line():
    """Issue 25: a ceiling hole that reaches a wall (nothing meshed there, as where no sensor
    looked) removes the ceiling-wall line in the columns facing it; the floor line below, which
    those columns see, stays valid (taken as seen, exact): a top lost to a hole does not by itself
    veto a floor line that is seen (the reconstruction's reason there, "no top boundary", is not
    the column's)."""
    scene, scan = box_room()
    holes = (Box((4.2, 0.6, 2.799), (5.0, 3.4, 2.801), None), Box((0.0, 0.0, 2.799), (0.9, 4.0, 2.801), None))
    a = render_rig(replace(scene, patches=holes), scan)
    run_layout_stages(a)
    tv, bv = a["boundary_top_valid"][0], a["boundary_bottom_valid"][0]
    lost = ~tv
    assert lost.mean() > 0.1  # the holes take the top line off many columns
    assert bv[lost].all() and np.all(a["bottom_source"][0][lost] == SOURCE_SEEN)
    for c, (_, tb) in enumerate(truths(scene, scan)):
        err = np.abs(theta_to_row(a["boundary_bottom"][0, c].astype(np.float64), H) - theta_to_row(tb, H))
        assert err[lost[c]].max() < 0.01, (CAMERAS[c], err[lost[c]].max())


def test_seen_floor_edge_through_pinholes(monkeypatch):
    """A fused mesh has pinholes: a pixel of a wall or floor whose sub-rays partly hit nothing
    (matte rank 0 coverage 0.81-0.94, no second label). Such a pixel is still one surface's
    (bottom_boundary.pure_pixels: rank 0 covers what the pixel hits), so seen floor edges are still
    taken, exactly; a pixel whose remainder is another label is not pure. With the rule before
    (rank 0 >= 98 % of the whole pixel) most of those edges were refused."""
    from v360.stages import bottom_boundary

    mc = np.zeros((3, 6), np.float32)
    mc[:, 0] = (0.94, 0.94, 0.4)
    mc[1, 1] = 0.06  # a second label in the pixel
    assert pure_pixels(mc).tolist() == [True, False, False]
    scene, scan = box_room()
    a = render_rig(replace(scene, ceiling_label=-1), scan)  # no top: only seen edges can be valid
    rng = np.random.default_rng(3)
    cov = a["matte_coverage"][..., 0]
    holes = (cov >= 0.999) & (rng.random(cov.shape) < 0.3)
    cov[holes] = rng.choice([0.81, 0.88, 0.94], size=int(holes.sum()))
    base = {k: v.copy() for k, v in a.items()}
    run_layout_stages(a)
    bv = a["boundary_bottom_valid"]
    for c, (_, tb) in enumerate(truths(scene, scan)):
        assert bv[0, c].mean() > 0.9, (CAMERAS[c], bv[0, c].mean())
        err = np.abs(theta_to_row(a["boundary_bottom"][0, c].astype(np.float64), H) - theta_to_row(tb, H))
        assert err[bv[0, c]].max() < 0.01
    monkeypatch.setattr(bottom_boundary, "pure_pixels", lambda m: np.asarray(m)[..., 0] >= PURE_COVERAGE)
    run_layout_stages(base)
    assert base["boundary_bottom_valid"].mean() < 0.5 * bv.mean()


@pytest.mark.parametrize("kind", ["mesh_hole", "depth_zero", "depth_nan"])
def test_nadir_depth_hole_keeps_bottom(kind):
    """Issue 8: the floor height comes from the whole panorama, so a tripod hole (or a depth hole)
    at the nadir no longer costs the floor boundary."""
    scene, scan = box_room()
    if kind == "mesh_hole":  # no surface under the rig (e.g. the tripod area was never scanned)
        hole = Box((scan[0] - 0.8, scan[1] - 0.8, -0.001), (scan[0] + 0.8, scan[1] + 0.8, 0.001), None)
        a = render_rig(replace(scene, patches=(hole,)), scan)
    else:  # labels present but the depth pass has a hole at the nadir
        a = render_rig(scene, scan)
        a["depth"][..., -12:, :] = 0.0 if kind == "depth_zero" else np.nan
    run_layout_stages(a)
    assert not a["depth_valid"][..., -12:, :].any()
    assert a["boundary_top_valid"].all() and a["boundary_bottom_valid"].all()
    assert a["layout_usable"].all() and (a["bottom_reason"] == 0).all()
    for c, (_, tb) in enumerate(truths(scene, scan)):
        assert rmse_px(a["boundary_bottom"][0, c], tb) < 0.5, CAMERAS[c]


def test_too_little_floor_invalidates_bottom_with_reason():
    """Floor labels nearly absent (e.g. carpet unlabelled): the view's bottom is invalid and says why."""
    scene, scan = box_room()
    a = render_rig(replace(scene, floor_label=-1), scan)
    warnings = run_layout_stages(a)
    assert a["boundary_top_valid"].all() and not a["boundary_bottom_valid"].any()
    assert (a["bottom_reason"] == 1).all() and (a["plane_status"] == 1).all()
    text = bottom_reason_text(int(a["bottom_reason"][0, 0]), a["plane_fit"][0, 0])
    assert text == "floor_height: 0% support"
    assert any(stage == "bottom_boundary" and "floor_height: 0% support" in m for stage, m, *_ in warnings)


def test_s2d3d_label_space_box_room():
    scene, scan = box_room()
    scene = replace(scene, wall_label=S2D3D["wall"], floor_label=S2D3D["floor"], ceiling_label=S2D3D["ceiling"],
                    patches=(Box((4.999, 1.0, 1.0), (5.001, 2.0, 2.0), S2D3D["board"]),))
    one = render(scene, rig_cameras(scan)[0])  # the center camera, stored as all four
    a = {k: np.stack([v] * 4)[None] for k, v in one.items()}
    run_layout_stages(a, label_space="s2d3d_class", rig=np.zeros((4, 3)))  # four copies of one camera
    tt, tb = analytic_boundaries(scene, rig_cameras(scan)[0], 2 * H)
    assert rmse_px(a["boundary_top"][0, 0], tt) <= 0.35
    assert rmse_px(a["boundary_bottom"][0, 0], tb) <= 0.5
    board = a["label"][0, 0] == S2D3D["board"]
    for du in (-1, 1):  # away from its edges
        board &= np.roll(board, du, axis=0) & np.roll(board, du, axis=1)
    assert board.any() and np.all(a["semantic"][0, 0][board] == 11) and np.all(a["layout"][0, 0][board] == 2)


def test_zz_report(capsys):
    """Print the measured numbers (run with -s to see them)."""
    with capsys.disabled():
        for k, v in REPORT.items():
            print(f"  {k}: {v:.4f}")
