"""Golden tests on fused rooms (issue 25): synthetic rooms swept by the scanner simulator
(v360/sources/synthetic/scanner.py: noisy depth sweeps, TSDF fusion, marching cubes, decimation,
labels and colours from the nearest clean surface), written in the Matterport3D formats, read
back through the adapter, rendered with Blender (H = 128, 16 spp) and pushed through the six
label/layout stages. The truth stays the clean room (helpers/surface_render.truth_boundaries).

Rooms: the original five (ROOMS) and the fused twins of every other room kind (TWINS, issue 25:
every room kind clean and fused); the truth lines leave thin objects out and take an unlabelled
room surface as what its normal says (line_truth).

Per room, view and rig camera:
- boundaries: no valid column of either boundary more than 2 px (rows of the 128-row panorama)
  from the clean room's truth, and every invalid floor column has its reason. A column at a
  silhouette (e.g. the L-room's column edge: its footprint sees the column and the wall beyond)
  is scored against the truths across its footprint (+-0.5 px in longitude); how many columns
  needed that is reported;
- depth: at every valid depth pixel the render's depth is the distance to the fused mesh along the
  pixel-centre ray (Embree on the mesh the adapter read);
- labels: on edge-free pixels (a 3 x 3 footprint that sees one fused face label) the matte label
  is the fused mesh's own face label (what a real annotation gives) on >= 99.9 %; the agreement
  with the clean room's label there is reported beside it (a property of the input);
- recall: valid columns among those whose truth boundary is in plain view (helpers/visible_recall),
  printed, and asserted against the issue's 0.9 target (RECALL_GAPS: a measured gap, named);
- no exception for the fused mesh: a valid column that follows the fused mesh's own edge but is
  more than 2 px off the clean truth (the fused L-room's beam 4 cm beside a camera) fails; the
  stages must mark such a column invalid (edge_scan: boundary_top_status 3, not placeable);
- the clean twin of each room (its truth surfaces rendered exactly in numpy) gets the same
  boundary checks and figures, beside the fused room's;
- fillets: a fused concave corner is rounded by a few mm to a few cm, and flat 10 cm away.

The fused rooms are cached by the scanner (keyed by its parameters) so only the first run fuses.
Run with -s to see the figures.
"""
from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from helpers.analytic import run_layout_stages
from helpers.visible_recall import plain_view, recall, room_truth, thin_near_line
from helpers.surface_render import render_rig, shell_surfaces, truth_boundaries
from test_render import FakeCtx, cast_surfaces, surface_arrays
from v360 import conventions
from v360.conventions import CAMERAS, lon_lat_to_direction, theta_to_row
from v360.render import params as render_params, stage as render_stage
from v360.sources import load_building
from v360.sources import synthetic
from v360.sources.synthetic import scanner
from v360.stages.edge_scan import TOP_KEPT, TOP_UNPLACEABLE
from v360.stages.floor_checks import COLUMN_OK

pytestmark = pytest.mark.blender

H = 128
SPP = 16
ROOMS = ("cluttered_room", "l_room", "soffit_room", "platform_room", "bedroom",
         # the room kinds of issue 25 (room_kinds.py)
         "ceiling_holes_room", "corridor_room", "pentagon_room", "kitchen_room")
PLAIN_BOXES = ("ceiling_holes_room",)
# the fused twins of the other room kinds (issue 25: every room kind clean and fused); same checks
TWINS = ("stairwell_room", "sloped_x_room", "beam_room", "sunken_room", "two_rooms", "scan_like", "box_room",
         "sloped_y_room", "vaulted_room", "curtain_rail_room", "pendant_lamp_room")
