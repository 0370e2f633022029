"""validity: per-pixel depth validity, per-column boundary validity and a per-view summary.

- depth_valid: depth finite, > 0 and within [min_depth_m, max_depth_m].
- boundary_top_valid: the top boundary exists (a ceiling -> wall transition backed by ceiling
  labels), survived the MAD rejection (both encoded as NaN by edge_scan) and lies above the
  horizon (0 < theta < pi/2).
- boundary_bottom_valid: the reconstructed floor boundary exists (NaN from bottom_boundary where
  the top is invalid, or the ceiling / floor was not visible at the poles, or the pole depth had
  holes), its column's top is valid, and it lies below the horizon (pi/2 < theta < pi).
- valid_top_fraction / valid_bottom_fraction: fraction of valid columns; layout_usable: both
  fractions at least `min_valid_fraction`.
- boundary_bottom_valid also needs bottom_boundary.column_status == 0 (every assumption of the
  column's seen edge or reconstruction checked, issues 15 and 25). With column_status, a floor
  column does not need a valid top: a seen floor edge stands on its own (a top line lost to a
  ceiling hole does not veto it); a reconstruction has none without a top (status 1).
- layout_kind (issue 25, per view, the same in its cameras): which room geometry the view
  shows, from the same measurements as the view rules, the first that applies: 0 unknown (no
  floor plane or no valid top boundary), 2 sloped or vaulted ceiling (ceiling not level, its
  ceiling-wall points not on its levels), 3 several ceiling levels (a second level; or not level
  with `min_on_levels` of the ceiling-wall points on the two levels: a stairwell), 4 several
  floor levels, 1 flat single-level. `layout_usable` stays the
  rule for Manhattan layout training (flat, and enough valid columns); a depth model that uses
  the boundaries as per-column cues can keep kinds 2-4, whose valid columns are right.
- bottom_reason: why a view has no valid floor boundary or is not usable for layout (per view,
  the same in its cameras), the first that applies:
  1, 2 the floor plane (too little support, cameras disagree: no floor boundary at all);
  5 no valid top boundary column;
  6 ceiling not level (the ceiling-wall points' heights span more than `max_ceiling_range_m`);
  7 several ceiling levels; 8 several floor levels (bottom_boundary.level_fit);
  3, 4 the ceiling plane (too little support, cameras disagree);
  9 the floor boundary is valid in fewer than `min_valid_fraction` of the columns;
  0 none. A view with a reason is not `layout_usable`; its columns keep their own validity
  (a sloped ceiling's floor line is right, but the view breaks the flat-ceiling layout model).
  `bottom_reason_text` turns it into words with the numbers (bottom_boundary.plane_fit,
  level_fit), e.g. `floor_height: 3% support`, `ceiling not level: heights 2.21–3.18 m`,
  `two floor levels: 0.00 m and 0.40 m`; the QA report shows it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.framework.stage import ArraySpec, ConfigError, Params, Stage, TaskContext, param
from v360.stages.bottom_boundary import (CEILING_DISAGREE, CEILING_SUPPORT, FLOOR_DISAGREE, FLOOR_SUPPORT,
                                         plane_status_text)
from v360.stages.floor_checks import COLUMN_OK, COLUMN_REASONS

# layout_kind codes (per view)
KIND_UNKNOWN, KIND_FLAT, KIND_SLOPED, KIND_CEILING_LEVELS, KIND_FLOOR_LEVELS = 0, 1, 2, 3, 4
LAYOUT_KINDS = {KIND_UNKNOWN: "unknown", KIND_FLAT: "flat single-level", KIND_SLOPED: "sloped or vaulted ceiling",
                KIND_CEILING_LEVELS: "several ceiling levels", KIND_FLOOR_LEVELS: "several floor levels"}
# layout_kind names a reader's filter accepts besides the codes
LAYOUT_KIND_NAMES = {"unknown": KIND_UNKNOWN, "flat": KIND_FLAT, "sloped": KIND_SLOPED,
                     "ceiling_levels": KIND_CEILING_LEVELS, "floor_levels": KIND_FLOOR_LEVELS}
# bottom_reason codes beyond bottom_boundary.plane_status (1-4)
NO_VALID_TOP, CEILING_NOT_LEVEL, CEILING_LEVELS, FLOOR_LEVELS, FEW_VALID_COLUMNS = 5, 6, 7, 8, 9
REASON_NAMES = {FLOOR_SUPPORT: "floor plane: too little support", FLOOR_DISAGREE: "floor plane: cameras disagree",
                CEILING_SUPPORT: "ceiling plane: too little support", CEILING_DISAGREE: "ceiling plane: cameras disagree",
                NO_VALID_TOP: "no valid top boundary", CEILING_NOT_LEVEL: "ceiling not level",
                CEILING_LEVELS: "two ceiling levels", FLOOR_LEVELS: "two floor levels",
                FEW_VALID_COLUMNS: "too few valid floor columns"}


@dataclass(frozen=True)
class ValidityParams(Params):
    stage_name: ClassVar[str] = "validity"
    min_depth_m: float = param(0.1, ge=0.0, doc="depths below this are not valid measurements (metres)")
    max_depth_m: float = param(50.0, gt=0.0, doc="depths above this are not valid measurements (metres)")
    min_valid_fraction: float = param(0.5, ge=0.0, le=1.0,
                                      doc="a view is usable for layout when both boundaries are valid in this fraction of columns")
    max_ceiling_range_m: float = param(0.08, gt=0.0,
                                       doc="a view whose ceiling-wall points span more than this in height (5th-95th "
                                           "percentile) has a ceiling that is not level (metres)")

    min_on_levels: float = param(0.9, gt=0.0, le=1.0,
                                 doc="layout_kind: a ceiling that is not level is several levels (not sloped) when "
                                     "this share of its ceiling-wall points lies on its two levels")

    def check(self) -> None:
        if self.max_depth_m <= self.min_depth_m:
            raise ConfigError(f"validity.max_depth_m = {self.max_depth_m}: must exceed min_depth_m = {self.min_depth_m}")


def depth_validity(depth: np.ndarray, params: ValidityParams = ValidityParams()) -> np.ndarray:
    """depth float32 (H, W) -> bool (H, W): finite, > 0, within [min_depth_m, max_depth_m]."""
    d = np.asarray(depth, np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0) & (d >= params.min_depth_m) & (d <= params.max_depth_m)


def boundary_validity(boundary_top: np.ndarray, boundary_bottom: np.ndarray,
                      params: ValidityParams = ValidityParams(),
                      column_status: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """boundary_top, boundary_bottom float32 (W,) theta, column_status uint8 (W,) or None (all
    checked) -> boundary_top_valid, boundary_bottom_valid bool (W,); valid_top_fraction,
    valid_bottom_fraction float32 (); layout_usable bool () (from the fractions alone; run()
    also applies the view rules)."""
    t = np.asarray(boundary_top, np.float64)
    b = np.asarray(boundary_bottom, np.float64)
    with np.errstate(invalid="ignore"):
        top = np.isfinite(t) & (t > 0) & (t < np.pi / 2)
        bot = np.isfinite(b) & (b > np.pi / 2) & (b < np.pi)
    if column_status is not None:  # every column checked on its own: a seen floor edge needs no top
        bot &= np.asarray(column_status) == COLUMN_OK
    else:
        bot &= top
    ft = np.float32(top.mean()) if top.size else np.float32(0)
    fb = np.float32(bot.mean()) if bot.size else np.float32(0)
    usable = bool(ft >= params.min_valid_fraction and fb >= params.min_valid_fraction and top.any() and bot.any())
    return {"boundary_top_valid": top, "boundary_bottom_valid": bot, "valid_top_fraction": ft,
            "valid_bottom_fraction": fb, "layout_usable": np.bool_(usable)}


def bottom_reason(plane_status: int, boundary_top_valid: np.ndarray, level_fit: np.ndarray | None = None,
                  valid_bottom_fraction: np.ndarray | None = None,
                  params: ValidityParams = ValidityParams()) -> int:
    """Per-view reason code (see the module doc). plane_status int, boundary_top_valid bool (C, W)
    of the view's cameras, level_fit float (7,) (bottom_boundary.level_fit, None = no levels),
    valid_bottom_fraction float (C,) or None."""
    if plane_status in (FLOOR_SUPPORT, FLOOR_DISAGREE):
        return int(plane_status)
    if not np.asarray(boundary_top_valid).any():
        return NO_VALID_TOP
    if level_fit is not None:
        f = np.asarray(level_fit, np.float64)
        if np.isfinite(f[:2]).all() and f[1] - f[0] > params.max_ceiling_range_m:
            return CEILING_NOT_LEVEL
        if np.isfinite(f[2]):
            return CEILING_LEVELS
        if np.isfinite(f[4]):
            return FLOOR_LEVELS
    if plane_status in (CEILING_SUPPORT, CEILING_DISAGREE):
        return int(plane_status)
    if valid_bottom_fraction is not None and np.min(valid_bottom_fraction) < params.min_valid_fraction:
        return FEW_VALID_COLUMNS
    return 0


def layout_kind(plane_status: int, boundary_top_valid: np.ndarray, level_fit: np.ndarray | None,
                params: ValidityParams = ValidityParams()) -> int:
    """Per-view layout_kind code (see the module doc); arguments as bottom_reason's."""
    if plane_status in (FLOOR_SUPPORT, FLOOR_DISAGREE) or not np.asarray(boundary_top_valid).any():
        return KIND_UNKNOWN
    if level_fit is not None:
        f = np.asarray(level_fit, np.float64)
        if np.isfinite(f[:2]).all() and f[1] - f[0] > params.max_ceiling_range_m:
            # a ceiling that steps (a stairwell, a raised panel) puts its ceiling-wall points on
            # its levels; a slope or a vault spreads them between
            stepped = f.size > 6 and np.isfinite(f[2]) and f[6] >= params.min_on_levels
            return KIND_CEILING_LEVELS if stepped else KIND_SLOPED
        if np.isfinite(f[2]):
            return KIND_CEILING_LEVELS
        if np.isfinite(f[4]):
            return KIND_FLOOR_LEVELS
    return KIND_FLAT


