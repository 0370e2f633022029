"""bottom_boundary: the floor-wall boundary per column, from the wall's own depth, with checked
assumptions (issue 15; the per-column checks are in floor_checks.py).

Planes (issue 8). Floor and ceiling heights come from the whole panorama, once per view. Per
camera, every pixel labelled floor (ceiling) *before* the CRF fill (crf.layout_unfilled), with a
valid depth and a near-vertical normal (|n_z| >= `min_normal_z`), gives the height of its
surface in the scan-position frame: rig_offset_z + depth * sin(latitude). The camera's estimate
is the mode of those heights (bins of `height_tol_m`) refined by the median of the heights
within `height_tol_m` of it; its support is the number of such inliers over the pixels of its
lower (upper) hemisphere. The four rig cameras' estimates must agree:
- a camera's support below `min_support` -> status "too little support";
- estimates spread by more than `max_disagreement_m` -> status "cameras disagree".
A floor failure leaves the view without a floor boundary (NaN in every camera). A ceiling
failure is recorded (validity makes the view unusable for layout) but no longer stops the
reconstruction, which does not use the ceiling height.

Columns (issue 15). The wall seen at column u is at plan distance r (its pixels' depth *
cos(latitude), constant on a vertical plane) and the floor-wall line is at
    theta_b = pi/2 + atan(h_f / r)
with h_f the camera's height above the floor at the wall's foot: the column's own floor height
where the raw floor scan shows the floor edge, else the view's floor plane where it is shown to
apply. This is exact for any ceiling (sloped, vaulted) over vertical walls. A column whose wall
is not one vertical plane from the top boundary to the floor (soffit, beam, opening), whose
floor height is not shown, or whose raw floor scan disagrees is NaN, with its reason in
`column_status` (floor_checks.COLUMN_REASONS). `level_fit` records the view's ceiling top-point
heights and any second ceiling / floor level (validity's view rules).
The former view-wide formula r = h_c * tan(theta_t) (`reconstruct_bottom`) stays for reference.

Seen edges (issue 25). Where a column shows the floor-wall edge itself (the raw floor scan),
the edge is taken from what is seen at it and checked there (floor_checks.observed_floor_edge):
the wall plane right above it, the floor plane right below it, one floor height, the two
planes meeting within `observed_max_px` of the raw edge, no wall seen below that floor, and
another camera of the rig seeing the same edge point within `rig_max_px` (`rig_agreement`).
Its value is the line where those two measured planes meet (exact on clean planes, and the
clean planes' corner on a rounded fused edge). A failed reconstruction (soffit, beam, no top
boundary under a ceiling hole) does not veto it; an edge seen behind the wall at the top through
an opening in that wall (a doorway: the wall's plane reaches the floor in another column) is
another room's and is not taken. The reconstruction stays for columns where the edge is hidden.
`bottom_source` says which of the two each valid column is (3: seen on a wall behind the wall
at the top, under a soffit or a beam: top and bottom are of different walls).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.conventions import (BLENDER_DEPTH_MISS, LAYOUT_CEILING, LAYOUT_FLOOR, lon_to_column, pixel_lon_lat,
                              theta_to_row)
from v360.framework.stage import ArraySpec, Params, Stage, TaskContext, param
from v360.stages.floor_checks import (COLUMN_OK, LEVEL_FIELDS, SOURCE_NONE, SOURCE_RECONSTRUCTED, SOURCE_SEEN,
                                      SOURCE_SEEN_BEHIND, column_floor_boundary, level_heights, second_level)

N_LEVEL_FIELDS = len(LEVEL_FIELDS)

# plane_status codes (per view): the first failing test, floor before ceiling
PLANE_OK, FLOOR_SUPPORT, FLOOR_DISAGREE, CEILING_SUPPORT, CEILING_DISAGREE = 0, 1, 2, 3, 4
PURE_COVERAGE = 0.98  # matte rank 0 coverage of a pixel one label covers wholly (seen edges are measured on them)
MIN_HIT_COVERAGE = 0.5  # ... of what the pixel hits: a pinhole of a fused mesh (a sub-ray that hits nothing) mixes no
# second surface into the pixel, so its label and depth stay one surface's; most of the pixel must hit

# plane_fit entries (per camera)
FIT_FIELDS = ("ceiling_height_m", "floor_depth_m", "ceiling_support", "floor_support", "ceiling_spread_m",
              "floor_spread_m")


def pure_pixels(matte_coverage: np.ndarray) -> np.ndarray:
    """matte_coverage float (..., K) -> bool (...): one label covers the pixel wholly, up to the
    sub-rays that hit nothing (a fused mesh's pinholes), which must be under half the pixel."""
    mc = np.asarray(matte_coverage, np.float64)
    mc = np.where(np.isfinite(mc) & (mc > 0), mc, 0.0)
    hit = mc.sum(axis=-1)
    return (mc[..., 0] >= PURE_COVERAGE * hit) & (hit >= MIN_HIT_COVERAGE)


@dataclass(frozen=True)
class BottomBoundaryParams(Params):
    stage_name: ClassVar[str] = "bottom_boundary"
    min_normal_z: float = param(0.9, ge=0.0, le=1.0,
                                doc="floor / ceiling pixels need |normal z| at least this (0 = ignore normals)")
    height_tol_m: float = param(0.03, gt=0.0, le=1.0,
                                doc="histogram bin of the height mode; pixels within this of it are support (metres)")
    min_support: float = param(0.05, gt=0.0, le=1.0,
                               doc="each camera needs this fraction of its lower (upper) hemisphere to be floor "
                                   "(ceiling) at the estimated height")
    max_disagreement_m: float = param(0.03, gt=0.0,
                                      doc="the cameras' floor (ceiling) heights may differ by at most this (metres)")
    max_wall_nz: float = param(0.1, ge=0.0, lt=1.0, doc="wall pixels need |normal z| at most this (a vertical surface)")
    seen_wall_max_nz: float = param(0.6, ge=0.0, lt=1.0,
                                    doc="a seen floor edge's wall pixels need |normal z| at most this: a fused wall's "
                                        "normals wave (measured up to 0.4 on walls 3-4 m away, 0.55 at 4-5 m in the "
                                        "fused stairwell); that the wall is one vertical plane is checked on its "
                                        "depths (plane_tol_m)")
    plane_rows: int = param(4, ge=1, le=64,
                            doc="rows below the top boundary (and below the raw floor scan) that measure the wall's "
                                "distance (the column's floor height)")
    plane_tol_m: float = param(0.03, gt=0.0,
                               doc="a column's wall pixels must lie within this plus plane_tol_rel * r of the "
                                   "wall's plan distance r (metres)")
    plane_tol_rel: float = param(0.01, ge=0.0, le=0.5, doc="relative part of the wall-plane tolerance")
    max_raw_disagreement_px: float = param(2.0, gt=0.0,
                                           doc="the reconstruction may differ from the raw floor scan by at most "
                                               "this many rows where both exist")
    step_columns: int = param(3, ge=0, le=64,
                              doc="columns this close to one on another floor level are not judged (0 = no such test)")
    level_tol_m: float = param(0.05, gt=0.0,
                               doc="floor (ceiling) heights farther than this from the view's plane are another level")
    observed_max_px: float = param(1.0, gt=0.0,
                                   doc="a seen floor edge: the wall and floor planes measured at it must meet within "
                                       "this many rows of the raw floor scan")
    rig_max_px: float = param(2.0, gt=0.0,
                              doc="a seen floor edge must be seen by another camera of the rig within this many rows "
                                  "(0 cameras besides: no such test)")
    min_level_fraction: float = param(0.05, gt=0.0, le=1.0,
                                      doc="a second floor (ceiling) level needs this share of the view's seen floor "
                                          "(ceiling) area")


def plane_heights(depth: np.ndarray, layout_unfilled: np.ndarray, normal: np.ndarray | None, offset_z: float,
                  ceiling: bool, params: BottomBoundaryParams = BottomBoundaryParams()) -> tuple[np.ndarray, int]:
    """Heights of one camera's floor (ceiling) pixels in the scan-position frame.

    depth float32 (H, W), layout_unfilled uint8 (H, W) (pre-fill layout), normal float32 (H, W, 3)
    or None, offset_z: the camera's rig offset z (metres). Returns (z float64 (n,) of the qualifying
    pixels, number of pixels in the camera's upper (ceiling) or lower (floor) hemisphere).
    """
    h, w = depth.shape
    _, lat = pixel_lon_lat(h, w)
    sin = np.broadcast_to(np.sin(lat)[:, None], (h, w))
    d = np.asarray(depth, np.float64)
    cls = LAYOUT_CEILING if ceiling else LAYOUT_FLOOR
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0) & (d < BLENDER_DEPTH_MISS) & (np.asarray(layout_unfilled) == cls)
        ok &= (sin > 0) if ceiling else (sin < 0)
        if normal is not None and params.min_normal_z > 0:
            nz = np.asarray(normal, np.float64)[..., 2]
            ok &= np.isfinite(nz) & ((-nz if ceiling else nz) >= params.min_normal_z)
    hemisphere = int(np.count_nonzero(sin > 0) if ceiling else np.count_nonzero(sin < 0))
    return offset_z + d[ok] * sin[ok], hemisphere


