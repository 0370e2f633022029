"""The reader API on directly written stores (tests/helpers/qa_store.py): samples per conventions.md,
metadata, filters and splits, convention helpers, the optional torch adapter, the docs snippet."""
from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from helpers import qa_store
from v360 import conventions
from v360.reader import (CONTRACT_ARRAYS, ReaderError, boundary_rows, depth_to_point_cloud, direction_to_pixel,
                         open_dataset, pixel_to_direction, sample_point_cloud, split_of)

ROOT = Path(__file__).resolve().parents[1]
TYPES = {"color": ("uint8", ("H", "W", 3)), "depth": ("float32", ("H", "W")), "normal": ("float32", ("H", "W", 3)),
         "semantic": ("uint8", ("H", "W")), "nyu40": ("uint8", ("H", "W")), "layout": ("uint8", ("H", "W")),
         "boundary_top": ("float32", ("W",)), "boundary_bottom": ("float32", ("W",)),
         "boundary_top_valid": ("bool", ("W",)), "boundary_bottom_valid": ("bool", ("W",)),
         "depth_valid": ("bool", ("H", "W"))}


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("reader") / "360v.zarr"
    qa_store.make_store(path)
    return path


@pytest.fixture(scope="module")
def ds(store_path):
    return open_dataset(str(store_path))


def test_open_lists_buildings_views_cameras(ds, store_path):
    assert ds.buildings == sorted(f"{s}/{b}" for s, b, _, _ in qa_store.DEMO)
    assert ds.views["synthetic/box_room"] == 5 and ds.views["matterport3d/17DRP5sb8fy"] == 3
    assert ds.cameras == ("center", "down", "up", "right")
    assert len(ds) == 4 * sum(n for _, _, n, _ in qa_store.DEMO)
    assert "6 buildings" in repr(ds)
    by_url = open_dataset(store_path.as_uri())  # URLs go through fsspec (file:// here)
    assert by_url.buildings == ds.buildings and by_url.index() == ds.index()
    with pytest.raises(ReaderError, match="not a v360 store"):
        import zarr

        zarr.open_group(str(store_path.parent / "foreign.zarr"), mode="w")
        open_dataset(store_path.parent / "foreign.zarr")


def test_sample_arrays_follow_the_conventions(ds):
    H, W = qa_store.H, 2 * qa_store.H
    s = ds.sample("synthetic/box_room", 2, "right")
    assert set(CONTRACT_ARRAYS) <= set(s)
    for name, (dtype, tail) in TYPES.items():
        assert s[name].dtype == np.dtype(dtype), name
        assert s[name].shape == tuple({"H": H, "W": W}.get(t, t) for t in tail), name
    cam = qa_store.scan_xyz(5)[2] + conventions.rig_offsets(0.26)[3]
    expect = qa_store.render_view(cam)
    for name in CONTRACT_ARRAYS:
        np.testing.assert_array_equal(s[name], expect[name], err_msg=name)
    # metadata
    assert s["building"] == "synthetic/box_room" and s["split"] == "demo" and s["view"] == 2
    assert s["camera"] == "right" and s["camera_index"] == 3 and s["scan_name"] == "scan02"
    np.testing.assert_allclose(s["position"], qa_store.scan_xyz(5)[2])
    np.testing.assert_allclose(s["camera_center"], cam)
    np.testing.assert_allclose(s["rig_offsets"], conventions.rig_offsets(0.26))
    assert s["baseline_m"] == 0.26 and (s["height"], s["width"]) == (H, W)
    v = s["validity"]
    assert v["layout_usable"] is True and v["valid_top_fraction"] == pytest.approx(7 / 8)
    assert v["valid_bottom_fraction"] == pytest.approx(13 / 16) and v["depth_valid_fraction"] == 1.0
    # camera by index == by name; tuple building names; every array on request
    same = ds.sample(("synthetic", "box_room"), 2, 3)
    np.testing.assert_array_equal(same["depth"], s["depth"])
    full = ds.sample("synthetic/box_room", 0, 0, arrays="all")
    assert {"matte_confidence", "boundary_bottom_raw", "layout_usable", "matte_label"} <= set(full)
    only = ds.sample("synthetic/box_room", 0, 0, arrays=["depth"])
    assert "depth" in only and "color" not in only and "validity" in only


