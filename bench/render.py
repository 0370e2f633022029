"""Render-stage benchmark: our unlit Cycles route vs Blender's default lit path tracing vs raw Embree rays.

    .venv/bin/python bench/render.py                       # 512 spp, 512x256, demo + ~1M-face building
    .venv/bin/python bench/render.py --samples 64 --faces 1000000   # quicker
    .venv/bin/python bench/render.py --smoke               # every code path, tiny (CI)

For each building (a demo building and a generated ~1M-face building, both read back through the
real source adapters) and the 4 rig cameras of its first scan position, it measures in one command:

  ours     the render stage's path in one fresh Blender subprocess (`render_in_subprocess`; the
           stage itself keeps one persistent process per worker, see bench/fixed_cost.py) rendering all modalities (colour, depth, normals, Cryptomatte labels) at
           `--samples`. Reported per camera (the full render + the 1-sample normal render) and per
           rig, plus the per-shard fixed costs (process start, building load, scene build).
  (a)      Blender default lit path tracing (what the 3D60/Pano3D scripts do): the same scene,
           passes and samples with Principled BSDF materials fed by the same textures, the default
           grey world as the light, factory light paths (12 bounces, caustics, light tree),
           emission sampling and persistent data at their defaults. Adaptive sampling and
           denoising stay off so both do the same number of samples. Slow (~216 s per camera at
           512 spp on 1M faces), so only the first `--default-cameras` (2) cameras are rendered and
           its rig time is extrapolated (marked "est": first camera + 3 x its later cameras' mean).
  (b)      Embree primary rays (the ray-casting limit): the same number of rays (W x H x samples
           per camera, jittered inside each pixel) cast with Embree through `embreex` (the `test`
           and `bench` extras install it), in `--threads` processes.

Timed the same way for all three: every route renders the same 4 cameras of the rig in order
(a: its first --default-cameras of them). "first camera" is camera 0 and includes the BVH build
(Cycles builds it in the first render; for (b) the Embree scene build and first ray batch are
timed and added to camera 0); "later camera" is the mean of the cameras after the first, for every
route; the rig is the sum of the 4 cameras (the first included), for every route. The ratios
compare later camera with later camera and rig with rig.

Targets at 512 spp on the 1M-face building: ours >= 10x faster than (a), and within 2.5x of (b).

`--device D` (optix, cuda, hip, oneapi, metal or auto; checked at start, status 2 where Blender
finds no such device) adds, in the same command, our route with `render.device = D`: seconds per
rig on the GPU beside the CPU route's, their ratio (target on an H100-class card: >= 20x at 512 spp
on the ~1M-face building) and the paper's 12,213 rigs projected from the measured rig time.

--smoke: every code path (both buildings, all three routes, the JSON line) at tiny sizes in a
fresh temporary work folder; its figures mean nothing. The last line printed is JSON.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v360 import conventions  # noqa: E402
from v360.render import params as render_params, scene, worker  # noqa: E402


# ----------------------------------------------------------------------------- buildings

def prepare_buildings(args) -> list[tuple[str, str, str, str]]:
    """-> [(label, source, building_id, data_root)] generated/cached under args.work."""
    from v360.sources import synthetic

    work = Path(args.work) / f"generator-{synthetic.GENERATOR_VERSION}"  # a new generator: new buildings
    out = []
    if args.demo:
        root = work / "demo"
        synthetic.ensure_generated(args.demo, root)
        src = "stanford2d3d" if synthetic.FORMATS[args.demo] == "stanford2d3d" else "matterport3d"
        out.append((f"demo {args.demo}", src, args.demo, str(root)))
    if args.faces > 0:
        name = f"large_{args.faces}"
        root = work / "large"
        if not (root / name).is_dir():
            t0 = time.perf_counter()
            synthetic.generate_large(root, args.faces, name=name)
            print(f"# generated {name} in {time.perf_counter() - t0:.1f} s", flush=True)
        out.append((f"large ~{args.faces} faces", "matterport3d", name, str(root)))
    return out


# ----------------------------------------------------------------------------- (a) default path tracing

def _to_default_path_tracing(scene_obj) -> None:
    """Turn our unlit scene into Blender's default path-tracing setup (same mesh, textures, passes)."""
    bpy = scene_obj.bpy
    sc = scene_obj.scene
    c = sc.cycles
    c.max_bounces = 12
    c.diffuse_bounces = 4
    c.glossy_bounces = 4
    c.transmission_bounces = 12
    c.volume_bounces = 0
    c.transparent_max_bounces = 8
    c.caustics_reflective = True
    c.caustics_refractive = True
    c.use_light_tree = True
    sc.render.use_persistent_data = False
    world = sc.world
    nt = world.node_tree
    nt.nodes.clear()
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.0508, 0.0508, 0.0508, 1.0)  # Blender's default world
    bg.inputs["Strength"].default_value = 1.0
    wo = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(bg.outputs["Background"], wo.inputs["Surface"])
    for mat in bpy.data.materials:
        if not mat.name.startswith("v360_"):
            continue
        mat.cycles.emission_sampling = "AUTO"
        mnt = mat.node_tree
        emit = next(n for n in mnt.nodes if n.bl_idname == "ShaderNodeEmission")
        out = next(n for n in mnt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        bsdf = mnt.nodes.new("ShaderNodeBsdfPrincipled")
        links = [l for l in mnt.links if l.to_node == emit and l.to_socket.name == "Color"]
        if links:
            mnt.links.new(links[0].from_socket, bsdf.inputs["Base Color"])
        else:
            bsdf.inputs["Base Color"].default_value = emit.inputs["Color"].default_value
        mnt.nodes.remove(emit)
        mnt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])