THIN_ROOMS = ("stairwell_room", "curtain_rail_room", "pendant_lamp_room")
# the views rendered and scored (default: all): two_rooms' two views in room A, which look through
# the doorway (as tests/test_real_rooms_golden.py); room B is swept and fused all the same
VIEWS = {"two_rooms": (0, 1)}
# scanner parameters other than the defaults: the stairwell's 4.2 m shaft adds 14 m2 of wall, and
# 3 cm clusters left 403,982 faces (over the 400 k budget); 3.5 cm leave 294,029
SCANNER = {"stairwell_room": scanner.ScannerParams(cluster_m=0.035)}
MAX_ERR_PX = 2.0
LABEL_MIN = 0.999
# Recall of plain-view boundaries: issue 25's target, on every room and its clean twin, except
# where RECALL_GAPS names a measured gap.
RECALL_TARGET = 0.9
# (room, boundary) -> the recall asserted instead of the target, at the measured level (open gaps;
# none today: the fused soffit's floor line, 0.880 while the seen edge's wall needed |normal z| <=
# 0.1, is 0.967 with bottom_boundary.seen_wall_max_nz)
RECALL_GAPS: dict[tuple[str, str], float] = {}
# the fused ceiling-holes room's floor recall on the plain-view columns whose top a hole took: the
# target (0.912 measured; 0.878 while bottom_boundary.seen_wall_max_nz was 0.35: those columns face
# the far corner under the corner hole, 4.3-4.6 m from every sensor, where the fused wall's normals wave)
LOST_TOP_RECALL = RECALL_TARGET
REPORT: dict[str, float] = {}


def _views(room, truth):
    """truth with only the views of VIEWS[room] (all by default)."""
    if room in VIEWS:
        truth = replace(truth, scan_xyz=truth.scan_xyz[list(VIEWS[room])],
                        scan_names=[truth.scan_names[i] for i in VIEWS[room]])
    return truth


@functools.lru_cache(maxsize=None)
def _run(room):
    fused = scanner.ensure_fused(room, p=SCANNER.get(room, scanner.ScannerParams()))
    params = render_params.RenderParams(height=H, samples=SPP, threads=2)
    truth = fused.truth = _views(room, fused.truth)
    ctx = FakeCtx("matterport3d", fused.building_id, str(fused.data_root), truth.scan_xyz, params)
    render_stage.run(ctx)
    arrays = dict(ctx.written)
    warnings = run_layout_stages(arrays, rig=conventions.rig_offsets(params.baseline))
    cams = conventions.rig_positions(truth.scan_xyz, params.baseline)
    building = load_building("matterport3d", fused.building_id, fused.data_root)
    return fused, arrays, cams, building, warnings


@pytest.fixture(scope="module", params=ROOMS + TWINS)
def room(request):
    return (request.param, *_run(request.param))


def _pixel_dirs(h, du=0.0, dv=0.0):
    w = 2 * h
    lon = 2 * np.pi * ((np.arange(w)[None, :] + 0.5 + du) / w - 0.5)
    lat = np.pi * (0.5 - (np.arange(h)[:, None] + 0.5 + dv) / h)
    return lon_lat_to_direction(lon, lat).reshape(-1, 3)


class MeshCaster:
    """Embree rays on the fused mesh as the adapter read it: (face index (N,), -1 = none; t (N,))."""

    def __init__(self, mesh):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, np.ascontiguousarray(mesh.vertices, np.float32),
                     np.ascontiguousarray(mesh.faces, np.int32))

    def cast(self, o, d):
        o = np.broadcast_to(np.asarray(o, np.float32), d.shape).copy()
        r = self.scene.run(o, np.ascontiguousarray(d, np.float32), output=1)
        prim = np.asarray(r["primID"], np.int64)
        return np.where(prim >= 0, prim, -1), np.where(prim >= 0, r["tfar"], 0.0).astype(np.float64)


def rows_err(theta, truth):
    return np.abs(theta_to_row(np.asarray(theta, np.float64), H) - theta_to_row(truth, H))


