"""Task state, in one place: the marker layout, task ids, task keys and "done / stale / missing / failed, and why".

Every view of run state asks this module and none re-derives it: the plan (what to run), `--status`,
`--dry-run`, the QA report and the reader's completeness check.

A task is one stage applied to one shard of one building (or, for dataset-scope stages, to the whole
store). What a task *should* be is an `Expected` (stage, code version, significant params, identity,
upstream task keys -> the task key). What it *is* comes from its completion marker and its failure
record. `judge` compares the two and names the first thing that differs, in this order:
code version; parameter X (old -> new); input file F; identity (views, scan names, dims); upstream S
(its key changed, it is not done, or it was recomputed after this task consumed it).

A completion marker is a `Marker` (typed, validated by `Marker.from_json`); a marker file that does
not parse or validate is a `BadMarker`, and one whose identity is not its task's (`not_its_task`) is
another task's: both are damage. A done task whose outputs are not what its marker recorded (a shard
object or zarr.json missing, or of another size: `output_problems`) is stale, "damaged: ...". Every
shard read is checked against its marker's record of it (`shard_mismatch`) before it is decoded. The reader judges a view from the
markers alone (`chain_state`: no config): current when every marker it depends on exists and
its recorded upstream keys and output ids equal those of the upstream markers there now.

The input fingerprint of a source task (the sha256 of every file a building is made from) is one
replaceable piece, in pipeline/state/inputs.py: `input_identity`, with its per-file hash cache `InputHashes`.

Marker layout (relative to the store root):
    _v360/markers/<source>/<building_id>/<stage>/shard-<k>.json         completion marker
    _v360/markers/<source>/<building_id>/<stage>/shard-<k>.failed.json  last failure record
    _v360/markers/_dataset/<stage>.json                                 dataset-scope tasks
    _v360/input-hashes.json                                             input file hash cache
    _v360/marker-cache/<source>/<building_id>.json    object stores: markers as last read (marker_cache.py)
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from v360.pipeline.io.files import STATE_DIR, link_problems
from v360.pipeline.state.keys import task_id, task_key
from v360.pipeline.state.marker import (MARKER_SCHEMA, BadMarker, InputRecord, Marker, MarkerError,  # noqa: F401
                                        OutputRecord, ShardRecord, load_failure, load_marker, not_its_task,
                                        shard_mismatch)

MARKERS = f"{STATE_DIR}/markers"
OWNER_FILE = f"{STATE_DIR}/owner.json"  # written when v360 creates a store: the location is v360's own
LOCK_FILE = f"{STATE_DIR}/build.lock"  # flock'ed by the one run writing the store (pipeline/store/lock.py)
INPUT_HASHES = f"{STATE_DIR}/input-hashes.json"  # InputHashes' cache
_SHARD_FILE = re.compile(r"shard-(\d+)\.json")
_FAILURE_FILE = re.compile(r"shard-(\d+)\.failed\.json")
FAILURE_SUFFIX = ".failed.json"  # a task's failure record: its marker's name with this suffix



class TaskStatus(StrEnum):
    """What a task is in the store (TaskState.state); a str, so it prints and compares as its word."""
    DONE, STALE, MISSING, FAILED = "done", "stale", "missing", "failed"


DONE, STALE, MISSING, FAILED = TaskStatus.DONE, TaskStatus.STALE, TaskStatus.MISSING, TaskStatus.FAILED


# ============================================================================ layout and ids


def marker_rel(stage: str, source: str | None, building_id: str | None, shard: int | None) -> str:
    """Path of a completion marker relative to the store root."""
    if source is None:
        return f"{MARKERS}/_dataset/{stage}.json"
    return f"{stage_marker_dir(stage, source, building_id)}/shard-{shard:05d}.json"


def failure_rel(stage: str, source: str | None, building_id: str | None, shard: int | None) -> str:
    """Path of a task's last failure record relative to the store root."""
    return marker_rel(stage, source, building_id, shard)[: -len(".json")] + FAILURE_SUFFIX


def is_failure_record(name: str) -> bool:
    """Whether a file name in a marker folder is a failure record (else a completion marker)."""
    return name.endswith(FAILURE_SUFFIX)


def stage_marker_dir(stage: str, source: str, building_id: str) -> str:
    return f"{MARKERS}/{source}/{building_id}/{stage}"


def shard_of_marker_file(name: str) -> int | None:
    """The shard number of a completion-marker file name ("shard-00003.json" -> 3); None for others."""
    m = _SHARD_FILE.fullmatch(name)
    return int(m.group(1)) if m else None


