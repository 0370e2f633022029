"""The read side, continued (issue 26): nothing is followed out of the store, every metadata file is
validated, and signals end a read-side command with one line.

The small store of tests/test_read_side.py (framework test stages, no Blender) is copied per case.
Each case damages it (a building, array or marker folder or a shard file made a symbolic link to a
folder outside; an array's zarr.json made invalid or given another dtype; absurd building attributes;
an invalid root zarr.json) and states what the reader, `--status`, `--verify` and a rebuild must do;
the rebuilt store equals the clean one. A link's target is never changed: its tree is hashed before
and after.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from helpers.env import env_with_tests
from test_read_side import (BUILDING, REG, _args, _assert_equal, _read_all, build, built, copy,  # noqa: F401
                            export_store, marker, shard_file, verify)
from v360.errors import DamagedDataError, ReaderError, StoreLinkError
from v360.pipeline.io.files import Files
from v360.framework.registry import load_registry
from v360.reader import open_dataset


def tree_digest(top: Path) -> dict:
    """{relative path: sha256 of a file, "dir", or "link -> target"} of everything under `top`
    (never following a link); `top` itself a file: {"": its sha256}."""
    if top.is_file() and not top.is_symlink():
        return {"": hashlib.sha256(top.read_bytes()).hexdigest()}
    out = {}
    for d, dirs, names in os.walk(top):
        for n in dirs + names:
            p = Path(d) / n
            rel = str(p.relative_to(top))
            if p.is_symlink():
                out[rel] = f"link -> {os.readlink(p)}"
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _open(store: Path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return open_dataset(str(store), **kw)


def _status(store: Path, lst: Path, capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = build(store, lst, "--status")
    c = capsys.readouterr()
    return rc, c.out + c.err


def _verify(store: Path, capsys, *extra) -> tuple[int, str]:
    capsys.readouterr()
    rc = verify(store, "--registry", REG, *extra)
    c = capsys.readouterr()
    return rc, c.out + c.err


# ---------------------------------------------------------------- links inside the store
LINKED = {  # what is made a link -> the view it breaks (array read there)
    "building folder": (BUILDING, "depth"),
    "array folder": (f"{BUILDING}/depth", "depth"),
    "shard file": (str(shard_file(Path(""), "depth", 1)), "depth"),
    "marker folder": (f"_v360/markers/{BUILDING}", "depth"),
}


@pytest.mark.parametrize("what", sorted(LINKED))
def test_a_link_inside_the_store_is_damage_never_followed_and_the_target_is_untouched(copy, tmp_path, what, capsys):
    store, lst, clean = copy
    rel, array = LINKED[what]
    view = 2 if what == "shard file" else 0  # the shard file holds views 2-3
    inside = store / rel
    outside = tmp_path / "elsewhere" / inside.name  # the user moved it to another disk and left a link
    outside.parent.mkdir()
    shutil.move(str(inside), str(outside))
    inside.symlink_to(outside)
    before = tree_digest(outside)
    said = f"{rel} is a symbolic link (to {outside})"

    # the reader: the views behind the link are damaged, named with the link and its target
    ds = _open(store)
    with pytest.raises(DamagedDataError) as e:
        ds.sample(BUILDING, view, 0, arrays=[array])
    assert said in str(e.value), str(e.value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = list(_open(store).samples(arrays=[array]))
    assert {s["view"] for s in got} == ({0, 1, 4} if what == "shard file" else set())
    if what == "shard file":
        np.testing.assert_array_equal(ds.sample(BUILDING, 0, 0, arrays=[array])[array], clean[array][0, 0])

    # --status names it (a marker folder it cannot read through: as its error), no traceback
    rc, out = _status(store, lst, capsys)
    assert said in out and "Traceback" not in out, out
    assert rc == (2 if what == "marker folder" else 0)

    # --verify names it and exits 1; nothing is written or deleted through the link
    rc, out = _verify(store, capsys)
    assert rc == 1 and said in out and "Traceback" not in out, out

    # the build refuses to write through it and says so (the user moves the data and runs again)
    capsys.readouterr()
    assert build(store, lst) != 0
    err = capsys.readouterr().err
    assert said in err and "move what it points to into the store" in err and "Traceback" not in err, err
    assert tree_digest(outside) == before  # byte for byte: nothing created, changed or deleted there
    assert os.readlink(inside) == str(outside)

    # the user moves the data back; the build repairs what --verify marked and equals a clean one
    inside.unlink()
    shutil.move(str(outside), str(inside))
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store, "--registry", REG) == 0
    _, got = _read_all(store)
    assert len(got) == 5 * 4


def test_a_linked_state_folder_is_refused_before_anything_is_written(copy, tmp_path, capsys):
    store, lst, clean = copy
    outside = tmp_path / "state"
    shutil.move(str(store / "_v360"), str(outside))
    (store / "_v360").symlink_to(outside)
    before = tree_digest(outside)
    capsys.readouterr()
    assert build(store, lst) == 2
    err = capsys.readouterr().err
    assert f"_v360 is a symbolic link (to {outside})" in err and "Traceback" not in err, err
    for rc, out in (_status(store, lst, capsys), _verify(store, capsys)):
        assert rc == 2 and f"_v360 is a symbolic link (to {outside})" in out and "Traceback" not in out, out
    assert tree_digest(outside) == before
    with pytest.raises(StoreLinkError, match="_v360 is a symbolic link"):
        _open(store)
    (store / "_v360").unlink()
    shutil.move(str(outside), str(store / "_v360"))
    assert build(store, lst) == 0
    _assert_equal(store, clean)


def test_no_file_operation_goes_through_a_link(tmp_path):
    root = tmp_path / "s"
    (root / "a").mkdir(parents=True)
    outside = tmp_path / "out"
    outside.mkdir()
    (outside / "f.json").write_text('{"x": 1}')
    (root / "a" / "b").symlink_to(outside)
    files = Files(str(root))
    assert files.link_below("a/b/f.json") == ("a/b", str(outside))
    assert files.link_below("a/c/d") is None and files.link_below("a") is None
    for op in (lambda: files.read_json("a/b/f.json"), lambda: files.read_bytes("a/b/f.json"),
               lambda: files.size("a/b/f.json"), lambda: files.write_bytes("a/b/g", b"x"),
               lambda: files.delete("a/b/f.json"), lambda: files.delete_tree("a/b"),
               lambda: files.list_json("a/b"), lambda: files.list_tree_json("a")):
        with pytest.raises(StoreLinkError, match=re.escape(f"a/b is a symbolic link (to {outside})")):
            op()
    assert files.list_dirs("a") == ["b"]  # listed, so that using it names it
    assert sorted(os.listdir(outside)) == ["f.json"] and (outside / "f.json").read_text() == '{"x": 1}'


# ---------------------------------------------------------------- array metadata
def _edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc, indent=2))


@pytest.mark.parametrize("array", ["depth", "twice"])
def test_an_array_zarr_json_that_is_not_json_is_damage_and_a_build_rewrites_it(copy, array, capsys):
    store, lst, clean = copy
    meta = store / BUILDING / array / "zarr.json"
    meta.write_text(meta.read_text()[:40])  # cut short

    with pytest.raises(DamagedDataError, match=f"{array}/zarr.json"):
        _open(store, registry=load_registry(REG)).sample(BUILDING, 0, 0, arrays=[array])
    rc, out = _status(store, lst, capsys)
    assert rc == 0 and "Traceback" not in out and f"damaged: {BUILDING}/{array}/zarr.json" in out, out
    assert "not valid JSON" in out and "v360-build rewrites it" in out, out
    rc, out = _verify(store, capsys)
    assert rc == 1 and "Traceback" not in out and f"{BUILDING}/{array}/zarr.json" in out, out
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert verify(store, "--registry", REG) == 0
    _, got = _read_all(store)
    assert len(got) == 20


def test_a_dtype_changed_to_one_of_the_same_size_is_never_served_and_is_repaired(copy, capsys):
    """float32 -> int32 would reinterpret every value; the shards are intact, so only the metadata is
    rewritten and nothing is rendered again (the render markers stay the same)."""
    store, lst, clean = copy
    _edit_json(store / BUILDING / "depth" / "zarr.json", lambda d: d.update(data_type="int32"))
    ids = [marker(store, "render", k)["output_id"] for k in range(3)]

    for ds in (_open(store), _open(store, registry=load_registry(REG))):  # the product's registry declares depth too
        with pytest.raises(DamagedDataError, match='dtype is "int32", declared "float32"'):
            ds.sample(BUILDING, 0, 0, arrays=["depth"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert list(ds.samples(arrays=["depth"])) == [] and len(ds.skipped["damaged"]) == 5
        np.testing.assert_array_equal(ds.sample(BUILDING, 0, 0, arrays=["twice"])["twice"], clean["twice"][0, 0])
    rc, out = _status(store, lst, capsys)
    assert rc == 0 and 'dtype is "int32", declared "float32"' in out, out
    rc, out = _verify(store, capsys)
    assert rc == 1 and 'dtype is "int32", declared "float32"' in out and "1 damaged metadata file(s)" in out, out
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert [marker(store, "render", k)["output_id"] for k in range(3)] == ids  # verified, not redone
    assert verify(store, "--registry", REG) == 0


def test_after_a_metadata_rewrite_a_shard_that_changed_is_redone(copy):
    """The dtype changed and one shard's bytes too (same size): the rewrite verifies the shards under
    the array by sha256, and only that task (and its downstream) runs again."""
    store, lst, clean = copy
    _edit_json(store / BUILDING / "depth" / "zarr.json", lambda d: d.update(data_type="int32"))
    f = shard_file(store, "depth", 1)
    b = bytearray(f.read_bytes())
    b[10] ^= 0x10
    f.write_bytes(bytes(b))
    ids = [marker(store, "render", k)["output_id"] for k in range(3)]
    assert build(store, lst) == 0
    now = [marker(store, "render", k)["output_id"] for k in range(3)]
    assert now[0] == ids[0] and now[2] == ids[2] and now[1] != ids[1]
    _assert_equal(store, clean)
    assert verify(store, "--registry", REG) == 0


def test_a_building_zarr_json_that_is_not_json_is_named_and_repaired(copy, capsys):
    store, lst, clean = copy
    (store / BUILDING / "zarr.json").write_text("{not json")
    ds = _open(store)
    assert ds.buildings == [] and ds.damaged_buildings == [BUILDING]
    with pytest.raises(DamagedDataError, match="zarr.json is not valid JSON"):
        ds.sample(BUILDING, 0, 0)
    rc, out = _status(store, lst, capsys)
    assert rc == 0 and "Traceback" not in out and f"damaged: {BUILDING}/zarr.json is not valid JSON" in out, out
    rc, out = _verify(store, capsys)
    assert rc == 1 and "Traceback" not in out and f"{BUILDING}/zarr.json is not valid JSON" in out, out
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert _open(store).buildings == [BUILDING]


@pytest.mark.parametrize("attr, value, said", [
    ("n_views", 10 ** 12, "attribute n_views = '1000000000000' is not an integer in [0, 1000000]"),
    ("height", "tall", "attribute height = 'tall' is not an integer"),
    ("scan_xyz", [[0, 0]], "attribute scan_xyz is not 5 x 3 finite numbers"),
])
def test_absurd_building_attributes_are_a_reader_error_never_a_memory_error_and_a_build_repairs_them(
        copy, attr, value, said, capsys):
    store, lst, clean = copy
    _edit_json(store / BUILDING / "zarr.json", lambda d: d["attributes"].update({attr: value}))
    with pytest.warns(UserWarning, match="not listed"):
        ds = open_dataset(str(store))
    assert ds.damaged_buildings == [BUILDING]
    with pytest.raises(ReaderError) as e:
        ds.sample(BUILDING, 0, 0)
    assert said in str(e.value) and isinstance(e.value, DamagedDataError), str(e.value)
    rc, out = _status(store, lst, capsys)
    assert rc == 0 and said in out and "Traceback" not in out, out
    rc, out = _verify(store, capsys)
    assert rc == 1 and said in out and "Traceback" not in out, out
    assert build(store, lst) == 0  # the build writes the attributes it declares
    _assert_equal(store, clean)
    assert _open(store).buildings == [BUILDING]


# ---------------------------------------------------------------- the root zarr.json
@pytest.mark.parametrize("how", ["missing", "not json"])
def test_a_damaged_root_zarr_json_of_v360s_store_is_named_damaged_and_repaired(copy, how, capsys):
    store, lst, clean = copy
    root = store / "zarr.json"
    root.unlink() if how == "missing" else root.write_text('{"zarr_format": 3, "node_')
    rc, out = _status(store, lst, capsys)
    assert rc == 2 and "is damaged: its root zarr.json" in out and "v360-build repairs it" in out, out
    assert "does not exist" not in out and "Traceback" not in out, out
    rc, out = _verify(store, capsys)
    assert rc == 2 and "is damaged: its root zarr.json" in out and "does not exist" not in out, out
    with pytest.raises(DamagedDataError, match="is damaged: its root zarr.json"):
        open_dataset(str(store))
    assert build(store, lst) == 0
    _assert_equal(store, clean)
    assert _open(store).buildings == [BUILDING]
    assert verify(store, "--registry", REG) == 0


# ---------------------------------------------------------------- signals
_SLOW = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # a suite run in the background may ignore SIGINT
def slow(real):
    def f(*a, **k):
        print("v360-test: started", flush=True)
        time.sleep(60)
        return real(*a, **k)
    return f
"""
_COMMANDS = {
    "verify": _SLOW + """from v360.pipeline.cli import build as cli
from v360.pipeline.store import verify
verify._decode_problems = slow(verify._decode_problems)
sys.exit(cli.build_main(sys.argv[1:]))""",
    "status": _SLOW + """from v360.pipeline.cli import build as cli
cli.print_status = slow(cli.print_status)
sys.exit(cli.build_main(sys.argv[1:]))""",
    "export": _SLOW + """from v360 import reader
from v360.export import cli
reader.V360Dataset.sample = slow(reader.V360Dataset.sample)
sys.exit(cli.main(sys.argv[1:]))""",
}


