"""`v360-build` (every stage for a list of buildings) and `v360-stage NAME` (one stage)."""
from __future__ import annotations

import argparse
import os
import sys
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from v360.errors import V360Error
from v360.fileio import local_path
from v360.framework.registry import DEFAULT_REGISTRY, load_registry
from v360.framework.stage import ConfigError
from v360.pipeline.cli.status import (print_metadata_damage, print_plan, print_stage_notes, print_status,
                                      print_unchecksummed, task_warnings)
from v360.pipeline.io.sweep import remove_interrupted_temps
from v360.pipeline.ownership import ReportFolder, check_location, claim_location, default_report_dir
from v360.pipeline.plan.buildings import BuildingEntry, inspect_buildings, parse_data_roots, read_building_list
from v360.pipeline.plan.config import resolve_config
from v360.pipeline.plan.plan import Action, build_plan, prepare_store
from v360.pipeline.run.connect import check_scheduler
from v360.pipeline.run.runner import execute_plan
from v360.pipeline.state.inputs import InputHashes
from v360.pipeline.store.lock import StoreLock
from v360.pipeline.store.store import Store, StoreError, check_writable

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class _NoStore:
    """Stands in for a store that does not exist yet (dry runs never create one)."""

    location = "(not created yet)"

    def read_marker(self, *a):
        return None

    def read_failure(self, *a):
        return None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="./out/360v.zarr", help="output zarr store: a path or fsspec URL "
                   "(default ./out/360v.zarr)")
    p.add_argument("--data-root", action="append", default=[], metavar="SOURCE=DIR",
                   help="where a source's buildings are (matterport3d, stanford2d3d; synthetic: a cache dir)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help="local dask worker processes (default: number of cores, at most 8; 0 = run in this process)")
    g.add_argument("--scheduler", default=None, metavar="ADDR", help="run on an existing dask scheduler, "
                   "e.g. tcp://10.0.0.5:8786")
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="TOML config overriding "
                   "the defaults (may repeat)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="override one parameter, e.g. --set render.samples=64")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N buildings of the list")
    p.add_argument("--keep-going", action="store_true", help="a failed building skips only its own downstream tasks")
    p.add_argument("--max-worker-deaths", type=int, default=3, metavar="N", help="submit a task again after its "
                   "dask worker died, up to N times, then fail it naming the workers lost (default 3)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and why each task would run")
    p.add_argument("--status", action="store_true", help="print done/stale/failed/pending per building and stage")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--verbose", action="store_true", help="with --status: also print the text of every warning")
    p.add_argument("--report", default=None, metavar="DIR", help="QA report folder (default: <store>.report beside "
                   "the store, e.g. out/360v.zarr.report)")
    p.add_argument("--registry", default=os.environ.get("V360_REGISTRY", DEFAULT_REGISTRY), help=argparse.SUPPRESS)


def build_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="v360-build", description="Build the 360V dataset: every stage for "
                                "every listed building, skipping what is already done.")
    p.add_argument("--buildings", default=None, metavar="LIST", help="file of <source>/<building_id> lines "
                   "(required, except with --verify)")
    p.add_argument("--verify", action="store_true", help="check every done task's shards against its marker "
                   "(missing, size, sha256, decoding), print what is damaged per building and mark it for the next "
                   "build; exit 1 when anything is damaged. Takes no lock")
    p.add_argument("--quick", action="store_true", help="with --verify: check presence and size only")
    _common(p)
    args = p.parse_args(argv)
    if args.quick and not args.verify:
        p.error("--quick goes with --verify")
    if args.verify:
        return _verify(args)
    if not args.buildings:
        p.error("the following arguments are required: --buildings")
    return _main(args, stage=None)


