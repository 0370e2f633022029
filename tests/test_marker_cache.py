"""The marker cache of object stores (pipeline/store/marker_cache.py), on a moto S3 server: a snapshot read
through the cache equals the markers read one by one and GETs no marker the cache holds as listed;
every change since the cache was written (a marker rewritten, added or deleted, a cache object
corrupted or edited) is seen; a cache that cannot be written is no error; local stores have none.
The building index a build leaves (one object a building) is trusted the same way."""
from __future__ import annotations

import json
import re
import shutil

import pytest

from helpers.moto_s3 import moto_s3
from v360.pipeline.cli import build as cli
from v360.pipeline.store.marker_cache import CACHE_DIR, INDEX_DIR, write_building_index
from v360.pipeline.state.state import Marker, output_problems
from v360.pipeline.store.store import Store

s3fs = pytest.importorskip("s3fs")
pytest.importorskip("moto")

CHAIN = "helpers.driver_stages:chain_registry"
BUCKET = "v360-marker-cache-test"
BUILDINGS = [("synthetic", "b0-v8"), ("synthetic", "b1-v4")]
B0 = "_v360/markers/synthetic/b0-v8"


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """An s3fs file system on a moto server; the AWS_* variables point every other s3fs at it."""
    with moto_s3(tmp_path_factory.mktemp("moto"), BUCKET) as fs:
        yield fs


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A finished local store of two buildings (the no-op chain stages: 3 shards, 7 stages each)."""
    work = tmp_path_factory.mktemp("built")
    lst = work / "list.txt"
    lst.write_text("".join(f"{s}/{b}\n" for s, b in BUILDINGS))
    out = work / "s.zarr"
    assert cli.build_main(["--buildings", str(lst), "--out", str(out), "--workers", "0", "--quiet", "--registry",
                           CHAIN, "--report", str(work / "rep"), "--set", "pipeline.views_per_shard=4"]) == 0
    return out


@pytest.fixture(params=["per-folder", "parent"])
def listing(request, monkeypatch):
    """Both ways of listing: one listing per folder, and one of their common parent (what many
    buildings get, marker_cache.LIST_PARENT_OVER)."""
    from v360.pipeline.store import marker_cache

    monkeypatch.setattr(marker_cache, "LIST_PARENT_OVER", 8 if request.param == "per-folder" else 0)
    return request.param


@pytest.fixture
def store(s3, built, request):
    """(Store on a fresh copy of `built` in the bucket, its root path in the bucket)."""
    root = f"{BUCKET}/{re.sub(r'[^A-Za-z0-9_-]', '-', request.node.name)}.zarr"  # no glob characters
    s3.put(str(built), root, recursive=True)
    return Store(f"s3://{root}", create=False), root


def _truth(store) -> dict:
    """Every marker file of BUILDINGS and the dataset tasks, read one by one."""
    rels = [r for s, b in BUILDINGS for r in store.files.list_tree_json(f"_v360/markers/{s}/{b}")]
    rels += store.files.list_tree_json("_v360/markers/_dataset")
    return {r: store.files.read_json(r) for r in rels}


def _cache(s3, root: str, name: str):
    return json.loads(s3.cat_file(f"{root}/{CACHE_DIR}/{name}.json"))


def _index(s3, root: str, name: str):
    return json.loads(s3.cat_file(f"{root}/{INDEX_DIR}/{name}.json"))


def _count_marker_gets(monkeypatch, store) -> list:
    """The marker files the store's file system reads from now on (concurrent reads go through cat)."""
    got: list = []
    real = store.files.fs.cat

    def counting(paths, *a, **k):
        got.extend(p for p in ([paths] if isinstance(paths, str) else paths) if "/_v360/markers/" in p)
        return real(paths, *a, **k)

    monkeypatch.setattr(store.files.fs, "cat", counting)
    return got


