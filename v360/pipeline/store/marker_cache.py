"""Reading every marker file of many buildings at once, with a per-building cache on object stores.

Planning and --status read every completion marker and failure record of the buildings they judge
(Store.marker_snapshot). Locally that is one folder walk and fast reads. On an object store each file
is one GET (~13 ms on the moto server the tests use), while the listing of a building's marker folder,
taken anyway, gives each object's ETag. So each building has a cache object,
`_v360/marker-cache/<source>/<building_id>.json` (`_v360/marker-cache/_dataset.json` for the
dataset-scope tasks): {"version": 1, "files": {marker path: its text as last read}}, one GET.

A listed file is taken from the cache only when the MD5 of its cached text equals the ETag the listing
gives for it now (S3's ETag of an object written in one PUT, as v360 writes markers). Every other file
(new, rewritten, an ETag that is not a plain MD5: multipart or KMS-encrypted uploads) is read from the
store as before; a file no longer listed is absent whatever the cache holds. The cache is thus only a
hint checked on every use: it needs no lock (two writers at once leave one writer's valid entries), a
corrupt cache object counts as empty and is rewritten, and a cache that cannot be written (read-only
credentials) is left as it is, silently. Local stores and fsspec stores whose listing gives no ETag
use no cache. Task states are judged from what this returns, in state.py, as before.

The build also leaves one **building index** per building on an object store,
`_v360/building-index/<source>/<building_id>.json` (`_dataset.json` for the dataset tasks):
{"version": 1, "markers": {marker path: {"key": its task key, "md5": MD5 of its text, "text": it}}},
written by the driver when the building's last task of the run settles (`write_building_index`, from
the texts the tasks returned; entries of markers the run did not rewrite are kept from the previous
index). It is what the build wrote, not a reader's cache: readers never write it, and a store whose
marker caches were never written or were deleted (read-only credentials, a fresh reader) still
plans from one GET a building. It is trusted exactly as the cache: an entry counts only where its
MD5 equals the listed ETag (and the MD5 of its text). A snapshot takes each listed file from the
index, else from the cache, else reads it; the cache then holds only what the index does not. A
store without index objects (an older v360, a local store) is read as before.

The damage check of the same judgement asks the size of every output a done marker records (the
building's and each array's zarr.json, each shard object): one HEAD each on an object store. There,
`output_files` answers them from one listing of each building's group instead (ListedSizes).
Listings of different folders run on a few threads.
"""
from __future__ import annotations

import hashlib
import json
import posixpath

from v360.pipeline.io.files import Unparsable, is_state_json, parse_state_json
from v360.pipeline.state.state import MARKERS, STATE_DIR

CACHE_DIR = f"{STATE_DIR}/marker-cache"
CACHE_VERSION = 1
INDEX_DIR = f"{STATE_DIR}/building-index"
INDEX_VERSION = 1


def cache_rel(prefix: str) -> str:
    """The cache object of a marker folder: _v360/markers/<a>/<b> -> _v360/marker-cache/<a>/<b>.json."""
    return f"{CACHE_DIR}/{prefix.strip('/')[len(MARKERS) + 1:]}.json"


def index_rel(prefix: str) -> str:
    """The building index of a marker folder: _v360/markers/<a>/<b> -> _v360/building-index/<a>/<b>.json."""
    return f"{INDEX_DIR}/{prefix.strip('/')[len(MARKERS) + 1:]}.json"


