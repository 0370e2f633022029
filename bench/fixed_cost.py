"""Per-shard fixed costs of the render stage: a fresh Blender process per shard (the old route) vs the
persistent process per worker (v360.render.server), in one command.

    .venv/bin/python bench/fixed_cost.py                          # ~1M faces, 512x256, 4 views per shard
    .venv/bin/python bench/fixed_cost.py --faces 0 --demo box_room --height 64   # quick
    .venv/bin/python bench/fixed_cost.py --smoke          # every code path, tiny, fresh temp folder (CI)

A shard's fixed cost = its wall time (job sent -> arrays readable by the caller, plus one read pass
over them, as the store write does) minus the time Blender spends in its renders (the worker's own
per-camera timings: full render + 1-sample normal render, EXR read and decode included). For

  fresh    one new process per shard (`worker.run_job`: process start, building load, scene
           build, renders, arrays back through an .npz in the temp folder);
  cold     the persistent process's first shard (process start, load and scene build as fresh,
           arrays back through memory maps);
  warm     later shards of the same building on the same process (the steady state: what every
           shard but a worker's first pays while `render.process_shards` allows),

it prints fixed seconds per shard and per view, and the fixed cost per view as a fraction of one
rig's render time: the measured one (at --samples), and --fast-rig-s (default 15 s, issue 11's
target for the fast sampling route on the ~1M-face building: the route this must stay <= 5% of).
The arrays of the fresh and warm routes are compared exactly (they must be identical). The last
line is JSON with every figure. --smoke: the same code paths at tiny sizes (figures mean nothing).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v360 import conventions  # noqa: E402
from v360.render import params as render_params, server, shard, worker  # noqa: E402


def _building(args) -> tuple[str, str, str, np.ndarray]:
    """(source, building_id, data_root, scan position (3,))"""
    from v360.sources import scan_positions, synthetic

    work = Path(args.work) / f"generator-{synthetic.GENERATOR_VERSION}"  # a new generator: new buildings
    if args.faces > 0:
        name, root = f"large_{args.faces}", work / "large"
        if not (root / name).is_dir():
            t0 = time.perf_counter()
            synthetic.generate_large(root, args.faces, name=name)
            print(f"# generated {name} in {time.perf_counter() - t0:.1f} s", flush=True)
    else:
        name, root = args.demo, work / "demo"
        synthetic.ensure_generated(name, root)
    scans = np.asarray(scan_positions("matterport3d", name, str(root)).xyz)
    return "matterport3d", name, str(root), scans[0]


def _job(src, bid, root, scan, shard: int, args, params) -> worker.RenderJob:
    # views of a shard: the scan position moved by a few cm (stays inside the room)
    offsets = np.array([[0.03 * (shard * args.views + v), 0.02 * v, 0.0] for v in range(args.views)])
    cams = conventions.rig_positions(scan[None] + offsets, params.baseline)
    return worker.RenderJob(src, bid, root, cams.tolist(), params.resolved())


def _read_pass(arrays: dict, buffers: dict) -> None:
    for k, a in arrays.items():
        buf = buffers.setdefault(k, np.empty(a.shape, a.dtype))
        np.copyto(buf, a)


def _render_s(meta) -> float:
    t = meta.timings if hasattr(meta, "timings") else meta["timings"]
    return float(sum(t["full_s"]) + sum(t["centre_s"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--faces", type=int, default=1_000_000, help="large building size (0 = use --demo)")
    ap.add_argument("--demo", default="box_room")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--samples", type=int, default=16, help="samples per pixel (fixed costs do not depend on it)")
    ap.add_argument("--views", type=int, default=4, help="views per shard (pipeline.views_per_shard)")
    ap.add_argument("--shards", type=int, default=2, help="shards timed per route (warm: after the cold one)")
    ap.add_argument("--threads", type=int, default=0, help="render threads (0 = all cores)")
    ap.add_argument("--fast-rig-s", type=float, default=15.0, help="rig render time of the fast route (s)")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "v360-bench"))
    ap.add_argument("--device", default="cpu", choices=render_params.DEVICES,
                    help="render.device: on a GPU, cold = the first shard (kernel loading, scene upload), "
                         "warm = later shards")
    ap.add_argument("--smoke", action="store_true", help="every code path at tiny sizes, fresh temporary work folder (CI)")
    args = ap.parse_args(argv)
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="v360-bench-fixed-cost-smoke-") as tmp:
            args.work, args.faces, args.demo, args.height, args.samples = tmp, 0, "box_room", 16, 1
            args.views, args.shards = 2, 2
            return run(args)
    return run(args)


def run(args) -> int:
    src, bid, root, scan = _building(args)
    threads = args.threads or (os.cpu_count() or 1)
    params = render_params.RenderParams(height=args.height, samples=args.samples, threads=threads,
                                        device=args.device)
    mb_per_view = sum(np.prod(s) * d.itemsize for s, d, _ in shard.output_layout(4, params).values()) / 1e6
    print(f"# {bid}, {2 * args.height}x{args.height}, {args.samples} spp, "
          f"{args.views} views/shard, {threads} threads, {mb_per_view:.1f} MB of arrays per view", flush=True)

    rows, buffers = {"fresh": [], "cold": [], "warm": []}, {}
    fresh_arrays = {}
    for k in range(args.shards):
        job = _job(src, bid, root, scan, k, args, params)
        t0 = time.perf_counter()
        arrays, meta = worker.run_job(job)
        _read_pass(arrays, buffers)
        wall = time.perf_counter() - t0
        rows["fresh"].append((wall, _render_s(meta)))
        fresh_arrays[k] = arrays
        print(f"fresh shard {k}: wall {wall:.2f} s, render {_render_s(meta):.2f} s", flush=True)
    server.POOL.close_all()
    identical = True
    for k in range(args.shards + 1):
        job = _job(src, bid, root, scan, k % args.shards, args, params)
        t0 = time.perf_counter()
        with server.render_shard(job, params) as (arrays, meta):
            _read_pass(arrays, buffers)
            wall = time.perf_counter() - t0
            same = all(np.array_equal(arrays[n], fresh_arrays[k % args.shards][n]) for n in arrays)
        identical &= same
        route = "cold" if k == 0 else "warm"
        rows[route].append((wall, _render_s(meta)))
        device = meta.device
        print(f"{route} shard {k % args.shards}: wall {wall:.2f} s, render {_render_s(meta):.2f} s, "
              f"identical to fresh: {same}", flush=True)
    server.POOL.close_all()

    figures: dict = {"smoke": bool(args.smoke), "load_avg_1m": round(os.getloadavg()[0], 2), "building": bid, "height": args.height, "samples": args.samples, "views_per_shard": args.views,
                     "threads": threads, "mb_per_view": round(mb_per_view, 2), "identical": bool(identical),
                     "device": device}
    rig_render = np.mean([r for w, r in rows["fresh"] + rows["warm"]]) / args.views
    print()
    print("| route | fixed s per shard | fixed s per view | per view / rig render (measured) "
          f"| per view / fast rig ({args.fast_rig_s:g} s) |")
    print("|---|---|---|---|---|")
    for route, rs in rows.items():
        fixed = float(np.median([w - r for w, r in rs]))
        per_view = fixed / args.views
        figures[route] = {"fixed_shard_s": round(fixed, 3), "fixed_view_s": round(per_view, 3),
                          "fraction_of_rig": round(per_view / rig_render, 4),
                          "fraction_of_fast_rig": round(per_view / args.fast_rig_s, 4)}
        print(f"| {route} | {fixed:.2f} | {per_view:.3f} | {100 * per_view / rig_render:.1f}% "
              f"| {100 * per_view / args.fast_rig_s:.1f}% |")
    figures["rig_render_s"] = round(float(rig_render), 3)
    figures["fresh_over_warm_fixed"] = round(figures["fresh"]["fixed_shard_s"] / max(figures["warm"]["fixed_shard_s"], 1e-6), 1)
    print(f"\nrig render time (measured, {args.samples} spp): {rig_render:.2f} s; fixed cost fresh/warm: "
          f"{figures['fresh_over_warm_fixed']}x; arrays identical: {identical}")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
