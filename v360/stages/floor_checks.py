"""Per-column floor-wall reconstruction with checked assumptions, and the view's level analysis
(issue 15: sloped ceilings, soffits, beams, split levels). Pure numpy; bottom_boundary runs it.

Geometry. Every pixel of a column looks along one azimuth, so every pixel of the column that
lies on one vertical plane has the same horizontal (plan) distance r = depth * cos(latitude).
The floor-wall line of that wall, seen from a camera h_f above the floor at the wall's foot, is
at theta_b = pi/2 + atan(h_f / r). Neither the ceiling height nor its slope enters: the top
boundary only says where the wall starts, the wall's own depth says how far it is.

Per column, with the depth and the pre-fill layout:
- r: the median plan distance of the wall pixels (pre-fill wall, or an unlabelled face, with a
  vertical normal) in the `plane_rows` rows just below the top boundary. None -> NO_WALL_DEPTH.
- One vertical plane: no wall pixel between the top boundary and the floor line farther than r
  + tol (an opening, or the wall behind a soffit or a beam) or, labelled wall, nearer than
  r - tol (a wall-labelled occluder), and no ceiling pixel (normal down) below the top boundary
  (a beam's or soffit's underside with ceiling beyond). tol = plane_tol_m + plane_tol_rel * r.
  Else NOT_ONE_PLANE: the wall at the top does not reach the floor, or is not the one there.
- Floor height: where the raw floor scan (edge_scan.boundary_bottom_raw) exists, the floor
  pixels in the `plane_rows` rows below it give the column's own floor height (a platform, a
  sunken area); where the floor edge is hidden, the view's floor plane is used only if the
  view has one floor level and the floor pixels of the column nearest the wall lie on it; else
  FLOOR_UNKNOWN.
- Cross-checks: where the raw floor scan exists, the reconstruction must lie within
  `max_raw_disagreement_px` of it (RAW_DISAGREES); no pixel of the wall plane may lie below the
  reconstructed floor line by more than a pixel, nor below the floor height measured at the raw
  scan by more than level_tol_m / 2 (WALL_BELOW_FLOOR: the floor is lower, or the floor edge the
  raw scan found is an occluding edge in front of the wall's foot); a column within
  `step_columns` of one on another floor level or of a WALL_BELOW_FLOOR column is NEAR_FLOOR_STEP
  (the step's edge may hide its foot by less than a pixel shows).

View levels (all cameras of a view, heights in the scan-position frame):
- ceiling top points: the height of each column's ceiling-wall point, rig_z + r / tan(theta_t);
  their 5-95 percentile range says whether the ceiling is level where it meets the walls;
- a second ceiling (floor) level: the largest cluster of pre-fill ceiling (floor) pixel heights
  more than `level_tol_m` from the view's plane, if it holds `min_level_fraction` of them.
"""
from __future__ import annotations

import warnings

import numpy as np

from v360.conventions import BLENDER_DEPTH_MISS, LAYOUT_CEILING, LAYOUT_FLOOR, LAYOUT_WALL, pixel_lon_lat, theta_to_row

# column_status codes (per column)
(COLUMN_OK, NO_TOP, NO_FLOOR_PLANE, NO_WALL_DEPTH, NOT_ONE_PLANE, FLOOR_UNKNOWN, RAW_DISAGREES, WALL_BELOW_FLOOR,
 NEAR_FLOOR_STEP) = range(9)
