"""The read side: every byte the store serves is checked (issue 16).

One small store is built once per module with the framework's test stages (render -> double ->
summary, tests/helpers/framework_stages.py; no Blender) and copied per case. Each case damages it
(a shard deleted, truncated or bit-flipped, a zarr.json deleted, a view made stale) and states what
the reader, `--status`, `--verify` and a rebuild must do; the rebuilt store equals the clean one.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import zarr

from v360 import fileio
from helpers.store_files import building_arrays, task_marker
from v360.errors import DamagedDataError, ReaderError
from v360.pipeline.cli import build as cli
from v360.pipeline.state import state
from v360.pipeline.store.store import Store, is_checksummed
from v360.reader import open_dataset

REG = "helpers.framework_stages:framework_registry"
BUILDING = "synthetic/t5"
VIEWS_PER_SHARD = 2  # shards: views 0-1, 2-3, 4
ARRAYS = {"depth": "render", "twice": "double", "colsum": "double"}


def _args(store: Path, *extra: str) -> list[str]:
    return ["--out", str(store), "--workers", "0", "--quiet", "--registry", REG,
            "--set", f"pipeline.views_per_shard={VIEWS_PER_SHARD}", *extra]


def build(store: Path, lst: Path, *extra: str) -> int:
    return cli.build_main(["--buildings", str(lst), *_args(store, *extra)])


def verify(store: Path, *extra: str) -> int:
    return cli.build_main(["--verify", "--out", str(store), *extra])


def arrays(store: Path) -> dict:
    return building_arrays(store, BUILDING)


def marker(store: Path, stage: str, shard: int) -> dict | None:
    return task_marker(store, BUILDING, stage, shard)


def shard_file(store: Path, array: str, shard: int) -> Path:
    return store / BUILDING / array / "c" / str(shard) / ("0/0/0" if array != "colsum" else "0/0")  # (view, camera, ...)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    lst = root / "buildings.txt"
    lst.write_text(f"{BUILDING}\n")
    store = root / "store.zarr"
    assert build(store, lst) == 0
    return store, lst, arrays(store)


def _copy_of(built, tmp_path):
    """(a copy of a built store under tmp_path, its building list, its clean arrays)."""
    store, lst, clean = built
    dst = tmp_path / "store.zarr"
    shutil.copytree(store, dst, symlinks=True)
    return dst, lst, clean


@pytest.fixture
def copy(built, tmp_path):
    return _copy_of(built, tmp_path)


def _read_all(store: Path, names=("depth", "twice", "colsum")):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(str(store))
        got = list(ds.samples(arrays=list(names)))
    return ds, got


def _assert_equal(store: Path, clean: dict) -> None:
    now = arrays(store)
    assert now.keys() == clean.keys()
    for name in clean:
        np.testing.assert_array_equal(now[name], clean[name], err_msg=name)


# ---------------------------------------------------------------- what a clean store records
def test_markers_vouch_for_the_shards_written_and_chunks_carry_crc32c(built, capsys):
    store, _, _ = built
    for array, stage in ARRAYS.items():
        for k in range(3):
            rec = marker(store, stage, k)["outputs"][array]
            assert rec["checksummed"] is True
            (shard,) = rec["shards"]
            f = store / shard["path"]
            assert f == shard_file(store, array, k) and f.stat().st_size == shard["size"]
            import hashlib
            assert hashlib.sha256(f.read_bytes()).hexdigest() == shard["sha256"]
        assert is_checksummed(Store(str(store), create=False).array("synthetic", "t5", array))
    # the upstream keys a marker records are the keys of the markers that exist
    m = marker(store, "double", 1)
    assert m["inputs"] == {"render/synthetic/t5/shard-1": {"key": marker(store, "render", 1)["key"],
                                                           "output_id": marker(store, "render", 1)["output_id"]}}
    capsys.readouterr()
    assert verify(store) == 0
    out = capsys.readouterr().out
    assert f"{BUILDING}: ok" in out and "6 done task(s) checked" in out and "0 damaged" in out


# ---------------------------------------------------------------- damaged shards
def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "delete":
        path.unlink()
    elif how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    else:  # one bit inside the first chunk, (first view, camera 0); the shard index sits at the end
        b = bytearray(data)
        b[10] ^= 0x10
        path.write_bytes(bytes(b))


@pytest.mark.parametrize("array", sorted(ARRAYS))
@pytest.mark.parametrize("how", ["delete", "truncate", "bitflip"])
def test_a_damaged_shard_is_named_by_reader_and_verify_and_a_build_repairs_it(copy, array, how, capsys):
    store, lst, clean = copy
    stage = ARRAYS[array]
    f = shard_file(store, array, 1)  # views 2-3
    _damage(f, how)

    # the reader: the damaged views raise, naming array, building, view and shard file; the rest read
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(str(store))
        with pytest.raises(DamagedDataError) as e:
            ds.sample(BUILDING, 2, 0, arrays=[array])
        msg = str(e.value)
        assert array in msg and BUILDING in msg and "view 2" in msg and str(f.relative_to(store)) in msg, msg
        np.testing.assert_array_equal(ds.sample(BUILDING, 0, 0, arrays=[array])[array], clean[array][0, 0])
        if how != "bitflip":  # presence and size are checked before the read: samples() leaves them out
            got = list(ds.samples(arrays=[array]))
            assert {s["view"] for s in got} == {0, 1, 4}
            assert {(b, v) for b, v, _ in ds.skipped["damaged"]} == {(BUILDING, 2), (BUILDING, 3)}

    # --status: a missing or cut shard is seen without reading it (a flipped bit needs --verify)
    capsys.readouterr()
    assert build(store, lst, "--status") == 0
    out = capsys.readouterr().out
    if how != "bitflip":
        assert "damaged: shard file" in out and f"{stage:16s} done 2, stale 1" in out, out

    # --verify --quick: presence and size; --verify: also sha256 and decoding; it marks the task
    capsys.readouterr()
    if how == "bitflip":
        assert verify(store, "--quick") == 0
        capsys.readouterr()
        assert verify(store) == 1
    else:
        assert verify(store, "--quick") == 1
    out = capsys.readouterr().out
    assert f"{BUILDING}: 1 damaged task(s)" in out and f"{stage} shard 1:" in out, out
    assert marker(store, stage, 1) is None  # marked: the next build redoes it (and its downstream)
    assert build(store, lst, "--status") == 0
    assert "damaged" in capsys.readouterr().out

    # a rebuild repairs it (the damaged shard is rewritten whole, never read) and equals the clean store
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store) == 0
    _, got = _read_all(store)
    assert len(got) == 5 * 4


def test_a_rerun_rewrites_a_truncated_shard_without_reading_it(copy):
    store, lst, clean = copy
    _damage(shard_file(store, "depth", 0), "truncate")
    assert cli.stage_main(["render", *_args(store, "--rerun", "--downstream")]) == 0
    _assert_equal(store, clean)


# ---------------------------------------------------------------- lost metadata
def test_a_missing_array_zarr_json_is_damage_not_a_dropped_array(copy, capsys):
    store, lst, clean = copy
    (store / BUILDING / "depth" / "zarr.json").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(str(store))
        with pytest.raises(DamagedDataError, match="depth"):
            ds.sample(BUILDING, 0, 0)  # the default arrays: depth is not silently dropped
        assert list(ds.samples(arrays=["depth"])) == [] and len(ds.skipped["damaged"]) == 5
    capsys.readouterr()
    assert build(store, lst, "--status") == 0
    assert "depth/zarr.json (array depth's metadata) is missing" in capsys.readouterr().out
    assert verify(store, "--quick") == 1
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store) == 0


def test_a_missing_building_zarr_json_is_named_and_repaired(copy, capsys):
    store, lst, clean = copy
    (store / BUILDING / "zarr.json").unlink()
    with pytest.warns(UserWarning, match="synthetic/t5 have completion markers but no zarr.json"):
        ds = open_dataset(str(store))
    assert ds.buildings == [] and ds.damaged_buildings == [BUILDING]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert ds.index() == [] and ds.skipped["damaged"][0][0] == BUILDING
    capsys.readouterr()
    assert build(store, lst, "--status") == 0
    assert "synthetic/t5/zarr.json (the building group's metadata) is missing" in capsys.readouterr().out
    assert verify(store, "--quick") == 1
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert open_dataset(str(store)).buildings == [BUILDING]
    assert verify(store) == 0


def test_a_missing_root_zarr_json_is_repaired_not_refused(copy):
    store, lst, clean = copy
    (store / "zarr.json").unlink()
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert open_dataset(str(store)).buildings == [BUILDING]


def test_a_foreign_bare_group_is_still_refused(tmp_path, built):
    _, lst, _ = built
    foreign = tmp_path / "foreign.zarr"
    zarr.open_group(str(foreign), mode="w").create_group("x")
    assert build(foreign, lst) == 2


# ---------------------------------------------------------------- stale views
def test_stale_views_are_never_served(copy, capsys):
    store, lst, clean = copy
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        early = open_dataset(str(store))  # a long-lived reader, judged before the rerun
        assert len(list(early.samples(arrays=["depth", "twice"]))) == 20
    assert cli.stage_main(["render", *_args(store, "--rerun", "--set", "render.scale=2")]) == 0
    for ds in (early, open_dataset(str(store))):
        with pytest.raises(ReaderError, match="stale.*double"):
            ds.sample(BUILDING, 0, 0, arrays=["depth", "twice"])
        # depth alone is current (new); twice alone is stale (it consumed the old depth)
        old = clean["depth"][0, 0]
        base = np.arange(old.size, dtype=np.float32).reshape(old.shape)  # the render's pattern at scale 1
        np.testing.assert_array_equal(ds.sample(BUILDING, 0, 0, arrays=["depth"])["depth"], old + base)
        with pytest.warns(UserWarning, match="stale"):
            assert list(ds.samples(arrays=["twice"])) == []
        assert len(ds.skipped["stale"]) == 5
        assert ds.sample(BUILDING, 0, 0, arrays=["twice"], done_only=False)["twice"].shape == clean["twice"][0, 0].shape
    assert build(store, lst, "--set", "render.scale=2") == 0
    _, got = _read_all(store)
    assert len(got) == 20
    for s in got:
        np.testing.assert_array_equal(s["twice"], 2 * s["depth"])


def test_a_view_rewritten_while_it_is_read_is_read_again(copy, monkeypatch):
    """The markers are checked after the read: a marker replaced in between makes the reader judge
    and read again, so it never returns the old depth with a new marker (or the reverse)."""
    store, lst, clean = copy
    ds = open_dataset(str(store))
    real = ds._read
    calls = []

    def read_then_rerun(meta, arrs, name, view, c):
        out = real(meta, arrs, name, view, c)
        if not calls:  # a rerun with new params lands between the first read and the check
            calls.append(1)
            assert cli.stage_main(["render", *_args(store, "--rerun", "--set", "render.scale=3")]) == 0
        return out

    monkeypatch.setattr(ds, "_read", read_then_rerun)
    s = ds.sample(BUILDING, 0, 0, arrays=["depth"])
    assert calls == [1]
    expect = np.asarray(zarr.open_group(str(store), mode="r")[BUILDING]["depth"][0, 0])
    np.testing.assert_array_equal(s["depth"], expect)
    assert not np.array_equal(expect, clean["depth"][0, 0])


# ---------------------------------------------------------------- temp files cannot be aimed
def test_atomic_replace_never_follows_a_planted_link(tmp_path, monkeypatch):
    outside = tmp_path / "outside.txt"
    outside.write_text("precious")
    folder = tmp_path / "store"
    folder.mkdir()
    target = folder / "data.json"
    # the old predictable names, planted: never used
    for name in (".data.json.v360-tmp", "data.json.v360-partial"):
        (folder / name).symlink_to(outside)
    fileio.replace_atomically(target, b"new", sync=True)
    assert target.read_bytes() == b"new" and outside.read_text() == "precious"
    # even a link planted at the (unpredictable) temp name itself is not followed: O_EXCL|O_NOFOLLOW
    monkeypatch.setattr(fileio.secrets, "token_hex", lambda n: "ab" * n)
    (folder / f".data.json.{'ab' * 16}.tmp").symlink_to(outside)
    with pytest.raises(FileExistsError, match="data.json"):
        fileio.replace_atomically(target, b"newer", sync=False)
    assert target.read_bytes() == b"new" and outside.read_text() == "precious"
    assert (folder / f".data.json.{'ab' * 16}.tmp").is_symlink()  # not ours: left alone
    # a link at the target itself is replaced (the rename), never written through
    monkeypatch.undo()
    link = folder / "linked.json"
    link.symlink_to(outside)
    fileio.replace_atomically(link, b"mine", sync=False)
    assert not link.is_symlink() and link.read_bytes() == b"mine" and outside.read_text() == "precious"


def test_bom_in_a_building_list_is_accepted(built, tmp_path):
    store, _, clean = built
    lst = tmp_path / "bom.txt"
    lst.write_bytes(b"\xef\xbb\xbf" + f"{BUILDING}\n".encode())
    dst = tmp_path / "s.zarr"
    shutil.copytree(store, dst)
    assert build(dst, lst, "--dry-run") == 0


def test_two_data_roots_for_one_source_are_refused(built, tmp_path, capsys):
    _, lst, _ = built
    rc = build(tmp_path / "s.zarr", lst, "--data-root", f"synthetic={tmp_path}", "--data-root",
               f"synthetic={tmp_path / 'b'}")
    assert rc == 2 and "--data-root given twice for synthetic" in capsys.readouterr().err


def test_a_scheduler_that_does_not_answer_is_an_error_before_the_store_is_touched(built, tmp_path, capsys):
    import socket

    _, lst, _ = built
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    out = tmp_path / "never.zarr"
    for addr in (f"tcp://127.0.0.1:{port}", "tcp://127.0.0.1:notaport"):
        rc = cli.build_main(["--buildings", str(lst), "--out", str(out), "--scheduler", addr, "--quiet",
                             "--registry", REG])
        assert rc == 2 and addr in capsys.readouterr().err
    assert not out.exists()


@pytest.fixture(scope="module")
def export_store(tmp_path_factory):
    """A store of the product's arrays (tests/helpers/export_store.py), 2 + 1 views at 256 rows."""
    from helpers import export_store as ES

    path = tmp_path_factory.mktemp("export") / "s.zarr"
    ES.make_store(path, 256, buildings=(ES.BUILDINGS[2],))
    # a second building: a copy of the first one's arrays, with markers of its own (rendering one costs seconds)
    ES.copy_building(path, "stanford2d3d", "area_5a", "area_5b")
    return path