@pytest.mark.parametrize("sig, rc", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("command", sorted(_COMMANDS))
def test_ctrl_c_or_sigterm_during_a_read_side_command_is_one_line_and_its_exit_status(
        built, export_store, tmp_path, command, sig, rc):
    store, lst, _ = built
    argv = {"verify": ["--verify", "--out", str(store)],
            "status": ["--buildings", str(lst), *_args(store, "--status")],
            "export": ["--store", str(export_store), "--format", "3d60", "--no-progress", "--workers", "0",  # in-process:
                       "--out", str(tmp_path / "e")]}  # the patched reader is this process's
    p = subprocess.Popen([sys.executable, "-c", _COMMANDS[command], *argv[command]], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env_with_tests(), text=True)
    assert p.stdout.readline() == "v360-test: started\n"
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert p.returncode == rc and "Traceback" not in err and len(lines) == 1, err
    word = "interrupted" if sig == signal.SIGINT else "terminated (SIGTERM)"
    assert lines[0].startswith(("v360: error: ", "v360-export: ")) and word in lines[0], err


def test_the_shipped_array_declarations_are_the_registrys(repo_root):
    """The reader checks zarr.json against manifests/arrays.json (it imports no stage); it must say
    what the product registry declares (`python -m v360.docs` rewrites it)."""
    from v360 import docs
    from v360.product import default_registry
    from v360.pipeline.store.metadata import registry_declarations, shipped_declarations

    text = (repo_root / docs.DECLARATIONS).read_text(encoding="utf-8")
    assert text == docs.array_declarations(default_registry()), "run python -m v360.docs"
    shipped, declared = shipped_declarations(), registry_declarations(default_registry())
    assert [(s, a.name, a.dtype, a.tail, a.per_camera) for s, a in shipped] == \
        [(s, a.name, a.dtype, a.tail, a.per_camera) for s, a in declared]