def test_fused_mesh_is_a_scan(room):
    """What the simulator made: a fused mesh of its own (not the clean triangles), within the face
    budget, labelled from the clean room, with the sweep's sensor effects counted."""
    name, fused, a, cams, building, _ = room
    mesh = building.mesh
    st = fused.stats
    # a few hundred thousand faces per room box (two_rooms, two boxes: 410,613)
    assert st["faces"] == len(mesh.faces) <= 400_000 * len(fused.truth.rooms)
    assert st["faces"] > 10 * len(fused.truth.surfaces)
    assert st["positions"] > len(fused.truth.scan_xyz)  # survey positions besides the scans
    # a plain box (ceiling_holes_room: nothing in it) has no grazing return: a surface is met more
    # obliquely than 78 degrees only tan(78) = 4.7 times as far along it as the sensor stands off
    # it; its sensors stand 0.86 m or more off the walls (4 m along them: past a corner) and 1.2 m
    # or more off floor and ceiling (5.6 m along them, past the walls or the 6 m range)
    assert (st["grazing"] > 0) != (name in PLAIN_BOXES), (name, st["grazing"])
    assert st["dropped"] > 0.02 * st["rays"] * 0.5
    # the textured OBJ and the house PLY are the same triangles: labels go over face to face
    assert building.attrs["label_transfer"]["max_distance_m"] < 1e-5
    assert len(np.unique(mesh.face_label)) >= len(fused.truth.category_index) - 1
    REPORT[f"{name} fused faces"] = float(st["faces"])


def test_depth_is_the_fused_surface(room):
    name, fused, a, cams, building, _ = room
    mesh = building.mesh
    caster = MeshCaster(mesh)
    worst = []
    for v in range(len(cams)):
        for c in range(4):
            _, t = caster.cast(cams[v, c], _pixel_dirs(H))
            depth = a["depth"][v, c].astype(np.float64).ravel()
            valid = a["depth_valid"][v, c].ravel()
            assert valid.mean() > 0.5, (name, v, c, valid.mean())
            rel = np.abs(depth[valid] / np.where(t[valid] > 0, t[valid], np.nan) - 1.0)
            bad = ~(rel < 1e-3)  # NaN (Embree hit nothing) counts as bad
            worst.append(float(bad.mean()))
            assert bad.mean() <= 1e-3, (name, v, CAMERAS[c], bad.mean())
            assert np.nanmedian(rel) < 1e-5
    REPORT[f"{name} depth: worst share of valid pixels off the fused surface"] = max(worst)


def test_labels_are_the_fused_faces(room):
    name, fused, a, cams, building, _ = room
    mesh = building.mesh
    caster = MeshCaster(mesh)
    S = surface_arrays(fused.truth.surfaces)
    own = []
    clean = []
    for v in range(len(cams)):
        for c in range(4):
            labs = []
            for dv in (-0.45, 0.0, 0.45):
                for du in (-0.45, 0.0, 0.45):
                    f, _ = caster.cast(cams[v, c], _pixel_dirs(H, du, dv))
                    labs.append(np.where(f >= 0, mesh.face_label[np.maximum(f, 0)], -(10 ** 6)))
            labs = np.stack(labs)
            edge_free = (labs.min(0) == labs.max(0)) & (labs[4] > -(10 ** 6))
            got = a["source_label"][v, c].ravel()
            acc = float((got[edge_free] == labs[4][edge_free]).mean())
            idx, _ = cast_surfaces(S, cams[v, c], _pixel_dirs(H))
            clean_lab = np.where(idx >= 0, S["label"][np.maximum(idx, 0)], -(10 ** 6))
            agree = float((got[edge_free] == clean_lab[edge_free]).mean())
            own.append(acc)
            clean.append(agree)
            assert edge_free.mean() > 0.8, (name, v, c, edge_free.mean())
            assert acc >= LABEL_MIN, (name, v, CAMERAS[c], acc)
    REPORT[f"{name} labels = fused faces (min over cameras)"] = min(own)
    REPORT[f"{name} labels = clean room (min over cameras)"] = min(clean)


def line_truth(truth):
    """The clean Truth whose lines the boundaries are: the room without its thin objects (they may
    hide a line, never move it), and an unlabelled room surface (scan_like's -x wall and ceiling
    patch) as what its normal says it is: the lines are the geometry's, not the annotation's."""
    room = room_truth(truth)
    ids = {k: room.category_index[k] for k in ("ceiling", "wall", "floor")}
    out = []
    for s in room.surfaces:
        if s.label_id < 0 and s.kind in ("room", "inset"):
            nz = float(s.normal[2])
            s = replace(s, label_id=ids["ceiling"] if nz < -0.9 else ids["floor"] if nz > 0.9 else ids["wall"])
        out.append(s)
    return replace(room, surfaces=out)