def test_export_treats_stale_views_like_unfinished_ones(export_store, tmp_path, capsys):
    """A view whose validity consumed bottom boundaries recomputed since is named and not exported (exit 1)."""
    from v360.export.cli import main

    shutil.copytree(export_store, tmp_path / "s.zarr")
    store = Store(str(tmp_path / "s.zarr"), create=False)
    bb = store.read_marker("bottom_boundary", "stanford2d3d", "area_5b", 0)
    store.write_marker("bottom_boundary", "stanford2d3d", "area_5b", 0, dataclasses.replace(bb, output_id="new"))
    v = store.read_marker("validity", "stanford2d3d", "area_5b", 0)
    store.write_marker("validity", "stanford2d3d", "area_5b", 0, dataclasses.replace(v, inputs={
        "bottom_boundary/stanford2d3d/area_5b/shard-0": state.InputRecord(bb.key, "old")}))
    args = ["--store", str(tmp_path / "s.zarr"), "--format", "3d60", "--no-progress", "--out", str(tmp_path / "o")]
    assert main(args) == 1
    captured = capsys.readouterr()
    assert "1 views are stale" in captured.err and "stanford2d3d/area_5b view 0" in captured.err, captured.err
    assert "validity is stale: its upstream bottom_boundary was recomputed" in captured.err
    assert "1 of 1 views exported" in captured.out  # the current building still is
    from v360.export.formats import INDEX

    recs = [json.loads(ln) for ln in (tmp_path / "o" / INDEX).read_text().splitlines()]
    assert [r["building_id"] for r in recs] == ["area_5a"]