def robust_height(z: np.ndarray, tol: float) -> tuple[float, int]:
    """Mode of heights z float (n,) in bins of `tol`, refined by the median within `tol` of it.
    Returns (height, number of inliers); (NaN, 0) for no heights."""
    z = np.asarray(z, np.float64)
    if z.size == 0:
        return float("nan"), 0
    lo = float(z.min())
    bins = np.floor((z - lo) / tol).astype(np.int64)
    ids, counts = np.unique(bins, return_counts=True)  # sparse: any spread of heights is fine
    k = int(ids[np.argmax(counts)])
    centre = lo + (k + 0.5) * tol
    near = np.abs(z - centre) <= tol
    est = float(np.median(z[near]))
    inl = np.abs(z - est) <= tol
    return est, int(inl.sum())


def fit_view_plane(depth: np.ndarray, layout_unfilled: np.ndarray, normal: np.ndarray | None, rig: np.ndarray,
                   ceiling: bool, params: BottomBoundaryParams = BottomBoundaryParams()
                   ) -> tuple[float, float, float, bool, bool]:
    """The floor (ceiling) plane of one view from its cameras.

    depth float32 (C, H, W), layout_unfilled uint8 (C, H, W), normal float32 (C, H, W, 3) or None,
    rig float64 (C, 3) camera offsets from the scan position.
    Returns (z, support, spread, enough_support, agree): z = plane height in the scan-position
    frame (median of the cameras' estimates), support = the smallest camera support, spread = max
    - min of the cameras' estimates (metres; NaN when a camera has no estimate).
    """
    est, sup = [], []
    for c in range(depth.shape[0]):
        z, n_hemi = plane_heights(depth[c], layout_unfilled[c], None if normal is None else normal[c],
                                  float(rig[c, 2]), ceiling, params)
        e, n_in = robust_height(z, params.height_tol_m)
        est.append(e)
        sup.append(n_in / n_hemi if n_hemi else 0.0)
    est_a = np.asarray(est)
    support = float(min(sup)) if sup else 0.0
    spread = float(np.ptp(est_a)) if np.isfinite(est_a).all() and est_a.size else float("nan")
    enough = support >= params.min_support
    agree = bool(np.isfinite(spread) and spread <= params.max_disagreement_m)
    z = float(np.median(est_a)) if np.isfinite(est_a).all() and est_a.size else float("nan")
    return z, support, spread, enough, agree