def score_boundaries(name, truth, a, cams, recall_min):
    """Assert the error bound against the clean truth (no exception for what the fused mesh shows)
    and the reasons; record and assert recall (recall_min: {"top": r, "bottom": r}). Returns
    nothing."""
    lines = line_truth(truth)
    err = {"top": 0.0, "bottom": 0.0}
    valid = {"top": [0, 0], "bottom": [0, 0]}
    rec = {"top": [0, 0], "bottom": [0, 0]}
    for v in range(len(cams)):
        for c in range(4):
            tt, tb = truth_boundaries(lines, cams[v, c], 2 * H)
            st = a["column_status"][v, c]
            for k, (which, th, key) in enumerate((("top", tt, "boundary_top"), ("bottom", tb, "boundary_bottom"))):
                ok = a[f"{key}_valid"][v, c]
                if (ok & np.isnan(th)).any():
                    # the room's corner is hidden by a hair in the clean room (a wardrobe's top
                    # edge in line with it) while the fused render shows it: the truth is the
                    # corner of the clean planes, i.e. that of the room shell without furniture
                    shell = truth_boundaries(replace(lines, surfaces=shell_surfaces(lines)), cams[v, c], 2 * H)[k]
                    n_hidden = int((ok & np.isnan(th)).sum())
                    tag = f"{name} {which}: valid columns scored against the hidden room corner"
                    REPORT[tag] = REPORT.get(tag, 0) + n_hidden
                    th = np.where(np.isnan(th), shell, th)
                e = rows_err(a[key][v, c], th)
                assert np.isfinite(e[ok]).all(), (name, v, c, which)
                if (e[ok] > MAX_ERR_PX).any():
                    # a column at a silhouette (a column's side edge) has the truth of its whole
                    # footprint: the distance to the truths within +-0.5 px of its centre longitude
                    sides = [theta_to_row(truth_boundaries(lines, cams[v, c], 2 * H, lon_offset_px=dx)[k], H)
                             for dx in (-0.5, 0.5)]
                    rows = np.stack([theta_to_row(th, H)] + sides)
                    got = theta_to_row(np.asarray(a[key][v, c], np.float64), H)
                    lo, hi = np.nanmin(rows, 0), np.nanmax(rows, 0)
                    fp = np.maximum(np.maximum(lo - got, got - hi), 0.0)
                    REPORT[f"{name} {which}: columns > {MAX_ERR_PX} px off the centre truth, within the footprint"] = \
                        REPORT.get(f"{name} {which}: columns > {MAX_ERR_PX} px off the centre truth, within the footprint", 0) \
                        + float(((e > MAX_ERR_PX) & ok & (fp <= MAX_ERR_PX)).sum())
                    e = np.where(np.isfinite(fp), np.minimum(e, fp), e)
                if ok.any():
                    err[which] = max(err[which], float(e[ok].max()))
                    assert e[ok].max() <= MAX_ERR_PX, (name, v, CAMERAS[c], which, float(e[ok].max()))
                valid[which][0] += int(ok.sum())
                valid[which][1] += ok.size
                plain = plain_view(truth, cams[v, c], th, *((1, 2) if which == "top" else (2, 3)), which == "bottom", H,
                                   depth=a["depth"][v, c])
                got, n = recall(ok, plain)
                rec[which][0] += got
                rec[which][1] += n
            ts = a["boundary_top_status"][v, c]
            assert np.all(ts[a["boundary_top_valid"][v, c]] == TOP_KEPT), (name, v, c)
            tag = f"{name} top: columns not placeable (boundary_top_status {TOP_UNPLACEABLE})"
            REPORT[tag] = REPORT.get(tag, 0) + int((ts == TOP_UNPLACEABLE).sum())
            bv = a["boundary_bottom_valid"][v, c]
            assert np.all(st[~bv] != COLUMN_OK) and np.all(st[bv] == COLUMN_OK), (name, v, c)
    for which in ("top", "bottom"):
        r = rec[which][0] / max(rec[which][1], 1)
        REPORT[f"{name} {which}: worst valid column px"] = err[which]
        REPORT[f"{name} {which}: valid share"] = valid[which][0] / valid[which][1]
        REPORT[f"{name} {which}: plain-view share"] = rec[which][1] / valid[which][1]
        REPORT[f"{name} {which}: recall on plain view"] = r
        assert rec[which][1] > 0.1 * valid[which][1], (name, which)  # the boundary is in view somewhere
        assert r >= recall_min[which], (name, which, r, f"target {RECALL_TARGET}")