def default_worker(job_path: str, out_path: str) -> None:
    """Subprocess: build the scene as the stage does, switch to default path tracing, time renders."""
    with open(job_path) as fh:
        job = json.load(fh)
    params = render_params.RenderParams(**job["params"])
    from v360.sources import load_building

    building = load_building(job["source"], job["building_id"], job["data_root"])
    work = tempfile.mkdtemp(prefix="v360-bench-default-")
    warnings: list[str] = []
    times, cpu = [], []
    try:
        blender_scene = scene.BlenderScene(building.mesh, params, work, warnings)
        _to_default_path_tracing(blender_scene)
        for xyz in job["camera_xyz"]:
            t0, c0 = time.perf_counter(), time.process_time()
            blender_scene.render(np.asarray(xyz))
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    with open(out_path, "w") as fh:
        json.dump({"times": times, "cpu": cpu}, fh)


def run_default(job: dict, cameras: np.ndarray) -> list[float]:
    with tempfile.TemporaryDirectory(prefix="v360-bench-") as tmp:
        jp, op = os.path.join(tmp, "job.json"), os.path.join(tmp, "out.json")
        with open(jp, "w") as fh:
            json.dump(dict(job, camera_xyz=np.asarray(cameras).tolist()), fh)
        log = os.path.join(tmp, "log")
        with open(log, "wb") as lf:
            rc = subprocess.call([sys.executable, __file__, "--default-worker", jp, op], stdout=lf,
                                 stderr=subprocess.STDOUT)
        if rc != 0:
            raise RuntimeError(f"default path tracing worker failed:\n{worker.log_tail(log)}")
        with open(op) as fh:
            r = json.load(fh)
            return r["times"], r["cpu"]


# ----------------------------------------------------------------------------- (b) Embree

_EMB: dict = {}


def _embree_worker(rank, n_workers, barrier, queue, cams, h, spp, jitter_sets):
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    w = 2 * h
    rng = np.random.default_rng(1234 + rank)
    dirs = []
    u = np.arange(w)[None, :] + 0.0
    v = np.arange(h)[:, None] + 0.0
    for _ in range(jitter_sets):  # pre-generated jittered pixel rays (box filter), reused cyclically
        ju = rng.random((h, w))
        jv = rng.random((h, w))
        lon = 2 * np.pi * ((u + ju) / w - 0.5)
        lat = np.pi * (0.5 - (v + jv) / h)
        dirs.append(conventions.lon_lat_to_direction(lon, lat).reshape(-1, 3).astype(np.float32))
    origins = [np.broadcast_to(np.asarray(c, np.float32), (h * w, 3)).copy() for c in cams]
    barrier.wait()
    # the BVH build (the scene and its first ray batch), timed: Cycles' first camera pays its own
    tb = time.monotonic()
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, _EMB["vertices"], _EMB["faces"])
    scene.run(origins[0][:1024], dirs[0][:1024])
    build_s = time.monotonic() - tb
    barrier.wait()
    t0 = time.monotonic()
    c0 = time.process_time()
    hits = 0
    per_cam = []
    for ci in range(len(cams)):
        tc = time.monotonic()
        for s in range(rank, spp, n_workers):
            prim = scene.run(origins[ci], dirs[s % jitter_sets])
            hits += int((prim >= 0).sum()) if s == rank else 0
        per_cam.append(time.monotonic() - tc)
    queue.put((rank, t0, time.monotonic(), per_cam, hits, time.process_time() - c0, build_s))