def shards_with_marker(files, stage: str, source: str, building_id: str, *, failures: bool = False) -> set[int]:
    """Shards of one stage of one building that have a completion marker (files: store.Files-like);
    failures: or a failure record."""
    out = set()
    for name in files.list_json(stage_marker_dir(stage, source, building_id)):
        m = _SHARD_FILE.fullmatch(name) or (_FAILURE_FILE.fullmatch(name) if failures else None)
        if m is not None:
            out.add(int(m.group(1)))
    return out


def shard_of_view(view: int, views_per_shard: int) -> int:
    """The shard holding `view` (a building's views are cut into shards of views_per_shard, in order)."""
    return view // views_per_shard


def shard_views(n_views: int, views_per_shard: int) -> list[range]:
    """The views of each shard of a building of n_views views, shard k at index k."""
    return [range(a, min(a + views_per_shard, n_views)) for a in range(0, n_views, views_per_shard)]


def parse_task_id(tid: str) -> tuple[str, str | None, str | None, int | None]:
    parts = tid.split("/")
    if len(parts) == 1:
        return parts[0], None, None, None
    stage, source = parts[0], parts[1]
    shard = int(parts[-1].removeprefix("shard-"))
    return stage, source, "/".join(parts[2:-1]), shard


# ============================================================================ what a task should be


@dataclass(frozen=True)
class Expected:
    """What the current code and config say one task is. identity: the slice of data it covers."""

    stage: str
    version: str
    source: str | None
    building_id: str | None
    shard: int | None
    views: range | None
    significant: dict
    identity: dict
    upstream: tuple  # ((task_id, key), ...)
    key: str

    @property
    def task_id(self) -> str:
        return task_id(self.stage, self.source, self.building_id, self.shard)


def expected_tasks(registry, all_params: dict, buildings: list) -> dict[str, Expected]:
    """Every task of the registry for `buildings` (plan.BuildingInfo-like: source, building_id, name,
    error, shards, scan_names, scan_xyz, fingerprint), in topological order. Unreadable buildings
    (error set) have no shard tasks."""
    dims = registry.dims(all_params)
    readable = [b for b in buildings if not b.error]
    out: dict[str, Expected] = {}
    for stage in registry.stages:
        sig = all_params[stage.name].significant()
        if not stage.per_dataset:
            units = [(b, k, r) for b in readable for k, r in enumerate(b.shards)]
        else:
            units = [(None, None, None)]
        for b, k, views in units:
            if b is None:
                ups = [e for e in out.values() if e.stage in stage.upstream]
                identity: dict[str, Any] = {"buildings": [x.name for x in readable]}
                source = bid = None
            else:
                ups = [out[task_id(u, b.source, b.building_id, k)] for u in stage.upstream]
                identity = {"source": b.source, "building_id": b.building_id, "shard": k,
                            "views": [views.start, views.stop],
                            "scan_names": b.scan_names[views.start:views.stop],
                            "scan_xyz": np.round(b.scan_xyz[views.start:views.stop], 6).tolist(),
                            "dims": {d: dims[d] for d in ("H", "W", "K") if d in dims}}
                if not stage.upstream:
                    identity["input"] = b.fingerprint
                source, bid = b.source, b.building_id
            key = task_key(stage.name, stage.version, sig, [u.key for u in ups], identity)
            e = Expected(stage.name, stage.version, source, bid, k, views, sig, identity,
                         tuple((u.task_id, u.key) for u in ups), key)
            out[e.task_id] = e
    return out


# ============================================================================ what a task is, and why


@dataclass
class TaskState:
    """state: done | stale | missing | failed; reason: why (names what changed); marker / failure:
    the records read from the store (None if absent, and for a marker that is damage: unparsable,
    invalid or another task's)."""

    state: TaskStatus
    reason: str = ""
    marker: Marker | None = None
    failure: dict | None = None

    @property
    def has_data(self) -> bool:
        """The task's outputs are in the store, vouched for by its marker (maybe from older code,
        params or inputs)."""
        return self.state in (DONE, STALE) and self.marker is not None

    @property
    def damaged(self) -> bool:
        """Its outputs or its marker are not what the task wrote (the reason says what)."""
        return self.state == STALE and self.reason.startswith(DAMAGED)


@dataclass
class _Current:
    """What a marker is judged against; None fields are unknown (judged from the markers alone)."""

    stage: str
    version: str
    significant: dict | None
    identity: dict | None = None
    key: str | None = None
    upstream: list = field(default_factory=list)  # [(stage name, task id, key or None)]