def layout_kind_codes(kinds) -> set[int]:
    """A layout_kind filter (a code, a name of LAYOUT_KIND_NAMES, or several) -> set of codes;
    anything else is a ValueError naming it."""
    if isinstance(kinds, (str, int, np.integer)):
        kinds = (kinds,)
    out = set()
    for k in kinds:
        if isinstance(k, str) and k in LAYOUT_KIND_NAMES:
            out.add(LAYOUT_KIND_NAMES[k])
        elif isinstance(k, (int, np.integer)) and not isinstance(k, bool) and int(k) in LAYOUT_KINDS:
            out.add(int(k))
        else:
            raise ValueError(f"unknown layout kind {k!r} (kinds: {', '.join(LAYOUT_KIND_NAMES)} or their codes 0-4)")
    return out


def bottom_reason_text(code: int, plane_fit: np.ndarray | None = None, level_fit: np.ndarray | None = None,
                       column_status: np.ndarray | None = None) -> str:
    """Words for a bottom_reason code; plane_fit float (6,) and level_fit float (7,) (one camera's
    bottom_boundary.plane_fit / level_fit) give the numbers, column_status uint8 (..., W) the
    commonest column reason of code 9. '' for 0."""
    if code == 0:
        return ""
    f = np.full(7, np.nan) if level_fit is None else np.asarray(level_fit, np.float64)
    p = np.full(6, np.nan) if plane_fit is None else np.asarray(plane_fit, np.float64)
    floor = p[1] if np.isfinite(p[1]) else float("nan")
    if code == NO_VALID_TOP:
        return "no valid top boundary"
    if code == CEILING_NOT_LEVEL:
        return f"ceiling not level: heights {f[0]:.2f}–{f[1]:.2f} m"
    if code == CEILING_LEVELS:
        main = p[0] + floor
        lo, hi = sorted((main, f[2])) if np.isfinite(main) else (f[2], f[2])
        return f"two ceiling levels: {lo:.2f} m and {hi:.2f} m"
    if code == FLOOR_LEVELS:
        lo, hi = sorted((0.0, f[4]))
        return f"two floor levels: {lo:.2f} m and {hi:.2f} m"
    if code == FEW_VALID_COLUMNS:
        text = "too few valid floor columns"
        if column_status is not None:
            st = np.asarray(column_status).ravel()
            bad = st[st != COLUMN_OK]
            if bad.size:
                k = int(np.bincount(bad).argmax())
                text += f" ({100 * bad.size / st.size:.0f}% invalid, most: {COLUMN_REASONS.get(k, str(k))})"
        return text
    return plane_status_text(code, p)


