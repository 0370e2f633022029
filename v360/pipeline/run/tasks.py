"""A task's execution on a worker (any process that can open the store); its spec: plan.TaskSpec.

A task = one stage applied to one shard of one building (or, for dataset-scope stages, to the
whole store). Execution: delete the old marker, run the stage wrapper, then write the marker
last and atomically. The marker records its upstream tasks' keys and output ids (`inputs`) and, per
output array, the shard objects written with their size, sha256 and crc32c (`outputs`, checked by
state.output_problems and store/vouched.py). Nothing about run state is kept outside the store.
"""
from __future__ import annotations

import json
import os
import platform
import socket
import time
import traceback
import uuid
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from v360.errors import TaskError
from v360.framework.registry import load_registry
from v360.framework.stage import Params
from v360.pipeline.ownership import ReportFolder
from v360.pipeline.plan.plan import TaskSpec
from v360.pipeline.state import state
from v360.pipeline.state.inputs import InputHashes
from v360.pipeline.state.state import parse_task_id, task_id  # noqa: F401 - task ids live in state
from v360.pipeline.store.store import Store, is_checksummed


@lru_cache(maxsize=8)
def _registry(ref: str):
    return load_registry(ref)


@lru_cache(maxsize=64)
def _store(location: str) -> Store:
    return Store(location, create=False)


@lru_cache(maxsize=1)
def software_versions() -> dict:
    import dask
    import zarr

    import v360

    return {"v360": v360.__version__, "python": platform.python_version(), "numpy": np.__version__,
            "zarr": zarr.__version__, "dask": dask.__version__}


class ShardContext:
    """TaskContext implementation for one shard of one building (see stage.TaskContext)."""

    def __init__(self, spec: TaskSpec, store: Store, params: Params, all_params: dict, upstream_markers=None):
        self.spec = spec
        self.upstream_markers = dict(upstream_markers or {})  # {task id: state.Marker} of its upstream tasks
        self.store = store
        self.source = spec.source
        self.building_id = spec.building_id
        self.views = range(spec.view_start, spec.view_stop)
        self.shard = spec.shard
        self.params = params
        self.all_params = all_params
        self.dims = dict(spec.dims)
        self.data_root = spec.data_root
        self.warnings: list[dict] = []
        self.facts: dict = {}
        self._attrs: dict | None = None

    def building_attrs(self) -> dict:
        if self._attrs is None:
            self._attrs = dict(self.store.building_group(self.source, self.building_id).attrs)
        return self._attrs

    @property
    def scan_names(self) -> list[str]:
        return list(self.building_attrs()["scan_names"])

    @property
    def scan_xyz(self) -> np.ndarray:
        return np.asarray(self.building_attrs()["scan_xyz"], dtype=np.float64).reshape(-1, 3)

    @property
    def rig(self) -> np.ndarray:
        return np.asarray(self.building_attrs()["rig_offsets"], dtype=np.float64)

    @property
    def input_fingerprint(self) -> dict | None:
        return (self.spec.identity or {}).get("input")

    def read(self, name: str) -> np.ndarray:
        stage = _registry(self.spec.registry).get(self.spec.stage)
        if name not in stage.inputs:
            raise ValueError(f"stage {stage.name!r} read {name!r}, which is not one of its declared inputs "
                             f"({', '.join(stage.inputs) or 'none'}); declare it in Stage(inputs=...)")
        # the shards were written by an upstream task: each is checked against that task's marker
        owner = _registry(self.spec.registry).array_owner.get(name)
        vouched = self.upstream_markers.get(task_id(owner, self.source, self.building_id, self.shard))
        return self.store.read_region(self.source, self.building_id, name, self.views, vouched=vouched)

    def write(self, name: str, data: np.ndarray) -> None:
        stage = _registry(self.spec.registry).get(self.spec.stage)
        if name not in {a.name for a in stage.outputs}:
            raise ValueError(f"stage {stage.name!r} wrote {name!r}, which is not one of its declared outputs")
        self.store.write_region(self.source, self.building_id, name, self.views, data)

    def warn(self, message: str, view: int | None = None, camera: int | None = None) -> None:
        self.warnings.append({"message": str(message), "view": view, "camera": camera})

    def record(self, key: str, value: Any) -> None:
        """Keep a JSON-able fact in the completion marker (e.g. the Blender version used)."""
        self.facts[key] = value

    def load_building(self):
        from v360.sources import load_building

        return load_building(self.source, self.building_id, self.data_root)


