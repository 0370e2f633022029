"""`v360-export` command line: select samples through v360.reader, write them in one format.

Exit status: 0 when every selected unit was exported (units the format excludes by rule, e.g.
HorizonNet's non-Manhattan or not layout_usable views, are listed but are not failures); 1 when
some unit failed or some view of the selected buildings is not finished, stale or damaged in the
store (the current ones are still exported);
2 when nothing could be exported (bad arguments, unreadable store, refused folder, wrong height,
empty selection).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
import warnings
from pathlib import Path

from v360.export import files as F
from v360.fileio import local_path
from v360.export.formats import FORMATS, INDEX, Format
from v360.export.jobs import PHASES, ExportJob, JobResult, run_job, use_dataset
from v360.layout.corners import CornerError

HEIGHT_HINT = "rebuild the store with --set render.height={h} (width {w})"
MAX_JOB_ATTEMPTS = 3  # a job whose worker died is submitted again, up to this many attempts in all


def default_workers() -> int:
    """The default of --workers, as v360-build's: the number of cores, at most 8."""
    return max(1, min(os.cpu_count() or 1, 8))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v360-export", description="Export a built v360 store to the file layout of "
                                "3D60, Pano3D or HorizonNet (see docs/conventions.md, 'Export').")
    p.add_argument("--store", required=True, help="the v360 store (path or URL), as built by v360-build")
    p.add_argument("--format", required=True, choices=sorted(FORMATS), help="target layout")
    p.add_argument("--out", required=True, help="export folder: created, or an empty or earlier v360-export folder")
    p.add_argument("--split", help="only buildings of this split (train, val, test, demo, unknown)")
    p.add_argument("--buildings", nargs="+", metavar="SOURCE/ID", help="only these buildings")
    p.add_argument("--layout-valid", action="store_true", help="only panoramas with layout_usable "
                   "(always on for horizonnet)")
    p.add_argument("--absolute-paths", action="store_true", help="3d60: absolute paths in the split files "
                   "(default: relative to the export folder)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, help="local dask worker processes (default: number of "
                   "cores, at most 8; 0 = export in this process)")
    g.add_argument("--scheduler", default=None, metavar="ADDR", help="export on an existing dask scheduler, e.g. "
                   "tcp://10.0.0.5:8786 (every worker must see --out at the same path, and the store)")
    return p


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt("SIGTERM")  # unwinds like Ctrl-C: the export folder's journal is closed, temps removed


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    args = _parser().parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        if args.workers is not None and args.workers < 0:
            raise F.ExportError("--workers must be >= 0")
        if args.scheduler:
            from v360.errors import ConfigError
            from v360.pipeline.run.connect import check_scheduler

            try:
                check_scheduler(args.scheduler)  # before the folder is touched
            except ConfigError as e:
                raise F.ExportError(str(e)) from None
        workers = args.workers if args.workers is not None else default_workers()
        summary = export(args.store, args.format, args.out, split=args.split, buildings=args.buildings,
                         layout_valid=args.layout_valid, progress=not args.no_progress,
                         absolute_paths=args.absolute_paths, workers=workers, scheduler=args.scheduler)
    except F.ExportError as e:
        print(f"v360-export: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        term = e.args == ("SIGTERM",)
        print(f"v360-export: {'terminated (SIGTERM)' if term else 'interrupted'}; the files written so far are kept, "
              "run the same command again to finish the export", file=sys.stderr)
        return 143 if term else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    for unit, reason in summary["excluded"]:
        print(f"v360-export: excluded {unit}: {reason}", file=sys.stderr)
    for unit, reason in summary["failed"]:
        print(f"v360-export: FAILED {unit}: {reason}", file=sys.stderr)
    if summary["unfinished"]:
        print(f"v360-export: NOT EXPORTED: {len(summary['unfinished'])} views are not finished in the store "
              f"(run v360-build to finish them): {', '.join(summary['unfinished'][:10])}"
              + (" ..." if len(summary["unfinished"]) > 10 else ""), file=sys.stderr)
    for kind, hint in (("stale", "their stages consumed results recomputed since; run v360-build to update them"),
                       ("damaged", "run v360-build --verify, then v360-build to repair them")):
        views = summary[kind]
        if views:
            print(f"v360-export: NOT EXPORTED: {len(views)} views are {kind} ({hint}): {'; '.join(views[:5])}"
                  + (" ..." if len(views) > 5 else ""), file=sys.stderr)
    c = summary["counts"]
    print(f"v360-export: {summary['exported']} of {summary['selected']} {summary['unit']}s exported as {args.format} "
          f"to {args.out} ({c['written']} files written, {c['skipped']} unchanged); "
          f"{len(summary['excluded'])} excluded, {len(summary['failed'])} failed, "
          f"{len(summary['unfinished'])} not finished in the store, {len(summary['stale'])} stale, "
          f"{len(summary['damaged'])} damaged")
    return 1 if summary["failed"] or summary["unfinished"] or summary["stale"] or summary["damaged"] else 0


def _units(ds, fmt: Format, split, buildings, layout_valid) -> tuple[list, list]:
    """Selected units and (unit, reason) of views left out because a camera is missing."""
    from v360.reader import ReaderError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # left-out views are reported by _left_out
            idx = ds.index(split=split, buildings=buildings, layout_valid=layout_valid or fmt.layout_only,
                           cameras=fmt.cameras, arrays=list(fmt.arrays))
    except ReaderError as e:
        raise F.ExportError(str(e)) from None
    if not fmt.per_view:
        return [(b, v, ds.building(b).cameras[c]) for b, v, c in idx], []
    got: dict = {}
    for b, v, c in idx:
        got.setdefault((b, v), set()).add(ds.building(b).cameras[c])
    units, left = [], []
    for key, cams in got.items():
        missing = [c for c in fmt.cameras if c not in cams]
        if missing:
            left.append((f"{key[0]} view {key[1]}", f"camera(s) {', '.join(missing)} not selected "
                                                       "(not layout_usable or not built)"))
        else:
            units.append(key)
    return units, left


def _left_out(ds, fmt: Format, split, buildings) -> dict[str, list[str]]:
    """Views of the selected buildings that cannot be exported, by why: "unfinished" (a stage has not
    run), "stale" (a stage consumed upstream results recomputed since) and "damaged" (data its
    marker vouches for is missing or changed); the reader judges them (state.py)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported by the caller
        ds.index(split=split, buildings=buildings, cameras=fmt.cameras, arrays=list(fmt.arrays))
    out = {}
    for kind in ("unfinished", "stale", "damaged"):
        seen = dict.fromkeys(f"{b}" + (f" view {v}" if v is not None else "") + (f" ({why})" if kind != "unfinished" else "")
                             for b, v, why in ds.skipped[kind])
        out[kind] = list(seen)
    return out


def _refuse_inside_store(location: str, out: Path) -> None:
    """--out must not be inside the store or its report folder (v360-build owns those)."""
    from v360.pipeline.ownership import default_report_dir

    local = local_path(location)
    if local is None:
        return
    store = local.resolve()
    for what, folder in (("store", store), ("report folder", Path(default_report_dir(str(store))).resolve())):
        if out == folder or folder in out.parents:
            raise F.ExportError(f"--out {out}: is inside the {what} {folder}, which v360-build owns; "
                                "choose a folder outside it")


def export(store, fmt_name: str, out, *, split=None, buildings=None, layout_valid=False, progress=True,
           absolute_paths=False, workers: int = 0, scheduler: str | None = None,
           exr_compression: str | None = None) -> dict:
    """Export the selected samples of `store` as `fmt_name` into `out`, in jobs of one shard's views
    (jobs.py) run in this process (workers=0), on a local cluster of `workers` processes or on the
    dask `scheduler`. Returns a summary dict: selected, exported, unit, counts {written, skipped},
    excluded [(unit, reason)], failed [(unit, reason)], unfinished, stale, damaged, jobs, seconds and
    cpu_seconds (wall and the job thread's CPU per phase, summed over jobs), job_process_cpu_s (the
    CPU of the processes running the jobs, while they ran), cluster_start_s (seconds until the dask
    client was connected; None in this process). exr_compression: files.EXR_COMPRESSIONS (bench/export.py)."""
    from v360.reader import ReaderError, open_dataset

    fmt = FORMATS[fmt_name]
    full = str(Path(out).resolve())
    if absolute_paths:
        if fmt_name != "3d60":
            raise F.ExportError("--absolute-paths applies to --format 3d60 only")
        fmt = fmt.with_absolute_paths(full)
    for word in fmt.forbidden_in_out:
        if word in full:
            raise F.ExportError(f"{full}: the {fmt.name} loader replaces {word!r} in whole paths, and this "
                                f"folder's path contains it; choose another --out")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # damaged buildings are reported with the left-out views
            ds = open_dataset(store)
    except ReaderError as e:
        raise F.ExportError(str(e)) from None
    _refuse_inside_store(ds.location, Path(full))
    units, excluded = _units(ds, fmt, split, buildings, layout_valid)
    left_out = _left_out(ds, fmt, split, buildings)
    unfinished = left_out["unfinished"]
    for name in sorted({u[0] for u in units}):
        meta = ds.building(name)
        if meta.height != fmt.height or meta.width != 2 * fmt.height:
            raise F.ExportError(f"store {ds.location}: building {name} was built at {meta.width}x{meta.height}; "
                                f"{fmt.name} needs {2 * fmt.height}x{fmt.height}: "
                                + HEIGHT_HINT.format(h=fmt.height, w=2 * fmt.height))
    if not units:
        raise F.ExportError(f"store {ds.location}: nothing to export as {fmt.name} with these filters"
                            + (f" ({len(excluded)} views incomplete)" if excluded else "")
                            + (f" ({len(unfinished)} views not finished in the store)" if unfinished else "")
                            + (f" ({len(left_out['stale'])} views stale)" if left_out["stale"] else "")
                            + (f" ({len(left_out['damaged'])} views damaged)" if left_out["damaged"] else ""))
    folder = F.ExportFolder(out, fmt.name, ds.location)
    labels = [" ".join(str(p) for p in unit) for unit in units]
    failed: list = []  # (index, label, reason)
    jobs = _jobs(ds, fmt, units, labels, folder, failed, full, exr_compression,
                 local_path(ds.location) is not None)
    records: dict[int, dict] = {}
    excluded_now: list = []
    seconds, cpu_seconds = dict.fromkeys(PHASES, 0.0), dict.fromkeys(PHASES, 0.0)
    job_cpu = [0.0]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(units), desc=f"v360-export {fmt.name}", unit="view" if fmt.per_view else "pano",
                   file=sys.stderr, disable=None)
        bar.update(len(failed))  # units refused before any job (a file name another unit has)

    def done(job: ExportJob, result: JobResult | None, error: str | None) -> None:
        if result is None:  # the job did not run to its end: every unit not reported fails with its error
            folder.absorb(job.part, [], [])
            for index, _unit, label in job.units:
                failed.append((index, label, error))
        else:
            folder.absorb(result.part, result.written, result.skipped)
            records.update(dict(result.records))
            excluded_now.extend(result.excluded)
            failed.extend(result.failed)
            for k in PHASES:
                seconds[k] += result.seconds[k]
                cpu_seconds[k] += result.cpu_seconds[k]
            job_cpu[0] += result.process_cpu_s
        if bar is not None:
            bar.update(len(job.units))

    try:
        if workers == 0 and not scheduler:
            cluster_start_s = None  # no cluster: the jobs run in this process
            _run_here(jobs, ds, done)
        else:
            cluster_start_s = _run_on_dask(jobs, workers, scheduler, folder, done, quiet=not progress)
        finished = [records[i] for i in sorted(records)]
        if finished:
            for rel, data in fmt.finish_files(finished):
                folder.write(rel, data)
            index = "".join(json.dumps(r, sort_keys=True) + "\n" for r in finished)
            folder.write(INDEX, F.text(index))
        folder.finish()  # the marker lists every file of the export; the journals are folded into it
    finally:
        if bar is not None:
            bar.close()
        folder.close()  # after an error: the journal keeps what was written, interrupted temps removed
    excluded += [(label, why) for _, label, why in sorted(excluded_now)]
    return {"selected": len(units), "exported": len(records), "unit": "view" if fmt.per_view else "panorama",
            "counts": dict(folder.counts), "excluded": excluded,
            "failed": [(label, why) for _, label, why in sorted(failed)], "unfinished": unfinished,
            "stale": left_out["stale"], "damaged": left_out["damaged"], "jobs": len(jobs),
            "seconds": {k: round(v, 3) for k, v in seconds.items()},
            "cpu_seconds": {k: round(v, 3) for k, v in cpu_seconds.items()}, "job_process_cpu_s": round(job_cpu[0], 3),
            "cluster_start_s": cluster_start_s}


def _run_here(jobs: list, ds, done) -> None:
    """Every job in this process, in order, reading through the export's open dataset `ds`."""
    from v360.reader import ReaderError

    if jobs:
        use_dataset(jobs[0].run, jobs[0].store, ds)
    for job in jobs:
        try:
            done(job, run_job(job), None)
        except (F.ExportError, ReaderError, OSError, ValueError) as e:
            done(job, None, f"{type(e).__name__}: {e}")


def _jobs(ds, fmt: Format, units, labels, folder, failed: list, out: str, exr_compression, local: bool) -> list:
    """The export's jobs: the units of one shard of one building each, in unit order. Every file name
    goes to the first unit that has it; a later unit with one of its names fails here, naming the
    first (e.g. one panorama uuid in two buildings), and is in no job."""
    store = str(Path(ds.location).resolve()) if local else ds.location  # the same for every worker
    run = uuid.uuid4().hex[:12]
    owner: dict[str, str] = {}
    groups: dict[tuple, list] = {}
    for index, (unit, label) in enumerate(zip(units, labels)):
        meta = ds.building(unit[0])
        names = fmt.unit_names(meta, unit)
        clash = [rel for rel in names if owner.get(rel, label) != label]
        if clash:
            failed.append((index, label, f"ExportError: {folder.root / clash[0]}: also the name of "
                                         f"{owner[clash[0]]}; not overwriting it"))
            continue
        for rel in names:
            owner[rel] = label
        key = (unit[0], int(unit[1]) // max(1, meta.views_per_shard))
        groups.setdefault(key, []).append((index, unit, label, names))
    jobs = []
    for n, ((name, shard), members) in enumerate(groups.items()):
        owned = frozenset(rel for *_, names in members for rel in names if rel in folder.owned)
        tag = f"{n:06d}"
        jobs.append(ExportJob(store=store, fmt=fmt.name, out=str(folder.root.resolve()),
                              units=tuple((i, u, lab) for i, u, lab, _ in members), owned=owned,
                              part=folder.new_part(tag), run=run, path_prefix=getattr(fmt, "path_prefix", ""),
                              exr_compression=exr_compression))
    return jobs


def _run_on_dask(jobs: list, workers: int, scheduler: str | None, folder, done, quiet: bool) -> float:
    """Run the jobs on a local cluster of `workers` processes or on `scheduler` (runner.dask_client, as
    v360-build does); `done(job, result, error)` as each ends. A job whose worker died is submitted
    again (a new part journal) up to MAX_JOB_ATTEMPTS attempts. Returns the seconds until the client
    was connected (the local cluster's start)."""
    from dataclasses import replace

    from distributed import KilledWorker, as_completed

    from v360.pipeline.run.runner import dask_client

    import dask

    t_start = time.perf_counter()
    # the workers' statistical profiler samples every thread's stack every 10 ms: CPU the jobs need
    # (runner.dask_client also starts local workers without dask's MALLOC_TRIM_THRESHOLD_)
    with dask.config.set({"distributed.worker.profile.enabled": False}), \
            dask_client(max(1, workers), scheduler, quiet=quiet) as client:
        cluster_start_s = round(time.perf_counter() - t_start, 3)
        attempts: dict[str, int] = {}
        job_of: dict[str, ExportJob] = {}
        futures = as_completed([], with_results=False)

        def submit(job: ExportJob) -> None:
            fut = client.submit(run_job, job, pure=False, retries=0, key=f"v360-export-{job.run}-{job.part.replace('/', '_')}")
            job_of[fut.key] = job
            futures.add(fut)

        for job in jobs:
            attempts[job.units[0][2]] = 1
            submit(job)
        for fut in futures:
            job = job_of.pop(fut.key)
            if fut.status == "finished":
                result = fut.result()
                fut.release()
                done(job, result, None)
                continue
            try:
                exc = fut.exception()
            except Exception as e:  # noqa: BLE001 - cancelled, lost
                exc = e
            fut.release()
            first = job.units[0][2]
            if isinstance(exc, KilledWorker) and attempts[first] < MAX_JOB_ATTEMPTS:
                attempts[first] += 1
                folder.fold_part(job.part)  # what the dead attempt wrote stays v360's
                # the new attempt finds the files the dead one wrote holding the same bytes: skipped
                submit(replace(job, part=folder.new_part(job.part.rsplit("/", 1)[-1].split("-", 1)[0])))
                continue
            why = "worker died" if isinstance(exc, KilledWorker) else ""
            done(job, None, f"{type(exc).__name__}: {exc}" + (f" ({why} {attempts[first]} times)" if why else ""))
    return cluster_start_s


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