def run(ctx: TaskContext) -> None:
    """Reads render.depth (V, 4, H, W), edge_scan.boundary_top and bottom_boundary.boundary_bottom
    (V, 4, W), bottom_boundary.plane_status (V, 4), column_status (V, 4, W), level_fit (V, 4, 7); writes depth_valid bool (V, 4, H, W), boundary_top_valid / boundary_bottom_valid bool
    (V, 4, W), valid_top_fraction / valid_bottom_fraction float32 (V, 4), layout_usable bool (V, 4), bottom_reason uint8 (V, 4)."""
    depth = ctx.read("depth")
    top = ctx.read("boundary_top")
    bot = ctx.read("boundary_bottom")
    status = ctx.read("plane_status")
    col = ctx.read("column_status")
    level = ctx.read("level_fit")
    n, cams = top.shape[:2]
    out = {
        "depth_valid": np.zeros(depth.shape, bool),
        "boundary_top_valid": np.zeros(top.shape, bool),
        "boundary_bottom_valid": np.zeros(bot.shape, bool),
        "valid_top_fraction": np.zeros((n, cams), np.float32),
        "valid_bottom_fraction": np.zeros((n, cams), np.float32),
        "layout_usable": np.zeros((n, cams), bool),
        "bottom_reason": np.zeros((n, cams), np.uint8),
        "layout_kind": np.zeros((n, cams), np.uint8),
    }
    for i in range(n):
        for c in range(cams):
            out["depth_valid"][i, c] = depth_validity(depth[i, c], ctx.params)
            for k, v in boundary_validity(top[i, c], bot[i, c], ctx.params, col[i, c]).items():
                out[k][i, c] = v
        reason = bottom_reason(int(status[i].max()), out["boundary_top_valid"][i], level[i, 0],
                               out["valid_bottom_fraction"][i], ctx.params)
        out["bottom_reason"][i] = reason
        out["layout_kind"][i] = layout_kind(int(status[i].max()), out["boundary_top_valid"][i], level[i, 0],
                                            ctx.params)
        if reason:
            out["layout_usable"][i] = False
    for k, v in out.items():
        ctx.write(k, v)


