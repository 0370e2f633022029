"""Reader benchmark: samples per second that v360.reader serves from a clean store, in store order and
shuffled (how training reads), against OpenCV reading the same views exported as Pano3D files and raw
zarr reads of the same arrays, all in the same process.

    .venv/bin/python bench/reader.py                  # box_room + l_room at 256 rows, 7 passes
    .venv/bin/python bench/reader.py --smoke          # box_room at 256 rows, 1 pass (a test runs it)
    .venv/bin/python bench/reader.py --store S --files F   # a built store S and its Pano3D export F
    PYTHONPATH=<checkout of an older commit> .venv/bin/python bench/reader.py --store S --files F
                                                      # the same on that commit's v360 (store and reader)

The store is built by `v360-build` (Blender, 1 sample per pixel) in a temp folder, or --store
names a built one; the files are `v360-export --format pano3d` of it (Pano3D is 512x256 only, so
even --smoke builds at 256 rows), or --files names an export of the same store. Each pass, in turn:
  reader    open_dataset(store) and every sample of `samples()` with its default arrays (the 11
            contract arrays and the validity scalars); that includes each view's current-view
            judgement (markers and their upstream keys), the presence and size check of its
            shards and crc32c on every chunk read;
  shuffled  open_dataset(store) and `sample(building, view, camera)` of every sample of `index()`
            in a random order (a new one each pass, seeded): what a shuffled DataLoader does
            (through the TorchDataset adapter where PyTorch is installed, `torch` in the JSON);
  files     cv2.imread (IMREAD_UNCHANGED) of every image of each exported sample (emission PNG,
            depth, normal_map, semantic_map and layout EXRs) and np.load of its layout .npz, in
            a random order (`files_shuffled`) and in export order (`files`): no checks beyond
            what the decoders do, no colour conversion;
  raw       zarr.open_group(store) and `array[view, camera]` of the reader's arrays for the same
            samples: no markers, no checks (crc32c still runs where the chunks carry it).
The figure is the best (fastest) pass of each, the median too, and the best CPU time of the
process per pass (time.process_time: all its threads; less moved by other processes' load). The
last line is JSON: reader_samples_per_s (store order), shuffled_samples_per_s,
files_shuffled_samples_per_s, files_samples_per_s, raw_zarr_samples_per_s, shuffled_over_files
(the issue 28 target: >= 2), reader_over_raw, checksummed (whether the chunks carry crc32c), the
v360 package that ran and the load average.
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
    cmd = [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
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


def shuffled_pass(store: Path, seed: int) -> tuple[int, float, float]:
    from v360.reader import open_dataset

    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(str(store))
        try:
            items = ds.torch_dataset()  # PyTorch installed: the adapter a DataLoader would use
            get = items.__getitem__
            n = len(items)
        except ImportError:
            items = ds.index()
            n = len(items)
            def get(i):
                return ds.sample(*items[i])
        for i in np.random.default_rng(seed).permutation(n):
            get(int(i))
    return n, time.perf_counter() - t0, time.process_time() - c0


FILE_KINDS = ("emission", "depth", "normal_map", "semantic_map", "layout")  # Pano3D's images of one sample


def exported_samples(files: Path) -> list[list[Path]]:
    """Per exported sample (sorted by split, building, view, camera), its files: 5 images and the layout .npz."""
    cams = {"center": 0, "down": 1, "up": 2, "right": 3}
    out = []
    for png in files.glob("*/*/*_spherical_1_emission_*_0.png"):
        view, _, _, _, cam, _ = png.stem.split("_")
        stem = png.name.replace("_emission_", "_{}_").replace(".png", "")
        paths = [png.parent / (stem.format(k) + (".png" if k == "emission" else ".exr")) for k in FILE_KINDS]
        out.append(((png.parent.parent.name, png.parent.name, int(view), cams[cam]),
                    paths + [png.parent / (stem.format("layout") + ".npz")]))
    return [p for _, p in sorted(out)]


def files_pass(samples: list[list[Path]], seed: int | None) -> tuple[int, float, float]:
    import cv2  # imported (with OPENCV_IO_ENABLE_OPENEXR=1) before the first pass (main)

    order = range(len(samples)) if seed is None else np.random.default_rng(seed).permutation(len(samples))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in order:
        *images, npz = samples[int(i)]
        for p in images:
            if cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None:
                raise SystemExit(f"OpenCV could not read {p}")
        with np.load(npz) as z:
            [z[k] for k in z.files]
    return len(samples), time.perf_counter() - t0, time.process_time() - c0


def export(store: Path, files: Path) -> float:
    cmd = [sys.executable, "-c", "import sys; from v360.export.cli import main; sys.exit(main())",
           "--store", str(store), "--format", "pano3d", "--out", str(files), "--no-progress"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"v360-export failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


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
    ap.add_argument("--smoke", action="store_true", help="box_room at 256 rows, 1 pass: the form of the output")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--passes", type=int, default=7)
    ap.add_argument("--store", type=Path, help="a built store to read (default: build one in a temp folder)")
    ap.add_argument("--files", type=Path, help="a Pano3D export of that store (default: export it to a temp folder)")
    args = ap.parse_args(argv)
    height, passes = (256, 1) if args.smoke else (args.height, args.passes)
    buildings = ["synthetic/box_room"] if args.smoke else ["synthetic/box_room", "synthetic/l_room"]
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # before cv2 is imported: it reads EXR only then
    import v360

    for module in ("zarr", "v360.reader", "cv2"):  # imported here, outside the timed passes
        importlib.import_module(module)
    try:
        importlib.import_module("torch")
        torch = True
    except ImportError:
        torch = False

    with tempfile.TemporaryDirectory(prefix="v360-bench-reader-") as tmp:
        build_s = export_s = None
        store, files = args.store, args.files
        if store is None:
            store = Path(tmp) / "store.zarr"
            build_s = build(store, Path(tmp) / "src", buildings, height)
        if files is None:
            files = Path(tmp) / "pano3d"
            export_s = export(store, files)
        exported = exported_samples(files)
        times: dict[str, list[float]] = {k: [] for k in ("reader", "shuffled", "files_shuffled", "files", "raw")}
        cpus: dict[str, list[float]] = {k: [] for k in times}
        n = 0
        for i in range(passes):  # interleaved, so a change of the machine's load hits all alike
            n, t, cpu, names = reader_pass(store)
            runs = {"reader": (n, t, cpu), "shuffled": shuffled_pass(store, seed=i),
                    "files_shuffled": files_pass(exported, seed=i), "files": files_pass(exported, None),
                    "raw": raw_pass(store, names)}
            for k, (count, t, cpu) in runs.items():
                assert count == n, (k, count, n)  # every route reads the same samples
                times[k].append(t)
                cpus[k].append(cpu)
        # the best pass of each: on a loaded machine the others measure the load as much as the reader
        best = {k: n / min(v) for k, v in times.items()}
        out = {"smoke": bool(args.smoke), "height": height, "passes": passes, "samples_per_pass": n,
               "arrays": names, "build_s": build_s, "export_s": export_s, "torch": torch,
               "reader_s": times["reader"], "shuffled_s": times["shuffled"],
               "files_shuffled_s": times["files_shuffled"], "files_s": times["files"], "raw_zarr_s": times["raw"],
               "reader_samples_per_s": best["reader"], "shuffled_samples_per_s": best["shuffled"],
               "files_shuffled_samples_per_s": best["files_shuffled"], "files_samples_per_s": best["files"],
               "raw_zarr_samples_per_s": best["raw"],
               "shuffled_over_files": best["shuffled"] / best["files_shuffled"],
               "reader_over_files": best["reader"] / best["files"],
               "reader_over_raw": best["reader"] / best["raw"],
               "reader_median_samples_per_s": n / statistics.median(times["reader"]),
               "shuffled_median_samples_per_s": n / statistics.median(times["shuffled"]),
               "files_shuffled_median_samples_per_s": n / statistics.median(times["files_shuffled"]),
               "raw_zarr_median_samples_per_s": n / statistics.median(times["raw"]),
               **{f"{'raw_zarr' if k == 'raw' else k}_samples_per_cpu_s": n / min(v) for k, v in cpus.items()},
               "shuffled_over_files_cpu": min(cpus["files_shuffled"]) / min(cpus["shuffled"]),
               "reader_over_raw_cpu": min(cpus["raw"]) / min(cpus["reader"]),
               "checksummed": checksummed(store), "v360": os.path.dirname(v360.__file__),
               "load_avg_1m": os.getloadavg()[0]}
    print(f"{n} samples x {len(names)} arrays at {height} rows, best of {passes} passes (samples/s): reader in "
          f"order {best['reader']:.1f}, shuffled {best['shuffled']:.1f}; Pano3D files by OpenCV shuffled "
          f"{best['files_shuffled']:.1f}, in order {best['files']:.1f}; raw zarr {best['raw']:.1f}. Shuffled "
          f"reader/files {out['shuffled_over_files']:.2f} (per CPU s {out['shuffled_over_files_cpu']:.2f}); "
          f"chunks checksummed: {out['checksummed']}; load {out['load_avg_1m']:.1f}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