def judge(cur: _Current, marker: Marker | None, failure: dict | None, upstream_states: dict) -> TaskState:
    """The state of one task. upstream_states: {task id: TaskState} of its upstream tasks."""
    if marker is None:
        if failure is not None:
            since = "" if cur.key is None or failure.get("key") == cur.key else " (the task has changed since)"
            return TaskState(FAILED, f"failed before: {failure.get('error', '?')}{since}", None, failure)
        return TaskState(MISSING, "missing")
    reason = _changed(cur, marker, upstream_states)
    return TaskState(STALE if reason else DONE, reason or "done", marker, None)


def _changed(cur: _Current, m: Marker, upstream_states: dict) -> str:
    if m.version != cur.version:
        return f"code version of {cur.stage} changed ({m.version} -> {cur.version})"
    old = m.significant
    if cur.significant is not None:
        changed = [k for k in sorted(set(old) | set(cur.significant)) if old.get(k) != cur.significant.get(k)]
        if changed:
            k = changed[0]
            more = f" (+{len(changed) - 1} more)" if len(changed) > 1 else ""
            return f"param {cur.stage}.{k} changed ({old.get(k)!r} -> {cur.significant.get(k)!r}){more}"
    if cur.identity is not None:
        why = _identity_changed(m.identity, cur.identity)
        if why:
            return why
    for up_stage, up_id, up_key in cur.upstream:
        rec = m.inputs.get(up_id, InputRecord(None, None))
        u = upstream_states.get(up_id)
        if u is not None and u.state != DONE:
            return f"upstream {up_stage} will be recomputed (it is {u.state})"
        if (u is not None and rec.output_id != u.marker.output_id) or (up_key is not None and rec.key != up_key):
            return f"upstream {up_stage} was recomputed"
    if cur.key is not None and m.key != cur.key:
        return "task key changed (marker written by another v360 version)"
    return ""


def _identity_changed(old: dict, new: dict) -> str:
    if "input" in new and old.get("input") != new["input"]:
        a, b = old.get("input") or {}, new["input"] or {}
        if not isinstance(a, dict) or not isinstance(b, dict):
            return "input files changed"
        files = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        f = files[0]
        more = f" (+{len(files) - 1} more)" if len(files) > 1 else ""
        return f"input file {f} changed ({_short(a.get(f))} -> {_short(b.get(f))}){more}"
    for k in ("views", "scan_names", "scan_xyz", "dims", "buildings"):
        if k in old and k in new and old[k] != new[k]:
            return f"identity changed: {k}"
    return ""


def _short(value) -> str:
    """A fingerprint value for a message: a content hash cut to 12 hex digits, others as repr."""
    if isinstance(value, str) and value.startswith("sha256:"):
        return f"sha256 {value[7:19]}"
    return repr(value)


def _loc(e: Expected) -> tuple:
    return e.stage, e.source, e.building_id, e.shard


def _judge_read(cur: _Current, marker, failure, ups: dict, tid: str, views: range | None, files) -> TaskState:
    """judge, after what a marker read from the store may be instead: BadMarker (no JSON, invalid) or
    a marker of another task. Both are damage ("damaged: ..."): stale, vouching for nothing, redone
    by the next build."""
    if isinstance(marker, BadMarker):
        return TaskState(STALE, f"{DAMAGED}{marker.why}")
    if marker is not None:
        why = not_its_task(marker, tid, views)
        if why:
            return TaskState(STALE, f"{DAMAGED}{why}")
    return _damaged(judge(cur, marker, failure, ups), files)


def evaluate(registry, all_params: dict, buildings: list, store) -> tuple[dict[str, Expected], dict[str, TaskState]]:
    """Every task's expected form and its state in `store`, in topological order (see `judge`)."""
    expected = expected_tasks(registry, all_params, buildings)
    files = getattr(store, "files", None)  # the store's own files: the damage check reads them
    snapshot = getattr(store, "marker_snapshot", None)  # every marker read at once (a Store); else one by one
    if snapshot is not None:
        store = snapshot([(b.source, b.building_id) for b in buildings if not b.error])
        files = getattr(store, "output_files", files)  # object stores: sizes from one listing a building
    states: dict[str, TaskState] = {}
    for tid, e in expected.items():
        cur = _Current(e.stage, e.version, e.significant, e.identity, e.key,
                       [(parse_task_id(u_id)[0], u_id, u_key) for u_id, u_key in e.upstream])
        ups = {u_id: states[u_id] for u_id, _ in e.upstream}
        marker = store.read_marker(*_loc(e))
        failure = store.read_failure(*_loc(e)) if marker is None else None  # one read per done task
        views = e.views if e.source is not None else None
        states[tid] = _judge_read(cur, marker, failure, ups, tid, views, files)
    return expected, states


