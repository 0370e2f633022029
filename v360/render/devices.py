"""Which Cycles device renders: `render.device` and `render.gpu_ids` against what Blender reports.

No bpy here. What Blender reports on a machine (a *probe*, `scene.probe_devices`) is asked once in
a Blender subprocess (`probe_in_subprocess`: `python -m v360.render.worker --probe-devices OUT`),
since the driver never imports bpy; `resolve` (pure) turns the request and a probe into the
device a render uses, or a ConfigError naming the key and what Blender reports.

A probe is a dict: {"blender": "5.0.1", "compiled": [backends built into this Blender],
"devices": {"cpu": [names], "optix": [names], ...}} where each GPU backend lists the devices
Blender finds for it, in Blender's order (`render.gpu_ids` index into that list).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass

from v360.errors import ConfigError, RenderError
from v360.framework import procs
from v360.framework.stage import Preflight

from .params import GPU_BACKENDS, RenderParams

PROBE_TIMEOUT_S = 300.0  # a first CUDA/OptiX initialisation can take a while


@dataclass(frozen=True)
class DeviceChoice:
    """The device a render uses. backend: "cpu" or a key of GPU_BACKENDS; ids: indices into the
    backend's device list (empty for the CPU); names: those devices' names; note: what `auto`
    decided (said once per run by the driver), else None."""

    requested: str
    backend: str
    ids: tuple = ()
    names: tuple = ()
    note: str | None = None

    @property
    def on_gpu(self) -> bool:
        return self.backend != "cpu"

    def as_record(self) -> dict:
        """What the render marker keeps ("device" fact) and the report lists."""
        return {"requested": self.requested, "backend": self.backend, "ids": list(self.ids),
                "names": list(self.names)}


def describe(probe: dict) -> str:
    """What Blender reports, in words: each backend with devices and their names, then the
    backends built in without a device."""
    devices = probe.get("devices") or {}
    found = [f"{b} ({', '.join(devices[b])})" for b in ("cpu", *GPU_BACKENDS) if devices.get(b)]
    idle = [b for b in probe.get("compiled") or () if not devices.get(b)]
    text = ", ".join(found) or "no device at all"
    if idle:
        text += f"; built in but without a device here: {', '.join(idle)}"
    return text


def resolve(requested: str, gpu_ids: tuple, probe: dict) -> DeviceChoice:
    """The device for `render.device = requested` on the machine `probe` describes.

    "cpu": the CPU. "auto": the first backend of GPU_BACKENDS with a device, else the CPU (with a
    note saying so). A named backend without a device: ConfigError naming render.device and the
    backends Blender reports. gpu_ids: indices into the chosen backend's devices (empty = all);
    one out of range is a ConfigError naming render.gpu_ids."""
    blender = probe.get("blender", "?")
    devices = probe.get("devices") or {}
    if requested == "cpu":
        return DeviceChoice(requested, "cpu", names=tuple(devices.get("cpu") or ()))
    if requested == "auto":
        backend = next((b for b in GPU_BACKENDS if devices.get(b)), None)
        if backend is None:
            note = (f"render.device = 'auto': Blender {blender} finds no GPU device on this machine "
                    f"(it reports: {describe(probe)}); rendering on the CPU")
            if gpu_ids:
                note += f" (render.gpu_ids = {list(gpu_ids)} unused)"
            return DeviceChoice(requested, "cpu", names=tuple(devices.get("cpu") or ()), note=note)
    elif requested in GPU_BACKENDS:
        backend = requested
        if not devices.get(backend):
            raise ConfigError(f"render.device = {requested!r}: Blender {blender} finds no {GPU_BACKENDS[backend]} "
                              f"device on this machine; it reports: {describe(probe)}. Use render.device = "
                              "'auto' (the best backend found, else the CPU) or 'cpu'")
    else:
        raise ConfigError(f"render.device = {requested!r}: must be one of {['cpu', 'auto', *GPU_BACKENDS]}")
    names = tuple(devices[backend])
    bad = [i for i in gpu_ids if not 0 <= i < len(names)]
    if bad:
        listed = ", ".join(f"{i}: {n}" for i, n in enumerate(names))
        raise ConfigError(f"render.gpu_ids = {list(gpu_ids)}: Blender {blender} reports {len(names)} "
                          f"{GPU_BACKENDS[backend]} device(s) on this machine ({listed})")
    ids = tuple(gpu_ids) if gpu_ids else tuple(range(len(names)))
    chosen = tuple(names[i] for i in ids)
    note = None
    if requested == "auto":
        note = (f"render.device = 'auto': rendering with {backend} on {len(ids)} device(s): "
                f"{', '.join(chosen)}")
    return DeviceChoice(requested, backend, ids=ids, names=chosen, note=note)


def probe_in_subprocess(timeout_s: float = PROBE_TIMEOUT_S) -> dict:
    """What Blender reports on this machine, asked in a fresh Blender subprocess (a GPU driver that
    crashes Blender then costs the probe, not the driver). Raises RenderError with the log tail."""
    tmp = procs.new_dir("probe-")
    out = os.path.join(tmp, "devices.json")
    log = os.path.join(tmp, "probe.log")
    try:
        with open(log, "wb") as fh:
            proc = procs.spawn([sys.executable, "-m", "v360.render.worker", "--probe-devices", out],
                               stdout=fh, stderr=subprocess.STDOUT, env=procs.subprocess_env())
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                procs.kill_tree(proc)
                raise RenderError(f"the Blender device probe did not answer within {timeout_s:g} s") from None
            except BaseException:
                procs.kill_tree(proc)
                raise
        if proc.returncode != 0 or not os.path.exists(out):
            with open(log, "rb") as fh:
                tail = fh.read()[-2000:].decode("utf-8", "replace")
            raise RenderError(f"the Blender device probe failed (exit {proc.returncode}); log tail:\n{tail}")
        with open(out, encoding="utf-8") as fh:
            return json.load(fh)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def check_at_start(params: RenderParams, probe: dict | None = None) -> DeviceChoice:
    """The driver's start-up check: the device `params` asks for, resolved against this machine
    (probed in a Blender subprocess unless `probe` is given; never for "cpu", which always exists)."""
    if params.device == "cpu":
        return DeviceChoice("cpu", "cpu")
    return resolve(params.device, params.gpu_ids, probe if probe is not None else probe_in_subprocess())


# ----------------------------------------------------------------------------- what the CLI says

SIGNIFICANCE = ("the render device is not in the task key (docs/conventions.md, 'Render device'): "
                "renders made on another device stay done; `v360-stage render --rerun` re-renders them")


NOT_RECORDED = "cpu (not recorded)"  # a render marker from before devices were recorded (all rendered on the CPU)


def recorded_devices(markers) -> dict[str, int]:
    """{device in words: number of render markers} over render markers (pipeline.state.Marker; None
    and anything else are left out); a marker written before devices were recorded counts as "cpu
    (not recorded)"."""
    from v360.pipeline.state.state import Marker

    counts: dict[str, int] = {}
    for m in markers:
        if not isinstance(m, Marker):
            continue
        rec = m.facts.get("render_device")
        word = device_words(rec) if isinstance(rec, dict) else NOT_RECORDED
        counts[word] = counts.get(word, 0) + 1
    return counts


