"""tests/helpers/compare_stores.py (the equality check of a refactoring: two builds, array for array
and marker key for marker key) on two tiny stores of the framework's test stages: equal when built
alike, and each kind of difference found."""
from __future__ import annotations

import json

import zarr

from v360.pipeline.cli import build as cli

from helpers.compare_stores import compare_stores, json_differences

REG = "helpers.framework_stages:framework_registry"


def _build(tmp_path, name: str) -> str:
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t5\nsynthetic/t3\n")
    out = tmp_path / name
    assert cli.build_main(["--buildings", str(lst), "--out", str(out), "--workers", "0", "--quiet",
                           "--registry", REG, "--set", "pipeline.views_per_shard=2"]) == 0
    return str(out)


def test_two_builds_are_equal_and_each_difference_is_found(tmp_path):
    a, b = _build(tmp_path, "a.zarr"), _build(tmp_path, "b.zarr")
    r = compare_stores(a, b)
    assert r["differences"] == [], r["differences"]
    assert r["arrays"] == 6 and r["groups"] == 4  # depth, twice, colsum of two buildings; root, synthetic/, 2 buildings
    assert r["markers"] == 2 * (3 + 2) + 1  # render and double per shard (t5: 3 shards, t3: 2), the summary

    arr = zarr.open_array(store=f"{b}/synthetic/t3/twice", mode="r+")  # one value of one array
    arr[1, 2, 0, 0] = arr[1, 2, 0, 0] + 1
    r = compare_stores(a, b)
    assert r["differences"] == ["synthetic/t3/twice: 1 value(s) differ, first at (1, 2, 0, 0)"], r["differences"]
    arr[1, 2, 0, 0] = arr[1, 2, 0, 0] - 1
    assert compare_stores(a, b)["differences"] == []

    rel = "_v360/markers/synthetic/t5/double/shard-00001.json"
    marker = json.loads((tmp_path / "b.zarr" / rel).read_text())
    marker["identity"]["extra"] = 1  # one key more, deep inside
    marker["host"] = "elsewhere"  # a volatile value: not a difference
    (tmp_path / "b.zarr" / rel).write_text(json.dumps(marker))
    assert compare_stores(a, b)["differences"] == [f"{rel}: identity.extra: key only in B"]
    del marker["identity"]["extra"], marker["pid"]  # a volatile key is still a key
    (tmp_path / "b.zarr" / rel).write_text(json.dumps(marker))
    assert compare_stores(a, b)["differences"] == [f"{rel}: pid: key only in A"]


def test_json_differences_names_values_and_types():
    assert json_differences({"a": [1, 2], "b": 1}, {"a": [1, 3], "b": 1.0}) == ["a[1]: 2 != 3", "b: 1 != 1.0"]
    assert json_differences({"inputs": {"x": {"output_id": "1"}}}, {"inputs": {"x": {"output_id": "2"}}}) == []
    assert json_differences([1], [1, 2]) == [": [1] != [1, 2]"]