def reconstruct_bottom(boundary_top: np.ndarray, h_ceiling: float, h_floor: float) -> np.ndarray:
    """Exact Manhattan floor-wall boundary.

    boundary_top float (W,) theta of the ceiling-wall boundary (radians from the zenith, NaN =
    invalid); h_ceiling, h_floor > 0 metres -> boundary_bottom float64 (W,) theta (NaN where the
    top is NaN, outside (0, pi/2), or a height is not a positive finite number).
    """
    t = np.asarray(boundary_top, np.float64)
    if not (np.isfinite(h_ceiling) and np.isfinite(h_floor) and h_ceiling > 0 and h_floor > 0):
        return np.full(t.shape, np.nan)
    ok = np.isfinite(t) & (t > 0) & (t < np.pi / 2)
    r = h_ceiling * np.tan(np.where(ok, t, 0.5))
    return np.where(ok, np.pi / 2 + np.arctan2(h_floor, r), np.nan)


def view_bottom_boundary(boundary_top: np.ndarray, depth: np.ndarray, layout_unfilled: np.ndarray,
                         normal: np.ndarray | None, rig: np.ndarray,
                         params: BottomBoundaryParams = BottomBoundaryParams(),
                         boundary_bottom_raw: np.ndarray | None = None, wall_like: np.ndarray | None = None,
                         pure: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, np.ndarray]:
    """One view (all its cameras).

    boundary_top float32 (C, W), depth float32 (C, H, W), layout_unfilled uint8 (C, H, W), normal
    float32 (C, H, W, 3) or None, rig float64 (C, 3), boundary_bottom_raw float32 (C, W) or None
    (no raw floor scan), wall_like bool (C, H, W) or None (unlabelled vertical faces), pure bool
    (C, H, W) or None (every pixel): pixels wholly covered by one label up to pinholes (pure_pixels).
    Returns (boundary_bottom float32 (C, W), plane_fit float32 (C, 6) with the FIT_FIELDS (a
    plane's heights NaN where it failed), plane_status int: PLANE_OK or the first failure code,
    column_status uint8 (C, W) (floor_checks codes), level_fit float32 (C, 7) (floor_checks.LEVEL_FIELDS,
    the same in every camera), bottom_source uint8 (C, W) (floor_checks.SOURCE_*: seen, reconstructed,
    none)).
    """
    rig = np.asarray(rig, np.float64)
    zc, sc, spc, enough_c, agree_c = fit_view_plane(depth, layout_unfilled, normal, rig, True, params)
    zf, sf, spf, enough_f, agree_f = fit_view_plane(depth, layout_unfilled, normal, rig, False, params)
    status = (FLOOR_SUPPORT if not enough_f else FLOOR_DISAGREE if not agree_f else
              CEILING_SUPPORT if not enough_c else CEILING_DISAGREE if not agree_c else PLANE_OK)
    floor_ok, ceiling_ok = enough_f and agree_f, enough_c and agree_c
    n, w = np.shape(boundary_top)
    fit = np.full((n, 6), np.nan, np.float32)
    fit[:, 2], fit[:, 3], fit[:, 4], fit[:, 5] = sc, sf, spc, spf
    if ceiling_ok:
        fit[:, 0] = zc - rig[:, 2]
    if floor_ok:
        fit[:, 1] = rig[:, 2] - zf
    zf_view = zf if floor_ok else float("nan")
    nn = lambda a, c: None if a is None else a[c]  # noqa: E731
    levels = []
    for ceiling in (False, True):
        za = [level_heights(depth[c], layout_unfilled[c], nn(normal, c), float(rig[c, 2]), ceiling,
                            params.min_normal_z) for c in range(n)]
        main = (zc if ceiling_ok else float("nan")) if ceiling else zf_view
        levels.append(second_level(np.concatenate([z for z, _ in za]), np.concatenate([a for _, a in za]), main,
                                   params.level_tol_m, params.height_tol_m, params.min_level_fraction))
    (f2, f2_share), (c2, c2_share) = levels
    bottom = np.full((n, w), np.nan, np.float32)
    col_status = np.zeros((n, w), np.uint8)
    source = np.zeros((n, w), np.uint8)
    top_h = np.full((n, w), np.nan)
    seen = []
    for c in range(n):
        b, st, th, obs = column_floor_boundary(boundary_top[c], nn(boundary_bottom_raw, c), depth[c],
                                               layout_unfilled[c], nn(normal, c), nn(wall_like, c), float(rig[c, 2]),
                                               zf_view, not np.isfinite(f2), params, nn(pure, c))
        bottom[c], col_status[c], top_h[c] = b, st, th
        seen.append(obs)
    raw_all = (np.full((n, w), np.nan) if boundary_bottom_raw is None
               else np.asarray(boundary_bottom_raw, np.float64))
    agree = rig_agreement(seen, raw_all, rig, depth.shape[1], params.rig_max_px)
    for c in range(n):
        ok = seen[c]["ok"] & agree[c]
        source[c] = np.where(ok, np.where(seen[c]["behind"], SOURCE_SEEN_BEHIND, SOURCE_SEEN),
                             np.where(col_status[c] == COLUMN_OK, SOURCE_RECONSTRUCTED, SOURCE_NONE))
        bottom[c] = np.where(ok, seen[c]["theta"], bottom[c])
        col_status[c] = np.where(ok, COLUMN_OK, col_status[c])
    level = np.full(N_LEVEL_FIELDS, np.nan, np.float32)
    th = top_h[np.isfinite(top_h)]
    if th.size and np.isfinite(zf_view):
        level[0], level[1] = np.percentile(th, 5) - zf_view, np.percentile(th, 95) - zf_view
    level[2], level[3] = (c2 - zf_view if np.isfinite(zf_view) else np.nan), c2_share
    level[4], level[5] = f2 - zf_view, f2_share
    if th.size and ceiling_ok:  # the share of ceiling-wall points on the ceiling's levels (steps, not slopes)
        on = np.abs(th - zc) <= params.level_tol_m
        if np.isfinite(c2):
            on |= np.abs(th - c2) <= params.level_tol_m
        level[6] = on.mean()
    return bottom, fit, status, col_status, np.broadcast_to(level, (n, N_LEVEL_FIELDS)).copy(), source