@pytest.mark.usefixtures("listing")
def test_cached_snapshot_equals_uncached_and_reads_no_unchanged_marker(store, s3, monkeypatch):
    st, root = store
    truth = _truth(st)
    assert len(truth) == 7 * 3 + 1 and all(v is not None for v in truth.values())
    cold = st.marker_snapshot(BUILDINGS)
    assert cold.files == truth
    cached = _cache(s3, root, "synthetic/b0-v8")["files"]
    assert sorted(cached) == sorted(r for r in truth if r.startswith(B0 + "/"))
    assert sorted(_cache(s3, root, "_dataset")["files"]) == ["_v360/markers/_dataset/report.json"]
    gets = _count_marker_gets(monkeypatch, st)
    warm = st.marker_snapshot(BUILDINGS)
    assert warm.files == truth and gets == []
    for args in [("crf", "synthetic", "b0-v8", 1), ("render", "synthetic", "b1-v4", 0), ("report", None, None, None)]:
        assert warm.read_marker(*args) == st.read_marker(*args) is not None, args


@pytest.mark.usefixtures("listing")
def test_marker_rewritten_or_added_after_caching_is_read_again(store, s3, monkeypatch):
    st, root = store
    st.marker_snapshot(BUILDINGS)  # the cache holds every marker now
    rel = f"{B0}/crf/shard-00001.json"
    marker = st.files.read_json(rel)
    marker["key"] = "rewritten-" + str(marker.get("key"))
    s3.pipe_file(f"{root}/{rel}", json.dumps(marker).encode())
    s3.pipe_file(f"{root}/{B0}/crf/shard-00000.failed.json", b'{"error": "new"}')
    gets = _count_marker_gets(monkeypatch, st)
    snap = st.marker_snapshot(BUILDINGS)
    assert snap.read_marker("crf", "synthetic", "b0-v8", 1) == Marker.from_json(marker)
    assert snap.read_failure("crf", "synthetic", "b0-v8", 0) == {"error": "new"}
    assert snap.files == _truth(st)
    read = sorted("_v360/markers/" + p.split("/_v360/markers/", 1)[1] for p in gets)
    assert read == [f"{B0}/crf/shard-00000.failed.json", rel]  # only the changed files were read
    assert _cache(s3, root, "synthetic/b0-v8")["files"][rel] == json.dumps(marker)


@pytest.mark.usefixtures("listing")
def test_marker_deleted_after_caching_is_missing(store, s3):
    st, root = store
    st.marker_snapshot(BUILDINGS)
    s3.rm_file(f"{root}/{B0}/matte_labels/shard-00000.json")
    s3.rm_file(f"{root}/_v360/markers/_dataset/report.json")
    snap = st.marker_snapshot(BUILDINGS)
    assert snap.read_marker("matte_labels", "synthetic", "b0-v8", 0) is None
    assert snap.read_marker("report", None, None, None) is None
    assert snap.read_marker("matte_labels", "synthetic", "b0-v8", 1) is not None
    assert snap.files == _truth(st)


def test_corrupt_or_edited_cache_is_ignored_and_rewritten(store, s3):
    st, root = store
    st.marker_snapshot(BUILDINGS)
    truth = _truth(st)
    s3.pipe_file(f"{root}/{CACHE_DIR}/synthetic/b0-v8.json", b"{torn")
    edited = _cache(s3, root, "synthetic/b1-v4")
    forged = "_v360/markers/synthetic/b1-v4/crf/shard-00000.json"
    edited["files"][forged] = json.dumps({"key": "forged"})
    s3.pipe_file(f"{root}/{CACHE_DIR}/synthetic/b1-v4.json", json.dumps(edited).encode())
    snap = st.marker_snapshot(BUILDINGS)
    assert snap.files == truth
    assert snap.read_marker("crf", "synthetic", "b1-v4", 0) == Marker.from_json(truth[forged])
    assert truth[forged] != {"key": "forged"}
    assert sorted(_cache(s3, root, "synthetic/b0-v8")["files"]) == sorted(r for r in truth if r.startswith(B0 + "/"))
    assert json.loads(_cache(s3, root, "synthetic/b1-v4")["files"][forged]) == truth[forged]


def test_cache_that_cannot_be_written_is_no_error(store, s3, monkeypatch):
    st, root = store

    def read_only(*a, **k):
        raise PermissionError("Access Denied")  # what s3fs raises for a PUT the credentials may not make

    monkeypatch.setattr(st.files.fs, "pipe", read_only)
    for _ in range(2):
        assert st.marker_snapshot(BUILDINGS).files == _truth(st)
    assert not s3.exists(f"{root}/{CACHE_DIR}")


