"""The store's metadata files, judged: the root's and each building group's zarr.json (and the
building's attributes, as the reader takes them), and each array's zarr.json against the declaration
of the stage writing it (dtype, shape, chunk and shard grid, codecs, fill value: `declared_array`).

A mismatch or a file that is no JSON is damage: the reader serves none of that array, --status and
--verify name it, and the build writes it again from the declaration (Store.ensure_array), then
checks the shards under it against their markers. The product's declarations are shipped as
manifests/arrays.json (`shipped_declarations`), so the reader judges without importing any stage.
"""
from __future__ import annotations

import functools
import json
import warnings
from dataclasses import dataclass

import numpy as np
import zarr

from v360 import conventions
from v360.errors import DamagedDataError, StoreLinkError
from v360.framework.stage import ArraySpec
from v360.pipeline.io.files import Files
from v360.pipeline.state import state

MAX_VIEWS, MAX_HEIGHT = 1_000_000, 65_536  # a building attribute beyond these is damage, not an allocation


def chunk_compressors() -> tuple:
    """The bytes-to-bytes codecs of every chunk: zstd (zarr's default), then zarr's own crc32c, so a
    changed bit in a chunk fails its read instead of changing values (the shard index of a sharded
    array carries its own crc32c)."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return (ZstdCodec(level=0), Crc32cCodec())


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
                   stage: str | None = None, compressors: tuple | None = None) -> DeclaredArray:
    """The zarr.json of an array as the stage registry declares it (`spec`, the building's view count,
    dims and views per shard): made by zarr itself, in memory, once per shard shape (cached), with
    the building's view count put in."""
    compressors = chunk_compressors() if compressors is None else compressors  # (Store.ensure_array: its own)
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
    return [(stage.name, spec) for stage in registry.stages if not stage.per_dataset for spec in stage.outputs]


@functools.lru_cache(maxsize=1)
def shipped_declarations() -> tuple[tuple[str, ArraySpec], ...]:
    """The product registry's declarations as shipped in manifests/arrays.json (written by
    `python -m v360.docs`, checked against the registry by tests/test_read_side_links.py):
    the reader judges arrays without importing the stages (the render's would bring Blender's worker)."""
    import importlib.resources

    text = (importlib.resources.files("v360.manifests") / "arrays.json").read_text(encoding="utf-8")
    return tuple((d["stage"], ArraySpec(d["name"], d["dtype"], tuple(d["tail"]), d["fill"], d["doc"], d["per_camera"]))
                 for d in json.loads(text)["arrays"])


def other_grid(data: bytes, declared: DeclaredArray) -> bool:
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


