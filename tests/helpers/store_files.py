"""What a finished test store holds, read directly (no reader, no checks): a building's arrays and
a task's completion marker (layout: v360/pipeline/state.py)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr


def building_arrays(store: Path, building: str) -> dict:
    """{array name: its whole content} of one building ("source/building_id")."""
    g = zarr.open_group(str(store), mode="r")[building]
    return {name: np.asarray(a[:]) for name, a in g.arrays()}


def task_marker(store: Path, building: str, stage: str, shard: int) -> dict | None:
    """A shard task's marker, or None where it has none."""
    p = Path(store) / "_v360" / "markers" / building / stage / f"shard-{shard:05d}.json"
    return json.loads(p.read_text()) if p.exists() else None
