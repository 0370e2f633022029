"""Full-scale rehearsal: the paper's whole dataset (96 buildings, 12,213 views) through `v360-build`
and `v360-export` at a tiny size, with what it costs.

    .venv/bin/python bench/rehearsal.py                  # the whole dataset (~27 min on 2 cores)
    .venv/bin/python bench/rehearsal.py --fraction 0.01  # a proportional subset
    .venv/bin/python bench/rehearsal.py --fraction 0.05 --height 256   # ... at the export's size, exported
    .venv/bin/python bench/rehearsal.py --smoke          # one building, 8 views, 8x16: the form only

Buildings: bench/rehearsal_views.tsv gives the real number of views of each building (source of
the counts written there). Each becomes a synthetic box room in its source's real file format
(Matterport3D .house + meshes, Stanford2D3D poses + OBJs) under the building's real id, with that
many scan positions on a grid inside it, so the build reads them through the product's adapters.
--fraction F keeps round(96 F) buildings (at least 1), evenly spread over the buildings sorted by
view count, with their real view counts.

The chain runs at --height (default 16: 16x32 panoramas), 1 sample per pixel, 4 views a shard, on
--workers (default 2) local dask workers; then the QA report (part of v360-build), then one export
(--export-format, default pano3d, on --workers local workers; only at --height 256, the size
3D60 and Pano3D need), timed, with its views per second and the whole dataset's projected export
time (12,213 views at that rate). Reported: wall time and
the driver's share of it (wall minus the task time on the workers over the worker count), scene
builds (render shards that built their scene), the CPU sets the render processes were held to
(framework/cpus.py), status / dry-run / report seconds, the report's
size and its index page's size, the store's size and file count.
The last line is JSON with every figure.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v360.pipeline.state import state  # noqa: E402 - after the path insert

VIEWS_FILE = Path(__file__).with_name("rehearsal_views.tsv")


def read_counts() -> list[tuple[str, str, int]]:
    out = []
    for line in VIEWS_FILE.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            source, bid, n = line.split("\t")
            out.append((source, bid, int(n)))
    return out


def choose(counts: list, fraction: float) -> list:
    """round(len * fraction) buildings (>= 1) at evenly spaced ranks of the view-count order."""
    if fraction >= 1:
        return list(counts)
    k = max(1, round(len(counts) * fraction))
    ranked = sorted(counts, key=lambda c: (c[2], c[1]))
    picks = [ranked[min(len(ranked) - 1, int((i + 0.5) * len(ranked) / k))] for i in range(k)]
    return picks


def generate(source: str, bid: str, n_views: int, root: Path) -> None:
    """A box room in `source`'s file format named `bid`, with n_views scan positions on a grid."""
    from v360.sources.synthetic import scenes, writers
    from v360.sources.synthetic.geometry import DEFAULT_CELL_M

    fmt = "matterport3d" if source == "matterport3d" else "stanford2d3d"

    def scene(cell):
        sc = scenes.box_room(cell, fmt)
        side = math.ceil(math.sqrt(n_views))
        xs = np.linspace(-0.9, 3.3, side)
        ys = np.linspace(-0.4, 2.8, side)
        grid = np.array([(x, y, 1.5) for y in ys for x in xs][:n_views])
        sc.scan_xyz, sc.scan_region = grid, [0] * n_views
        return sc

    scenes.SCENES[bid] = scene  # the generator's own path from a scene to files (names, truth)
    try:
        sc, tr = scenes.build_scene(bid, DEFAULT_CELL_M)
    finally:
        scenes.SCENES.pop(bid, None)
    writers.write_scene(sc, tr, root, "flat")


def run(cmd: list[str], what: str) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{what} failed (rc {r.returncode}):\n{r.stderr[-4000:]}")
    return time.perf_counter() - t0