def test_sample_errors_name_the_problem(ds):
    with pytest.raises(ReaderError, match="no building 'synthetic/nope'"):
        ds.sample("synthetic/nope", 0, 0)
    with pytest.raises(ReaderError, match="view 9 out of range"):
        ds.sample("synthetic/box_room", 9, 0)
    with pytest.raises(ReaderError, match="unknown camera 'left'"):
        ds.sample("synthetic/box_room", 0, "left")
    with pytest.raises(ReaderError, match="no array 'nope'"):
        ds.sample("synthetic/box_room", 0, 0, arrays=["nope"])
    with pytest.raises(ReaderError, match="unknown split"):
        ds.index(split="training")


def test_iteration_filters(ds):
    everything = ds.index(done_only=False)
    assert len(everything) == len(ds)
    done = ds.index()
    # the failed building has no markers; half_done's second shard (views 2, 3) lacks validity
    assert not any(b == "synthetic/broken" for b, _, _ in done)
    assert {v for b, v, _ in done if b == "synthetic/half_done"} == {0, 1}
    assert len(done) == 4 * (5 + 3 + 2 + 2 + 2)
    # only the render arrays: half_done is complete for them
    assert {v for b, v, _ in ds.index(arrays=["color", "depth"]) if b == "synthetic/half_done"} == {0, 1, 2, 3}
    assert {b for b, _, _ in ds.index(source="matterport3d")} == {"matterport3d/17DRP5sb8fy"}
    assert {b for b, _, _ in ds.index(split="train")} == {"matterport3d/17DRP5sb8fy"}
    assert {b for b, _, _ in ds.index(split="test")} == {"stanford2d3d/area_5a"}
    assert ds.index(split="val") == []
    assert {s["camera"] for s in ds.samples(buildings=["synthetic/box_room"], cameras=["center"])} == {"center"}
    samples = list(ds.samples(source="stanford2d3d", layout_valid=True))
    assert len(samples) == 2 * 4 and all(s["validity"]["layout_usable"] for s in samples)
    assert all(s["split"] == "test" for s in samples)
    assert len(list(iter(ds))) == len(done)


def test_layout_valid_filter_drops_unusable_views(tmp_path):
    store = qa_store.make_store(tmp_path / "s.zarr", buildings=(("synthetic", "box_room", 3, None),))
    a = store.array("synthetic", "box_room", "layout_usable")
    usable = np.ones((3, 4), bool)
    usable[1, 2] = False
    a[:] = usable
    ds = open_dataset(store)  # a Store works too
    idx = ds.index(layout_valid=True)
    assert ("synthetic/box_room", 1, 2) not in idx and len(idx) == 11


def test_layout_kind_filter(tmp_path):
    """Issue 25: views filter on their layout_kind (codes or names); the metadata carries it."""
    store = qa_store.make_store(tmp_path / "s.zarr", buildings=(("synthetic", "box_room", 3, None),))
    kind = np.ones((3, 4), np.uint8)
    kind[1] = 2  # a sloped-ceiling view
    kind[2] = 4  # several floor levels
    store.array("synthetic", "box_room", "layout_kind")[:] = kind
    ds = open_dataset(store)
    assert {v for _, v, _ in ds.index(layout_kinds=["flat"])} == {0}
    assert {v for _, v, _ in ds.index(layout_kinds=("flat", "sloped"))} == {0, 1}
    assert {v for _, v, _ in ds.index(layout_kinds=4)} == {2} and ds.index(layout_kinds=[3]) == []
    assert ds.sample("synthetic/box_room", 1, 0)["validity"]["layout_kind"] == 2
    assert len(list(ds.samples(layout_kinds="sloped"))) == 4
    with pytest.raises(ReaderError, match="unknown layout kind 'vaulted'"):
        ds.index(layout_kinds=["vaulted"])


def test_splits():
    assert split_of("matterport3d", "17DRP5sb8fy") == "train"
    assert split_of("matterport3d", "2azQ1b91cZZ") == "val"
    assert split_of("matterport3d", "2t7WUuJeko7") == "test"
    assert split_of("matterport3d", "notascene") == "unknown"
    for area, split in (("area_1", "train"), ("area_2", "train"), ("area_3", "train"), ("area_4", "train"),
                        ("area_6", "train"), ("area_5a", "test"), ("area_5b", "test"), ("area_7", "unknown")):
        assert split_of("stanford2d3d", area) == split, area
    assert split_of("synthetic", "box_room") == "demo"