def _damaged(st: TaskState, files) -> TaskState:
    """A done task whose recorded outputs are missing or of another size is stale ("damaged: ...")."""
    if st.state != DONE or files is None:
        return st
    problems = output_problems(files, st.marker, quick=True)
    if not problems:
        return st
    more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
    return TaskState(STALE, f"{DAMAGED}{problems[0]}{more}", st.marker, None)


def building_states(store, registry, all_params: dict, source: str, building_id: str, n_shards: int,
                    states: dict[str, TaskState] | None = None) -> dict[str, list[TaskState]]:
    """{stage: [TaskState per shard]} of every shard-scope stage of one building.

    states: the full evaluation (from `evaluate`) when the building is known to the current build;
    its entries are used as they are. Otherwise (a building no longer listed or readable, or a store
    inspected without its sources) the markers alone are judged: code version, significant params and
    the upstream outputs consumed.
    """
    out: dict[str, list[TaskState]] = {}
    for stage in registry.stages:
        if stage.per_dataset:
            continue
        cur_params = all_params.get(stage.name)
        sig = cur_params.significant() if cur_params is not None else None
        row = []
        for k in range(n_shards):
            tid = task_id(stage.name, source, building_id, k)
            if states is not None and tid in states:
                row.append(states[tid])
                continue
            ups = {task_id(u, source, building_id, k): out[u][k] for u in stage.upstream if u in out}
            cur = _Current(stage.name, stage.version, sig, None, None,
                           [(u, task_id(u, source, building_id, k), None) for u in stage.upstream])
            marker = store.read_marker(stage.name, source, building_id, k)
            failure = store.read_failure(stage.name, source, building_id, k) if marker is None else None
            row.append(_judge_read(cur, marker, failure, ups, tid, None, getattr(store, "files", None)))
        out[stage.name] = row
    return out


# ============================================================================ what a marker vouches for

DAMAGED = "damaged: "  # reason prefix of a done task whose outputs are not what its marker recorded


def output_problems(files, marker: Marker, *, quick: bool = True) -> list[str]:
    """What is wrong with the outputs a completion marker vouches for (empty: nothing found).

    Checked: no folder or file on the way to them is a symbolic link (named with its target:
    files.link_problems); the building's and each output array's zarr.json exist; each shard object the task
    wrote exists with the recorded size (a shard recorded as absent, all fill values, must still be
    absent); unless `quick`, its bytes are the recorded object (crc32c, and sha256). Markers of older
    stores record no shard objects: only the zarr.json files are checked for them. files: store.Files-like.
    """
    source, bid = marker.source, marker.building_id
    if source is None:
        return []
    group = f"{source}/{bid}"
    arrays = sorted(marker.outputs.items())
    linked = link_problems(files, [f"{group}/zarr.json"] + [p for name, rec in arrays for p in (
        f"{group}/{name}/zarr.json", *(sh.path for sh in rec.shards))])
    if linked:  # a link on the way to an output: damage, never followed (files.Files.refuse_link)
        return linked
    problems = []
    if not files.exists(f"{group}/zarr.json"):
        problems.append(f"{group}/zarr.json (the building group's metadata) is missing")
    for name, rec in arrays:
        if not files.exists(f"{group}/{name}/zarr.json"):
            problems.append(f"{group}/{name}/zarr.json (array {name}'s metadata) is missing")
            continue
        for shard in rec.shards:
            path, want = shard.path, shard.size
            size = files.size(path)
            if want is None:
                if size is not None:
                    problems.append(f"shard file {path} exists, but the task wrote none there (all fill values)")
            elif size is None:
                problems.append(f"shard file {path} of array {name} is missing")
            elif size != want:
                problems.append(f"shard file {path} of array {name} has {size} bytes, the task wrote {want}")
            elif not quick:  # the sha256 (--verify then decodes each shard, checking its crc32c as it reads)
                why = shard_mismatch(files.read_bytes(path), shard)
                if why:
                    problems.append(f"shard file {path} of array {name} {why}")
    return problems


def unchecksummed_arrays(marker: Marker | None) -> list[str]:
    """Output arrays of a marker whose chunks carry no crc32c (written by an older v360, or unknown)."""
    if not isinstance(marker, Marker):
        return []
    return sorted(n for n, rec in marker.outputs.items() if not rec.checksummed)


# ============================================================================ the reader's view: current or not

DAMAGED_CHAIN = "damaged"  # ChainState.state of a chain with a marker that is damage (BadMarker, another task's)


