"""The read side on the product's own arrays (issue 16): a store built by the real stages (Blender
render to validity) on the synthetic box room, at the smallest size the pipeline tests use, is built
once and copied per case. For one array of each kind the product writes, a shard is deleted,
truncated or bit-flipped; each case states what the reader, `--status`, `--verify` and a rebuild
do, and the rebuilt store equals the clean one array for array.

(tests/test_read_side.py runs the same cases, and the stale-view, temp-file and fsspec ones, on the
framework's test stages; v360-export needs 256 rows, so its damage case is there too.)
"""
from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import zarr

from helpers.store_files import building_arrays, task_marker
from v360.errors import DamagedDataError
from v360.pipeline.cli import build as cli
from v360.reader import open_dataset

pytestmark = [pytest.mark.slow, pytest.mark.blender]

BUILDING = "synthetic/box_room"
SMALL = ["--set", "render.height=32", "--set", "render.samples=1", "--set", "pipeline.views_per_shard=1"]
# array: (the stage that writes it, its dtype, its per-view shape in the store at H=32, K=matte ranks)
KINDS = {
    "depth": ("render", "float32", "H W"),               # per pixel, float
    "matte_label": ("render", "int32", "H W K"),         # per pixel and rank, int
    "semantic": ("label_remap", "uint8", "H W"),         # per pixel, class ids
    "depth_valid": ("validity", "bool", "H W"),          # per pixel mask
    "boundary_top": ("edge_scan", "float32", "W"),       # per column
    "boundary_top_valid": ("validity", "bool", "W"),     # per column mask
    "plane_fit": ("bottom_boundary", "float32", "6"),    # a small vector per view
    "bottom_reason": ("validity", "uint8", ""),          # one scalar per view
}


def _args(store: Path, src: Path, lst: Path, *extra: str) -> list[str]:
    return ["--buildings", str(lst), "--out", str(store), "--data-root", f"synthetic={src}", "--workers", "0",
            "--quiet", *SMALL, *extra]


def arrays(store: Path) -> dict:
    return building_arrays(store, BUILDING)


def marker(store: Path, stage: str, shard: int) -> dict | None:
    return task_marker(store, BUILDING, stage, shard)


def _build(root: Path, height: int) -> tuple[Path, Path, Path, list[str]]:
    """The building built into root/store.zarr at `height` rows: (store, sources, list, build args)."""
    lst = root / "buildings.txt"
    lst.write_text(f"{BUILDING}\n")
    store, src = root / "store.zarr", root / "src"
    args = [a.replace("render.height=32", f"render.height={height}") for a in _args(store, src, lst)]
    assert cli.build_main(args) == 0
    return store, src, lst, args


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    store, src, lst, _ = _build(tmp_path_factory.mktemp("product"), 32)
    return store, src, lst, arrays(store)


