"""Reader benchmark: samples per second that v360.reader serves from a clean store, against raw zarr
reads of the same arrays in the same process.

    .venv/bin/python bench/reader.py                  # box_room + l_room at 256 rows, 7 passes
    .venv/bin/python bench/reader.py --smoke          # box_room at 32 rows, 1 pass (a test runs it)
    PYTHONPATH=<checkout of an older commit> .venv/bin/python bench/reader.py
                                                      # the same on that commit's v360 (store and reader)

The store is built by `v360-build` (Blender, 1 sample per pixel) in a temp folder, or --store
names a built one. Each pass, in turn:
  reader   open_dataset(store) and every sample of `samples()` with its default arrays; since
           issue 16 that includes each view's current-view judgement (markers and their upstream
           keys), the presence and size check of its shards and crc32c on every chunk;
  raw      zarr.open_group(store) and `array[view, camera]` of the same arrays for the same
           samples: no markers, no checks (crc32c still runs where the chunks carry it: it is
           part of zarr's codec chain).
The figure is the best (fastest) pass of each, the median too, and the best CPU time of the
process per pass (time.process_time: all its threads; less moved by other processes' load). The last line is JSON: reader_samples_per_s,
raw_zarr_samples_per_s, reader_over_raw (their ratio, the number to compare across commits, as
the machine's load moves both), checksummed (whether the chunks carry crc32c) and the v360
package that ran.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def build(store: Path, src: Path, buildings: list[str], height: int) -> float:
    lst = store.parent / "buildings.txt"
    lst.write_text("".join(f"{b}\n" for b in buildings))
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli import build_main; sys.exit(build_main())",
           "--buildings", str(lst), "--out", str(store), "--data-root", f"synthetic={src}", "--workers", "0",
           "--quiet", "--set", f"render.height={height}", "--set", "render.samples=1"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"v360-build failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def reader_pass(store: Path) -> tuple[int, float, float, list[str]]:
    from v360.reader import open_dataset  # imported before the first pass (main)

    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(str(store))
        n, names = 0, []
        for s in ds.samples():
            n += 1
            if not names:
                names = sorted(k for k, v in s.items() if isinstance(v, np.ndarray) and v.ndim >= 1)
    return n, time.perf_counter() - t0, time.process_time() - c0, names


def raw_pass(store: Path, names: list[str]) -> tuple[int, float, float]:
    import zarr  # imported before the first pass (main)

    t0, c0 = time.perf_counter(), time.process_time()
    root = zarr.open_group(str(store), mode="r")
    n = 0
    for source, sg in sorted(root.groups()):
        if source.startswith("_"):
            continue
        for _, g in sorted(sg.groups()):
            arrs = {name: a for name, a in g.arrays() if name in names}
            views, cams = next(iter(arrs.values())).shape[:2]
            for v in range(views):
                for c in range(cams):
                    for a in arrs.values():
                        np.asarray(a[v, c])
                    n += 1
    return n, time.perf_counter() - t0, time.process_time() - c0


def checksummed(store: Path) -> bool:
    """Whether depth's chunks carry crc32c (a shard's index always does, in zarr's sharding codec)."""
    codecs = json.loads(next(store.glob("*/*/depth/zarr.json")).read_text())["codecs"]
    inner = [c for c in codecs if c["name"] == "sharding_indexed"]
    chain = inner[0]["configuration"]["codecs"] if inner else codecs
    return any(c["name"] == "crc32c" for c in chain)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="box_room at 32 rows, 1 pass: the form of the output")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--passes", type=int, default=7)
    ap.add_argument("--store", type=Path, help="a built store to read (default: build one in a temp folder)")
    args = ap.parse_args(argv)
    height, passes = (32, 1) if args.smoke else (args.height, args.passes)
    buildings = ["synthetic/box_room"] if args.smoke else ["synthetic/box_room", "synthetic/l_room"]
    import v360

    for module in ("zarr", "v360.reader"):  # imported here, outside the timed passes
        importlib.import_module(module)

    with tempfile.TemporaryDirectory(prefix="v360-bench-reader-") as tmp:
        build_s = None
        store = args.store
        if store is None:
            store = Path(tmp) / "store.zarr"
            build_s = build(store, Path(tmp) / "src", buildings, height)
        reader_s, raw_s, reader_cpu, raw_cpu = [], [], [], []
        n = 0
        for _ in range(passes):  # interleaved, so a change of the machine's load hits both alike
            n, t, cpu, names = reader_pass(store)
            reader_s.append(t)
            reader_cpu.append(cpu)
            n_raw, t, cpu = raw_pass(store, names)
            raw_s.append(t)
            raw_cpu.append(cpu)
            assert n_raw == n, (n_raw, n)
        # the best pass of each: on a loaded machine the others measure the load as much as the reader
        r, z = min(reader_s), min(raw_s)
        out = {"smoke": bool(args.smoke), "height": height, "passes": passes, "samples_per_pass": n,
               "arrays": names, "build_s": build_s, "reader_s": reader_s, "raw_zarr_s": raw_s,
               "reader_samples_per_s": n / r, "raw_zarr_samples_per_s": n / z, "reader_over_raw": z / r,
               "reader_median_samples_per_s": n / statistics.median(reader_s),
               "raw_zarr_median_samples_per_s": n / statistics.median(raw_s),
               "reader_samples_per_cpu_s": n / min(reader_cpu), "raw_zarr_samples_per_cpu_s": n / min(raw_cpu),
               "reader_over_raw_cpu": min(raw_cpu) / min(reader_cpu),
               "checksummed": checksummed(store), "v360": os.path.dirname(v360.__file__),
               "load_avg_1m": os.getloadavg()[0]}
    print(f"{n} samples x {len(names)} arrays at {height} rows: reader {n / r:.1f} samples/s, raw zarr "
          f"{n / z:.1f} samples/s (reader/raw {z / r:.2f}); per CPU second: reader "
          f"{out['reader_samples_per_cpu_s']:.1f}, raw {out['raw_zarr_samples_per_cpu_s']:.1f} (reader/raw "
          f"{out['reader_over_raw_cpu']:.2f}); chunks checksummed: {out['checksummed']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
