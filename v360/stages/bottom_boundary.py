"""bottom_boundary: the floor-wall boundary reconstructed from the top boundary (Manhattan room).

With vertical walls and a horizontal floor and ceiling, the wall seen at column u meets the
ceiling at zenith angle theta_t and the floor at theta_b with
    r = h_c * tan(theta_t)                (horizontal distance to that wall)
    theta_b = pi/2 + atan(h_f / r)
where h_c is the ceiling height above the camera and h_f the floor depth below it. This is exact
(no small-angle approximation) for any camera height.

h_c and h_f come from the depth at the zenith / nadir: over the top (bottom) `pole_rows` rows,
the pixels whose layout is ceiling (floor), whose depth is finite and positive and (optionally)
whose normal is horizontal-facing (|n_z| >= `min_normal_z`) each give a height
depth * |sin(latitude)|; the median of those is robust to holes and small objects. When fewer
than `min_pole_fraction` of the pole pixels qualify, the height is unknown and the whole
reconstructed boundary is NaN (ceiling or floor not visible at the poles, or a depth hole).
Columns whose top boundary is NaN (no transition, MAD-rejected) are NaN too.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.conventions import BLENDER_DEPTH_MISS, LAYOUT_CEILING, LAYOUT_FLOOR, pixel_lon_lat
from v360.pipeline.stage import ArraySpec, Params, Stage, TaskContext, param


@dataclass(frozen=True)
class BottomBoundaryParams(Params):
    stage_name: ClassVar[str] = "bottom_boundary"
    pole_rows: int = param(3, ge=1, le=64, doc="rows at the zenith / nadir used for the ceiling / floor height")
    min_pole_fraction: float = param(0.5, gt=0.0, le=1.0,
                                     doc="fraction of pole pixels that must be valid ceiling / floor with depth")
    min_normal_z: float = param(0.9, ge=0.0, le=1.0,
                                doc="pole pixels need |normal z| at least this (0 = ignore normals)")


def pole_height(depth: np.ndarray, layout: np.ndarray, normal: np.ndarray | None, top: bool,
                params: BottomBoundaryParams = BottomBoundaryParams()) -> float:
    """Ceiling height above (top=True) or floor depth below (top=False) the camera, metres.

    depth float32 (H, W), layout uint8 (H, W), normal float32 (H, W, 3) or None.
    Returns NaN when too few pole pixels are usable.
    """
    h, w = depth.shape
    k = min(params.pole_rows, h)
    rows = slice(0, k) if top else slice(h - k, h)
    _, lat = pixel_lon_lat(h, w)
    d = np.asarray(depth, np.float64)[rows]
    cls = LAYOUT_CEILING if top else LAYOUT_FLOOR
    ok = np.isfinite(d) & (d > 0) & (d < BLENDER_DEPTH_MISS) & (np.asarray(layout)[rows] == cls)
    if normal is not None and params.min_normal_z > 0:
        nz = np.asarray(normal, np.float64)[rows][..., 2]
        ok &= np.isfinite(nz) & ((-nz if top else nz) >= params.min_normal_z)
    if ok.sum() < params.min_pole_fraction * ok.size:
        return float("nan")
    z = d * np.abs(np.sin(lat[rows]))[:, None]
    return float(np.median(z[ok]))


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


def bottom_boundary(boundary_top: np.ndarray, depth: np.ndarray, layout: np.ndarray,
                    normal: np.ndarray | None = None,
                    params: BottomBoundaryParams = BottomBoundaryParams()) -> tuple[np.ndarray, float, float]:
    """One panorama: boundary_top float32 (W,), depth float32 (H, W), layout uint8 (H, W),
    normal float32 (H, W, 3) or None -> (boundary_bottom float32 (W,), h_ceiling, h_floor)."""
    hc = pole_height(depth, layout, normal, True, params)
    hf = pole_height(depth, layout, normal, False, params)
    return reconstruct_bottom(boundary_top, hc, hf).astype(np.float32), hc, hf


def run(ctx: TaskContext) -> None:
    """Reads edge_scan.boundary_top (V, 4, W), crf.layout (V, 4, H, W), render.depth (V, 4, H, W),
    render.normal (V, 4, H, W, 3); writes boundary_bottom float32 (V, 4, W)."""
    top = ctx.read("boundary_top")
    layout = ctx.read("layout")
    depth = ctx.read("depth")
    normal = ctx.read("normal")
    out = np.full(top.shape, np.nan, np.float32)
    for i in range(top.shape[0]):
        for c in range(top.shape[1]):
            out[i, c], hc, hf = bottom_boundary(top[i, c], depth[i, c], layout[i, c], normal[i, c], ctx.params)
            for name, val in (("ceiling", hc), ("floor", hf)):
                if not np.isfinite(val):
                    ctx.warn(f"bottom_boundary: {name} not visible at the pole (labels or depth); "
                             "no floor boundary for this view", view=ctx.views[i], camera=c)
    ctx.write("boundary_bottom", out)


STAGE = Stage(
    name="bottom_boundary",
    inputs=("boundary_top", "layout", "depth", "normal"),
    outputs=(
        ArraySpec("boundary_bottom", "float32", ("W",), fill=np.nan,
                  doc="θ of the floor–wall boundary, reconstructed (Manhattan) from the top boundary and depth"),
    ),
    params=BottomBoundaryParams,
    version="1",
    run=run,
    doc="exact Manhattan floor boundary from the top boundary and the pole depths",
)