def test_the_kinds_are_the_products(built):
    store, _, _, clean = built
    g = zarr.open_group(str(store), mode="r")[BUILDING]
    k = int(g["matte_label"].shape[-1])
    dims = {"H": 32, "W": 64, "K": k, "6": 6}
    for name, (stage, dtype, shape) in KINDS.items():
        a = g[name]
        assert str(a.dtype) == dtype, name
        assert a.shape[2:] == tuple(dims[d] for d in shape.split()), (name, a.shape)  # (view, camera, ...)
        assert name in marker(store, stage, 0)["outputs"], (name, stage)
    assert clean["depth"].shape[0] >= 2  # a damaged view 0 leaves others to read


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "delete":
        path.unlink()
    elif how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    else:  # one bit in the first chunk (it starts the shard; the index sits at the end)
        b = bytearray(data)
        b[min(10, len(b) // 4)] ^= 0x10
        path.write_bytes(bytes(b))


@pytest.mark.parametrize("how", ["delete", "truncate", "bitflip"])
@pytest.mark.parametrize("array", list(KINDS))
def test_damaged_product_shard_is_named_and_a_build_repairs_it(built, tmp_path, array, how, capsys):
    clean_store, src, lst, clean = built
    store = tmp_path / "store.zarr"
    shutil.copytree(clean_store, store, symlinks=True)
    stage = KINDS[array][0]
    (rec,) = marker(store, stage, 0)["outputs"][array]["shards"]  # view 0's shard, as its marker records it
    f = store / rec["path"]
    _damage(f, how)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(str(store))
        errors = []
        for cam in ds.cameras:
            try:
                ds.sample(BUILDING, 0, cam, arrays=[array])
            except DamagedDataError as e:
                errors.append(str(e))
        assert errors, f"{how} {array}: no camera of view 0 raised"
        msg = errors[0]
        assert array in msg and BUILDING in msg and "view 0" in msg and rec["path"] in msg, msg
        np.testing.assert_array_equal(ds.sample(BUILDING, 1, 0, arrays=[array])[array], clean[array][1, 0])
        if how != "bitflip":  # missing or cut: seen before the read, so samples() leaves view 0 out
            views = {s["view"] for s in ds.samples(arrays=[array])}
            assert 0 not in views and 1 in views
            assert {v for _, v, _ in ds.skipped["damaged"]} == {0}

    capsys.readouterr()
    assert cli.build_main(_args(store, src, lst, "--status")) == 0
    out = capsys.readouterr().out
    if how != "bitflip":
        assert "damaged: shard file" in out and rec["path"] in out, out

    if how == "bitflip":
        assert cli.build_main(["--verify", "--quick", "--out", str(store)]) == 0
        capsys.readouterr()
    assert cli.build_main(["--verify", "--out", str(store)]) == 1
    out = capsys.readouterr().out
    assert f"{BUILDING}: 1 damaged task(s)" in out and f"{stage} shard 0:" in out, out
    assert marker(store, stage, 0) is None  # the next build redoes the task and its downstream

    assert cli.build_main(_args(store, src, lst)) == 0
    now = arrays(store)
    assert now.keys() == clean.keys()
    for name in clean:
        np.testing.assert_array_equal(now[name], clean[name], err_msg=name)
    assert cli.build_main(["--verify", "--out", str(store)]) == 0


@pytest.mark.parametrize("meta", ["root", "building", "depth", "boundary_top_valid"])
def test_a_lost_zarr_json_of_the_product_store_is_named_and_repaired(built, tmp_path, meta, capsys):
    clean_store, src, lst, clean = built
    store = tmp_path / "store.zarr"
    shutil.copytree(clean_store, store, symlinks=True)
    where = {"root": store, "building": store / BUILDING}.get(meta, store / BUILDING / meta)
    (where / "zarr.json").unlink()
    if meta != "root":  # (a lost root zarr.json leaves zarr nothing to open: a build repairs it first)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            ds = open_dataset(str(store))
            if meta == "building":
                assert ds.buildings == [] and ds.damaged_buildings == [BUILDING]
                assert any("no zarr.json" in str(w.message) for w in seen)
            else:
                with pytest.raises(DamagedDataError, match=meta):
                    ds.sample(BUILDING, 0, 0, arrays=[meta, "depth" if meta != "depth" else "color"])
                assert list(ds.samples(arrays=[meta])) == []
        capsys.readouterr()
        assert cli.build_main(_args(store, src, lst, "--status")) == 0
        assert "zarr.json" in capsys.readouterr().out
        assert cli.build_main(["--verify", "--quick", "--out", str(store)]) == 1
    assert cli.build_main(_args(store, src, lst)) == 0
    now = arrays(store)
    assert now.keys() == clean.keys()
    for name in clean:
        np.testing.assert_array_equal(now[name], clean[name], err_msg=name)
    assert cli.build_main(["--verify", "--out", str(store)]) == 0
    assert open_dataset(str(store)).buildings == [BUILDING]


@pytest.fixture(scope="module")
def built256(tmp_path_factory):
    """The same building at 256 rows, the size v360-export's 3d60 layout takes."""
    store, _, _, args = _build(tmp_path_factory.mktemp("product256"), 256)
    return store, args


@pytest.mark.parametrize("array", ["depth", "depth_valid"])
@pytest.mark.parametrize("how", ["delete", "truncate", "bitflip"])
def test_export_names_a_damaged_product_view_and_exports_it_after_the_rebuild(built256, tmp_path, how, array,
                                                                              capsys):
    from v360.export.cli import main as export_main

    clean_store, build_args = built256
    store = tmp_path / "store.zarr"
    shutil.copytree(clean_store, store, symlinks=True)
    args = [str(store) if a == str(clean_store) else a for a in build_args]
    (rec,) = marker(store, KINDS[array][0], 0)["outputs"][array]["shards"]
    _damage(store / rec["path"], how)
    out = tmp_path / "export"
    export = ["--store", str(store), "--format", "3d60", "--no-progress", "--out", str(out)]
    capsys.readouterr()
    assert export_main(export) == 1
    said = capsys.readouterr()
    err = said.err
    if how == "bitflip":  # found by the chunk's checksum when the view is read
        assert f"FAILED {BUILDING} 0:" in err and "DamagedDataError" in err and rec["path"] in err, err
    else:  # found before the read: left out and named
        assert "1 views are damaged" in err and f"{BUILDING} view 0" in err, err
    # the other view is exported; a damaged one found before the read is not counted as selected
    summary = "1 of 2 views exported" if how == "bitflip" else "1 of 1 views exported"
    assert summary in said.out and ("1 failed" if how == "bitflip" else "1 damaged") in said.out, said.out
    assert cli.build_main(["--verify", "--out", str(store)]) == 1
    assert cli.build_main(args) == 0
    capsys.readouterr()
    assert export_main(export) == 0
    said = capsys.readouterr().out
    assert "2 of 2 views exported" in said and "0 failed" in said and "0 damaged" in said, said