def _verify(args) -> int:
    from v360.pipeline.store.verify import verify_store

    try:
        with _sigterm_unwinds():
            registry = load_registry(args.registry)
            rc = EXIT_FAILED if verify_store(args.out, quick=args.quick, registry=registry) else EXIT_OK
            sys.stdout.flush()
        return rc
    except _Terminated:
        _err("terminated (SIGTERM) during --verify; the damage it marked stays marked, run it again to check the rest")
        return 143
    except KeyboardInterrupt:
        _err("interrupted during --verify; the damage it marked stays marked, run it again to check the rest")
        return 130
    except V360Error as e:
        _err(str(e))
        return e.exit_code
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_FAILED


def stage_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="v360-stage", description="Run one stage (its upstream must be done).")
    p.add_argument("name", help="stage name")
    p.add_argument("--buildings", default=None, metavar="LIST", help="file of <source>/<building_id> lines "
                   "(default: every building in the store)")
    p.add_argument("--rerun", action="store_true", help="recompute even where done (downstream becomes stale)")
    p.add_argument("--downstream", action="store_true", help="also run the stages downstream of it now")
    _common(p)
    args = p.parse_args(argv)
    return _main(args, stage=args.name)


class _Refused:
    """A building v360-stage --keep-going refuses because its upstream is not done (as a summary failure)."""

    def __init__(self, name: str, error: str):
        self.name, self.error = name, error


def _err(msg: str) -> None:
    print(f"v360: error: {msg}", file=sys.stderr, flush=True)


class _Terminated(BaseException):
    """SIGTERM arrived: unwind like Ctrl-C (locks released, render temp folders removed at exit)."""


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise _Terminated()


@contextmanager
def _sigterm_unwinds():
    """Within it (on the main thread, where SIGTERM is not handled already) SIGTERM raises _Terminated."""
    import signal
    import threading

    previous = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(args, stage: str | None) -> int:
    args.held_lock = None  # the store's build lock, held from before prepare_store to the end of the run
    try:
        with _sigterm_unwinds():
            rc = _run(args, stage)
            sys.stdout.flush()  # here, not at interpreter exit: a reader that left (| head) is handled below
        return rc
    except _Terminated:
        _err("terminated (SIGTERM); finished tasks are kept, run the same command again to resume")
        return 143
    except V360Error as e:  # every v360 error names what is wrong; the class gives the exit status
        _err(str(e))
        return e.exit_code
    except KeyboardInterrupt:
        _err("interrupted; finished tasks are kept, run the same command again to resume")
        return 130
    except BrokenPipeError:  # e.g. `--status | head -1`: the reader of our output left; not an error of ours
        _quiet_stdout()
        return EXIT_FAILED
    finally:
        if args.held_lock is not None:
            args.held_lock.release()


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush raises no second BrokenPipeError."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _save_hashes(hashes) -> None:
    """Keep the input hashes for the next run; a cache that cannot be written only costs a rehash."""
    try:
        hashes.save()
    except OSError as e:
        print(f"v360: note: the input hash cache was not updated ({e}); the next run hashes those files again",
              file=sys.stderr, flush=True)


def _report_dir(args) -> str:
    if args.report:
        return str(Path(args.report).resolve())
    return str(default_report_dir(args.out))  # <store>.report: one per store