def recall_min(room: str, fused: bool) -> dict[str, float]:
    return {w: RECALL_GAPS.get((room, w), RECALL_TARGET) if fused else RECALL_TARGET for w in ("top", "bottom")}


def test_boundaries_right_or_invalid_and_recall(room):
    name, fused, a, cams, building, _ = room
    if name == "l_room":
        # view 1's right camera is 4 cm beside the beam's face: the fused beam's rounded edge and
        # underside are what its top columns by the seam and at the beam's face see; a centimetre
        # there is many rows, so those columns must be refused with their reason
        assert (a["boundary_top_status"][1, 3] == TOP_UNPLACEABLE).sum() >= 20
    score_boundaries(name, fused.truth, a, cams, recall_min(name, fused=True))


@pytest.mark.parametrize("name", ROOMS + TWINS)
def test_clean_twin(name):
    """The same figures on the clean room (exact numpy render of its truth surfaces), beside the
    fused room's."""
    truth = _views(name, synthetic.truth(name))
    a, cams = render_rig(truth, H)
    run_layout_stages(a, rig=conventions.rig_offsets(0.26))
    score_boundaries(f"{name} (clean twin)", truth, a, cams, recall_min(name, fused=False))


@pytest.mark.parametrize("name", THIN_ROOMS)
def test_thin_objects_never_move_the_top_fused(name):
    """Issue 25 on the fused twins: a handrail, a curtain rod or a pendant lamp under the ceiling
    line (fused into blobs joined to the ceiling by the fillet) hides the line or leaves it where
    it is: in the columns where the object is seen within 2 rows of the true line (> 30 of them),
    no valid top is more than 2 px off the room's line, and >= 85 % are within 0.5 px. How many of them are valid, and how far
    off, is reported beside the valid tops elsewhere in the room (the fused wall's waves and
    fillet, not the object)."""
    fused, a, cams, _, _ = _run(name)
    lines = line_truth(fused.truth)
    near, far, seen = [], [], 0
    for v in range(len(cams)):
        for c in range(4):
            tt, _ = truth_boundaries(lines, cams[v, c], 2 * H)
            by = thin_near_line(fused.truth, cams[v, c], tt, H)
            tv = a["boundary_top_valid"][v, c]
            e = rows_err(a["boundary_top"][v, c], tt)
            near += list(e[by & tv])
            far += list(e[~by & tv])
            seen += int(by.sum())
    near, far = np.asarray(near), np.asarray(far)
    assert seen > 30, (name, seen)  # the object is seen next to the line
    REPORT[f"{name} thin-near columns"] = float(seen)
    REPORT[f"{name} thin-near valid tops"] = float(near.size)
    if near.size:
        REPORT[f"{name} thin-near tops within 0.5 px"] = float((near <= 0.5).mean())
        REPORT[f"{name} thin-near tops p90 px"] = float(np.quantile(near, 0.9))
        REPORT[f"{name} thin-near tops max px"] = float(near.max())
        # as on the clean rooms (tests/test_real_rooms_golden.py): the valid tops next to the object
        # are on the line, not pulled towards the object
        assert near.max() <= MAX_ERR_PX and (near <= 0.5).mean() >= 0.85, (name, near.max(), (near <= 0.5).mean())
    REPORT[f"{name} tops elsewhere p90 px"] = float(np.quantile(far, 0.9))
    REPORT[f"{name} tops elsewhere max px"] = float(far.max())


