"""The stage framework: keys, config, building lists, store, markers, resume, CLIs, dask.

Uses the test-only stages of tests/helpers/framework_stages.py (never the product's stages).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from v360.pipeline.cli import build as cli
from v360.pipeline.plan.config import parse_set, resolve_config
from v360.pipeline.state.keys import canonical_json, task_key
from v360.pipeline.plan import BuildingListError, read_building_list
from v360.framework.stage import ConfigError
from v360.pipeline.store.store import Store, StoreError

from helpers import cluster
from helpers.env import env_with_tests
from helpers.store_files import building_arrays
REG = "helpers.framework_stages:framework_registry"


def write_list(tmp: Path, *lines: str) -> Path:
    p = tmp / "buildings.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def build(tmp: Path, lst: Path, *extra: str, out: str | None = None) -> int:
    out = out or str(tmp / "store.zarr")
    return cli.build_main(["--buildings", str(lst), "--out", out, "--workers", "0", "--quiet",
                           "--registry", REG, *extra])


def stage(tmp: Path, name: str, *extra: str) -> int:
    return cli.stage_main([name, "--out", str(tmp / "store.zarr"), "--workers", "0", "--quiet",
                           "--registry", REG, *extra])


def arrays(store_path, building="synthetic/t5") -> dict:
    return building_arrays(store_path, building)


def shard_file_bytes(store_path: Path, building: str, array: str) -> dict:
    base = store_path / building / array
    return {str(p.relative_to(base)): p.read_bytes() for p in sorted(base.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- keys and config
def test_canonical_json_and_key_are_order_independent():
    a = canonical_json({"b": 1, "a": [1, 2.5, "x"]})
    assert a == '{"a":[1,2.5,"x"],"b":1}'
    k1 = task_key("crf", "1", {"x": 1, "y": 2}, ["u1"], {"shard": 0})
    k2 = task_key("crf", "1", {"y": 2, "x": 1}, ["u1"], {"shard": 0})
    assert k1 == k2 and len(k1) == 64
    assert task_key("crf", "2", {"x": 1, "y": 2}, ["u1"], {"shard": 0}) != k1
    assert task_key("crf", "1", {"x": 1, "y": 3}, ["u1"], {"shard": 0}) != k1
    assert task_key("crf", "1", {"x": 1, "y": 2}, ["u2"], {"shard": 0}) != k1
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})


def test_config_overrides_and_errors_name_the_key(tmp_path):
    from helpers.framework_stages import framework_registry

    reg = framework_registry()
    cfg = resolve_config(reg, [], ["double.factor=3", "render.height=4"])
    assert cfg.params["double"].factor == 3.0 and cfg.params["render"].height == 4
    f = tmp_path / "c.toml"
    f.write_text("[double]\nfactor = 5.5\n[pipeline]\nviews_per_shard = 2\n")
    cfg = resolve_config(reg, [str(f)], [])
    assert cfg.params["double"].factor == 5.5 and cfg.pipeline.views_per_shard == 2
    with pytest.raises(ConfigError, match=r"render\.height"):
        resolve_config(reg, [], ["render.height=1"])
    with pytest.raises(ConfigError, match=r"render\.height.*integer"):
        resolve_config(reg, [], ["render.height=abc"])
    with pytest.raises(ConfigError, match=r"double\.nope"):
        resolve_config(reg, [], ["double.nope=1"])
    f.write_text("[crff]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"c\.toml.*unknown section \[crff\]"):
        resolve_config(reg, [str(f)], [])
    f.write_text("[double\n")
    with pytest.raises(ConfigError, match=r"c\.toml.*not valid TOML"):
        resolve_config(reg, [str(f)], [])
    with pytest.raises(ConfigError, match="missing.toml.*not found"):
        resolve_config(reg, [str(tmp_path / "missing.toml")], [])
    assert parse_set("a.b=hello") == ("a", "b", "hello")
    assert parse_set("a.b=[1, 2]") == ("a", "b", [1, 2])
    with pytest.raises(ConfigError, match="STAGE.PARAM=VALUE"):
        parse_set("nodot=1")


def test_product_default_config_lists_every_param_with_its_default():
    import dataclasses
    import tomllib

    from v360.pipeline.plan.config import PipelineParams, default_config_text
    from v360.product import default_registry

    reg = default_registry()
    shipped = tomllib.loads(default_config_text())
    for cls in [PipelineParams] + [s.params for s in reg.stages]:
        section = shipped[cls.stage_name]
        for f in dataclasses.fields(cls):
            if f.default is None:
                assert f.name not in section  # TOML has no null: unset means the default
                continue
            value = section[f.name]
            assert cls(**{f.name: value}).resolved()[f.name] == cls().resolved()[f.name], f"{cls.stage_name}.{f.name}"
        assert set(section) <= {f.name for f in dataclasses.fields(cls)}
    cfg = resolve_config(reg, [], [])
    assert cfg.params["render"].samples == 512 and cfg.params["crf"].iterations == 5


# ---------------------------------------------------------------- building lists
def test_building_list_parsing(tmp_path):
    p = write_list(tmp_path, "# demo", "", "synthetic/box_room  # the golden case", "matterport3d/17DRP5sb8fy",
                   "stanford2d3d/area_3")
    names = [e.name for e in read_building_list(p)]
    assert names == ["synthetic/box_room", "matterport3d/17DRP5sb8fy", "stanford2d3d/area_3"]
    write_list(tmp_path, "synthetic/a", "synthetic/b", "synthetic/a")
    with pytest.raises(BuildingListError, match=r"line 3: synthetic/a is a duplicate of line 1"):
        read_building_list(p)
    write_list(tmp_path, "synthetic/a", "scannet/x")
    with pytest.raises(BuildingListError, match=r"line 2: unknown source 'scannet'"):
        read_building_list(p)
    write_list(tmp_path, "justaname")
    with pytest.raises(BuildingListError, match=r"line 1"):
        read_building_list(p)
    with pytest.raises(BuildingListError, match="nope.txt: not found"):
        read_building_list(tmp_path / "nope.txt")


def test_cli_errors_before_any_work(tmp_path, capsys):
    lst = write_list(tmp_path, "matterport3d/17DRP5sb8fy")
    assert build(tmp_path, lst) == 2
    assert "no --data-root matterport3d=DIR" in capsys.readouterr().err
    assert build(tmp_path, lst, "--data-root", f"matterport3d={tmp_path / 'nowhere'}") == 2
    assert "nowhere is not a directory" in capsys.readouterr().err
    lst = write_list(tmp_path, "synthetic/t2")
    assert build(tmp_path, tmp_path / "missing.txt") == 2
    assert "missing.txt: not found" in capsys.readouterr().err
    # read-only output location (root ignores permission bits, so use a kernel file system there)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        target = Path("/proc/v360-no-such-dir/s.zarr") if os.geteuid() == 0 else ro / "s.zarr"
        assert build(tmp_path, lst, out=str(target)) == 2
        err = capsys.readouterr().err
        assert "cannot write there" in err and str(target) in err
    finally:
        ro.chmod(0o700)


def test_unwritable_output_location_is_reported(tmp_path, capsys):
    lst = write_list(tmp_path, "synthetic/t2")
    blocker = tmp_path / "file"
    blocker.write_text("not a dir")
    assert build(tmp_path, lst, out=str(blocker / "s.zarr")) == 2
    err = capsys.readouterr().err
    assert str(blocker) in err and "not a directory" in err


# ---------------------------------------------------------------- store
def test_store_refuses_foreign_and_other_schema(tmp_path):
    other = tmp_path / "other.zarr"
    g = zarr.open_group(str(other), mode="w")
    g.create_array("x", shape=(2,), dtype="f4")
    with pytest.raises(StoreError, match="not a v360 store"):
        Store(str(other))
    s = tmp_path / "s.zarr"
    Store(str(s))
    zarr.open_group(str(s), mode="a").attrs["v360_schema"] = 999
    with pytest.raises(StoreError, match="schema 999"):
        Store(str(s))


def test_torn_marker_never_counts_as_done(tmp_path):
    lst = write_list(tmp_path, "synthetic/t3")
    assert build(tmp_path, lst) == 0
    marker = tmp_path / "store.zarr/_v360/markers/synthetic/t3/double/shard-00000.json"
    assert json.loads(marker.read_text())["key"]
    marker.write_text('{"key": "abc')  # torn write
    (marker.parent / ".shard-00000.json.123.tmp").write_text("{}")  # a leftover temp file
    trace = tmp_path / "trace.txt"
    os.environ["V360_TEST_TRACE"] = str(trace)
    try:
        assert build(tmp_path, lst) == 0
    finally:
        del os.environ["V360_TEST_TRACE"]
    assert trace.read_text().split("\n")[:1] == ["double t3 0"]


# ---------------------------------------------------------------- running and resuming
def expected_depth(n_views: int, h=8, w=16, scale=1.0):
    from v360.conventions import rig_positions

    xyz = np.stack([np.arange(n_views) * 0.5, np.zeros(n_views), np.full(n_views, 1.5)], axis=1)
    cams = rig_positions(xyz)
    base = np.arange(h * w, dtype=np.float32).reshape(h, w) * scale
    return (base[None, None] + cams[..., 0, None, None].astype(np.float32) * 100).astype(np.float32)


def test_inline_build_values_and_skip_when_done(tmp_path, capsys):
    lst = write_list(tmp_path, "synthetic/t5", "synthetic/t2")
    assert build(tmp_path, lst) == 0
    a = arrays(tmp_path / "store.zarr")
    assert a["depth"].shape == (5, 4, 8, 16)
    np.testing.assert_array_equal(a["depth"], expected_depth(5))
    np.testing.assert_array_equal(a["twice"], 2 * expected_depth(5))
    summary = json.loads((tmp_path / "store.zarr.report" / "summary.json").read_text())
    assert set(summary) == {"synthetic/t5", "synthetic/t2"}
    g = zarr.open_group(str(tmp_path / "store.zarr"), mode="r")["synthetic/t5"]
    assert g.attrs["scan_names"] == [f"p{i}" for i in range(5)]
    assert g.attrs["cameras"] == ["center", "down", "up", "right"]
    assert g["depth"].shards == (4, 4, 8, 16) and g["depth"].chunks == (1, 1, 8, 16)
    capsys.readouterr()
    assert cli.build_main(["--buildings", str(lst), "--out", str(tmp_path / "store.zarr"), "--dry-run",
                           "--registry", REG]) == 0
    assert "0 task(s) to run" in capsys.readouterr().out


def test_param_change_invalidates_only_downstream(tmp_path, capsys):
    lst = write_list(tmp_path, "synthetic/t5")
    store = tmp_path / "store.zarr"
    assert build(tmp_path, lst) == 0
    render_bytes = shard_file_bytes(store, "synthetic/t5", "depth")
    capsys.readouterr()
    assert cli.build_main(["--buildings", str(lst), "--out", str(store), "--dry-run", "--registry", REG,
                           "--set", "double.factor=3"]) == 0
    out = capsys.readouterr().out
    assert "run   double/synthetic/t5/shard-0: stale: param double.factor changed (2.0 -> 3.0)" in out
    assert "run   summary: stale: upstream double will be recomputed" in out
    assert "render/" not in out
    assert build(tmp_path, lst, "--set", "double.factor=3") == 0
    a = arrays(store)
    np.testing.assert_array_equal(a["twice"], 3 * expected_depth(5))
    assert shard_file_bytes(store, "synthetic/t5", "depth") == render_bytes
    # a non-significant param changes nothing
    capsys.readouterr()
    assert cli.build_main(["--buildings", str(lst), "--out", str(store), "--dry-run", "--registry", REG,
                           "--set", "double.factor=3", "--set", "render.delay=0.5"]) == 0
    assert "0 task(s) to run" in capsys.readouterr().out


def test_stage_rerun_downstream_and_status(tmp_path, capsys):
    lst = write_list(tmp_path, "synthetic/t5")
    store = tmp_path / "store.zarr"
    assert build(tmp_path, lst) == 0
    render_bytes = shard_file_bytes(store, "synthetic/t5", "depth")
    markers = store / "_v360/markers/synthetic/t5/double"
    old = {p.name: json.loads(p.read_text())["output_id"] for p in markers.glob("*.json")}
    assert stage(tmp_path, "double", "--rerun") == 0
    new = {p.name: json.loads(p.read_text())["output_id"] for p in markers.glob("*.json")}
    assert set(old) == set(new) and all(old[k] != new[k] for k in old)
    assert shard_file_bytes(store, "synthetic/t5", "depth") == render_bytes
    capsys.readouterr()
    assert cli.build_main(["--buildings", str(lst), "--out", str(store), "--status", "--registry", REG]) == 0
    status = capsys.readouterr().out
    assert "render           done 2" in status and "double           done 2" in status
    assert "summary          stale 1" in status
    assert stage(tmp_path, "double", "--rerun", "--downstream") == 0
    capsys.readouterr()
    assert cli.build_main(["--buildings", str(lst), "--out", str(store), "--status", "--registry", REG]) == 0
    assert "summary          done 1" in capsys.readouterr().out


def test_stage_refuses_when_upstream_not_done(tmp_path, capsys):
    lst = write_list(tmp_path, "synthetic/t3")
    assert stage(tmp_path, "double", "--buildings", str(lst)) == 1
    err = capsys.readouterr().err
    assert "cannot run: its upstream is not done" in err and "render/synthetic/t3/shard-0" in err
    assert not (tmp_path / "store.zarr/_v360/markers/synthetic/t3/double").exists()
    assert stage(tmp_path, "nosuch", "--buildings", str(lst)) == 2
    assert "unknown stage 'nosuch'" in capsys.readouterr().err


def test_keep_going_skips_only_the_failed_building(tmp_path, capsys):
    lst = write_list(tmp_path, "synthetic/t3", "synthetic/t6", "synthetic/bad")
    store = tmp_path / "store.zarr"
    assert build(tmp_path, lst, "--set", "render.fail_building=t6") == 1
    err = capsys.readouterr().err
    assert "nothing was rendered" in err and "synthetic/bad" in err
    assert not (store / "_v360/markers/synthetic/t3").exists()
    assert build(tmp_path, lst, "--set", "render.fail_building=t6", "--keep-going") == 1
    err = capsys.readouterr().err
    assert "FAILED synthetic/t6 [render]: RuntimeError: injected failure for t6" in err
    assert "FAILED synthetic/bad [(inspect)]" in err and "bad.house is missing" in err
    np.testing.assert_array_equal(arrays(store, "synthetic/t3")["twice"], 2 * expected_depth(3))
    assert not (store / "_v360/markers/synthetic/t6/double").exists()
    assert json.loads((tmp_path / "store.zarr.report/summary.json").read_text()).keys() == {"synthetic/t3", "synthetic/t6"}
    assert cli.build_main(["--buildings", str(lst), "--out", str(store), "--status", "--registry", REG,
                           "--set", "render.fail_building=t6"]) == 0
    out = capsys.readouterr().out
    assert "error: RuntimeError: injected failure for t6" in out


def _cli_cmd(lst, out, *extra):
    return [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
            "--buildings", str(lst), "--out", str(out), "--registry", REG, *extra]


@pytest.mark.slow
def test_kill_9_then_resume_equals_uninterrupted(tmp_path):
    lst = write_list(tmp_path, "synthetic/t9", "synthetic/t7")
    ref, out = tmp_path / "ref.zarr", tmp_path / "killed.zarr"
    trace = tmp_path / "trace.txt"
    env = env_with_tests(V360_TEST_TRACE=str(trace))
    r = subprocess.run(_cli_cmd(lst, ref, "--workers", "1", "--quiet"), env=env_with_tests(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    proc = subprocess.Popen(_cli_cmd(lst, out, "--workers", "2", "--set", "render.delay=1.0"), env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        if trace.exists() and len(trace.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole run: driver, scheduler and workers
    proc.wait()
    done_before = {p for p in (out / "_v360/markers").rglob("shard-*.json") if not p.name.endswith("failed.json")}
    assert done_before, "the kill came before any task finished; the test proves nothing"
    total = 2 * (3 + 2)  # render + double tasks of 9 and 7 views in shards of 4
    assert len(done_before) < total, "the run finished before the kill; the test proves nothing"
    trace.write_text("")
    r = subprocess.run(_cli_cmd(lst, out, "--workers", "2", "--quiet"), env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    rerun = trace.read_text().splitlines()
    assert len(rerun) == total - len(done_before), (rerun, done_before)
    for b in ("synthetic/t9", "synthetic/t7"):
        a, e = arrays(out, b), arrays(ref, b)
        for name in e:
            np.testing.assert_array_equal(a[name], e[name], err_msg=f"{b}/{name}")


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A real `dask scheduler` and two `dask worker` processes on 127.0.0.1 (tests on PYTHONPATH)."""
    with cluster.dask_cluster(tmp_path_factory.mktemp("cluster"), [[], []]) as address:
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
            workers = c.scheduler_info()["workers"]
            assert len(workers) == 2
            pids = set(c.run(os.getpid).values())
        yield address, pids


