"""GPU workers on a dask cluster, with CPU workers and fake resource names: render tasks ask for
the worker resource when render.device is not "cpu", the other stages ask for nothing; a cluster
where no worker offers the resource is refused up front (it would wait forever)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import cluster
from helpers.env import env_with_tests
from v360.pipeline.cli import build as cli
from v360.pipeline.plan.buildings import BuildingEntry, inspect_buildings
from v360.pipeline.plan.config import resolve_config
from v360.pipeline.plan.plan import build_plan
from v360.product import default_registry

REG = "helpers.framework_stages:device_registry"


def _plan_resources(src: Path, *sets: str) -> dict:
    """{stage: {resources of its tasks}} of the product's plan for one synthetic building (no store)."""
    from v360.pipeline.cli.build import _NoStore

    reg = default_registry()
    config = resolve_config(reg, [], list(sets))
    infos = inspect_buildings([BuildingEntry("synthetic", "box_room", 0)], {"synthetic": str(src)}, 4,
                              sources=reg.sources)
    assert not infos[0].error, infos[0].error
    plan = build_plan(reg, config, infos, _NoStore(), "/nowhere/s.zarr", "default")
    out: dict = {}
    for t in plan.tasks.values():
        out.setdefault(t.spec.stage, set()).add(t.spec.resources)
    return out


def test_product_render_tasks_ask_for_a_gpu_unless_on_the_cpu(tmp_path):
    gpu = _plan_resources(tmp_path, "render.device=optix")
    assert gpu.pop("render") == {(("GPU", 1),)}
    assert gpu and all(r == {()} for r in gpu.values()), gpu  # every post-render stage runs anywhere
    auto = _plan_resources(tmp_path, "render.device=auto")
    assert auto["render"] == {(("GPU", 1),)}
    cpu = _plan_resources(tmp_path)
    assert all(r == {()} for r in cpu.values()), cpu


def _markers(store: Path, stage: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in (store / "_v360/markers").rglob(f"{stage}/shard-*.json")]


@pytest.fixture(scope="module")
def gpu_and_cpu_worker(tmp_path_factory):
    """A `dask scheduler`, one worker offering FAKE_GPU=1 and one offering nothing (tests on PYTHONPATH)."""
    workers = [["--resources", "FAKE_GPU=1", "--name", "gpu0"], ["--name", "cpu0"]]
    with cluster.dask_cluster(tmp_path_factory.mktemp("cluster"), workers) as address:
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
            info = c.scheduler_info(n_workers=-1)["workers"]
            pids = c.run(os.getpid)
            by_name = {w["name"]: pids[addr] for addr, w in info.items()}
            assert info[next(a for a, w in info.items() if w["name"] == "gpu0")]["resources"] == {"FAKE_GPU": 1}
        yield address, by_name


def _build_cmd(lst: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
            "--buildings", str(lst), "--out", str(out), "--registry", REG, "--quiet",
            "--set", "pipeline.views_per_shard=1", *extra]


@pytest.mark.slow
def test_gpu_renders_land_on_the_gpu_worker(tmp_path, gpu_and_cpu_worker):
    address, pids = gpu_and_cpu_worker
    lst = tmp_path / "b.txt"
    lst.write_text("synthetic/t4\n")
    out = tmp_path / "gpu.zarr"
    r = subprocess.run(_build_cmd(lst, out, "--scheduler", address, "--set", "render.device=gpu",
                                  "--set", "render.delay=0.2"),
                       env=env_with_tests(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    renders, doubles = _markers(out, "render"), _markers(out, "double")
    assert len(renders) == 4 and len(doubles) == 4
    assert {m["pid"] for m in renders} == {pids["gpu0"]}  # every render on the worker offering FAKE_GPU
    assert {m["pid"] for m in doubles} <= set(pids.values())


@pytest.mark.slow
def test_a_cluster_without_the_resource_is_refused(tmp_path, gpu_and_cpu_worker):
    address, _ = gpu_and_cpu_worker
    lst = tmp_path / "b.txt"
    lst.write_text("synthetic/t2\n")
    r = subprocess.run(_build_cmd(lst, tmp_path / "s.zarr", "--scheduler", address, "--set", "render.device=gpu",
                                  "--set", "render.resource=NOBODY_GPU"),
                       env=env_with_tests(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr[-3000:]
    assert (f"render tasks need dask worker resource NOBODY_GPU=1, which no worker of {address} offers; "
            "start those workers with `--resources NOBODY_GPU=1`") in r.stderr
    assert not _markers(tmp_path / "s.zarr", "render")


@pytest.mark.slow
def test_a_local_cluster_offers_what_its_tasks_ask_for(tmp_path):
    """No --scheduler: the local workers are this machine, so each offers the resource (nothing waits)."""
    lst = tmp_path / "b.txt"
    lst.write_text("synthetic/t2\n")
    assert cli.build_main(["--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), "--registry", REG,
                           "--quiet", "--workers", "2", "--set", "render.device=gpu"]) == 0
    assert len(_markers(tmp_path / "s.zarr", "render")) == 1