def test_export_out_inside_the_store_or_its_report_is_refused(export_store, tmp_path, capsys):
    from v360.export.cli import main

    shutil.copytree(export_store, tmp_path / "s.zarr")
    for out in (tmp_path / "s.zarr" / "exp", tmp_path / "s.zarr.report" / "exp"):
        assert main(["--store", str(tmp_path / "s.zarr"), "--format", "3d60", "--no-progress", "--out", str(out)]) == 2
        assert "which v360-build owns" in capsys.readouterr().err
        assert not out.exists()
    below_a_file = tmp_path / "file"
    below_a_file.write_text("x")
    assert main(["--store", str(tmp_path / "s.zarr"), "--format", "3d60", "--no-progress",
                 "--out", str(below_a_file / "exp")]) == 2
    assert "cannot write the export folder" in capsys.readouterr().err


def test_status_into_a_closed_pipe_and_sigterm_are_messages_not_tracebacks(built, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from helpers.env import env_with_tests

    store, lst, _ = built
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
           "--buildings", str(lst), *_args(store, "--status")]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env_with_tests())
    p.stdout.close()  # `| head -0`: the reader is gone before anything is written
    err = p.stderr.read().decode()
    assert p.wait() == 1 and "Traceback" not in err and "BrokenPipe" not in err, err

    # SIGTERM during a build (a slow render): a message, exit 143, no traceback
    dst = tmp_path / "s.zarr"
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
           "--buildings", str(lst), *_args(dst, "--set", "render.delay=20")]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env_with_tests())
    deadline = time.time() + 60
    while not (dst / "_v360" / "build.lock").exists() and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 143 and "terminated (SIGTERM)" in err.decode() and "Traceback" not in err.decode(), err


