"""report: the dataset QA report, a self-contained static HTML folder beside the store.

Layout of the report folder (default `<store>.report/` beside the store, e.g. `out/360v.zarr.report/`;
pipeline/ownership.py `default_report_dir`):
    index.html                 run summary, stage table, failures, buildings table, dataset checks,
                               parameters and versions
    b/<slug>.html              one page per building (more pages, <slug>-pN.html, for many views):
                               stage status, failures, warnings, legends, per-view table, view grid
    img/<slug>/*.png           the images (thumbnails, colour with layout cues, depth, normals,
                               semantic classes, layout), plain files next to the pages
    .v360-report.json          the manifest: whose report this is and every file v360 wrote here

The folder is v360's only when it made it (or found it empty) and wrote the manifest; any other
non-empty folder is refused. A run replaces only the files the manifest lists and deletes only
those of them it does not write again: a user's file anywhere in the folder stays (ReportFolder).

No server, no network: inline CSS, one inline sorting script (CSP allows nothing else), PNG files.
Every string from the data is HTML-escaped. Cost: one pass over the store, one shard at a time, so
time grows linearly with the number of views and memory stays that of one shard per process; the
buildings are collected in parallel, one process per CPU (`pool`).

Parts: `collect` (store -> records, and the PNGs), `pages` (records -> HTML), `qa` (statistics,
image encoders, plots, HTML helpers), `classes` (structural class names and colours); this module
is the stage wrapper and `build_report`, which wires them.
"""
from __future__ import annotations

import math
import secrets
from dataclasses import dataclass
from pathlib import Path

from v360.errors import ConfigError
from v360.pipeline.ownership import ReportFolder
from v360.framework.stage import Stage

from . import qa
from .classes import load_class_table
from .collect import collect_run_info
from .pages import build_building_pages, build_index
from .params import ReportParams
from .pool import collect_buildings, processes_for

# ============================================================================ the store wrapper


@dataclass
class ReportResult:
    index: Path
    pages: list
    images: int
    overall_r: float
    flagged: int
    failures: int


def build_report(store, registry, all_params: dict, buildings: list[tuple[str, str]], report_dir: str | Path,
                 params: ReportParams | None = None, unreadable: list | tuple = (),
                 states: dict | None = None, processes: int | None = None) -> ReportResult:
    """Write the whole report folder for `buildings` of `store` into `report_dir`.

    unreadable: (building name, error) of listed buildings whose files could not even be inspected
    (they have no group in the store); they are listed among the failures. states: {task id:
    state.TaskState} from state.evaluate (what --status says); tasks not in it are judged from
    their markers alone. processes: how many processes collect the buildings (pool.processes_for: one
    per CPU, at most one per building; 1: this process only)."""
    params = params or all_params.get("report") or ReportParams()
    folder = ReportFolder(report_dir, store.location)
    folder.begin()  # refuses (OwnershipError) a folder that is not this store's report folder
    try:
        classes = load_class_table()
        nonce = secrets.token_hex(12)
        blds = collect_buildings(store, registry, params, all_params, list(buildings), folder, classes, states,
                                 processes_for(len(buildings)) if processes is None else processes)
        run = collect_run_info(store, registry, all_params, blds)
        run.dataset_failures.extend((f"inspect {name}", str(err), "") for name, err in unreadable)
        pages = []
        for b in blds:
            for name, text in build_building_pages(b, params, classes, nonce):
                pages.append(folder.write_text(f"b/{name}", text))
        index = folder.write_text("index.html", build_index(run, blds, params, classes, nonce))  # atomic
        n_img = sum(1 for rel in folder.written if rel.startswith("img/") and rel.endswith(".png"))
        folder.finish()  # only now are the files of an earlier report that were not rewritten deleted
    finally:
        folder.close()
    overall = qa.Moments()
    for b in blds:
        overall = overall.merge(b.moments)
    return ReportResult(index, pages, n_img, overall.r, sum(len(b.flagged) for b in blds),
                        sum(len(b.failures()) for b in blds))


def run(ctx) -> None:
    """Stage wrapper (dataset scope): the report of every building of this build."""
    if not ctx.report_dir:
        raise ConfigError("report: no report folder was given (--report DIR)")
    states = ctx.task_states() if hasattr(ctx, "task_states") else None
    res = build_report(ctx.store, ctx.registry, ctx.all_params, list(ctx.buildings), ctx.report_dir, ctx.params,
                       unreadable=getattr(ctx, "unreadable", ()), states=states)
    ctx.record("index", str(res.index))
    ctx.record("images", res.images)
    ctx.record("lighting_r", None if not math.isfinite(res.overall_r) else round(res.overall_r, 4))
    ctx.record("flagged_panoramas", res.flagged)
    ctx.record("failed_tasks", res.failures)
    if math.isfinite(res.overall_r) and abs(res.overall_r) > ctx.params.lighting_r_max:
        ctx.warn(f"report: lighting-bias check failed: r(L*, 1/depth) = {res.overall_r:.3f} "
                 f"> {ctx.params.lighting_r_max:g}")


STAGE = Stage(
    name="report",
    upstream=("validity",),
    outputs=(),
    params=ReportParams,
    version="1",
    run=run,
    scope="dataset",
    doc="static HTML QA report beside the store: run summary, per-building view grids, dataset checks",
)

