"""Wall corners of a Manhattan room, from its layout boundaries and the wall normals along them.

Pure numpy. `wall_corners` finds, column by column, the orientation of the wall seen just below
the ceiling-wall boundary (or above the floor-wall boundary, or at the horizon where neither is
known), snaps it to the room's two Manhattan axes, cuts the panorama into runs of one wall, fits
each wall's line in the floor plan from the boundaries, and puts a corner where two walls meet:

- two perpendicular walls that meet at the run transition give one corner, at the exact
  intersection of their fitted lines (sub-pixel);
- anything else (parallel walls, or perpendicular walls whose lines meet far from the
  transition: an occluding edge, e.g. a column in front of a wall) gives an *occlusion pair*:
  two corners at the same column, the end of the left wall then the start of the right one.

Conventions (docs/conventions.md): x is a continuous column coordinate, 0 at the left edge of
column 0 and column u's centre at u + 0.5 (longitude 2*pi*(x/W - 0.5)); boundaries are theta,
radians from the zenith, row coordinate y = theta * H / pi (both from v360.conventions:
column_to_lon, lon_to_column, theta_to_row). Plan coordinates are camera-relative,
in units of the camera's height below the ceiling (the ceiling plane is at distance 1).

`corners_to_boundaries` turns corners back into 1D boundaries (walls as straight segments between
consecutive corners), the representation HorizonNet trains on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v360.conventions import column_to_lon, lon_to_column, theta_to_row
from v360.errors import CornerError

__all__ = ["WallCorners", "CornerError", "wall_corners", "corners_to_boundaries", "column_wall_axes"]

MANHATTAN_TOL_DEG = 10.0  # a wall normal further than this from both room axes is not Manhattan
MAX_NON_MANHATTAN = 0.1   # fraction of wall samples allowed off-axis (pictures' frames, noise)
MIN_RUN = 3               # columns: shorter runs of one orientation are noise, not walls
JUMP_REL = 0.15           # relative jump of a wall's plane distance that splits a run (occlusion)
MEET_TOL_PX = 3.0         # a perpendicular intersection this close to the run transition is a corner


@dataclass(frozen=True)
class WallCorners:
    """Wall corners of one panorama, sorted by x.

    x float64 (N,): continuous column coordinate; theta_top / theta_bottom float64 (N,): the
    ceiling and floor point of each corner (radians from the zenith); occlusion bool (N,): the
    corner is one end of an occluding edge (it comes in a pair sharing x); axis_deg float: the room's
    Manhattan orientation (normal angle of its first axis in the x-y plane, degrees in [0, 90)).
    """

    x: np.ndarray
    theta_top: np.ndarray
    theta_bottom: np.ndarray
    occlusion: np.ndarray
    axis_deg: float

    def __len__(self) -> int:
        return int(self.x.size)


def _plan_dir(lon):
    lon = np.asarray(lon, np.float64)
    return np.stack([np.sin(lon), np.cos(lon)], axis=-1)


def column_wall_axes(normal: np.ndarray, boundary_top: np.ndarray, boundary_bottom: np.ndarray,
                     band: int = 3) -> tuple[np.ndarray, float, float]:
    """Manhattan wall class of every column.

    normal float32 (H, W, 3) (world frame, towards the camera); boundary_top / boundary_bottom
    float (W,) theta (NaN = unknown). Samples `band` rows just below the top boundary, just above
    the bottom boundary, or (neither known) at the horizon; keeps wall-like normals (|n_z| < 0.3).
    Returns (cls int64 (W,): 0..3 = normal angle axis + k*90 degrees, -1 = no wall seen; axis
    (radians, in [0, pi/2)); off_axis_fraction float).
    """
    h, w = normal.shape[:2]
    top_y = theta_to_row(boundary_top, h)
    bot_y = theta_to_row(boundary_bottom, h)
    cols, rows = [], []
    for u in range(w):
        cand = []
        if np.isfinite(top_y[u]):
            cand += [int(top_y[u]) + 1 + k for k in range(band)]
        if np.isfinite(bot_y[u]):
            cand += [int(np.ceil(bot_y[u])) - 2 - k for k in range(band)]
        if not cand:
            cand = [h // 2 - 1, h // 2]
        for r in cand:
            if 0 <= r < h:
                cols.append(u)
                rows.append(r)
    cols, rows = np.asarray(cols), np.asarray(rows)
    n = normal[rows, cols].astype(np.float64)
    horiz = np.hypot(n[:, 0], n[:, 1])
    wall = (np.abs(n[:, 2]) < 0.3) & (horiz > 0.5)
    cls = np.full(w, -1, np.int64)
    if wall.sum() < 8:
        raise CornerError("fewer than 8 wall normals along the boundaries")
    cols, n = cols[wall], n[wall]
    phi = np.arctan2(n[:, 1], n[:, 0])
    axis = float(np.angle(np.sum(np.exp(4j * phi))) / 4.0) % (np.pi / 2)
    q = (phi - axis) / (np.pi / 2)
    k = np.round(q).astype(np.int64) % 4
    off = np.abs(q - np.round(q)) * 90.0 > MANHATTAN_TOL_DEG
    off_fraction = float(off.mean())
    # majority class per column among its on-axis samples
    votes = np.zeros((w, 4), np.int64)
    np.add.at(votes, (cols[~off], k[~off]), 1)
    has = votes.sum(axis=1) > 0
    cls[has] = votes[has].argmax(axis=1)
    return cls, axis, off_fraction


def _runs(labels: np.ndarray) -> list[list[int]]:
    """Cyclic runs [label, start, length] of equal labels (start in [0, W))."""
    w = labels.size
    change = np.nonzero(labels != np.roll(labels, 1))[0]
    if change.size == 0:
        return [[int(labels[0]), 0, w]]
    out = []
    for i, s in enumerate(change):
        e = change[(i + 1) % change.size]
        out.append([int(labels[s]), int(s), int((e - s) % w) or w])
    return out


def layout_top_valid(top_valid: np.ndarray, column_status: np.ndarray | None,
                     bottom_source: np.ndarray | None = None) -> np.ndarray:
    """The top boundary columns that may place a wall: boundary_top_valid bool (W,) without the
    columns whose top wall is not the wall at the floor (bottom_boundary.column_status
    NOT_ONE_PLANE: a soffit's or a beam's face, the wall over an opening; bottom_source
    SOURCE_SEEN_BEHIND: the floor line seen on the wall behind such a face), so that a corner
    always describes a wall that stands on the floor (docs/conventions.md, boundary_top)."""
    from v360.stages.floor_checks import NOT_ONE_PLANE, SOURCE_SEEN_BEHIND

    ok = np.asarray(top_valid, bool)
    if column_status is not None:
        ok = ok & (np.asarray(column_status) != NOT_ONE_PLANE)
    if bottom_source is not None:
        ok = ok & (np.asarray(bottom_source) != SOURCE_SEEN_BEHIND)
    return ok


def wall_corners(boundary_top: np.ndarray, boundary_bottom: np.ndarray, normal: np.ndarray,
                 top_valid: np.ndarray | None = None, bottom_valid: np.ndarray | None = None) -> WallCorners:
    """Wall corners (see the module docstring) of one panorama.

    boundary_top / boundary_bottom float (W,) theta, NaN where unknown; normal float32 (H, W, 3);
    top_valid / bottom_valid bool (W,) (default: finite). Only valid columns place the walls.
    Raises CornerError when the room is not Manhattan or a wall has no valid boundary at all.
    """
    normal = np.asarray(normal)
    h, w = normal.shape[:2]
    top = np.asarray(boundary_top, np.float64).copy()
    bot = np.asarray(boundary_bottom, np.float64).copy()
    if top.shape != (w,) or bot.shape != (w,):
        raise CornerError(f"boundaries of shape {top.shape} / {bot.shape} do not match normals {normal.shape}")
    if top_valid is not None:
        top[~np.asarray(top_valid, bool)] = np.nan
    if bottom_valid is not None:
        bot[~np.asarray(bottom_valid, bool)] = np.nan
    cls, axis, off = column_wall_axes(normal, top, bot)
    if off > MAX_NON_MANHATTAN:
        raise CornerError(f"not a Manhattan room: {off:.0%} of the wall normals are more than "
                          f"{MANHATTAN_TOL_DEG:g} degrees off the room's axes")
    both = np.isfinite(top) & np.isfinite(bot)
    if not both.any():
        raise CornerError("no column has both a valid top and a valid bottom boundary")
    # floor distance / ceiling distance below/above the camera (both boundaries see the same walls)
    ratio = float(np.median(np.tan(top[both]) / np.tan(np.pi - bot[both])))
    normals = np.stack([np.cos(axis + np.arange(4) * np.pi / 2), np.sin(axis + np.arange(4) * np.pi / 2)], 1)
    dist = _plane_distances(top, bot, cls, normals, ratio)
    walls = _walls(cls, dist)
    if len(walls) < 2:
        raise CornerError("fewer than two walls found")
    xs, tt, tb, occ = _corners_between(walls, normals, ratio, w)
    order = np.argsort(np.asarray(xs), kind="stable")
    return WallCorners(x=np.asarray(xs)[order], theta_top=np.asarray(tt)[order], theta_bottom=np.asarray(tb)[order],
                       occlusion=np.asarray(occ, bool)[order], axis_deg=float(np.degrees(axis)))


def _plane_distances(top: np.ndarray, bot: np.ndarray, cls: np.ndarray, normals: np.ndarray,
                     ratio: float) -> np.ndarray:
    """Plan distance float (W,) of each column's wall plane (of its class `cls`) from the camera,
    from the top boundary, else the bottom one scaled by `ratio`; NaN where unknown."""
    w = top.size
    dirs = _plan_dir(column_to_lon(np.arange(w) + 0.5, w))
    r = np.where(np.isfinite(top), np.tan(np.where(np.isfinite(top), top, 0.0)),
                 ratio * np.tan(np.pi - np.where(np.isfinite(bot), bot, np.pi / 4)))
    r[~(np.isfinite(top) | np.isfinite(bot))] = np.nan
    dist = np.full(w, np.nan)
    ok = cls >= 0
    dist[ok] = -np.einsum("ij,ij->i", normals[cls[ok]], dirs[ok] * r[ok, None])
    return dist


def _occlusion_segments(cls: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Segment number int (W,) per column: a class run is split where the plane distance jumps
    (an occlusion between parallel walls)."""
    w = cls.size
    seg = np.zeros(w, np.int64)
    recent: list[float] = []
    s = 0
    for u in range(w):
        if u > 0 and cls[u] != cls[u - 1]:
            recent = []
        d = dist[u]
        if np.isfinite(d):
            ref = float(np.median(recent)) if recent else np.nan
            if np.isfinite(ref) and abs(d - ref) > JUMP_REL * min(d, ref):
                s += 1
                recent = []
            recent = (recent + [float(d)])[-5:]
        seg[u] = s
    return seg


