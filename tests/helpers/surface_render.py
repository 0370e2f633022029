"""Exact numpy renders of a synthetic building's truth surfaces (no Blender), and per-column truth
boundaries found on the same surfaces (issue 15).

The synthetic generator's Truth lists every planar rectangle it meshes and writes (with the ids
the files carry), so a ray cast on those rectangles is what a perfect renderer of the written
files sees. `render_rig` returns the render stage's arrays (depth, normal, matte ranks from
ss x ss sub-rays near label edges); `truth_boundaries` finds, per column at its pixel-centre
longitude, the first ceiling -> wall transition top-down (the top boundary's definition) and the
floor line of the room wall: the first floor -> wall transition bottom-up in the room shell,
where soffits, beams and furniture are removed, door openings closed and step risers count as floor (the
wall's foot on whatever floor level it stands). Transitions are bracketed on a fine grid and
bisected to 1e-6 rad.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from helpers.analytic import MISS, _ranks
from test_render import cast_surfaces, surface_arrays
from v360.conventions import lon_lat_to_direction, pixel_directions, pixel_lon_lat, rig_positions
from v360.labels.tables import load_label_tables


def _layout_of_labels(labels: np.ndarray) -> np.ndarray:
    """Source label ids (MP3D category index, -1 unlabelled) -> layout class (0 none, 1 ceiling, 2 wall, 3 floor, 4 other)."""
    tables = load_label_tables("mp3d_category")
    idx, unknown = tables.index(np.asarray(labels))
    return np.where(unknown | (np.asarray(labels) < 0), 4, tables.source_layout()[idx])


def _shade(S, o, d):
    with np.errstate(invalid="ignore"):  # rays parallel to a surface
        idx, t = cast_surfaces(S, o, d)
    hit = idx >= 0
    n = np.where(hit[:, None], S["normal"][np.maximum(idx, 0)], 0.0)
    flip = np.sum(n * d, axis=1) > 0
    n[flip] *= -1
    depth = np.where(hit, t, 0.0)
    label = np.where(hit, S["label"][np.maximum(idx, 0)], MISS)
    return depth, n, label


def render(S, cam, height: int, ss: int = 4, ranks: int = 6) -> dict[str, np.ndarray]:
    """One equirectangular camera: depth (H, W), normal (H, W, 3), matte_label / matte_coverage (H, W, K), label (H, W)."""
    h, w = height, 2 * height
    o = np.asarray(cam, np.float64)
    depth, normal, label = _shade(S, o, pixel_directions(h, w).reshape(-1, 3))
    lab = label.reshape(h, w)
    edge = np.zeros((h, w), bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            edge |= np.roll(np.roll(lab, du, axis=1), dv, axis=0) != lab
    grow = edge.copy()
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            grow |= np.roll(np.roll(edge, du, axis=1), dv, axis=0)
    ml = np.full((h, w, ranks), -1, np.int32)
    mc = np.zeros((h, w, ranks), np.float32)
    whole = lab != MISS
    ml[..., 0] = np.where(whole, lab, -1)
    mc[..., 0] = whole
    vv, uu = np.nonzero(grow)
    offs = (np.arange(ss) + 0.5) / ss
    x = uu[:, None, None] + offs[None, None, :]
    y = vv[:, None, None] + offs[None, :, None]
    d = lon_lat_to_direction(2.0 * np.pi * (x / w - 0.5), np.pi * (0.5 - y / h)).reshape(-1, 3)
    _, _, sub = _shade(S, o, d)
    ml[vv, uu], mc[vv, uu] = _ranks(sub.reshape(vv.size, ss * ss), ranks)
    return {"depth": depth.reshape(h, w).astype(np.float32), "normal": normal.reshape(h, w, 3).astype(np.float32),
            "matte_label": ml, "matte_coverage": mc, "label": np.where(lab == MISS, -1, lab).astype(np.int32)}


def render_rig(truth, height: int, baseline: float = 0.26) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """All views x 4 rig cameras of a Truth -> (arrays with leading (V, 4) axes, camera centres (V, 4, 3))."""
    S = surface_arrays(truth.surfaces)
    cams = rig_positions(truth.scan_xyz, baseline)
    views = [[render(S, cams[v, c], height) for c in range(4)] for v in range(len(cams))]
    arrays = {k: np.stack([np.stack([c[k] for c in v]) for v in views]) for k in views[0][0]}
    return arrays, cams


def shell_surfaces(truth):
    """The room shell of a Truth for the floor-line truth: soffits, beams and furniture (objects
    other than columns) removed, openings closed, risers and door thresholds relabelled floor."""
    floor_id = truth.category_index["floor"]
    out = []
    for s in truth.surfaces:
        if s.name.startswith(("soffit_", "beam_")) or s.label == "door" or (s.kind == "object" and s.label != "column"):
            continue
        if s.name.startswith("riser_") or s.name == "door_threshold":
            s = replace(s, label_id=floor_id)
        if s.kind == "room" and s.holes:
            s = replace(s, holes=[])
        out.append(s)
    return out


def _first_transition(S, cam, lon, upper: int, lower: int, top_down: bool, samples: int) -> np.ndarray:
    """theta float64 (W,) of the first upper -> lower layout-class transition along each column,
    top-down (from theta 0) or bottom-up (from pi); NaN = none."""
    w = lon.size
    th = (np.arange(samples) + 0.5) / samples * np.pi
    if not top_down:
        th = th[::-1]

    def classes(theta):  # theta (W, n) -> layout class (W, n)
        d = lon_lat_to_direction(np.broadcast_to(lon[:, None], theta.shape), np.pi / 2 - theta).reshape(-1, 3)
        _, _, lab = _shade(S, np.asarray(cam, float), d)
        return np.where(lab == MISS, 0, _layout_of_labels(np.where(lab == MISS, -1, lab))).reshape(theta.shape)

    cls = classes(np.broadcast_to(th[None, :], (w, samples)))
    trans = (cls[:, :-1] == upper) & (cls[:, 1:] == lower)
    has = trans.any(axis=1)
    k = np.argmax(trans, axis=1)
    a, b = th[k], th[np.minimum(k + 1, samples - 1)]
    for _ in range(24):
        mid = (a + b) / 2
        c = classes(mid[:, None])[:, 0]
        up = c == upper
        a, b = np.where(up, mid, a), np.where(up, b, mid)
    return np.where(has, (a + b) / 2, np.nan)


def truth_boundaries(truth, cam, width: int, samples: int = 320,
                     lon_offset_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(theta_top, theta_floor_line) float64 (W,) of one camera (see the module doc), at the
    pixel-centre longitudes moved by lon_offset_px columns.

    The floor line is where the shell's wall (found at the first floor -> wall transition) stands
    on the floor: its plan distance r from the wall point just above the transition, and the
    floor height at its foot from a vertical cast 1 mm in front of it, so a floor edge that hides
    the foot (a platform's edge seen from above a lower floor) does not count as the foot."""
    lon, _ = pixel_lon_lat(width // 2, width)
    lon = lon + lon_offset_px * 2 * np.pi / width
    cam = np.asarray(cam, float)
    top = _first_transition(surface_arrays(truth.surfaces), cam, lon, 1, 2, True, samples)
    shell = surface_arrays(shell_surfaces(truth))
    edge = _first_transition(shell, cam, lon, 3, 2, False, samples)
    ok = np.isfinite(edge)
    th = np.where(ok, edge - 1e-4, 2.0)  # just above: the wall side
    d = lon_lat_to_direction(lon, np.pi / 2 - th).reshape(-1, 3)
    _, t = cast_surfaces(shell, cam, d)
    r = t * np.cos(np.pi / 2 - th)
    horiz = np.stack([np.sin(lon), np.cos(lon), np.zeros_like(lon)], 1)
    foot = cam[None, :] + (r - 1e-3)[:, None] * horiz
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), foot.shape)
    with np.errstate(invalid="ignore"):
        _, td = cast_surfaces(shell, np.where(np.isfinite(foot), foot, 0.0), down)  # one origin per ray
    z = np.where(ok & np.isfinite(r), foot[:, 2] - td, np.nan)
    bottom = np.pi / 2 + np.arctan2(cam[2] - z, r)
    return top, np.where(ok, bottom, np.nan)