COLUMN_REASONS = {
    NO_TOP: "no top boundary",
    NO_FLOOR_PLANE: "no floor plane for the view",
    NO_WALL_DEPTH: "no wall depth under the top boundary",
    NOT_ONE_PLANE: "wall not one vertical plane (soffit, beam, opening or occluder)",
    FLOOR_UNKNOWN: "floor height not shown at the wall",
    RAW_DISAGREES: "raw floor scan disagrees",
    WALL_BELOW_FLOOR: "wall seen below the floor line",
    NEAR_FLOOR_STEP: "beside a column on another floor level",
}
# bottom_source codes (per column): where a valid floor boundary comes from
SOURCE_NONE, SOURCE_SEEN, SOURCE_RECONSTRUCTED, SOURCE_SEEN_BEHIND = 0, 1, 2, 3
SOURCE_NAMES = {SOURCE_NONE: "none", SOURCE_SEEN: "seen", SOURCE_RECONSTRUCTED: "reconstructed",
                SOURCE_SEEN_BEHIND: "seen, behind the wall at the top"}
# level_fit entries (per view, the same in its cameras)
LEVEL_FIELDS = ("ceiling_top_low_m", "ceiling_top_high_m", "ceiling_level2_m", "ceiling_level2_fraction",
                "floor_level2_m", "floor_level2_fraction", "ceiling_top_on_levels")


def _pixel_geometry(depth, offset_z):
    h, w = depth.shape
    _, lat = pixel_lon_lat(h, w)
    d = np.asarray(depth, np.float64)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(d) & (d > 0) & (d < BLENDER_DEPTH_MISS)
    d = np.where(good, d, np.nan)
    rho = d * np.cos(lat)[:, None]
    z = offset_z + d * np.sin(lat)[:, None]
    return good, rho, z


