"""Scale-out benchmark: render throughput (rigs per hour) with 1 and 2 dask workers at a fixed total
number of cores, the measured scaling ratio, and the projected time for the paper's 12,213 scan
positions on N machines.

    .venv/bin/python bench/scale.py                                  # demo buildings, 128x64, 32 spp
    .venv/bin/python bench/scale.py --height 256 --samples 512       # the paper's setting (slow)
    .venv/bin/python bench/scale.py --smoke                          # every code path, tiny (CI)

For each worker count w in --workers (default 1 2), it runs `v360-stage render` on the demo
building list into a fresh store through the pipeline's local dask cluster with w worker
processes and cores/w Blender threads each (what `--workers w` sets up: the total core count
stays fixed), one view per shard. Throughput comes from the tasks' own completion markers: rigs
rendered / (last task finished - first task started), so the cluster's start-up is not counted
but every per-shard cost (process start, building load, scene build, handing arrays back, the
store write) is. The scaling ratio is throughput(w=2) / throughput(w=1) at the same cores.

The projection assumes machines like this one, each running the better of the measured worker
counts, with throughput adding up across machines (one object store, no shared bottleneck: every
task writes its own shard objects) and the same mix of scene sizes; it is a projection, not a
measurement. The last line is JSON with every figure. --smoke: the same code paths on one small
building at tiny sizes in a fresh temporary work folder (figures mean nothing).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v360.pipeline.state import state  # noqa: E402 - after the path insert

PAPER_POSITIONS = 12_213


def _markers(store: Path) -> list[dict]:
    out = []
    for p in (store / "_v360" / "markers").rglob("shard-*.json"):
        if state.shard_of_marker_file(p.name) is not None:  # not a failure record
            out.append(json.loads(p.read_text()))
    return out


def run_once(workers: int, args, work: Path) -> dict:
    store = work / f"scale-w{workers}-{int(time.time())}.zarr"
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import stage_main; sys.exit(stage_main())",
           "render", "--buildings", str(args.buildings), "--out", str(store), "--workers", str(workers),
           "--data-root", f"synthetic={work / 'src'}", "--quiet",
           "--set", f"render.height={args.height}", "--set", f"render.samples={args.samples}",
           "--set", f"pipeline.views_per_shard={args.views_per_shard}"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"render run with {workers} worker(s) failed:\n{r.stderr[-3000:]}")
    ms = _markers(store)
    rigs = sum(m["identity"]["views"][1] - m["identity"]["views"][0] for m in ms)
    span = max(m["finished"] for m in ms) - min(m["started"] for m in ms)
    threads = {m["facts"]["render"]["threads"] for m in ms}
    reused = sum(1 for m in ms if m["facts"]["render"].get("scene_reused"))
    return {"workers": workers, "threads_per_worker": sorted(threads), "rigs": rigs, "tasks": len(ms),
            "scenes_reused": reused, "span_s": round(span, 2), "wall_s": round(wall, 2),
            "rigs_per_hour": round(3600.0 * rigs / span, 1), "s_per_rig": round(span / rigs, 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--buildings", default=str(ROOT / "manifests" / "demo.txt"))
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--views-per-shard", type=int, default=1)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--machines", type=int, nargs="+", default=[1, 10, 100], help="N for the projection")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "v360-bench-scale"))
    ap.add_argument("--smoke", action="store_true", help="every code path at tiny sizes, fresh temporary work folder (CI)")
    args = ap.parse_args(argv)
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="v360-bench-scale-smoke-") as tmp:
            lst = Path(tmp, "buildings.txt")
            lst.write_text("synthetic/box_room\n")
            args.work, args.buildings, args.height, args.samples = tmp, str(lst), 8, 1
            args.workers, args.machines = [1, 2], [1, 10]
            return run(args)
    return run(args)


def run(args) -> int:
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    cores = os.cpu_count() or 1
    print(f"# {cores} cores; {2 * args.height}x{args.height}, {args.samples} spp, {args.views_per_shard} "
          f"view(s) per shard; buildings {args.buildings}; load average before: {os.getloadavg()[0]:.2f}", flush=True)
    results = []
    for w in args.workers:
        res = run_once(w, args, work)
        res["load_avg_1m"] = round(os.getloadavg()[0], 2)
        results.append(res)
        print(f"{w} worker(s) x {res['threads_per_worker']} thread(s): {res['rigs']} rigs in {res['span_s']} s "
              f"-> {res['rigs_per_hour']} rigs/h ({res['scenes_reused']}/{res['tasks']} shards on a kept scene); "
              f"load {res['load_avg_1m']}", flush=True)
    figures: dict = {"smoke": bool(args.smoke), "cores": cores, "height": args.height, "samples": args.samples, "runs": results}
    by_w = {r["workers"]: r for r in results}
    if 1 in by_w and 2 in by_w:
        figures["scaling_ratio_2_over_1"] = round(by_w[2]["rigs_per_hour"] / by_w[1]["rigs_per_hour"], 3)
    best = max(results, key=lambda r: r["rigs_per_hour"])
    print()
    print("| workers x threads | rigs | span s | s per rig | rigs per hour |")
    print("|---|---|---|---|---|")
    for r in results:
        print(f"| {r['workers']} x {r['threads_per_worker'][0]} | {r['rigs']} | {r['span_s']} | {r['s_per_rig']} "
              f"| {r['rigs_per_hour']} |")
    if "scaling_ratio_2_over_1" in figures:
        print(f"\nscaling ratio (2 workers / 1 worker, same {cores} cores): {figures['scaling_ratio_2_over_1']}")
    print(f"\nprojected time for {PAPER_POSITIONS:,} positions (machines like this one, {best['workers']} "
          f"worker(s) each, at this resolution and sample count):")
    print("| machines | hours | days |")
    print("|---|---|---|")
    figures["projection"] = []
    for n in args.machines:
        hours = PAPER_POSITIONS / (best["rigs_per_hour"] * n)
        figures["projection"].append({"machines": n, "hours": round(hours, 2)})
        print(f"| {n} | {hours:.1f} | {hours / 24:.2f} |")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
