"""The completion marker, typed: what a task wrote and consumed, as `state.py` judges it.

A marker is written last, atomically, by its task (tasks.py) and read only through `Marker.from_json`,
which checks every field's type and shape and names the first that is wrong. A marker file that is
no JSON or does not validate is a `BadMarker`; one whose identity is not its task's (`not_its_task`) is
another task's. Both are damage: state.py judges the task stale ("damaged: ..."), the reader and
`--verify` name it, the next build redoes it. Part of task state (state.py re-exports all of it); kept
apart only for size. Each shard record carries a crc32c of the object's content (shards.content_crc32c)
that every read checks (`shard_mismatch`) before decoding; schema-1 markers (before issue 26) have
none and are checked by their sha256.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from typing import Any

from v360.errors import V360Error
from v360.pipeline.io.files import Unparsable
from v360.pipeline.state.keys import task_id


# ============================================================================ the completion marker, typed

MARKER_SCHEMA = 2  # 1: markers without a "schema" field (before issue 26); 2: a crc32c beside each shard's size


class MarkerError(V360Error, ValueError):
    """A completion marker that does not parse or validate; the message names the file and the field."""


@dataclass(frozen=True)
class ShardRecord:
    """One shard object a task wrote: its path (relative to the store root), size and digests. size None:
    no object (every chunk was the fill value). crc32c None: a schema-1 marker (its sha256 is checked)."""

    path: str
    size: int | None
    sha256: str | None
    crc32c: int | None = None

    def to_json(self) -> dict:
        return {"path": self.path, "size": self.size, "sha256": self.sha256, "crc32c": self.crc32c}


@dataclass(frozen=True)
class OutputRecord:
    """What a task wrote to one output array: its shard objects, and whether their chunks carry a crc32c."""

    shards: tuple  # (ShardRecord, ...)
    checksummed: bool

    def to_json(self) -> dict:
        return {"shards": [s.to_json() for s in self.shards], "checksummed": self.checksummed}


@dataclass(frozen=True)
class InputRecord:
    """What a task recorded of an upstream task it consumed (None: the dataset task ran without it)."""

    key: str | None
    output_id: str | None

    def to_json(self) -> dict:
        return {"key": self.key, "output_id": self.output_id}


_NUMBER = (int, float)


@dataclass(frozen=True)
class Marker:
    """A task's completion marker: written last, atomically, by the task (tasks.py); read only through
    `Marker.from_json`, which checks every field's type and shape. The JSON keys are the field names."""

    key: str
    task: str
    stage: str
    version: str
    params: dict
    significant: dict
    identity: dict  # source, building_id, shard, views [start, stop]; scan_names, scan_xyz, dims, input; buildings
    inputs: dict  # {upstream task id: InputRecord}
    outputs: dict  # {array: OutputRecord}; {} in markers of stores older than issue 16
    output_id: str
    warnings: tuple  # ({"message", "view", "camera"}, ...) or older plain strings
    facts: dict
    started: float
    finished: float
    seconds: float
    host: str
    pid: int
    versions: dict
    schema: int = MARKER_SCHEMA

    @property
    def source(self) -> str | None:
        return self.identity.get("source")

    @property
    def building_id(self) -> str | None:
        return self.identity.get("building_id")

    @property
    def shard(self) -> int | None:
        return self.identity.get("shard")

    @property
    def views(self) -> range:
        a, b = self.identity.get("views") or (0, 0)
        return range(a, b)

    def shard_record(self, array: str, path: str) -> "ShardRecord | None | str":
        """The record of the shard object at `path` of `array`: a ShardRecord; None when the marker
        records no shard objects of that array (older stores: nothing to check against); else the
        text of what is wrong (the marker vouches for the array but not for that object)."""
        out = self.outputs.get(array)
        if out is None:
            return None
        for rec in out.shards:
            if rec.path == path:
                return rec
        return f"its marker ({self.task}) records no shard object {path}"

    def to_json(self) -> dict:
        return {"schema": self.schema, "key": self.key, "task": self.task, "stage": self.stage,
                "version": self.version, "params": self.params, "significant": self.significant,
                "identity": self.identity, "inputs": {k: v.to_json() for k, v in self.inputs.items()},
                "outputs": {k: v.to_json() for k, v in self.outputs.items()}, "output_id": self.output_id,
                "warnings": list(self.warnings), "facts": self.facts, "started": self.started,
                "finished": self.finished, "seconds": self.seconds, "host": self.host, "pid": self.pid,
                "versions": self.versions}

    @classmethod
    def from_json(cls, data: Any, where: str = "completion marker") -> "Marker":
        """The marker a JSON value describes; MarkerError naming `where` and the first field that is wrong."""
        v = _Validate(where)
        d = v.obj(data, "the marker")
        schema = d.get("schema", 1)
        if type(schema) is not int or not 1 <= schema <= MARKER_SCHEMA:
            v.fail("schema", schema, f"a marker schema this v360 reads (1..{MARKER_SCHEMA})")
        ident = _identity(v, d)
        source, bid, shard = ident.get("source"), ident.get("building_id"), ident.get("shard")
        stage = v.text(d, "stage")
        task = v.text(d, "task")
        v.check(task == task_id(stage, source, bid, shard), "task", task,
                f"the id of its stage and identity ({task_id(stage, source, bid, shard)})")
        inputs = _inputs(v, d)
        outputs = _outputs(v, d, schema, f"{source}/{bid}/")
        warns = v.need(d, "warnings")
        v.check(isinstance(warns, list) and all(isinstance(w, (dict, str)) for w in warns), "warnings", warns,
                "a list of warnings")
        pid = v.need(d, "pid")
        v.check(type(pid) is int, "pid", pid, "a process id")
        return cls(key=v.text(d, "key"), task=task, stage=stage, version=v.text(d, "version"),
                   params=v.obj(v.need(d, "params"), "params"),
                   significant=v.obj(v.need(d, "significant"), "significant"), identity=ident, inputs=inputs,
                   outputs=outputs, output_id=v.text(d, "output_id"), warnings=tuple(warns),
                   facts=v.obj(v.need(d, "facts"), "facts"), started=v.number(d, "started"),
                   finished=v.number(d, "finished"), seconds=v.number(d, "seconds"),
                   host=v.text(d, "host", empty=True), pid=pid, versions=v.obj(v.need(d, "versions"), "versions"),
                   schema=schema)