def read_marker_files(files, prefixes: list[str]) -> dict:
    """{path: its JSON value (any type: state.py validates it), Unparsable for a torn or foreign file,
    None for one gone since the listing} of every *.json file (temp files left out) anywhere under
    each of `prefixes` (marker folders, relative to the store root)."""
    if files.local:
        listed: list[str] = []
        for prefix in prefixes:
            listed += files.list_tree_json(prefix)
        return files.read_many_json(listed)
    tags = _listed_tags_each(files, prefixes)  # {prefix: {path: ETag or None}}
    cached_prefixes = [p for p, t in tags.items() if any(t.values())]
    indexes = _read_indexes(files, cached_prefixes)
    texts: dict = {}  # path -> the text judged; None where gone, Unparsable where not text
    indexed: set[str] = set()  # paths the building index gave as listed
    for prefix, listed_tags in tags.items():
        index = indexes.get(prefix) or {}
        for rel, tag in listed_tags.items():
            text = (index.get(rel) or {}).get("text")
            if tag is not None and text is not None and _md5(text) == tag:
                texts[rel] = text
                indexed.add(rel)
    # the caches only of folders the index did not cover (after a build: none, and no GET of a cache)
    caches = _read_caches(files, [p for p in cached_prefixes if any(r not in indexed for r in tags[p])])
    fetch = []
    for prefix, listed_tags in tags.items():
        cached = caches.get(prefix) or {}
        for rel, tag in listed_tags.items():
            if rel in indexed:
                continue
            text = cached.get(rel)
            if tag is not None and text is not None and _md5(text) == tag:
                texts[rel] = text
            else:
                fetch.append(rel)
    texts.update(_read_texts(files, fetch))
    _write_caches(files, {p: {rel: texts[rel] for rel, tag in tags[p].items()  # the files read just as listed
                              if rel not in indexed and isinstance(texts.get(rel), str) and tag is not None
                              and _md5(texts[rel]) == tag}
                          for p in cached_prefixes}, caches)
    return {rel: _parse(text) for rel, text in texts.items()}


def write_building_index(files, prefix: str, texts: dict[str, str]) -> bool:
    """Write the building index of the marker folder `prefix` (see the module docstring) with the
    marker texts `texts` ({path: text}, as the tasks of a run returned them) over the entries of its
    previous index (one GET, one PUT; no listing: every reader checks each entry against its own).
    False where it could not be written (read-only credentials: readers then read as before)."""
    if files.local:
        return False
    old = _read_indexes(files, [prefix]).get(prefix) or {}
    entries = dict(old)
    for rel, text in texts.items():
        if marker_prefix(rel) != prefix:
            raise ValueError(f"{rel} is not a marker of {prefix}")
        parsed = _parse(text)
        entries[rel] = {"key": parsed.get("key") if isinstance(parsed, dict) else None, "md5": _md5(text),
                        "text": text}
    try:
        files.fs.pipe_file(_full(files, index_rel(prefix)), json.dumps(
            {"version": INDEX_VERSION, "markers": entries}, sort_keys=True).encode())
    except Exception:  # noqa: BLE001 - the index saves reads; a build that ran is not failed by it
        return False
    return True


def remember_markers(files, texts: dict[str, str]) -> int:
    """After a build on an object store: put the marker texts the build's tasks wrote ({path: text},
    as each task returned it) into their buildings' cache objects, so the next plan or --status
    reads none of them again. Per building: one listing (the ETags now), one GET of the cache, one
    PUT. Only a text whose MD5 is the listed ETag is kept (a marker rewritten since, by another run,
    is not); the cache's other entries stay where they are still valid. Returns the entries written."""
    if files.local or not texts:
        return 0
    by_prefix: dict[str, dict[str, str]] = {}
    for rel, text in texts.items():
        by_prefix.setdefault(marker_prefix(rel), {})[rel] = text
    prefixes = sorted(by_prefix)
    tags = _listed_tags_each(files, prefixes)
    old = _read_caches(files, prefixes)
    entries, n = {}, 0
    for p in prefixes:
        listed = tags[p]
        kept = {rel: t for rel, t in (old.get(p) or {}).items() if listed.get(rel) and _md5(t) == listed[rel]}
        new = {rel: t for rel, t in by_prefix[p].items() if listed.get(rel) and _md5(t) == listed[rel]}
        entries[p] = {**kept, **new}
        n += len(new)
    _write_caches(files, entries, old)
    return n


def marker_prefix(rel: str) -> str:
    """The marker folder a cache object covers, of a marker path: _v360/markers/<source>/<building_id>
    (or _v360/markers/_dataset), as Store.marker_snapshot lists them."""
    parts = rel[len(MARKERS) + 1:].split("/")
    return f"{MARKERS}/{parts[0]}" if parts[0] == "_dataset" else f"{MARKERS}/{parts[0]}/{parts[1]}"


