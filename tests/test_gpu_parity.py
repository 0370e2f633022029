"""CPU vs GPU Cycles parity (issue 20): the box room and the scan-like building rendered on the CPU
and on a GPU (render.device = auto, or $V360_PARITY_DEVICE) through the render stage, then pushed
through the label/layout stages, and compared:

- depth and normals (pixel-centre rays) equal to 1e-5 relative on edge-free pixels, and on
  >= 99.9 % of all pixels (the rest: rays that graze an edge between two surfaces);
- structural class (`semantic`) equal on >= 99.99 % of edge-free pixels;
- colour RMSE of GPU vs CPU within the noise of two CPU seeds (<= 1.1 x their RMSE, + 0.5 of a
  uint8 level for rounding);
- boundaries (top and bottom, rows) within 0.05 px wherever both routes call them valid, and the
  valid columns the same on >= 99 % of the columns.

Edge-free pixel: its 3 x 3 neighbourhood (wrapping around in longitude) sees one surface in the
CPU render: one matte label at full coverage, one normal, one structural class.

Skipped, with the reason, where no GPU is found: first a cheap look for GPU device nodes (no
Blender, no building), then Blender's own report (one probe subprocess). Everything else (the
buildings, the CPU renders) is prepared only after that. $V360_PARITY_DEVICE=cpu runs the whole
comparison with the CPU as the device under test (a check of the test itself: it must pass).
"""
from __future__ import annotations

import glob
import os
import platform

import numpy as np
import pytest

from v360 import conventions
from v360.render import devices, params as render_params, stage as render_stage

pytestmark = [pytest.mark.slow, pytest.mark.blender]

H = 128
SPP = 64
BUILDINGS = ("box_room", "scan_like")
GPU_NODES = ("/dev/nvidia[0-9]*", "/dev/kfd", "/dev/dri/renderD*")  # NVIDIA, AMD (ROCm), Intel / AMD render nodes


def _no_gpu_reason() -> str | None:
    """Why no Cycles GPU backend can have a device here, found without starting Blender; None = maybe one."""
    if platform.system() == "Linux" and not any(glob.glob(p) for p in GPU_NODES):
        return (f"no GPU device node on this machine ({', '.join(GPU_NODES)} absent): no Cycles GPU backend "
                "(OptiX, CUDA, HIP, oneAPI) can find a device")
    return None


@pytest.fixture(scope="module")
def device():
    """The device under test: cheap skip first, then Blender's report."""
    wanted = os.environ.get("V360_PARITY_DEVICE", "auto")
    if wanted == "cpu":
        return devices.DeviceChoice("cpu", "cpu")
    reason = _no_gpu_reason()
    if reason:
        pytest.skip(reason)
    probe = devices.probe_in_subprocess()
    try:
        choice = devices.resolve(wanted, (), probe)
    except Exception as e:  # noqa: BLE001 - a named backend without a device: skip, saying so
        pytest.skip(str(e))
    if not choice.on_gpu:
        pytest.skip(f"Blender {probe['blender']} reports no GPU device here: {devices.describe(probe)}")
    return choice


def _render(name: str, root, seed: int, device: str) -> dict:
    from helpers.analytic import run_layout_stages
    from test_render import FakeCtx
    from v360.sources import scan_positions

    scans = scan_positions("matterport3d", name, str(root))
    params = render_params.RenderParams(height=H, samples=SPP, seed=seed, device=device)
    ctx = FakeCtx("matterport3d", name, str(root), scans.xyz, params)
    render_stage.run(ctx)
    arrays = dict(ctx.written)
    run_layout_stages(arrays, rig=conventions.rig_offsets(params.baseline))
    arrays["__device__"] = ctx.facts["render_device"]
    return arrays


@pytest.fixture(scope="module", params=BUILDINGS)
def routes(request, device, tmp_path_factory):
    """{route: arrays} for one building: cpu seed 0, cpu seed 1, the device seed 0."""
    from v360.sources import synthetic

    root = tmp_path_factory.mktemp(request.param)
    synthetic.generate(request.param, root)
    out = {"cpu": _render(request.param, root, 0, "cpu"), "cpu_seed1": _render(request.param, root, 1, "cpu"),
           "dev": _render(request.param, root, 0, device.requested)}
    assert out["dev"]["__device__"]["backend"] == device.backend
    return request.param, out


