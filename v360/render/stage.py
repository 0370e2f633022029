"""render: building mesh + scan positions -> 4-camera equirectangular rig via Blender Cycles.

The stage wrapper only: it renders each shard in this worker's persistent Blender subprocess
(v360.render.server, v360.render.worker) and writes the arrays. What is rendered and how: v360.render.scene; parameters: v360.render.params.
"""
from __future__ import annotations

import numpy as np

from v360 import conventions
from v360.framework.stage import ArraySpec, Stage, TaskContext
from v360.sources.building import UNLABELLED

from . import devices
from .params import GPU_RESOURCE, OUTPUT_NAMES, RenderParams, render_dims, render_threads
from .server import render_shard
from .worker import RenderJob


def run(ctx: TaskContext) -> None:
    """Stage wrapper: render this shard's views (all 4 rig cameras each) in a Blender subprocess
    and write color, depth, normal, matte_label and matte_coverage, shaped (len(views), 4, ...)."""
    params: RenderParams = ctx.params
    views = list(ctx.views)
    scan = np.asarray(ctx.scan_xyz, dtype=np.float64).reshape(-1, 3)[views]
    cams = conventions.rig_positions(scan, params.baseline)  # (n, 4, 3)
    data_root = ctx.data_root
    # threads resolved here: the persistent process keeps the environment it was started with
    resolved = {**params.resolved(), "threads": render_threads(params)}
    job = RenderJob(source=ctx.source, building_id=ctx.building_id,
                    data_root=None if data_root is None else str(data_root),
                    camera_xyz=cams.tolist(), params=resolved,
                    input_fingerprint=ctx.input_fingerprint)
    with render_shard(job, params) as (arrays, meta):
        for name in OUTPUT_NAMES:
            ctx.write(name, arrays[name])
    _report(ctx, views, meta)


def _report(ctx: TaskContext, views: list[int], meta) -> None:
    """Warnings and facts of one rendered shard."""
    for message in meta.warnings:
        ctx.warn(f"render: {message}")
    if views and views[0] == 0:  # building-level facts: reported once, by the shard holding view 0
        for message in meta.building_warnings:
            ctx.warn(f"source: {message}")
    names = list(ctx.scan_names)
    for v in meta.flagged_views:
        if v in views:
            ctx.warn(f"view {v} ({names[v] if v < len(names) else '?'}) is flagged: its scan position lies "
                     "outside the mesh", view=v)
    ctx.record("color_source", meta.color_source)
    ctx.record("blender_version", meta.blender)
    ctx.record("render_device", meta.device or {"requested": "cpu", "backend": "cpu", "ids": [], "names": []})
    tm = meta.timings
    ctx.record("render", {"blender": meta.blender, "threads": meta.threads,
                          "scene_s": tm.get("scene_s"), "load_s": tm.get("load_s"),
                          "scene_reused": tm.get("scene_reused"),
                          "camera_s": [round(a + b, 3) for a, b in zip(tm.get("full_s", []), tm.get("centre_s", []))],
                          "centre_offset_px": tm.get("centre_offset_px"), "cpus": tm.get("cpus")})


def render_resources(p: RenderParams) -> dict:
    """The dask worker resource a render task needs: one GPU unless render.device is "cpu" (on a
    cluster, start one worker per GPU with `--resources GPU=1`; see the README)."""
    return {} if p.device == "cpu" else {GPU_RESOURCE: 1}


STAGE = Stage(
    name="render",
    inputs=(),
    outputs=(
        ArraySpec("color", "uint8", ("H", "W", 3), fill=0,
                  doc="sRGB texture colour, unlit; 0 where nothing is hit"),
        ArraySpec("depth", "float32", ("H", "W"), fill=0.0,
                  doc="Euclidean distance from the camera centre along d, metres; 0 = no surface"),
        ArraySpec("normal", "float32", ("H", "W", 3), fill=0.0,
                  doc="unit world-frame normal, oriented towards the camera (n·d < 0); 0 = none"),
        ArraySpec("matte_label", "int32", ("H", "W", "K"), fill=UNLABELLED,
                  doc="source label of each matte rank, rank 0 = largest coverage; −1 = empty rank (coverage 0) or an unlabelled face (coverage > 0)"),
        ArraySpec("matte_coverage", "float32", ("H", "W", "K"), fill=0.0,
                  doc="coverage fraction of each rank over the pixel's samples"),
    ),
    params=RenderParams,
    version="1",
    run=run,
    dims=render_dims,
    resources=render_resources,
    preflight=devices.preflight,
    describe_plan=devices.describe_plan,
    describe_store=devices.describe_store,
    doc="Blender Cycles unlit render of the 4-camera equirectangular rig: colour, pixel-centre "
        "depth and normals, Cryptomatte material ranks mapped to source labels",
)