class ListedSizes:
    """Files-like `size`/`exists` of the objects under some folders of an object store, answered from
    one listing a folder (the damage check of planning and --status asks the size of every output
    shard and zarr.json of every done task: one HEAD each otherwise); any other path is asked of the
    store's files. A path under a listed folder that the listing lacks is absent."""

    def __init__(self, files, folders: list[str]):
        self.files, self.local = files, files.local
        self.under = tuple(f.strip("/") + "/" for f in folders)
        self.sizes: dict[str, int] = {}
        for found in _find_each(files, folders).values():
            self.sizes.update(_sizes(files, found))

    def size(self, rel: str) -> int | None:
        if rel in self.sizes:
            return self.sizes[rel]
        return None if rel.startswith(self.under) else self.files.size(rel)

    def exists(self, rel: str) -> bool:
        return self.size(rel) is not None

    def read_bytes(self, rel: str) -> bytes | None:
        return self.files.read_bytes(rel)


def output_files(files, folders: list[str]):
    """What the damage check asks sizes of: `files` itself on a local store (a stat is cheap), else a
    ListedSizes of `folders` (the buildings' groups)."""
    return files if files.local else ListedSizes(files, folders)


def _each(fn, items: list) -> list:
    """[fn(item) for item in items], run on a few threads (each call waits on the object store)."""
    from concurrent.futures import ThreadPoolExecutor

    if len(items) <= 1:
        return [fn(i) for i in items]
    with ThreadPoolExecutor(max_workers=min(8, len(items))) as pool:
        return list(pool.map(fn, items))


def _sizes(files, found: dict) -> dict[str, int]:
    base = files.base_path.rstrip("/") + "/"
    return {path[len(base):]: int(info["size"]) for path, info in found.items()
            if path.startswith(base) and isinstance(info, dict) and info.get("type", "file") == "file"
            and info.get("size") is not None}


LIST_PARENT_OVER = 8  # more folders than this: one listing of their common parent instead of one each


def _find_each(files, folders: list[str]) -> dict[str, dict]:
    """{folder: {full path: info}} of every object under each folder (relative to the store root),
    cached listings dropped first (_forget_listings). Up to LIST_PARENT_OVER folders: one (paged)
    listing each, on a few threads; more: one listing of their common parent, split by folder. The
    requests are the same on S3 (1,000 keys a page), but a server that scans the whole bucket per
    request (moto does) is asked once, not once a building (planning 25k tasks: 357 buildings)."""
    folders = [f.strip("/") for f in folders]
    if len(folders) <= LIST_PARENT_OVER:
        _forget_listings(files, folders)
        return dict(zip(folders, _each(lambda f: _find(files, f), folders)))
    parent = posixpath.commonpath(folders)  # "" when they share no folder: the store root
    _forget_listings(files, [parent] if parent else folders)
    found = _find(files, parent)
    base = files.base_path.rstrip("/") + "/"
    out: dict[str, dict] = {f: {} for f in folders}
    depths = sorted({f.count("/") + 1 for f in folders})
    for path, info in found.items():
        parts = path[len(base):].split("/") if path.startswith(base) else []
        for d in depths:  # the folder is the path's first d parts (folders are not nested in each other)
            key = "/".join(parts[:d])
            if len(parts) > d and key in out:
                out[key][path] = info
                break
    return out


def _find(files, folder: str) -> dict:
    try:
        found = files.fs.find(_full(files, folder) if folder else files.base_path, detail=True)
    except (FileNotFoundError, NotADirectoryError):
        return {}
    return found if isinstance(found, dict) else {}


def _md5(text: str) -> str:
    return hashlib.md5(text.encode("utf-8"), usedforsecurity=False).hexdigest()


def _parse(text):
    """A marker file's JSON value from its text; None (gone) and Unparsable (not text) pass through."""
    return text if text is None or isinstance(text, Unparsable) else parse_state_json(text)


def _full(files, rel: str) -> str:
    return f"{files.base_path.rstrip('/')}/{rel}"