def rig_agreement(seen: list, raw: np.ndarray, rig: np.ndarray, height: int, max_px: float) -> np.ndarray:
    """Rig agreement of the seen floor edges (issue 25). seen: per camera the dict of
    floor_checks.observed_floor_edge; raw float64 (C, W) the raw floor scans (theta); rig (C, 3).
    A seen edge point (plan distance r, floor height z in the scan frame) is projected into every
    other camera; it agrees when at least one other camera's raw floor scan at that column is
    within max_px rows of it, and no other camera whose own seen edge passed its checks there
    puts it more than max_px away. A single camera: every seen edge agrees. -> bool (C, W)."""
    n, w = raw.shape
    out = np.ones((n, w), bool)
    if n < 2:
        return out
    lon, _ = pixel_lon_lat(height, w)
    hor = np.stack([np.sin(lon), np.cos(lon)], 1)  # (W, 2)
    for c in range(n):
        ok = seen[c]["ok"]
        if not ok.any():
            continue
        j = np.flatnonzero(ok)
        p = rig[c, :2][None, :] + seen[c]["r"][j, None] * hor[j]  # plan points in the scan frame
        zf = seen[c]["z"][j]
        confirmed = np.zeros(j.size, bool)
        contradicted = np.zeros(j.size, bool)
        for c2 in range(n):
            if c2 == c:
                continue
            d = p - rig[c2, :2][None, :]
            rho = np.hypot(d[:, 0], d[:, 1])
            theta = np.pi / 2 + np.arctan2(rig[c2, 2] - zf, rho)
            col = np.floor(lon_to_column(np.arctan2(d[:, 0], d[:, 1]), w)).astype(np.int64) % w
            y = theta_to_row(theta, height)
            with np.errstate(invalid="ignore"):
                confirmed |= np.abs(theta_to_row(raw[c2, col], height) - y) <= max_px
                contradicted |= seen[c2]["ok"][col] & (np.abs(theta_to_row(seen[c2]["theta"][col], height) - y) > max_px)
        out[c, j] = confirmed & ~contradicted
    return out


