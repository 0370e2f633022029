"""Which truth boundaries are in plain view, for recall figures (issue 25).

A column's truth boundary (helpers.surface_render.truth_boundaries: the top = first ceiling ->
wall transition, the floor line = the room wall's foot) is in plain view when the pixel-centre
rays `delta_px` rows above and below it hit, on the clean truth surfaces, the two surfaces the
boundary separates (ceiling over wall for the top, wall over floor for the floor line), nothing
stands in front of them (for the floor line: the first hit of the whole room is the room shell's
hit, within 1 cm, so soffits, beams, risers and furniture in front do not count), and, where a
rendered depth is given, both pixels were rendered (depth > 0: a fused scan's hole is not in
view). Recall = valid columns among those in plain view.
"""
from __future__ import annotations

import numpy as np

from helpers.analytic import MISS
from helpers.surface_render import _layout_of_labels, _shade, shell_surfaces
from test_render import surface_arrays
from v360.conventions import lon_lat_to_direction, pixel_lon_lat, row_to_theta, theta_to_row

CEILING, WALL, FLOOR = 1, 2, 3
SAME_SURFACE_M = 0.01


def _cast_class(S, cam, lon, theta):
    d = lon_lat_to_direction(lon, np.pi / 2 - theta).reshape(-1, 3)
    t, _, lab = _shade(S, np.asarray(cam, float), d)
    cls = np.where(lab == MISS, 0, _layout_of_labels(np.where(lab == MISS, -1, lab)))
    return cls, t


def boundary_in_plain_view(truth, cam, theta, height: int, which: str, delta_px: float = 1.0,
                           depth: np.ndarray | None = None) -> np.ndarray:
    """bool (W,): the truth boundary `theta` (W,) of `which` ("top" or "bottom") is in plain view
    from camera `cam` in a panorama of `height` rows (see the module doc). depth: the rendered
    depth (H, W) of that camera, or None."""
    theta = np.asarray(theta, np.float64)
    w = theta.size
    lon, _ = pixel_lon_lat(height, w)
    ok = np.isfinite(theta)
    th = np.where(ok, theta, np.pi / 2)
    row = theta_to_row(th, height)
    upper, lower = (CEILING, WALL) if which == "top" else (WALL, FLOOR)
    full = surface_arrays(truth.surfaces)
    shell = surface_arrays(shell_surfaces(truth)) if which == "bottom" else None
    cols = np.arange(w)
    for sign, want in ((-1, upper), (1, lower)):
        r = row + sign * delta_px
        th_s = row_to_theta(np.clip(r, 0.0, height), height)
        cls, t = _cast_class(full, cam, lon, th_s)
        ok &= (cls == want) & (r > 0) & (r < height)
        if shell is not None:
            _, t_shell = _cast_class(shell, cam, lon, th_s)
            ok &= np.abs(t - t_shell) < SAME_SURFACE_M
        if depth is not None:
            pix = np.clip(np.floor(r).astype(int), 0, height - 1)
            ok &= depth[pix, cols] > 0
    return ok


def recall(valid: np.ndarray, plain: np.ndarray) -> tuple[int, int]:
    """(valid columns in plain view, columns in plain view)."""
    return int((np.asarray(valid) & plain).sum()), int(plain.sum())
