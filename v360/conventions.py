"""The output contract, written once (see docs/conventions.md and the shared conventions).

Every stage and every test uses these helpers for the pixel <-> direction mapping, the rig,
and the boundary angle <-> row conversion, so there is exactly one definition of each.

Frame: the source building's world frame, metres, z up.
Equirectangular W x H, W = 2H, row 0 at the top, pixel centres at (u + 0.5, v + 0.5):
    lon = 2*pi*((u + 0.5)/W - 0.5)      0 at the centre column, increasing to the right
    lat = pi*(0.5 - (v + 0.5)/H)        +pi/2 at the top
    d   = (cos(lat) sin(lon), cos(lat) cos(lon), sin(lat))
The centre column looks along +y, column 3W/4 along +x, the top row along +z.
Boundaries are stored as theta = angle from the zenith in radians; a continuous row coordinate
y (0 at the top edge of row 0, row v's centre at v + 0.5) maps to theta = pi * y / H.
"""
from __future__ import annotations

import numpy as np

CAMERAS: tuple[str, ...] = ("center", "down", "up", "right")
DEFAULT_BASELINE_M = 0.26
DEFAULT_HEIGHT = 256

# Layout classes (the `layout` array).
LAYOUT_NONE, LAYOUT_CEILING, LAYOUT_WALL, LAYOUT_FLOOR = 0, 1, 2, 3
# Only used inside the CRF stage before filling: pixels of a surface that is not ceiling/wall/floor.
LAYOUT_OTHER = 4

# Invalid / "no value" encodings (depth 0 = no surface hit).
BLENDER_DEPTH_MISS = 1e9  # Cycles writes 1e10 for rays that hit nothing; anything above this is a miss


def rig_offsets(baseline: float = DEFAULT_BASELINE_M) -> np.ndarray:
    """Camera centre offsets from the scan position, float64 (4, 3), in CAMERAS order.

    center = t, down = t - b z, up = t + b z, right = t + b x. No camera is rotated.
    """
    b = float(baseline)
    return np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -b], [0.0, 0.0, b], [b, 0.0, 0.0]])


def rig_positions(scan_xyz: np.ndarray, baseline: float = DEFAULT_BASELINE_M) -> np.ndarray:
    """Camera centres float64 (..., 4, 3) for scan positions (..., 3)."""
    scan_xyz = np.asarray(scan_xyz, dtype=np.float64)
    return scan_xyz[..., None, :] + rig_offsets(baseline)


def pixel_lon_lat(height: int = DEFAULT_HEIGHT, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Longitude per column float64 (W,) and latitude per row float64 (H,) at pixel centres."""
    width = 2 * height if width is None else width
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    lon = 2.0 * np.pi * ((u + 0.5) / width - 0.5)
    lat = np.pi * (0.5 - (v + 0.5) / height)
    return lon, lat


def lon_lat_to_direction(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Unit directions (..., 3) for broadcastable longitude and latitude arrays (radians)."""
    lon, lat = np.broadcast_arrays(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
    cl = np.cos(lat)
    return np.stack([cl * np.sin(lon), cl * np.cos(lon), np.sin(lat)], axis=-1)


def pixel_directions(height: int = DEFAULT_HEIGHT, width: int | None = None) -> np.ndarray:
    """Unit ray direction of every pixel centre, float64 (H, W, 3), world frame (cameras are not rotated)."""
    lon, lat = pixel_lon_lat(height, width)
    return lon_lat_to_direction(lon[None, :], lat[:, None])


def direction_to_pixel(d: np.ndarray, height: int = DEFAULT_HEIGHT, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (u, v) (pixel centres at integer + 0.5 convention undone:
    returns the fractional column/row index such that a pixel centre gives exactly u, v)."""
    width = 2 * height if width is None else width
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1)
    lon = np.arctan2(d[..., 0], d[..., 1])
    lat = np.arcsin(np.clip(d[..., 2] / n, -1.0, 1.0))
    u = (lon / (2.0 * np.pi) + 0.5) * width - 0.5
    v = (0.5 - lat / np.pi) * height - 0.5
    return u, v


def column_to_lon(x: np.ndarray, width: int) -> np.ndarray:
    """Continuous column coordinate x (0 = left edge of column 0; column u's centre is u + 0.5) ->
    longitude (radians, -pi at x = 0); the inverse of lon_to_column."""
    return 2.0 * np.pi * (np.asarray(x, np.float64) / width - 0.5)


def lon_to_column(lon: np.ndarray, width: int) -> np.ndarray:
    """Longitude (radians) -> continuous column coordinate x (0 = left edge of column 0)."""
    return (lon / (2.0 * np.pi) + 0.5) * width


def theta_to_row(theta: np.ndarray, height: int = DEFAULT_HEIGHT) -> np.ndarray:
    """Zenith angle theta (radians) -> continuous row coordinate y (0 = top edge of row 0)."""
    return np.asarray(theta, dtype=np.float64) * height / np.pi


def row_to_theta(y: np.ndarray, height: int = DEFAULT_HEIGHT) -> np.ndarray:
    """Continuous row coordinate y (0 = top edge of row 0; row v's centre is v + 0.5) -> theta."""
    return np.asarray(y, dtype=np.float64) * np.pi / height


def depth_to_points(depth: np.ndarray, camera_xyz: np.ndarray) -> np.ndarray:
    """Depth float (H, W) + camera centre (3,) -> world points float64 (H, W, 3); NaN where depth == 0."""
    h, w = depth.shape
    d = pixel_directions(h, w)
    pts = np.asarray(camera_xyz, np.float64) + d * depth[..., None].astype(np.float64)
    pts[depth <= 0] = np.nan
    return pts


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Scene-linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1 transfer function)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> scene-linear [0, 1]."""
    x = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))
