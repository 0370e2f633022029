"""Planning: building preparation and the task graph, with what to do about each task and why.

The plan is computed from the store alone (markers) plus the resolved config, so any machine can
decide what is done; the state of each task and its reason are `state.evaluate`'s.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from v360 import conventions
from v360.framework.registry import Registry
from v360.framework.stage import Scope
from v360.pipeline.plan.buildings import BuildingInfo
from v360.pipeline.plan.config import ResolvedConfig
from v360.pipeline.state import state
from v360.pipeline.store.store import Store


def building_attrs(info: BuildingInfo, dims: dict, views_per_shard: int) -> dict:
    baseline = float(dims.get("baseline", conventions.DEFAULT_BASELINE_M))
    return {
        "source": info.source, "building_id": info.building_id,
        "scan_names": info.scan_names, "scan_xyz": np.round(info.scan_xyz, 9).tolist(),
        "n_views": len(info.scan_names), "cameras": list(conventions.CAMERAS),
        "baseline_m": baseline, "rig_offsets": conventions.rig_offsets(baseline).tolist(),
        "height": dims["H"], "width": dims["W"], "views_per_shard": views_per_shard,
        "label_space": info.label_space, "color_source": info.color_source,
    }


def prepare_store(store: Store, registry: Registry, buildings: list[BuildingInfo], dims: dict,
                  views_per_shard: int) -> None:
    """Create every building group and every shard-scope array before any task fills a region.

    An array re-created with another shape invalidates its stage's markers for that building.
    """
    array_dims = {k: v for k, v in dims.items() if k in ("H", "W", "K")}
    for info in buildings:
        if info.error:
            continue
        store.ensure_building(info.source, info.building_id, building_attrs(info, dims, views_per_shard))
        for stage in registry.stages:
            if stage.per_dataset:
                continue
            recreated = [store.ensure_array(info.source, info.building_id, spec, len(info.scan_names),
                                            array_dims, views_per_shard, stage.name, stage.version)
                         for spec in stage.outputs]
            if any(recreated):
                store.delete_stage_markers(stage.name, info.source, info.building_id)


@dataclass(frozen=True)
class TaskSpec:
    """Everything a worker needs to run one task (picklable, small)."""

    stage: str
    source: str | None
    building_id: str | None
    shard: int | None
    view_start: int
    view_stop: int
    key: str
    upstream: tuple  # ((task_id, key), ...)
    store: str
    registry: str
    params: dict  # stage name -> resolved param dict (every stage; wrappers may read others')
    dims: dict
    data_root: str | None = None
    report_dir: str | None = None
    buildings: tuple = ()  # dataset-scope: ((source, building_id), ...)
    unreadable: tuple = ()  # dataset-scope: ((building name, error), ...) of buildings that failed inspection
    identity: dict | None = None  # the slice of data the key covers (state.Expected.identity), kept in the marker
    data_roots: tuple = ()  # dataset-scope: ((source, dir), ...) so the report can judge task state
    views_per_shard: int = 0
    resources: tuple = ()  # ((dask worker resource, amount), ...) the task needs (Stage.resources)
    scope: Scope = "shard"  # its stage's (Stage.scope): "dataset" = one task for the whole store, no building

    @property
    def per_dataset(self) -> bool:
        return self.scope == "dataset"

    @property
    def task_id(self) -> str:
        return state.task_id(self.stage, self.source, self.building_id, self.shard)


class Action(StrEnum):
    """What the plan does with a task; a str, so it prints and compares as its word."""

    DONE = "done"  # nothing: its outputs are current
    RUN = "run"
    BLOCKED = "blocked"  # not run: its stage is not selected, or an upstream task is blocked


@dataclass
class PlannedTask:
    spec: TaskSpec
    upstream_ids: list[str]
    action: Action
    reason: str
    building: str | None
    state: "state.TaskState | None" = None  # the task's state in the store (state.evaluate)

    @property
    def id(self) -> str:
        return self.spec.task_id


@dataclass
class Plan:
    tasks: dict[str, PlannedTask]  # in topological order
    buildings: list[BuildingInfo]
    config: ResolvedConfig

    def to_run(self) -> list[PlannedTask]:
        return [t for t in self.tasks.values() if t.action == Action.RUN]

    def blocked(self) -> list[PlannedTask]:
        return [t for t in self.tasks.values() if t.action == Action.BLOCKED]


def build_plan(registry: Registry, config: ResolvedConfig, buildings: list[BuildingInfo], store: Store,
               store_location: str, registry_ref: str, *, stages: list[str] | None = None,
               force: set[str] = frozenset(), report_dir: str | None = None,
               data_roots: dict | None = None) -> Plan:
    """Every task of `stages` (default: all) for every building, with what to do and why.

    The state of each task and its reason come from `state.evaluate`; the plan only adds what to do
    about it. force: stage names to recompute even where done (--rerun). Tasks of stages outside
    `stages` are still planned (so their status is known) but never run: if one is not done, tasks
    that need it are "blocked".
    """
    selected = set(stages) if stages is not None else set(registry.names)
    all_params = config.params
    dims = registry.dims(all_params)
    resolved = {name: p.resolved() for name, p in all_params.items()}
    expected, states = state.evaluate(registry, all_params, buildings, store)
    by_name = {b.name: b for b in buildings}
    readable = tuple((x.source, x.building_id) for x in buildings if not x.error)
    unreadable = tuple((x.name, x.error) for x in buildings if x.error)
    tasks: dict[str, PlannedTask] = {}
    for tid, e in expected.items():
        stage = registry.get(e.stage)
        b = None if stage.per_dataset else by_name[f"{e.source}/{e.building_id}"]
        views = e.views
        up_ids = [u for u, _ in e.upstream]
        ups = [tasks[u] for u in up_ids]
        spec = TaskSpec(stage=e.stage, source=e.source, building_id=e.building_id, shard=e.shard,
                        view_start=views.start if views else 0, view_stop=views.stop if views else 0,
                        key=e.key, upstream=e.upstream, store=store_location,
                        registry=registry_ref, params=resolved, dims=dims,
                        data_root=b.data_root if b else None, report_dir=report_dir,
                        buildings=readable if b is None else (), unreadable=unreadable if b is None else (),
                        identity=e.identity, data_roots=tuple(sorted((data_roots or {}).items())) if b is None else (),
                        views_per_shard=config.pipeline.views_per_shard,
                        resources=tuple(sorted((stage.resources(all_params[e.stage]) or {}).items()))
                        if stage.resources else (), scope=stage.scope)
        st = states[tid]
        upstream_running = [u for u in ups if u.action in (Action.RUN, Action.BLOCKED)]
        if st.state == state.DONE:
            action, reason = Action.DONE, "done"
            if stage.name in force:
                action, reason = Action.RUN, "rerun requested"
            elif upstream_running:
                action, reason = Action.RUN, f"stale: upstream {upstream_running[0].spec.stage} will be recomputed"
        elif st.state == state.STALE:
            action, reason = Action.RUN, f"stale: {st.reason}"
        else:
            action, reason = Action.RUN, st.reason
        if action == Action.RUN and stage.name not in selected:
            action = Action.BLOCKED
        elif action == Action.RUN and not stage.per_dataset:
            blockers = [u for u in ups if u.action == Action.BLOCKED]
            if blockers:
                action, reason = Action.BLOCKED, f"upstream {blockers[0].id} is not done ({blockers[0].reason})"
        tasks[tid] = PlannedTask(spec=spec, upstream_ids=up_ids, action=action, reason=reason,
                                 building=b.name if b else None, state=st)
    return Plan(tasks=tasks, buildings=buildings, config=config)
