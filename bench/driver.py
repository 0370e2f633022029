"""Driver benchmark: what the planner, the runner and the store cost per task, at 1k, 5k and 25k tasks.

    .venv/bin/python bench/driver.py                  # ~1,000, 5,000 and 25,000 tasks
    .venv/bin/python bench/driver.py --smoke          # 71 and 211 tasks (a test runs it)

The real planner, runner and store run on no-op stages (tests/helpers/driver_stages.chain_registry:
the product's graph shape, seven chained shard stages per shard plus one dataset-scope task, none
writing arrays; every task still reads its upstream markers and writes its own). Buildings of 40
views, 4 views per shard: 70 tasks a building.

For each size:
  inline      `--workers 0`: wall per task, and the driver's overhead = (wall - time inside
              execute_task) / tasks;
  dask        a local cluster of 2 worker processes: wall per task, and the driver's overhead =
              (wall - busy time of the workers / 2) / tasks, busy time from dask's task stream
              (every task's compute span on its worker); the runner's default: a shard's post-render
              tasks fused into one dask task (placement.shard_chain);
  unfused     the same with every task its own dask task (the baseline, in the same command);
  plan        build_plan on the finished store (every task done: every marker read);
  status, dry-run   `v360-build --status` / `--dry-run` on it, in this process;
  the same plan / status / dry-run on a copy of the store in a moto S3 server (skipped, and said
              so, where moto or s3fs is not installed or --no-s3): first the building indexes as a
              build on S3 leaves them (marker_cache.write_building_index with each building's
              markers' texts, what the driver does as each building's last task settles; timed as
              s3_index_s), then status and plan with no marker cache ("cold": the first reader
              after a build, or one with read-only credentials: one listing and one index GET a
              building), then status, plan and dry-run again ("warm"), then, up to --s3-cold-max
              tasks, status and plan with the indexes and caches deleted ("noindex": a store from
              before issue 28, every marker one GET; moto answers ~50-90 a second, which bounds it).
Then a table, then one JSON line: overhead_ms_per_task (dask path, largest size), growth (per-task
overhead at the largest size over that at the smallest), plan_s and status_s (largest size, local),
fused_speedup (unfused wall over fused wall, largest size), the S3 figures (s3_plan_s and s3_status_s
warm, s3_plan_cold_s and s3_status_cold_s cold, s3_plan_noindex_s and s3_status_noindex_s without index;
s3_targets_met judges the warm ones, s3_cold_targets_met the cold ones), every row, and whether the targets hold (overhead <= 2 ms, growth <= 1.3, plan and
status <= 30 s local and <= 120 s on S3, at 25k tasks; the smoke sizes are only checked for form).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # helpers.driver_stages: the no-op stages
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)

REGISTRY = "helpers.driver_stages:chain_registry"
VIEWS, PER_SHARD = 40, 4
TASKS_PER_BUILDING = 7 * math.ceil(VIEWS / PER_SHARD)
BUCKET = "v360-driver-bench"
CACHE_DIR = "_v360/marker-cache"  # v360.pipeline.store.marker_cache.CACHE_DIR (imported late: sys.path first)
INDEX_DIR = "_v360/building-index"  # v360.pipeline.store.marker_cache.INDEX_DIR


def _building_list(work: Path, tasks: int) -> Path:
    """A building list of about `tasks` tasks: buildings "b<i>-v40" (driver_stages.ChainSources)."""
    n = max(1, round((tasks - 1) / TASKS_PER_BUILDING))
    lst = work / f"buildings-{n}.txt"
    lst.write_text("".join(f"synthetic/b{i:05d}-v{VIEWS}\n" for i in range(n)))
    return lst


def _plan(store_location: str, lst: Path):
    """(plan, seconds building it) exactly as v360-build plans."""
    from v360.pipeline.plan.buildings import inspect_buildings, read_building_list
    from v360.pipeline.plan.config import resolve_config
    from v360.pipeline.plan.plan import build_plan
    from v360.framework.registry import load_registry
    from v360.pipeline.store.store import Store

    registry = load_registry(REGISTRY)
    config = resolve_config(registry, [], [f"pipeline.views_per_shard={PER_SHARD}"])
    t0 = time.perf_counter()
    store = Store(store_location, create=False)
    entries = read_building_list(str(lst), registry.sources)
    infos = inspect_buildings(entries, {}, PER_SHARD, sources=registry.sources)
    plan = build_plan(registry, config, infos, store, store_location, REGISTRY,
                      report_dir=store_location + ".report")
    return plan, time.perf_counter() - t0


def _cli_seconds(store_location: str, lst: Path, flag: str) -> float:
    from v360.pipeline.cli import build as cli

    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli.build_main(["--buildings", str(lst), "--out", store_location, "--registry", REGISTRY, "--quiet",
                             "--set", f"pipeline.views_per_shard={PER_SHARD}", flag])
    if rc != 0:
        raise SystemExit(f"v360-build {flag} on {store_location} exited {rc}")
    return time.perf_counter() - t0


def _fresh_plan(work: Path, name: str, lst: Path):
    """A new store with every building prepared (as v360-build prepares it), and its plan (all to run)."""
    from v360.pipeline.plan.buildings import inspect_buildings, read_building_list
    from v360.pipeline.plan.config import resolve_config
    from v360.pipeline.plan.plan import prepare_store
    from v360.framework.registry import load_registry
    from v360.pipeline.store.store import Store

    loc = str(work / f"{name}.zarr")
    registry = load_registry(REGISTRY)
    config = resolve_config(registry, [], [f"pipeline.views_per_shard={PER_SHARD}"])
    store = Store(loc, create=True)
    infos = inspect_buildings(read_building_list(str(lst), registry.sources), {}, PER_SHARD, sources=registry.sources)
    prepare_store(store, registry, infos, registry.dims(config.params), PER_SHARD)
    return loc, _plan(loc, lst)[0]


def run_inline(plan) -> dict:
    from v360.pipeline.run import runner

    inside = [0.0]
    real = runner.execute_task

    def timed(spec):
        t0 = time.perf_counter()
        try:
            return real(spec)
        finally:
            inside[0] += time.perf_counter() - t0

    runner.execute_task = timed
    try:
        t0 = time.perf_counter()
        result = runner.execute_plan(plan, workers=0, quiet=True)
        wall = time.perf_counter() - t0
    finally:
        runner.execute_task = real
    n = len(result.succeeded)
    if not result.ok:
        raise SystemExit(f"inline run failed: {list(result.failed.items())[:3]}")
    return {"tasks": n, "wall_s": wall, "ms_per_task": 1000 * wall / n,
            "overhead_ms_per_task": 1000 * (wall - inside[0]) / n}


def run_dask(plan, workers: int = 2, fuse: bool = True) -> dict:
    from distributed import get_task_stream

    from v360.pipeline.run import runner

    todo = {t.id: t for t in plan.to_run()}
    result = runner.RunResult()
    progress = runner.Progress(len(todo), quiet=True)
    with runner.dask_client(workers, None, quiet=True) as client:
        client.wait_for_workers(workers)
        with get_task_stream(client) as ts:
            t0 = time.perf_counter()
            runner._run_dask(client, todo, result, progress, False, fuse=fuse)
            wall = time.perf_counter() - t0
        busy = sum(s["stop"] - s["start"] for rec in ts.data for s in rec.get("startstops", ())
                   if s.get("action") == "compute")
    progress.close()
    if not result.ok:
        raise SystemExit(f"dask run failed: {list(result.failed.items())[:3]}")
    n = len(result.succeeded)
    return {"tasks": n, "wall_s": wall, "ms_per_task": 1000 * wall / n, "busy_s": busy,
            "overhead_ms_per_task": 1000 * max(0.0, wall - busy / workers) / n}


@contextlib.contextmanager
def moto_server(work: Path):
    """An s3fs file system on a moto S3 server on 127.0.0.1, or None where moto/s3fs are missing."""
    try:
        import moto  # noqa: F401
        import s3fs  # noqa: F401
    except ImportError:
        yield None
        return
    from helpers.moto_s3 import moto_s3

    with moto_s3(work, BUCKET, key="v360-bench") as fs:
        yield fs


def _write_indexes(loc: str, url: str) -> float:
    """The building indexes of the S3 copy as a build on S3 leaves them: per building (and the
    dataset tasks), its markers' texts through marker_cache.write_building_index, as the driver does
    when the building's last task settles (one index GET and one PUT a building)."""
    from v360.pipeline.io.files import Files
    from concurrent.futures import ThreadPoolExecutor

    from v360.pipeline.store.marker_cache import marker_prefix, write_building_index

    base = Path(loc)
    by: dict[str, dict[str, str]] = {}
    for p in (base / "_v360" / "markers").rglob("*.json"):
        if not p.name.startswith("."):
            rel = p.relative_to(base).as_posix()
            by.setdefault(marker_prefix(rel), {})[rel] = p.read_text(encoding="utf-8")
    files = Files(url)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=8) as pool:  # the build writes them
        ok = list(pool.map(lambda item: write_building_index(files, *item), sorted(by.items())))
    elapsed = time.perf_counter() - t0  # one at a time, spread over its run; the bench on a few threads
    if not all(ok):
        raise SystemExit("a building index could not be written to moto")
    return elapsed