def plane_status_text(status: int, plane_fit: np.ndarray) -> str:
    """Why a view's floor boundary is invalid, e.g. 'floor_height: 3% support' or
    'floor_height: cameras disagree by 0.31 m'; '' for PLANE_OK. plane_fit float (6,) (one camera)."""
    f = np.asarray(plane_fit, np.float64)
    if status == FLOOR_SUPPORT:
        return f"floor_height: {100 * f[3]:.0f}% support"
    if status == FLOOR_DISAGREE:
        return f"floor_height: cameras disagree by {f[5]:.2f} m"
    if status == CEILING_SUPPORT:
        return f"ceiling_height: {100 * f[2]:.0f}% support"
    if status == CEILING_DISAGREE:
        return f"ceiling_height: cameras disagree by {f[4]:.2f} m"
    return ""


def run(ctx: TaskContext) -> None:
    """Reads edge_scan.boundary_top / boundary_bottom_raw (V, 4, W), crf.layout_unfilled (V, 4, H,
    W), render.depth (V, 4, H, W), render.normal (V, 4, H, W, 3), render.matte_label /
    matte_coverage (V, 4, H, W, K) (unlabelled vertical faces count as wall) and the rig offsets
    (ctx.rig, (4, 3)); writes boundary_bottom float32 (V, 4, W), plane_fit float32 (V, 4, 6),
    plane_status uint8 (V, 4), column_status uint8 (V, 4, W), level_fit float32 (V, 4, 7), bottom_source
    uint8 (V, 4, W)."""
    from v360.stages.edge_scan import unlabelled_walls

    top = ctx.read("boundary_top")
    raw = ctx.read("boundary_bottom_raw")
    unfilled = ctx.read("layout_unfilled")
    depth = ctx.read("depth")
    normal = ctx.read("normal")
    ml, mc = ctx.read("matte_label"), ctx.read("matte_coverage")
    rig = np.asarray(ctx.rig, np.float64)
    n, cams = top.shape[:2]
    out = np.full(top.shape, np.nan, np.float32)
    fit = np.full((n, cams, 6), np.nan, np.float32)
    status = np.zeros((n, cams), np.uint8)
    col = np.zeros(top.shape, np.uint8)
    level = np.full((n, cams, N_LEVEL_FIELDS), np.nan, np.float32)
    source = np.zeros(top.shape, np.uint8)
    for i in range(n):
        wl = np.stack([unlabelled_walls(ml[i, c], mc[i, c], normal[i, c], ctx.params.max_wall_nz)
                       for c in range(cams)])
        pure = pure_pixels(mc[i])
        out[i], fit[i], st, col[i], level[i], source[i] = view_bottom_boundary(top[i], depth[i], unfilled[i],
                                                                               normal[i], rig, ctx.params, raw[i], wl,
                                                                               pure)
        status[i] = st
        if st in (FLOOR_SUPPORT, FLOOR_DISAGREE):
            ctx.warn(f"bottom_boundary: {plane_status_text(st, fit[i, 0])}; no floor boundary for this view",
                     view=ctx.views[i])
    ctx.write("boundary_bottom", out)
    ctx.write("plane_fit", fit)
    ctx.write("plane_status", status)
    ctx.write("column_status", col)
    ctx.write("level_fit", level)
    ctx.write("bottom_source", source)