def _walls(cls: np.ndarray, dist: np.ndarray) -> list[dict]:
    """The walls in column order: {"k": class, "start": column, "n": columns, "D": plane distance},
    runs of at least MIN_RUN columns, neighbouring runs of the same wall split only by a gap merged
    (cyclically)."""
    w = cls.size
    labels = np.where(cls >= 0, cls * 100000 + _occlusion_segments(cls, dist), -1)
    runs = [rn for rn in _runs(labels) if rn[0] >= 0 and rn[2] >= MIN_RUN]
    walls = []
    for lab, s0, n0 in runs:
        k = lab // 100000
        cols = (s0 + np.arange(n0)) % w
        d = dist[cols]
        d = d[np.isfinite(d)]
        if d.size == 0:
            raise CornerError(f"the wall seen at columns {s0}..{(s0 + n0 - 1) % w} has no valid boundary")
        walls.append({"k": int(k), "start": s0, "n": n0, "D": float(np.median(d))})
    merged = []
    for wl in walls:
        if merged and merged[-1]["k"] == wl["k"] and abs(merged[-1]["D"] - wl["D"]) <= JUMP_REL * min(merged[-1]["D"], wl["D"]):
            last = merged[-1]
            last["n"] = (wl["start"] + wl["n"] - last["start"]) % w or w
            continue
        merged.append(wl)
    if len(merged) > 1 and merged[0]["k"] == merged[-1]["k"] and \
            abs(merged[0]["D"] - merged[-1]["D"]) <= JUMP_REL * min(merged[0]["D"], merged[-1]["D"]):
        first = merged.pop(0)
        merged[-1]["n"] = (first["start"] + first["n"] - merged[-1]["start"]) % w or w
    return merged