def test_ceiling_holes_do_not_veto_the_seen_floor_line():
    """Issue 25 on the fused room with ceiling holes at its walls: where a hole takes the top line
    off a column (no valid top) and the floor line is in plain view, the floor line is valid (a
    top lost to a ceiling hole does not by itself veto a floor line that is seen)."""
    fused, a, cams, _, _ = _run("ceiling_holes_room")
    truth = fused.truth
    lost = hit = 0
    for v in range(len(cams)):
        for c in range(4):
            _, tb = truth_boundaries(truth, cams[v, c], 2 * H)
            plain = plain_view(truth, cams[v, c], tb, 2, 3, True, H, depth=a["depth"][v, c])
            gone = plain & ~a["boundary_top_valid"][v, c]
            lost += int(gone.sum())
            hit += int((gone & a["boundary_bottom_valid"][v, c]).sum())
    REPORT[f"ceiling_holes_room floor recall where the top is lost (plain view {lost})"] = hit / max(lost, 1)
    assert lost > 100 and hit / lost >= LOST_TOP_RECALL, (lost, hit)


# free corners of the clean rooms: (room, what, point on the corner line, other end, wall normal, floor /
# ceiling normal), normals into the room
CORNERS = (("bedroom", "wall / floor", (0.8, 0.0, 0.0), (2.4, 0.0, 0.0), (0, 1, 0), (0, 0, 1)),
           ("bedroom", "wall / ceiling", (0.8, 0.0, 2.6), (4.0, 0.0, 2.6), (0, 1, 0), (0, 0, -1)),
           ("cluttered_room", "wall / ceiling", (1.0, -1.0, 2.8), (5.0, -1.0, 2.8), (0, 1, 0), (0, 0, -1)))


@pytest.mark.parametrize("corner", CORNERS, ids=lambda c: f"{c[0]} {c[1]}")
def test_fillet(corner):
    """A fused concave corner is rounded, as in real scans: along the corner's bisector the fused
    surface stands a few mm to a few cm in front of the clean corner, and 10 cm from the corner the
    wall is back on its plane. Measured with Embree on the fused mesh, 40 points along the corner."""
    room, what, p0, p1, n_wall, n_floor = corner
    fused = scanner.ensure_fused(room)
    caster = MeshCaster(load_building("matterport3d", fused.building_id, fused.data_root).mesh)
    p0, p1, n_wall, n_floor = (np.asarray(x, float) for x in (p0, p1, n_wall, n_floor))
    line = p0 + np.linspace(0, 1, 40)[:, None] * (p1 - p0)
    into = -(n_wall + n_floor) / np.sqrt(2)
    gap = []
    wall_off = {h: [] for h in (0.01, 0.02, 0.05, 0.10)}
    for q in line:
        f, t = caster.cast(q - 0.3 * into, into[None])
        gap.append(0.3 - t[0] if f[0] >= 0 else np.nan)
        for h in wall_off:
            f, t = caster.cast(q + h * n_floor + 0.5 * n_wall, -n_wall[None])
            wall_off[h].append(0.5 - t[0] if f[0] >= 0 else np.nan)
    gap = np.array(gap)
    med = float(np.nanmedian(gap))
    REPORT[f"fillet {room} {what}: bisector gap median mm"] = med * 1e3
    for h, vals in wall_off.items():
        REPORT[f"fillet {room} {what}: wall in front of its plane at {h * 100:g} cm, median mm"] = \
            float(np.nanmedian(vals)) * 1e3
    assert np.isfinite(gap).mean() > 0.8, (room, what)  # the corner was scanned
    assert 0.001 < med < 0.04, (room, what, med)
    assert abs(np.nanmedian(wall_off[0.10])) < 0.01, (room, what)  # back on its plane, within the waves


def test_zz_report(capsys):
    """Print the measured numbers (run with -s to see them)."""
    with capsys.disabled():
        for k, v in REPORT.items():
            print(f"  fused {k}: {v:.4f}")
