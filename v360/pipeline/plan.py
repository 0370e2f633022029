"""Planning: building lists, building preparation, the task graph and why each task must run.

The plan is computed from the store alone (markers) plus the resolved config, so any machine can
decide what is done. A task is done only if its marker exists, holds the task's key, and the
upstream outputs it consumed are still the current ones.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from v360 import conventions
from v360.sources.building import SourceError

from .config import ResolvedConfig
from . import state
from .registry import Registry
from .stage import ConfigError
from .store import Store
from .tasks import TaskSpec

KNOWN_SOURCES = ("matterport3d", "stanford2d3d", "synthetic")


class BuildingListError(ValueError):
    """The building list is unreadable or malformed; the message names the file and line."""


@dataclass(frozen=True)
class BuildingEntry:
    source: str
    building_id: str
    line: int

    @property
    def name(self) -> str:
        return f"{self.source}/{self.building_id}"


def read_building_list(path: str | Path) -> list[BuildingEntry]:
    """Parse a building list: one `<source>/<building_id>` per line; blank lines and # comments ignored."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BuildingListError(f"building list {p}: not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BuildingListError(f"building list {p}: cannot be read ({e})") from None
    entries: list[BuildingEntry] = []
    seen: dict[str, int] = {}
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        source, slash, bid = line.partition("/")
        if not slash or not bid or any(c.isspace() for c in line) or bid.startswith("/") or ".." in bid.split("/"):
            raise BuildingListError(f"building list {p}, line {no}: {line!r} is not <source>/<building_id>")
        if source not in KNOWN_SOURCES:
            raise BuildingListError(f"building list {p}, line {no}: unknown source {source!r} "
                                    f"(known: {', '.join(KNOWN_SOURCES)})")
        if line in seen:
            raise BuildingListError(f"building list {p}, line {no}: {line} is a duplicate of line {seen[line]}")
        seen[line] = no
        entries.append(BuildingEntry(source, bid, no))
    if not entries:
        raise BuildingListError(f"building list {p}: lists no buildings")
    return entries


@dataclass
class BuildingInfo:
    """A building as planned: its scan positions and shards, or the error that stops it."""

    entry: BuildingEntry
    data_root: str | None
    scan_names: list[str] = field(default_factory=list)
    scan_xyz: np.ndarray | None = None
    label_space: str | None = None
    error: str | None = None
    shards: list[range] = field(default_factory=list)
    fingerprint: dict | None = None  # input files' names and sizes (enters the keys of source stages)
    color_source: str | None = None  # "texture" or "vertex_color" (Matterport3D without textured mesh)

    @property
    def source(self) -> str:
        return self.entry.source

    @property
    def building_id(self) -> str:
        return self.entry.building_id

    @property
    def name(self) -> str:
        return self.entry.name


def inspect_buildings(entries: list[BuildingEntry], data_roots: dict[str, str], views_per_shard: int,
                      sources=None) -> list[BuildingInfo]:
    """Read each building's scan positions (cheap; no mesh) and cut its views into shards.

    sources: object with scan_positions, label_space and (optional) input_fingerprint; default v360.sources.
    """
    if sources is None:
        from v360 import sources
    scan_positions, label_space = sources.scan_positions, sources.label_space
    colour = getattr(sources, "color_source", None)
    out = []
    for e in entries:
        info = BuildingInfo(entry=e, data_root=data_roots.get(e.source))
        try:
            scans = scan_positions(e.source, e.building_id, info.data_root)
            info.scan_names = list(scans.names)
            info.scan_xyz = np.asarray(scans.xyz, dtype=np.float64).reshape(-1, 3)
            if len(info.scan_names) == 0:
                raise ValueError("has no scan positions")
            info.label_space = label_space(e.source, e.building_id)
            info.fingerprint = state.input_identity(sources, e.source, e.building_id, info.data_root)
            info.color_source = colour(e.source, e.building_id, info.data_root) if colour else None
        except Exception as ex:  # noqa: BLE001 - reported per building, the run decides what to do
            msg = str(ex).removeprefix(f"{e.name}: ")
            info.error = msg if isinstance(ex, (OSError, ValueError, SourceError)) else f"{type(ex).__name__}: {msg}"
            out.append(info)
            continue
        n = len(info.scan_names)
        info.shards = [range(a, min(a + views_per_shard, n)) for a in range(0, n, views_per_shard)]
        out.append(info)
    return out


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
                                            array_dims, views_per_shard) for spec in stage.outputs]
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
                        views_per_shard=config.pipeline.views_per_shard)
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


def parse_data_roots(items: list[str]) -> dict[str, str]:
    """['matterport3d=/data/mp3d', ...] -> {source: dir}; errors name the offending item."""
    roots: dict[str, str] = {}
    for item in items:
        source, eq, path = item.partition("=")
        if not eq or not path:
            raise ConfigError(f"--data-root {item!r}: expected SOURCE=DIR")
        if source not in KNOWN_SOURCES:
            raise ConfigError(f"--data-root {item!r}: unknown source {source!r} (known: {', '.join(KNOWN_SOURCES)})")
        roots[source] = path
    return roots
