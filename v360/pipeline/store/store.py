"""The output store: a zarr v3 group holding every array, plus the run state (completion markers).

Layout (see docs/architecture.md):
    <root>/zarr.json                      attrs: v360_schema, created_by
    <root>/<source>/<building_id>/<array> arrays with leading axes (view, camera)
    <root>/_v360/markers/...              completion markers and failure records (layout: state.py)

A marker is written last, atomically (temp file + rename locally; a single PUT on object stores),
and holds the task key; "done" = marker present and its key (and upstream outputs) match.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading
import uuid
import warnings
from contextlib import contextmanager
from typing import Any

import numpy as np
import zarr

from v360.errors import DamagedDataError, StoreError, StoreLinkError  # noqa: F401 - re-exported
from v360.fileio import local_path
from v360.framework.stage import ArraySpec
from v360.pipeline.io.files import Files, json_default  # noqa: F401 - Files re-exported (tests, reader)
from v360.pipeline.io.shards import ShardFormat, content_crc32c, decode_shard, encode_shard
from v360.pipeline.ownership import claim_location
from v360.pipeline.state import state
from v360.pipeline.store.marker_cache import output_files, read_marker_files
from v360.pipeline.store.metadata import (array_problem, chunk_compressors, declared_array,  # noqa: F401
                                          group_doc_problem, other_grid, owned_by_v360, root_damage)
from v360.pipeline.store.vouched import ShardMismatchError, check_vouched  # noqa: F401 - re-exported

SCHEMA_VERSION = 1


def is_checksummed(array) -> bool:
    """Whether the chunks of a zarr array carry a crc32c (arrays of stores made before it did not)."""
    from zarr.codecs import Crc32cCodec

    def walk(codecs) -> bool:
        for c in codecs:
            if isinstance(c, Crc32cCodec):
                return True
            if hasattr(c, "codecs") and walk(c.codecs):
                return True
        return False

    codecs = getattr(array.metadata, "codecs", ())
    inner = [c for c in codecs if hasattr(c, "codecs")]  # the sharding codec: its chunks' codecs
    return walk(inner[0].codecs) if inner else walk(codecs)


def shard_key(array, view: int) -> str:
    """The key (within the array) of the shard object holding `view` of a v360 array."""
    return array.metadata.encode_chunk_key((view // array.shards[0],) + (0,) * (array.ndim - 1))


def damaged_read(location: str, source: str, building_id: str, name: str, views: range, shard_rel: str,
                 e: BaseException) -> DamagedDataError:
    """The error for a stored chunk that cannot be decoded (checksum, zstd or shard index)."""
    what = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
    v = f"view {views.start}" if len(views) == 1 else f"views {views.start}-{views.stop - 1}"
    return DamagedDataError(f"store {location}: array {name} of building {source}/{building_id}, {v}: stored "
                            f"data is damaged (shard file {location.rstrip('/')}/{shard_rel}: {type(e).__name__}: "
                            f"{what}); run v360-build --verify, then v360-build to repair it")


def check_writable(location: str) -> None:
    """Fail early, naming the path, when the output location cannot be written."""
    p = local_path(location)
    if p is None:
        return  # remote stores are checked when the root group is opened
    probe_dir = p
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise StoreError(f"output location {p}: {probe_dir} is not a directory")
    try:
        probe_dir.mkdir(parents=True, exist_ok=True)
        tmp = probe_dir / f".v360-write-test-{uuid.uuid4().hex}"
        with open(tmp, "wb") as f:
            f.write(b"x" * 4096)
            f.flush()
            os.fsync(f.fileno())
        tmp.unlink()
    except OSError as e:
        raise StoreError(f"output location {p}: cannot write there ({e.strerror or e})") from None


class Store:
    """Open (or create) the v360 zarr store at `location` (a local path or an fsspec URL)."""

    def __init__(self, location: str, create: bool = True):
        location = str(location)
        # file:// URLs are local paths (zarr's LocalStore creates folders; its fsspec route does not)
        self.location = location[len("file://"):] if location.startswith("file://") else location
        self.files = Files(self.location)
        self._task = threading.local()  # arrays opened by the task running on each thread (one_task)
        if create:
            claim_location(self.location)  # refuses a foreign location (OwnershipError) before anything is written
        damage = root_damage(self.files)
        if damage is not None and not create:
            raise StoreError(f"store {self.location}: is damaged: {damage}; v360-build repairs it "
                             "(its data and completion markers are still there)")
        if damage is not None:  # v360's own store: the root metadata is written again, as if it were missing
            self.files.delete("zarr.json")
        try:
            mode = "a" if create else "r+"
            self.root = zarr.open_group(self.location, mode=mode, zarr_format=3)
        except FileNotFoundError:
            raise StoreError(f"store {self.location}: does not exist (run v360-build first)") from None
        except Exception as e:  # zarr raises several types for foreign/corrupt stores
            raise StoreError(f"store {self.location}: cannot be opened as a zarr v3 group ({e})") from None
        schema = self.root.attrs.get("v360_schema")
        if schema is None and create and self._owned_by_v360():
            # The root zarr.json was lost (its group was just created bare) but the owner file says
            # the location is v360's: give the root its attributes back instead of refusing the store.
            self.root.attrs.update({"v360_schema": SCHEMA_VERSION, "created_by": "v360"})
            schema = SCHEMA_VERSION
        if schema is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                foreign = any(True for _ in self.root.members(max_depth=0))
            if foreign:
                raise StoreError(f"store {self.location}: is a zarr group but not a v360 store "
                                 "(no v360_schema attribute); choose another --out")
            if not create:
                raise StoreError(f"store {self.location}: is empty (run v360-build first)")
            self.root.attrs.update({"v360_schema": SCHEMA_VERSION, "created_by": "v360"})
        elif schema != SCHEMA_VERSION:
            raise StoreError(f"store {self.location}: written with v360 schema {schema}, this v360 reads "
                             f"schema {SCHEMA_VERSION}; use a new --out or the matching v360 version")

    def _owned_by_v360(self) -> bool:
        return owned_by_v360(self.files)

    # ---- building groups and arrays -------------------------------------------------------
    @staticmethod
    def group_path(source: str, building_id: str) -> str:
        return f"{source}/{building_id}"

    def building_group(self, source: str, building_id: str):
        """The building's zarr group (KeyError: none; StoreLinkError: its folder is a link;
        DamagedDataError: its zarr.json is not a group's)."""
        path = self.group_path(source, building_id)
        self.files.refuse_link(f"{path}/zarr.json")
        problem = group_doc_problem(self.files, path)
        if problem is not None:
            raise DamagedDataError(f"store {self.location}: {problem}; v360-build rewrites it")
        return self.root[path]

    def has_building(self, source: str, building_id: str) -> bool:
        try:
            self.building_group(source, building_id)
            return True
        except (KeyError, DamagedDataError):
            return False

    def ensure_building(self, source: str, building_id: str, attrs: dict) -> Any:
        """Create the building's group or give it `attrs`; a zarr.json that is no valid group
        document is written again (the arrays under it are kept). Never through a link."""
        path = self.group_path(source, building_id)
        self.files.refuse_link(f"{path}/zarr.json")
        if group_doc_problem(self.files, path) is not None:
            self.files.delete(f"{path}/zarr.json")
        try:
            g = self.root[path]
        except KeyError:
            g = self.root.require_group(path)
        old = dict(g.attrs)
        if {k: old.get(k) for k in attrs} != json.loads(json.dumps(attrs, default=json_default)):
            g.attrs.update(json.loads(json.dumps(attrs, default=json_default)))
        return g

    def ensure_array(self, source: str, building_id: str, spec: ArraySpec, n_views: int, dims: dict,
                     views_per_shard: int, stage: str | None = None, version: str | None = None) -> bool:
        """Make the array's zarr.json the one `spec` declares (`declared_array`). Missing, or of
        another shape or chunk/shard grid: (re)created, empty; returns True (its stage's markers are
        then void). Otherwise damaged (not JSON; another dtype, codecs, fill value ...: `array_problem`):
        only its zarr.json is written again, and each task of `stage` whose shards are not what its
        marker recorded (sha256), or whose marker is of another code `version` than the stage's now
        (its shards may follow an older declaration), loses its marker, so the build redoes it. Never
        through a link. stage: the stage writing it, kept in the array's attrs (the reader's
        completeness check)."""
        path = f"{self.group_path(source, building_id)}/{spec.name}"
        self.files.refuse_link(f"{path}/zarr.json")
        declared = declared_array(spec, n_views, dims, views_per_shard, stage, chunk_compressors())
        stored = self.files.read_bytes(f"{path}/zarr.json")
        problem = array_problem(stored, declared, path)
        if stored is not None and problem is None:
            return False
        if stored is not None and not other_grid(stored, declared):
            self.files.write_bytes(f"{path}/zarr.json", declared.data)
            if stage is not None:
                self._drop_unverified_markers(stage, source, building_id, version)
            return False
        g = self.building_group(source, building_id)
        g.create_array(spec.name, overwrite=True, **declared.kwargs)
        return True

    def _drop_unverified_markers(self, stage: str, source: str, building_id: str, version: str | None) -> None:
        """Delete the markers of `stage` whose shards differ from what they recorded or that another code
        version wrote (after its array's metadata was rewritten: the data under it is checked before it
        is trusted again)."""
        for k in state.shards_with_marker(self.files, stage, source, building_id):
            m = self.read_marker(stage, source, building_id, k)
            if isinstance(m, state.Marker) and ((version is not None and m.version != version)
                                        or state.output_problems(self.files, m, quick=False)):
                self.delete_marker(stage, source, building_id, k)

    @contextmanager
    def one_task(self):
        """Within it (one task, on this thread) each array is opened once, not per read, write and shard
        record: arrays keep their shape while a task runs (only planning creates them). Data is never cached."""
        arrays = getattr(self._task, "arrays", None)
        self._task.arrays = {}
        try:
            yield self
        finally:
            self._task.arrays = arrays

    def array(self, source: str, building_id: str, name: str):
        opened = getattr(self._task, "arrays", None)
        if opened is not None and (source, building_id, name) in opened:
            return opened[(source, building_id, name)]
        path = f"{self.group_path(source, building_id)}/{name}"
        self.files.refuse_link(f"{path}/zarr.json")
        try:
            a = self.root[path]
        except KeyError:
            raise StoreError(f"store {self.location}: {source}/{building_id} has no array {name!r}") from None
        except Exception as e:  # noqa: BLE001 - a zarr.json that is not JSON, or not an array's
            raise DamagedDataError(f"store {self.location}: {path}/zarr.json (array {name}'s metadata) cannot be "
                                   f"read ({type(e).__name__}: {str(e)[:200]}): damaged; v360-build rewrites it") from None
        if opened is not None:
            opened[(source, building_id, name)] = a
        return a

    def shard_rel(self, source: str, building_id: str, name: str, view: int, array=None) -> str:
        """Path (relative to the store root) of the shard object holding `view` of an array
        (`array`: that zarr array, already open)."""
        a = self.array(source, building_id, name) if array is None else array
        return f"{self.group_path(source, building_id)}/{name}/{shard_key(a, view)}"

    def _whole_shards(self, a, views: range):
        """(format, first shard, shard count) when `views` are whole shards of an array in the format
        of shards.py (then a region is read or written as whole shard objects, not through zarr), else None."""
        fmt = ShardFormat.of(a)
        per = a.shards[0] if fmt is not None else 1
        if (fmt is None or not 0 <= views.start < views.stop <= a.shape[0] or views.start % per
                or (views.stop % per and views.stop != a.shape[0])):
            return None
        return fmt, views.start // per, -(-len(views) // per)

    def read_region(self, source: str, building_id: str, name: str, views: range, array=None,
                    vouched: "state.Marker | None" = None) -> np.ndarray:
        """The views `views` of an array (`array`: that zarr array, already open). vouched: the marker
        of the task that wrote them; each shard object read is then checked against its record
        (state.shard_mismatch: size and crc32c) before it is decoded, so a shard swapped in from
        another view or building, of the same size and with valid chunk checksums, is damage."""
        a = self.array(source, building_id, name) if array is None else array
        whole, rel = self._whole_shards(a, views), self.shard_rel(source, building_id, name, views.start, a)
        try:
            if whole is None:
                if vouched is not None:  # zarr decodes (another codec chain, a partial region): check first
                    per = a.shards[0] if a.shards else 1
                    for first in range(views.start - views.start % per, views.stop, per):
                        rel = self.shard_rel(source, building_id, name, first, a)
                        check_vouched(self.files.read_bytes(rel), rel, name, vouched, ShardFormat.of(a))
                return a[views.start:views.stop]
            fmt, first, n = whole
            parts = []
            for k in range(first, first + n):
                rel = self.shard_rel(source, building_id, name, k * fmt.shard_shape[0], a)
                data = self.files.read_bytes(rel)
                if vouched is not None:
                    check_vouched(data, rel, name, vouched, fmt)
                parts.append(decode_shard(fmt, data, fmt.views_in(k)))
            return np.concatenate(parts) if n > 1 else parts[0]
        except Exception as e:  # noqa: BLE001 - a digest, checksum, zstd or shard-index failure: which file, which views
            raise damaged_read(self.location, source, building_id, name, views, rel, e) from None

    def write_region(self, source: str, building_id: str, name: str, views: range, data: np.ndarray) -> None:
        a = self.array(source, building_id, name)
        expect = (len(views),) + tuple(a.shape[1:])
        if tuple(data.shape) != expect:
            raise ValueError(f"{source}/{building_id}/{name}: wrote shape {tuple(data.shape)}, "
                             f"the shard region is {expect}")
        data, whole, per = np.ascontiguousarray(data, dtype=a.dtype), self._whole_shards(a, views), a.shards[0]
        try:
            if whole is not None:  # each shard object replaced whole (or removed: all fill value)
                for k in range(whole[1], whole[1] + whole[2]):
                    rel = self.shard_rel(source, building_id, name, k * per, a)
                    blob = encode_shard(whole[0], data[k * per - views.start:(k + 1) * per - views.start])
                    self.files.delete(rel) if blob is None else self.files.write_bytes(rel, blob, sync=False)
                return
            # A shard written whole through zarr: its old object goes first, so a corrupt or truncated
            # one is never read (zarr would read it to merge a partial write) and is replaced whole.
            for first in range(views.start - views.start % per, views.stop, per):
                self.files.refuse_link(self.shard_rel(source, building_id, name, first, a))  # zarr would follow it
                if views.start <= first and min(first + per, a.shape[0]) <= views.stop:
                    self.files.delete(self.shard_rel(source, building_id, name, first, a))
            a[views.start:views.stop] = data
        except OSError as e:  # e.g. disk full: name the array region that could not be written
            why = os.strerror(e.errno) if e.errno else (e.strerror or e)
            raise OSError(e.errno, f"{why} (writing {self.location}/{source}/{building_id}/{name}, "
                          f"views {views.start}-{views.stop - 1})") from None

    def shard_records(self, source: str, building_id: str, name: str, views: range) -> list["state.ShardRecord"]:
        """What a task wrote to one array, read back after the write: per shard object its path,
        size, sha256 and crc32c (size None: no object, i.e. every chunk was the fill value). Kept in
        the task's completion marker (state.output_problems, state.shard_mismatch check them)."""
        a = self.array(source, building_id, name)
        fmt, out = ShardFormat.of(a), []
        for start in range(views.start, views.stop, a.shards[0]):
            rel = self.shard_rel(source, building_id, name, start)
            data = self.files.read_bytes(rel)
            out.append(state.ShardRecord(rel, None, None, None) if data is None else
                       state.ShardRecord(rel, len(data), hashlib.sha256(data).hexdigest(), content_crc32c(data, fmt)))
        return out

    # ---- markers ----------------------------------------------------------------------------
    marker_rel = staticmethod(state.marker_rel)

    def read_marker(self, stage, source, building_id, shard) -> "state.Marker | state.BadMarker | None":
        """A task's completion marker, typed (state.load_marker): None where it has none, a
        BadMarker where the file is no JSON or does not validate."""
        return state.read_marker_file(self.files, self.marker_rel(stage, source, building_id, shard))

    def write_marker(self, stage, source, building_id, shard, marker: "state.Marker | dict") -> bytes:
        """Write a completion marker (last, atomically); returns its bytes. A dict is validated first
        (state.Marker.from_json), so nothing writes a marker no reader accepts."""
        rel = self.marker_rel(stage, source, building_id, shard)
        if not isinstance(marker, state.Marker):
            marker = state.Marker.from_json(marker, f"completion marker {rel} (being written)")
        return self.files.write_json(rel, marker.to_json())

    def delete_marker(self, stage, source, building_id, shard) -> None:
        self.files.delete(self.marker_rel(stage, source, building_id, shard))

    failure_rel = staticmethod(state.failure_rel)

    def read_failure(self, stage, source, building_id, shard) -> dict | None:
        return state.load_failure(self.files.read_state_json(self.failure_rel(stage, source, building_id, shard)))

    def write_failure(self, stage, source, building_id, shard, record: dict) -> None:
        self.files.write_json(self.failure_rel(stage, source, building_id, shard), record)

    def clear_failure(self, stage, source, building_id, shard) -> None:
        self.files.delete(self.failure_rel(stage, source, building_id, shard))

    def marker_snapshot(self, buildings) -> "MarkerSnapshot":
        """The markers and failure records of `buildings` ((source, building_id) pairs) and of the
        dataset-scope tasks, read at once: each building's marker folder listed once, then every file
        in it read concurrently (object stores: see marker_cache.py). Planning and --status judge
        thousands of tasks from this."""
        prefixes = [f"{state.MARKERS}/{source}/{bid}" for source, bid in dict.fromkeys(buildings)]
        prefixes.append(f"{state.MARKERS}/_dataset")
        groups = [self.group_path(source, bid) for source, bid in dict.fromkeys(buildings)]
        return MarkerSnapshot(self, {p + "/" for p in prefixes}, read_marker_files(self.files, prefixes),
                              output_files(self.files, groups))

    def delete_stage_markers(self, stage: str, source: str, building_id: str) -> None:
        self.files.delete_tree(state.stage_marker_dir(stage, source, building_id))

    def buildings(self) -> list[tuple[str, str]]:
        """(source, building_id) of every building group in the store."""
        out = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # zarr notes our _v360 state folder is not a zarr node
            for source, g in self.root.groups():
                for bid, _ in g.groups():
                    out.append((source, bid))
        return sorted(out)


class MarkerSnapshot:
    """Markers and failure records read in one go (Store.marker_snapshot), with the reading methods of
    a Store; a file under a listed folder that was not listed is absent, anything else is read from
    the store itself."""

    def __init__(self, store: Store, prefixes: set[str], files: dict, output_files=None):
        self.store, self.prefixes, self.files, self.output_files = store, prefixes, files, output_files or store.files
        self.location = store.location
        self._typed: dict = {}  # rel -> its Marker / BadMarker / None (validated once)

    def _get(self, rel: str):
        """The JSON value of a state file (None: absent, Unparsable: no JSON), as read at once."""
        if rel in self.files:
            return self.files[rel]
        if any(rel.startswith(p) for p in self.prefixes):
            return None
        return self.store.files.read_state_json(rel)

    def read_marker(self, stage, source, building_id, shard) -> "state.Marker | state.BadMarker | None":
        rel = state.marker_rel(stage, source, building_id, shard)
        if rel not in self._typed:
            self._typed[rel] = state.load_marker(self._get(rel), rel)
        return self._typed[rel]

    def read_failure(self, stage, source, building_id, shard) -> dict | None:
        return state.load_failure(self._get(state.failure_rel(stage, source, building_id, shard)))