def _corners_between(merged: list[dict], normals: np.ndarray, ratio: float, w: int) -> tuple[list, list, list, list]:
    """(x, theta_top, theta_bottom, occlusion) of the corners between consecutive walls: where two
    perpendicular walls meet (within MEET_TOL_PX of their gap), else an occlusion corner on each."""
    xs, tt, tb, occ = [], [], [], []

    def point_on(wl, x):
        d = _plan_dir(column_to_lon(x, w))
        denom = -float(normals[wl["k"]] @ d)
        if denom <= 1e-6:
            raise CornerError(f"wall {wl['k']} is not in front of the camera at column {x:.1f}")
        return wl["D"] / denom

    def add(x, rr, o):
        xs.append(x % w)
        tt.append(np.arctan2(rr, 1.0))
        tb.append(np.pi - np.arctan2(rr, ratio))
        occ.append(o)

    for i, a in enumerate(merged):
        b = merged[(i + 1) % len(merged)]
        end_a = a["start"] + a["n"]  # continuous x of the right edge of a's last column (unwrapped)
        gap = (b["start"] - end_a) % w
        x_t = end_a + gap / 2.0
        if (a["k"] - b["k"]) % 2 == 1:
            m = np.array([normals[a["k"]], normals[b["k"]]])
            c = np.linalg.solve(m, [-a["D"], -b["D"]])
            lon_c = np.arctan2(c[0], c[1])
            x_c = lon_to_column(lon_c, w)
            delta = (x_c - x_t + w / 2) % w - w / 2
            if abs(delta) <= MEET_TOL_PX + gap / 2.0:
                add(x_t + delta, float(np.hypot(*c)), False)
                continue
        add(x_t, point_on(a, x_t), True)
        add(x_t, point_on(b, x_t), True)
    return xs, tt, tb, occ