def device_words(record: dict) -> str:
    """A DeviceChoice.as_record() in words: "cpu", "optix: NVIDIA H100 80GB HBM3"."""
    backend = str(record.get("backend", "?"))
    names = [str(n) for n in record.get("names") or ()]
    return backend if backend == "cpu" or not names else f"{backend}: {', '.join(names)}"


# ------------------------------------------------------------- the render stage's hooks (Stage)

def preflight(params, remote: bool) -> Preflight | None:
    """Stage.preflight: render.device against this machine, once per run, before any store work. A
    named backend Blender finds no device for is a ConfigError (status 2) naming the backends it
    reports; `auto` says once what it chose. Nothing for "cpu" (or a test stage's params); with
    --scheduler (remote) only a note: each render process checks on its own machine."""
    if not isinstance(params, RenderParams) or params.device == "cpu":
        return None
    if remote:
        return Preflight(notes=(f"render.device = {params.device!r} is checked by each render worker of the "
                                "cluster when it builds its first scene (this machine's devices say nothing "
                                "about theirs)",))
    choice = check_at_start(params)
    return Preflight(result=choice, notes=(choice.note,) if choice.note else ())  # `auto`: what it chose


def describe_plan(params, choice: DeviceChoice | None, markers: list) -> list[str]:
    """Stage.describe_plan (--dry-run): the device the render tasks would use, and what that means
    for the done renders (`markers`)."""
    if choice is not None:
        used = device_words(choice.as_record())
    else:  # "cpu", or --scheduler (each render worker resolves render.device on its own machine)
        requested = getattr(params, "device", "cpu")
        used = "cpu" if requested == "cpu" else f"{requested} (resolved by each render worker)"
    recorded = recorded_devices(markers)
    if used == "cpu" and set(recorded) <= {"cpu", NOT_RECORDED}:
        return []  # the CPU, as every done render (renders before devices were recorded were all CPU)
    line = f"render device: {used}"
    if recorded:
        line += "; done renders were made on " + ", ".join(f"{k} ({n})" for k, n in sorted(recorded.items()))
    return [line, f"  ({SIGNIFICANCE})"]


def describe_store(markers: list) -> list[str]:
    """Stage.describe_store (--status): the devices the stored renders were made with."""
    recorded = recorded_devices(markers)
    if not set(recorded) - {NOT_RECORDED}:  # a store from before devices were recorded: all CPU
        return []
    shards = ", ".join(f"{k} ({n} shard{'s' if n != 1 else ''})" for k, n in sorted(recorded.items()))
    return [f"render devices: {shards}", f"  ({SIGNIFICANCE})"]