def _run(args, stage: str | None) -> int:
    """One build or stage run: check the arguments, claim and lock the store, inspect the buildings,
    plan, then print (--status, --dry-run) or execute."""
    registry, config, target, data_roots, entries = _check_arguments(args, stage)
    read_only = args.dry_run or args.status
    if args.scheduler and not read_only:
        check_scheduler(args.scheduler)  # before the store is touched
    if stage is not None and registry.get(stage).upstream and not target.exists:
        read_only = True  # nothing upstream can be done in a store that does not exist: never create it
    if read_only:
        store = Store(target.out, create=False) if target.exists else _NoStore()
    else:
        store = _claim_and_lock(args, registry, stage, target)
    infos, bad = _inspect(args, store, entries, data_roots, registry, config, read_only)
    if bad and not args.keep_going and not read_only:
        _err(f"{len(bad)} building(s) cannot be read; nothing was rendered (use --keep-going to build the rest)")
        return EXIT_FAILED
    plan, selected = _plan(args, stage, store, target, registry, config, infos, data_roots, read_only)
    if args.status:
        print_status(plan, registry, verbose=args.verbose)
        print_metadata_damage(store, registry, infos, registry.dims(config.params), config.pipeline.views_per_shard)
        print_unchecksummed(store, infos, plan)
        return EXIT_OK
    if args.dry_run:
        print_plan(plan, selected)
        print_stage_notes(plan, registry, args.preflight)
        if infos and len(bad) == len(infos):
            _err(f"none of the {len(infos)} building(s) can be read; a build would render nothing")
            return EXIT_FAILED
        return EXIT_OK
    if stage is not None:
        refused = _refuse_blocked(args, stage, plan, read_only)
        if refused is None:
            return EXIT_FAILED
        bad = bad + refused
    return _execute(args, plan, infos, bad, target.out, store)


class _Target:
    """Where the store is: `out` as given, its resolved local path (None for a URL), whether it exists."""

    def __init__(self, out: str):
        self.out = out
        path = local_path(out)
        self.local = path is not None
        self.path = path.resolve() if path is not None else None
        self.exists = self.path.exists() if self.local else True
        self.location = str(self.path) if self.local else out  # what ownership and the lock are asked about


def _check_arguments(args, stage: str | None):
    """Everything decided before the store is touched: registry, config, pre-flight checks, data roots,
    the building entries; a bad argument is a ConfigError (status 2)."""
    registry = load_registry(args.registry)
    config = resolve_config(registry, args.config, args.set)
    if stage is not None:
        registry.get(stage)  # unknown stage: error listing the known ones
    args.preflight = _preflight(registry, config, stage, args)  # before any store work
    data_roots = parse_data_roots(args.data_root, registry.sources)
    target = _Target(args.out)
    if args.workers is not None and args.workers < 0:
        raise ConfigError("--workers must be >= 0")
    if args.max_worker_deaths < 0:
        raise ConfigError("--max-worker-deaths must be >= 0")

    # Buildings: from the list, or (v360-stage without --buildings) from the store.
    if args.buildings:
        entries = read_building_list(args.buildings, registry.sources, keep_going=args.keep_going)
    else:
        if not target.exists:
            raise StoreError(f"store {target.out}: does not exist; pass --buildings or run v360-build first")
        entries = [BuildingEntry(s, b, 0) for s, b in Store(target.out, create=False).buildings()]
        if not entries:
            raise StoreError(f"store {target.out}: holds no buildings")
    if args.limit is not None:
        if args.limit < 1:
            raise ConfigError("--limit must be >= 1")
        entries = entries[: args.limit]
    for src in sorted({e.source for e in entries if not e.error}):
        if src == "synthetic":
            continue
        root = data_roots.get(src)
        if root is None:
            raise ConfigError(f"buildings of source {src!r} are listed but no --data-root {src}=DIR was given")
        if not Path(root).is_dir():
            raise ConfigError(f"--data-root {src}={root}: {root} is not a directory")
    return registry, config, target, data_roots, entries


def _claim_and_lock(args, registry, stage: str | None, target: _Target) -> Store:
    """Check the location is v360's own (the report folder too, where it will be written), claim it,
    take the build lock (held until _main returns) and sweep what an interrupted run left."""
    location = target.location
    stages = _stages_to_run(registry, stage, args)
    if any(registry.get(s).per_dataset for s in stages):  # the report will be written
        ReportFolder(_report_dir(args), location).check()  # a folder with a user's files: refused up front
    check_location(location)  # before any write, the probe included (OwnershipError: rc 2)
    check_writable(location)
    claim_location(location)  # the lock lives in the store's own state folder
    args.held_lock = StoreLock(location).acquire()  # refuses at once if another run holds it
    if target.local:  # only under the lock: no other run is writing these temp files
        n_removed = remove_interrupted_temps(target.path)
        if n_removed and not args.quiet:
            print(f"[v360] removed {n_removed} temp file(s) left by an interrupted run", file=sys.stderr,
                  flush=True)
    return Store(target.out, create=True)