def tree_size(path: Path) -> tuple[int, int]:
    n = size = 0
    for p in path.rglob("*"):
        if p.is_file():
            n += 1
            size += p.stat().st_size
    return size, n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fraction", type=float, default=1.0)
    ap.add_argument("--height", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--export-format", default="pano3d", choices=("pano3d", "3d60"))
    ap.add_argument("--work", default=None, help="work folder (default: a temporary one, removed)")
    ap.add_argument("--smoke", action="store_true", help="one building, 8 views, height 8 (the form of the run)")
    args = ap.parse_args(argv)
    counts = read_counts()
    if args.smoke:  # the form of the run only: the smallest building, 8 of its views, 8x16
        args.height = 8
        smallest = min(counts, key=lambda c: (c[2], c[1]))
        picked = [(smallest[0], smallest[1], min(8, smallest[2]))]
    else:
        picked = choose(counts, args.fraction)
    tmp = None if args.work else tempfile.TemporaryDirectory(prefix="v360-rehearsal-")
    work = Path(args.work or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    roots = {"matterport3d": work / "src" / "mp3d", "stanford2d3d": work / "src" / "s2d3d"}
    for source, bid, n in picked:
        if not (roots[source] / bid).exists():
            generate(source, bid, n, roots[source])
    gen_s = time.perf_counter() - t0
    lst = work / "buildings.txt"
    lst.write_text("".join(f"{s}/{b}\n" for s, b, _ in picked))
    store, report = work / "360v.zarr", work / "360v.zarr.report"
    cli = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())"]
    common = ["--buildings", str(lst), "--out", str(store),
              "--set", f"render.height={args.height}", "--set", "render.samples=1",
              "--set", "pipeline.views_per_shard=4"]
    common += [f"--data-root={s}={roots[s]}" for s in sorted({p[0] for p in picked})]
    build_s = run(cli + common + ["--workers", str(args.workers), "--quiet"], "v360-build")
    status_s = run(cli + common + ["--status"], "v360-build --status")
    dry_s = run(cli + common + ["--dry-run"], "v360-build --dry-run")
    export_s = None  # the export formats fix their size (512x256): a tiny rehearsal cannot export
    if args.height == 256:
        export_s = run([sys.executable, "-c", "import sys; from v360.export.cli import main; sys.exit(main())",
                        "--store", str(store), "--format", args.export_format, "--out",
                        str(work / f"export-{args.export_format}"), "--no-progress", "--workers", str(args.workers)],
                       "v360-export")

    markers = []
    for p in (store / "_v360" / "markers").rglob("*.json"):
        if not state.is_failure_record(p.name):
            markers.append(json.loads(p.read_text()))
    renders = [m for m in markers if m.get("stage") == "render"]
    facts = [((m.get("facts") or {}).get("render") or {}) for m in renders]
    scene_builds = sum(1 for f in facts if not f.get("scene_reused"))
    cpu_sets = sorted({tuple(f["cpus"]) for f in facts if f.get("cpus")})  # framework/cpus.py
    task_s = sum(float(m.get("seconds") or 0) for m in markers)
    rep = next((m for m in markers if m.get("stage") == "report"), {})
    store_bytes, store_files = tree_size(store)
    report_bytes, report_files = tree_size(report)
    index = report / "index.html"
    views = sum(n for _, _, n in picked)
    figures = {
        "fraction": None if args.smoke else args.fraction, "smoke": bool(args.smoke), "buildings": len(picked),
        "views": views, "height": args.height,
        "workers": args.workers, "tasks": len(markers), "generate_s": round(gen_s, 1),
        "build_wall_s": round(build_s, 1), "task_s": round(task_s, 1),
        "driver_share": round(max(0.0, build_s - task_s / args.workers) / build_s, 3),
        "render_shards": len(renders), "scene_builds": scene_builds, "render_cpu_sets": [list(c) for c in cpu_sets],
        "status_s": round(status_s, 2), "dry_run_s": round(dry_s, 2), "report_s": round(float(rep.get("seconds") or 0), 2),
        "report_bytes": report_bytes, "report_files": report_files,
        "index_bytes": index.stat().st_size if index.exists() else None,
        "store_bytes": store_bytes, "store_files": store_files,
        "export_format": args.export_format, "export_s": None if export_s is None else round(export_s, 1),
        "export_views_per_s": None if export_s is None else round(views / export_s, 3),
        "export_whole_dataset_projected_h": None if export_s is None else round(sum(c[2] for c in counts) * export_s / views / 3600, 2),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
    }
    print(f"{len(picked)} buildings, {views} views, {len(markers)} tasks: build {build_s:.1f} s "
          f"(driver share {figures['driver_share']:.0%}), {scene_builds} scene builds over {len(renders)} render "
          f"shards; status {status_s:.1f} s, dry-run {dry_s:.1f} s, report {figures['report_s']} s "
          f"({report_bytes / 1e6:.1f} MB, index {figures['index_bytes']} B); store {store_bytes / 1e6:.1f} MB in "
          f"{store_files} files; export " + ("skipped (it needs height 256)" if export_s is None else
                                          f"{args.export_format} {export_s:.1f} s ({views / export_s:.2f} views/s; the "
                                          f"whole dataset: {figures['export_whole_dataset_projected_h']} h projected)"))
    print(json.dumps(figures))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
