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

from v360.conventions import LAYOUT_CEILING, LAYOUT_FLOOR, LAYOUT_WALL, row_to_theta
from v360.labels.tables import tables_for
from v360.pipeline.stage import ArraySpec, ConfigError, Params, Stage, TaskContext, param

MAD_SCALE = 1.4826  # MAD -> standard deviation for Gaussian noise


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


def _scan_down(layout: np.ndarray, unfilled: np.ndarray | None, frac: np.ndarray | None,
               upper: int, lower: int, params: EdgeScanParams, wall_like: np.ndarray | None = None) -> np.ndarray:
    """First upper -> lower transition scanning top-down. wall_like bool (H, W) or None
    (unlabelled_walls). -> y float64 (W,), NaN = none."""
    h, w = layout.shape
    if h < 2:
        return np.full(w, np.nan)
    up = layout == upper
    trans = up[:-1] & (layout[1:] == lower)
    has = trans.any(axis=0)
    v = np.argmax(trans, axis=0)  # last row of the upper run
    cols = np.arange(w)
    y = (v + 1).astype(np.float64)
    if unfilled is not None and params.min_evidence_px > 0:
        rows = np.arange(h)[:, None]
        last_non = np.maximum.accumulate(np.where(~up, rows, -1), axis=0)
        start = last_non[v, cols] + 1
        ev = np.cumsum(unfilled == upper, axis=0)
        count = ev[v, cols] - np.where(start > 0, ev[np.maximum(start - 1, 0), cols], 0)
        has &= count >= params.min_evidence_px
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
        has &= up_ok & lo_ok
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
    return np.where(has, y, np.nan)


def scan_boundaries(layout: np.ndarray, layout_unfilled: np.ndarray | None = None,
                    fractions: np.ndarray | None = None,
                    params: EdgeScanParams = EdgeScanParams(),
                    wall_like: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw boundary scans in rows.

    layout uint8 (H, W) (1 ceiling, 2 wall, 3 floor, 0 none); layout_unfilled uint8 (H, W) (the
    pre-fill map, for the evidence test; None = no test); fractions float32 (H, W, 5) from
    layout_fractions (None = no sub-pixel refinement); wall_like bool (H, W) from unlabelled_walls
    (None = unlabelled vertical surfaces are no wall evidence).
    Returns y_top, y_bottom float64 (W,): continuous row coordinate of the first ceiling -> wall
    transition top-down and of the first floor -> wall transition bottom-up (NaN = none).
    """
    lay = np.asarray(layout)
    h, _ = lay.shape
    unf = None if layout_unfilled is None else np.asarray(layout_unfilled)
    fc = None if fractions is None else fractions[..., LAYOUT_CEILING]
    ff = None if fractions is None else fractions[..., LAYOUT_FLOOR]
    wl = None if wall_like is None else np.asarray(wall_like, bool)
    y_top = _scan_down(lay, unf, fc, LAYOUT_CEILING, LAYOUT_WALL, params, wl)
    y_b = _scan_down(lay[::-1], None if unf is None else unf[::-1], None if ff is None else ff[::-1],
                     LAYOUT_FLOOR, LAYOUT_WALL, params, None if wl is None else wl[::-1])
    return y_top, h - y_b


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
              params: EdgeScanParams = EdgeScanParams(), wall_like: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Boundaries of one panorama (inputs as in scan_boundaries).

    Returns float32 (W,) arrays of theta (radians from the zenith): boundary_top (filtered, NaN
    where none or rejected), boundary_top_raw, boundary_bottom_raw (NaN where none).
    """
    h = np.asarray(layout).shape[0]
    y_top, y_bot = scan_boundaries(layout, layout_unfilled, fractions, params, wall_like)
    kept, _ = reject_outliers(y_top, params)
    f32 = lambda y: row_to_theta(y, h).astype(np.float32)  # noqa: E731
    return {"boundary_top": f32(kept), "boundary_top_raw": f32(y_top), "boundary_bottom_raw": f32(y_bot)}


def run(ctx: TaskContext) -> None:
    """Reads crf.layout / layout_unfilled (V, 4, H, W), render.matte_label / matte_coverage
    (V, 4, H, W, K), render.normal (V, 4, H, W, 3); writes boundary_top, boundary_top_raw, boundary_bottom_raw float32 (V, 4, W)."""

    tables = tables_for(ctx)
    layout = ctx.read("layout")
    unfilled = ctx.read("layout_unfilled")
    walls = ctx.params.max_vertical_nz > 0
    ml = ctx.read("matte_label") if ctx.params.subpixel or walls else None
    mc = ctx.read("matte_coverage") if ctx.params.subpixel or walls else None
    normal = ctx.read("normal") if walls else None
    n, cams, _, w = layout.shape
    out = {k: np.full((n, cams, w), np.nan, np.float32) for k in ("boundary_top", "boundary_top_raw", "boundary_bottom_raw")}
    for i in range(n):
        for c in range(cams):
            frac = layout_fractions(ml[i, c], mc[i, c], tables) if ctx.params.subpixel else None
            wl = unlabelled_walls(ml[i, c], mc[i, c], normal[i, c], ctx.params.max_vertical_nz) if walls else None
            res = edge_scan(layout[i, c], unfilled[i, c], frac, ctx.params, wl)
            for k, v in res.items():
                out[k][i, c] = v
            if not np.isfinite(res["boundary_top_raw"]).any():
                ctx.warn("edge_scan: no ceiling-wall transition in any column", view=ctx.views[i], camera=c)
    for k, v in out.items():
        ctx.write(k, v)


STAGE = Stage(
    name="edge_scan",
    inputs=("layout", "layout_unfilled", "matte_label", "matte_coverage", "normal"),
    outputs=(
        ArraySpec("boundary_top", "float32", ("W",), fill=np.nan, doc="θ of the ceiling–wall boundary per column (MAD-filtered; NaN = rejected / none)"),
        ArraySpec("boundary_top_raw", "float32", ("W",), fill=np.nan, doc="θ of the raw top-down scan (NaN = no transition)"),
        ArraySpec("boundary_bottom_raw", "float32", ("W",), fill=np.nan, doc="θ of the raw bottom-up floor–wall scan (NaN = no transition)"),
    ),
    params=EdgeScanParams,
    version="2",
    run=run,
    doc="per-column boundary scan with sub-pixel matte refinement, neighbour median + local MAD rejection",
)