def test_local_store_has_no_marker_cache(built, tmp_path):
    copy = tmp_path / "s.zarr"
    shutil.copytree(built, copy)
    st = Store(str(copy), create=False)
    assert st.marker_snapshot(BUILDINGS).files == _truth(st)
    assert not (copy / CACHE_DIR).exists()


@pytest.mark.usefixtures("listing")
def test_output_sizes_come_from_the_listing_and_see_a_deleted_output(store, s3, monkeypatch):
    st, root = store
    group_json = "synthetic/b0-v8/zarr.json"
    marker = st.read_marker("crf", "synthetic", "b0-v8", 0)
    heads: list = []
    real = st.files.size
    monkeypatch.setattr(st.files, "size", lambda rel: heads.append(rel) or real(rel))
    snap = st.marker_snapshot(BUILDINGS)
    assert snap.output_files.size(group_json) == len(s3.cat_file(f"{root}/{group_json}"))
    assert output_problems(snap.output_files, marker) == [] and heads == []  # nothing asked one by one
    assert snap.output_files.size("synthetic/b0-v8/none/zarr.json") is None and heads == []
    assert snap.output_files.size("zarr.json") is not None and heads == ["zarr.json"]  # not listed: asked
    s3.rm_file(f"{root}/{group_json}")
    snap = st.marker_snapshot(BUILDINGS)
    assert output_problems(snap.output_files, marker) == [
        "synthetic/b0-v8/zarr.json (the building group's metadata) is missing"]


@pytest.mark.parametrize("workers", [0, 1])
def test_build_leaves_every_marker_it_wrote_in_the_cache(s3, tmp_path, monkeypatch, workers):
    """A build on an object store puts the markers its tasks wrote into the marker cache (inline, and
    on dask: fused chains and single tasks), so the first snapshot after it GETs no marker; a marker
    changed after the build is still read again."""
    lst = tmp_path / "list.txt"
    lst.write_text("".join(f"{s}/{b}\n" for s, b in BUILDINGS))
    root = f"{BUCKET}/built-by-{workers}.zarr"
    assert cli.build_main(["--buildings", str(lst), "--out", f"s3://{root}", "--workers", str(workers), "--quiet",
                           "--registry", CHAIN, "--report", str(tmp_path / "rep"),
                           "--set", "pipeline.views_per_shard=4"]) == 0
    st = Store(f"s3://{root}", create=False)
    truth = _truth(st)
    assert len(truth) == 7 * 3 + 1
    index = _index(s3, root, "synthetic/b0-v8")["markers"]  # the build's building index holds them
    assert sorted(index) == sorted(r for r in truth if r.startswith(B0 + "/"))
    assert all(json.loads(e["text"]) == truth[r] and e["key"] == truth[r]["key"] for r, e in index.items())
    assert sorted(_index(s3, root, "_dataset")["markers"]) == ["_v360/markers/_dataset/report.json"]
    assert not s3.exists(f"{root}/{CACHE_DIR}")  # nothing left for the end-of-build cache refresh
    gets = _count_marker_gets(monkeypatch, st)
    assert st.marker_snapshot(BUILDINGS).files == truth and gets == []
    assert not s3.exists(f"{root}/{CACHE_DIR}")  # what the index served is not copied into a cache
    rel = f"{B0}/crf/shard-00001.json"
    changed = {**truth[rel], "key": "changed"}
    s3.pipe_file(f"{root}/{rel}", json.dumps(changed).encode())
    assert st.marker_snapshot(BUILDINGS).files[rel] == changed and gets == [f"{root}/{rel}"]


def _write_indexes(st, truth: dict) -> None:
    by: dict = {}
    for rel in truth:
        parts = rel.split("/")
        by.setdefault("/".join(parts[:3] if parts[2] == "_dataset" else parts[:4]), {})[rel] = \
            st.files.read_bytes(rel).decode()
    for prefix, texts in by.items():
        assert write_building_index(st.files, prefix, texts)