@dataclass
class ChainState:
    """state: done (the task and every task it depends on are done, and each consumed exactly the
    upstream outputs that exist now) | stale | missing | damaged (a marker in the chain does not parse,
    validate or belong to its task); reason names the first stage that breaks the chain; markers:
    {task id: Marker} of the chain (done only)."""

    state: str
    reason: str
    markers: dict = field(default_factory=dict)
    signatures: dict = field(default_factory=dict)  # {task id: files.signature of its marker before it was read}


def read_marker_file(files, rel: str) -> "Marker | BadMarker | None":
    """The marker file `rel` of a store (files: store.Files-like), typed (load_marker)."""
    return load_marker(files.read_state_json(rel), rel)


def chain_state(files, tid: str, cache: dict | None = None) -> ChainState:
    """Whether task `tid`'s outputs are current, judged from the markers alone (no config): its
    marker exists, is valid and is its own, and for each upstream task it records, that task's marker
    exists, has the key and output id recorded, and is itself current. This is what the reader serves;
    a change of code or params that no build has acted on yet is the plan's business (`evaluate`).
    cache: {task id: ChainState} shared across calls (one marker read per task)."""
    cache = {} if cache is None else cache
    if tid in cache:
        return cache[tid]
    stage, source, bid, shard = parse_task_id(tid)
    rel = marker_rel(stage, source, bid, shard)
    signature = files.signature(rel)  # before the read: a marker replaced meanwhile shows a new one
    marker = read_marker_file(files, rel)
    if marker is None:
        out = ChainState(MISSING, f"stage {stage} has no completion marker (not finished)")
    elif isinstance(marker, BadMarker):
        out = ChainState(DAMAGED_CHAIN, marker.why)
    elif not_its_task(marker, tid):
        out = ChainState(DAMAGED_CHAIN, not_its_task(marker, tid))
    else:
        out = ChainState(DONE, "done", {tid: marker}, {tid: signature})
        for up_id, rec in sorted(marker.inputs.items()):
            up_stage = parse_task_id(up_id)[0]
            up = chain_state(files, up_id, cache)
            if up.state == DAMAGED_CHAIN:
                out = ChainState(DAMAGED_CHAIN, f"its upstream {up_stage} is damaged: {up.reason}")
                break
            if up.state != DONE:
                out = ChainState(STALE, f"stage {stage} is stale: its upstream {up_stage} is not current "
                                        f"({up.reason})")
                break
            m = up.markers[up_id]
            if m.key != rec.key or m.output_id != rec.output_id:
                out = ChainState(STALE, f"stage {stage} is stale: its upstream {up_stage} was recomputed "
                                        f"after it ran (run v360-build to update it)")
                break
            out.markers.update(up.markers)
            out.signatures.update(up.signatures)
    cache[tid] = out
    return out


def view_verdict(files, task_ids, chains: dict, problems: dict, views: range | None = None) -> tuple[str, str] | None:
    """The reader's judgement of one view, from the markers alone: None when every task behind it
    (task_ids) is current (`chain_state`), its markers are its own (views: the shard's views, where
    known) and its outputs are as its marker recorded (`output_problems`, quick); else ("unfinished" |
    "stale" | "damaged", why). chains, problems: the caller's caches ({task id: ChainState}, {task id:
    problems})."""
    worst = None
    for tid in sorted(set(task_ids)):
        ch = chain_state(files, tid, chains)
        if ch.state == DAMAGED_CHAIN:
            return "damaged", ch.reason
        if ch.state == MISSING:
            return "unfinished", ch.reason
        if ch.state == STALE:
            worst = worst or ("stale", ch.reason)
            continue
        for t, m in ch.markers.items():
            if t not in problems:
                why = not_its_task(m, t, views)
                problems[t] = [why] if why else output_problems(files, m, quick=True)
            if problems[t]:
                return "damaged", problems[t][0]
    return worst


def upstream_record(marker, key: str) -> dict | None:
    """What a task records of an upstream task it consumes ({"key", "output_id"}), given that task's
    marker and the key the plan expects of it; None when it is not done with that key."""
    if not isinstance(marker, Marker) or marker.key != key:
        return None
    return {"key": key, "output_id": marker.output_id}


def buildings_with_markers(files) -> list[tuple[str, str]]:
    """(source, building_id) of every building with a marker folder (whatever its zarr groups say)."""
    out = []
    for source in files.list_dirs(MARKERS):
        if source.startswith("_"):
            continue  # _dataset
        for bid in files.list_dirs(f"{MARKERS}/{source}"):
            out.append((source, bid))
    return sorted(out)