def _identity(v: "_Validate", d: dict) -> dict:
    """The marker's identity, checked field by field (from_json's order)."""
    ident = v.obj(v.need(d, "identity"), "identity")
    source, bid, shard = ident.get("source"), ident.get("building_id"), ident.get("shard")
    for name, val in (("identity.source", source), ("identity.building_id", bid)):
        v.check(val is None or (isinstance(val, str) and val != ""), name, val, "a name or null")
    v.check(shard is None or (type(shard) is int and shard >= 0), "identity.shard", shard,
            "a shard number or null")
    v.check((source is None) == (bid is None) == (shard is None), "identity", ident,
            "source, building_id and shard all set (a shard task) or all null (a dataset task)")
    views = v.need(ident, "views", "identity.")
    v.check(isinstance(views, list) and len(views) == 2 and all(type(x) is int for x in views)
            and 0 <= views[0] <= views[1], "identity.views", views, "[first view, stop] (integers)")
    if "scan_names" in ident:
        v.check(isinstance(ident["scan_names"], list) and all(isinstance(x, str) for x in ident["scan_names"]),
                "identity.scan_names", ident["scan_names"], "a list of names")
    if "scan_xyz" in ident:
        xyz = ident["scan_xyz"]
        v.check(isinstance(xyz, list) and all(isinstance(p, list) and len(p) == 3 and all(
            isinstance(x, _NUMBER) and not isinstance(x, bool) for x in p) for p in xyz),
            "identity.scan_xyz", xyz, "a list of [x, y, z]")
    if "dims" in ident:
        v.check(isinstance(ident["dims"], dict) and all(type(x) is int for x in ident["dims"].values()),
                "identity.dims", ident["dims"], "an object of integers")
    if "buildings" in ident:
        v.check(isinstance(ident["buildings"], list) and all(isinstance(x, str) for x in ident["buildings"]),
                "identity.buildings", ident["buildings"], "a list of building names")
    return ident


def _inputs(v: "_Validate", d: dict) -> dict:
    """{upstream task id: InputRecord}, checked."""
    inputs = {}
    for up_id, rec in v.obj(v.need(d, "inputs"), "inputs").items():
        r = v.obj(rec, f"inputs[{up_id!r}]")
        key, oid = r.get("key"), r.get("output_id")
        v.check(key is None or isinstance(key, str), f"inputs[{up_id!r}].key", key, "a task key or null")
        v.check(oid is None or isinstance(oid, str), f"inputs[{up_id!r}].output_id", oid, "an id or null")
        inputs[up_id] = InputRecord(key, oid)
    return inputs


def _outputs(v: "_Validate", d: dict, schema: int, group: str) -> dict:
    """{array: OutputRecord}, checked (group: "<source>/<building>/", where its shard paths lie)."""
    outputs = {}
    for name, rec in v.obj(d.get("outputs", {}), "outputs").items():
        r = v.obj(rec, f"outputs[{name!r}]")
        shards = v.need(r, "shards", f"outputs[{name!r}].")
        v.check(isinstance(shards, list), f"outputs[{name!r}].shards", shards, "a list")
        checked = r.get("checksummed", False)
        v.check(isinstance(checked, bool), f"outputs[{name!r}].checksummed", checked, "true or false")
        outputs[name] = OutputRecord(tuple(v.shard(s, f"outputs[{name!r}].shards[{i}]", schema,
                                                   f"{group}{name}/")
                                           for i, s in enumerate(shards)), checked)
    return outputs