class DatasetContext:
    """Context of a dataset-scope task (the report): the whole store, read-only for arrays."""

    def __init__(self, spec: TaskSpec, store: Store, params: Params, all_params: dict, registry):
        self.spec = spec
        self.store = store
        self.params = params
        self.all_params = all_params
        self.registry = registry
        self.buildings = [tuple(b) for b in spec.buildings]
        self.unreadable = [tuple(u) for u in spec.unreadable]
        self.report_dir = spec.report_dir
        self.dims = dict(spec.dims)
        self.warnings: list[dict] = []
        self.facts: dict = {}

    def warn(self, message: str, view: int | None = None, camera: int | None = None) -> None:
        self.warnings.append({"message": str(message), "view": view, "camera": camera})

    def record(self, key: str, value: Any) -> None:
        self.facts[key] = value

    def task_states(self) -> dict:
        """{task id: state.TaskState} of every shard task of this build, judged now (after the tasks
        of this run finished) exactly as the plan and --status judge them."""
        from v360.pipeline.plan.buildings import BuildingEntry, inspect_buildings

        entries = [BuildingEntry(s, b, 0) for s, b in self.buildings]
        infos = inspect_buildings(entries, dict(self.spec.data_roots), self.spec.views_per_shard or 1,
                                  sources=self.registry.sources, hashes=InputHashes(self.store.files))
        return state.evaluate(self.registry, self.all_params, infos, self.store)[1]


_PARAMS: dict = {}  # (registry ref, a task's params as JSON) -> {stage name: Params}, per worker process


def _all_params(registry, registry_ref: str, params: dict) -> dict:
    """{stage name: Params} of a task's resolved params: the same for every task of a build, so made
    once per worker process (Params are frozen; validating them costs more than a no-op task)."""
    key = (registry_ref, json.dumps(params, sort_keys=True, default=repr))
    if key not in _PARAMS:
        if len(_PARAMS) >= 16:
            _PARAMS.clear()
        _PARAMS[key] = {name: registry.get(name).params(**vals) for name, vals in params.items()
                        if name in registry.by_name}
    return dict(_PARAMS[key])


def execute_task(spec: TaskSpec) -> dict:
    """Run one task on this process. Returns a small summary; raises on failure (after recording it)."""
    with _store(spec.store).one_task():
        return _execute_task(spec)


def _execute_task(spec: TaskSpec) -> dict:
    registry = _registry(spec.registry)
    stage = registry.get(spec.stage)
    all_params = _all_params(registry, spec.registry, spec.params)
    params = all_params[spec.stage]
    store = _store(spec.store)
    loc = (spec.stage, spec.source, spec.building_id, spec.shard)
    inputs, upstream_markers = _upstream(spec, store)

    # A marker must never vouch for a region this task is about to overwrite.
    store.delete_marker(*loc)
    started = time.time()
    if spec.per_dataset:
        ctx: Any = DatasetContext(spec, store, params, all_params, registry)
    else:
        ctx = ShardContext(spec, store, params, all_params, upstream_markers)
    _run_recording_failure(stage, ctx, spec, store, loc)
    finished = time.time()
    marker = state.Marker(
        key=spec.key, task=spec.task_id, stage=stage.name, version=stage.version,
        params=params.resolved(), significant=params.significant(),
        identity={**(spec.identity or {}), "source": spec.source, "building_id": spec.building_id,
                  "shard": spec.shard, "views": [spec.view_start, spec.view_stop]},
        inputs=inputs, outputs=_output_records(spec, stage, store), output_id=uuid.uuid4().hex,
        warnings=tuple(ctx.warnings), facts=ctx.facts, started=started, finished=finished,
        seconds=finished - started, host=socket.gethostname(), pid=os.getpid(), versions=dict(software_versions()))
    written = store.write_marker(*loc, marker)  # last, atomically: from here the task counts as done
    store.clear_failure(*loc)
    # On an object store the driver keeps the marker's text for the building's marker cache
    # (marker_cache.remember_markers): the first plan or --status after a build reads no marker again.
    return {"task": spec.task_id, "seconds": finished - started, "warnings": len(ctx.warnings),
            "marker": None if store.files.local else written.decode("utf-8")}