def building_fields(attrs: dict, where: str) -> dict:
    """The reader's building metadata from a group's attributes, each checked for type and range
    (DamagedDataError naming the attribute and `where`: never a MemoryError from an absurd view count)."""
    a = attrs

    def number(key, default, lo, hi, kind=int):
        v = a.get(key, default)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and (kind is float or float(v).is_integer())
        if not ok or not lo <= v <= hi:
            raise DamagedDataError(f"{where}: attribute {key} = {str(v)[:80]!r} is not "
                                   f"{'a number' if kind is float else 'an integer'} in [{lo}, {hi}]")
        return kind(v)

    def rows(key, default, n):
        v = a.get(key) or default
        arr = np.asarray(v, np.float64) if isinstance(v, (list, tuple)) else None
        if arr is None or arr.shape != (n, 3) or not np.isfinite(arr).all():
            raise DamagedDataError(f"{where}: attribute {key} is not {n} x 3 finite numbers")
        return arr

    try:
        xyz = a.get("scan_xyz") or []
        n = number("n_views", len(xyz) if isinstance(xyz, list) else -1, 0, MAX_VIEWS)
        baseline = number("baseline_m", conventions.DEFAULT_BASELINE_M, 0.0, 10.0, float)
        h = number("height", 0, 0, MAX_HEIGHT)
        out = {"n_views": n, "scan_xyz": rows("scan_xyz", [], n) if "scan_xyz" in a else np.zeros((0, 3)),
               "baseline_m": baseline, "rig_offsets": rows("rig_offsets", conventions.rig_offsets(baseline).tolist(), 4),
               "height": h, "width": number("width", 2 * h, 0, 2 * MAX_HEIGHT),
               "views_per_shard": number("views_per_shard", max(n, 1), 1, MAX_VIEWS)}
        names = a.get("scan_names") or [f"view {i}" for i in range(n)]
        if not isinstance(names, list) or len(names) != n:
            raise DamagedDataError(f"{where}: attribute scan_names is not a list of {n} names")
        cameras = a.get("cameras") or list(conventions.CAMERAS)
        if not isinstance(cameras, list) or len(cameras) != 4 or not all(isinstance(c, str) for c in cameras):
            raise DamagedDataError(f"{where}: attribute cameras is not a list of 4 camera names")
    except (TypeError, ValueError) as e:
        raise DamagedDataError(f"{where}: attributes of the wrong type ({type(e).__name__}: {e})") from None
    space = a.get("label_space")
    return dict(out, scan_names=tuple(names), cameras=tuple(cameras),
                label_space=space if isinstance(space, str) else None)


def building_groups(files: Files, root, meta_type) -> tuple[dict, dict[str, str], list[str]]:
    """({building: meta_type(source=, building_id=, attrs=, **building_fields)}, {building: why it is damaged},
    [buildings with completion markers but no zarr.json]) of a store: listed folder by folder, never
    through a link (a link is named as damage), a zarr.json that is no group's and attributes that
    building_fields refuses named too."""
    found, damaged = {}, {}
    for source in files.list_dirs(""):
        if source == state.STATE_DIR:
            continue
        try:
            if not files.exists(f"{source}/zarr.json"):
                continue  # not a zarr group: nothing of v360's
            bids = files.list_dirs(source)
        except StoreLinkError as e:
            damaged[f"{source}/*"] = str(e)
            continue
        for bid in bids:
            name = f"{source}/{bid}"
            try:
                data = files.read_bytes(f"{name}/zarr.json")
                problem = group_problem(data, f"{name}/zarr.json")
                if problem is not None:
                    raise DamagedDataError(problem)
                if data is not None:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        attrs = dict(root[name].attrs)
                    found[name] = meta_type(source=source, building_id=bid, attrs=attrs,
                                            **building_fields(attrs, f"{name}/zarr.json"))
            except DamagedDataError as e:  # a link (StoreLinkError), the group's metadata or attributes
                damaged[name] = str(e)
    missing = [f"{s}/{b}" for s, b in state.buildings_with_markers(files)
               if f"{s}/{b}" not in found and f"{s}/{b}" not in damaged]
    return found, damaged, missing


def array_handles(root, files: Files, group: str, declarations, n_views: int, dims: dict,
                  views_per_shard: int) -> tuple[dict, dict[str, str]]:
    """({array: zarr.Array} of a building's arrays whose zarr.json is as declared, {array: what is
    wrong with the others'}) (`metadata_problems`; an undeclared array only has to open)."""
    bad = metadata_problems(files, group, declarations, n_views, dims, views_per_shard)
    handles = {}
    for name in files.list_dirs(group):
        if name in bad:
            continue
        try:
            if not files.exists(f"{group}/{name}/zarr.json"):
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                a = root[f"{group}/{name}"]
        except StoreLinkError as e:
            bad[name] = str(e)
            continue
        except Exception as e:  # noqa: BLE001 - not JSON, or not an array's metadata
            bad[name] = f"{group}/{name}/zarr.json (array {name}'s metadata) cannot be read ({type(e).__name__})"
            continue
        if hasattr(a, "shape"):
            handles[name] = a
    return handles, bad