def measure(tasks: int, work: Path, fs, unfused: bool = True, dask: bool = True, s3_cold_max: int = 10**9) -> dict:
    lst = _building_list(work, tasks)
    row: dict = {}
    loc, plan = _fresh_plan(work, f"inline-{tasks}", lst)
    row["tasks"] = len(plan.tasks)
    row["inline"] = run_inline(plan)
    if dask:
        _, plan_d = _fresh_plan(work, f"dask-{tasks}", lst)
        row["dask"] = run_dask(plan_d)
        shutil.rmtree(work / f"dask-{tasks}.zarr", ignore_errors=True)
    if unfused and dask:  # the baseline: every task its own dask task
        _, plan_u = _fresh_plan(work, f"dask-unfused-{tasks}", lst)
        row["dask_unfused"] = run_dask(plan_u, fuse=False)
        shutil.rmtree(work / f"dask-unfused-{tasks}.zarr", ignore_errors=True)
    done_plan, row["plan_s"] = _plan(loc, lst)  # every task done now: every marker is read
    if any(t.action != "done" for t in done_plan.tasks.values()):
        raise SystemExit("the finished store still has tasks to run")
    row["status_s"] = _cli_seconds(loc, lst, "--status")
    row["dry_run_s"] = _cli_seconds(loc, lst, "--dry-run")
    if fs is not None:
        url = f"s3://{BUCKET}/store-{tasks}.zarr"
        t0 = time.perf_counter()
        fs.put(loc, url.removeprefix("s3://"), recursive=True)
        row["s3_upload_s"] = time.perf_counter() - t0
        bucket_root = url.removeprefix("s3://")
        row["s3_index_s"] = _write_indexes(loc, url)
        row["s3_status_cold_s"] = _cli_seconds(url, lst, "--status")  # no marker cache: the indexes alone
        if fs.exists(f"{bucket_root}/{CACHE_DIR}"):
            fs.rm(f"{bucket_root}/{CACHE_DIR}", recursive=True)
        s3_plan, row["s3_plan_cold_s"] = _plan(url, lst)
        if any(t.action != "done" for t in s3_plan.tasks.values()):
            raise SystemExit("the store copied to S3 does not read as finished")
        row["s3_status_s"] = _cli_seconds(url, lst, "--status")  # warm: again, as they are now
        row["s3_plan_s"] = _plan(url, lst)[1]
        row["s3_dry_run_s"] = _cli_seconds(url, lst, "--dry-run")
        row["s3_status_noindex_s"] = row["s3_plan_noindex_s"] = None
        if row["tasks"] <= s3_cold_max:  # a store from before the index: every marker one GET
            for d in (INDEX_DIR, CACHE_DIR):
                if fs.exists(f"{bucket_root}/{d}"):
                    fs.rm(f"{bucket_root}/{d}", recursive=True)
            row["s3_status_noindex_s"] = _cli_seconds(url, lst, "--status")
            fs.rm(f"{bucket_root}/{CACHE_DIR}", recursive=True)
            row["s3_plan_noindex_s"] = _plan(url, lst)[1]
    shutil.rmtree(loc, ignore_errors=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=[1000, 5000, 25000])
    ap.add_argument("--smoke", action="store_true", help="71 and 211 tasks: the form of the output")
    ap.add_argument("--no-s3", action="store_true", help="skip the moto S3 store")
    ap.add_argument("--no-unfused", action="store_true", help="skip the unfused dask baseline (it is slow at 25k)")
    ap.add_argument("--s3-cold-max", type=int, default=10**9, metavar="N",
                    help="measure S3 without index nor cache (every marker one GET) only up to N tasks "
                    "(moto's GET rate makes it long)")
    ap.add_argument("--no-dask", action="store_true", help="skip the dask runs (plan, status and S3 figures only; "
                    "the dask figures are then null and no target is met)")
    args = ap.parse_args(argv)
    sizes = [71, 211] if args.smoke else sorted(args.tasks)
    rows = []
    with tempfile.TemporaryDirectory(prefix="v360-driver-bench-") as tmp:
        work = Path(tmp)
        with (contextlib.nullcontext(None) if args.no_s3 else moto_server(work)) as fs:
            for n in sizes:
                row = measure(n, work, fs, unfused=not args.no_unfused, dask=not args.no_dask,
                              s3_cold_max=args.s3_cold_max)
                rows.append(row)
                print(f"measured {row['tasks']} tasks", file=sys.stderr, flush=True)
    print(f"{'tasks':>7} {'inline ms/t':>11} {'(overhead)':>10} {'dask ms/t':>9} {'(overhead)':>10} "
          f"{'unfused':>7} {'(overhead)':>10} "
          f"{'plan s':>7} {'status s':>8} {'dry-run s':>9} {'S3 plan':>7} {'S3 status':>9} {'S3 dry':>6} "
          f"{'S3 plan cold':>12} {'S3 status cold':>14} {'S3 plan noindex':>15} {'S3 status noindex':>17}")
    for r in rows:
        s3 = [r.get(k) for k in ("s3_plan_s", "s3_status_s", "s3_dry_run_s", "s3_plan_cold_s", "s3_status_cold_s",
                                 "s3_plan_noindex_s", "s3_status_noindex_s")]
        print(f"{r['tasks']:>7} {r['inline']['ms_per_task']:>11.2f} {r['inline']['overhead_ms_per_task']:>10.2f} "
              + (f"{r['dask']['ms_per_task']:>9.2f} {r['dask']['overhead_ms_per_task']:>10.2f} " if "dask" in r
                 else f"{'-':>9} {'-':>10} ")
              + (f"{r['dask_unfused']['ms_per_task']:>7.2f} {r['dask_unfused']['overhead_ms_per_task']:>10.2f} "
                 if "dask_unfused" in r else f"{'-':>7} {'-':>10} ") + f"{r['plan_s']:>7.2f} "
              f"{r['status_s']:>8.2f} {r['dry_run_s']:>9.2f} "
              + " ".join(f"{v:>7.2f}" if v is not None else f"{'-':>7}" for v in s3))
    big, small = rows[-1], rows[0]
    dask = "dask" in big
    growth = (big["dask"]["overhead_ms_per_task"] / max(small["dask"]["overhead_ms_per_task"], 1e-9) if dask
              else None)
    full = big["tasks"] >= 20000
    figures = {
        "tasks": big["tasks"], "overhead_ms_per_task": round(big["dask"]["overhead_ms_per_task"], 3) if dask else None,
        "inline_overhead_ms_per_task": round(big["inline"]["overhead_ms_per_task"], 3),
        "growth": round(growth, 3) if dask else None,
        "fused_speedup": round(big["dask_unfused"]["wall_s"] / big["dask"]["wall_s"], 3) if "dask_unfused" in big else None,
        "unfused_overhead_ms_per_task": round(big["dask_unfused"]["overhead_ms_per_task"], 3) if "dask_unfused" in big
        else None, "plan_s": round(big["plan_s"], 3), "status_s": round(big["status_s"], 3),
        "dry_run_s": round(big["dry_run_s"], 3),
        # S3: *_cold_s with no marker cache (every marker read), the others with the caches current
        "s3_plan_s": big.get("s3_plan_s"), "s3_status_s": big.get("s3_status_s"),
        "s3_plan_cold_s": big.get("s3_plan_cold_s"), "s3_status_cold_s": big.get("s3_status_cold_s"),
        "s3_plan_noindex_s": big.get("s3_plan_noindex_s"), "s3_status_noindex_s": big.get("s3_status_noindex_s"),
        "s3_index_s": big.get("s3_index_s"),
        "targets_checked": full,
        # the local targets, and the S3 ones only where S3 was measured (None: not measured, not met)
        "targets_met": (full and dask and big["dask"]["overhead_ms_per_task"] <= 2.0 and growth <= 1.3
                        and big["plan_s"] <= 30 and big["status_s"] <= 30),
        "s3_targets_met": (None if big.get("s3_plan_s") is None or big.get("s3_status_s") is None
                           else full and big["s3_plan_s"] <= 120 and big["s3_status_s"] <= 120),
        "s3_cold_targets_met": (None if big.get("s3_plan_cold_s") is None or big.get("s3_status_cold_s") is None
                                else full and big["s3_plan_cold_s"] <= 120 and big["s3_status_cold_s"] <= 120),
        "smoke": bool(args.smoke), "rows": rows,
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
