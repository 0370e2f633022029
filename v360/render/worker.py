"""The render subprocess and its protocol: `RenderJob` in, arrays + `RenderMeta` (or an error record) out.

Two routes share the job and meta types:
- the persistent process, `python -m v360.render.worker --serve FD` (started and recycled by
  v360.render.server; `serve_main`): it reads one JSON request per line on stdin, keeps the
  scene of the building it last rendered, writes each shard's arrays straight into memory-mapped
  .npy files the parent then reads in place, and answers one JSON line on pipe FD;
- the fresh process per shard, `run_job` (the reference route, and what bench/ and the tests
  compare with; the pipeline's render stage uses the persistent process, v360.render.server):

`run_job` writes the job as JSON into a temporary directory and runs
`python -m v360.render.worker JOB.json OUT.npz` in a fresh process. That process loads the
building once, builds the Blender scene once (v360.render.scene), renders every camera of the
shard and writes OUT.npz: the output arrays plus "__meta__" (RenderMeta as JSON). On failure it
writes OUT.npz.error.json, an error record (v360.errors.to_record), and exits non-zero; the parent
raises the same v360 error class (SourceError for bad inputs) or RenderError with the log tail.
The persistent process is recycled by the server (render.process_shards, process_max_growth_mb,
any failure): Blender's memory goes back to the system when a process exits.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from v360 import errors
from v360.errors import RenderError, SourceError

from v360.framework import procs
from v360.framework.cpus import hold_render_cpus
from v360.framework.procs import subprocess_env  # noqa: F401 - the render subprocesses' environment (server uses it)
from .params import OUTPUT_NAMES, RenderParams, render_threads

_LOG_TAIL_CHARS = 4000


@dataclass(frozen=True)
class RenderJob:
    """One shard's render. camera_xyz: (V, 4, 3) camera centres (nested lists, metres, building
    frame); params: RenderParams.resolved(); building_pickle: a pickled Building to render instead
    of loading it through its source (tests)."""

    source: str
    building_id: str
    data_root: str | None
    camera_xyz: list
    params: dict
    building_pickle: str | None = None
    input_fingerprint: Any = None  # the building's input fingerprint (the task key's); keys the scene cache

    @classmethod
    def from_dict(cls, d: dict) -> "RenderJob":
        return cls(source=d["source"], building_id=d["building_id"], data_root=d.get("data_root"),
                   camera_xyz=list(d["camera_xyz"]), params=dict(d["params"]),
                   building_pickle=d.get("building_pickle"), input_fingerprint=d.get("input_fingerprint"))

    @property
    def name(self) -> str:
        return f"{self.source}/{self.building_id}"

    def scene_key(self) -> str:
        """What a persistent render process's scene is made of: the building (its inputs' fingerprint,
        and the pickle file's size and mtime where one is given) and every render parameter but the
        process-lifecycle ones. Two jobs with the same key render from the same scene."""
        pickle_stat = None
        if self.building_pickle:
            try:
                st = os.stat(self.building_pickle)
                pickle_stat = [st.st_size, st.st_mtime_ns, st.st_ino]
            except OSError:
                pickle_stat = "missing"  # the render reports it
        params = {k: v for k, v in self.params.items() if k not in _NOT_SCENE_PARAMS}
        return json.dumps([self.source, self.building_id, self.data_root, self.building_pickle, pickle_stat,
                           self.input_fingerprint, params], sort_keys=True, default=str)


_NOT_SCENE_PARAMS = ("timeout_s", "process_shards", "process_max_growth_mb")


@dataclass
class RenderMeta:
    """What a render reports besides its arrays."""

    warnings: list = field(default_factory=list)  # render warnings (strings)
    timings: dict = field(default_factory=dict)  # seconds: load_s, scene_s, full_s [per camera], ...
    blender: str | None = None  # Blender version
    threads: int | None = None
    building_warnings: list = field(default_factory=list)  # from the source adapter
    color_source: str | None = None  # "texture" or "vertex_color"
    flagged_views: list = field(default_factory=list)  # views whose scan position lies outside the mesh
    pid: int | None = None  # the render process
    device: dict | None = None  # the device it rendered with (devices.DeviceChoice.as_record)

    @classmethod
    def from_dict(cls, d: dict) -> "RenderMeta":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def _load_job_building(job: RenderJob):
    if job.building_pickle:
        import pickle

        with open(job.building_pickle, "rb") as fh:
            return pickle.load(fh)
    from v360.sources import load_building

    return load_building(job.source, job.building_id, job.data_root)


def worker_main(argv: list[str]) -> int:
    """Entry point of the render subprocess: `python -m v360.render.worker JOB.json OUT.npz`."""
    if len(argv) != 2:
        print("usage: python -m v360.render.worker JOB.json OUT.npz", file=sys.stderr)
        return 2
    job_path, out_path = argv
    procs.start_watchdog()
    try:
        from .shard import render_building_views

        with open(job_path) as fh:
            job = RenderJob.from_dict(json.load(fh))
        params = RenderParams(**job.params)
        cpus = hold_render_cpus(params.threads)
        t0 = time.perf_counter()
        building = _load_job_building(job)
        warnings: list[str] = []
        timings: dict = {"load_s": time.perf_counter() - t0, "cpus": cpus}
        out = render_building_views(building, np.asarray(job.camera_xyz, dtype=np.float64), params,
                                    warnings=warnings, timings=timings,
                                    workdir=os.path.dirname(os.path.abspath(out_path)))
        import bpy

        meta = RenderMeta(warnings=warnings, timings=timings, blender=bpy.app.version_string,
                          threads=render_threads(params), building_warnings=list(building.warnings),
                          color_source=building.mesh.color_source,
                          flagged_views=[int(v) for v in building.attrs.get("flagged_views", [])],
                          pid=os.getpid(), device=timings.get("device"))
        tmp = out_path + ".part"
        with open(tmp, "wb") as fh:
            np.savez(fh, __meta__=np.array(json.dumps(asdict(meta), default=str)), **out)
        os.replace(tmp, out_path)
        return 0
    except BaseException as e:  # report every failure to the parent, as data
        traceback.print_exc()
        try:
            with open(out_path + ".error.json", "w") as fh:
                json.dump(errors.to_record(e), fh)
        except OSError:
            pass
        return 3 if isinstance(e, SourceError) else 1


class _SceneCache:
    """The persistent process's current scene: its key, building and the warnings of its build."""

    def __init__(self, workdir: str):
        self.workdir = workdir
        self.key: str | None = None
        self.building = None
        self.scene = None
        self.warnings: list[str] = []
        self.build_timings: dict = {}

    def get(self, job: RenderJob, params: RenderParams, timings: dict):
        from .shard import build_scene

        key = job.scene_key()
        if key == self.key:
            timings.update({"load_s": 0.0, "scene_s": 0.0, "scene_reused": True,
                            **{k: v for k, v in self.build_timings.items() if k in ("faces", "materials",
                                                                                  "centre_offset_px", "device")}})
            return self.building, self.scene
        self.drop()
        t0 = time.perf_counter()
        building = _load_job_building(job)
        timings["load_s"] = time.perf_counter() - t0
        warnings: list[str] = []
        build_timings: dict = {}
        scene = build_scene(building, params, self.workdir, warnings, build_timings)
        timings.update(build_timings)
        timings["scene_reused"] = False
        self.key, self.building, self.scene = key, building, scene
        self.warnings, self.build_timings = warnings, build_timings
        return building, scene

    def drop(self) -> None:
        if self.scene is not None:
            self.scene.close()
        self.key = self.building = self.scene = None


