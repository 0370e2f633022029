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
- bottom_reason: why a view has no valid floor boundary (per view, the same in its cameras):
  bottom_boundary.plane_status (1-4: floor / ceiling plane with too little support or cameras
  that disagree), 5 = no valid top boundary column, 0 = valid columns exist. `bottom_reason_text`
  turns it into words (with the support / spread from bottom_boundary.plane_fit), e.g.
  `floor_height: 3% support`; the QA report shows it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.pipeline.stage import ArraySpec, ConfigError, Params, Stage, TaskContext, param
from v360.stages.bottom_boundary import PLANE_OK, plane_status_text

NO_VALID_TOP = 5  # bottom_reason: the planes are fine but no column has a valid top boundary


@dataclass(frozen=True)
class ValidityParams(Params):
    stage_name: ClassVar[str] = "validity"
    min_depth_m: float = param(0.1, ge=0.0, doc="depths below this are not valid measurements (metres)")
    max_depth_m: float = param(50.0, gt=0.0, doc="depths above this are not valid measurements (metres)")
    min_valid_fraction: float = param(0.5, ge=0.0, le=1.0,
                                      doc="a view is usable for layout when both boundaries are valid in this fraction of columns")

    def check(self) -> None:
        if self.max_depth_m <= self.min_depth_m:
            raise ConfigError(f"validity.max_depth_m = {self.max_depth_m}: must exceed min_depth_m = {self.min_depth_m}")


def depth_validity(depth: np.ndarray, params: ValidityParams = ValidityParams()) -> np.ndarray:
    """depth float32 (H, W) -> bool (H, W): finite, > 0, within [min_depth_m, max_depth_m]."""
    d = np.asarray(depth, np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0) & (d >= params.min_depth_m) & (d <= params.max_depth_m)


def boundary_validity(boundary_top: np.ndarray, boundary_bottom: np.ndarray,
                      params: ValidityParams = ValidityParams()) -> dict[str, np.ndarray]:
    """boundary_top, boundary_bottom float32 (W,) theta -> boundary_top_valid, boundary_bottom_valid
    bool (W,); valid_top_fraction, valid_bottom_fraction float32 (); layout_usable bool ()."""
    t = np.asarray(boundary_top, np.float64)
    b = np.asarray(boundary_bottom, np.float64)
    with np.errstate(invalid="ignore"):
        top = np.isfinite(t) & (t > 0) & (t < np.pi / 2)
        bot = np.isfinite(b) & (b > np.pi / 2) & (b < np.pi) & top
    ft = np.float32(top.mean()) if top.size else np.float32(0)
    fb = np.float32(bot.mean()) if bot.size else np.float32(0)
    usable = bool(ft >= params.min_valid_fraction and fb >= params.min_valid_fraction and top.any() and bot.any())
    return {"boundary_top_valid": top, "boundary_bottom_valid": bot, "valid_top_fraction": ft,
            "valid_bottom_fraction": fb, "layout_usable": np.bool_(usable)}


def bottom_reason(plane_status: int, boundary_top_valid: np.ndarray) -> int:
    """Per-view reason code of an invalid floor boundary (see the module doc). plane_status int,
    boundary_top_valid bool (C, W) of the view's cameras."""
    if plane_status != PLANE_OK:
        return int(plane_status)
    if not np.asarray(boundary_top_valid).any():
        return NO_VALID_TOP
    return 0


def bottom_reason_text(code: int, plane_fit: np.ndarray | None = None) -> str:
    """Words for a bottom_reason code; plane_fit float (6,) (bottom_boundary.plane_fit of one
    camera) gives the numbers. '' for 0."""
    if code == 0:
        return ""
    if code == NO_VALID_TOP:
        return "no valid top boundary"
    return plane_status_text(code, np.full(6, np.nan) if plane_fit is None else plane_fit)


def run(ctx: TaskContext) -> None:
    """Reads render.depth (V, 4, H, W), edge_scan.boundary_top and bottom_boundary.boundary_bottom
    (V, 4, W), bottom_boundary.plane_status (V, 4); writes depth_valid bool (V, 4, H, W), boundary_top_valid / boundary_bottom_valid bool
    (V, 4, W), valid_top_fraction / valid_bottom_fraction float32 (V, 4), layout_usable bool (V, 4), bottom_reason uint8 (V, 4)."""
    depth = ctx.read("depth")
    top = ctx.read("boundary_top")
    bot = ctx.read("boundary_bottom")
    status = ctx.read("plane_status")
    n, cams = top.shape[:2]
    out = {
        "depth_valid": np.zeros(depth.shape, bool),
        "boundary_top_valid": np.zeros(top.shape, bool),
        "boundary_bottom_valid": np.zeros(bot.shape, bool),
        "valid_top_fraction": np.zeros((n, cams), np.float32),
        "valid_bottom_fraction": np.zeros((n, cams), np.float32),
        "layout_usable": np.zeros((n, cams), bool),
        "bottom_reason": np.zeros((n, cams), np.uint8),
    }
    for i in range(n):
        for c in range(cams):
            out["depth_valid"][i, c] = depth_validity(depth[i, c], ctx.params)
            for k, v in boundary_validity(top[i, c], bot[i, c], ctx.params).items():
                out[k][i, c] = v
        out["bottom_reason"][i] = bottom_reason(int(status[i].max()), out["boundary_top_valid"][i])
    for k, v in out.items():
        ctx.write(k, v)


STAGE = Stage(
    name="validity",
    inputs=("depth", "boundary_top", "boundary_bottom", "plane_status"),
    outputs=(
        ArraySpec("depth_valid", "bool", ("H", "W"), fill=False, doc="depth is a real, in-range measurement"),
        ArraySpec("boundary_top_valid", "bool", ("W",), fill=False, doc="per-column validity of the ceiling–wall boundary"),
        ArraySpec("boundary_bottom_valid", "bool", ("W",), fill=False, doc="per-column validity of the reconstructed floor–wall boundary"),
        ArraySpec("valid_top_fraction", "float32", (), fill=0.0, doc="fraction of columns with a valid top boundary"),
        ArraySpec("valid_bottom_fraction", "float32", (), fill=0.0, doc="fraction of columns with a valid bottom boundary"),
        ArraySpec("layout_usable", "bool", (), fill=False, doc="the view is usable for layout supervision: both boundaries valid in at least validity.min_valid_fraction of the columns"),
        ArraySpec("bottom_reason", "uint8", (), fill=0,
                  doc="per view: why the floor boundary is invalid (0 it has valid columns, 1-4 "
                      "bottom_boundary.plane_status, 5 no valid top boundary); bottom_reason_text"),
    ),
    params=ValidityParams,
    version="2",
    run=run,
    doc="depth, boundary and per-view layout validity masks",
)