STAGE = Stage(
    name="validity",
    inputs=("depth", "boundary_top", "boundary_bottom", "plane_status", "column_status", "level_fit"),
    outputs=(
        ArraySpec("depth_valid", "bool", ("H", "W"), fill=False, doc="depth is a real, in-range measurement"),
        ArraySpec("boundary_top_valid", "bool", ("W",), fill=False, doc="per-column validity of the ceiling–wall boundary"),
        ArraySpec("boundary_bottom_valid", "bool", ("W",), fill=False, doc="per-column validity of the floor–wall boundary (seen or reconstructed: bottom_boundary.bottom_source)"),
        ArraySpec("valid_top_fraction", "float32", (), fill=0.0, doc="fraction of columns with a valid top boundary"),
        ArraySpec("valid_bottom_fraction", "float32", (), fill=0.0, doc="fraction of columns with a valid bottom boundary"),
        ArraySpec("layout_usable", "bool", (), fill=False, doc="the view is usable for layout supervision: both boundaries valid in at least validity.min_valid_fraction of the columns and no view rule (bottom_reason) applies"),
        ArraySpec("bottom_reason", "uint8", (), fill=0,
                  doc="per view: why the floor boundary is invalid or the view not usable (0 none, 1-4 "
                      "bottom_boundary.plane_status, 5 no valid top boundary, 6 ceiling not level, 7 two "
                      "ceiling levels, 8 two floor levels, 9 too few valid floor columns); bottom_reason_text"),
        ArraySpec("layout_kind", "uint8", (), fill=0,
                  doc="per view: the room geometry it shows (0 unknown, 1 flat single-level, 2 sloped or vaulted "
                      "ceiling, 3 several ceiling levels, 4 several floor levels); validity.LAYOUT_KINDS"),
    ),
    params=ValidityParams,
    version="4",
    run=run,
    doc="depth, boundary and per-view layout validity masks",
)
