"""The output store: a zarr v3 group holding every array, plus the run state (completion markers).

Layout (see docs/architecture.md):
    <root>/zarr.json                      attrs: v360_schema, created_by
    <root>/<source>/<building_id>/<array> arrays with leading axes (view, camera)
    <root>/_v360/markers/...              completion markers and failure records (layout: state.py)

A marker is written last, atomically (temp file + rename locally; a single PUT on object stores),
and holds the task key; "done" = marker present and its key (and upstream outputs) match.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import threading
import uuid
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from v360.errors import DamagedDataError, StoreError, StoreLinkError  # noqa: F401 - re-exported
from v360.fileio import local_path

from . import state
from .marker_cache import output_files, read_marker_files
from .files import Files, json_default  # noqa: F401 - Files re-exported (tests, reader)
from .ownership import claim_location
from .shards import ShardFormat, decode_shard, encode_shard
from .stage import ArraySpec

SCHEMA_VERSION = 1


def chunk_compressors() -> tuple:
    """The bytes-to-bytes codecs of every chunk: zstd (zarr's default), then zarr's own crc32c, so a
    changed bit in a chunk fails its read instead of changing values (the shard index of a sharded
    array carries its own crc32c)."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return (ZstdCodec(level=0), Crc32cCodec())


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


def owned_by_v360(files: Files) -> bool:
    """Whether `_v360/owner.json` says the location is v360's (ownership.claim_location wrote it)."""
    owner = files.read_json(state.OWNER_FILE)
    return isinstance(owner, dict) and owner.get("created_by") == "v360"


def _doc(data: bytes | None):
    """A zarr.json's parsed document; None if absent; ValueError if not a JSON object."""
    if data is None:
        return None
    doc = json.loads(data.decode("utf-8"))  # UnicodeDecodeError and JSONDecodeError are ValueErrors
    if not isinstance(doc, dict):
        raise ValueError(f"a JSON {type(doc).__name__}, not an object")
    return doc


def group_problem(data: bytes | None, rel: str) -> str | None:
    try:
        doc = _doc(data)
    except ValueError as e:
        return f"{rel} is not valid JSON ({str(e)[:120]})"
    if doc is not None and (doc.get("node_type") != "group" or doc.get("zarr_format") != 3
                            or not isinstance(doc.get("attributes", {}), dict)):
        return f"{rel} is not the metadata of a zarr v3 group"
    return None


def group_doc_problem(files: Files, group: str) -> str | None:
    """What is wrong with a building group's zarr.json (None: fine, or absent)."""
    return group_problem(files.read_bytes(f"{group}/zarr.json"), f"{group}/zarr.json")


def root_damage(files: Files) -> str | None:
    """Why the root zarr.json of a store that `_v360/owner.json` says is v360's is unusable (missing,
    not JSON, not a group's), else None (also for a location that is not v360's: refused elsewhere)."""
    if not owned_by_v360(files):
        return None
    data = files.read_bytes("zarr.json")
    if data is None:
        return "its root zarr.json is missing"
    why = group_problem(data, "root zarr.json")
    return None if why is None else f"its {why}"


@dataclass(frozen=True)
class DeclaredArray:
    """The zarr.json v360 writes for an array (`doc`; as bytes: `data`), how zarr is asked to create
    it (`kwargs`), and the documents an older v360 wrote for the same declaration (`legacy`: chunks
    without crc32c), which stay valid."""

    doc: dict
    kwargs: dict
    legacy: tuple = ()

    @property
    def data(self) -> bytes:
        return json.dumps(self.doc, indent=2).encode("utf-8")  # zarr's own layout (tests/test_read_side_links.py)


# what a stored zarr.json is compared on: every field but the attributes' doc line
_COMPARED = ("zarr_format", "node_type", "shape", "data_type", "chunk_grid", "chunk_key_encoding", "codecs",
             "fill_value", "dimension_names", "storage_transformers")


def _compared(doc: dict) -> dict:
    out = {k: doc.get(k) for k in _COMPARED}
    attrs = doc.get("attributes")
    out["stage"] = attrs.get("stage") if isinstance(attrs, dict) else None
    return out


def declared_array(spec: ArraySpec, n_views: int, dims: dict, views_per_shard: int,
                   stage: str | None = None) -> DeclaredArray:
    """The zarr.json of an array as the stage registry declares it (`spec`, the building's view count,
    dims and views per shard): made by zarr itself, in memory, once per shard shape (cached), with
    the building's view count put in."""
    compressors = chunk_compressors()
    used = tuple(sorted((t, int(dims[t])) for t in spec.tail if isinstance(t, str)))
    per = min(views_per_shard, n_views)
    template = _declared_template(spec, used, per, stage, repr(compressors), compressors)
    docs = [dict(doc, shape=[n_views] + doc["shape"][1:]) for doc in (template.doc, *template.legacy)]
    kwargs = dict(template.kwargs, shape=(n_views,) + tuple(template.kwargs["shape"][1:]))
    return DeclaredArray(docs[0], kwargs, tuple(docs[1:]))


@functools.lru_cache(maxsize=256)
def _declared_template(spec: ArraySpec, dims: tuple, per: int, stage: str | None, _key: str,
                       compressors: tuple) -> DeclaredArray:
    """declared_array of `per` views (one shard); _key: the compressors' repr (the cache key)."""
    shape = spec.shape(per, dict(dims))
    lead = 2 if spec.per_camera else 1
    kwargs = dict(shape=shape, dtype=spec.dtype, chunks=(1,) * lead + shape[lead:],
                  shards=(per,) + shape[1:lead] + shape[lead:], fill_value=spec.fill,
                  dimension_names=(("view", "camera") if spec.per_camera else ("view",))
                  + tuple(str(t) if isinstance(t, str) else f"c{i}" for i, t in enumerate(spec.tail)),
                  attributes={"doc": spec.doc, **({"stage": stage} if stage else {})})
    docs = [_metadata_bytes(dict(kwargs, compressors=c)) for c in (compressors, compressors[:-1])]
    return DeclaredArray(json.loads(docs[0]), dict(kwargs, compressors=compressors), (json.loads(docs[1]),))


def _metadata_bytes(kwargs: dict) -> bytes:
    from zarr.core.buffer import default_buffer_prototype
    from zarr.storage import MemoryStore

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = zarr.create_array(MemoryStore(), zarr_format=3, **kwargs)
    return a.metadata.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()


def array_problem(data: bytes | None, declared: DeclaredArray, path: str) -> str | None:
    """What differs between an array's stored zarr.json (`data`; None: absent, not judged here) and
    its declaration: the first field that does (dtype, shape, chunk or shard grid, codecs ...), or
    that it is no JSON object. None: as declared (or as an older v360 wrote it)."""
    rel = f"{path}/zarr.json"
    try:
        doc = _doc(data)
    except ValueError as e:
        return f"{rel} (array {path.rsplit('/', 1)[-1]}'s metadata) is not valid JSON ({str(e)[:120]})"
    if doc is None:
        return None
    got = _compared(doc)
    if got["stage"] is None:  # arrays made without a stage name (test stores): the reader asks the registry
        got["stage"] = _compared(declared.doc)["stage"]
    if any(got == _compared(d) for d in (declared.doc, *declared.legacy)):
        return None
    want = _compared(declared.doc)
    key = next(k for k in want if got[k] != want[k])
    words = {"data_type": "dtype", "chunk_grid": "chunk and shard grid", "codecs": "codecs (shards, chunk codecs)"}
    shown = lambda v: (json.dumps(v, sort_keys=True)[:160])  # noqa: E731
    return (f"{rel} (array {path.rsplit('/', 1)[-1]}'s metadata) is not what its stage declares: "
            f"{words.get(key, key)} is {shown(got[key])}, declared {shown(want[key])}")


def metadata_problems(files: Files, group: str, declarations, n_views: int, dims: dict,
                      views_per_shard: int) -> dict[str, str]:
    """{array: what is wrong with its zarr.json} of one building, each array judged against its
    declaration (`declarations`: (stage name, ArraySpec) pairs: `registry_declarations`, or the
    product's as shipped, `shipped_declarations`; absent arrays are not judged here:
    state.output_problems names those a marker vouches for). dims: {"H", "W", ...}; a symbol it lacks
    (the reader and --verify know no config) is taken from the stored shape."""
    out = {}
    for stage, spec in declarations:
        path = f"{group}/{spec.name}"
        try:
            data = files.read_bytes(f"{path}/zarr.json")
        except StoreLinkError as e:
            out[spec.name] = str(e)
            continue
        if data is None:
            continue
        known = dict(dims)
        lead = 2 if spec.per_camera else 1
        try:
            shape = (_doc(data) or {}).get("shape")
            for i, t in enumerate(spec.tail):
                if isinstance(t, str) and t not in known and isinstance(shape, list) and len(shape) > lead + i:
                    known[t] = int(shape[lead + i])
        except (ValueError, TypeError):
            pass  # not JSON: array_problem says so
        try:
            declared = declared_array(spec, n_views, known, views_per_shard, stage)
        except (KeyError, ValueError, TypeError) as e:  # a dim unknown or absurd: nothing to compare with
            out[spec.name] = f"{path}/zarr.json: its declared shape cannot be worked out ({type(e).__name__}: {e})"
            continue
        problem = array_problem(data, declared, path)
        if problem is not None:
            out[spec.name] = problem
    return out


def registry_declarations(registry) -> list[tuple[str, ArraySpec]]:
    """(stage name, ArraySpec) of every array a shard stage of `registry` writes."""
    return [(stage.name, spec) for stage in registry.stages if stage.scope == "shard" for spec in stage.outputs]


@functools.lru_cache(maxsize=1)
def shipped_declarations() -> tuple[tuple[str, ArraySpec], ...]:
    """The product registry's declarations as shipped in manifests/arrays.json (written by
    `python -m v360.pipeline.docs`, checked against the registry by tests/test_read_side_links.py):
    the reader judges arrays without importing the stages (the render's would bring Blender's worker)."""
    import importlib.resources

    text = (importlib.resources.files("v360.manifests") / "arrays.json").read_text(encoding="utf-8")
    return tuple((d["stage"], ArraySpec(d["name"], d["dtype"], tuple(d["tail"]), d["fill"], d["doc"], d["per_camera"]))
                 for d in json.loads(text)["arrays"])


def _other_grid(data: bytes, declared: DeclaredArray) -> bool:
    """Whether a stored zarr.json (valid JSON) declares another shape or chunk/shard grid: the array is
    then another one (e.g. more views), created anew, not repaired."""
    try:
        doc = _doc(data)
    except ValueError:
        return False
    return doc.get("shape") != declared.doc["shape"] or _shard_shape(doc) != _shard_shape(declared.doc)


def _shard_shape(doc: dict):
    grid = doc.get("chunk_grid")
    outer = grid.get("configuration", {}).get("chunk_shape") if isinstance(grid, dict) else None
    inner = [c.get("configuration", {}).get("chunk_shape") for c in doc.get("codecs") or []
             if isinstance(c, dict) and c.get("name") == "sharding_indexed"]
    return outer, inner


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
                     views_per_shard: int, stage: str | None = None) -> bool:
        """Make the array's zarr.json the one `spec` declares (`declared_array`). Missing, or of
        another shape or chunk/shard grid: (re)created, empty; returns True (its stage's markers are
        then void). Otherwise damaged (not JSON; another dtype, codecs, fill value ...: `array_problem`):
        only its zarr.json is written again, and each task of `stage` whose shards are not what its
        marker recorded (sha256) loses its marker, so the build redoes it. Never through a link.
        stage: the stage writing it, kept in the array's attrs (the reader's completeness check)."""
        path = f"{self.group_path(source, building_id)}/{spec.name}"
        self.files.refuse_link(f"{path}/zarr.json")
        declared = declared_array(spec, n_views, dims, views_per_shard, stage)
        stored = self.files.read_bytes(f"{path}/zarr.json")
        problem = array_problem(stored, declared, path)
        if stored is not None and problem is None:
            return False
        if stored is not None and not _other_grid(stored, declared):
            self.files.write_bytes(f"{path}/zarr.json", declared.data)
            if stage is not None:
                self._drop_unverified_markers(stage, source, building_id)
            return False
        g = self.building_group(source, building_id)
        g.create_array(spec.name, overwrite=True, **declared.kwargs)
        return True

    def _drop_unverified_markers(self, stage: str, source: str, building_id: str) -> None:
        """Delete the markers of `stage` whose shards differ from what they recorded (after its array's
        metadata was rewritten: the data under it is checked before it is trusted again)."""
        for k in state.shards_with_marker(self.files, stage, source, building_id):
            m = self.read_marker(stage, source, building_id, k)
            if isinstance(m, dict) and state.output_problems(self.files, m, quick=False):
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

    def read_region(self, source: str, building_id: str, name: str, views: range, array=None) -> np.ndarray:
        """The views `views` of an array (`array`: that zarr array, already open)."""
        a = self.array(source, building_id, name) if array is None else array
        whole, rel = self._whole_shards(a, views), self.shard_rel(source, building_id, name, views.start, a)
        try:
            if whole is None:
                return a[views.start:views.stop]
            fmt, first, n = whole
            parts = []
            for k in range(first, first + n):
                rel = self.shard_rel(source, building_id, name, k * fmt.shard_shape[0], a)
                parts.append(decode_shard(fmt, self.files.read_bytes(rel), fmt.views_in(k)))
            return np.concatenate(parts) if n > 1 else parts[0]
        except Exception as e:  # noqa: BLE001 - a checksum, zstd or shard-index failure: which file, which views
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

    def shard_records(self, source: str, building_id: str, name: str, views: range) -> list[dict]:
        """What a task wrote to one array, read back after the write: per shard object its path,
        size and sha256 (size None: no object, i.e. every chunk was the fill value), and whether its
        chunks carry a crc32c. Kept in the task's completion marker (state.check_outputs)."""
        a = self.array(source, building_id, name)
        out = []
        for start in range(views.start, views.stop, a.shards[0]):
            rel = self.shard_rel(source, building_id, name, start)
            data = self.files.read_bytes(rel)
            out.append({"path": rel, "size": None if data is None else len(data),
                        "sha256": None if data is None else hashlib.sha256(data).hexdigest()})
        return out

    # ---- markers ----------------------------------------------------------------------------
    marker_rel = staticmethod(state.marker_rel)

    def read_marker(self, stage, source, building_id, shard) -> dict | None:
        return self.files.read_json(self.marker_rel(stage, source, building_id, shard))

    def write_marker(self, stage, source, building_id, shard, marker: dict) -> bytes:
        """Write a completion marker (last, atomically); returns its bytes."""
        return self.files.write_json(self.marker_rel(stage, source, building_id, shard), marker)

    def delete_marker(self, stage, source, building_id, shard) -> None:
        self.files.delete(self.marker_rel(stage, source, building_id, shard))

    failure_rel = staticmethod(state.failure_rel)

    def read_failure(self, stage, source, building_id, shard) -> dict | None:
        return self.files.read_json(self.failure_rel(stage, source, building_id, shard))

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

    def stage_markers(self, stage: str, source: str, building_id: str) -> list[dict]:
        """All completion markers (not failures) of one stage of one building."""
        rel = state.stage_marker_dir(stage, source, building_id)
        out = []
        for name in self.files.list_json(rel):
            if state.is_failure_record(name):
                continue
            m = self.files.read_json(f"{rel}/{name}")
            if m is not None:
                out.append(m)
        return out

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

    def __init__(self, store: Store, prefixes: set[str], files: dict[str, dict | None], output_files=None):
        self.store, self.prefixes, self.files, self.output_files = store, prefixes, files, output_files or store.files
        self.location = store.location

    def _get(self, rel: str) -> dict | None:
        if rel in self.files:
            return self.files[rel]
        if any(rel.startswith(p) for p in self.prefixes):
            return None
        return self.store.files.read_json(rel)

    def read_marker(self, stage, source, building_id, shard) -> dict | None:
        return self._get(state.marker_rel(stage, source, building_id, shard))

    def read_failure(self, stage, source, building_id, shard) -> dict | None:
        return self._get(state.failure_rel(stage, source, building_id, shard))
