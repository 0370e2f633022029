"""Geometry of one sample, for dataset users (re-exported by v360.reader): pixel <-> direction,
depth -> point cloud, boundary theta -> rows, wall corners; all per conventions.py."""
from __future__ import annotations

import functools

import numpy as np

from v360 import conventions
from v360.conventions import depth_to_points, theta_to_row
from v360.errors import ReaderError


@functools.lru_cache(maxsize=8)
def _directions(height: int, width: int) -> np.ndarray:
    d = conventions.pixel_directions(height, width)
    d.setflags(write=False)
    return d


def pixel_to_direction(u, v, height: int, width: int | None = None) -> np.ndarray:
    """Unit world-frame ray direction(s) float64 (..., 3) of integer pixel column(s) u and row(s) v
    (pixel centres), per conventions.pixel_directions. Inverse: `direction_to_pixel`."""
    width = 2 * height if width is None else width
    return _directions(int(height), int(width))[np.asarray(v, np.intp), np.asarray(u, np.intp)]


def depth_to_point_cloud(depth: np.ndarray, camera_center, valid: np.ndarray | None = None,
                         color: np.ndarray | None = None):
    """Points float64 (N, 3) in the building frame of the pixels with valid depth (default depth > 0),
    row-major; with `color` also their colours uint8 (N, 3)."""
    pts = depth_to_points(np.asarray(depth), np.asarray(camera_center, np.float64))
    mask = (np.asarray(depth) > 0) & (True if valid is None else np.asarray(valid, bool))
    return pts[mask] if color is None else (pts[mask], np.asarray(color)[mask])


def sample_point_cloud(sample: dict, with_color: bool = False):
    """The point cloud of one sample (depth_valid pixels, or depth > 0 without the mask)."""
    return depth_to_point_cloud(sample["depth"], sample["camera_center"], sample.get("depth_valid"),
                                sample.get("color") if with_color else None)


def boundary_rows(theta: np.ndarray, height: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Boundary theta (W,) -> continuous row coordinate float64 (W,) (0 = top edge of row 0), NaN where
    invalid; see conventions.theta_to_row."""
    y = theta_to_row(theta, height)
    return y if valid is None else np.where(np.asarray(valid, bool), y, np.nan)


def sample_corners(sample: dict):
    """Wall corners of one sample (v360.layout.corners.wall_corners on its boundaries, validity and
    normals; with `column_status` / `bottom_source` in the sample, soffit / beam / opening columns place no wall): a WallCorners with x (continuous column), theta_top, theta_bottom, occlusion, all (N,).
    Raises v360.layout.corners.CornerError for views whose walls are not Manhattan."""
    from v360.layout.corners import layout_top_valid, wall_corners

    need = ("normal", "boundary_top", "boundary_bottom", "boundary_top_valid", "boundary_bottom_valid")
    missing = [k for k in need if k not in sample]
    if missing:
        raise ReaderError(f"sample_corners needs the arrays {', '.join(need)}; the sample lacks {', '.join(missing)}")
    return wall_corners(sample["boundary_top"], sample["boundary_bottom"], sample["normal"],
                        layout_top_valid(sample["boundary_top_valid"], sample.get("column_status"),
                                         sample.get("bottom_source")),
                        sample["boundary_bottom_valid"])
