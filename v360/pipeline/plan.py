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
from .keys import task_key
from .registry import Registry
from .stage import ConfigError
from .store import Store
from .tasks import TaskSpec, task_id

KNOWN_SOURCES = ("matterport3d", "stanford2d3d", "synthetic")


class BuildingListError(ValueError):
    """The building list is unreadable or malformed; the message names the file and line."""


@dataclass(frozen=True)
class BuildingEntry:
    source: str
    building_id: str
    line: int
    error: str | None = None  # a bad list line kept (--keep-going) to be reported as a failed building

    @property
    def name(self) -> str:
        if self.error is not None:
            return f"{self.source}{'/' if self.building_id else ''}{self.building_id} (line {self.line})"
        return f"{self.source}/{self.building_id}"


def read_building_list(path: str | Path, keep_going: bool = False) -> list[BuildingEntry]:
    """Parse a building list: one `<source>/<building_id>` per line; blank lines and # comments ignored.

    Every building id is checked here (see building_id_problem). A bad line raises BuildingListError
    naming the file and line; with keep_going it becomes an entry whose `error` says so instead, and
    the run reports it as a failed building while the good ones build.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise BuildingListError(f"building list {p}: not found") from None
    except OSError as e:
        raise BuildingListError(f"building list {p}: cannot be read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise BuildingListError(f"building list {p}, line {line}: not UTF-8 text (byte 0x{data[e.start]:02x} "
                                f"at offset {e.start}); save the list as UTF-8") from None
    entries: list[BuildingEntry] = []
    seen: dict[str, int] = {}
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        source, slash, bid = line.partition("/")
        problem = None
        if not slash or not bid or any(c.isspace() for c in line):
            problem = f"{line!r} is not <source>/<building_id>"
        elif source not in KNOWN_SOURCES:
            problem = f"unknown source {source!r} (known: {', '.join(KNOWN_SOURCES)})"
        elif (why := building_id_problem(bid)) is not None:
            problem = f"building id {bid!r} {why}"
        elif line in seen:
            problem = f"{line} is a duplicate of line {seen[line]}"
        if problem is not None:
            msg = f"building list {p}, line {no}: {problem}"
            if not keep_going:
                raise BuildingListError(msg)
            entries.append(BuildingEntry(source, bid, no, error=msg))
            continue
        seen[line] = no
        entries.append(BuildingEntry(source, bid, no))
    if not any(e.error is None for e in entries):
        if entries:  # every line is bad: nothing to build
            raise BuildingListError("; ".join(e.error for e in entries[:5]) +
                                    (f" (+{len(entries) - 5} more)" if len(entries) > 5 else ""))
        raise BuildingListError(f"building list {p}: lists no buildings")
    return entries


# Names a building id segment may not take: zarr's own metadata files and v360's state folder.
RESERVED_NAMES = frozenset({"zarr.json", ".zgroup", ".zarray", ".zattrs", ".zmetadata", "_v360"})
_SAFE_FIRST = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")
_SAFE = _SAFE_FIRST | {"."}


def building_id_problem(building_id: str) -> str | None:
    """Why `building_id` cannot name a zarr group path, or None. Segments (split at "/") must be
    non-empty, not `.`/`..`, not reserved (RESERVED_NAMES, or starting with `__`, which zarr reserves),
    and use only ASCII letters, digits, `_`, `-` and `.` (not first)."""
    if building_id.endswith("/"):
        return "ends with '/'"
    for seg in building_id.split("/"):
        if seg in (".", ".."):
            return f"has a {seg!r} path segment"
        if seg == "":
            return "has an empty path segment ('//' or a leading '/')"
        if seg in RESERVED_NAMES or seg.startswith("__"):
            return f"uses the reserved name {seg!r}"
        if seg[0] == ".":
            return f"has a segment {seg!r} that starts with '.'"
        bad = sorted({c for c in seg if c not in _SAFE})
        if bad:
            return (f"has characters that are not safe in zarr paths ({' '.join(repr(c) for c in bad)}); "
                    "use ASCII letters, digits, '_', '-' and '.' (not first)")
    return None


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
    fingerprint = getattr(sources, "input_fingerprint", None)
    colour = getattr(sources, "color_source", None)
    out = []
    for e in entries:
        info = BuildingInfo(entry=e, data_root=data_roots.get(e.source))
        if e.error is not None:  # a bad list line (kept by --keep-going): fails as a building
            info.error = e.error
            out.append(info)
            continue
        try:
            scans = scan_positions(e.source, e.building_id, info.data_root)
            info.scan_names = list(scans.names)
            info.scan_xyz = np.asarray(scans.xyz, dtype=np.float64).reshape(-1, 3)
            if len(info.scan_names) == 0:
                raise ValueError("has no scan positions")
            info.label_space = label_space(e.source, e.building_id)
            info.fingerprint = fingerprint(e.source, e.building_id, info.data_root) if fingerprint else None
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


def _stale_reason(marker: dict, stage, params_sig: dict) -> str:
    if marker.get("version") != stage.version:
        return f"stale: code version of {stage.name} changed ({marker.get('version')} -> {stage.version})"
    old = marker.get("significant") or {}
    changed = [k for k in sorted(set(old) | set(params_sig)) if old.get(k) != params_sig.get(k)]
    if changed:
        k = changed[0]
        more = f" (+{len(changed) - 1} more)" if len(changed) > 1 else ""
        return f"stale: param {stage.name}.{k} changed ({old.get(k)!r} -> {params_sig.get(k)!r}){more}"
    return "stale: upstream changed"


def build_plan(registry: Registry, config: ResolvedConfig, buildings: list[BuildingInfo], store: Store,
               store_location: str, registry_ref: str, *, stages: list[str] | None = None,
               force: set[str] = frozenset(), report_dir: str | None = None) -> Plan:
    """Every task of `stages` (default: all) for every building, with what to do and why.

    force: stage names to recompute even where done (--rerun). Tasks of stages outside `stages`
    are still planned (so their status is known) but never run: if one is not done, tasks that
    need it are "blocked".
    """
    selected = set(stages) if stages is not None else set(registry.names)
    all_params = config.params
    dims = registry.dims(all_params)
    resolved = {name: p.resolved() for name, p in all_params.items()}
    tasks: dict[str, PlannedTask] = {}
    for stage in registry.stages:
        params_sig = all_params[stage.name].significant()
        if stage.scope == "shard":
            units = [(b, k, r) for b in buildings if not b.error for k, r in enumerate(b.shards)]
        else:
            units = [(None, None, None)]
        for b, k, views in units:
            if b is None:
                up_ids = [t.id for t in tasks.values() if t.spec.stage in stage.upstream]
                identity = {"buildings": [x.name for x in buildings if not x.error]}
                source = bid = None
            else:
                up_ids = [task_id(u, b.source, b.building_id, k) for u in stage.upstream]
                identity = {"source": b.source, "building_id": b.building_id, "shard": k,
                            "views": [views.start, views.stop],
                            "scan_names": b.scan_names[views.start:views.stop],
                            "scan_xyz": np.round(b.scan_xyz[views.start:views.stop], 6).tolist(),
                            "dims": {d: dims[d] for d in ("H", "W", "K") if d in dims}}
                if not stage.upstream:
                    identity["input"] = b.fingerprint
                source, bid = b.source, b.building_id
            ups = [tasks[u] for u in up_ids]
            key = task_key(stage.name, stage.version, params_sig, [u.spec.key for u in ups], identity)
            spec = TaskSpec(stage=stage.name, source=source, building_id=bid, shard=k,
                            view_start=views.start if views else 0, view_stop=views.stop if views else 0,
                            key=key, upstream=tuple((u.id, u.spec.key) for u in ups), store=store_location,
                            registry=registry_ref, params=resolved, dims=dims,
                            data_root=b.data_root if b else None, report_dir=report_dir,
                            buildings=tuple((x.source, x.building_id) for x in buildings if not x.error)
                            if b is None else (),
                            unreadable=tuple((x.name, x.error) for x in buildings if x.error) if b is None else ())
            marker = store.read_marker(stage.name, source, bid, k)
            upstream_running = [u for u in ups if u.action in ("run", "blocked")]
            action, reason = "done", "done"
            if marker is None:
                failure = store.read_failure(stage.name, source, bid, k)
                action = "run"
                reason = "missing"
                if failure is not None and failure.get("key") == key:
                    reason = f"failed before: {failure.get('error', '?')}"
            elif marker.get("key") != key:
                action, reason = "run", _stale_reason(marker, stage, params_sig)
                if reason == "stale: upstream changed" and upstream_running:
                    reason = f"stale: upstream {upstream_running[0].spec.stage} will be recomputed"
            elif stage.name in force:
                action, reason = "run", "rerun requested"
            else:
                recorded = marker.get("inputs") or {}
                for u in ups:
                    um = store.read_marker(*_loc(u.spec))
                    if recorded.get(u.id, {}).get("output_id") != (um or {}).get("output_id"):
                        action, reason = "run", f"stale: upstream {u.spec.stage} was recomputed"
                        break
            if action == "done" and upstream_running:
                action, reason = "run", f"stale: upstream {upstream_running[0].spec.stage} will be recomputed"
            if action == "run" and stage.name not in selected:
                action = "blocked"
            elif action == "run" and stage.scope == "shard":
                blockers = [u for u in ups if u.action == "blocked"]
                if blockers:
                    action, reason = "blocked", f"upstream {blockers[0].id} is not done ({blockers[0].reason})"
            tasks[spec.task_id] = PlannedTask(spec=spec, upstream_ids=up_ids, action=action, reason=reason,
                                              building=b.name if b else None)
    return Plan(tasks=tasks, buildings=buildings, config=config)


def _loc(spec: TaskSpec):
    return spec.stage, spec.source, spec.building_id, spec.shard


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