def _inspect(args, store, entries, data_roots, registry, config, read_only: bool):
    """Read every listed building (input hashes cached in the store); returns (infos, the unreadable)."""
    hashes = InputHashes(getattr(store, "files", None))  # the store's cache of input file hashes
    infos = inspect_buildings(entries, data_roots, config.pipeline.views_per_shard, sources=registry.sources,
                              hashes=hashes)
    if not read_only:
        _save_hashes(hashes)
    bad = [i for i in infos if i.error]
    for i in bad:
        _err(f"{i.name}: {i.error}")
    return infos, bad


def _plan(args, stage: str | None, store, target: _Target, registry, config, infos, data_roots, read_only: bool):
    """Lay out the store's arrays (not in a read-only run) and plan every task; returns (plan, the stages
    selected: None for all)."""
    views_per_shard = config.pipeline.views_per_shard
    dims = registry.dims(config.params)
    if not read_only:
        prepare_store(store, registry, infos, dims, views_per_shard)
    selected = None
    force: set[str] = set()
    if stage is not None:
        selected = [stage] + (registry.downstream(stage) if args.downstream else [])
        if args.rerun:
            force = {stage}
    plan = build_plan(registry, config, infos, store, target.out if not target.local else str(target.path),
                      args.registry, stages=selected, force=force, report_dir=_report_dir(args),
                      data_roots=data_roots)
    return plan, selected


def _refuse_blocked(args, stage: str, plan, read_only: bool):
    """v360-stage: tasks whose upstream is not done. None: the run fails; else the buildings refused
    (--keep-going: only those lacking their upstream are refused, the others run)."""
    blocked = [t for t in plan.blocked() if t.spec.stage == stage]
    if not blocked:
        return []
    for t in blocked[:10]:
        _err(f"{t.id}: {t.reason}")
    _err(f"stage {stage!r} cannot run: its upstream is not done for {len(blocked)} task(s); "
         f"run v360-build (or v360-stage for the upstream stages) first")
    lacking = {t.building for t in blocked}
    if not args.keep_going or read_only or all(t.building in lacking for t in plan.to_run()):
        return None
    return [_Refused(b, f"stage {stage!r}: upstream not done") for b in sorted(lacking)]


def _execute(args, plan, infos, bad, out: str, store) -> int:
    """Run what the plan says to run, then print the summary."""
    to_run = plan.to_run()
    if not args.quiet:
        n_done = sum(1 for t in plan.tasks.values() if t.action == Action.DONE)
        print(f"[v360] {len(infos) - len(bad)} building(s), {len(plan.tasks)} tasks: {len(to_run)} to run, "
              f"{n_done} already done", file=sys.stderr, flush=True)
    workers = args.workers if args.workers is not None else max(1, min(os.cpu_count() or 1, 8))
    result = execute_plan(plan, workers=workers, scheduler=args.scheduler, keep_going=args.keep_going,
                          quiet=args.quiet, max_worker_deaths=args.max_worker_deaths)
    if result.markers:  # object stores: the next plan or --status finds them in the building index,
        # or (where none was written) the cache
        from v360.pipeline.state.state import marker_rel, parse_task_id
        from v360.pipeline.store.marker_cache import marker_prefix, remember_markers

        texts = {marker_rel(*parse_task_id(t)): text for t, text in result.markers.items()}
        try:
            remember_markers(store.files, {r: t for r, t in texts.items() if marker_prefix(r) not in result.indexed})
        except Exception:  # noqa: BLE001 - the cache is a hint: a build that ran is not failed by it
            pass
    return _summary(plan, result, bad, args, out, store)