@pytest.mark.usefixtures("listing")
def test_building_index_serves_the_listed_markers_and_nothing_changed_since(store, s3, monkeypatch):
    """With building indexes and no cache (a fresh reader of a store a build left): one snapshot reads
    no marker and writes no cache; a marker rewritten, added or deleted since is seen; a torn or
    foreign index counts as none (read as today); a rewritten building's index keeps its other entries."""
    st, root = store
    truth = _truth(st)
    _write_indexes(st, truth)
    gets = _count_marker_gets(monkeypatch, st)
    assert st.marker_snapshot(BUILDINGS).files == truth and gets == []
    assert not s3.exists(f"{root}/{CACHE_DIR}")
    rel = f"{B0}/crf/shard-00001.json"
    changed = {**truth[rel], "key": "rewritten"}
    s3.pipe_file(f"{root}/{rel}", json.dumps(changed).encode())
    s3.pipe_file(f"{root}/{B0}/crf/shard-00000.failed.json", b'{"error": "new"}')
    s3.rm_file(f"{root}/{B0}/matte_labels/shard-00000.json")
    snap = st.marker_snapshot(BUILDINGS)
    assert snap.files == _truth(st) and snap.read_marker("crf", "synthetic", "b0-v8", 1).key == "rewritten"
    assert snap.read_marker("matte_labels", "synthetic", "b0-v8", 0) is None
    assert sorted("_v360/markers/" + p.split("/_v360/markers/", 1)[1] for p in gets) == \
        [f"{B0}/crf/shard-00000.failed.json", rel]
    # the run that rewrote one marker writes its building's index: the other entries stay
    assert write_building_index(st.files, B0, {rel: json.dumps(changed)})
    index = _index(s3, root, "synthetic/b0-v8")["markers"]
    assert index[rel]["key"] == "rewritten" and len(index) == sum(r.startswith(B0 + "/") for r in truth)
    s3.pipe_file(f"{root}/{INDEX_DIR}/synthetic/b1-v4.json", b"{torn")
    s3.rm(f"{root}/{CACHE_DIR}", recursive=True)
    gets.clear()
    assert st.marker_snapshot(BUILDINGS).files == _truth(st)
    assert sorted(gets) and all("/synthetic/b1-v4/" in p or p.endswith("shard-00000.failed.json") for p in gets)


def test_store_without_building_index_reads_as_before(store, s3, monkeypatch):
    """A store from an older v360 (no index, no cache): every marker read once, then cached."""
    st, root = store
    truth = _truth(st)
    gets = _count_marker_gets(monkeypatch, st)
    assert st.marker_snapshot(BUILDINGS).files == truth and len(gets) == len(truth)
    assert not s3.exists(f"{root}/{INDEX_DIR}") and s3.exists(f"{root}/{CACHE_DIR}")


def test_build_whose_index_cannot_be_written_leaves_the_cache_instead(s3, tmp_path, monkeypatch):
    """An index PUT the credentials refuse is no error: write_building_index says so, and the build
    puts those buildings' markers into the marker cache at its end, as before the index."""
    from v360.pipeline.store import marker_cache
    from v360.pipeline.io.files import Files

    def refused(*a, **k):
        raise PermissionError("Access Denied")

    files = Files(f"s3://{BUCKET}/refused-probe.zarr")
    monkeypatch.setattr(files.fs, "pipe_file", refused)
    assert write_building_index(files, B0, {f"{B0}/crf/shard-00000.json": "{}"}) is False
    monkeypatch.undo()
    monkeypatch.setattr(marker_cache, "write_building_index", lambda *a, **k: False)
    lst = tmp_path / "list.txt"
    lst.write_text("".join(f"{s}/{b}\n" for s, b in BUILDINGS))
    root = f"{BUCKET}/built-no-index.zarr"
    assert cli.build_main(["--buildings", str(lst), "--out", f"s3://{root}", "--workers", "0", "--quiet",
                           "--registry", CHAIN, "--report", str(tmp_path / "rep"),
                           "--set", "pipeline.views_per_shard=4"]) == 0
    st = Store(f"s3://{root}", create=False)
    truth = _truth(st)
    assert not s3.exists(f"{root}/{INDEX_DIR}")
    assert sorted(_cache(s3, root, "synthetic/b0-v8")["files"]) == sorted(r for r in truth if r.startswith(B0 + "/"))
    gets = _count_marker_gets(monkeypatch, st)
    assert st.marker_snapshot(BUILDINGS).files == truth and gets == []