def run_embree(vertices, faces, cams, h, spp, workers, jitter_sets=4):
    """Cast W*H*spp jittered primary rays per camera with Embree in `workers` processes.
    Returns ([per-camera wall seconds, the BVH build added to camera 0], CPU seconds of all workers'
    ray casts, BVH build wall seconds)."""
    _EMB["vertices"] = np.ascontiguousarray(vertices, np.float32)
    _EMB["faces"] = np.ascontiguousarray(faces, np.int32)
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(workers)
    queue = ctx.Queue()
    procs = [ctx.Process(target=_embree_worker, args=(r, workers, barrier, queue, cams, h, spp, jitter_sets))
             for r in range(workers)]
    for p in procs:
        p.start()
    res = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    per_cam = np.max(np.array([r[3] for r in res]), axis=0)
    build_s = max(r[6] for r in res)
    per_cam[0] += build_s
    return per_cam.tolist(), float(sum(r[5] for r in res)), build_s


# ----------------------------------------------------------------------------- --device: the GPU route

PAPER_RIGS = 12_213  # rigs of the paper's dataset (Matterport3D + Stanford2D3D scan positions)


def run_device_route(job: dict, params, device: str, cpu_rig_s: float, row: dict) -> None:
    """Our route with render.device = `device` in a fresh subprocess, beside the CPU route's rig time."""
    gpu_params = render_params.RenderParams(**{**params.resolved(), "device": device})
    t0 = time.perf_counter()
    _, meta = worker.render_in_subprocess(dict(job, params=gpu_params.resolved()))
    wall = time.perf_counter() - t0
    tm = meta["timings"]
    used = meta.get("device") or {}
    per_cam = [f + c for f, c in zip(tm["full_s"], tm["centre_s"])]
    rig = sum(per_cam)
    steady = float(np.mean(per_cam[1:]))
    names = ", ".join(used.get("names") or []) or "?"
    print(f"ours on render.device = {device!r} -> {used.get('backend', '?')} ({names}): subprocess {wall:.2f} s "
          f"= start + load + scene build and upload {wall - rig:.2f} s (scene {tm['scene_s']:.2f}) + rig {rig:.2f} s")
    print("  cameras: " + ", ".join(f"{conventions.CAMERAS[i]} {t:.2f} s" for i, t in enumerate(per_cam)) +
          f"; steady-state camera {steady:.2f} s (the first also pays kernel loading and the BVH upload)")
    if used.get("backend") == "cpu":
        print("  (render.device = 'auto' found no GPU: this is the CPU route again, not a GPU figure)")
    print(f"  per rig: CPU route {cpu_rig_s:.2f} s, {used.get('backend', device)} route {rig:.2f} s: "
          f"{cpu_rig_s / rig:.1f}x   (target >= 20x on an H100-class card, 512 spp, ~1M faces)")
    print(f"  the paper's {PAPER_RIGS} rigs at this rig time: {PAPER_RIGS * rig / 3600:.1f} h on this device "
          f"(rig only; target <= 12 h), {PAPER_RIGS * cpu_rig_s / 3600:.1f} h on the CPU route")
    row.update(device=used, device_rig_s=rig, device_cams_s=per_cam, device_subprocess_s=wall,
               device_speedup=cpu_rig_s / rig, device_dataset_h=PAPER_RIGS * rig / 3600)


# ----------------------------------------------------------------------------- main

def fmt_rate(x: float) -> str:
    return f"{x / 1e6:.2f} M/s"


A_LABEL = "(a) Blender default lit path tracing (what the 3D60/Pano3D scripts do)"
B_LABEL = "(b) Embree primary rays (the ray-casting limit)"