def _forget_listings(files, prefixes: list[str]) -> None:
    """Drop the file system's cached listings of and under `prefixes`. s3fs keeps the listings a find
    made and never refreshes one it holds; its reads look sizes up there, so a file written since
    (by another process) would read as missing, and the listing below would not bring it back."""
    cache = getattr(files.fs, "dircache", None)
    if not cache:
        return
    under = tuple(_full(files, p).rstrip("/") + "/" for p in prefixes)
    for k in [k for k in cache if k.startswith(under) or k + "/" in under]:
        cache.pop(k, None)
    for p in prefixes:
        files.fs.invalidate_cache(_full(files, p))  # its parents' listings too


def _listed_tags_each(files, prefixes: list[str]) -> dict[str, dict[str, str | None]]:
    """{prefix: {path: the listing's ETag (quotes off, lower case) or None}} of the *.json files under
    each prefix (temp files left out, as Files.list_tree_json)."""
    base = files.base_path.rstrip("/") + "/"
    out = {}
    found_each = _find_each(files, prefixes)
    for prefix in prefixes:
        found = found_each[prefix.strip("/")]
        under = base + prefix.strip("/") + "/"
        tags = {}
        for path, info in sorted(found.items()):
            name = path.rsplit("/", 1)[-1]
            if path.startswith(under) and is_state_json(name):
                tag = info.get("ETag") if isinstance(info, dict) else None
                tags[path[len(base):]] = tag.strip('"').lower() if isinstance(tag, str) and tag.strip('"') else None
        out[prefix] = tags
    return out


def _read_texts(files, rels: list[str]) -> dict:
    """{rel: its text, None where it could not be read, Unparsable where it is not UTF-8 (damage,
    never cached)}."""
    blobs = files.read_many_bytes(rels)
    out: dict = dict.fromkeys(rels)
    for rel, data in blobs.items():
        try:
            out[rel] = data.decode("utf-8")
        except UnicodeDecodeError:
            out[rel] = parse_state_json(data)  # Unparsable, saying why
    return out


def _read_saved(files, prefixes: list[str], rel_of, version: int, field: str) -> dict[str, object]:
    """{prefix: the `field` of each saved object (building index or cache) of `version`}; None where
    the object is absent, unreadable or not ours."""
    blobs = files.read_many_bytes([rel_of(p) for p in prefixes])
    out: dict[str, object] = {}
    for prefix in prefixes:
        try:
            saved = json.loads(blobs[rel_of(prefix)].decode("utf-8"))
        except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
            out[prefix] = None
            continue
        out[prefix] = saved.get(field) if isinstance(saved, dict) and saved.get("version") == version else None
    return out


def _read_indexes(files, prefixes: list[str]) -> dict[str, dict[str, dict] | None]:
    """{prefix: {path: {"key", "md5", "text"}}} of each building index; None where it is absent,
    unreadable or not ours; malformed entries are left out."""
    return {prefix: None if not isinstance(entries, dict) else {
                rel: e for rel, e in entries.items()
                if isinstance(rel, str) and isinstance(e, dict) and isinstance(e.get("text"), str)}
            for prefix, entries in _read_saved(files, prefixes, index_rel, INDEX_VERSION, "markers").items()}


def _read_caches(files, prefixes: list[str]) -> dict[str, dict[str, str] | None]:
    """{prefix: {path: text}} of each cache object; None where it is absent, unreadable or not ours."""
    def ok(entries) -> bool:
        return isinstance(entries, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in entries.items())
    return {prefix: entries if ok(entries) else None
            for prefix, entries in _read_saved(files, prefixes, cache_rel, CACHE_VERSION, "files").items()}


def _write_caches(files, entries: dict[str, dict[str, str]], old: dict[str, dict[str, str] | None]) -> None:
    """Write the cache objects whose entries changed, one PUT each (concurrently); a failure to
    write (e.g. read-only credentials) is no error: the next snapshot reads those files again."""
    blobs = {_full(files, cache_rel(p)): json.dumps({"version": CACHE_VERSION, "files": e}, sort_keys=True).encode()
             for p, e in entries.items() if e != (old.get(p) or {})}  # no empty cache where the index served all
    if not blobs:
        return
    try:
        files.fs.pipe(blobs)
    except Exception:  # noqa: BLE001 - the cache is a hint: any failure to write it leaves it stale, never wrong
        pass
