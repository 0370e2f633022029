"""Sampling benchmark: speed and quality of the render stage's sampling routes, in one command.

    .venv/bin/python bench/sampling.py                                   # full: 256 rows, 1 rig, both buildings
    .venv/bin/python bench/sampling.py --height 64 --faces 200000 --demo ''   # quick look
    .venv/bin/python bench/sampling.py --threshold 0.02 --min-samples 32      # another fast-route point
    .venv/bin/python bench/sampling.py --smoke                           # every code path, tiny (CI)

Routes, each rendered through the render stage's own path (`render_in_subprocess`: one fresh
Blender subprocess per route and building, all modalities, as `run(ctx)` does):

  ref    the fixed route at --ref-samples (4096) spp with its own seed --ref-seed (1), unlike
         the routes' --seed (0), so that no sample of (i) is a sample of the reference. Cached on
         disk under --cache (bench/.cache/, gitignored), keyed by v360's stage code versions, the
         generator's version, the building's input files (sha256 of each), its texture
         parameters, the cameras and the output-changing render parameters
         (RenderParams.significant()), so reruns only pay for (i) and (ii); a reused reference is
         said so, and recorded in the JSON.
  (i)    the fixed route at --samples (512) spp: the paper's route.
  (ii)   the fast route: `render.sampling = "adaptive"` with --threshold, --min-samples and at most
         --fast-samples (default --samples) spp.

Per camera, against the reference, for (i) and (ii):
  colour RMSE      of the uint8 colour, in 8-bit units, over all pixels and channels;
  label disagr.    fraction of pixels whose structural class (label_remap's `semantic`, from the
                   matte-majority source label) differs from the reference's;
  coverage MAE     mean |matte_coverage rank 0 - reference rank 0| over all pixels;
  top / bottom     RMSE in rows of `boundary_top` / `boundary_bottom` against the analytic
                   boundaries of the generator's room box, through the whole chain (matte_labels,
                   label_remap, crf, edge_scan, bottom_boundary, validity stage wrappers, run in
                   memory as in the layout golden tests), over the columns where the chain gives one.

Equal quality (`quality_equivalent`, computed here from the figures, for every building): (ii) is
within 1.10x of (i) on colour RMSE, label disagreement and coverage MAE (pooled over the cameras),
within +0.01 px of (i) on both boundary RMSEs, and keeps at least (i)'s valid boundary columns
(top + bottom, over the cameras) minus 0.5% of them: the RMSEs skip columns without a boundary, so
without this a route that loses columns would never be penalised.

Speed: seconds per rig, end to end = (camera renders of the subprocess) / rigs + (the subprocess's
fixed costs: process start, building load, scene build, calibration, array hand-back) /
--views-per-shard (a shard of the pipeline holds that many rigs and pays the fixed costs once).
`speedup_rig` = s/rig of (i) over (ii) on the ~1M-face building (the last building rendered).

Buildings: the synthetic demo building --demo (flat 4x4 textures, as the generator writes them), the
same building with every texture one flat white (--white: wall meets ceiling, and furniture meets
floor, with no colour contrast at all; adaptive sampling judges colour noise only, so this is where
it can stop early on a label edge), and the ~1M-face building of `synthetic.generate_large` (bench/render.py's large building) whose flat
textures are replaced here by --texture-size^2 "photo-like" textures (the flat colour modulated by
multi-octave value noise down to the texel, deterministic) unless --textures flat: photo textures
put detail inside every pixel, as real scans' textures do, so a sampler cannot stop early
everywhere. Both read back through the real Matterport3D adapter.

Buildings are generated under --work in folders named by the generator's version and their
texture parameters (written to a temporary folder, then renamed into place).

--smoke: every code path of the full run (all three buildings, the reference rendered into a fresh
cache, both routes, the whole stage chain, the JSON line) at tiny sizes, in a fresh temporary work
folder and cache; its figures mean nothing.

The last line printed is JSON with `speedup_rig`, `quality_equivalent`, the seeds and every figure.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # helpers.analytic: analytic boundaries + in-memory stage chain

from v360 import conventions  # noqa: E402
from v360.render import params as R  # noqa: E402
from v360.render.worker import render_in_subprocess  # noqa: E402

COLOR_RATIO = LABEL_RATIO = COVERAGE_RATIO = 1.10
BOUNDARY_SLACK_PX = 0.01
BOUNDARY_COLUMNS_SLACK = 0.005  # (ii) may lose at most this fraction of (i)'s valid boundary columns
TEXTURES_VERSION = 1  # of photo_texture / white_textures: bump when their output changes
WHITE_RGB = (235, 235, 235)


# ----------------------------------------------------------------------------- buildings

def photo_texture(color_rgb, size: int, seed: int) -> np.ndarray:
    """A deterministic photo-like texture: uint8 (size, size, 3) RGB whose mean is about
    `color_rgb`, modulated by value noise at 4, 16, 64, 256 cells and per texel, and a slight
    per-channel tint noise."""
    import cv2

    rng = np.random.default_rng(seed)
    lum = np.zeros((size, size), np.float32)
    for cells, amp in ((4, 0.10), (16, 0.07), (64, 0.05), (256, 0.04)):
        g = rng.standard_normal((min(cells, size), min(cells, size))).astype(np.float32)
        lum += amp * cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
    lum += 0.04 * rng.standard_normal((size, size)).astype(np.float32)
    tint = 0.03 * cv2.resize(rng.standard_normal((16, 16, 3)).astype(np.float32), (size, size),
                             interpolation=cv2.INTER_CUBIC)
    img = np.asarray(color_rgb, np.float32)[None, None, :] * (1.0 + lum[..., None] + tint)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def replace_textures(building_dir: Path, textures: str, size: int) -> int:
    """Replace every flat PNG texture of a building this bench generated: "photo" = a photo-like
    texture of `size`^2 with the same mean colour; "white" = one flat WHITE_RGB everywhere, at
    the texture's own size. Returns the number of textures written."""
    import cv2

    n = 0
    for png in sorted(building_dir.rglob("*.png")):
        flat = cv2.imread(str(png), cv2.IMREAD_COLOR)
        if flat is None:
            raise RuntimeError(f"{png}: cannot be read")
        if textures == "white":
            tex = np.empty_like(flat)
            tex[:] = WHITE_RGB
        else:
            rgb = flat.reshape(-1, 3).mean(axis=0)[::-1]
            seed = int(hashlib.sha256(png.name.encode()).hexdigest()[:8], 16)
            tex = photo_texture(rgb, size, seed)
        if not cv2.imwrite(str(png), tex[..., ::-1]):
            raise RuntimeError(f"{png}: cannot be written")
        n += 1
    return n


