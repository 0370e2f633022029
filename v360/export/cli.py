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
import uuid
import warnings
from pathlib import Path

from v360.export import files as F
from v360.fileio import local_path
from v360.export.formats import FORMATS, INDEX, Format
from v360.export.jobs import PHASES, ExportJob, JobResult
from v360.export.parallel import ClusterStart, guided_batches, run_here, run_on_dask

HEIGHT_HINT = "rebuild the store with --set render.height={h} (width {w})"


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
    """Export the selected samples of `store` as `fmt_name` into `out`, in jobs of consecutive shards'
    views (jobs.py; parallel.guided_batches) run in this process (workers=0), on a local cluster of
    `workers` processes or on the dask `scheduler` (started while the export is planned). Returns a
    summary dict: selected, exported, unit, counts {written, skipped}, excluded [(unit, reason)],
    failed [(unit, reason)], unfinished, stale, damaged, jobs, seconds and cpu_seconds (wall and the
    job thread's CPU per phase, summed over jobs), job_process_cpu_s (the CPU of the processes
    running the jobs, while they ran), cluster_start_s (seconds from the cluster's start until the
    dask client was connected) and cluster_wait_s (of them, the seconds the export waited for it
    after planning); both None in this process. exr_compression: files.EXR_COMPRESSIONS (bench/export.py)."""
    fmt, full = _format_for(fmt_name, out, absolute_paths)
    ds = _open(store)
    _refuse_inside_store(ds.location, Path(full))
    run, job_store = uuid.uuid4().hex[:12], _job_store(ds)
    cluster = None
    if workers or scheduler:
        cluster = ClusterStart(workers, scheduler, quiet=not progress, warm=(run, job_store))
    try:
        units, excluded, left_out = _selection(ds, fmt, split, buildings, layout_valid)
        folder = F.ExportFolder(out, fmt.name, ds.location)
        tally = _Tally(folder, len(units), fmt, progress)
        try:
            client = cluster.client() if cluster else None
            slots = 1 if client is None else max(1, sum(client.nthreads().values()))
            jobs = _jobs(ds, fmt, units, folder, tally.failed, exr_compression, run, job_store, slots)
            tally.refused()
            if client is None:
                run_here(jobs, ds, tally.done)
            else:
                run_on_dask(jobs, client, folder, tally.done)
            _finish(fmt, folder, tally.records)
        finally:
            tally.close()
            folder.close()  # after an error: the journal keeps what was written, interrupted temps removed
    finally:
        if cluster is not None:
            cluster.close()
    return tally.summary(units, excluded, left_out, len(jobs), cluster)


def _format_for(fmt_name: str, out, absolute_paths: bool) -> tuple[Format, str]:
    """The format (with --absolute-paths applied) and --out's absolute path, refused where the format's
    loader would misread that path."""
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
    return fmt, full


def _open(store):
    from v360.reader import ReaderError, open_dataset

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # damaged buildings are reported with the left-out views
            return open_dataset(store)
    except ReaderError as e:
        raise F.ExportError(str(e)) from None


def _job_store(ds) -> str:
    """The store's location as every worker opens it (a local store: its absolute path)."""
    return str(Path(ds.location).resolve()) if local_path(ds.location) is not None else ds.location


def _selection(ds, fmt: Format, split, buildings, layout_valid) -> tuple[list, list, dict]:
    """(units, excluded, left_out): the units to export, the views left out for a missing camera, and
    the views not current in the store (_left_out); ExportError for a wrong height or an empty selection."""
    units, excluded = _units(ds, fmt, split, buildings, layout_valid)
    left_out = _left_out(ds, fmt, split, buildings)
    for name in sorted({u[0] for u in units}):
        meta = ds.building(name)
        if meta.height != fmt.height or meta.width != 2 * fmt.height:
            raise F.ExportError(f"store {ds.location}: building {name} was built at {meta.width}x{meta.height}; "
                                f"{fmt.name} needs {2 * fmt.height}x{fmt.height}: "
                                + HEIGHT_HINT.format(h=fmt.height, w=2 * fmt.height))
    if not units:
        raise F.ExportError(f"store {ds.location}: nothing to export as {fmt.name} with these filters"
                            + (f" ({len(excluded)} views incomplete)" if excluded else "")
                            + (f" ({len(left_out['unfinished'])} views not finished in the store)"
                               if left_out["unfinished"] else "")
                            + (f" ({len(left_out['stale'])} views stale)" if left_out["stale"] else "")
                            + (f" ({len(left_out['damaged'])} views damaged)" if left_out["damaged"] else ""))
    return units, excluded, left_out