def _worker_pids(store: Path) -> set:
    return {json.loads(p.read_text())["pid"] for p in (store / "_v360/markers").rglob("shard-*.json")}


@pytest.mark.slow
def test_distributed_cluster_matches_local(tmp_path, dask_cluster):
    lst = write_list(tmp_path, "synthetic/t6")
    dist = tmp_path / "dist.zarr"
    address, worker_pids = dask_cluster
    r = subprocess.run(_cli_cmd(lst, dist, "--scheduler", address, "--quiet"), env=env_with_tests(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert _worker_pids(dist) <= worker_pids  # every task ran in a cluster worker
    local = tmp_path / "local.zarr"
    assert build(tmp_path, lst, out=str(local)) == 0
    a, e = arrays(dist, "synthetic/t6"), arrays(local, "synthetic/t6")
    assert a.keys() == e.keys()
    for name in e:
        np.testing.assert_array_equal(a[name], e[name])


@pytest.mark.slow
@pytest.mark.blender
def test_distributed_real_stages_match_local(tmp_path, dask_cluster):
    """The product's chain (Blender render included) on the cluster gives the arrays of a local run."""
    lst = write_list(tmp_path, "synthetic/box_room")
    small = ["--set", "render.height=64", "--set", "render.samples=4", "--set", "pipeline.views_per_shard=1",
             "--data-root", f"synthetic={tmp_path / 'src'}", "--quiet"]
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
           "--buildings", str(lst)]
    dist, local = tmp_path / "dist.zarr", tmp_path / "local.zarr"
    address, worker_pids = dask_cluster
    r = subprocess.run(cmd + ["--out", str(dist), "--scheduler", address, *small], env=env_with_tests(),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _worker_pids(dist) <= worker_pids  # every task ran in a cluster worker
    r = subprocess.run(cmd + ["--out", str(local), "--workers", "0", *small], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    a, e = arrays(dist, "synthetic/box_room"), arrays(local, "synthetic/box_room")
    assert a.keys() == e.keys() and "boundary_bottom" in e
    for name in e:
        np.testing.assert_array_equal(a[name], e[name], err_msg=name)


def test_progress_lines_when_not_a_terminal_and_quiet_silences(tmp_path):
    import io

    from v360.pipeline.run.runner import Progress

    buf = io.StringIO()
    p = Progress(3, stream=buf, interval=0.05)
    time.sleep(0.2)  # nothing finished yet: the heartbeat still reports
    p.update(done=1, running=1, last="render/x")
    time.sleep(0.1)
    p.update(failed=1, running=0)
    p.update(done=1)
    p.close()
    lines = buf.getvalue().splitlines()
    assert lines and lines[0].startswith("[v360] 0/3 tasks done")
    assert lines[-1].startswith("[v360] 2/3 tasks done, 0 running, 1 failed")
    assert "ETA" in lines[-1]
    quiet = io.StringIO()
    q = Progress(3, quiet=True, stream=quiet, interval=0.01)
    q.update(done=3)
    time.sleep(0.05)
    q.close()
    assert quiet.getvalue() == ""


def test_progress_eta_weights_remaining_tasks_by_their_stage():
    import io

    from v360.pipeline.run.runner import Progress

    p = Progress(4, stream=io.StringIO(), stages=["render", "render", "crf", "crf"], slots=1, interval=100)
    p.finished_task("crf", 1.0)
    p.update(done=1)
    # two renders (no time known yet: the slowest known stage, 1 s) + one crf (1 s) left
    assert p.eta() == "0:00:03"
    p.finished_task("render", 100.0)
    p.update(done=1)
    assert p.eta() == "0:01:41"  # one render (100 s) + one crf (1 s) left
    p.slots = 2
    assert p.eta() == "0:00:50"
    p.close()


def test_fsspec_url_store_holds_arrays_and_markers(tmp_path, capsys):
    """A store given as an fsspec URL (here the in-memory file system) keeps arrays and run state."""
    lst = write_list(tmp_path, "synthetic/t3")
    url = f"memory://v360-test-{os.getpid()}-{time.time_ns()}/s.zarr"
    common = ["--buildings", str(lst), "--out", url, "--workers", "0", "--registry", REG,
              "--report", str(tmp_path / "report")]
    assert cli.build_main(common + ["--quiet"]) == 0
    np.testing.assert_array_equal(np.asarray(zarr.open_group(url, mode="r")["synthetic/t3/twice"][:]),
                                  2 * expected_depth(3))
    capsys.readouterr()
    assert cli.build_main(common + ["--dry-run"]) == 0
    assert "0 task(s) to run" in capsys.readouterr().out
    assert cli.build_main(["--buildings", str(lst), "--out", "file://" + str(tmp_path / "f.zarr"), "--workers", "0",
                           "--quiet", "--registry", REG]) == 0
    assert (tmp_path / "f.zarr" / "zarr.json").is_file()
