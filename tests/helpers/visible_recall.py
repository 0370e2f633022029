"""Recall of the boundaries where they are in plain view (issue 25), from the truth caster.

A truth boundary of a column is in plain view when the rays one pixel above and one pixel below
it, cast into everything the renderer sees, hit the two surfaces that meet there (ceiling over
wall for the top, wall over floor for the floor line) at the distance the reference surfaces give:
nothing stands in front of it and both surfaces are rendered. The reference is the room without
its thin objects (surfaces named `thin_*`: handrails, curtain rails, pendant lamps) for the top,
and the room shell (helpers.surface_render.shell_surfaces: soffits and beams removed, openings
closed, risers as floor) for the floor line. Where a rendered depth is given (a fused room: its
scan holes are not in view), both pixels must also have been rendered (depth > 0). Recall = valid
columns among those in plain view. The one recall helper of the golden tests (clean rooms,
tests/test_real_rooms_golden.py; fused rooms, tests/test_fused_golden.py).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from helpers.surface_render import _layout_of_labels, _shade, shell_surfaces, truth_boundaries
from helpers.analytic import MISS
from test_render import cast_surfaces, surface_arrays
from v360.conventions import lon_lat_to_direction, pixel_lon_lat

THIN_PREFIX = "thin_"


def room_truth(truth):
    """The Truth without its thin objects: the room whose lines the boundaries are."""
    return replace(truth, surfaces=[s for s in truth.surfaces if not s.name.startswith(THIN_PREFIX)])


def room_truth_boundaries(truth, cam, width: int):
    """truth_boundaries of the room without its thin objects: (theta_top, theta_floor) float64 (W,)."""
    return truth_boundaries(room_truth(truth), cam, width)


def _cast(S, cam, lon, theta):
    d = lon_lat_to_direction(lon, np.pi / 2 - theta).reshape(-1, 3)
    depth, _, lab = _shade(S, np.asarray(cam, float), d)
    cls = np.where(lab == MISS, 0, _layout_of_labels(np.where(lab == MISS, -1, lab)))
    return depth, cls


def plain_view(truth, cam, theta: np.ndarray, upper: int, lower: int, floor_line: bool, height: int,
               depth: np.ndarray | None = None) -> np.ndarray:
    """bool (W,): the truth boundary theta (W,) of one camera is in plain view (module doc).
    upper / lower: the layout classes above / below it (1 ceiling, 2 wall, 3 floor); depth: the
    rendered depth (H, W) of that camera, or None (an exact render: every pixel rendered)."""
    w = theta.size
    lon, _ = pixel_lon_lat(height, w)
    full = surface_arrays(truth.surfaces)
    ref = surface_arrays(shell_surfaces(room_truth(truth)) if floor_line else room_truth(truth).surfaces)
    ok = np.isfinite(theta)
    th = np.where(ok, theta, 1.0)
    px = np.pi / height
    seen = ok.copy()
    for sign, cls_want in ((-1.0, upper), (1.0, lower)):
        t = np.clip(th + sign * px, 1e-6, np.pi - 1e-6)
        d_full, c_full = _cast(full, cam, lon, t)
        d_ref, _ = _cast(ref, cam, lon, t)
        with np.errstate(invalid="ignore"):
            seen &= (c_full == cls_want) & (d_full > 0) & (np.abs(d_full - d_ref) <= 0.01 + 0.005 * d_ref)
        if depth is not None:
            row = np.clip(np.floor(t * height / np.pi).astype(int), 0, height - 1)
            seen &= np.asarray(depth)[row, np.arange(w)] > 0
    return seen


def recall(valid: np.ndarray, plain: np.ndarray) -> tuple[int, int]:
    """(valid columns in plain view, columns in plain view)."""
    return int((np.asarray(valid) & plain).sum()), int(plain.sum())


def visible_recall(truth, cam, valid_top, valid_bottom, height: int):
    """(top_visible bool (W,), bottom_visible bool (W,), top recall, bottom recall) of one camera;
    a recall is NaN where no column is in plain view."""
    tt, tb = room_truth_boundaries(truth, cam, 2 * height)
    vt = plain_view(truth, cam, tt, 1, 2, False, height)
    vb = plain_view(truth, cam, tb, 2, 3, True, height)
    rt = float(np.asarray(valid_top)[vt].mean()) if vt.any() else float("nan")
    rb = float(np.asarray(valid_bottom)[vb].mean()) if vb.any() else float("nan")
    return vt, vb, rt, rb


def thin_near_line(truth, cam, theta: np.ndarray, height: int, rows: float = 2.0) -> np.ndarray:
    """bool (W,): a thin object (a `thin_*` surface) is seen within `rows` pixel rows of the truth
    line theta (W,) of one camera: the columns where it could move the boundary."""
    thin = [s for s in truth.surfaces if s.name.startswith(THIN_PREFIX)]
    w = theta.size
    if not thin:
        return np.zeros(w, bool)
    lon, _ = pixel_lon_lat(height, w)
    full = surface_arrays(truth.surfaces)
    names = np.array([s.name.startswith(THIN_PREFIX) for s in truth.surfaces])
    ok = np.isfinite(theta)
    out = np.zeros(w, bool)
    for k in np.linspace(-rows, rows, int(8 * rows) + 1):
        t = np.clip(np.where(ok, theta, 1.0) + k * np.pi / height, 1e-6, np.pi - 1e-6)
        d = lon_lat_to_direction(lon, np.pi / 2 - t).reshape(-1, 3)
        with np.errstate(invalid="ignore"):
            idx, _ = cast_surfaces(full, np.asarray(cam, float), d)
        out |= ok & (idx >= 0) & names[np.maximum(idx, 0)]
    return out
