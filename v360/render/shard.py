"""Rendering the cameras of a shard with a built scene (v360.render.scene): the output buffers, the
full renders (colour, depth, Cryptomatte labels), then the 1-sample renders (pixel-centre normals).

No bpy here: everything Blender does goes through `BlenderScene` (scene.py). What each output
holds is described in scene.py's docstring (outputs per camera).
"""
from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np

from v360 import conventions
from v360.sources.building import UNLABELLED, Building

from .cryptomatte import check_mesh, clean_depth, decode_cryptomatte, encode_color, orient_normals
from .devices import DeviceChoice, resolve
from .params import RenderParams
from .scene import LAYER, BlenderScene, apply_sampling, probe_devices


def _channel(ch: dict, name: str) -> np.ndarray:
    key = f"{LAYER}.{name}"
    if key not in ch:
        raise RuntimeError(f"render EXR lacks channel {key}; has {sorted(k for k in ch if k != '__manifest__')}")
    return ch[key]


def output_layout(n: int, params: RenderParams) -> dict[str, tuple[tuple, np.dtype, int | float]]:
    """{name: (shape, dtype, fill value)} of the output buffers of n cameras."""
    h, w, k = params.height, params.width, params.matte_ranks
    return {
        "color": ((n, h, w, 3), np.dtype(np.uint8), 0),
        "depth": ((n, h, w), np.dtype(np.float32), 0.0),
        "normal": ((n, h, w, 3), np.dtype(np.float32), 0.0),
        "matte_label": ((n, h, w, k), np.dtype(np.int32), UNLABELLED),
        "matte_coverage": ((n, h, w, k), np.dtype(np.float32), 0.0),
    }


def new_outputs(n: int, params: RenderParams) -> dict[str, np.ndarray]:
    """Output buffers of n cameras, filled with the stage's fill values (shapes: render_views)."""
    return {name: np.full(shape, fill, dtype) for name, (shape, dtype, fill) in output_layout(n, params).items()}


def device_choice(params: RenderParams) -> DeviceChoice:
    """The device this Blender process renders with: render.device resolved against what this
    process's Blender reports (the driver checked the same at start-up; a worker elsewhere may
    differ, and then its render fails with the same ConfigError). "cpu" asks Blender nothing."""
    if params.device == "cpu":
        return DeviceChoice("cpu", "cpu")
    return resolve(params.device, params.gpu_ids, probe_devices())


def build_scene(building: Building, params: RenderParams, workdir: str,
                warnings: list[str] | None = None, timings: dict | None = None) -> "BlenderScene":
    """Build the Blender scene of `building` in this process (replacing any other scene); its
    renders write their EXR into `workdir`. timings receives "scene_s", "scene_cpu_s", "faces",
    "materials", "centre_offset_px" and "device" (DeviceChoice.as_record); warnings the scene build's warnings."""
    warnings = [] if warnings is None else warnings
    timings = {} if timings is None else timings
    check_mesh(building.mesh)
    t0, c0 = time.perf_counter(), time.process_time()
    device = device_choice(params)
    scene = BlenderScene(building.mesh, params, workdir, warnings, device=device)
    timings["device"] = device.as_record()
    timings["scene_s"] = time.perf_counter() - t0
    timings["scene_cpu_s"] = time.process_time() - c0
    timings["faces"] = int(len(building.mesh.faces))
    timings["materials"] = len(scene.groups)
    timings["centre_offset_px"] = list(scene.centre_offset_px)
    return scene


def render_building_views(building: Building, camera_xyz: np.ndarray, params: RenderParams, *,
                          warnings: list[str] | None = None,
                          timings: dict | None = None, workdir: str | None = None) -> dict[str, np.ndarray]:
    """Render every camera of `camera_xyz` in the current (Blender) process: build the scene,
    `render_views`, close the scene.

    building: the loaded building (only `building.mesh` is used).
    camera_xyz: float (..., 3) camera centres, world frame (e.g. (V, 4, 3) from
      `conventions.rig_positions`). Cameras are not rotated.
    Returns {"color": uint8 (..., H, W, 3), "depth": float32 (..., H, W),
      "normal": float32 (..., H, W, 3), "matte_label": int32 (..., H, W, K),
      "matte_coverage": float32 (..., H, W, K)} with the leading axes of camera_xyz.
    warnings: list that receives human-readable warnings. timings: see build_scene and render_views.
    workdir: an existing folder for the EXR files (default: a new temp folder, removed after).
    """
    warnings = [] if warnings is None else warnings
    timings = {} if timings is None else timings
    cams = np.asarray(camera_xyz, dtype=np.float64)
    _check_cameras(cams)
    own = workdir is None
    workdir = tempfile.mkdtemp(prefix="v360-scene-") if own else workdir
    scene = None
    try:
        scene = build_scene(building, params, workdir, warnings, timings)
        out = new_outputs(int(np.prod(cams.shape[:-1])), params)
        render_views(scene, cams.reshape(-1, 3), out, warnings=warnings, timings=timings)
    finally:
        if scene is not None:
            scene.close()
        if own:
            shutil.rmtree(workdir, ignore_errors=True)
    lead = cams.shape[:-1]
    return {name: arr.reshape(lead + arr.shape[1:]) for name, arr in out.items()}