def _finish(fmt: Format, folder, records: dict) -> None:
    """The format's files over every exported unit, the export's index, then the folder's marker."""
    finished = [records[i] for i in sorted(records)]
    if finished:
        for rel, data in fmt.finish_files(finished):
            folder.write(rel, data)
        index = "".join(json.dumps(r, sort_keys=True) + "\n" for r in finished)
        folder.write(INDEX, F.text(index))
    folder.finish()  # the marker lists every file of the export; the journals are folded into it


class _Tally:
    """What the export's jobs did, as they end (`done`), its progress bar, and the summary."""

    def __init__(self, folder, total: int, fmt: Format, progress: bool):
        self.folder, self.fmt = folder, fmt
        self.records: dict[int, dict] = {}
        self.excluded: list = []  # (index, label, reason)
        self.failed: list = []    # (index, label, reason)
        self.seconds, self.cpu_seconds = dict.fromkeys(PHASES, 0.0), dict.fromkeys(PHASES, 0.0)
        self.job_cpu = 0.0
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"v360-export {fmt.name}", unit="view" if fmt.per_view else "pano",
                            file=sys.stderr, disable=None)

    def refused(self) -> None:
        if self.bar is not None:
            self.bar.update(len(self.failed))  # units refused before any job (a file name another unit has)

    def done(self, job: ExportJob, result: JobResult | None, error: str | None) -> None:
        if result is None:  # the job did not run to its end: every unit not reported fails with its error
            for index, _unit, label in job.units:
                self.failed.append((index, label, error))
        else:
            self.folder.absorb(result.written, result.skipped)
            self.records.update(dict(result.records))
            self.excluded.extend(result.excluded)
            self.failed.extend(result.failed)
            for k in PHASES:
                self.seconds[k] += result.seconds[k]
                self.cpu_seconds[k] += result.cpu_seconds[k]
            self.job_cpu += result.process_cpu_s
        if self.bar is not None:
            self.bar.update(len(job.units))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def summary(self, units: list, excluded: list, left_out: dict, jobs: int, cluster) -> dict:
        return {"selected": len(units), "exported": len(self.records), "unit": "view" if self.fmt.per_view else "panorama",
                "counts": dict(self.folder.counts),
                "excluded": excluded + [(label, why) for _, label, why in sorted(self.excluded)],
                "failed": [(label, why) for _, label, why in sorted(self.failed)], "unfinished": left_out["unfinished"],
                "stale": left_out["stale"], "damaged": left_out["damaged"], "jobs": jobs,
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
                "cpu_seconds": {k: round(v, 3) for k, v in self.cpu_seconds.items()},
                "job_process_cpu_s": round(self.job_cpu, 3),
                "cluster_start_s": None if cluster is None else cluster.start_s,
                "cluster_wait_s": None if cluster is None else cluster.wait_s}


def _jobs(ds, fmt: Format, units, folder, failed: list, exr_compression, run: str, store: str, slots: int) -> list:
    """The export's jobs: runs of consecutive shards' units, in unit order (parallel.guided_batches for
    `slots` job slots). Every file name goes to the first unit that has it; a later unit with one of
    its names fails here, naming the first (e.g. one panorama uuid in two buildings), and is in no job."""
    owner: dict[str, str] = {}
    groups: dict[tuple, list] = {}
    for index, unit in enumerate(units):
        label = " ".join(str(p) for p in unit)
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
    shards = list(groups.values())
    jobs = []
    for n, (a, b) in enumerate(guided_batches([len(m) for m in shards], slots)):
        members = [m for shard in shards[a:b] for m in shard]
        owned = frozenset(rel for *_, names in members for rel in names if rel in folder.owned)
        jobs.append(ExportJob(store=store, fmt=fmt.name, out=str(folder.root.resolve()),
                              units=tuple((i, u, lab) for i, u, lab, _ in members), owned=owned,
                              part=folder.new_part(f"{n:06d}"), run=run, path_prefix=getattr(fmt, "path_prefix", ""),
                              exr_compression=exr_compression))
    return jobs


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