def generated_building(root: Path, name: str, generate, textures: str, size: int) -> None:
    """Make `root/name`: generated by `generate(data_root)` into a temporary folder beside it, its
    textures replaced (textures != "flat"), then renamed into place, so a folder that exists is
    complete. `root` names the generator's version and the texture parameters."""
    if (root / name).is_dir():
        return
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=root))
    try:
        t0 = time.perf_counter()
        generate(tmp)
        msg = f"# generated {name} in {time.perf_counter() - t0:.1f} s"
        if textures != "flat":
            n = replace_textures(tmp / name, textures, size)
            msg += f"; wrote {n} {textures} textures" + (f" of {size}^2" if textures == "photo" else "")
        print(msg, flush=True)
        os.replace(tmp / name, root / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def prepare_buildings(args) -> list[dict]:
    """-> [{label, source, building_id, data_root, scene_of, textures}] generated/cached under args.work."""
    from v360.sources import synthetic

    work = Path(args.work) / f"generator-{synthetic.GENERATOR_VERSION}"
    out = []
    if args.demo:
        root = work / "demo"
        synthetic.ensure_generated(args.demo, root)
        src = synthetic.FORMATS[args.demo]
        out.append({"label": f"demo {args.demo}", "source": src, "building_id": args.demo,
                    "data_root": str(root), "scene_of": args.demo, "textures": "flat"})
    if args.white:
        if synthetic.FORMATS[args.white] != "matterport3d":
            raise SystemExit(f"--white {args.white}: a Matterport3D-format synthetic building is needed")
        root = work / f"white-t{TEXTURES_VERSION}"
        generated_building(root, args.white, lambda d: synthetic.generate(args.white, d), "white", 0)
        out.append({"label": f"white {args.white}", "source": "matterport3d", "building_id": args.white,
                    "data_root": str(root), "scene_of": args.white, "textures": "white"})
    if args.faces > 0:
        name = f"large_{args.faces}"
        if args.textures == "flat":
            root, textures = work / "large", "flat"
        else:
            root = work / f"large-photo{args.texture_size}-t{TEXTURES_VERSION}"
            textures = f"photo {args.texture_size}^2"
        generated_building(root, name, lambda d: synthetic.generate_large(d, args.faces, name=name),
                           args.textures, args.texture_size)
        out.append({"label": f"large ~{args.faces} faces", "source": "matterport3d", "building_id": name,
                    "data_root": str(root), "scene_of": "large_room", "textures": textures})
    return out


def truth_scene(name: str):
    """The analytic room (walls, floor, ceiling) of a synthetic building, for analytic_boundaries."""
    from helpers.analytic import Box, Scene  # tests/helpers/analytic.py
    from v360.sources import synthetic

    rooms = synthetic.truth("cluttered_room" if name == "large_room" else name).rooms
    return Scene(rooms=tuple(Box(tuple(map(float, r.lo)), tuple(map(float, r.hi))) for r in rooms))


# ----------------------------------------------------------------------------- rendering

def render_route(b: dict, cams: np.ndarray, params: R.RenderParams) -> tuple[dict, dict, float]:
    """One render subprocess for all cameras (V, 4, 3). Returns (arrays, meta, wall seconds)."""
    job = {"source": b["source"], "building_id": b["building_id"], "data_root": b["data_root"],
           "camera_xyz": cams.tolist(), "params": params.resolved()}
    t0, c0 = time.perf_counter(), os.times()
    arrays, meta = render_in_subprocess(job)
    c1 = os.times()
    meta["subprocess_cpu_s"] = (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
    return arrays, meta, time.perf_counter() - t0


def reference_key(b: dict, cams: np.ndarray, params: R.RenderParams) -> tuple[str, dict]:
    """(key, what it is made of) of a reference render: everything its arrays depend on."""
    import v360.sources
    from v360.product import default_registry
    from v360.pipeline.state.inputs import input_identity
    from v360.sources import synthetic

    registry = default_registry()
    parts = {"code_versions": {st.name: st.version for st in registry.stages},
             "generator_version": synthetic.GENERATOR_VERSION, "textures_version": TEXTURES_VERSION,
             "textures": b["textures"], "building": [b["source"], b["building_id"]],
             "input_files": input_identity(v360.sources, b["source"], b["building_id"], b["data_root"]),
             "cams": np.round(cams, 9).tolist(), "params": params.significant(),
             "bpy": metadata.version("bpy")}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:20], parts


def cached_reference(b: dict, cams: np.ndarray, params: R.RenderParams, cache: Path) -> tuple[dict, dict]:
    """The reference arrays, rendered once per key and kept in `cache`. -> (arrays, record)."""
    key, parts = reference_key(b, cams, params)
    path = cache / f"ref-{b['building_id']}-{params.height}-{params.samples}-{key}.npz"
    record = {"key": key, "path": str(path), "seed": params.seed, "samples": params.samples,
              "code_versions": parts["code_versions"], "generator_version": parts["generator_version"],
              "bpy": parts["bpy"]}
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            print(f"  ref: REUSING the cached reference {path} (key {key}: same code versions, generator, "
                  f"input files, textures, cameras and render params)", flush=True)
            return {k: z[k] for k in R.OUTPUT_NAMES}, {**record, "cached": True}
    print(f"  ref: rendering {params.samples} spp fixed, seed {params.seed} (cached afterwards, key {key}) ...",
          flush=True)
    arrays, meta, wall = render_route(b, cams, params)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    print(f"  ref: {wall:.1f} s, written to {path}", flush=True)
    return arrays, {**record, "cached": False, "render_s": wall}


# ----------------------------------------------------------------------------- metrics

def run_chain(arrays: dict) -> dict:
    """The label/layout stages on a copy of render outputs (V, 4, ...) -> all arrays."""
    from helpers.analytic import run_layout_stages

    out = {k: np.array(v) for k, v in arrays.items()}
    run_layout_stages(out)
    return out


def camera_figures(a: dict, ref: dict, v: int, c: int, truth) -> dict:
    """Quality figures of camera (v, c) of chain outputs `a` against the reference chain `ref`."""
    h, w = a["depth"].shape[2:4]
    col = a["color"][v, c].astype(np.float64) - ref["color"][v, c].astype(np.float64)
    top_t, bottom_t = truth
    fig = {"color_se": float(np.sum(col ** 2)), "color_n": int(col.size),
           "label_disagreement": float(np.mean(a["semantic"][v, c] != ref["semantic"][v, c])),
           "coverage_mae": float(np.mean(np.abs(a["matte_coverage"][v, c, ..., 0]
                                                - ref["matte_coverage"][v, c, ..., 0])))}
    for name, t in (("top", top_t), ("bottom", bottom_t)):
        est = conventions.theta_to_row(np.asarray(a[f"boundary_{name}"][v, c], np.float64), h)
        d = est - conventions.theta_to_row(t, h)
        ok = np.isfinite(d)
        fig[f"{name}_se"] = float(np.sum(d[ok] ** 2))
        fig[f"{name}_n"] = int(ok.sum())
    fig["color_rmse"] = float(np.sqrt(fig["color_se"] / fig["color_n"]))
    for name in ("top", "bottom"):
        fig[f"{name}_rmse_px"] = float(np.sqrt(fig[f"{name}_se"] / max(fig[f"{name}_n"], 1)))
    return fig


def pooled(figs: list[dict]) -> dict:
    return {"color_rmse": float(np.sqrt(sum(f["color_se"] for f in figs) / sum(f["color_n"] for f in figs))),
            "label_disagreement": float(np.mean([f["label_disagreement"] for f in figs])),
            "coverage_mae": float(np.mean([f["coverage_mae"] for f in figs])),
            "top_rmse_px": float(np.sqrt(sum(f["top_se"] for f in figs) / max(sum(f["top_n"] for f in figs), 1))),
            "bottom_rmse_px": float(np.sqrt(sum(f["bottom_se"] for f in figs)
                                            / max(sum(f["bottom_n"] for f in figs), 1))),
            "boundary_columns": int(sum(f["top_n"] + f["bottom_n"] for f in figs))}


def equivalence(fixed: dict, fast: dict) -> dict:
    """The equal-quality rule, figure by figure (True = (ii) passes)."""
    return {"color_rmse": fast["color_rmse"] <= COLOR_RATIO * fixed["color_rmse"],
            "label_disagreement": fast["label_disagreement"] <= LABEL_RATIO * fixed["label_disagreement"],
            "coverage_mae": fast["coverage_mae"] <= COVERAGE_RATIO * fixed["coverage_mae"],
            "top_rmse_px": fast["top_rmse_px"] <= fixed["top_rmse_px"] + BOUNDARY_SLACK_PX,
            "bottom_rmse_px": fast["bottom_rmse_px"] <= fixed["bottom_rmse_px"] + BOUNDARY_SLACK_PX,
            "boundary_columns": fast["boundary_columns"] >= (1.0 - BOUNDARY_COLUMNS_SLACK) * fixed["boundary_columns"]}


def rig_seconds(meta: dict, wall: float, rigs: int, views_per_shard: int) -> dict:
    tm = meta["timings"]
    render_s = float(sum(tm["full_s"]) + sum(tm["centre_s"]))
    fixed_s = wall - render_s
    # The same in CPU seconds of the subprocess (all its threads): steadier than wall time on a
    # shared machine; on an otherwise idle machine wall ~ CPU / cores.
    cpu = meta["subprocess_cpu_s"]
    render_cpu_s = float(sum(tm["full_cpu_s"]) + sum(tm["centre_cpu_s"]))
    fixed_cpu_s = cpu - render_cpu_s
    return {"subprocess_s": wall, "render_s": render_s, "fixed_s": fixed_s,
            "full_per_camera_s": [round(x, 3) for x in tm["full_s"]],
            "rig_s": render_s / rigs + fixed_s / views_per_shard,
            "subprocess_cpu_s": cpu, "render_cpu_s": render_cpu_s, "fixed_cpu_s": fixed_cpu_s,
            "rig_cpu_s": render_cpu_s / rigs + fixed_cpu_s / views_per_shard}


# ----------------------------------------------------------------------------- main

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--views", type=int, default=1, help="rigs (scan positions) per building, 4 cameras each")
    ap.add_argument("--samples", type=int, default=512, help="(i): fixed-route samples")
    ap.add_argument("--ref-samples", type=int, default=4096, help="reference: fixed-route samples")
    ap.add_argument("--fast-samples", type=int, default=0, help="(ii): most samples per pixel (0 = --samples)")
    ap.add_argument("--threshold", type=float, default=R.RenderParams.adaptive_threshold,
                    help="(ii): adaptive_threshold")
    ap.add_argument("--min-samples", type=int, default=R.RenderParams.adaptive_min_samples,
                    help="(ii): adaptive_min_samples")
    ap.add_argument("--faces", type=int, default=1_000_000, help="large building size (0 = skip)")
    ap.add_argument("--textures", choices=("photo", "flat"), default="photo", help="large building textures")
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--demo", default="cluttered_room", help="synthetic demo building ('' = skip)")
    ap.add_argument("--white", default="cluttered_room",
                    help="synthetic building rendered with every texture flat white ('' = skip)")
    ap.add_argument("--seed", type=int, default=R.RenderParams.seed, help="(i) and (ii): Cycles seed")
    ap.add_argument("--ref-seed", type=int, default=1, help="reference: Cycles seed (must differ from --seed)")
    ap.add_argument("--views-per-shard", type=int, default=4, help="rigs per shard sharing the fixed costs")
    ap.add_argument("--threads", type=int, default=0, help="render threads (0 = all cores)")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "v360-bench"))
    ap.add_argument("--cache", default=str(ROOT / "bench" / ".cache"))
    ap.add_argument("--smoke", action="store_true",
                    help="every code path at tiny sizes, in a fresh temporary work folder and cache (CI)")
    args = ap.parse_args(argv)
    if args.ref_seed == args.seed:
        ap.error(f"--ref-seed {args.ref_seed} equals --seed: the reference must not share (i)'s samples")
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="v360-bench-sampling-smoke-") as tmp:
            args.work, args.cache = os.path.join(tmp, "work"), os.path.join(tmp, "cache")
            args.height, args.views, args.samples, args.ref_samples = 16, 1, 4, 8
            args.fast_samples, args.threshold, args.min_samples = 4, 0.01, 2
            args.faces, args.texture_size, args.demo, args.white = 2000, 16, "box_room", "box_room"
            return run(args)
    return run(args)