def _serve_one(request: dict, cache: _SceneCache) -> dict:
    """Render one shard for the persistent process; the arrays go into memory-mapped .npy files
    under request["out_dir"] (created here, filled with the fill values first)."""
    from .shard import output_layout, render_views

    job = RenderJob.from_dict(request["job"])
    params = RenderParams(**job.params)
    timings: dict = {"cpus": hold_render_cpus(params.threads)}  # before Blender loads (first job)
    building, scene = cache.get(job, params, timings)
    cams = np.asarray(job.camera_xyz, dtype=np.float64)
    lead = cams.shape[:-1]
    flat = cams.reshape(-1, 3)
    out_dir = request["out_dir"]
    out = {}
    for name, (shape, dtype, fill) in output_layout(len(flat), params).items():
        out[name] = np.lib.format.open_memmap(os.path.join(out_dir, f"{name}.npy"), mode="w+", dtype=dtype,
                                              shape=shape)
        if fill != 0:  # a new file reads as zeros
            out[name][...] = fill
    warnings = list(cache.warnings)
    render_views(scene, flat, out, warnings=warnings, timings=timings)
    for arr in out.values():
        arr.flush()
    del out
    import bpy

    meta = RenderMeta(warnings=warnings, timings=timings, blender=bpy.app.version_string,
                      threads=render_threads(params), building_warnings=list(building.warnings),
                      color_source=building.mesh.color_source,
                      flagged_views=[int(v) for v in building.attrs.get("flagged_views", [])], pid=os.getpid(),
                      device=timings.get("device"))
    return {"ok": True, "meta": asdict(meta), "lead": list(lead)}


