"""The driver at scale (issue 17): the ready-task bookkeeping, scene-affine scheduling on a local
dask cluster, lost workers (a task whose worker dies twice), marker snapshots on the store
(bench/driver.py --smoke runs in tests/test_benches.py).

Stages: tests/helpers/driver_stages.py (no Blender)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from v360.pipeline.cli import build as cli
from v360.pipeline.plan.plan import PlannedTask
from v360.pipeline.run import tasks
from v360.pipeline.run.placement import shard_chain
from v360.pipeline.run.placement import building_placement
from v360.pipeline.run.schedule import Schedule, Submit, TaskErred, TaskFinished
from v360.pipeline.state.state import BadMarker
from v360.pipeline.store.store import Store
from v360.pipeline.plan.plan import TaskSpec

from helpers.env import env_with_tests

ROOT = Path(__file__).resolve().parents[1]
SCENE = "helpers.driver_stages:scene_registry"
CHAIN = "helpers.driver_stages:chain_registry"


def _task(stage, building, shard, ups=(), views=(0, 1)) -> PlannedTask:
    source, bid = (None, None) if building is None else ("synthetic", building)
    spec = TaskSpec(stage=stage, source=source, building_id=bid, shard=shard, view_start=views[0],
                    view_stop=views[1], key="k", upstream=(), store="", registry="", params={}, dims={},
                    scope="dataset" if building is None else "shard")
    return PlannedTask(spec=spec, upstream_ids=list(ups), action="run", reason="missing",
                       building=None if building is None else f"synthetic/{building}")


def _chain_todo(buildings=("a", "b"), shards=2) -> dict:
    todo = {}
    for b in buildings:
        for k in range(shards):
            r = _task("render", b, k)
            d = _task("double", b, k, ups=[r.id])
            todo[r.id], todo[d.id] = r, d
    rep = _task("summary", None, None, ups=[t for t in todo if t.startswith("double")])
    todo[rep.id] = rep
    return todo


def _released(instructions) -> list[str]:
    return [i.tid for i in instructions if isinstance(i, Submit)]


def test_schedule_releases_each_dependent_once_and_the_report_last():
    todo = _chain_todo()
    s = Schedule(todo)
    first = _released(s.start())
    assert first == [t for t in todo if t.startswith("render/")]
    released = list(first)
    for tid in list(first):
        released += _released(s.handle(TaskFinished(tid)))
    assert sorted(released[len(first):]) == sorted(t for t in todo if t.startswith("double/"))
    doubles = [t for t in todo if t.startswith("double/")]
    for tid in doubles[:-1]:
        assert _released(s.handle(TaskFinished(tid))) == []  # the report waits for every other task
    assert _released(s.handle(TaskFinished(doubles[-1]))) == ["summary"]
    assert len(set(released + ["summary"])) == len(todo)


def test_schedule_failure_skips_downstream_and_still_releases_the_report():
    todo = _chain_todo()
    s = Schedule(todo, keep_going=True)
    s.start()
    assert _released(s.handle(TaskErred("render/synthetic/a/shard-0", "RuntimeError: x"))) == []
    assert s.result.skipped == {"double/synthetic/a/shard-0": "upstream render/synthetic/a/shard-0 failed"}
    for tid in ("render/synthetic/a/shard-1", "render/synthetic/b/shard-0", "render/synthetic/b/shard-1"):
        s.handle(TaskFinished(tid))
    out = []
    for tid in ("double/synthetic/a/shard-1", "double/synthetic/b/shard-0", "double/synthetic/b/shard-1"):
        out += _released(s.handle(TaskFinished(tid)))
    assert out == ["summary"]  # failures included: the report runs over partial results


def test_building_placement_balances_views_and_keeps_a_building_on_one_worker():
    todo = {}
    for b, n in (("big", 5), ("mid", 4), ("s1", 3), ("s2", 2)):
        for k in range(n):
            t = _task("render", b, k)
            todo[t.id] = t
    place = building_placement(todo, {"w1": 1, "w2": 1})
    assert place["synthetic/big"] != place["synthetic/mid"]
    load = {"w1": 0, "w2": 0}
    for b, n in (("big", 5), ("mid", 4), ("s1", 3), ("s2", 2)):
        load[place[f"synthetic/{b}"]] += n
    assert sorted(load.values()) == [7, 7]
    assert building_placement(todo, {"w1": 1}) == {}  # one worker: nothing to choose


def test_building_placement_only_on_workers_offering_the_resources_the_renders_ask_for():
    import dataclasses

    todo = {}
    for b, n in (("big", 5), ("mid", 4), ("s1", 3)):
        for k in range(n):
            t = _task("render", b, k)
            t.spec = dataclasses.replace(t.spec, resources=(("GPU", 1),))
            todo[t.id] = t
    slots = {"cpu1": 1, "gpu1": 1, "cpu2": 1}
    place = building_placement(todo, slots, {"cpu1": {}, "gpu1": {"GPU": 1.0}, "cpu2": {"OTHER": 1.0}})
    assert place == {"synthetic/big": "gpu1", "synthetic/mid": "gpu1", "synthetic/s1": "gpu1"}
    assert building_placement(todo, slots, {"cpu1": {}, "gpu1": {}, "cpu2": {}}) == {}  # nowhere to tie them


def test_shard_chain_takes_the_later_tasks_of_the_shard_whose_upstream_is_done_or_in_it():
    r = _task("render", "a", 0)
    m = _task("matte", "a", 0, ups=[r.id])
    c = _task("crf", "a", 0, ups=[m.id])
    x = _task("cross", "a", 0, ups=[c.id, "other/synthetic/a/shard-1"])  # waits on a task outside the chain
    v = _task("valid", "a", 0, ups=[c.id])
    todo = {t.id: t for t in (r, m, c, x, v)}
    todo["other/synthetic/a/shard-1"] = _task("other", "a", 1)
    members = [m.id, c.id, x.id, v.id]
    assert shard_chain(todo, members, m.id, {r.id}.__contains__, lambda t: False) == [m.id, c.id, v.id]
    done = {r.id, "other/synthetic/a/shard-1"}
    assert shard_chain(todo, members, m.id, done.__contains__, lambda t: False) == [m.id, c.id, x.id, v.id]
    assert shard_chain(todo, members, m.id, done.__contains__, {c.id}.__contains__) == [m.id]  # c taken: x, v wait on it


def test_execute_chain_runs_each_task_and_skips_what_depends_on_a_failure(monkeypatch):
    def spec(stage, ups=()):
        return TaskSpec(stage=stage, source="synthetic", building_id="a", shard=0, view_start=0, view_stop=1, key="k",
                        upstream=tuple((f"{u}/synthetic/a/shard-0", "k") for u in ups), store="", registry="",
                        params={}, dims={})

    ran = []

    def fake(s):
        ran.append(s.stage)
        if s.stage == "b":
            raise RuntimeError("b broke")
        return {"marker": f"text of {s.stage}"}

    monkeypatch.setattr(tasks, "execute_task", fake)
    chain = [spec("a"), spec("b", ["a"]), spec("c", ["b"]), spec("d", ["a"])]
    out = tasks.execute_chain(chain, keep_going=True)
    assert ran == ["a", "b", "d"]  # c waits on the failed b; d does not
    assert [(t, e, m) for t, _, e, m in out] == [("a/synthetic/a/shard-0", None, "text of a"),
                                             ("b/synthetic/a/shard-0", "RuntimeError: b broke", None),
                                             ("d/synthetic/a/shard-0", None, "text of d")]
    assert all(sec is not None and sec >= 0 for _, sec, e, _ in out if e is None)
    ran.clear()
    assert [t for t, *_ in tasks.execute_chain(chain, keep_going=False)] == ["a/synthetic/a/shard-0", "b/synthetic/a/shard-0"]
    assert ran == ["a", "b"]  # nothing after a failure without --keep-going


@pytest.mark.slow
def test_failure_inside_a_fused_chain_on_dask_is_that_task_s_own(tmp_path):
    """crf fails for one building: the tasks of its chains before crf are done, crf failed, those after it
    skipped; the other building is done and the report runs over the partial results."""
    lst = tmp_path / "list.txt"
    lst.write_text("synthetic/b0-v8\nsynthetic/b1-v8\n")
    store = tmp_path / "store.zarr"
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
           "--buildings", str(lst), "--out", str(store), "--registry", CHAIN, "--report", str(tmp_path / "report"),
           "--set", "pipeline.views_per_shard=4", "--workers", "2", "--keep-going"]
    r = subprocess.run(cmd, env=env_with_tests(V360_TEST_FAIL="crf:b0-v8"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stderr[-3000:]
    err = r.stderr
    assert "FAILED synthetic/b0-v8 [crf]: RuntimeError: injected failure of crf for b0-v8" in err, err[-3000:]
    for stage, line in (("render", "done 4"), ("label_remap", "done 4"), ("crf", "done 2, failed 2"),
                        ("edge_scan", "done 2, skipped 2"), ("validity", "done 2, skipped 2"), ("report", "done 1")):
        assert f"{stage:<16} {line}" in err, (stage, err[-3000:])
    marks = store / "_v360/markers/synthetic/b0-v8"
    assert (marks / "label_remap/shard-00000.json").is_file() and (marks / "crf/shard-00000.failed.json").is_file()
    assert not (marks / "edge_scan").exists()


def _build(tmp: Path, buildings: list[str], *extra: str) -> subprocess.CompletedProcess:
    lst = tmp / "list.txt"
    lst.write_text("".join(f"synthetic/{b}\n" for b in buildings))
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
           "--buildings", str(lst), "--out", str(tmp / "store.zarr"), "--registry", SCENE, "--report",
           str(tmp / "report"), "--set", "pipeline.views_per_shard=1", *extra]
    return subprocess.run(cmd, env=env_with_tests(V360_TEST_DEATHS=str(tmp)), capture_output=True, text=True,
                          timeout=600)


def _render_facts(store: Path) -> list[dict]:
    out = []
    for p in sorted((store / "_v360/markers").rglob("render/shard-*.json")):
        if not p.name.endswith(".failed.json"):
            out.append(json.loads(p.read_text())["facts"]["render"])
    return out


@pytest.mark.slow
def test_scene_affinity_builds_each_scene_about_once(tmp_path):
    """6 buildings of 3 shards on 2 workers: at most buildings + workers shards pay a scene build
    (spread over workers in plan order, about every shard would)."""
    buildings = [f"b{i}-v3" for i in range(6)]
    r = _build(tmp_path, buildings, "--workers", "2", "--quiet", "--set", "render.scene_s=0.3",
               "--set", "render.shard_s=0.2")
    assert r.returncode == 0, r.stderr[-3000:]
    facts = _render_facts(tmp_path / "store.zarr")
    assert len(facts) == 18
    builds = sum(1 for f in facts if not f["scene_reused"])
    assert len({f["pid"] for f in facts}) == 2, "both workers should have rendered"
    assert builds <= 6 + 2, f"{builds} scene builds for 6 buildings on 2 workers"


@pytest.mark.slow
def test_task_whose_worker_dies_twice_is_resubmitted_then_done(tmp_path):
    r = _build(tmp_path, ["b0-v2", "b1-v2"], "--workers", "2", "--set", "render.die_building=b0-v2",
               "--set", "render.die_times=2", "--set", "render.scene_s=0", "--set", "render.shard_s=0")
    assert r.returncode == 0, r.stderr[-3000:]
    assert len((tmp_path / "b0-v2-attempts").read_text().split()) == 3  # two deaths, then done
    assert "2 worker(s) lost during the run" in r.stderr, r.stderr[-3000:]
    assert "1 task(s) retried on other workers: render/synthetic/b0-v2/shard-0" in r.stderr, r.stderr[-3000:]
    status = subprocess.run([sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; "
                             "sys.exit(build_main())", "--buildings", str(tmp_path / "list.txt"), "--out",
                             str(tmp_path / "store.zarr"), "--registry", SCENE, "--set",
                             "pipeline.views_per_shard=1", "--dry-run"], env=env_with_tests(), capture_output=True,
                            text=True, timeout=120)
    assert "0 task(s) to run" in status.stdout, status.stdout[-2000:] + status.stderr[-2000:]


@pytest.mark.slow
def test_task_fails_naming_the_lost_workers_past_max_worker_deaths(tmp_path):
    r = _build(tmp_path, ["b0-v2", "b1-v2"], "--workers", "2", "--keep-going", "--max-worker-deaths", "1",
               "--set", "render.die_building=b0-v2", "--set", "render.die_times=5", "--set", "render.scene_s=0",
               "--set", "render.shard_s=0")
    assert r.returncode == 1, r.stderr[-3000:]
    assert len((tmp_path / "b0-v2-attempts").read_text().split()) == 2  # first run + one resubmission
    line = next(x for x in r.stderr.splitlines() if "FAILED synthetic/b0-v2 [render]" in x)
    assert "2 worker(s) died while running this task (tcp://127.0.0.1:" in line, line
    assert line.count("tcp://127.0.0.1:") >= 3, line  # two distinct workers named, plus the last error's
    assert "--max-worker-deaths is 1" in line and "last error: KilledWorker" in line, line
    assert "2 worker(s) lost during the run" in r.stderr
    # the other building was built (--keep-going), the failed one's downstream skipped
    assert "after            done 3, skipped 1" in r.stderr, r.stderr[-3000:]


def test_marker_snapshot_equals_one_by_one_reads(tmp_path):
    lst = tmp_path / "list.txt"
    lst.write_text("synthetic/b0-v8\nsynthetic/b1-v4\n")
    out = tmp_path / "s.zarr"
    assert cli.build_main(["--buildings", str(lst), "--out", str(out), "--workers", "0", "--quiet", "--registry",
                           CHAIN, "--report", str(tmp_path / "rep"), "--set", "pipeline.views_per_shard=4"]) == 0
    store = Store(str(out), create=False)
    (out / "_v360/markers/synthetic/b0-v8/crf/shard-00001.failed.json").write_text('{"error": "x"}')
    (out / "_v360/markers/synthetic/b0-v8/crf/.shard-00000.json.tmp").write_text("{}")
    (out / "_v360/markers/synthetic/b1-v4/crf/shard-00000.json").write_text("{torn")
    snap = store.marker_snapshot([("synthetic", "b0-v8"), ("synthetic", "b1-v4")])
    from helpers.driver_stages import CHAIN as STAGES

    n = 0
    for b, shards in (("b0-v8", 2), ("b1-v4", 1)):
        for stage in STAGES:
            for k in range(shards + 1):  # one shard beyond the building: absent both ways
                args = (stage, "synthetic", b, k)
                assert snap.read_marker(*args) == store.read_marker(*args), args
                assert snap.read_failure(*args) == store.read_failure(*args), args
                n += snap.read_marker(*args) is not None
    assert n == 7 * 3  # the torn marker is damage in both (a BadMarker), never absent
    torn = snap.read_marker("crf", "synthetic", "b1-v4", 0)
    assert isinstance(torn, BadMarker) and "is not valid JSON" in torn.why, torn
    assert snap.read_marker("report", None, None, None) == store.read_marker("report", None, None, None) is not None
    assert snap.read_failure("crf", "synthetic", "b0-v8", 1) == {"error": "x"}
