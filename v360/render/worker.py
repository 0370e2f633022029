"""The render subprocess and its protocol: `RenderJob` in, arrays + `RenderMeta` (or an error record) out.

`run_job` (in the pipeline worker) writes the job as JSON into a temporary directory and runs
`python -m v360.render.worker JOB.json OUT.npz` in a fresh process. That process loads the
building once, builds the Blender scene once (v360.render.scene), renders every camera of the
shard and writes OUT.npz: the output arrays plus "__meta__" (RenderMeta as JSON). On failure it
writes OUT.npz.error.json, an error record (v360.errors.to_record), and exits non-zero; the parent
raises the same v360 error class (SourceError for bad inputs) or RenderError with the log tail.
A fresh Blender process per shard is how render workers are recycled: Blender's memory goes back
to the system when the process exits.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from v360 import errors
from v360.errors import RenderError, SourceError

from .params import OUTPUT_NAMES, RenderParams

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

    @classmethod
    def from_dict(cls, d: dict) -> "RenderJob":
        return cls(source=d["source"], building_id=d["building_id"], data_root=d.get("data_root"),
                   camera_xyz=list(d["camera_xyz"]), params=dict(d["params"]),
                   building_pickle=d.get("building_pickle"))

    @property
    def name(self) -> str:
        return f"{self.source}/{self.building_id}"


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
    try:
        from .scene import _render_threads, render_building_views

        with open(job_path) as fh:
            job = RenderJob.from_dict(json.load(fh))
        params = RenderParams(**job.params)
        t0 = time.perf_counter()
        building = _load_job_building(job)
        warnings: list[str] = []
        timings: dict = {"load_s": time.perf_counter() - t0}
        out = render_building_views(building, np.asarray(job.camera_xyz, dtype=np.float64), params,
                                    warnings=warnings, timings=timings)
        import bpy

        meta = RenderMeta(warnings=warnings, timings=timings, blender=bpy.app.version_string,
                          threads=_render_threads(params), building_warnings=list(building.warnings),
                          color_source=building.mesh.color_source,
                          flagged_views=[int(v) for v in building.attrs.get("flagged_views", [])])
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


def _log_tail(path: str, n: int = _LOG_TAIL_CHARS) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - n))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def run_job(job: RenderJob, timeout_s: float | None = None) -> tuple[dict[str, np.ndarray], RenderMeta]:
    """Run one render job in a fresh Blender subprocess; returns (arrays, meta). Arrays are shaped
    (V, 4) + the per-camera shape of OUTPUT_NAMES. Raises the worker's v360 error (SourceError for
    bad inputs), or RenderError with the tail of the subprocess log on any other failure or timeout."""
    with tempfile.TemporaryDirectory(prefix="v360-render-job-") as tmp:
        job_path = os.path.join(tmp, "job.json")
        out_path = os.path.join(tmp, "out.npz")
        log_path = os.path.join(tmp, "render.log")
        with open(job_path, "w") as fh:
            json.dump(asdict(job), fh)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        cmd = [sys.executable, "-m", "v360.render.worker", job_path, out_path]
        with open(log_path, "wb") as log:
            try:
                proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                      timeout=timeout_s or None, check=False)
            except subprocess.TimeoutExpired as e:
                raise RenderError(f"render of {job.name} timed out after {timeout_s} s; log tail:\n"
                                  f"{_log_tail(log_path)}") from e
        if proc.returncode != 0 or not os.path.exists(out_path):
            record: dict[str, Any] = {}
            if os.path.exists(out_path + ".error.json"):
                with open(out_path + ".error.json") as fh:
                    record = json.load(fh)
            if record.get("kind") == "SourceError":
                raise errors.from_record(record)
            what = f": {record.get('type', '')}: {record.get('message', '')}" if record else ""
            raise RenderError(f"render subprocess for {job.name} failed (exit {proc.returncode}){what}\n"
                              f"--- log tail ---\n{_log_tail(log_path)}")
        with np.load(out_path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in OUTPUT_NAMES}
            meta = RenderMeta.from_dict(json.loads(str(z["__meta__"])))
    return arrays, meta


def render_in_subprocess(job: RenderJob | dict, timeout_s: float | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """`run_job` for a job given as a dict (bench and tests); meta as a dict."""
    arrays, meta = run_job(job if isinstance(job, RenderJob) else RenderJob.from_dict(job), timeout_s)
    return arrays, asdict(meta)


if __name__ == "__main__":
    sys.exit(worker_main(sys.argv[1:]))