def serve_main(response_fd: int, workdir: str) -> int:
    """Entry point of the persistent render process: `python -m v360.render.worker --serve FD DIR`
    (DIR: an existing folder of the parent's, for Blender's EXR files).

    Reads one JSON request per line on stdin: {"job": RenderJob as a dict, "out_dir": folder} or
    {"op": "exit"}; answers each with one JSON line on file descriptor FD: {"ok": true, "meta":
    RenderMeta as a dict, "lead": the leading shape of the arrays}, or {"ok": false, "error": an
    error record}. After an error it exits (the scene's state is unknown); at end of input too."""
    procs.start_watchdog()
    respond = os.fdopen(response_fd, "w", encoding="utf-8", buffering=1)
    cache = _SceneCache(workdir)
    while True:
        line = sys.stdin.readline()
        if not line:
            return 0
        request = json.loads(line)
        if request.get("op") == "exit":
            return 0
        try:
            answer = _serve_one(request, cache)
        except BaseException as e:  # report every failure to the parent, as data, then exit
            traceback.print_exc()
            sys.stdout.flush()
            respond.write(json.dumps({"ok": False, "error": errors.to_record(e)}) + "\n")
            return 3 if isinstance(e, SourceError) else 1
        sys.stdout.flush()
        respond.write(json.dumps(answer, default=str) + "\n")


def log_tail(path: str, n: int = _LOG_TAIL_CHARS, start: int = 0) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(start, size - n))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def run_job(job: RenderJob, timeout_s: float | None = None) -> tuple[dict[str, np.ndarray], RenderMeta]:
    """Run one render job in a fresh Blender subprocess; returns (arrays, meta). Arrays are shaped
    (V, 4) + the per-camera shape of OUTPUT_NAMES. Raises the worker's v360 error (SourceError for
    bad inputs), or RenderError with the tail of the subprocess log on any other failure or timeout.
    The job's files live under this process's render temp folder (v360.framework.procs), removed after."""
    tmp = str(procs.new_dir("job-"))
    try:
        job_path = os.path.join(tmp, "job.json")
        out_path = os.path.join(tmp, "out.npz")
        log_path = os.path.join(tmp, "render.log")
        with open(job_path, "w") as fh:
            json.dump(asdict(job), fh)
        cmd = [sys.executable, "-m", "v360.render.worker", job_path, out_path]
        with open(log_path, "wb") as log:
            proc = procs.spawn(cmd, stdout=log, stderr=subprocess.STDOUT, env=subprocess_env())
            try:
                proc.wait(timeout=timeout_s or None)
            except subprocess.TimeoutExpired as e:
                procs.kill_tree(proc)
                raise RenderError(f"render of {job.name} timed out after {timeout_s} s; log tail:\n"
                                  f"{log_tail(log_path)}") from e
            except BaseException:
                procs.kill_tree(proc)
                raise
        if proc.returncode != 0 or not os.path.exists(out_path):
            raise job_error(job, proc.returncode, out_path + ".error.json", log_path)
        with np.load(out_path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in OUTPUT_NAMES}
            meta = RenderMeta.from_dict(json.loads(str(z["__meta__"])))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return arrays, meta


def job_error(job: RenderJob, returncode, record_path: str | None, log_path: str, record: dict | None = None,
              log_from: int = 0) -> Exception:
    """The exception for a failed render: the worker's SourceError as it was, else a RenderError
    with the worker's error (from `record`, or the JSON file `record_path`) and the log tail."""
    if record is None and record_path and os.path.exists(record_path):
        with open(record_path) as fh:
            record = json.load(fh)
    record = record or {}
    if record.get("kind") == "SourceError":
        return errors.from_record(record)
    what = f": {record.get('type', '')}: {record.get('message', '')}" if record else ""
    return RenderError(f"render subprocess for {job.name} failed (exit {returncode}){what}\n"
                       f"--- log tail ---\n{log_tail(log_path, start=log_from)}")


def render_in_subprocess(job: RenderJob | dict, timeout_s: float | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """`run_job` for a job given as a dict (bench and tests); meta as a dict."""
    arrays, meta = run_job(job if isinstance(job, RenderJob) else RenderJob.from_dict(job), timeout_s)
    return arrays, asdict(meta)


def probe_main(out_path: str) -> int:
    """`python -m v360.render.worker --probe-devices OUT.json`: what this machine's Blender reports
    (scene.probe_devices) as JSON in OUT.json (v360.render.devices reads it)."""
    from .scene import probe_devices

    probe = probe_devices()
    tmp = out_path + ".part"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(probe, fh)
    os.replace(tmp, out_path)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--probe-devices"] and len(sys.argv) == 3:
        sys.exit(probe_main(sys.argv[2]))
    if sys.argv[1:2] == ["--serve"]:
        sys.exit(serve_main(int(sys.argv[2]), sys.argv[3]))
    sys.exit(worker_main(sys.argv[1:]))
