"""Every view of task state agrees: the plan, --status, --dry-run, the QA report and the reader.

One store of the framework stages (render -> double) plus the product report; each kind of change
is made in turn (code version, parameter, input file, identity, upstream recomputed), and each view
must give the same state and the same reason, which names what changed.
"""
from __future__ import annotations

import html
import re
import warnings
from pathlib import Path

from v360.pipeline.cli import build as cli
from v360.pipeline.state import state
from v360.pipeline.plan.config import resolve_config
from v360.pipeline.plan import build_plan, inspect_buildings, read_building_list
from v360.framework.registry import load_registry
from v360.pipeline.store.store import Store
from v360.reader import open_dataset

REG = "helpers.framework_stages:state_registry"
REG_V2 = "helpers.framework_stages:state_registry_double_v2"
BUILDING = "synthetic/t3"


def _cli(main, argv, capsys) -> str:
    capsys.readouterr()
    assert main(argv) == 0, capsys.readouterr().err
    return capsys.readouterr().out


def _views(tmp: Path, capsys, reg: str, sets: list[str]) -> dict:
    """{view name: {task id: (state, reason)}} for the double and render tasks of BUILDING."""
    out, rep = str(tmp / "s.zarr"), tmp / "report"
    lst = tmp / "b.txt"
    common = ["--out", out, "--workers", "0", "--quiet", "--registry", reg, "--report", str(rep)]
    for kv in sets:
        common += ["--set", kv]
    tids = [state.task_id(s, "synthetic", "t3", k) for s in ("render", "double") for k in (0, 1)]
    views: dict = {}

    # the plan
    registry = load_registry(reg)
    config = resolve_config(registry, [], sets)
    infos = inspect_buildings(read_building_list(lst), {}, config.pipeline.views_per_shard, registry.sources)
    plan = build_plan(registry, config, infos, Store(out, create=False), out, reg)
    views["plan"] = {t: (plan.tasks[t].state.state, plan.tasks[t].state.reason) for t in tids}

    # --dry-run: "run   <task>: stale: <reason>" (done tasks are not listed)
    dry = _cli(cli.build_main, ["--buildings", str(lst), "--dry-run", *common], capsys)
    got = {}
    for t in tids:
        m = re.search(rf"^run   {re.escape(t)}: (.*)$", dry, re.M)
        if m is None:
            got[t] = ("done", "done")
        elif m.group(1).startswith("stale: "):
            got[t] = ("stale", m.group(1).removeprefix("stale: "))
        else:
            got[t] = ("missing", m.group(1))
    views["dry-run"] = got

    # --status: per stage a count line, then "why: <reason>" lines
    status = _cli(cli.build_main, ["--buildings", str(lst), "--status", *common], capsys)
    got = {}
    for t in tids:
        stage = t.split("/")[0]
        block = re.search(rf"^  {stage} +(.*)\n((?:    .*\n)*)", status, re.M)
        assert block, status
        whys = re.findall(r"^    why: (.*)$", block.group(2), re.M)
        st = "stale" if "stale" in block.group(1) else "done"
        got[t] = (st, whys[0] if st == "stale" and len(whys) == 1 else ("done" if st == "done" else whys))
    views["status"] = got

    # the report (run now, over the store as it is): the building page's "stale because" column
    _cli(cli.stage_main, ["report", "--rerun", "--buildings", str(lst), *common], capsys)
    page = next((rep / "b").glob("synthetic-t3-*.html")).read_text(encoding="utf-8")
    got = {}
    for t in tids:
        stage = t.split("/")[0]
        row = re.search(rf"<tr><td[^>]*>{stage}</td>(.*?)</tr>", page, re.S)
        assert row, page
        cells = re.findall(r"<td[^>]*>(.*?)</td>", row.group(1), re.S)
        why = html.unescape(re.sub("<[^>]+>", "", cells[-1])).strip()
        got[t] = ("stale", why) if why else ("done", "done")
    views["report"] = got

    # the reader: the views it serves (current by their markers) of the shard
    ds = open_dataset(out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # stale views left out are named in a warning
        listed = {v for _, v, _ in ds.index(buildings=[BUILDING], arrays=["twice"])}
    views["reader"] = {t: t.split("/")[0] == "double" and {0, 1} <= listed or t.startswith("render") for t in tids}
    views["_has_data"] = {t: plan.tasks[t].state.has_data for t in tids}
    return views


def _agree(views: dict, expect_state: str, expect_reason: str) -> None:
    plan = views["plan"]
    t = "double/synthetic/t3/shard-0"
    assert plan[t] == (expect_state, plan[t][1]) and expect_reason in plan[t][1], plan
    for name in ("dry-run", "status", "report"):
        for tid in ("double/synthetic/t3/shard-0", "render/synthetic/t3/shard-0"):
            assert views[name][tid] == plan[tid], (name, tid, views[name][tid], plan[tid])
    # the reader serves what is current by the markers alone (state.chain_state): outputs in the store
    # whose recorded upstream outputs are those there now; a change only the config knows of is the plan's
    served = views["_has_data"][t] and "was recomputed" not in plan[t][1]
    assert views["reader"][t] == served, (views["reader"][t], plan[t])


def test_five_views_of_task_state_agree(tmp_path, capsys, fake_sources, one_building):
    lst = one_building  # synthetic/t3: 3 views, 2 per shard -> shards 0 and 1
    sets = ["pipeline.views_per_shard=2"]

    def build(reg=REG):
        argv = ["--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), "--workers", "0", "--quiet",
                "--registry", reg, "--report", str(tmp_path / "report")]
        assert cli.build_main(argv + [a for kv in sets for a in ("--set", kv)]) == 0

    build()
    v = _views(tmp_path, capsys, REG, sets)
    _agree(v, "done", "done")

    # code version of double
    v = _views(tmp_path, capsys, REG_V2, sets)
    _agree(v, "stale", "code version of double changed (1 -> 2)")
    build(REG_V2)

    # a parameter
    sets.append("double.factor=3.0")
    v = _views(tmp_path, capsys, REG_V2, sets)
    _agree(v, "stale", "param double.factor changed (2.0 -> 3.0)")
    build(REG_V2)

    # an input file of the building: render stale naming the file, double stale because of render
    fake_sources.input_files = {"t.house": 250}
    v = _views(tmp_path, capsys, REG_V2, sets)
    assert v["plan"]["render/synthetic/t3/shard-0"] == ("stale", "input file t.house changed (100 -> 250)")
    _agree(v, "stale", "upstream render will be recomputed (it is stale)")
    build(REG_V2)

    # identity: the building's scan names
    fake_sources.scan_prefix = "q"
    v = _views(tmp_path, capsys, REG_V2, sets)
    assert v["plan"]["render/synthetic/t3/shard-0"] == ("stale", "identity changed: scan_names")
    _agree(v, "stale", "identity changed: scan_names")  # double's own slice of data changed too
    build(REG_V2)

    # upstream recomputed: render rerun alone
    capsys.readouterr()
    assert cli.stage_main(["render", "--rerun", "--out", str(tmp_path / "s.zarr"), "--workers", "0", "--quiet",
                           "--registry", REG_V2, "--buildings", str(lst)]
                          + [a for kv in sets for a in ("--set", kv)]) == 0
    v = _views(tmp_path, capsys, REG_V2, sets)
    assert v["plan"]["render/synthetic/t3/shard-0"] == ("done", "done")
    _agree(v, "stale", "upstream render was recomputed")


def test_render_task_never_says_upstream_changed(tmp_path, capsys, fake_sources, one_building):
    """A source task (no upstream) that is stale names its own cause, never its upstream."""
    lst = one_building
    argv = ["--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), "--workers", "0", "--quiet",
            "--registry", REG, "--report", str(tmp_path / "report")]
    assert cli.build_main(argv) == 0
    fake_sources.input_files = {"t.house": 100, "t.obj": 7}
    capsys.readouterr()
    assert cli.build_main(argv + ["--dry-run"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("run   render/")]
    assert lines and all("input file t.obj changed (None -> 7)" in ln for ln in lines), out
    assert "upstream" not in " ".join(lines)


def test_reader_and_plan_agree_on_missing_outputs(tmp_path, one_building):
    """The reader lists a view only where the plan's state says its outputs are in the store."""
    out = tmp_path / "s.zarr"
    argv = ["--buildings", str(one_building), "--out", str(out), "--workers", "0", "--quiet",
            "--registry", REG, "--report", str(tmp_path / "report"), "--set", "pipeline.views_per_shard=2"]
    assert cli.build_main(argv) == 0
    Store(str(out), create=False).delete_marker("double", "synthetic", "t3", 0)
    registry = load_registry(REG)
    config = resolve_config(registry, [], ["pipeline.views_per_shard=2"])
    infos = inspect_buildings(read_building_list(one_building), {}, 2, registry.sources)
    plan = build_plan(registry, config, infos, Store(str(out), create=False), str(out), REG)
    has = {k: plan.tasks[f"double/synthetic/t3/shard-{k}"].state.has_data for k in (0, 1)}
    assert has == {0: False, 1: True} and plan.tasks["double/synthetic/t3/shard-0"].state.state == "missing"
    listed = {v for _, v, _ in open_dataset(str(out)).index(buildings=[BUILDING], arrays=["twice"])}
    assert listed == {v for v in range(3) if has[v // 2]}


def _reader_vs_evaluate(out: Path, lst: Path) -> tuple[dict, dict]:
    """Per view of BUILDING: what the reader says of the array `twice` ("served", or the kind it
    skips the view as) and what the reader should say by evaluate's state of the double task
    holding that view (done -> served, stale -> stale, missing or failed -> unfinished)."""
    registry = load_registry(REG)
    config = resolve_config(registry, [], ["pipeline.views_per_shard=2"])
    infos = inspect_buildings(read_building_list(lst), {}, 2, registry.sources)
    states = state.evaluate(registry, config.params, infos, Store(str(out), create=False))[1]
    ds = open_dataset(str(out))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # stale views left out are named in a warning
        served = {v for _, v, _ in ds.index(buildings=[BUILDING], arrays=["twice"])}
    reader = {v: "served" for v in served}
    reader.update({v: kind for kind, items in ds.skipped.items() for _, v, _ in items})
    as_reader = {state.DONE: "served", state.STALE: "stale", state.MISSING: "unfinished", state.FAILED: "unfinished"}
    expected = {v: as_reader[states[state.task_id("double", "synthetic", "t3", state.shard_of_view(v, 2))].state]
                for v in range(3)}
    return reader, expected


def test_reader_view_of_a_store_agrees_with_evaluate(tmp_path, one_building):
    """The reader's judgement of each view (served, stale, unfinished) is evaluate's for the same store,
    for done, stale (upstream recomputed), failed and missing tasks. Only changes the markers record
    are made: a code or config change no build has acted on is the plan's alone (the reader has no config)."""
    out = tmp_path / "s.zarr"
    argv = ["--buildings", str(one_building), "--out", str(out), "--workers", "0", "--quiet",
            "--registry", REG, "--report", str(tmp_path / "report"), "--set", "pipeline.views_per_shard=2"]
    assert cli.build_main(argv) == 0
    reader, expected = _reader_vs_evaluate(out, one_building)
    assert reader == expected == {0: "served", 1: "served", 2: "served"}

    # stale: render recomputed after double consumed it (both shards)
    assert cli.stage_main(["render", "--rerun", *argv]) == 0
    reader, expected = _reader_vs_evaluate(out, one_building)
    assert reader == expected == {0: "stale", 1: "stale", 2: "stale"}

    # failed (shard 0: its marker deleted first, then the failure recorded, as a failing task does) and
    # missing (shard 1: no marker, no failure record)
    assert cli.build_main(argv) == 0
    store = Store(str(out), create=False)
    store.delete_marker("double", "synthetic", "t3", 0)
    store.write_failure("double", "synthetic", "t3", 0, {"key": "k", "error": "RuntimeError: boom"})
    store.delete_marker("double", "synthetic", "t3", 1)
    registry = load_registry(REG)
    config = resolve_config(registry, [], ["pipeline.views_per_shard=2"])
    infos = inspect_buildings(read_building_list(one_building), {}, 2, registry.sources)
    states = state.evaluate(registry, config.params, infos, store)[1]
    assert [states[f"double/synthetic/t3/shard-{k}"].state for k in (0, 1)] == [state.FAILED, state.MISSING]
    reader, expected = _reader_vs_evaluate(out, one_building)
    assert reader == expected == {0: "unfinished", 1: "unfinished", 2: "unfinished"}

    # shard 0 done again, shard 1 missing: the views split by shard
    assert cli.stage_main(["double", "--buildings", str(one_building), *argv[2:]]) == 0
    store.delete_marker("double", "synthetic", "t3", 1)
    reader, expected = _reader_vs_evaluate(out, one_building)
    assert reader == expected == {0: "served", 1: "served", 2: "unfinished"}


# ============================================================================ the typed marker (issue 26)
import hashlib  # noqa: E402

import google_crc32c  # noqa: E402
import pytest  # noqa: E402

from helpers.store_files import marker_json  # noqa: E402
from v360.pipeline.io.files import Unparsable  # noqa: E402
from v360.pipeline.state.state import BadMarker, Marker, MarkerError, ShardRecord  # noqa: E402


def test_marker_round_trips_and_keeps_its_json_keys():
    raw = marker_json(warnings=[{"message": "w", "view": 0, "camera": 1}], facts={"render_device": {"backend": "cpu"}})
    m = Marker.from_json(raw)
    assert m.to_json() == raw  # the same keys and values as the JSON it was read from
    assert Marker.from_json(m.to_json()) == m
    assert (m.source, m.building_id, m.shard, m.views) == ("synthetic", "b", 0, range(0, 2))
    rec = m.shard_record("depth", "synthetic/b/depth/c/0/0/0/0")
    assert rec == ShardRecord("synthetic/b/depth/c/0/0/0/0", 10, "a" * 64, 12345)
    assert m.shard_record("color", "synthetic/b/color/c/0/0/0/0") is None  # records nothing of color
    assert "records no shard object" in m.shard_record("depth", "synthetic/b/depth/c/1/0/0/0")
    with pytest.raises(Exception):
        m.key = "x"  # frozen


def test_schema_1_markers_are_read_and_their_shards_checked_by_sha256():
    raw = marker_json()
    del raw["schema"]
    del raw["outputs"]["depth"]["shards"][0]["crc32c"]
    m = Marker.from_json(raw)
    assert m.schema == 1 and m.outputs["depth"].shards[0].crc32c is None
    pre16 = marker_json()
    del pre16["schema"], pre16["outputs"]  # markers older than issue 16 record no shard objects
    assert Marker.from_json(pre16).outputs == {}
    # schema 2 must carry the crc32c of every object it wrote
    no_crc = marker_json()
    del no_crc["outputs"]["depth"]["shards"][0]["crc32c"]
    with pytest.raises(MarkerError, match=r"outputs\['depth'\].shards\[0\].crc32c"):
        Marker.from_json(no_crc)


@pytest.mark.parametrize("change, field", [
    (lambda d: [d], "the marker is list"),
    (lambda d: {**d, "inputs": "render/synthetic/b/shard-0"}, "inputs is str"),
    (lambda d: {**d, "inputs": {"render/x": {"key": 3}}}, "inputs['render/x'].key is int"),
    (lambda d: {**d, "outputs": []}, "outputs is list"),
    (lambda d: {**d, "identity": {**d["identity"], "views": "0-2"}}, "identity.views is str"),
    (lambda d: {**d, "identity": {**d["identity"], "views": [2, 1]}}, "identity.views"),
    (lambda d: {**d, "identity": {**d["identity"], "shard": None}}, "identity is dict"),
    (lambda d: {**d, "task": "render/synthetic/b/shard-7"}, "task is str"),
    (lambda d: {**d, "pid": "1"}, "pid is str"),
    (lambda d: {**d, "seconds": True}, "seconds is bool"),
    (lambda d: {**d, "schema": 9}, "schema is int 9"),
    (lambda d: {k: v for k, v in d.items() if k != "key"}, "key is missing"),
    (lambda d: {**d, "warnings": {"a": 1}}, "warnings is dict"),
    (lambda d: {**d, "outputs": {"depth": {"checksummed": True, "shards": [
        {"path": "synthetic/b/depth/../../../etc/passwd", "size": 1, "sha256": None, "crc32c": 1}]}}}, ".path"),
    (lambda d: {**d, "outputs": {"depth": {"checksummed": True, "shards": [
        {"path": "synthetic/b/color/c/0/0/0/0", "size": 1, "sha256": None, "crc32c": 1}]}}}, ".path"),
    (lambda d: {**d, "outputs": {"depth": {"checksummed": True, "shards": [
        {"path": "synthetic/b/depth/c/0/0/0/0", "size": 1, "sha256": "xyz", "crc32c": 1}]}}}, ".sha256"),
    (lambda d: {**d, "outputs": {"depth": {"checksummed": True, "shards": [
        {"path": "synthetic/b/depth/c/0/0/0/0", "size": None, "sha256": None, "crc32c": 1}]}}}, "shards[0] is dict"),
])
def test_marker_from_json_says_what_is_wrong(change, field):
    with pytest.raises(MarkerError) as e:
        Marker.from_json(change(marker_json()), "completion marker M.json")
    assert str(e.value).startswith("completion marker M.json: ") and field in str(e.value), str(e.value)


def test_load_marker_makes_damage_of_what_does_not_parse_or_validate():
    assert state.load_marker(None, "m.json") is None
    torn = state.load_marker(Unparsable("is not valid JSON (Expecting value at line 1 column 1)"), "m.json")
    assert torn == BadMarker("m.json", "completion marker m.json is not valid JSON (Expecting value at line 1 column 1)")
    bad = state.load_marker({**marker_json(), "inputs": "x"}, "m.json")
    assert isinstance(bad, BadMarker) and "inputs is str" in bad.why
    assert isinstance(state.load_marker(marker_json(), "m.json"), Marker)
    # a failure record that is no object is still a failure, with a text error
    assert state.load_failure([1]) == {"error": "(its failure record is unreadable)"}
    assert state.load_failure({"error": 3}) == {"error": "3"}


def test_a_marker_is_its_own_task_only():
    m = Marker.from_json(marker_json(views=(0, 2)))
    assert state.not_its_task(m, "render/synthetic/b/shard-0", range(0, 2)) == ""
    assert "is task render/synthetic/b/shard-0's" in state.not_its_task(m, "render/synthetic/b/shard-1")
    assert "is task render/synthetic/b/shard-0's" in state.not_its_task(m, "render/synthetic/c/shard-0")
    assert "is task render/synthetic/b/shard-0's" in state.not_its_task(m, "double/synthetic/b/shard-0")
    assert "records views 0-1, the task holds views 0-2" in state.not_its_task(m, "render/synthetic/b/shard-0",
                                                                                range(0, 3))


def test_shard_mismatch_checks_presence_size_and_digest():
    data, other = b"x" * 100, b"y" * 100
    rec = ShardRecord("p", 100, hashlib.sha256(data).hexdigest(), google_crc32c.value(data))
    crc = google_crc32c.value  # the digest function of the array (shards.content_crc32c for v360's shards)
    assert state.shard_mismatch(data, rec, crc) == ""
    assert "crc32c differs" in state.shard_mismatch(other, rec, crc)  # same size, another object: a swap
    assert state.shard_mismatch(None, rec, crc) == "is missing"
    assert state.shard_mismatch(data[:50], rec, crc) == "has 50 bytes, the task wrote 100"
    assert "sha256 differs" in state.shard_mismatch(other, rec)  # no digest function given: the sha256
    old = ShardRecord("p", 100, rec.sha256, None)  # schema 1: the sha256 decides
    assert state.shard_mismatch(data, old, crc) == "" and "sha256 differs" in state.shard_mismatch(other, old, crc)
    absent = ShardRecord("p", None, None, None)
    assert state.shard_mismatch(None, absent) == "" and "wrote none there" in state.shard_mismatch(data, absent)


def test_adding_the_digest_changes_no_task_key(tmp_path, one_building):
    """The key covers what a task is (stage, version, params, upstream keys, identity), never what it
    wrote: markers of schema 1 (no crc32c) stay done, with the same keys as a fresh build's."""
    import json

    out = tmp_path / "s.zarr"
    argv = ["--buildings", str(one_building), "--out", str(out), "--workers", "0", "--quiet",
            "--registry", REG, "--report", str(tmp_path / "report"), "--set", "pipeline.views_per_shard=2"]
    assert cli.build_main(argv) == 0
    keys = {}
    for p in (out / "_v360/markers/synthetic/t3").rglob("shard-*.json"):
        m = json.loads(p.read_text())
        keys[p.name, p.parent.name] = m["key"]
        del m["schema"]  # as written before issue 26
        for rec in m["outputs"].values():
            for s in rec["shards"]:
                s.pop("crc32c")
        p.write_text(json.dumps(m))
    registry = load_registry(REG)
    config = resolve_config(registry, [], ["pipeline.views_per_shard=2"])
    infos = inspect_buildings(read_building_list(one_building), {}, 2, registry.sources)
    expected, states = state.evaluate(registry, config.params, infos, Store(str(out), create=False))
    shard_tasks = {t: s for t, s in states.items() if expected[t].source is not None}
    assert shard_tasks and all(s.state == state.DONE and s.marker.schema == 1 for s in shard_tasks.values())
    assert sorted(keys.values()) == sorted(expected[t].key for t in shard_tasks)
