"""Golden tests on rooms that break the flat Manhattan box (issue 15): sloped ceilings (each
axis), a vaulted ceiling, a soffit, a beam, a platform, a sunken area, and a room seen through a
doorway (two_rooms); and the room kinds of issue 25 (room_kinds.py): ceiling holes at the walls, a
narrow corridor, a pentagon plan (one wall at 45 degrees), kitchen and wardrobe units.

The buildings come from the synthetic generator (v360/sources/synthetic/real_rooms.py), written
in the Matterport3D formats and read back through the adapter (test_written_files_are_the_truth);
their truth surfaces are rendered exactly in numpy (helpers/surface_render.py: what a perfect
renderer of those files sees) at H = 128, pushed through the six label/layout stages, and
compared with truth found on the same surfaces by ray casting: the top boundary (first
ceiling -> wall transition) and the floor line of the room wall (soffits and beams removed,
openings closed, the wall's foot on its own floor level).

Limits (rows of the 128-row panorama): no valid column of either boundary more than 2 px off;
every invalid floor column has a reason (column_status), every view that is not usable a
bottom_reason with words; the view rules that must fire per class; coverage where the geometry
gives a right value (sloped and vaulted ceilings: every column).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from helpers.analytic import run_layout_stages
from helpers.surface_render import render_rig
from helpers.visible_recall import room_truth_boundaries as truth_boundaries, thin_near_line, visible_recall
from v360.conventions import rig_offsets, theta_to_row
from v360.sources import load_building, synthetic
from v360.stages.floor_checks import COLUMN_OK, COLUMN_REASONS, NO_TOP, SOURCE_NONE, SOURCE_SEEN, SOURCE_SEEN_BEHIND
from v360.stages.validity import (CEILING_LEVELS, CEILING_NOT_LEVEL, FLOOR_LEVELS, KIND_CEILING_LEVELS, KIND_FLAT,
                                  KIND_FLOOR_LEVELS, KIND_SLOPED, bottom_reason_text)

H = 128
ROOMS = ("sloped_x_room", "sloped_y_room", "vaulted_room", "soffit_room", "beam_room", "platform_room",
         "sunken_room", "two_rooms", "stairwell_room", "curtain_rail_room", "pendant_lamp_room",
         *synthetic.room_kinds.ROOM_KINDS)
THIN_ROOMS = ("stairwell_room", "curtain_rail_room", "pendant_lamp_room")
# the view rule every view of the room must trigger (None: none required)
RULE = {"sloped_x_room": CEILING_NOT_LEVEL, "sloped_y_room": CEILING_NOT_LEVEL, "vaulted_room": CEILING_NOT_LEVEL,
        "soffit_room": CEILING_LEVELS, "beam_room": None, "platform_room": FLOOR_LEVELS, "sunken_room": FLOOR_LEVELS,
        "two_rooms": None, "stairwell_room": CEILING_LEVELS, "curtain_rail_room": None, "pendant_lamp_room": None,
        "ceiling_holes_room": None, "corridor_room": None, "pentagon_room": None, "kitchen_room": None}
# the layout_kind of every view of the room (issue 25)
KIND = {"sloped_x_room": KIND_SLOPED, "sloped_y_room": KIND_SLOPED, "vaulted_room": KIND_SLOPED,
        "soffit_room": KIND_CEILING_LEVELS, "beam_room": KIND_FLAT, "platform_room": KIND_FLOOR_LEVELS,
        "sunken_room": KIND_FLOOR_LEVELS, "two_rooms": KIND_FLAT, "stairwell_room": KIND_CEILING_LEVELS,
        "curtain_rail_room": KIND_FLAT, "pendant_lamp_room": KIND_FLAT, "ceiling_holes_room": KIND_FLAT,
        "corridor_room": KIND_FLAT, "pentagon_room": KIND_FLAT, "kitchen_room": KIND_FLAT}
# floor coverage (valid columns over all columns) the geometry allows and the stages must reach
MIN_COVERAGE = {"sloped_x_room": 0.99, "sloped_y_room": 0.99, "vaulted_room": 0.99, "soffit_room": 0.5,
                "beam_room": 0.5, "platform_room": 0.6, "sunken_room": 0.3, "two_rooms": 0.85, "stairwell_room": 0.9,
                "curtain_rail_room": 0.9, "pendant_lamp_room": 0.9, "ceiling_holes_room": 0.9, "corridor_room": 0.9,
                "pentagon_room": 0.9, "kitchen_room": 0.55}
# the share of valid top columns per camera the geometry allows (default 0.95, thin rooms 0.85): a
# ceiling hole at a wall removes the ceiling-wall line, wall cabinets and tall units hide it
MIN_TOP = {**{n: 0.85 for n in THIN_ROOMS}, "ceiling_holes_room": 0.5, "kitchen_room": 0.5}
REPORT: dict[str, float] = {}


@functools.lru_cache(maxsize=None)
def _run(name):
    truth = synthetic.truth(name)
    if name == "two_rooms":  # the two views in room A, which look through the doorway
        truth.scan_xyz = truth.scan_xyz[:2]
    arrays, cams = render_rig(truth, H)
    warnings = run_layout_stages(arrays, rig=rig_offsets(0.26))
    return truth, arrays, cams, warnings


@pytest.fixture(scope="module", params=ROOMS)
def room(request):
    return (request.param, *_run(request.param))


def rows_err(theta, truth):
    return np.abs(theta_to_row(np.asarray(theta, np.float64), H) - theta_to_row(truth, H))


def test_boundaries_right_or_invalid_with_reason(room):
    name, truth, a, cams, _ = room
    valid_cols = total = seen_cols = plain_t = plain_b = hit_t = hit_b = lost_top = hit_lost = 0
    worst = {"top": 0.0, "floor": 0.0}
    for v in range(len(cams)):
        code = int(a["bottom_reason"][v, 0])
        text = bottom_reason_text(code, a["plane_fit"][v, 0], a["level_fit"][v, 0], a["column_status"][v])
        if RULE[name] is not None:
            assert code == RULE[name], (name, v, code, text)
        assert np.all(a["layout_kind"][v] == KIND[name]), (name, v, a["layout_kind"][v])
        if not a["layout_usable"][v].all():
            assert code and text, (name, v)  # a view left out says why
        else:
            assert code == 0
        for c in range(4):
            tt, tb = truth_boundaries(truth, cams[v, c], 2 * H)
            tv, bv = a["boundary_top_valid"][v, c], a["boundary_bottom_valid"][v, c]
            st = a["column_status"][v, c]
            et, eb = rows_err(a["boundary_top"][v, c], tt), rows_err(a["boundary_bottom"][v, c], tb)
            assert tv.mean() > MIN_TOP.get(name, 0.95), (name, v, c, tv.mean())
            assert np.isfinite(et[tv]).all() and et[tv].max() <= 2.0, (name, v, c, et[tv].max())
            worst["top"] = max(worst["top"], float(et[tv].max(initial=0.0)))
            if bv.any():
                worst["floor"] = max(worst["floor"], float(np.nanmax(eb[bv])))
                assert np.isfinite(eb[bv]).all() and eb[bv].max() <= 2.0, (name, v, c, np.nanmax(eb[bv]))
                REPORT[f"{name} view {v} cam {c} bottom max px"] = float(eb[bv].max())
            # every invalid column has its reason; every valid one was checked, seen or reconstructed
            assert np.all(st[~bv] != COLUMN_OK) and np.all(st[bv] == COLUMN_OK), (name, v, c)
            assert set(np.unique(st)) <= {COLUMN_OK} | set(COLUMN_REASONS)
            assert np.all(st[~tv & ~bv] == NO_TOP)
            src = a["bottom_source"][v, c]
            assert np.all((src != SOURCE_NONE) == bv), (name, v, c)
            valid_cols += int(bv.sum())
            seen_cols += int(np.isin(src, (SOURCE_SEEN, SOURCE_SEEN_BEHIND)).sum())
            if name == "soffit_room":  # under the soffit the seen floor line is the wall's behind its face
                assert (src == SOURCE_SEEN_BEHIND).any()
            total += bv.size
            vt, vb, rt, rb = visible_recall(truth, cams[v, c], tv, bv, H)
            plain_t += int(vt.sum())
            plain_b += int(vb.sum())
            hit_t += int((tv & vt).sum())
            hit_b += int((bv & vb).sum())
            lost_top += int((~tv & vb).sum())  # floor line in plain view under a lost top line
            hit_lost += int((~tv & vb & bv).sum())
            for k in np.unique(st[~bv]):
                REPORT[f"{name} view {v} cam {c} invalid: {COLUMN_REASONS[int(k)]}"] = float((st == k).mean())
    cover = valid_cols / total
    REPORT[f"{name} worst valid top px"], REPORT[f"{name} worst valid floor px"] = worst["top"], worst["floor"]
    REPORT[f"{name} floor coverage"] = cover
    REPORT[f"{name} floor seen share of valid"] = seen_cols / max(valid_cols, 1)
    REPORT[f"{name} recall top (plain view {plain_t})"] = hit_t / max(plain_t, 1)
    REPORT[f"{name} recall floor (plain view {plain_b})"] = hit_b / max(plain_b, 1)
    if lost_top:
        REPORT[f"{name} recall floor where the top is lost (plain view {lost_top})"] = hit_lost / lost_top
    if name == "ceiling_holes_room":
        # issue 25: a top line lost to a ceiling hole does not by itself veto a floor line that is seen
        assert lost_top > 100 and hit_lost / lost_top >= 0.9, (lost_top, hit_lost)
    assert cover >= MIN_COVERAGE[name], (name, cover)
    # issue 25: a boundary in plain view is valid on at least 90 % of its columns
    assert plain_t and hit_t / plain_t >= 0.9, (name, hit_t / max(plain_t, 1))
    assert plain_b and hit_b / plain_b >= 0.9, (name, hit_b / max(plain_b, 1))


@pytest.mark.parametrize("name", THIN_ROOMS)
def test_thin_objects_never_move_the_top(name):
    """Issue 25: a handrail, a curtain rod or a pendant lamp under the ceiling line (filled as
    ceiling by its underside, as wall by its front) hides the line or leaves it where it is: in
    the columns where the object is seen within 2 rows of the true line, the valid tops are where
    the room's ceiling meets its wall (within 0.5 px on >= 85 % of them; without the continuity
    test 32-50 % of them were 0.5-1.7 px off, towards the object), never more than 2 px off."""
    truth, a, cams, _ = _run(name)
    errs = []
    for v in range(len(cams)):
        for c in range(4):
            tt, _ = truth_boundaries(truth, cams[v, c], 2 * H)
            near = thin_near_line(truth, cams[v, c], tt, H)
            tv = a["boundary_top_valid"][v, c]
            errs += list(rows_err(a["boundary_top"][v, c], tt)[near & tv])
    errs = np.asarray(errs)
    assert errs.size > 30, (name, errs.size)  # the object is seen next to the line
    REPORT[f"{name} thin-near valid tops"] = float(errs.size)
    REPORT[f"{name} thin-near tops within 0.5 px"] = float((errs <= 0.5).mean())
    REPORT[f"{name} thin-near tops max px"] = float(errs.max())
    assert errs.max() <= 2.0 and (errs <= 0.5).mean() >= 0.85, (name, errs.max(), (errs <= 0.5).mean())


def test_reason_texts_carry_the_numbers():
    """The view rules say what they measured, in the words of the issue."""
    _, a, _, _ = _run("sloped_x_room")
    text = bottom_reason_text(int(a["bottom_reason"][0, 0]), a["plane_fit"][0, 0], a["level_fit"][0, 0])
    lo, hi = a["level_fit"][0, 0, :2]
    assert text == f"ceiling not level: heights {lo:.2f}–{hi:.2f} m"
    assert abs(lo - 2.2) < 0.05 and abs(hi - 3.2) < 0.05  # the ceiling runs from 2.2 m to 3.2 m
    _, a, _, _ = _run("platform_room")
    text = bottom_reason_text(int(a["bottom_reason"][0, 0]), a["plane_fit"][0, 0], a["level_fit"][0, 0])
    assert text == "two floor levels: 0.00 m and 0.40 m"


def test_written_files_are_the_truth(tmp_path):
    """The rooms are written in the Matterport3D formats; read back through the adapter, every
    face lies on the truth surface it was meshed from, with its label: the numpy render of the
    truth surfaces sees what a renderer of the files sees."""
    from test_render import surface_arrays

    for name in synthetic.real_rooms.REAL_ROOMS + synthetic.room_kinds.ROOM_KINDS:
        truth = synthetic.generate(name, tmp_path)
        b = load_building("matterport3d", name, tmp_path)
        np.testing.assert_allclose(b.scans.xyz, truth.scan_xyz, atol=1e-6)
        assert np.array_equal(b.mesh.face_label, truth.face_label), name
        S = surface_arrays(truth.surfaces)
        centroid = b.mesh.vertices[b.mesh.faces].mean(axis=1)
        k = truth.face_surface
        dist = np.abs(np.sum((centroid - S["origin"][k]) * S["normal"][k], axis=1))
        assert dist.max() < 1e-5, (name, dist.max())


def test_zz_report(capsys):
    """Print the measured numbers (run with -s to see them)."""
    with capsys.disabled():
        for k, v in REPORT.items():
            print(f"  {k}: {v:.4f}")


def test_qa_report_counts_what_each_rule_dropped():
    """The QA report's layout-rules section counts, per building, the views each view rule made
    unusable and the floor columns each column check invalidated."""
    from v360.report.collect import count_layout_rules
    from v360.report.pages import _layout_rules
    for name, rule in (("two_rooms", None), ("platform_room", "view: two floor levels")):
        _, a, cams, _ = _run(name)
        counts: dict = {}
        for v in range(len(cams)):
            for c in range(4):
                count_layout_rules(counts, int(a["bottom_reason"][v, c]), a["column_status"][v, c])
        st = a["column_status"][~a["boundary_bottom_valid"]]
        k = int(np.bincount(st).argmax())  # the commonest reason of the columns still invalid
        key = f"column: {COLUMN_REASONS[k]}"
        assert counts[key][1] == int((st == k).sum()) > 0
        if rule:
            assert counts[rule][0] == int((a["bottom_reason"] > 0).sum()) == 4 * len(cams)

        class B:  # what _layout_rules reads of a BuildingResult
            building_id, layout_rules = name, counts
        html = _layout_rules([B], per_building=True)
        assert name in html and COLUMN_REASONS[k].split(" (")[0] in html and str(counts[key][1]) in html


def test_qa_report_counts_layout_kinds():
    """Issue 25: the QA report counts, per building, the views of each layout_kind and where their
    valid floor columns come from (seen at the edge or reconstructed)."""
    from v360.report.collect import count_layout_kinds
    from v360.report.pages import _layout_kinds
    from v360.stages.floor_checks import SOURCE_SEEN, SOURCE_SEEN_BEHIND
    from v360.stages.validity import LAYOUT_KINDS

    for name in ("sloped_x_room", "soffit_room"):
        _, a, cams, _ = _run(name)
        counts: dict = {}
        for v in range(len(cams)):
            for c in range(4):
                count_layout_kinds(counts, int(a["layout_kind"][v, c]), a["bottom_source"][v, c])
        kind = LAYOUT_KINDS[KIND[name]]
        assert set(counts) == {kind} and counts[kind][0] == 4 * len(cams)
        assert counts[kind][1] == int(np.isin(a["bottom_source"], (SOURCE_SEEN, SOURCE_SEEN_BEHIND)).sum()) > 0

        class B:  # what _layout_kinds reads of a BuildingResult
            building_id, layout_kinds = name, counts
        html = _layout_kinds([B], per_building=True)
        assert name in html and kind in html and str(counts[kind][1]) in html