def _same_3x3(a: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """(..., H, W[, C]) -> (..., H, W) bool: every 3 x 3 neighbour equals the centre (within tol);
    longitude wraps, the first and last rows have no neighbours beyond the poles (False there)."""
    vec = a.ndim == 5
    ok = np.ones(a.shape[:4] if vec else a.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            b = np.roll(np.roll(a, dy, axis=2), dx, axis=3)
            diff = np.abs(b.astype(np.float64) - a)
            ok &= (diff.max(-1) if vec else diff) <= tol
    ok[:, :, 0] = ok[:, :, -1] = False
    return ok


def _edge_free(cpu: dict) -> np.ndarray:
    full = cpu["matte_coverage"][..., 0] >= 1.0 - 1e-6
    return (_same_3x3(cpu["matte_label"][..., 0]) & _same_3x3(full.astype(np.int8)) & full
            & _same_3x3(cpu["normal"], 1e-4) & _same_3x3(cpu["semantic"]) & (cpu["depth"] > 0))


def test_depth_and_normals_match_at_pixel_centres(routes):
    name, r = routes
    cpu, dev = r["cpu"], r["dev"]
    free = _edge_free(cpu)
    assert free.mean() > 0.5, (name, free.mean())
    assert np.array_equal(cpu["depth"][free] > 0, dev["depth"][free] > 0), name
    rel = np.abs(dev["depth"].astype(np.float64) - cpu["depth"]) / np.maximum(cpu["depth"], 1e-6)
    nerr = np.abs(dev["normal"].astype(np.float64) - cpu["normal"]).max(-1)
    assert rel[free].max() <= 1e-5, (name, "depth", float(rel[free].max()))
    assert nerr[free].max() <= 1e-5, (name, "normal", float(nerr[free].max()))
    hit = (cpu["depth"] > 0) | (dev["depth"] > 0)
    close = (rel <= 1e-5) & (nerr <= 1e-5) & ((cpu["depth"] > 0) == (dev["depth"] > 0))
    assert close[hit].mean() >= 0.999, (name, float(close[hit].mean()))


def test_structural_class_matches_on_edge_free_pixels(routes):
    name, r = routes
    free = _edge_free(r["cpu"])
    same = (r["dev"]["semantic"] == r["cpu"]["semantic"])[free].mean()
    assert same >= 0.9999, (name, float(same))


def test_colour_differs_no_more_than_two_cpu_seeds(routes):
    name, r = routes

    def rmse(a, b):
        return float(np.sqrt(np.mean((a.astype(np.float64) - b) ** 2)))

    seeds = rmse(r["cpu_seed1"]["color"], r["cpu"]["color"])
    dev = rmse(r["dev"]["color"], r["cpu"]["color"])
    assert dev <= 1.1 * seeds + 0.5, (name, {"device vs cpu": dev, "cpu seed 1 vs seed 0": seeds})


@pytest.mark.parametrize("which", ["top", "bottom"])
def test_boundaries_within_a_twentieth_of_a_pixel(routes, which):
    name, r = routes
    cpu, dev = r["cpu"], r["dev"]
    vc, vd = cpu[f"boundary_{which}_valid"], dev[f"boundary_{which}_valid"]
    assert (vc == vd).mean() >= 0.99, (name, which, float((vc == vd).mean()))
    both = vc & vd
    if not both.any():
        assert not vc.any(), (name, which)  # nothing valid on the CPU either
        return
    rows = {k: conventions.theta_to_row(np.asarray(a[f"boundary_{which}"], np.float64), H) for k, a in r.items()
            if k != "cpu_seed1"}
    err = np.abs(rows["dev"] - rows["cpu"])[both]
    seed_err = np.abs(conventions.theta_to_row(np.asarray(r["cpu_seed1"][f"boundary_{which}"], np.float64), H)
                      - rows["cpu"])[both & r["cpu_seed1"][f"boundary_{which}_valid"]]
    assert np.nanmax(err) <= 0.05, (name, which, float(np.nanmax(err)),
                                    "cpu seed 1 vs 0:", float(np.nanmax(seed_err)) if seed_err.size else None)