def run(args) -> int:

    from helpers.analytic import analytic_boundaries
    from v360.sources import scan_positions

    common = dict(height=args.height, threads=args.threads)
    routes = {
        "(i) fixed": R.RenderParams(samples=args.samples, sampling="fixed", seed=args.seed, **common),
        "(ii) fast": R.RenderParams(samples=args.fast_samples or args.samples, sampling="adaptive",
                                    adaptive_threshold=args.threshold, adaptive_min_samples=args.min_samples,
                                    seed=args.seed, **common),
    }
    ref_params = R.RenderParams(samples=args.ref_samples, sampling="fixed", seed=args.ref_seed, **common)
    seeds = {"reference": ref_params.seed, **{name: p.seed for name, p in routes.items()}}
    settings = {"height": args.height, "views": args.views, "samples": args.samples,
                "ref_samples": args.ref_samples, "fast": {k: routes["(ii) fast"].resolved()[k] for k in
                                                          ("samples", "adaptive_threshold", "adaptive_min_samples")},
                "seeds": seeds, "views_per_shard": args.views_per_shard, "cores": os.cpu_count(),
                "smoke": bool(args.smoke)}
    print(f"# v360 sampling bench{' (SMOKE: tiny sizes, figures mean nothing)' if args.smoke else ''}: "
          f"{2 * args.height}x{args.height}, ref {args.ref_samples} spp, (i) fixed "
          f"{args.samples} spp, (ii) adaptive {settings['fast']}; seeds {seeds}; {os.cpu_count()} cores, load avg "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    results = []
    for b in prepare_buildings(args):
        scans = scan_positions(b["source"], b["building_id"], b["data_root"])
        cams = conventions.rig_positions(scans.xyz[:args.views], ref_params.baseline)
        n_rigs = cams.shape[0]
        print(f"\n## {b['label']} ({b['textures']} textures): {n_rigs} rig(s) x {cams.shape[1]} camera(s)", flush=True)
        ref_arrays, ref_record = cached_reference(b, cams, ref_params, Path(args.cache))
        ref = run_chain(ref_arrays)
        scene = truth_scene(b["scene_of"])
        truths = {(v, c): analytic_boundaries(scene, cams[v, c], 2 * args.height)
                  for v in range(n_rigs) for c in range(cams.shape[1])}
        row = {"building": b["label"], "textures": b["textures"], "reference": ref_record, "routes": {}}
        outs = {}
        for name, params in routes.items():
            arrays, meta, wall = render_route(b, cams, params)
            speed = rig_seconds(meta, wall, n_rigs, args.views_per_shard)
            chain = run_chain(arrays)
            figs = [camera_figures(chain, ref, v, c, truths[v, c]) for v in range(n_rigs) for c in range(cams.shape[1])]
            row["routes"][name] = {**pooled(figs), **speed, "per_camera": [
                {k: round(f[k], 6) for k in ("color_rmse", "label_disagreement", "coverage_mae", "top_rmse_px",
                                             "bottom_rmse_px")} for f in figs]}
            outs[name] = arrays
            print(f"  {name}: {wall:.1f} s subprocess ({speed['render_s']:.1f} s cameras + {speed['fixed_s']:.1f} s "
                  f"fixed), load avg {os.getloadavg()[0]:.2f}", flush=True)
        fx, fs = outs["(i) fixed"], outs["(ii) fast"]
        row["depth_max_abs_diff_m"] = float(np.max(np.abs(fx["depth"] - fs["depth"])))
        row["normal_max_abs_diff"] = float(np.max(np.abs(fx["normal"] - fs["normal"])))
        i, ii = row["routes"]["(i) fixed"], row["routes"]["(ii) fast"]
        row["speedup_rig"] = i["rig_s"] / ii["rig_s"]
        row["speedup_rig_cpu"] = i["rig_cpu_s"] / ii["rig_cpu_s"]
        row["checks"] = equivalence(i, ii)
        row["quality_equivalent"] = all(row["checks"].values())
        print_table(row)
        results.append(row)
    qe = bool(results) and all(r["quality_equivalent"] for r in results)
    speedup = results[-1]["speedup_rig"] if results else None
    speedup_cpu = results[-1]["speedup_rig_cpu"] if results else None
    print(f"\nspeedup_rig ({results[-1]['building'] if results else '-'}) = "
          f"{speedup if speedup is None else round(speedup, 2)}, quality_equivalent = {qe}; "
          f"load avg {os.getloadavg()[0]:.2f}")
    print(json.dumps({"speedup_rig": speedup, "speedup_rig_cpu": speedup_cpu, "quality_equivalent": qe,
                      "target_met": bool(qe and speedup is not None and speedup >= 4.0), "seeds": seeds,
                      "load_avg_1m": round(os.getloadavg()[0], 2), "settings": settings, "buildings": results}))
    return 0


def print_table(row: dict) -> None:
    print("\n| route | s/rig | cameras s | fixed s | CPU s/rig | colour RMSE | label disagr. | coverage MAE | top RMSE px "
          "| bottom RMSE px | boundary columns |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in row["routes"].items():
        print(f"| {name} | {r['rig_s']:.2f} | {r['render_s']:.2f} | {r['fixed_s']:.2f} | {r['rig_cpu_s']:.2f} | {r['color_rmse']:.4f} | "
              f"{r['label_disagreement']:.2e} | {r['coverage_mae']:.2e} | {r['top_rmse_px']:.4f} | "
              f"{r['bottom_rmse_px']:.4f} | {r['boundary_columns']} |")
    print("  per camera (colour RMSE / label disagr. / coverage MAE): " + "; ".join(
        f"{name}: " + ", ".join(f"{c['color_rmse']:.3f}/{c['label_disagreement']:.1e}/{c['coverage_mae']:.1e}"
                                for c in r["per_camera"]) for name, r in row["routes"].items()))
    print(f"  speedup_rig {row['speedup_rig']:.2f}x wall, {row['speedup_rig_cpu']:.2f}x CPU; equal quality: {row['checks']} -> "
          f"{row['quality_equivalent']}; depth max |diff| {row['depth_max_abs_diff_m']:.2e} m, normal "
          f"{row['normal_max_abs_diff']:.2e}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