def test_a_scheduler_address_that_is_not_a_dask_scheduler_is_an_error(built, tmp_path, capsys):
    import socket
    import threading

    _, lst, _ = built
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)

    def answer_garbage():  # an HTTP-like server: bytes that are no dask frame
        for _ in range(4):
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n" + b"\xff" * 64)
            conn.close()

    threading.Thread(target=answer_garbage, daemon=True).start()
    addr = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
    out = tmp_path / "never.zarr"
    rc = cli.build_main(["--buildings", str(lst), "--out", str(out), "--scheduler", addr, "--quiet",
                         "--registry", REG])
    srv.close()
    err = capsys.readouterr().err
    assert rc == 2 and addr in err and "Traceback" not in err, err
    assert not out.exists()


def test_verify_and_repair_on_an_fsspec_store(built, tmp_path, capsys):
    """The same checks through fsspec (an in-memory file system, in this process)."""
    import fsspec

    _, lst, clean = built
    out = "memory://read-side/store.zarr"
    assert cli.build_main(["--buildings", str(lst), *_args(Path("x"))[2:], "--out", out, "--report", str(tmp_path / "r")]) == 0
    assert verify(out) == 0
    fsspec.filesystem("memory").rm_file("/read-side/store.zarr/synthetic/t5/twice/c/2/0/0/0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(out)
        assert {s["view"] for s in ds.samples(arrays=["twice"])} == {0, 1, 2, 3}
        assert [v for _, v, _ in ds.skipped["damaged"]] == [4]
    capsys.readouterr()
    assert verify(out, "--quick") == 1
    assert "double shard 2: shard file synthetic/t5/twice/c/2/0/0/0 of array twice is missing" in capsys.readouterr().out
    assert cli.build_main(["--buildings", str(lst), *_args(Path("x"))[2:], "--out", out, "--report", str(tmp_path / "r")]) == 0
    assert verify(out) == 0
    g = zarr.open_group(out, mode="r")[BUILDING]
    np.testing.assert_array_equal(np.asarray(g["twice"][:]), clean["twice"])
    fsspec.filesystem("memory").rm("/read-side", recursive=True)


def test_report_folder_temp_files_are_unpredictable_and_leftovers_removed_never_through_links(tmp_path):
    from v360.pipeline.ownership import ReportFolder

    outside = tmp_path / "outside.html"
    outside.write_text("precious")
    rep = ReportFolder(tmp_path / "r", str(tmp_path / "s.zarr"))
    rep.begin()
    rep.write_text("index.html", "one")
    rep.finish()
    (tmp_path / "r" / ".index.html.v360-tmp").symlink_to(outside)  # the old predictable temp name, planted
    left = tmp_path / "r" / f".index.html.{'0' * 32}.tmp"  # a temp a killed run left
    left.write_text("half")
    link = tmp_path / "r" / f".page.html.{'1' * 32}.tmp"
    link.symlink_to(outside)
    rep = ReportFolder(tmp_path / "r", str(tmp_path / "s.zarr"))
    rep.begin()
    rep.write_text("index.html", "two")
    rep.finish()
    assert (tmp_path / "r" / "index.html").read_text() == "two" and outside.read_text() == "precious"
    assert not left.exists() and link.is_symlink()


def test_a_store_without_chunk_checksums_still_reads_and_status_says_so(built, tmp_path, monkeypatch, capsys):
    """Arrays written before v360 added crc32c (simulated: written without it) read as before."""
    from zarr.codecs import ZstdCodec

    from v360.pipeline.store import store as store_mod

    _, lst, clean = built
    old = tmp_path / "old.zarr"
    with monkeypatch.context() as m:
        m.setattr(store_mod, "chunk_compressors", lambda: (ZstdCodec(level=0),))
        assert build(old, lst) == 0
    assert not is_checksummed(Store(str(old), create=False).array("synthetic", "t5", "depth"))
    _assert_equal(old, clean)
    _, got = _read_all(old)
    assert len(got) == 20
    capsys.readouterr()
    assert build(old, lst, "--status") == 0
    out = capsys.readouterr().out
    assert "note: 3 array(s) are unchecksummed" in out and "synthetic/t5/depth" in out, out
    assert verify(old) == 0
    assert "carry no chunk checksums" in capsys.readouterr().out


def test_status_of_a_done_checksummed_store_opens_no_array(copy, monkeypatch, capsys):
    """--status takes "checksummed" from the done markers (each records it per output array): on an
    object store each array's metadata is a GET, so a finished building is not opened for it."""
    from v360.pipeline.store import store as store_mod

    store, lst, _ = copy
    opened = []
    real = store_mod.is_checksummed
    monkeypatch.setattr(store_mod, "is_checksummed", lambda a: opened.append(a) or real(a))
    assert build(store, lst, "--status") == 0
    assert opened == [] and "unchecksummed" not in capsys.readouterr().out
    (store / "_v360/markers/synthetic/t5/render/shard-00000.json").unlink()  # not every task done:
    assert build(store, lst, "--status") == 0  # its arrays are checked as before
    assert opened and "unchecksummed" not in capsys.readouterr().out


def test_local_path_decides_path_or_url():
    from v360.fileio import local_path

    assert local_path("out/360v.zarr") == Path("out/360v.zarr")
    assert local_path(Path("/data/s.zarr")) == Path("/data/s.zarr")
    assert local_path("file:///data/s.zarr") == Path("/data/s.zarr")
    assert local_path("s3://bucket/s.zarr") is None and local_path("memory://s.zarr") is None


def test_a_long_lived_reader_never_serves_a_small_array_kept_from_before_a_rebuild(copy):
    """The reader keeps the last shard object of each array it read (depth, colsum (W,)) for the next
    sample of the same shard; a rebuild in between (new markers) drops it: the next camera reads the
    new values."""
    store, lst, clean = copy
    ds = open_dataset(str(store))
    first = ds.sample(BUILDING, 0, 0, arrays=["colsum", "depth"])
    np.testing.assert_array_equal(first["colsum"], clean["colsum"][0, 0])
    np.testing.assert_array_equal(first["depth"], clean["depth"][0, 0])
    assert build(store, lst, "--set", "render.scale=2") == 0
    new = arrays(store)
    assert not np.array_equal(new["colsum"][0, 1], clean["colsum"][0, 1])
    assert not np.array_equal(new["depth"][0, 1], clean["depth"][0, 1])
    s = ds.sample(BUILDING, 0, 1, arrays=["colsum", "depth"])
    np.testing.assert_array_equal(s["colsum"], new["colsum"][0, 1])
    np.testing.assert_array_equal(s["depth"], new["depth"][0, 1])


# ================================================================================================
# issue 26 (branch i26-marker): every shard read is checked against its marker's digest; one typed
# marker (state.Marker): a marker that does not parse, validate or belong to its task is damage.
# Each case states what the reader, --status, --verify and a rebuild do; the rebuilt store equals a clean one.
# ================================================================================================
from v360.pipeline.io import shards as shards_mod  # noqa: E402

SWAP_BUILDINGS = ("synthetic/t6", "synthetic/t7")


@pytest.fixture(scope="module")
def built_flat(tmp_path_factory):
    """Two buildings rendered at scale 0: each camera's depth is one value, so the shard objects of
    views 2-3 and 4-5 (of either building) have the same size and different content."""
    root = tmp_path_factory.mktemp("flat")
    lst = root / "buildings.txt"
    lst.write_text("".join(f"{b}\n" for b in SWAP_BUILDINGS))
    store = root / "store.zarr"
    assert build(store, lst, "--set", "render.scale=0") == 0
    return store, lst, {b: building_arrays(store, b) for b in SWAP_BUILDINGS}


@pytest.fixture
def flat(built_flat, tmp_path):
    return _copy_of(built_flat, tmp_path)


def _flat_build(store: Path, lst: Path, *extra: str) -> int:
    return build(store, lst, "--set", "render.scale=0", *extra)


def _flat_shard(store: Path, building: str, array: str, shard: int) -> Path:
    return store / building / array / "c" / str(shard) / ("0/0/0" if array != "colsum" else "0/0")


def _swap(a: Path, b: Path) -> None:
    da, db = a.read_bytes(), b.read_bytes()
    assert len(da) == len(db) and da != db  # same size, other content, and each a valid shard object
    a.write_bytes(db)
    b.write_bytes(da)


def _read_flat(store: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return list(open_dataset(str(store)).samples(arrays=["depth", "twice", "colsum"]))


@pytest.mark.parametrize("array", ["depth", "twice", "colsum"])
@pytest.mark.parametrize("between", ["views", "buildings"])
def test_i26_a_same_size_shard_swapped_in_is_named_by_the_reader_and_verify_and_repaired(flat, array, between,
                                                                                         capsys):
    store, lst, clean = flat
    b0, b1 = SWAP_BUILDINGS if between == "buildings" else (SWAP_BUILDINGS[0],) * 2
    a, b = _flat_shard(store, b0, array, 1), _flat_shard(store, b1, array, 2)  # views 2-3 and 4-5
    _swap(a, b)
    stage = ARRAYS[array]

    # the reader: each swapped view raises, naming array, building, view and shard file; the rest read
    ds = open_dataset(str(store))
    for building, view, f in ((b0, 2, a), (b1, 4, b)):
        with pytest.raises(DamagedDataError) as e:
            ds.sample(building, view, 1, arrays=[array])
        msg = str(e.value)
        assert (array in msg and building in msg and f"view {view}" in msg and str(f.relative_to(store)) in msg
                and "crc32c differs" in msg), msg
    np.testing.assert_array_equal(ds.sample(b0, 0, 1, arrays=[array])[array], clean[b0][array][0, 1])
    with pytest.raises(DamagedDataError):  # never silent: iterating stops at the swapped shard, named
        _read_flat(store)

    # --status judges presence and size without reading shards: a same-size swap is found by reading
    capsys.readouterr()
    assert _flat_build(store, lst, "--status") == 0
    assert "damaged" not in capsys.readouterr().out

    # --verify --quick: presence and size only; --verify: each shard against its marker's digest
    assert verify(store, "--quick") == 0
    capsys.readouterr()
    assert verify(store) == 1
    out = capsys.readouterr().out
    assert f"{stage} shard 1: shard file {a.relative_to(store)} of array {array} is not the object the task " \
           "wrote (its sha256 differs" in out, out
    assert f"{stage} shard 2: shard file {b.relative_to(store)}" in out and "2 damaged" in out, out

    # a rebuild redoes the two tasks (and their downstream) and equals the clean store
    assert _flat_build(store, lst) == 0
    for building in SWAP_BUILDINGS:
        now = building_arrays(store, building)
        for name in clean[building]:
            np.testing.assert_array_equal(now[name], clean[building][name], err_msg=f"{building} {name}")
    assert verify(store) == 0
    assert len(_read_flat(store)) == (6 + 7) * 4


def test_i26_a_stage_reading_a_swapped_upstream_shard_fails_naming_it(flat):
    """Every stage checks what it reads: double, rerun over a depth shard swapped in from another view,
    fails naming the shard and the digest (never computes twice from the wrong depth)."""
    store, lst, clean = flat
    b = SWAP_BUILDINGS[0]
    _swap(_flat_shard(store, b, "depth", 1), _flat_shard(store, b, "depth", 2))
    assert cli.stage_main(["double", *_args(store, "--rerun", "--set", "render.scale=0")]) == 1
    fail = json.loads((store / "_v360/markers" / b / "double/shard-00001.failed.json").read_text())
    assert "DamagedDataError" in fail["error"] and "array depth" in fail["error"] and "crc32c differs" in fail["error"], fail
    assert "run v360-build --verify, then v360-build" in fail["error"]
    np.testing.assert_array_equal(building_arrays(store, b)["twice"], clean[b]["twice"])  # nothing rewritten
    assert verify(store) == 1  # marks render shards 1 and 2; the build then redoes them and double
    assert _flat_build(store, lst) == 0
    np.testing.assert_array_equal(building_arrays(store, b)["depth"], clean[b]["depth"])
    np.testing.assert_array_equal(building_arrays(store, b)["twice"], clean[b]["twice"])


def _marker_path(store: Path, stage: str, shard: int) -> Path:
    return store / "_v360" / "markers" / BUILDING / stage / f"shard-{shard:05d}.json"


_MALFORMED = {
    "a JSON list": (lambda text: json.dumps([json.loads(text)]), "the marker is list"),
    "inputs as a string": (lambda text: json.dumps({**json.loads(text), "inputs": "render/synthetic/t5/shard-1"}),
                           "inputs is str"),
    "outputs of the wrong shape": (lambda text: json.dumps({**json.loads(text), "outputs": {"twice": [1]}}),
                                   "outputs['twice'] is list"),
    "truncated": (lambda text: text[: len(text) // 2], "is not valid JSON"),
    "not JSON": (lambda text: "\x00garbage\xff", "is not valid JSON"),
    "empty": (lambda text: "", "is empty"),
}


@pytest.mark.parametrize("case", sorted(_MALFORMED))
def test_i26_a_malformed_marker_is_damage_named_everywhere_and_redone(copy, case, capsys):
    store, lst, clean = copy
    damage, says = _MALFORMED[case]
    p = _marker_path(store, "double", 1)
    p.write_text(damage(p.read_text()), encoding="utf-8", errors="surrogateescape")
    rel = str(p.relative_to(store))

    # the reader: the views of that task are damage (named), never a traceback; render's depth still reads
    ds = open_dataset(str(store))
    with pytest.raises(DamagedDataError) as e:
        ds.sample(BUILDING, 2, 0, arrays=["twice"])
    assert rel in str(e.value) and says in str(e.value), str(e.value)
    np.testing.assert_array_equal(ds.sample(BUILDING, 2, 0, arrays=["depth"])["depth"], clean["depth"][2, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert {s["view"] for s in ds.samples(arrays=["twice"])} == {0, 1, 4}
    assert {v for _, v, _ in ds.skipped["damaged"]} == {2, 3}

    # --status: the task is stale, damaged, naming the file and what is wrong
    capsys.readouterr()
    assert build(store, lst, "--status") == 0
    out = capsys.readouterr().out
    assert "double           done 2, stale 1" in out and f"why: damaged: completion marker {rel}" in out \
        and says in out, out

    # --verify (even --quick) names it: "0 damaged" would be wrong; it marks the task for the next build
    capsys.readouterr()
    assert verify(store, "--quick") == 1
    out = capsys.readouterr().out
    assert f"double shard 1: completion marker {rel}" in out and "6 done task(s) checked" in out \
        and ": 1 damaged" in out, out
    assert not p.exists() and p.with_name("shard-00001.failed.json").exists()

    # the rebuild redoes it and equals the clean store
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store) == 0


def test_i26_a_malformed_marker_is_redone_by_a_build_without_verify(copy):
    store, lst, clean = copy
    for stage, shard in (("render", 0), ("double", 2)):
        p = _marker_path(store, stage, shard)
        p.write_text(json.dumps({**json.loads(p.read_text()), "inputs": "x"}))
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store) == 0
    _, got = _read_all(store)
    assert len(got) == 20


@pytest.mark.parametrize("donor", ["double/0", "render/1"])
def test_i26_a_marker_copied_onto_a_task_that_never_ran_is_damage(copy, donor, capsys):
    """double shard 1 never ran (no marker, no outputs: fill values); a marker of another task is copied
    there. The reader must not serve the fill values as valid, and --status, --verify and the build agree."""
    store, lst, clean = copy
    for array in ("twice", "colsum"):
        shard_file(store, array, 1).unlink()
    target = _marker_path(store, "double", 1)
    stage, shard = donor.split("/")
    shutil.copyfile(_marker_path(store, stage, int(shard)), target)

    ds = open_dataset(str(store))
    with pytest.raises(DamagedDataError) as e:
        ds.sample(BUILDING, 2, 0, arrays=["twice"])
    donor_tid = f"{stage}/synthetic/t5/shard-{shard}"
    assert f"completion marker of task double/synthetic/t5/shard-1 is task {donor_tid}'s" in str(e.value), str(e.value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert {s["view"] for s in ds.samples(arrays=["twice"])} == {0, 1, 4}

    capsys.readouterr()
    assert build(store, lst, "--status") == 0
    out = capsys.readouterr().out
    assert f"why: damaged: completion marker of task double/synthetic/t5/shard-1 is task {donor_tid}'s" in out, out
    assert verify(store, "--quick") == 1
    assert "double shard 1: completion marker of task double/synthetic/t5/shard-1" in capsys.readouterr().out
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store) == 0


def _forge_same_size(path: Path, fmt, region: np.ndarray) -> None:
    """Replace a shard object by another valid one of the same size holding `region` (every chunk with
    a valid crc32c): the encoded shard, padded between its chunks and its index up to the old size."""
    old = path.stat().st_size
    blob = shards_mod.encode_shard(fmt, region)
    n_index = int(np.prod(fmt.grid)) * 16 + 4
    assert len(blob) <= old, (len(blob), old)
    path.write_bytes(blob[:-n_index] + b"\0" * (old - len(blob)) + blob[-n_index:])


def test_i26_schema_1_markers_stay_done_and_their_shards_are_checked_by_sha256(copy, capsys):
    """Markers written before issue 26 (no "schema", no crc32c) keep their tasks done: the reader checks
    each shard against the marker's sha256 instead. A same-size forged shard is still damage."""
    store, lst, clean = copy
    for p in (store / "_v360" / "markers").rglob("shard-*.json"):
        m = json.loads(p.read_text())
        m.pop("schema")
        for rec in m["outputs"].values():
            for s in rec["shards"]:
                s.pop("crc32c")
        p.write_text(json.dumps(m))
    capsys.readouterr()
    assert build(store, lst, "--dry-run") == 0
    assert "0 task(s) to run" in capsys.readouterr().out
    _, got = _read_all(store)
    assert len(got) == 20

    f = shard_file(store, "twice", 1)
    fmt = shards_mod.ShardFormat.of(Store(str(store), create=False).array("synthetic", "t5", "twice"))
    _forge_same_size(f, fmt, np.zeros_like(clean["twice"][2:4]) + 1.0)
    with pytest.raises(DamagedDataError, match="sha256 differs"):
        open_dataset(str(store)).sample(BUILDING, 3, 0, arrays=["twice"])
    assert np.asarray(zarr.open_group(str(store), mode="r")[BUILDING]["twice"][3, 0]).max() == 1.0  # zarr decodes it
    capsys.readouterr()
    assert verify(store) == 1 and "double shard 1" in capsys.readouterr().out
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store) == 0


def test_i26_the_export_names_a_forged_same_size_shard(export_store, tmp_path, capsys):
    """The export reads through the reader: a shard replaced by another valid object of the same size
    (valid chunk checksums) is a failed view, named, and exit 1; the other building still exports."""
    from v360.export.cli import main

    shutil.copytree(export_store, tmp_path / "s.zarr")
    store = Store(str(tmp_path / "s.zarr"), create=False)
    a = store.array("stanford2d3d", "area_5b", "depth")
    fmt = shards_mod.ShardFormat.of(a)
    f = tmp_path / "s.zarr" / store.shard_rel("stanford2d3d", "area_5b", "depth", 0)
    region = np.asarray(a[:])
    region[:, 1:] = 0  # the other cameras all fill value: a smaller object, padded to the old size
    _forge_same_size(f, fmt, region)
    args = ["--store", str(tmp_path / "s.zarr"), "--format", "3d60", "--no-progress", "--out", str(tmp_path / "o")]
    assert main(args) == 1
    captured = capsys.readouterr()
    assert "area_5b" in captured.err and "crc32c differs" in captured.err, captured.err
    assert "1 of 2 views exported" in captured.out, captured.out