class _Validate:
    """Marker.from_json's checks; each failure is one MarkerError naming the file and the field."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, name: str, value, expected: str):
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise MarkerError(f"{self.where}: {name} is {type(value).__name__} {shown}, expected {expected}")

    def check(self, ok: bool, name: str, value, expected: str) -> None:
        if not ok:
            self.fail(name, value, expected)

    def need(self, d: dict, key: str, prefix: str = ""):
        if key not in d:
            raise MarkerError(f"{self.where}: {prefix}{key} is missing")
        return d[key]

    def obj(self, value, name: str) -> dict:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            self.fail(name, value, "a JSON object")
        return value

    def text(self, d: dict, key: str, empty: bool = False) -> str:
        value = self.need(d, key)
        self.check(isinstance(value, str) and (empty or value != ""), key, value, "a non-empty string")
        return value

    def number(self, d: dict, key: str) -> float:
        value = self.need(d, key)
        self.check(isinstance(value, _NUMBER) and not isinstance(value, bool), key, value, "a number")
        return value

    def shard(self, s, name: str, schema: int, under: str) -> ShardRecord:
        r = self.obj(s, name)
        path, size, sha, crc = self.need(r, "path", name + "."), r.get("size"), r.get("sha256"), r.get("crc32c")
        # the path is read: it must be this array's own object (never "..", absolute or another array's)
        self.check(isinstance(path, str) and path.startswith(under) and ".." not in path.split("/")
                   and "\\" not in path, f"{name}.path", path, f"a shard object under {under}")
        self.check(size is None or (type(size) is int and size >= 0), f"{name}.size", size, "a byte count or null")
        self.check(sha is None or (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha) is not None),
                   f"{name}.sha256", sha, "64 hex digits or null")
        self.check(crc is None or (type(crc) is int and 0 <= crc < 2**32), f"{name}.crc32c", crc,
                   "a 32-bit integer or null")
        if size is None:
            self.check(sha is None and crc is None, name, r, "no digests for an object that was not written")
        elif schema >= 2:
            self.check(crc is not None, f"{name}.crc32c", crc, "the object's crc32c (marker schema 2)")
        else:
            self.check(sha is not None, f"{name}.sha256", sha, "the object's sha256")
        return ShardRecord(path, size, sha, crc)


@dataclass(frozen=True)
class BadMarker:
    """A completion marker file that is there but does not parse or validate: damage (the task is
    redone by the next build). why: the sentence naming the file and what is wrong."""

    path: str
    why: str


def load_marker(raw: Any, rel: str) -> "Marker | BadMarker | None":
    """A marker file's JSON value (Files.read_state_json, read_many_json) as a Marker; None where
    there is no file; BadMarker where it is no JSON or does not validate."""
    if raw is None:
        return None
    if isinstance(raw, Unparsable):
        return BadMarker(rel, f"completion marker {rel} {raw.problem}")
    try:
        return Marker.from_json(raw, f"completion marker {rel}")
    except MarkerError as e:
        return BadMarker(rel, str(e))


def load_failure(raw: Any) -> dict | None:
    """A failure record's JSON value as a dict with a text "error" (one that is not a JSON object is
    still the record of a failure: its text says so); None where there is none."""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        return {"error": "(its failure record is unreadable)"}
    out = dict(raw)
    if not isinstance(out.get("error"), str):
        out["error"] = str(out.get("error", "?"))
    return out


def not_its_task(marker: Marker, tid: str, views: range | None = None) -> str:
    """'' when a marker is task `tid`'s own (stage, building, shard, and `views` where given); else
    why not: a marker copied or moved onto another task vouches for nothing there."""
    if marker.task != tid:
        return f"completion marker of task {tid} is task {marker.task}'s (copied or moved there)"
    if views is not None and marker.views != views:
        return (f"completion marker of task {tid} records views {marker.views.start}-{marker.views.stop - 1}, "
                f"the task holds views {views.start}-{views.stop - 1} (copied or moved there)")
    return ""


def shard_mismatch(data: bytes | None, rec: ShardRecord, crc32c_of=None) -> str:
    """'' when `data` (a whole shard object's bytes, None: no object) is the object `rec` records;
    else what differs. Checked: presence, size, then the digest: the crc32c (crc32c_of: the array's
    digest function, shards.content_crc32c with its format), or the sha256 where the record has no
    crc32c (schema-1 markers) or no crc32c_of is given. Pure, and separate from decoding, so a reader
    may decode all or part of the bytes it checked."""
    if rec.size is None:
        return "" if data is None else "exists, but the task wrote none there (all fill values)"
    if data is None:
        return "is missing"
    if len(data) != rec.size:
        return f"has {len(data)} bytes, the task wrote {rec.size}"
    if rec.crc32c is not None and crc32c_of is not None:
        if crc32c_of(data) != rec.crc32c:
            return "is not the object the task wrote (its crc32c differs: swapped, replaced or changed)"
    elif rec.sha256 is not None and hashlib.sha256(data).hexdigest() != rec.sha256:
        return "is not the object the task wrote (its sha256 differs: swapped, replaced or changed)"
    return ""