def camera_figures(per_cam: list[float]) -> dict:
    """first camera (BVH build included), later camera (mean of the others), rig (sum of 4; "est"
    = first + 3 x later when fewer than 4 cameras were rendered)."""
    first = float(per_cam[0])
    later = float(np.mean(per_cam[1:])) if len(per_cam) > 1 else None
    if len(per_cam) >= 4:
        rig, est = float(sum(per_cam[:4])), False
    else:
        rig, est = (first + 3 * later if later is not None else 4 * first), True
    return {"cams_s": [float(x) for x in per_cam], "first_cam_s": first, "later_cam_s": later,
            "rig_s": rig, "rig_estimated": est}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--samples", type=int, default=512, help="samples per pixel of ours and of (a)")
    ap.add_argument("--faces", type=int, default=1_000_000, help="large building size (0 = skip)")
    ap.add_argument("--demo", default="cluttered_room", help="synthetic demo building ('' = skip)")
    ap.add_argument("--default-cameras", type=int, default=2,
                    help="cameras rendered with (a) per building, the first ones of the rig (rig time "
                         "extrapolated below 4; 1 = no later camera); 0 = skip (a)")
    ap.add_argument("--skip-embree", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="render threads / Embree processes (0 = all cores)")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "v360-bench"))
    ap.add_argument("--device", default="cpu", choices=render_params.DEVICES,
                    help="also time our route on this render.device (cpu = the CPU route only)")
    ap.add_argument("--smoke", action="store_true", help="every code path at tiny sizes, fresh temporary work folder (CI)")
    ap.add_argument("--default-worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.default_worker:
        default_worker(*args.default_worker)
        return 0
    if args.device != "cpu":
        from v360.errors import ConfigError
        from v360.render import devices

        try:
            choice = devices.check_at_start(render_params.RenderParams(device=args.device))
        except ConfigError as e:
            print(f"bench/render.py: error: {e}", file=sys.stderr)
            return 2
        print(f"# --device {args.device}: {choice.note or devices.device_words(choice.as_record())}", flush=True)
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="v360-bench-render-smoke-") as tmp:
            args.work, args.height, args.samples, args.faces = tmp, 16, 4, 2000
            args.demo, args.default_cameras = "box_room", 2
            return run(args)
    return run(args)