def _preflight(registry, config, stage: str | None, args) -> dict:
    """Each stage that will run checks this machine once, before any store work (Stage.preflight:
    the render checks render.device), and says its notes once; a ConfigError is status 2. Skipped
    with --status (nothing runs). {stage: what its check found}, for its describe_plan."""
    if args.status:
        return {}
    found = {}
    for name in _stages_to_run(registry, stage, args):
        s = registry.get(name)
        checked = s.preflight(config.params.get(name), bool(args.scheduler)) if s.preflight else None
        if checked is None:
            continue
        for note in checked.notes:
            print(f"v360: note: {note}", file=sys.stderr, flush=True)
        found[name] = checked.result
    return found


def _stages_to_run(registry, stage: str | None, args) -> list[str]:
    """The stages a run covers: all, or `stage` (with its downstream under --downstream)."""
    return registry.names if stage is None else [stage] + (registry.downstream(stage) if args.downstream else [])


def _summary(plan, result, bad, args, out, store) -> int:
    stream = sys.stderr
    by_stage = defaultdict(Counter)
    for tid in result.succeeded:
        by_stage[plan.tasks[tid].spec.stage]["done"] += 1
    for tid in result.failed:
        by_stage[plan.tasks[tid].spec.stage]["failed"] += 1
    for tid in result.skipped:
        by_stage[plan.tasks[tid].spec.stage]["skipped"] += 1
    if not args.quiet or result.failed or bad:
        print(f"[v360] finished in {result.seconds:.1f} s", file=stream)
        for name, c in by_stage.items():
            print(f"  {name:16s} " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())), file=stream)
    failures = [(i.name, "(inspect)", i.error) for i in bad]
    failures += [(plan.tasks[t].building or "-", plan.tasks[t].spec.stage, e) for t, e in result.failed.items()]
    if failures:
        print(f"[v360] {len(failures)} failure(s):", file=stream)
        for b, s, e in failures:
            print(f"  FAILED {b} [{s}]: {e}", file=stream)
    if result.lost_workers:  # worker death: their tasks ran again elsewhere (up to --max-worker-deaths times)
        print(f"[v360] {len(result.lost_workers)} worker(s) lost during the run "
              f"({', '.join(result.lost_workers)}); {len(result.retried)} task(s) retried on other workers"
              + (f": {', '.join(result.retried)}" if result.retried else ""), file=stream)
    skipped = [t for t in result.skipped]
    if skipped and not args.quiet:
        print(f"[v360] {len(skipped)} task(s) skipped because of failures", file=stream)
    warned = Counter()
    ran = [plan.tasks[tid] for tid in result.succeeded]

    def read(t):  # what a task of this run recorded (its marker, written last)
        return store.read_marker(t.spec.stage, t.spec.source, t.spec.building_id, t.spec.shard)

    with ThreadPoolExecutor(max_workers=16) as pool:  # one small read per task; object stores answer slowly
        for t, marker in zip(ran, pool.map(read, ran)):
            n = len(task_warnings(marker))
            if n:
                warned[f"{t.building or '(dataset)'} [{t.spec.stage}]"] += n
    if warned and not args.quiet:
        shown = ", ".join(f"{k} {v}" for k, v in sorted(warned.items())[:5]) + (", ..." if len(warned) > 5 else "")
        print(f"[v360] {sum(warned.values())} warning(s): {shown}; --status --verbose lists them", file=stream)
    if not args.quiet:
        print(f"[v360] store: {out}", file=stream)
        index = os.path.join(_report_dir(args), "index.html")
        report_tasks = [t for t in plan.tasks.values() if t.spec.per_dataset]
        written = all(t.id in result.succeeded or t.action == Action.DONE for t in report_tasks)
        if report_tasks and written and os.path.exists(index):  # never name a report that was not written
            print(f"[v360] QA report: {index}", file=stream)
    stream.flush()
    return EXIT_OK if (result.ok and not bad) else EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(build_main())
