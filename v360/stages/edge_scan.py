"""edge_scan: ceiling-wall and floor-wall boundaries per column, at sub-pixel precision.

Per column of the filled layout map (crf.layout):
- top: the first ceiling -> wall transition scanning top-down (ceiling at row v, wall at v + 1);
- raw bottom: the first floor -> wall transition scanning bottom-up (floor at v, wall at v - 1).
The hard transition lies on the row edge between the two row centres (y = v + 1 for the top,
y = v for the bottom; y is the continuous row coordinate, 0 at the top edge of row 0, and
theta = pi * y / H, conventions.row_to_theta).

Sub-pixel refinement: the render's anti-aliased matte coverage gives, per pixel, the fraction
of the pixel covered by ceiling (floor) surfaces (matte labels mapped through the label tables
to layout classes). Over a window of 2 * `refine_half_window` rows straddling the hard
transition, if the window is clean (first row all ceiling, last row none, the fraction never
increasing downwards), the boundary is y = first row + sum of the ceiling fractions (the area
of the pixel column above the boundary). Otherwise the hard row edge is kept.

Evidence: a transition only counts if the ceiling (floor) run it ends contains at least
`min_evidence_px` pixels that were labelled ceiling (floor) *before* the CRF fill
(crf.layout_unfilled), so a boundary cannot be invented by the fill alone (e.g. a view whose
ceiling is unlabelled). And every transition needs evidence of its own, at the transition: a
pre-fill ceiling (floor) pixel within `local_evidence_rows` rows on its side and a pre-fill wall
pixel within as many rows on the other side, or, for an unlabelled wall, the last pre-fill
ceiling (floor) pixel right next to a pixel of an unlabelled face (matte rank 0 label -1) whose
normal is that of a vertical surface (|n_z| <= `max_vertical_nz`; labelled furniture fronts do
not count). A transition the CRF fill alone supports (beside an unlabelled
wall, inside an unlabelled ceiling patch) is no boundary (issue 8).

Continuity (issue 25): a filled pixel only extends a surface its depth continues. The filled
ceiling (floor) pixels after the run's last pre-fill ceiling (floor) pixel must lie on the line
(plan distance, height) traced by the run's last `continuity_rows` pre-fill pixels (a flat or
sloped ceiling is a line in a column's vertical plane), and the filled wall pixels before the
first pre-fill wall pixel at that wall's plan distance, within `continuity_tol_m` +
`continuity_tol_rel` * depth. What continues neither (a handrail, curtain rail or pendant lamp
under the ceiling line, filled as ceiling by its downward underside, as wall by its front) is
"other": a gap of up to `max_gap_rows` rows keeps the boundary at the line where the ceiling
(floor) line and the wall plane seen either side meet, if it falls inside the gap; a wider gap,
or a meeting line outside it, leaves the column without a boundary. Never on the object.

Placement (top only, issue 25): a top boundary must be placeable from its wall. If the wall under
it (its first `continuity_rows` pre-fill wall pixels) stood `wall_offset_m` off its plane, the
ceiling-wall corner would move along the column by wall_offset_m / |cos| (cos between the column's
horizontal direction and the wall's horizontal normal), i.e. by that times cos(theta) sin(theta) /
rho in theta (rho: the wall's plan distance). Where that is more than `max_offset_shift_px` rows
(a wall passing a few cm beside the camera, seen at grazing incidence; a face labelled wall that is
not vertical: a beam's underside, a rounded edge), the column has no top boundary
(`boundary_top_status` 3): a fused scan is only right to about a centimetre, and there a
centimetre is many rows.

First line (top only, issue 25): where a scan hole above the transition's ceiling run may hide the
column's first ceiling -> wall line, the column has no top (status 4; top_checks.first_line_hidden).

Filtering (top only): per column, the median of its valid neighbours in a circular window of
`median_window` columns (the column itself excluded; NaN neighbours: no transition, no
evidence, are left out) and the MAD of those neighbours around it; the column is rejected if it
deviates by more than `mad_threshold` scaled MADs (1.4826 MAD, never less than
`min_deviation_px`), and also if fewer than `min_neighbours` neighbours are valid: a column that
cannot be judged is invalid, never kept by default. A local MAD keeps real occlusion jumps (the
neighbours then spread widely) and needs no column far away. Rejected columns become NaN in
`boundary_top`; accepted columns keep their own (raw) value: nothing is silently replaced by the
median. `boundary_top_raw` / `boundary_bottom_raw` keep the scans.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.conventions import BLENDER_DEPTH_MISS, LAYOUT_CEILING, LAYOUT_FLOOR, LAYOUT_WALL, pixel_lon_lat, row_to_theta
from v360.labels.tables import tables_for
from v360.framework.stage import ArraySpec, ConfigError, Params, Stage, TaskContext, param
from v360.stages.top_checks import first_line_hidden

MAD_SCALE = 1.4826  # MAD -> standard deviation for Gaussian noise
# boundary_top_status codes (per column)
TOP_KEPT, TOP_NONE, TOP_REJECTED, TOP_UNPLACEABLE, TOP_HIDDEN = 0, 1, 2, 3, 4
TOP_REASONS = {TOP_KEPT: "kept", TOP_NONE: "no ceiling-wall transition with its evidence and continuity",
               TOP_REJECTED: "rejected against its neighbours (MAD, or too few to judge)",
               TOP_UNPLACEABLE: "wall under it not placeable: a wall offset of wall_offset_m moves it too far",
               TOP_HIDDEN: "not the first line: above it a wall whose top is unseen (a scan hole) may hide one"}
MIN_VERTICAL_NH = 0.5  # mean horizontal normal length of a wall that is vertical enough to place a top on


@dataclass(frozen=True)
class EdgeScanParams(Params):
    stage_name: ClassVar[str] = "edge_scan"
    subpixel: bool = param(True, doc="refine transitions with the matte coverage")
    refine_half_window: int = param(3, ge=1, le=16, doc="rows each side of the hard transition used for refinement")
    clean_tol: float = param(0.02, ge=0.0, lt=0.5, doc="coverage tolerance of the 'clean window' test")
    min_evidence_px: int = param(1, ge=0, doc="pre-fill ceiling (floor) pixels required in the run above (below) a transition")
    median_window: int = param(7, ge=1, doc="circular median filter width along columns (odd)")
    mad_threshold: float = param(3.5, gt=0.0, doc="reject columns deviating more than this many scaled MADs")
    min_deviation_px: float = param(1.0, ge=0.0, doc="deviations below this (rows) are never rejected")
    local_evidence_rows: int = param(3, ge=0, le=64,
                                     doc="a transition needs pre-fill ceiling (floor) and wall pixels within this "
                                         "many rows on their sides (0 = no such test)")
    min_neighbours: int = param(4, ge=1, doc="valid neighbours in the median window needed to judge a column")
    max_vertical_nz: float = param(0.1, ge=0.0, lt=1.0,
                                   doc="an unlabelled face with |normal z| up to this right at the transition "
                                       "is wall evidence (0 = only wall labels are)")

    floor_transitions: int = param(3, ge=1, le=16,
                                   doc="floor -> wall transitions judged per column bottom-up: one without evidence "
                                       "or at a step's riser gives way to the next (1 = the first only)")
    continuity_rows: int = param(4, ge=0, le=64,
                                 doc="pre-fill ceiling (floor, wall) pixels next to the filled ones at a transition "
                                     "that the filled ones must continue (0 = no continuity test)")
    continuity_tol_m: float = param(0.03, gt=0.0,
                                    doc="a filled pixel continues a surface within this plus continuity_tol_rel * "
                                        "its depth (metres)")
    continuity_tol_rel: float = param(0.01, ge=0.0, le=0.5, doc="relative part of the continuity tolerance")
    max_gap_rows: int = param(2, ge=0, le=16,
                              doc="rows of filled pixels that continue neither surface (a thin object) a boundary "
                                  "may bridge, at the line where the surfaces either side meet (0 = none)")
    wall_offset_m: float = param(0.01, ge=0.0,
                                 doc="a top boundary is kept only if the wall under it standing this far off its "
                                     "plane (a fused scan's waves, fillets, rounded edges) moves it by at most "
                                     "max_offset_shift_px rows (0 = no test)")
    max_offset_shift_px: float = param(1.0, gt=0.0,
                                       doc="rows a top boundary may move for a wall wall_offset_m off its plane")

    def check(self) -> None:
        if self.median_window % 2 != 1:
            raise ConfigError(f"edge_scan.median_window = {self.median_window}: must be odd")
        if self.min_neighbours > self.median_window - 1:
            raise ConfigError(f"edge_scan.min_neighbours = {self.min_neighbours}: a window of "
                              f"{self.median_window} columns has only {self.median_window - 1} neighbours")


def layout_fractions(matte_label: np.ndarray, matte_coverage: np.ndarray, tables) -> np.ndarray:
    """Per-pixel coverage fraction of each layout class from the matte ranks.

    matte_label int32 (H, W, K), matte_coverage float32 (H, W, K), tables: label_remap.LabelTables
    -> float32 (H, W, 5): fraction of the covered area that is [unused 0, ceiling, wall, floor,
    other] (sums to 1 where there is coverage, 0 where none). Unknown and unlabelled source
    labels count as other.
    """
    lut = tables.source_layout()
    idx, unknown = tables.index(matte_label)
    cls = np.where(unknown, 4, lut[idx])
    cov = np.asarray(matte_coverage, np.float64)
    cov = np.where(np.isfinite(cov) & (cov > 0), cov, 0.0)
    total = cov.sum(axis=-1)
    out = np.zeros(cov.shape[:-1] + (5,), np.float64)
    for c in range(1, 5):
        out[..., c] = np.where(cls == c, cov, 0.0).sum(axis=-1)
    out /= np.where(total > 0, total, 1.0)[..., None]
    return out.astype(np.float32)


def unlabelled_walls(matte_label: np.ndarray, matte_coverage: np.ndarray, normal: np.ndarray,
                     max_nz: float) -> np.ndarray:
    """Pixels of unlabelled vertical surfaces: matte rank 0 is an unlabelled face (label -1 with
    coverage) and |normal z| <= max_nz. matte_label int32 (H, W, K), matte_coverage float32
    (H, W, K), normal float32 (H, W, 3) -> bool (H, W). Labelled furniture fronts are not in it."""
    nz = np.asarray(normal, np.float64)[..., 2]
    with np.errstate(invalid="ignore"):
        return ((np.asarray(matte_label)[..., 0] == -1) & (np.asarray(matte_coverage)[..., 0] > 0)
                & np.isfinite(nz) & (np.abs(nz) <= max_nz) & (np.abs(np.asarray(normal)).sum(-1) > 0))


def _continues(layout, unfilled, geo, v, upper, lower, params, wall_like=None, columns=None):
    """Continuity of the filled pixels at the transition below row v (W,) (issue 25).

    Filled `upper` pixels after the run's last pre-fill `upper` pixel extend it only while they lie
    on the line (plan distance, height) that its last `continuity_rows` pre-fill pixels trace in
    the column (a ceiling, flat or sloped, is a line in the column's vertical plane); filled wall
    pixels before the first pre-fill wall pixel belong to the wall only at its plan distance. What
    continues neither (a handrail, curtain rail or lamp under the ceiling line, filled as ceiling
    by its underside or as wall by its front) is "other": a gap. A gap of at most
    `max_gap_rows` rows keeps the boundary at the line where the two surfaces seen either side
    meet, if that line falls inside the gap; otherwise the column has no boundary. geo: (rho, z)
    float64 (H, W) plan distance and height relative to the camera (NaN = no depth).
    Returns (ok bool (W,), y float64 (W,): the meeting line's row where a gap was bridged, else NaN)."""
    rho, z = geo
    h, w = layout.shape
    ok = np.ones(w, bool)
    y_out = np.full(w, np.nan)
    m = params.continuity_rows
    sign = 1.0 if upper == LAYOUT_CEILING else -1.0  # the floor scan runs on the flipped panorama
    tol_of = lambda d: params.continuity_tol_m + params.continuity_tol_rel * d  # noqa: E731
    for j in (range(w) if columns is None else columns):
        vj = int(v[j])
        pre_up = np.flatnonzero(unfilled[: vj + 1, j] == upper)
        if pre_up.size == 0:
            continue
        last = int(pre_up[-1])
        ref = pre_up[-m:]
        ref = ref[np.isfinite(z[ref, j])]
        if ref.size == 0:
            ok[j] = last == vj
            continue
        rr, zz = rho[ref, j], z[ref, j]
        if ref.size >= 3 and np.ptp(rr) > 1e-6:
            b, a = np.polyfit(rr, zz, 1)
        else:
            b, a = 0.0, float(zz[-1])
        cont_up = last  # the last row that continues the upper surface
        for r in range(last + 1, vj + 1):
            d = np.hypot(rho[r, j], z[r, j])
            if not (abs(z[r, j] - (a + b * rho[r, j])) <= tol_of(d)):  # NaN fails too
                break
            cont_up = r
        # the first pre-fill wall pixel after the transition, and the wall's plan distance there
        below = np.arange(vj + 1, min(h, vj + 1 + params.local_evidence_rows))
        pre_lo = unfilled[below, j] == lower
        if wall_like is not None:
            pre_lo |= wall_like[below, j]
        if lower != LAYOUT_WALL or not pre_lo.any():
            ok[j] = cont_up == vj
            continue
        first = int(below[np.flatnonzero(pre_lo)[0]])
        refs = np.arange(first, min(h, first + m))
        is_wall = unfilled[refs, j] == lower
        if wall_like is not None:
            is_wall |= wall_like[refs, j]
        refs = refs[is_wall & np.isfinite(rho[refs, j])]
        if refs.size == 0:
            ok[j] = cont_up == vj
            continue
        r_w = float(np.median(rho[refs, j]))
        cont_lo = first  # the first row that continues the wall, going up from `first`
        for r in range(first - 1, vj, -1):
            if not (abs(rho[r, j] - r_w) <= tol_of(r_w)):
                break
            cont_lo = r
        gap = cont_lo - cont_up - 1
        if gap <= 0:
            continue
        if gap > params.max_gap_rows:
            ok[j] = False
            continue
        z_meet = a + b * r_w  # the upper surface's line at the wall
        y_meet = np.arctan2(r_w, sign * z_meet) * h / np.pi if sign * z_meet > 0 else np.nan
        if np.isfinite(y_meet) and cont_up + 0.5 <= y_meet <= cont_lo + 0.5:
            y_out[j] = y_meet
        else:
            ok[j] = False
    return ok, y_out


def _scan_down(layout: np.ndarray, unfilled: np.ndarray | None, frac: np.ndarray | None,
               upper: int, lower: int, params: EdgeScanParams, wall_like: np.ndarray | None = None,
               geo: tuple | None = None, tries: int = 1) -> np.ndarray:
    """First upper -> lower transition scanning top-down. wall_like bool (H, W) or None
    (unlabelled_walls); geo: (rho, z) (H, W) of the pixels or None (no continuity test); tries:
    transitions judged per column (the floor scan: a transition without evidence, or at a step's
    riser, whose lower run ends in the upper class again, gives way to the next one).
    -> y float64 (W,), NaN = none."""
    h, w = layout.shape
    if h < 2:
        return np.full(w, np.nan)
    up = layout == upper
    trans = up[:-1] & (layout[1:] == lower)
    any_t = trans.any(axis=0)
    v = np.argmax(trans, axis=0)  # last row of the upper run
    cols = np.arange(w)
    has, y_gap = _judge(layout, unfilled, geo, v, upper, lower, params, wall_like, steps=tries > 1)
    has &= any_t
    for _ in range(tries - 1):
        retry = any_t & ~has
        if not retry.any():
            break
        trans[v[retry], cols[retry]] = False
        any_t = trans.any(axis=0)
        v = np.where(retry, np.argmax(trans, axis=0), v)
        again, y_again = _judge(layout, unfilled, geo, v, upper, lower, params, wall_like, steps=True)
        has = np.where(retry, again & any_t, has)
        y_gap = np.where(retry, y_again, y_gap)
    y = (v + 1).astype(np.float64)
    if frac is not None and params.subpixel:
        r = params.refine_half_window
        a = v + 1 - r
        rows = a[None, :] + np.arange(2 * r)[:, None]  # (2r, W)
        inside = (a >= 0) & (v + r < h)
        f = frac[np.clip(rows, 0, h - 1), cols[None, :]].astype(np.float64)
        tol = params.clean_tol
        clean = inside & (f[0] >= 1 - tol) & (f[-1] <= tol) & np.all(np.diff(f, axis=0) <= tol, axis=0)
        ys = a + np.clip(f, 0.0, 1.0).sum(axis=0)
        clean &= np.abs(ys - y) <= 1.0
        y = np.where(clean, ys, y)
    y = np.where(np.isfinite(y_gap), y_gap, y)  # a bridged gap: where the surfaces either side meet
    return np.where(has, y, np.nan)


def _judge(layout, unfilled, geo, v, upper, lower, params, wall_like, steps: bool) -> np.ndarray:
    """bool (W,): the transition below row v (W,) of each column has its evidence (module doc),
    its filled pixels continue their surfaces (_continues) and, with `steps`, its lower run does
    not end in the upper class again (a step's riser between two floors)."""
    h, w = layout.shape
    cols = np.arange(w)
    up = layout == upper
    ok = np.ones(w, bool)
    if unfilled is not None and params.min_evidence_px > 0:
        rows = np.arange(h)[:, None]
        last_non = np.maximum.accumulate(np.where(~up, rows, -1), axis=0)
        start = last_non[v, cols] + 1
        ev = np.cumsum(unfilled == upper, axis=0)
        count = ev[v, cols] - np.where(start > 0, ev[np.maximum(start - 1, 0), cols], 0)
        ok &= count >= params.min_evidence_px
    if unfilled is not None and params.local_evidence_rows > 0:
        r = params.local_evidence_rows
        above = v[None, :] - np.arange(r)[:, None]  # rows v, v-1, ... (the upper side)
        below = v[None, :] + 1 + np.arange(r)[:, None]  # rows v+1, ... (the lower side)
        up_ok = ((above >= 0) & (unfilled[np.clip(above, 0, h - 1), cols[None, :]] == upper)).any(axis=0)
        lo_ok = ((below < h) & (unfilled[np.clip(below, 0, h - 1), cols[None, :]] == lower)).any(axis=0)
        if wall_like is not None:
            # an unlabelled wall: right at the transition, pre-fill ceiling (floor) meets an
            # unlabelled surface whose normal says it is vertical
            nxt = np.minimum(v + 1, h - 1)
            lo_ok |= (unfilled[v, cols] == upper) & wall_like[nxt, cols] & (v + 1 < h)
        ok &= up_ok & lo_ok
    if steps and unfilled is not None:  # with the evidence tests (without: the plain first transition)
        rows = np.arange(h)[:, None]
        after = (rows > v[None, :]) & (layout != lower)
        end = np.where(after.any(axis=0), np.argmax(after, axis=0), h - 1)
        ok &= ~(after.any(axis=0) & (layout[end, cols] == upper))
    y_gap = np.full(w, np.nan)
    if unfilled is not None and geo is not None and params.continuity_rows > 0:
        cont, y_gap = _continues(layout, unfilled, geo, v, upper, lower, params, wall_like, np.flatnonzero(ok))
        ok &= cont
    return ok, y_gap


def scan_boundaries(layout: np.ndarray, layout_unfilled: np.ndarray | None = None,
                    fractions: np.ndarray | None = None,
                    params: EdgeScanParams = EdgeScanParams(),
                    wall_like: np.ndarray | None = None,
                    depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw boundary scans in rows.

    layout uint8 (H, W) (1 ceiling, 2 wall, 3 floor, 0 none); layout_unfilled uint8 (H, W) (the
    pre-fill map, for the evidence test; None = no test); fractions float32 (H, W, 5) from
    layout_fractions (None = no sub-pixel refinement); wall_like bool (H, W) from unlabelled_walls
    (None = unlabelled vertical surfaces are no wall evidence); depth float32 (H, W) radial depth
    (None = no continuity test of the filled pixels at a transition, see _continues).
    Returns y_top, y_bottom float64 (W,): continuous row coordinate of the first ceiling -> wall
    transition top-down and of the first floor -> wall transition bottom-up (NaN = none).
    """
    lay = np.asarray(layout)
    h, _ = lay.shape
    unf = None if layout_unfilled is None else np.asarray(layout_unfilled)
    fc = None if fractions is None else fractions[..., LAYOUT_CEILING]
    ff = None if fractions is None else fractions[..., LAYOUT_FLOOR]
    wl = None if wall_like is None else np.asarray(wall_like, bool)
    geo = None
    if depth is not None:
        _, lat = pixel_lon_lat(h, lay.shape[1])
        d = np.asarray(depth, np.float64)
        with np.errstate(invalid="ignore"):
            d = np.where(np.isfinite(d) & (d > 0) & (d < BLENDER_DEPTH_MISS), d, np.nan)
        geo = (d * np.cos(lat)[:, None], d * np.sin(lat)[:, None])
    y_top = _scan_down(lay, unf, fc, LAYOUT_CEILING, LAYOUT_WALL, params, wl, geo)
    y_b = _scan_down(lay[::-1], None if unf is None else unf[::-1], None if ff is None else ff[::-1],
                     LAYOUT_FLOOR, LAYOUT_WALL, params, None if wl is None else wl[::-1],
                     None if geo is None else (geo[0][::-1], geo[1][::-1]), params.floor_transitions)
    return y_top, h - y_b


def top_offset_shift(y_top: np.ndarray, layout_unfilled: np.ndarray, depth: np.ndarray, normal: np.ndarray,
                     wall_like: np.ndarray | None, params: EdgeScanParams = EdgeScanParams()) -> np.ndarray:
    """Rows each top boundary would move if the wall under it stood params.wall_offset_m off its
    plane (module doc, "Placement"). y_top float64 (W,) rows (NaN = none), layout_unfilled uint8
    (H, W), depth float32 (H, W) radial, normal float32 (H, W, 3) world, wall_like bool (H, W) or
    None -> float64 (W,): NaN where there is no top or no wall depth under it (nothing to judge),
    inf where the wall pixels are not vertical (mean horizontal normal shorter than
    MIN_VERTICAL_NH)."""
    h, w = depth.shape
    lon, lat = pixel_lon_lat(h, w)
    col_dir = np.stack([np.sin(lon), np.cos(lon)], 1)  # horizontal direction of each column (conventions)
    d_all = np.asarray(depth, np.float64)
    n_all = np.asarray(normal, np.float64)
    m = max(params.continuity_rows, 1)
    out = np.full(w, np.nan)
    for j in np.flatnonzero(np.isfinite(y_top)):
        rows = np.arange(int(np.floor(y_top[j])), min(h, int(np.floor(y_top[j])) + m))
        rows = rows[rows >= 0]
        is_wall = layout_unfilled[rows, j] == LAYOUT_WALL
        if wall_like is not None:
            is_wall |= wall_like[rows, j]
        d = d_all[rows, j]
        with np.errstate(invalid="ignore"):
            is_wall &= np.isfinite(d) & (d > 0) & (d < BLENDER_DEPTH_MISS) & np.isfinite(n_all[rows, j]).all(-1)
        if not is_wall.any():
            continue
        rows = rows[is_wall]
        n_h = n_all[rows, j, :2].mean(axis=0)
        n_len = float(np.hypot(*n_h))
        if n_len < MIN_VERTICAL_NH:
            out[j] = np.inf
            continue
        cos = abs(float(col_dir[j] @ n_h)) / n_len
        rho = float(np.median(d_all[rows, j] * np.cos(lat[rows])))
        th = np.pi * y_top[j] / h
        shift = abs(np.cos(th) * np.sin(th)) / max(rho, 1e-6) * params.wall_offset_m / max(cos, 1e-9)
        out[j] = shift * h / np.pi
    return out


def circular_neighbours(x: np.ndarray, window: int) -> np.ndarray:
    """The window - 1 circular neighbours of each column (the column itself left out).
    float64 (W,) -> (window - 1, W)."""
    x = np.asarray(x, np.float64)
    k = window // 2
    return np.stack([np.roll(x, s) for s in range(-k, k + 1) if s != 0]) if k else np.empty((0,) + x.shape)


def reject_outliers(y: np.ndarray, params: EdgeScanParams = EdgeScanParams()) -> tuple[np.ndarray, np.ndarray]:
    """MAD outlier rejection against the median of each column's valid neighbours.

    y float64 (W,) rows (NaN = none) -> (y_kept float64 (W,) with rejected columns NaN,
    rejected bool (W,)): columns with fewer than min_neighbours valid neighbours, or deviating
    from their neighbours' median by more than max(mad_threshold * 1.4826 * MAD, min_deviation_px)
    with MAD the neighbours' median absolute deviation from that median.
    """
    y = np.asarray(y, np.float64)
    nb = circular_neighbours(y, params.median_window)
    count = np.isfinite(nb).sum(axis=0)
    judged = np.isfinite(y) & (count >= params.min_neighbours)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods -> NaN
        med = np.nanmedian(nb, axis=0)
        mad = np.nanmedian(np.abs(nb - med[None, :]), axis=0)
    thr = np.maximum(params.mad_threshold * MAD_SCALE * np.where(judged, mad, 0.0), params.min_deviation_px)
    with np.errstate(invalid="ignore"):
        outlier = judged & (np.abs(y - med) > thr)
    rejected = np.isfinite(y) & (~judged | outlier)
    return np.where(rejected, np.nan, y), rejected


def edge_scan(layout: np.ndarray, layout_unfilled: np.ndarray | None = None, fractions: np.ndarray | None = None,
              params: EdgeScanParams = EdgeScanParams(), wall_like: np.ndarray | None = None,
              depth: np.ndarray | None = None, normal: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Boundaries of one panorama (inputs as in scan_boundaries; normal float32 (H, W, 3) world
    normals, with depth and layout_unfilled for the placement test, None = no test).

    Returns float32 (W,) arrays of theta (radians from the zenith): boundary_top (filtered, NaN
    where none, rejected or not placeable), boundary_top_raw, boundary_bottom_raw (NaN where
    none); boundary_top_status uint8 (W,) (TOP_REASONS).
    """
    h = np.asarray(layout).shape[0]
    y_top, y_bot = scan_boundaries(layout, layout_unfilled, fractions, params, wall_like, depth)
    status = np.where(np.isfinite(y_top), TOP_KEPT, TOP_NONE).astype(np.uint8)
    hidden = first_line_hidden(layout, y_top)
    status[hidden] = TOP_HIDDEN
    y_top_seen = np.where(hidden, np.nan, y_top)
    y_placed = y_top_seen
    if params.wall_offset_m > 0 and normal is not None and depth is not None and layout_unfilled is not None:
        shift = top_offset_shift(y_top_seen, np.asarray(layout_unfilled), np.asarray(depth), np.asarray(normal),
                                 None if wall_like is None else np.asarray(wall_like, bool), params)
        with np.errstate(invalid="ignore"):
            unplaceable = shift > params.max_offset_shift_px
        status[unplaceable] = TOP_UNPLACEABLE
        # an unplaceable column is no neighbour either: its row says nothing about the line
        y_placed = np.where(unplaceable, np.nan, y_top_seen)
    kept, rejected = reject_outliers(y_placed, params)
    status[rejected] = TOP_REJECTED
    f32 = lambda y: row_to_theta(y, h).astype(np.float32)  # noqa: E731
    return {"boundary_top": f32(kept), "boundary_top_raw": f32(y_top), "boundary_bottom_raw": f32(y_bot),
            "boundary_top_status": status}


def run(ctx: TaskContext) -> None:
    """Reads crf.layout / layout_unfilled (V, 4, H, W), render.matte_label / matte_coverage
    (V, 4, H, W, K), render.normal (V, 4, H, W, 3), render.depth (V, 4, H, W); writes boundary_top, boundary_top_raw, boundary_bottom_raw float32 (V, 4, W) and boundary_top_status
    uint8 (V, 4, W)."""

    tables = tables_for(ctx)
    layout = ctx.read("layout")
    unfilled = ctx.read("layout_unfilled")
    walls = ctx.params.max_vertical_nz > 0
    ml = ctx.read("matte_label") if ctx.params.subpixel or walls else None
    mc = ctx.read("matte_coverage") if ctx.params.subpixel or walls else None
    normal = ctx.read("normal") if walls or ctx.params.wall_offset_m > 0 else None
    depth = ctx.read("depth") if ctx.params.continuity_rows > 0 else None
    n, cams, _, w = layout.shape
    out = {k: np.full((n, cams, w), np.nan, np.float32) for k in ("boundary_top", "boundary_top_raw", "boundary_bottom_raw")}
    out["boundary_top_status"] = np.full((n, cams, w), TOP_NONE, np.uint8)
    for i in range(n):
        for c in range(cams):
            frac = layout_fractions(ml[i, c], mc[i, c], tables) if ctx.params.subpixel else None
            wl = unlabelled_walls(ml[i, c], mc[i, c], normal[i, c], ctx.params.max_vertical_nz) if walls else None
            res = edge_scan(layout[i, c], unfilled[i, c], frac, ctx.params, wl,
                            None if depth is None else depth[i, c], None if normal is None else normal[i, c])
            for k, v in res.items():
                out[k][i, c] = v
            if not np.isfinite(res["boundary_top_raw"]).any():
                ctx.warn("edge_scan: no ceiling-wall transition in any column", view=ctx.views[i], camera=c)
    for k, v in out.items():
        ctx.write(k, v)


STAGE = Stage(
    name="edge_scan",
    inputs=("layout", "layout_unfilled", "matte_label", "matte_coverage", "normal", "depth"),
    outputs=(
        ArraySpec("boundary_top", "float32", ("W",), fill=np.nan, doc="θ of the ceiling–wall boundary per column (MAD-filtered; NaN = rejected / none)"),
        ArraySpec("boundary_top_raw", "float32", ("W",), fill=np.nan, doc="θ of the raw top-down scan (NaN = no transition)"),
        ArraySpec("boundary_bottom_raw", "float32", ("W",), fill=np.nan, doc="θ of the raw bottom-up floor–wall scan (NaN = no transition)"),
        ArraySpec("boundary_top_status", "uint8", ("W",), fill=TOP_NONE,
                  doc="per column: 0 top boundary kept, 1 no ceiling–wall transition with its evidence and continuity, "
                      "2 rejected against its neighbours (MAD), 3 not placeable: the wall under it wall_offset_m (1 cm) off its "
                      "plane would move it more than edge_scan.max_offset_shift_px (a wall grazing past the camera, "
                      "a face labelled wall that is not vertical), 4 not the first line: above it a wall whose top "
                      "was not rendered (a scan hole) may hide the first ceiling–wall line"),
    ),
    params=EdgeScanParams,
    version="5",
    run=run,
    doc="per-column boundary scan with sub-pixel matte refinement, neighbour median + local MAD rejection",
)