def run(args) -> int:
    cores = args.threads or os.cpu_count() or 1
    h, w, spp = args.height, 2 * args.height, args.samples
    params = render_params.RenderParams(height=h, samples=spp, threads=args.threads)
    print(f"# v360 render bench{' (SMOKE: tiny sizes, figures mean nothing)' if args.smoke else ''}: "
          f"{w}x{h}, {spp} spp, {cores} cores, load avg {os.getloadavg()[0]:.2f}", flush=True)
    summary = []
    for label, source, bid, root in prepare_buildings(args):
        from v360.sources import load_building, scan_positions

        scans = scan_positions(source, bid, root)
        cams = conventions.rig_positions(scans.xyz[:1], params.baseline)[0]  # (4, 3)
        t0 = time.perf_counter()
        b = load_building(source, bid, root)
        load_s = time.perf_counter() - t0
        n_faces = len(b.mesh.faces)
        print(f"\n## {label}: {source}/{bid}, {n_faces} faces, {len(b.mesh.materials)} colour materials "
              f"(adapter load {load_s:.1f} s)", flush=True)
        job = {"source": source, "building_id": bid, "data_root": root, "camera_xyz": cams[None].tolist(),
               "params": params.resolved()}
        rays = w * h * spp
        # ours
        t0 = time.perf_counter()
        arrays, meta = worker.render_in_subprocess(job)
        wall = time.perf_counter() - t0
        tm = meta["timings"]
        per_cam = [f + c for f, c in zip(tm["full_s"], tm["centre_s"])]
        per_cpu = [f + c for f, c in zip(tm["full_cpu_s"], tm["centre_cpu_s"])]
        ours, ours_cpu = camera_figures(per_cam), camera_figures(per_cpu)
        print(f"ours: subprocess {wall:.2f} s = Blender start + adapter load {wall - tm['scene_s'] - ours['rig_s']:.2f} s "
              f"(load {tm['load_s']:.2f}) + scene build {tm['scene_s']:.2f} s + rig {ours['rig_s']:.2f} s; "
              f"sample-0 offset cancelled ({tm['centre_offset_px'][0]:+.6f}, {tm['centre_offset_px'][1]:+.6f}) px")
        for i, name in enumerate(conventions.CAMERAS):
            print(f"  {name:6s}: wall {per_cam[i]:7.2f} s (full {tm['full_s'][i]:.2f} + 1-spp normals "
                  f"{tm['centre_s'][i]:.2f}), cpu {per_cpu[i]:7.2f} s, {fmt_rate(rays / per_cam[i])} samples")
        print(f"  first camera (BVH build included) {ours['first_cam_s']:.2f} s, later camera {ours['later_cam_s']:.2f} s "
              f"(cpu {ours_cpu['later_cam_s']:.2f} s, {fmt_rate(rays / ours['later_cam_s'])} samples), "
              f"rig {ours['rig_s']:.2f} s (cpu {ours_cpu['rig_s']:.2f} s)")
        row = {"building": label, "faces": n_faces, "height": h, "samples": spp,
               "ours": {**ours, "cpu": ours_cpu, "subprocess_s": wall},
               "hit_fraction": float((arrays["depth"] > 0).mean())}
        if args.device != "cpu":
            run_device_route(job, params, args.device, ours["rig_s"], row)
        # (a)
        if args.default_cameras > 0:
            ncam = min(args.default_cameras, 4)
            times, cpus = run_default(job, cams[:ncam])
            a, a_cpu = camera_figures(times), camera_figures(cpus)
            est = " (est: first + 3 x later)" if a["rig_estimated"] else ""
            print(f"{A_LABEL}, {ncam} camera(s): " +
                  ", ".join(f"{conventions.CAMERAS[i]} wall {t:.2f} s cpu {c:.2f} s"
                            for i, (t, c) in enumerate(zip(times, cpus))) +
                  f"; rig wall {a['rig_s']:.2f} s cpu {a_cpu['rig_s']:.2f} s{est}")
            # ours on the same cameras, its rig by the same formula: both sides timed the same way
            o, o_cpu = camera_figures(per_cam[:ncam]), camera_figures(per_cpu[:ncam])
            ratios = {"first_cam": a["first_cam_s"] / o["first_cam_s"], "rig": a["rig_s"] / o["rig_s"],
                      "rig_cpu": a_cpu["rig_s"] / o_cpu["rig_s"]}
            if a["later_cam_s"] is not None:
                ratios["later_cam"] = a["later_cam_s"] / o["later_cam_s"]
                ratios["later_cam_cpu"] = a_cpu["later_cam_s"] / o_cpu["later_cam_s"]
            print(f"    (a) / ours on the same {ncam} camera(s)" + (", rigs by the same estimate" if a["rig_estimated"] else "")
                  + ": " + ", ".join(f"{k} {v:.1f}x" for k, v in ratios.items()) + "   (target >= 10x)")
            row["a"] = {**a, "cpu": a_cpu, "cameras": ncam, "over_ours": ratios}
        # (b)
        if not args.skip_embree:
            try:
                b_cams, b_cpu, b_build = run_embree(b.mesh.vertices, b.mesh.faces, cams, h, spp, cores)
            except ImportError:
                print("(b) embreex not installed: .venv/bin/pip install -e '.[bench]'")
            else:
                bf = camera_figures(b_cams)
                print(f"{B_LABEL} ({cores} processes): " +
                      ", ".join(f"{conventions.CAMERAS[i]} {t:.2f} s" for i, t in enumerate(b_cams)) +
                      f" (BVH build {b_build:.2f} s in the first); later camera {bf['later_cam_s']:.2f} s, "
                      f"{fmt_rate(rays / bf['later_cam_s'])} rays; rig {bf['rig_s']:.2f} s; cpu of the casts {b_cpu:.2f} s")
                ratios = {"later_cam": ours["later_cam_s"] / bf["later_cam_s"], "first_cam": ours["first_cam_s"] / bf["first_cam_s"],
                          "rig": ours["rig_s"] / bf["rig_s"]}
                print("    ours / (b): " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()) + "   (target <= 2.5x)")
                row["b"] = {**bf, "build_s": b_build, "cast_cpu_s": b_cpu, "ours_over": ratios}
        row["load_avg_1m"] = round(os.getloadavg()[0], 2)
        print(f"    load avg now {row['load_avg_1m']:.2f}", flush=True)
        summary.append(row)
    print(json.dumps({"settings": {"height": h, "samples": spp, "cores": cores, "smoke": bool(args.smoke),
                                   "a": A_LABEL, "b": B_LABEL}, "buildings": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
