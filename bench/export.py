"""Export benchmark: views per second of `v360-export` in one process and on N local dask workers,
where the time goes (read, convert, encode, write), the EXR compressions measured, and today's
export (before issue 28: one process, ZIP EXRs) as the baseline, all in one command.

    .venv/bin/python bench/export.py                     # 96 views at 256 rows, pano3d, 2 workers
    .venv/bin/python bench/export.py --views 48 --workers 2 --format 3d60
    .venv/bin/python bench/export.py --store out/360v.zarr   # a built store (height 256)
    .venv/bin/python bench/export.py --smoke             # 2 views: the form of the run only (a test runs it)

The store is built by `v360-build` (Blender, 1 sample per pixel, 4 views a shard) from a box room in
the Matterport3D file format with --views scan positions (bench/rehearsal.py's generator), or
--store names a built one. In one command, each run into a new folder:
  today     export(workers=0, exr_compression="opencv-zip"): one process, EXRs by OpenCV's
            imencode with ZIP as earlier versions wrote them (the rest of the code path is this
            version's);
  inline    export(workers=0): one process (`--workers 0`), files.EXR_COMPRESSION;
  1         export(workers=1): one local dask worker (`--workers 1`), what the issue's ratio is to;
  N         export(workers=N): N local dask workers.
The dask runs' times include the local cluster's start, which runs beside the export's planning
(cluster_start_s: its seconds until connected; cluster_wait_s: those the export waited for it after
planning; views_per_s_after_start: the rate without that wait).
Each run is repeated --repeat times (fresh folder each), the best kept; 1 and N run in turn
(1, N, 1, N, ...) and the ratio is also taken pair by pair (n_over_1_pairs, n_over_1_median_pair:
what targets_met judges). CPU figures: the job
thread's CPU per phase (zarr decodes in threads of its own, so "read" CPU is low), and the CPU of
the processes running the jobs while they ran (cpu_s_per_view): on a loaded machine the better
measure of cost. The folders of 1 and N
must be byte-identical to inline's (checked: "identical"). Phases are the seconds the jobs spent reading
(v360.reader), converting (formats.unit_items), encoding (files.encode) and writing, summed over
jobs (so over N processes for run N). The codec table encodes the first view's depth, normal and
class (nyu40) arrays with every EXR compression OpenCV writes, and decodes each with OpenCV (what
the loaders use) to check it is lossless. The last line is JSON with views_per_s_1 (one worker),
views_per_s_n, workers, n_over_1, n_over_1_median_pair, targets_met (issue 28: N workers >= 3 views/s
and, median over the pairs, >= 1.8x one worker), views_per_s_inline, cpu_s_per_view of each run, every figure, and the load average.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

BUILDING = ("matterport3d", "17DRP5sb8fy")


def build(work: Path, views: int) -> Path:
    import rehearsal

    src = work / "src"
    if not (src / BUILDING[1]).exists():
        rehearsal.generate(BUILDING[0], BUILDING[1], views, src)
    lst = work / "buildings.txt"
    lst.write_text(f"{BUILDING[0]}/{BUILDING[1]}\n")
    store = work / "360v.zarr"
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
           "--buildings", str(lst), "--out", str(store), f"--data-root={BUILDING[0]}={src}", "--workers", "2",
           "--quiet", "--set", "render.height=256", "--set", "render.samples=1", "--set", "pipeline.views_per_shard=4"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"v360-build failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return store


def _openexr_reads(buf: bytes, a: np.ndarray) -> bool | None:
    """Whether the OpenEXR package reads `buf` back as `a` bit for bit (None: not installed)."""
    try:
        import OpenEXR
    except ImportError:
        return None
    with tempfile.NamedTemporaryFile(suffix=".exr") as f:
        f.write(buf)
        f.flush()
        try:
            channels = OpenEXR.File(f.name).channels()
        except Exception:  # noqa: BLE001 - a file it cannot read
            return False
    (key,) = channels
    px = channels[key].pixels
    px = px[..., ::-1] if key == "RGB" else px
    return px.shape == a.shape and np.array_equal(px, a)


def codec_table(store: Path) -> list[dict]:
    import cv2

    from v360.export import files as F
    from v360.export.formats import depth_with_inf
    from v360.reader import open_dataset

    ds = open_dataset(str(store))
    b = ds.buildings[0]
    s = ds.sample(b, 0, "center", arrays=["depth", "depth_valid", "normal", "nyu40"])
    arrays = {"depth": depth_with_inf(s), "normal": np.asarray(s["normal"], np.float32),
              "class": np.repeat(np.asarray(s["nyu40"], np.float32)[..., None], 3, axis=-1)}
    rows = []
    for name in F.EXR_COMPRESSIONS:
        row = {"compression": name, "encode_ms": 0.0, "decode_ms": 0.0, "bytes": 0, "lossless": True}
        for key, a in arrays.items():
            reps = 5
            t0 = time.perf_counter()
            for _ in range(reps):
                buf = F.exr(a, name)
            row["encode_ms"] += (time.perf_counter() - t0) / reps * 1e3
            t0 = time.perf_counter()
            back = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
            row["decode_ms"] += (time.perf_counter() - t0) * 1e3
            row["opencv_reads"] = row.get("opencv_reads", True) and back is not None
            row["openexr_reads"] = row.get("openexr_reads", True) and _openexr_reads(buf, a)
            row["bytes"] += len(buf)
            row[f"{key}_bytes"] = len(buf)
            same = back is not None and back.shape == a.shape and np.array_equal(back, a)
            row[f"{key}_lossless"] = bool(same)
            row["lossless"] = row["lossless"] and bool(same)
        row["encode_ms"], row["decode_ms"] = round(row["encode_ms"], 2), round(row["decode_ms"], 2)
        rows.append(row)
    zip_bytes = next(r["bytes"] for r in rows if r["compression"] == "opencv-zip")  # earlier versions' EXRs
    for r in rows:
        r["size_over_opencv_zip"] = round(r["bytes"] / zip_bytes, 3)
    return rows


def one_run(store: Path, out: Path, fmt: str, workers: int, exr_compression=None) -> dict:
    from v360.export.cli import export

    if out.exists():
        shutil.rmtree(out)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = export(str(store), fmt, out, progress=False, workers=workers, exr_compression=exr_compression)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if summary["failed"] or summary["unfinished"] or summary["stale"] or summary["damaged"]:
        raise SystemExit(f"export failed: {summary}")
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    start, wait = summary["cluster_start_s"], summary["cluster_wait_s"]
    return {"wall_s": round(wall, 3), "driver_cpu_s": round(cpu, 3), "views": summary["exported"],
            "views_per_s": round(summary["exported"] / wall, 3), "cluster_start_s": start, "cluster_wait_s": wait,
            "views_per_s_after_start": None if wait is None else round(summary["exported"] / (wall - wait), 3),
            "load_avg_1min": round(os.getloadavg()[0], 2), "files": summary["counts"]["written"],
            "bytes": size, "jobs": summary["jobs"], "phases_s": summary["seconds"],
            "phases_cpu_s": summary["cpu_seconds"], "job_process_cpu_s": summary["job_process_cpu_s"],
            "cpu_s_per_view": round(summary["job_process_cpu_s"] / max(1, summary["exported"]), 4)}


def best(store, out, fmt, workers, repeat, exr_compression=None) -> dict:
    return _best([one_run(store, out, fmt, workers, exr_compression) for _ in range(repeat)])


def _best(runs: list) -> dict:
    top = dict(min(runs, key=lambda r: r["wall_s"]))
    top["all_wall_s"] = [r["wall_s"] for r in runs]
    return top


def paired(store, work: Path, fmt, workers, repeat) -> tuple[dict, dict, list]:
    """1 worker and `workers` workers in turn (1, N, 1, N, ...), `repeat` pairs: (best of 1, best of N,
    the ratio N / 1 of each pair's views/s). Pairing keeps the ratio meaningful when the machine's
    speed drifts during the bench (other sessions on a shared machine)."""
    ones, manys = [], []
    for _ in range(repeat):
        ones.append(one_run(store, work / "e-1", fmt, 1))
        manys.append(one_run(store, work / "e-n", fmt, workers))
    ratios = [round(m["views_per_s"] / o["views_per_s"], 3) for o, m in zip(ones, manys)]
    return _best(ones), _best(manys), ratios


@contextlib.contextmanager
def own_session_cluster(work: Path, workers: int):
    """A `dask scheduler` and `workers` single-threaded `dask worker`s, each in a session of its own."""
    sched_file = work / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}  # as v360-export's local cluster
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                               "0", "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)], **quiet)]
    try:
        deadline = time.time() + 120
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(workers):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads",
                                           "1", "--host", "127.0.0.1", "--no-dashboard"], **quiet))
        from distributed import Client

        with Client(address, timeout="60s") as c:
            c.wait_for_workers(workers, timeout=180)
        yield address
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def same_tree(a: Path, b: Path) -> bool:
    from v360.export.files import JOURNAL, MARKER

    def files(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*")
                if p.is_file() and p.name not in (MARKER, JOURNAL)}

    fa, fb = files(a), files(b)
    return fa.keys() == fb.keys() and all(fa[k] == fb[k] for k in fa)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", help="a built store at height 256 (default: build one)")
    ap.add_argument("--views", type=int, default=96, help="views of the store the bench builds (enough that the "
                    "cluster's start is not most of the time)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--format", default="pano3d", choices=("pano3d", "3d60"))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--work", help="work folder (default: a temporary one, removed)")
    ap.add_argument("--own-sessions", action="store_true", help="also run N on a dask scheduler and N workers "
                    "each started in a session of its own (setsid): under autogroup scheduling each then gets "
                    "one fair share of the CPUs, as on a quiet machine (run the bench itself under setsid too)")
    ap.add_argument("--smoke", action="store_true", help="2 views, 1 repeat: the form of the run only")
    args = ap.parse_args(argv)
    if args.smoke:
        args.views, args.repeat, args.store = 2, 1, None
    tmp = None if args.work else tempfile.TemporaryDirectory(prefix="v360-bench-export-")
    work = Path(args.work or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    store = Path(args.store) if args.store else build(work, args.views)
    build_s = time.perf_counter() - t0
    from v360.export import files as F

    codecs = codec_table(store)
    today = best(store, work / "e-today", args.format, 0, args.repeat, "opencv-zip")
    inline = best(store, work / "e-0", args.format, 0, args.repeat)
    # one worker (what the ratio is to) and N workers, in pairs
    one, many, pair_ratios = paired(store, work, args.format, args.workers, args.repeat)
    identical = same_tree(work / "e-0", work / "e-1") and same_tree(work / "e-0", work / "e-n")
    sessions = None
    if args.own_sessions:
        with own_session_cluster(work, args.workers) as address:
            from v360.export.cli import export

            t0 = time.perf_counter()
            runs = []
            for _ in range(args.repeat):
                out = work / "e-sessions"
                if out.exists():
                    shutil.rmtree(out)
                t0 = time.perf_counter()
                summary = export(str(store), args.format, out, progress=False, scheduler=address)
                runs.append(time.perf_counter() - t0)
            wall = min(runs)
            sessions = {"wall_s": round(wall, 3), "all_wall_s": [round(x, 3) for x in runs],
                        "views_per_s": round(summary["exported"] / wall, 3),
                        "cpu_s_per_view": round(summary["job_process_cpu_s"] / max(1, summary["exported"]), 4),
                        "phases_s": summary["seconds"], "identical": same_tree(work / "e-0", out)}
            identical = identical and sessions["identical"]
    load1 = os.getloadavg()
    figures = {
        "smoke": bool(args.smoke), "format": args.format, "views": one["views"], "workers": args.workers,
        "exr_compression": F.EXR_COMPRESSION, "build_s": round(build_s, 1),
        "views_per_s_today": today["views_per_s"], "views_per_s_inline": inline["views_per_s"],
        "views_per_s_1": one["views_per_s"], "views_per_s_n": many["views_per_s"],
        "n_over_1": round(many["views_per_s"] / one["views_per_s"], 3),
        "n_over_1_pairs": pair_ratios, "n_over_1_median_pair": round(float(np.median(pair_ratios)), 3),
        "n_over_1_after_start": round(many["views_per_s_after_start"] / one["views_per_s_after_start"], 3),
        "n_over_inline": round(many["views_per_s"] / inline["views_per_s"], 3),
        "n_over_today": round(many["views_per_s"] / today["views_per_s"], 3),
        "inline_over_today": round(inline["views_per_s"] / today["views_per_s"], 3),
        "cluster_start_s_1": one["cluster_start_s"], "cluster_start_s_n": many["cluster_start_s"],
        "cpu_s_per_view": {"today": today["cpu_s_per_view"], "inline": inline["cpu_s_per_view"],
                           "1": one["cpu_s_per_view"], "n": many["cpu_s_per_view"]},
        # the ratio judged: the median over the pairs (a best-of on each side could pair a lucky N
        # with an unlucky 1)
        "targets_met": many["views_per_s"] >= 3.0 and float(np.median(pair_ratios)) >= 1.8,
        "bytes_over_today": round(inline["bytes"] / today["bytes"], 3), "identical": identical,
        "runs": {"today": today, "inline": inline, "1": one, "n": many}, "codecs": codecs, "own_sessions": sessions,
        "own_sessions_n_over_inline": None if sessions is None else round(sessions["views_per_s"] / inline["views_per_s"], 3),
        "load_avg_start": [round(x, 2) for x in load0], "load_avg_end": [round(x, 2) for x in load1],
        "cpus": os.cpu_count(),
    }
    print(f"store {store}: {one['views']} views, format {args.format}; load average {load0[0]:.2f} -> {load1[0]:.2f}")
    print("EXR compression (first view: depth + normal + class EXR; OpenCV encode / decode):")
    for c in codecs:
        print(f"  {c['compression']:6s} encode {c['encode_ms']:7.1f} ms  decode {c['decode_ms']:6.1f} ms  "
              f"{c['bytes'] / 1e3:8.1f} kB ({c['size_over_opencv_zip']:.2f}x opencv-zip)  lossless {c['lossless']}  "
              f"read by OpenCV {c['opencv_reads']}, OpenEXR {c['openexr_reads']}")
    for name, r in (("today (1 process, opencv-zip)", today), (f"1 process ({F.EXR_COMPRESSION})", inline),
                    (f"1 worker ({F.EXR_COMPRESSION})", one), (f"{args.workers} workers ({F.EXR_COMPRESSION})", many)):
        ph = ", ".join(f"{k} {v:.2f} s ({r['phases_cpu_s'][k]:.2f} CPU)" for k, v in r["phases_s"].items())
        start = "" if r["cluster_start_s"] is None else (f" (cluster start {r['cluster_start_s']:.2f} s; "
                                                         f"{r['views_per_s_after_start']:.2f} views/s after it)")
        print(f"  {name:30s} {r['wall_s']:7.2f} s wall  {r['views_per_s']:6.2f} views/s{start}  {r['bytes'] / 1e6:7.1f} MB  "
              f"{r['cpu_s_per_view']:.3f} CPU s/view (job processes)  phases: {ph}")
    print(f"  {args.workers} workers / 1 worker: {figures['n_over_1']:.2f}x best of each "
          f"({figures['n_over_1_after_start']:.2f}x after the wait for the cluster); pair by pair "
          f"{', '.join(f'{x:.2f}x' for x in pair_ratios)} (median {figures['n_over_1_median_pair']:.2f}x); / 1 process: {figures['n_over_inline']:.2f}x; / today: {figures['n_over_today']:.2f}x; "
          f"identical output: {identical}; targets (>= 3 views/s, >= 1.8x 1 worker) met: {figures['targets_met']}")
    if sessions is not None:
        print(f"  {args.workers} workers in sessions of their own (cluster started before): {sessions['wall_s']:.2f} s wall  "
              f"{sessions['views_per_s']:.2f} views/s ({figures['own_sessions_n_over_inline']:.2f}x 1 process)  "
              f"{sessions['cpu_s_per_view']:.3f} CPU s/view")
    print(json.dumps(figures))
    if tmp is not None:
        tmp.cleanup()
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
