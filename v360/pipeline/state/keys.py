"""Task ids ("stage/source/building/shard-k") and content-hash task keys: sha256 over canonical JSON
(sorted keys, no whitespace, UTF-8)."""
from __future__ import annotations

import hashlib
import json
from typing import Any


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no insignificant whitespace; NaN/inf are refused (not canonical)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def task_key(stage: str, version: str, params: dict, upstream_keys: list[str], identity: dict) -> str:
    """Key of one task: what it computes (stage, code version, significant params), from what
    (the keys of its upstream tasks) and for which slice of the data (identity: building, shard, views)."""
    payload = {"stage": stage, "version": version, "params": params,
               "upstream": list(upstream_keys), "identity": identity}
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


def task_id(stage: str, source: str | None, building_id: str | None, shard: int | None) -> str:
    """The id of one task: "<stage>/<source>/<building_id>/shard-<k>", the stage name for dataset tasks."""
    if source is None:
        return stage
    return f"{stage}/{source}/{building_id}/shard-{shard}"