STAGE = Stage(
    name="bottom_boundary",
    inputs=("boundary_top", "boundary_bottom_raw", "layout_unfilled", "depth", "normal", "matte_label",
            "matte_coverage"),
    outputs=(
        ArraySpec("boundary_bottom", "float32", ("W",), fill=np.nan,
                  doc="θ of the floor–wall boundary per column: where the edge is seen, the line where the wall and floor planes measured at it meet; where hidden, reconstructed from the wall's depth and the floor height (NaN = invalid: column_status says why; bottom_source says which)"),
        ArraySpec("plane_fit", "float32", (6,), fill=np.nan,
                  doc="ceiling height above / floor depth below the camera (m, NaN = not estimated), ceiling / "
                      "floor support (fraction of the hemisphere), ceiling / floor camera spread (m)"),
        ArraySpec("plane_status", "uint8", (), fill=0,
                  doc="per view: 0 planes ok, 1 floor too little support, 2 floor cameras disagree, "
                      "3 ceiling too little support, 4 ceiling cameras disagree"),
        ArraySpec("column_status", "uint8", ("W",), fill=0,
                  doc="per column: 0 floor boundary checked (seen or reconstructed), else the reconstruction's reason: 1 no top boundary, 2 no floor plane, 3 no wall "
                      "depth, 4 wall not one vertical plane, 5 floor height not shown, 6 raw floor scan "
                      "disagrees, 7 wall below the floor line, 8 beside a column on another floor level"),
        ArraySpec("level_fit", "float32", (7,), fill=np.nan,
                  doc="per view: ceiling-wall point heights above the floor (5th, 95th percentile, m), second "
                      "ceiling level above the floor (m, NaN = none) and its pixel share, second floor level "
                      "relative to the floor (m, NaN = none) and its share, the share of ceiling-wall points "
                      "on the ceiling's levels (NaN = no ceiling plane)"),
        ArraySpec("bottom_source", "uint8", ("W",), fill=0,
                  doc="per column: where boundary_bottom comes from: 0 none (invalid), 1 the floor edge seen in "
                      "the column and checked there, 2 reconstructed from the wall under the top boundary (the "
                      "edge hidden), 3 seen, on a wall behind the wall at the top (a soffit's or a beam's face: "
                      "the two boundaries are of different walls, corners use neither)"),
    ),
    params=BottomBoundaryParams,
    version="6",
    run=run,
    doc="floor boundary per column from the wall's depth and the floor height, each assumption checked",
)
