"""Analytic truth of the scan_like synthetic building for golden tests (issue 8).

Boundaries come from the room box in the building's local frame (Truth.frame): the ceiling-wall
and floor-wall boundaries of the rotated rectangle; per-pixel truth from the truth surfaces
(test_render.cast_surfaces / analytic_view)."""
from __future__ import annotations

import numpy as np

from test_render import analytic_view, cast_surfaces, surface_arrays
from v360.conventions import lon_lat_to_direction, pixel_lon_lat, row_to_theta, theta_to_row


def plan_distance(truth, cam: np.ndarray, width: int) -> np.ndarray:
    """Horizontal distance float64 (W,) from camera `cam` (world) to the room walls per column."""
    inv = np.linalg.inv(truth.frame)
    p = inv[:3, :3] @ cam + inv[:3, 3]
    lon, _ = pixel_lon_lat(width // 2, width)
    d = np.stack([np.sin(lon), np.cos(lon), np.zeros_like(lon)], 1) @ inv[:3, :3].T
    room = truth.rooms[0]
    t = np.full(width, np.inf)
    for ax in (0, 1):
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(d[:, ax] > 0, (room.hi[ax] - p[ax]) / d[:, ax], (room.lo[ax] - p[ax]) / d[:, ax])
        t = np.minimum(t, np.where(np.isfinite(tt) & (tt > 0), tt, np.inf))
    return t


def boundaries(truth, cam: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """True ceiling-wall and floor-wall theta float64 (W,)."""
    r = plan_distance(truth, cam, width)
    z0 = truth.frame[2, 3] + truth.rooms[0].lo[2]
    z1 = truth.frame[2, 3] + truth.rooms[0].hi[2]
    return np.arctan2(r, z1 - cam[2]), np.pi - np.arctan2(r, cam[2] - z0)


def floor_edge_visible(truth, S, cam: np.ndarray, theta_bottom: np.ndarray, h: int, delta_px: float = 0.5):
    """bool (W,): the floor-wall edge of the column is in sight (the wall just above it and the
    floor just below it are what the rays hit, at their analytic distances)."""
    w = theta_bottom.size
    lon, _ = pixel_lon_lat(h, w)
    names = [s.name for s in truth.surfaces]
    ok = np.ones(w, bool)
    for sign, want in ((-1, "wall_"), (1, "floor")):
        th = row_to_theta(theta_to_row(theta_bottom, h) + sign * delta_px, h)
        d = lon_lat_to_direction(lon, np.pi / 2 - th).reshape(-1, 3)
        idx, _ = cast_surfaces(S, np.asarray(cam, float), d)
        ok &= np.array([i >= 0 and names[i].startswith(want) for i in idx])
    return ok


def structural_truth(truth, S, cam, h: int, tables):
    """(expected structural class uint8 (H, W), edge-free mask bool (H, W)): the class of the one
    label the pixel's footprint sees (void where nothing is hit or the surface is unlabelled)."""
    A = analytic_view(S, np.asarray(cam, float), h, s=3)
    edge_free = A["lmin"] == A["lmax"]
    lab = np.where(A["lmin"] > -(10 ** 6), A["lmin"], -1)
    idx, _ = tables.index(lab)
    return tables.to_structural[idx], edge_free


__all__ = ["boundaries", "floor_edge_visible", "plan_distance", "structural_truth", "surface_arrays"]
