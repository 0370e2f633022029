"""What a finished test store holds, read directly (no reader, no checks): a building's arrays and
a task's completion marker (layout: v360/pipeline/state/state.py)."""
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


def marker_json(stage: str = "render", source: str | None = "synthetic", building_id: str | None = "b",
                shard: int | None = 0, views=(0, 2), **fields) -> dict:
    """The JSON of a valid completion marker of one task (schema 2, one output array "depth" of one
    shard object), with `fields` replacing top-level keys: what Marker.from_json accepts."""
    from v360.pipeline.state.state import MARKER_SCHEMA, task_id

    group = f"{source}/{building_id}"
    out = {
        "schema": MARKER_SCHEMA, "key": "k" * 64, "task": task_id(stage, source, building_id, shard),
        "stage": stage, "version": "1", "params": {"samples": 1}, "significant": {"samples": 1},
        "identity": {"source": source, "building_id": building_id, "shard": shard, "views": list(views)},
        "inputs": {}, "outputs": {} if source is None else {"depth": {"checksummed": True, "shards": [
            {"path": f"{group}/depth/c/{shard}/0/0/0", "size": 10, "sha256": "a" * 64, "crc32c": 12345}]}},
        "output_id": "o" * 32, "warnings": [], "facts": {}, "started": 1.0, "finished": 2.0, "seconds": 1.0,
        "host": "h", "pid": 1, "versions": {"v360": "0.1.0"}}
    out.update(fields)
    return out
