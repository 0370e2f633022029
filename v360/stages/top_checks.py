"""Checks of a top boundary beyond its own transition (issue 25), used by edge_scan.

First line: the top boundary is a column's first ceiling -> wall line, scanning top-down. Where
the column shows, above the ceiling run of the transition taken, a wall pixel whose upper
neighbour was not rendered (a scan hole: a fused stair shaft whose top corner was never seen),
the first line may lie in that hole, and the line taken may be a lower one (the room's ceiling
beyond the shaft meeting the room wall, 20+ rows below the shaft's line): that column has no top.
A wall at the zenith row (a beam's underside overhead) hides no line.
"""
from __future__ import annotations

import numpy as np

from v360.conventions import LAYOUT_CEILING, LAYOUT_NONE, LAYOUT_WALL


def first_line_hidden(layout: np.ndarray, y_top: np.ndarray) -> np.ndarray:
    """layout uint8 (H, W) (crf.layout), y_top float64 (W,) rows of the top transitions (NaN =
    none) -> bool (W,): above the ceiling run ending at y_top the column has a wall pixel whose
    upper neighbour is layout 0 (not rendered), so the first line may be hidden (module doc)."""
    lay = np.asarray(layout)
    h, w = lay.shape
    rows = np.arange(h)[:, None]
    unseen_top = np.zeros_like(lay, dtype=bool)
    unseen_top[1:] = (lay[1:] == LAYOUT_WALL) & (lay[:-1] == LAYOUT_NONE)
    ok = np.isfinite(y_top)
    v = np.where(ok, np.floor(np.where(ok, y_top, 1.0)).astype(int) - 1, 0)  # last row of the ceiling run
    v = np.clip(v, 0, h - 1)
    cols = np.arange(w)
    not_ceiling = np.maximum.accumulate(np.where(lay != LAYOUT_CEILING, rows, -1), axis=0)
    start = not_ceiling[v, cols] + 1  # first row of that ceiling run
    return ok & (unseen_top & (rows < start[None, :])).any(axis=0)