def _upstream(spec: TaskSpec, store: Store) -> tuple[dict, dict]:
    """({upstream task id: InputRecord}, {upstream task id: its Marker}) of a task about to run: a
    shard task's upstream tasks must be done with the keys its plan expects (TaskError otherwise)."""
    inputs, upstream_markers = {}, {}
    for up_id, up_key in spec.upstream:
        up = store.read_marker(*parse_task_id(up_id))
        record = state.upstream_record(up, up_key)
        if record is None and not spec.per_dataset:
            why = f" ({up.why})" if isinstance(up, state.BadMarker) else ""
            raise TaskError(f"{spec.task_id}: upstream task {up_id} is not done with the expected key{why}")
        # Dataset-scope tasks (the report) also run over partial results and say what is missing.
        inputs[up_id] = state.InputRecord(**(record or {"key": None, "output_id": None}))
        if record is not None:
            upstream_markers[up_id] = up
    return inputs, upstream_markers


def _run_recording_failure(stage, ctx, spec: TaskSpec, store: Store, loc: tuple) -> None:
    """Run the stage's wrapper; an error is kept as the task's failure record, then raised (with
    the task's place in its message where it is an OSError)."""
    try:
        if spec.per_dataset and spec.report_dir:
            ReportFolder(spec.report_dir, spec.store).claim()  # dataset stages write there: it must be ours
        stage.run(ctx)
    except BaseException as exc:
        e = _with_place(exc, spec)
        record = {"key": spec.key, "task": spec.task_id, "error": f"{type(e).__name__}: {e}",
                  "traceback": traceback.format_exc()[-4000:], "time": time.time(), "host": socket.gethostname()}
        try:
            store.write_failure(*loc, record)
        except Exception:  # noqa: BLE001 - never mask the task's own error
            pass
        if e is exc:
            raise
        raise e from None


def _output_records(spec: TaskSpec, stage, store: Store) -> dict:
    """{array: OutputRecord} of a shard task's outputs: what the marker vouches for, read back after
    the write; {} for a dataset task (it writes no arrays)."""
    if spec.per_dataset:
        return {}
    views = range(spec.view_start, spec.view_stop)
    return {a.name: state.OutputRecord(tuple(store.shard_records(spec.source, spec.building_id, a.name, views)),
                                       is_checksummed(store.array(spec.source, spec.building_id, a.name)))
            for a in stage.outputs}


def _with_place(e: BaseException, spec: TaskSpec) -> BaseException:
    """An OSError that names no file (e.g. a full disk hit by a plain write) gets the place the task
    was writing to, so the error always says where; other errors pass unchanged."""
    if not isinstance(e, OSError) or e.filename is not None or e.errno is None or "(writing " in str(e):
        return e
    where = spec.report_dir if spec.per_dataset else f"{spec.store}/{spec.source}/{spec.building_id}"
    return OSError(e.errno, f"{e.strerror or e} (task {spec.task_id}, writing under {where})")


def execute_chain(specs: list, keep_going: bool = True) -> list[tuple]:
    """Run several tasks of one shard one after another in this process (the driver fuses a shard's
    post-render tasks into one dask task: dask's cost is per dask task). Each is still a task of its
    own: execute_task, with its own marker and failure record. A task whose upstream task in the chain
    did not succeed is not run (the driver skips it), nor is anything after a failure unless keep_going.

    Returns one (task id, seconds or None, error or None, marker text or None) per task that ran, in
    order (the marker text: execute_task's, object stores only)."""
    ids = {s.task_id for s in specs}
    ok: set[str] = set()
    out = []
    for spec in specs:
        if any(u in ids and u not in ok for u, _ in spec.upstream):
            continue
        t0 = time.time()
        try:
            summary = execute_task(spec)
        except Exception as e:  # noqa: BLE001 - the driver records it as this task's failure
            out.append((spec.task_id, None, f"{type(e).__name__}: {e}", None))
            if not keep_going:
                break
            continue
        ok.add(spec.task_id)
        out.append((spec.task_id, time.time() - t0, None, summary.get("marker")))
    return out