def corners_to_boundaries(corners: WallCorners, width: int) -> tuple[np.ndarray, np.ndarray]:
    """1D boundaries float64 (W,) theta (top, bottom) at the column centres, walls being straight
    segments between consecutive corners (cyclic, in x order) in the ceiling and floor planes."""
    x = np.asarray(corners.x, np.float64)
    n = x.size
    if n < 2:
        raise CornerError("fewer than two corners")
    rt = np.tan(corners.theta_top)             # ceiling plane at distance 1
    rb = np.tan(np.pi - corners.theta_bottom)  # floor plane at distance 1
    uc = np.arange(width) + 0.5
    out_t = np.full(width, np.nan)
    out_b = np.full(width, np.nan)
    d_all = _plan_dir(column_to_lon(uc, width))
    for i in range(n):
        j = (i + 1) % n
        x0, x1 = x[i], x[j]
        span = (x1 - x0) % width if n > 1 else width
        if span == 0:
            continue
        rel = (uc - x0) % width
        cols = np.nonzero(rel <= span)[0]
        for rad, out, f in ((rt, out_t, lambda t: np.arctan2(t, 1.0)), (rb, out_b, lambda t: np.pi - np.arctan2(t, 1.0))):
            p = rad[i] * _plan_dir(column_to_lon(x0, width))
            q = rad[j] * _plan_dir(column_to_lon(x1, width))
            e = q - p
            d = d_all[cols]
            cross_de = d[:, 0] * e[1] - d[:, 1] * e[0]
            t = (p[0] * e[1] - p[1] * e[0]) / np.where(np.abs(cross_de) < 1e-12, np.nan, cross_de)
            out[cols] = f(t)
    return out_t, out_b