def _masked_median(values, mask):
    """Per-column median of values (H, W) where mask (H, W); NaN where none."""
    v = np.where(mask, values, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns -> NaN
        return np.nanmedian(v, axis=0)


def column_floor_boundary(boundary_top, boundary_bottom_raw, depth, layout_unfilled, normal, wall_like,
                          offset_z: float, floor_z: float, one_floor_level: bool, params, pure=None):
    """One camera. boundary_top, boundary_bottom_raw float (W,) theta (NaN = none); depth float32
    (H, W); layout_unfilled uint8 (H, W); normal float32 (H, W, 3) or None; wall_like bool (H, W)
    or None (unlabelled vertical faces, edge_scan.unlabelled_walls); pure bool (H, W) or None (all):
    pixels one label covers wholly, up to pinholes (bottom_boundary.pure_pixels), the only ones a seen edge is measured
    on; offset_z: the camera's rig z;
    floor_z: the view's floor plane in the scan frame (NaN = none); one_floor_level: the view has
    no second floor level. Returns (boundary_bottom float64 (W,) the reconstruction, NaN where the
    status is not COLUMN_OK, column_status uint8 (W,) of the reconstruction, top_height float64 (W,):
    the ceiling-wall point's height in the scan frame, NaN where unknown, and the seen edge:
    observed_floor_edge's dict, "ok" also False where the edge is seen through an opening in the
    wall at the top)."""
    h, w = depth.shape
    top = np.asarray(boundary_top, np.float64)
    raw = np.asarray(boundary_bottom_raw, np.float64) if boundary_bottom_raw is not None else np.full(w, np.nan)
    unf = np.asarray(layout_unfilled)
    good, rho, z = _pixel_geometry(depth, offset_z)
    if normal is not None:
        nz = np.asarray(normal, np.float64)[..., 2]
        nz = np.where(np.isfinite(nz), nz, 0.0)
        vertical = np.abs(nz) <= params.max_wall_nz
        up, down = nz >= params.min_normal_z, nz <= -params.min_normal_z
    else:
        vertical = up = down = np.ones((h, w), bool)
    wall_lab = good & vertical & (unf == LAYOUT_WALL)
    wall_any = wall_lab | (good & vertical & wall_like) if wall_like is not None else wall_lab
    # the seen edge's wall: normals of a fused wall wave, its depths say whether it is one plane
    steep = np.abs(nz) <= params.seen_wall_max_nz if normal is not None else vertical
    wall_seen = good & steep & ((unf == LAYOUT_WALL) | (wall_like if wall_like is not None else False))
    floor_px = good & up & (unf == LAYOUT_FLOOR)
    ceil_px = good & down & (unf == LAYOUT_CEILING)
    rows = np.arange(h)[:, None] + 0.5  # row centres
    k = params.plane_rows
    with np.errstate(invalid="ignore"):
        has_top = np.isfinite(top) & (top > 0) & (top < np.pi / 2)
        y_top = np.where(has_top, theta_to_row(np.where(has_top, top, 0.5), h), np.nan)
        has_raw = np.isfinite(raw) & (raw > np.pi / 2) & (raw < np.pi)
        y_raw = np.where(has_raw, theta_to_row(np.where(has_raw, raw, 2.0), h), np.nan)
        below_top = rows > y_top[None, :]
        r = _masked_median(rho, wall_any & below_top & (rows < y_top[None, :] + k))
        tol = params.plane_tol_m + params.plane_tol_rel * r
        # the floor height of the column: measured below the raw floor scan, else the view's
        zf_col = _masked_median(z, floor_px & (rows > y_raw[None, :]) & (rows < y_raw[None, :] + k))
        floor_visible = has_raw & np.isfinite(zf_col)
        # the floor pixels of the column nearest the wall (the highest rows of floor)
        first_floor = np.where(floor_px.any(axis=0), np.argmax(floor_px, axis=0), h)
        near_wall = floor_px & (np.arange(h)[:, None] < first_floor[None, :] + k)
        zf_near = _masked_median(z, near_wall)
        zf = np.where(floor_visible, zf_col, floor_z)
        hf = offset_z - zf
        ok_h = np.isfinite(hf) & (hf > 0) & np.isfinite(r) & (r > 0)
        theta_b = np.where(ok_h, np.pi / 2 + np.arctan2(np.where(ok_h, hf, 1.0), np.where(ok_h, r, 1.0)), np.nan)
        y_b = theta_to_row(theta_b, h)
        y_end = np.where(has_raw, np.fmin(y_raw, np.where(np.isfinite(y_b), y_b, np.inf)), y_b)
        # away from the boundaries by a pixel: mixed pixels at a transition are no evidence
        between = (rows > y_top[None, :] + 1.0) & (rows < y_end[None, :] - 1.0)
        far = (wall_any & between & (rho > (r + tol)[None, :])).any(axis=0)
        near = (wall_lab & between & (rho < (r - tol)[None, :])).any(axis=0)
        ceiling_below = (ceil_px & between).any(axis=0)
        in_plane = wall_any & (np.abs(rho - r[None, :]) <= tol[None, :])
        any_plane = in_plane.any(axis=0)
        low_row = h - 1 - np.argmax(in_plane[::-1], axis=0)
        lowest = np.where(any_plane, low_row + 0.5, -np.inf)
        # the wall's lowest pixel below the floor measured at the raw scan: that floor edge hides
        # the wall's foot (a platform's edge in front of a lower floor), it is no junction
        z_low = np.where(any_plane, z[low_row, np.arange(w)], np.nan)
        occluded_foot = floor_visible & (z_low < zf_col - params.level_tol_m / 2)
        hidden_ok = (one_floor_level & np.isfinite(floor_z)
                     & (~np.isfinite(zf_near) | (np.abs(zf_near - floor_z) <= params.level_tol_m)))
        top_height = np.where(np.isfinite(r) & has_top, offset_z + r / np.tan(np.where(has_top, top, 0.5)), np.nan)
    status = np.full(w, COLUMN_OK, np.uint8)
    status[~floor_visible & ~hidden_ok] = FLOOR_UNKNOWN
    status[has_raw & np.isfinite(y_b) & (np.abs(y_b - y_raw) > params.max_raw_disagreement_px)] = RAW_DISAGREES
    status[(np.isfinite(y_b) & (lowest > y_b + 1.0)) | occluded_foot] = WALL_BELOW_FLOOR
    status[(status == COLUMN_OK) & ~np.isfinite(y_b)] = FLOOR_UNKNOWN
    # beside a floor step (a neighbour on another level, or whose wall foot a floor edge hides),
    # the step's edge may hide this column's foot by less than a pixel can show: not judged
    step = np.zeros(w, bool)
    for sft in range(1, params.step_columns + 1):
        for sg in (-sft, sft):
            other = np.roll(zf, sg)
            with np.errstate(invalid="ignore"):
                step |= np.abs(other - zf) > params.level_tol_m
            step |= np.roll(status == WALL_BELOW_FLOOR, sg)
    status[(status == COLUMN_OK) & step] = NEAR_FLOOR_STEP
    status[far | near | ceiling_below] = NOT_ONE_PLANE
    status[~np.isfinite(r)] = NO_WALL_DEPTH
    if not np.isfinite(floor_z):
        status[:] = NO_FLOOR_PLANE
    status[~has_top] = NO_TOP
    recon = np.where(status == COLUMN_OK, theta_b, np.nan)
    observed = observed_floor_edge(y_raw, good, rho, z, wall_seen, floor_px, good & (unf == LAYOUT_FLOOR), offset_z,
                                   params, pure)
    if not np.isfinite(floor_z):  # the view has no floor plane: no floor boundary at all
        observed["ok"][:] = False
    # the wall at the top: its plan line (point, horizontal normal), for the opening test
    if normal is not None:
        top_rows = wall_any & below_top & (rows < y_top[None, :] + k)
        n_top = np.stack([_masked_median(np.asarray(normal, np.float64)[..., i], top_rows) for i in (0, 1)])
    else:
        n_top = np.full((2, w), np.nan)
    observed["ok"] &= ~seen_through_opening(r, n_top, status == COLUMN_OK, observed["r"], params)
    with np.errstate(invalid="ignore"):  # the seen wall is not the wall at the top (soffit, beam)
        observed["behind"] = observed["ok"] & np.isfinite(r) & (observed["r"] > r + tol)
    return recon, status, top_height, observed


def observed_floor_edge(y_raw, good, rho, z, wall_any, floor_px, floor_lab, offset_z: float, params,
                        pure=None) -> dict:
    """The floor-wall edge where a column shows it (issue 25): per column with a raw floor scan
    y_raw (rows, NaN = none), the wall plane right above it and the floor plane right below it,
    each measured away from the mixed pixel at the edge. Checks: the `plane_rows` pixels above
    are all wall (wall_any: pre-fill wall or an unlabelled vertical face; column_floor_boundary
    passes those with |normal z| <= seen_wall_max_nz, a fused wall's normals wave) on one vertical plane (plan
    distances within tol of their median r_w), the `plane_rows` pixels below are all floor (normal
    up) at one height (within level_tol_m / 2 of their median z_f), no pixel of that wall plane
    lies below z_f by more than level_tol_m / 2 (a floor edge hiding the wall's foot), and the two
    planes meet (theta = pi/2 + atan((offset_z - z_f) / r_w)) within `observed_max_px` of the raw
    edge. Returns {"ok" bool (W,), "theta" float64 (W,) the planes' meeting line (NaN where not
    ok), "r" (W,) r_w, "z" (W,) z_f}. Rig agreement is checked by the caller (all cameras)."""
    h, w = good.shape
    k = params.plane_rows
    rows = np.arange(h)[:, None] + 0.5
    with np.errstate(invalid="ignore"):
        has = np.isfinite(y_raw)
        above = (rows < y_raw[None, :] - 1.0) & (rows > y_raw[None, :] - 1.0 - k)
        below = (rows > y_raw[None, :] + 1.0) & (rows < y_raw[None, :] + 1.0 + k)
        n_above, n_below = above.sum(axis=0), below.sum(axis=0)
        # pure pixels only (one label covers what the pixel hits): at an object's side edge the
        # pixel's label and its depth may belong to different surfaces
        pure_px = np.ones((h, w), bool) if pure is None else np.asarray(pure, bool)
        wall_ok = (wall_any & pure_px & above).sum(axis=0) == n_above
        floor_ok = (floor_px & pure_px & below).sum(axis=0) == n_below
        r_w = _masked_median(rho, wall_any & above)
        z_f = _masked_median(z, floor_px & below)
        tol = params.plane_tol_m + params.plane_tol_rel * r_w
        wall_one = ~(wall_any & above & (np.abs(rho - r_w[None, :]) > tol[None, :])).any(axis=0)
        floor_one = ~(floor_px & below & (np.abs(z - z_f[None, :]) > params.level_tol_m / 2)).any(axis=0)
        in_plane = wall_any & (np.abs(rho - r_w[None, :]) <= tol[None, :]) & (rows < y_raw[None, :])
        foot_hidden = (in_plane & (z < z_f[None, :] - params.level_tol_m / 2)).any(axis=0)
        # a step's riser: the wall above the edge runs up into a floor, it is no room wall
        riser = np.zeros(w, bool)
        for j in np.flatnonzero(has & wall_ok):
            v = int(np.floor(y_raw[j] - 1.0))
            while v >= 0 and in_plane[v, j]:
                v -= 1
            # the pixel where the run ends may be mixed (floor by coverage, the riser's normal)
            riser[j] = v >= 0 and (floor_lab[v, j] or (v >= 1 and floor_px[v - 1, j]))
        hf = offset_z - z_f
        ok = (has & (n_above >= 2) & (n_below >= 2) & wall_ok & floor_ok & wall_one & floor_one & ~foot_hidden & ~riser
              & np.isfinite(r_w) & (r_w > 0) & np.isfinite(hf) & (hf > 0))
        theta = np.where(ok, np.pi / 2 + np.arctan2(np.where(ok, hf, 1.0), np.where(ok, r_w, 1.0)), np.nan)
        ok &= np.abs(theta_to_row(theta, h) - y_raw) <= params.observed_max_px
        # beside a column whose floor at the edge is on another level, or whose wall goes below
        # its floor: a floor step's edge may hide this column's wall foot by less than a pixel
        step = np.zeros(w, bool)
        level_z = np.where(floor_ok & floor_one, z_f, np.nan)
        for sft in range(1, params.step_columns + 1):
            for sg in (-sft, sft):
                step |= np.abs(np.roll(level_z, sg) - level_z) > params.level_tol_m
                step |= np.roll(foot_hidden & has, sg)
        ok &= ~step
    return {"ok": ok, "theta": np.where(ok, theta, np.nan), "r": np.where(ok, r_w, np.nan),
            "z": np.where(ok, z_f, np.nan)}


def seen_through_opening(r_top, n_top, one_plane, r_obs, params, min_columns: int = 3) -> np.ndarray:
    """Columns whose seen floor edge lies behind the wall at their top (r_obs > r_top + tol), where
    that wall's plane reaches the floor in another column of the camera: the edge is seen through
    an opening in the room's wall (a doorway), so it is another room's, not this room's floor
    line. A soffit's or a beam's face never reaches the floor: behind them the seen edge is the
    room's. r_top, r_obs float (W,) plan distances (NaN = none), n_top float (2, W) the top wall's
    horizontal normal (x, y), one_plane bool (W,) the wall at the top reaches the floor line (a
    valid reconstruction); that must hold in at least `min_columns` columns of the plane (one
    mixed column at a soffit's end is no wall). -> bool (W,)."""
    w = r_top.shape[0]
    lon, _ = pixel_lon_lat(w // 2, w)
    hor = np.stack([np.sin(lon), np.cos(lon)])  # (2, W) the columns' horizontal directions
    with np.errstate(invalid="ignore"):
        tol = params.plane_tol_m + params.plane_tol_rel * r_top
        behind = np.isfinite(r_obs) & np.isfinite(r_top) & (r_obs > r_top + tol)
    out = np.zeros(w, bool)
    ref = np.flatnonzero(one_plane & np.isfinite(r_top))
    if not behind.any() or ref.size == 0:
        return out
    q = hor[:, ref] * r_top[ref]  # (2, R) plan points of walls that reach the floor
    with np.errstate(invalid="ignore", divide="ignore"):
        n_ref = n_top[:, ref] / np.hypot(*n_top[:, ref])
    for j in np.flatnonzero(behind):
        n = n_top[:, j]
        if not np.isfinite(n).all() or np.hypot(*n) < 0.5:
            out[j] = True  # the top wall's orientation is unknown: cannot rule an opening out
            continue
        n = n / np.hypot(*n)
        p = hor[:, j] * r_top[j]
        same = (np.abs(n @ (q - p[:, None])) <= tol[j]) & (n @ n_ref >= 0.95)  # the same plane, facing the same way
        out[j] = int(same.sum()) >= min_columns
    return out


def second_level(z: np.ndarray, area: np.ndarray, main: float, tol: float, bin_m: float,
                 min_fraction: float) -> tuple[float, float]:
    """The largest cluster of heights z (n,) more than `tol` from `main`, weighted by the surface
    area each pixel covers, area (n,): (its median height, its share of the whole area); (NaN,
    share) when it covers less than `min_fraction`. Bins of `bin_m`. Area, not pixel count: the
    nadir's many pixels would otherwise hide a platform across the room."""
    z, area = np.asarray(z, np.float64), np.asarray(area, np.float64)
    keep = np.isfinite(z) & np.isfinite(area)
    z, area = z[keep], area[keep]
    if z.size == 0 or not np.isfinite(main) or area.sum() <= 0:
        return float("nan"), 0.0
    sel = np.abs(z - main) > tol
    off, w_off = z[sel], area[sel]
    if off.size == 0:
        return float("nan"), 0.0
    lo = float(off.min())
    bins = np.floor((off - lo) / bin_m).astype(np.int64)
    ids, inv = np.unique(bins, return_inverse=True)
    counts = np.bincount(inv, weights=w_off)
    # a level is a run of neighbouring bins: count each bin with its two neighbours
    full = np.zeros(int(ids.max()) + 3)
    full[ids + 1] = counts
    window = full[:-2] + full[1:-1] + full[2:]
    kbin = int(np.argmax(window))
    centre = lo + (kbin + 0.5) * bin_m
    near = np.abs(off - centre) <= 1.5 * bin_m
    share = float(w_off[near].sum() / area.sum())
    level = float(np.median(off[near]))
    return (level, share) if share >= min_fraction else (float("nan"), share)


def level_heights(depth, layout_unfilled, normal, offset_z: float, ceiling: bool,
                  min_normal_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Heights (n,) in the scan frame of one camera's pre-fill ceiling (floor) pixels whose normal
    faces down (up), and the horizontal area (n,) each covers (depth^2 cos(lat) / |sin(lat)|, up
    to a constant)."""
    good, _, z = _pixel_geometry(depth, offset_z)
    h, w = np.shape(depth)
    _, lat = pixel_lon_lat(h, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        area = np.asarray(depth, np.float64) ** 2 * (np.cos(lat) / np.maximum(np.abs(np.sin(lat)), 1e-3))[:, None]
    cls = LAYOUT_CEILING if ceiling else LAYOUT_FLOOR
    ok = good & (np.asarray(layout_unfilled) == cls)
    if normal is not None:
        nz = np.asarray(normal, np.float64)[..., 2]
        with np.errstate(invalid="ignore"):
            ok &= np.isfinite(nz) & ((-nz if ceiling else nz) >= min_normal_z)
    return z[ok], area[ok]
