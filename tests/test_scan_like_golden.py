"""Golden tests on the scan_like building (issue 8): real-format files with the defects of real
Matterport3D scans, rendered with Blender through the Matterport3D adapter, pushed through the
label/layout stages, and compared with analytic truth on all four rig cameras.

Limits (rows of the 256-row panorama): structural class exact on >= 99.9 % of edge-free pixels;
top RMSE <= 0.5 px with no valid column > 2 px off; bottom RMSE <= 1.0 px and valid on >= 80 % of
the columns where the floor edge is visible; the view above the table: bottom <= 1.0 px RMSE or
invalid with its reason, never a valid column > 2 px off.
"""
from __future__ import annotations

import numpy as np
import pytest

from helpers.analytic import run_layout_stages
from helpers.scan_like_truth import boundaries, floor_edge_visible, structural_truth, surface_arrays
from test_render import FakeCtx
from v360 import conventions
from v360.conventions import CAMERAS, theta_to_row
from v360.render import params as render_params, stage as render_stage
from v360.labels.tables import load_label_tables
from v360.stages.validity import bottom_reason_text

H = 256
SPP = 16  # colour is not checked; 16 samples give the matte coverage to 1/16 of a pixel
REPORT: dict[str, float] = {}


@pytest.fixture(scope="module")
def scan_like(tmp_path_factory):
    from v360.sources import scan_positions, synthetic

    root = tmp_path_factory.mktemp("scan_like")
    truth = synthetic.generate("scan_like", root)
    scans = scan_positions("matterport3d", "scan_like", str(root))
    params = render_params.RenderParams(height=H, samples=SPP, threads=2)
    ctx = FakeCtx("matterport3d", "scan_like", str(root), scans.xyz, params)
    render_stage.run(ctx)
    arrays = dict(ctx.written)
    warnings = run_layout_stages(arrays, rig=conventions.rig_offsets(params.baseline))
    cams = conventions.rig_positions(truth.scan_xyz, params.baseline)
    return truth, arrays, warnings, cams


def rows_err(theta, truth_theta):
    return np.abs(theta_to_row(np.asarray(theta, np.float64), H) - theta_to_row(truth_theta, H))


@pytest.mark.blender
def test_fixture_has_the_real_scan_defects(scan_like):
    truth, a, _, cams = scan_like
    assert abs(np.degrees(np.arctan2(truth.frame[1, 0], truth.frame[0, 0])) - 17.0) < 1e-9
    table, hole = truth.special_views["table"], truth.special_views["tripod_hole"]
    from v360.sources.tables import mp3d_category_index_by_raw

    idx = mp3d_category_index_by_raw()
    # the table view's nadir sees the table top; the tripod-hole view's nadir sees nothing (the
    # cameras on the vertical axis; the right camera is 0.26 m off, beside the 0.3 m hole)
    assert (a["matte_label"][table, :, -2:, :, 0] == idx["table"]).all()
    assert (a["depth"][hole, :3, -2:, :] == 0).all()
    # unlabelled faces are seen (wall and ceiling patch), and furniture stands on the floor
    assert (a["matte_label"][..., 0] == -1).mean() > 0.02
    assert any(b.lo[2] == truth.rooms[0].lo[2] for _, b in truth.obstacles)


@pytest.mark.blender
def test_structural_class_exact_away_from_edges(scan_like):
    truth, a, _, cams = scan_like
    S = surface_arrays(truth.surfaces)
    tables = load_label_tables("mp3d_category")
    for v in range(len(truth.scan_xyz)):
        for c in range(4):
            expect, edge_free = structural_truth(truth, S, cams[v, c], H, tables)
            acc = float((a["semantic"][v, c][edge_free] == expect[edge_free]).mean())
            REPORT[f"view {v} {CAMERAS[c]} class exact"] = acc
            assert edge_free.mean() > 0.9
            assert acc >= 0.999, (v, CAMERAS[c], acc)


@pytest.mark.blender
def test_boundaries_against_truth(scan_like):
    truth, a, warnings, cams = scan_like
    S = surface_arrays(truth.surfaces)
    table = truth.special_views["table"]
    for v in range(len(truth.scan_xyz)):
        reason = bottom_reason_text(int(a["bottom_reason"][v, 0]), a["plane_fit"][v, 0])
        for c in range(4):
            name = f"view {v} {CAMERAS[c]}"
            tt, tb = boundaries(truth, cams[v, c], 2 * H)
            tv, bv = a["boundary_top_valid"][v, c], a["boundary_bottom_valid"][v, c]
            et, eb = rows_err(a["boundary_top"][v, c], tt), rows_err(a["boundary_bottom"][v, c], tb)
            assert tv.any()
            top = float(np.sqrt(np.mean(et[tv] ** 2)))
            REPORT[f"{name} top rmse"] = top
            REPORT[f"{name} top max"] = float(et[tv].max())
            assert top <= 0.5 and et[tv].max() <= 2.0, (name, top, et[tv].max())
            visible = floor_edge_visible(truth, S, cams[v, c], tb, H)
            assert visible.mean() > 0.3  # the floor edge is seen in this view
            if v == table and not bv.any():
                assert reason, name  # invalid: it must say why
                continue
            assert bv.any() and a["bottom_reason"][v, c] == 0 and reason == ""
            bot = float(np.sqrt(np.mean(eb[bv] ** 2)))
            cover = float(bv[visible].mean())
            REPORT[f"{name} bottom rmse"] = bot
            REPORT[f"{name} bottom max"] = float(eb[bv].max())
            REPORT[f"{name} bottom valid on visible"] = cover
            assert bot <= 1.0 and eb[bv].max() <= 2.0, (name, bot, eb[bv].max())
            assert cover >= 0.8, (name, cover)
    assert not [w for w in warnings if w[0] in ("edge_scan", "bottom_boundary")]


@pytest.mark.blender
def test_plane_heights_per_view(scan_like):
    """The floor and ceiling heights come from the whole panorama: exact in the table view (its
    nadir is a table top) and in the tripod-hole view (its nadir is a hole)."""
    truth, a, _, cams = scan_like
    z_floor = truth.frame[2, 3] + truth.rooms[0].lo[2]
    z_ceiling = truth.frame[2, 3] + truth.rooms[0].hi[2]
    for v in range(len(truth.scan_xyz)):
        assert (a["plane_status"][v] == 0).all()
        np.testing.assert_allclose(a["plane_fit"][v, :, 0], z_ceiling - cams[v, :, 2], atol=2e-3)
        np.testing.assert_allclose(a["plane_fit"][v, :, 1], cams[v, :, 2] - z_floor, atol=2e-3)
        assert (a["plane_fit"][v, :, 3] > 0.1).all() and (a["plane_fit"][v, :, 5] < 2e-3).all()


@pytest.mark.blender
def test_zz_report(capsys):
    """Print the measured numbers (run with -s to see them)."""
    with capsys.disabled():
        for k, v in REPORT.items():
            print(f"  scan_like {k}: {v:.4f}")
