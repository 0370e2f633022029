"""Planning: building preparation and the task graph, with what to do about each task and why.

The plan is computed from the store alone (markers) plus the resolved config, so any machine can
decide what is done; the state of each task and its reason are `state.evaluate`'s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v360 import conventions

from . import state
from .buildings import (BuildingEntry, BuildingInfo, BuildingListError, inspect_buildings,  # noqa: F401
                        parse_data_roots, read_building_list)
from .config import ResolvedConfig
from .registry import Registry
from .store import Store
from .tasks import TaskSpec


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
            if stage.scope != "shard":
                continue
            recreated = [store.ensure_array(info.source, info.building_id, spec, len(info.scan_names),
                                            array_dims, views_per_shard, stage.name, stage.version)
                         for spec in stage.outputs]
            if any(recreated):
                store.delete_stage_markers(stage.name, info.source, info.building_id)


@dataclass
class PlannedTask:
    spec: TaskSpec
    upstream_ids: list[str]
    action: str  # "done" | "run" | "blocked"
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
        return [t for t in self.tasks.values() if t.action == "run"]

    def blocked(self) -> list[PlannedTask]:
        return [t for t in self.tasks.values() if t.action == "blocked"]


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
        b = by_name[f"{e.source}/{e.building_id}"] if e.source is not None else None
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
                        if stage.resources else ())
        st = states[tid]
        upstream_running = [u for u in ups if u.action in ("run", "blocked")]
        if st.state == state.DONE:
            action, reason = "done", "done"
            if stage.name in force:
                action, reason = "run", "rerun requested"
            elif upstream_running:
                action, reason = "run", f"stale: upstream {upstream_running[0].spec.stage} will be recomputed"
        elif st.state == state.STALE:
            action, reason = "run", f"stale: {st.reason}"
        else:
            action, reason = "run", st.reason
        if action == "run" and stage.name not in selected:
            action = "blocked"
        elif action == "run" and stage.scope == "shard":
            blockers = [u for u in ups if u.action == "blocked"]
            if blockers:
                action, reason = "blocked", f"upstream {blockers[0].id} is not done ({blockers[0].reason})"
        tasks[tid] = PlannedTask(spec=spec, upstream_ids=up_ids, action=action, reason=reason,
                                 building=b.name if b else None, state=st)
    return Plan(tasks=tasks, buildings=buildings, config=config)