def _check_cameras(cams: np.ndarray) -> None:
    if cams.shape[-1:] != (3,) or not np.isfinite(cams).all():
        raise ValueError(f"camera_xyz must be finite (..., 3), got shape {cams.shape}")


def render_views(scene: "BlenderScene", flat: np.ndarray, out: dict[str, np.ndarray], *,
                 warnings: list[str], timings: dict) -> None:
    """Render the cameras `flat` (float (N, 3), world frame) with a built scene into `out` (the
    buffers of `new_outputs(N, scene.params)`, or memory maps of the same shapes and dtypes; they
    must hold the fill values). A scene may render any number of such batches: each starts from
    the same state (full renders, then the 1-sample normal renders), so a batch's arrays do not
    depend on what the scene rendered before. timings receives wall seconds "full_s" and
    "centre_s" (lists, per camera: the full render and the 1-sample normal render) and the same
    as process CPU seconds ("*_cpu_s")."""
    params = scene.params
    _check_cameras(flat)
    k = params.matte_ranks
    directions = conventions.pixel_directions(params.height, params.width)
    for key in ("full_s", "centre_s", "full_cpu_s", "centre_cpu_s"):
        timings.setdefault(key, [])
    if scene.rendered:
        # back to the state of a new scene: full samples and the sampling route, Cryptomatte on,
        # Normal off, a new Cycles session
        scene.set_phase(params.samples, normal=False, matte=True)
        apply_sampling(scene.scene.cycles, params)
    scene.rendered = True
    id_table = None
    levels = scene.crypto_depth // 2
    for i, xyz in enumerate(flat):
        t0, c0 = time.perf_counter(), time.process_time()
        ch = scene.render(xyz)
        rgb = np.stack([_channel(ch, f"Combined.{c}") for c in "RGB"], axis=-1)
        depth = clean_depth(_channel(ch, "Depth.Z"))
        if id_table is None:
            id_table = scene.id_to_label(ch["__manifest__"])
            if ch["__manifest__"] is None:
                warnings.append("render EXR has no Cryptomatte manifest: ids decoded by MurmurHash3")
        ids, cov = [], []
        for lvl in range(levels):
            base = f"CryptoMaterial{lvl:02d}"
            ids += [_channel(ch, f"{base}.r"), _channel(ch, f"{base}.b")]
            cov += [_channel(ch, f"{base}.g"), _channel(ch, f"{base}.a")]
        labels, coverage = decode_cryptomatte(np.stack(ids, -1), np.stack(cov, -1), id_table, k)
        out["color"][i] = encode_color(rgb, params.gamma)
        out["depth"][i] = depth
        out["matte_label"][i] = labels
        out["matte_coverage"][i] = coverage
        timings["full_s"].append(time.perf_counter() - t0)
        timings["full_cpu_s"].append(time.process_time() - c0)
    # Pixel-centre normals: one 1-sample render per camera, after all full renders (one
    # persistent-session reset for the sample-count change, not one per camera).
    scene.set_phase(1, normal=True, matte=False)
    for i, xyz in enumerate(flat):
        t0, c0 = time.perf_counter(), time.process_time()
        ch = scene.render(xyz)
        normal = np.stack([_channel(ch, f"Normal.{c}") for c in "XYZ"], axis=-1)
        centre_depth = clean_depth(_channel(ch, "Depth.Z"))
        hit = out["depth"][i] > 0
        length = np.linalg.norm(normal, axis=-1)
        if hit.any() and np.abs(length[hit] - 1.0).max() > 1e-3:
            raise RuntimeError("the 1-sample Normal pass is not unit (Cycles did not render 1 "
                               f"sample?): length range {length[hit].min()}..{length[hit].max()}")
        if not np.array_equal(hit, centre_depth > 0):
            warnings.append(f"camera {i}: pixel-centre hits differ between the full and the "
                            f"1-sample render at {int(np.sum(hit != (centre_depth > 0)))} pixels")
        out["normal"][i] = orient_normals(normal, hit, directions)
        timings["centre_s"].append(time.perf_counter() - t0)
        timings["centre_cpu_s"].append(time.process_time() - c0)