def test_helpers_reuse_the_conventions(ds):
    H = qa_store.H
    d = pixel_to_direction(np.array([0, 3 * H // 2, 17]), np.array([0, H // 2, 5]), H)
    np.testing.assert_allclose(d, conventions.pixel_directions(H)[[0, H // 2, 5], [0, 3 * H // 2, 17]])
    u, v = direction_to_pixel(d, H)
    np.testing.assert_allclose(u, [0, 3 * H // 2, 17], atol=1e-9)
    np.testing.assert_allclose(v, [0, H // 2, 5], atol=1e-9)
    # point clouds of two views land on the same room surfaces, in the building frame
    for view, cam in ((0, "center"), (3, "up")):
        s = ds.sample("synthetic/box_room", view, cam)
        pts, rgb = sample_point_cloud(s, with_color=True)
        assert pts.shape == (H * 2 * H, 3) and rgb.shape == pts.shape and rgb.dtype == np.uint8
        dist = np.minimum(np.abs(pts - qa_store.ROOM_LO), np.abs(pts - qa_store.ROOM_HI)).min(axis=1)
        assert dist.max() < 1e-4
        assert (pts >= qa_store.ROOM_LO - 1e-4).all() and (pts <= qa_store.ROOM_HI + 1e-4).all()
    depth = np.ones((2, 4), np.float32)
    depth[0, 0] = 0
    assert depth_to_point_cloud(depth, np.zeros(3)).shape == (7, 3)
    valid = np.ones((2, 4), bool)
    valid[1, 1] = False
    assert depth_to_point_cloud(depth, np.zeros(3), valid).shape == (6, 3)
    # boundary theta -> row: the ceiling ends at the top boundary's row in every valid column
    s = ds.sample("synthetic/box_room", 0, "center")
    rows = boundary_rows(s["boundary_top"], H, s["boundary_top_valid"])
    cols = np.nonzero(np.isfinite(rows))[0]
    assert cols.size == 7 * 2 * H // 8 and np.isnan(rows[~s["boundary_top_valid"]]).all()
    ceiling_rows = (s["semantic"] == 3).sum(axis=0)
    assert np.abs(ceiling_rows[cols] - rows[cols]).max() <= 1.0
    np.testing.assert_allclose(boundary_rows(np.array([np.pi / 2]), H), [H / 2])


def test_torch_adapter_without_torch(ds):
    import v360.reader as reader

    if reader._HAVE_TORCH:
        pytest.skip("torch is installed; see test_torch_adapter")
    with pytest.raises(ImportError, match="needs PyTorch"):
        ds.torch_dataset()


def test_torch_adapter(store_path, monkeypatch):
    """With a real torch if installed, else with a minimal stand-in module (torch is not a dependency)."""
    import v360.reader as reader

    if importlib.util.find_spec("torch") is None:
        torch = types.ModuleType("torch")
        utils, data = types.ModuleType("torch.utils"), types.ModuleType("torch.utils.data")

        class Dataset:  # the real base class has no behaviour we rely on
            pass

        class Tensor:
            def __init__(self, a):
                self.array = a

        data.Dataset = Dataset
        torch.utils, utils.data = utils, data
        torch.from_numpy = Tensor
        torch.Tensor = Tensor
        for name, mod in (("torch", torch), ("torch.utils", utils), ("torch.utils.data", data)):
            monkeypatch.setitem(sys.modules, name, mod)
    try:
        importlib.reload(reader)
        import torch

        ds = reader.open_dataset(str(store_path))
        tds = ds.torch_dataset(split="test", layout_valid=True, arrays=["depth", "color"])
        assert isinstance(tds, torch.utils.data.Dataset) and len(tds) == 8
        item = tds[3]
        assert isinstance(item["depth"], torch.Tensor) and isinstance(item["color"], torch.Tensor)
        assert item["building"] == "stanford2d3d/area_5a" and item["camera"] == "right"
        assert isinstance(item["camera_center"], torch.Tensor)
    finally:
        monkeypatch.undo()
        importlib.reload(reader)


def test_reader_never_imports_blender(store_path):
    code = ("import sys; from v360.reader import open_dataset; ds = open_dataset(sys.argv[1]); "
            "s = ds.sample(ds.buildings[0], 0, 0); "
            "bad = [m for m in ('bpy', 'dask', 'distributed', 'v360.render.stage', 'v360.render.scene') if m in sys.modules]; "
            "print('BAD', bad) if bad else print('OK')")
    r = subprocess.run([sys.executable, "-c", code, str(store_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "OK", r.stdout + r.stderr


def test_docs_snippet_runs_on_a_store(store_path, tmp_path, monkeypatch, capsys):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    snippet = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert len(snippet.strip().splitlines()) == 5
    (tmp_path / "out").mkdir()
    os.symlink(store_path, tmp_path / "out" / "360v.zarr")
    monkeypatch.chdir(tmp_path)
    exec(compile(snippet, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "matterport3d/17DRP5sb8fy" in out and "(32, 64, 3)" in out and "layout_usable" in out
