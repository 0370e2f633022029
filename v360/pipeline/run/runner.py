"""Executing a plan on dask.distributed (a local cluster of worker processes, or an existing one),
or in this process (--workers 0).

What to run when is `schedule.Schedule`'s (readiness, chains, placement, retries, keep-going); the
loops here only turn futures (or calls) into its events and its instructions into dask calls. A
task is submitted once every upstream task it needs has succeeded, so a failure skips only that
building's downstream tasks (with --keep-going) and nothing is ever computed from a stale input.
All state is in the store; the driver only tracks the current run.
"""
from __future__ import annotations

import logging
import os
import re
import sys
import time
import uuid
from contextlib import contextmanager

from v360.fileio import local_path
from v360.pipeline.plan.plan import Plan
from v360.pipeline.run.placement import building_placement
from v360.pipeline.run.progress import Progress
from v360.pipeline.run.resources import check_resources, resources_needed
from v360.pipeline.run.schedule import (Cancel, ChainFinished, Resubmit, RunResult, Schedule, Submit,  # noqa: F401
                                        SubmitChain, TaskErred, TaskFinished, Tally, WorkerLost)
from v360.pipeline.run.tasks import execute_chain, execute_task


def local_worker_environment(workers: int) -> None:
    """The thread counts a local cluster's workers inherit (unless already set): each of `workers`
    gets an equal share of the cores. Called by dask_client; a caller starting it in another thread
    calls it first, in its own (the environment is not safe to change beside other threads)."""
    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    # Blender (in render subprocesses) and numpy read this to size their thread pools.
    os.environ.setdefault("V360_THREADS_PER_WORKER", str(threads))
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))


@contextmanager
def dask_client(workers: int, scheduler: str | None, quiet: bool = False, resources: dict | None = None):
    """A dask Client: connected to `scheduler`, or on a new loopback-only LocalCluster whose
    workers each offer `resources` (the ones this run's tasks ask for: all on this machine)."""
    from distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        try:
            if not quiet:
                print(f"[v360] using dask scheduler {scheduler} (dashboard: {client.dashboard_link})",
                      file=sys.stderr, flush=True)
            yield client
        finally:
            client.close()
        return
    local_worker_environment(workers)
    import dask

    # Every worker death reaches the driver at once as KilledWorker, which counts it against the
    # task's --max-worker-deaths and submits the task again (the scheduler's own count would stay silent).
    # dask's nanny would start the workers with MALLOC_TRIM_THRESHOLD_, which turns off glibc's adaptive
    # mmap threshold: each numpy temporary over 128 kB becomes a fresh mmap with zeroed page faults
    # (1.4-2x the CPU of the same build tasks or export jobs: bench/README.md, "bench/export.py").
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", resources=resources or None,
                               # v360 reports every failure itself, in one line: no "Compute Failed" block
                               silence_logs=logging.CRITICAL, preload=["v360.pipeline.run.worker_setup"])
    client = Client(cluster)
    try:
        if not quiet:
            print(f"[v360] local dask cluster: {workers} worker process(es) on 127.0.0.1; "
                  f"dashboard {client.dashboard_link}", file=sys.stderr, flush=True)
        yield client
    finally:
        client.close()
        cluster.close()


def execute_plan(plan: Plan, *, workers: int = 1, scheduler: str | None = None, keep_going: bool = False,
                 quiet: bool = False, max_worker_deaths: int = 3, affinity: bool = True,
                 fuse: bool = True) -> RunResult:
    """Run every task of the plan whose action is "run". workers=0 runs them in this process.

    max_worker_deaths: how many times a task whose worker died is submitted again before it fails.
    affinity: send each building's scene-holding tasks (its renders) to one worker (see
    `building_placement`). fuse: on dask, run each shard's ready post-render tasks as one dask task
    (`shard_chain`; they stay tasks of their own: markers, failures, skips, progress)."""
    todo = {t.id: t for t in plan.to_run()}
    result = RunResult()
    if not todo:
        return result
    start = time.time()
    slots = 1 if (workers == 0 and not scheduler) else max(1, workers)
    progress = Progress(len(todo), quiet=quiet, stages=[t.spec.stage for t in todo.values()], slots=slots)
    try:
        if workers == 0 and not scheduler:
            _run_inline(todo, result, progress, keep_going)
        else:
            with dask_client(workers, scheduler, quiet, resources=resources_needed(todo)) as client:
                if scheduler:
                    check_resources(client, todo, scheduler)
                _run_dask(client, todo, result, progress, keep_going, max_worker_deaths, affinity, fuse)
    finally:
        progress.close()
        _sweep_render_temp()
    result.seconds = time.time() - start
    return result


def _sweep_render_temp() -> None:
    """Remove render temp folders of dead processes on this host (a killed worker's, say)."""
    from v360.framework import procs

    procs.sweep_stale()


def _marker_text(summary) -> str | None:
    """The text of a task's marker that execute_task returned (object stores only)."""
    text = summary.get("marker") if isinstance(summary, dict) else None
    return text if isinstance(text, str) else None


def _run_inline(todo, result, progress, keep_going) -> None:
    """Every task in this process, one at a time in plan order (the schedule's window of 1)."""
    sched = Schedule(todo, result, keep_going=keep_going, window=1)
    indexes = _BuildingIndexes(todo, result)
    pending = sched.start()
    try:
        while pending:
            ins = pending.pop(0)
            if isinstance(ins, Tally):
                progress.finished_task(todo[ins.tid].spec.stage, ins.seconds)
                progress.update(done=int(ins.ok), failed=int(not ins.ok), running=0, last=ins.tid)
            elif isinstance(ins, Submit):
                progress.update(running=1)
                t0 = time.time()
                try:
                    summary = execute_task(todo[ins.tid].spec)
                except Exception as e:  # noqa: BLE001 - recorded, reported in the summary
                    pending += sched.handle(TaskErred(ins.tid, f"{type(e).__name__}: {e}"))
                else:
                    pending += sched.handle(TaskFinished(ins.tid, time.time() - t0, _marker_text(summary)))
                indexes.write_settled()
    except BaseException:  # Ctrl-C, SIGTERM: the result says what this run settled
        sched.handle(Cancel("run interrupted"))
        raise
    indexes.write_settled()


def _run_dask(client, todo, result, progress, keep_going, max_worker_deaths: int = 3,
              affinity: bool = True, fuse: bool = True) -> None:
    """The dask loop: each batch of finished futures becomes the schedule's events, and its
    instructions become dask submissions (`_DaskRun`)."""
    run = _DaskRun(client, todo, keep_going)
    placement = building_placement(todo, run.slots_by_worker, run.offered) if affinity else {}
    sched = Schedule(todo, result, keep_going=keep_going, max_worker_deaths=max_worker_deaths, placement=placement,
                     fuse=fuse)
    indexes = _BuildingIndexes(todo, result)
    progress.slots = run.slots
    try:
        run.apply(sched.start(), progress)
        progress.update(running=min(run.slots, len(run.tid_of_key)))
        for batch in run.futures.batches():
            run.apply(sched.handle(*run.events(batch)), progress)
            indexes.write_settled()
    except BaseException:  # Ctrl-C, SIGTERM: the result says what this run settled
        sched.handle(Cancel("run interrupted"))
        raise
    sched.handle(*run.lost_workers())
    indexes.write_settled()


class _BuildingIndexes:
    """Object stores: each building's index (marker_cache.write_building_index) written as soon as the
    last of its tasks in this run settled (succeeded, failed or skipped), from the marker texts its
    tasks returned. The schedule settles tasks into `result`; `write_settled` looks at what it
    settled since the last call (IO stays out of the pure schedule)."""

    def __init__(self, todo: dict, result: RunResult):
        from v360.pipeline.store.marker_cache import marker_prefix
        from v360.pipeline.state.state import marker_rel, parse_task_id

        self.result, self.files, self.seen = result, None, (0, 0, 0)
        self.prefix: dict[str, str] = {}  # task id -> its marker folder
        self.tasks: dict[str, list[str]] = {}  # marker folder -> its task ids
        self.open: dict[str, int] = {}  # marker folder -> tasks not yet settled
        stores = {t.spec.store for t in todo.values()}
        if len(stores) != 1 or local_path(next(iter(stores))) is not None:
            return  # local stores have no index
        from v360.pipeline.io.files import Files

        self.files = Files(next(iter(stores)))
        for tid in todo:
            p = self.prefix[tid] = marker_prefix(marker_rel(*parse_task_id(tid)))
            self.tasks.setdefault(p, []).append(tid)
            self.open[p] = self.open.get(p, 0) + 1

    def write_settled(self) -> None:
        """Write the index of each building whose last task of this run settled since the last call."""
        if self.files is None:
            return
        from v360.pipeline.store.marker_cache import write_building_index
        from v360.pipeline.state.state import marker_rel, parse_task_id

        r, (n_ok, n_failed, n_skipped) = self.result, self.seen
        new = r.succeeded[n_ok:] + list(r.failed)[n_failed:] + list(r.skipped)[n_skipped:]
        self.seen = (len(r.succeeded), len(r.failed), len(r.skipped))
        for tid in new:
            p = self.prefix.get(tid)
            if p is None:
                continue
            self.open[p] -= 1
            if self.open[p] == 0:
                texts = {marker_rel(*parse_task_id(t)): r.markers[t] for t in self.tasks[p] if t in r.markers}
                if texts and write_building_index(self.files, p, texts):
                    r.indexed.add(p)


def _allowed_failures(dask_scheduler) -> int:
    return dask_scheduler.allowed_failures


def _workers(client) -> dict[str, dict]:
    """{worker address: dask's info on it (nthreads, resources, ...)} of the cluster now."""
    try:
        info = client.scheduler_info(n_workers=-1)
    except TypeError:  # older distributed: every worker is listed
        info = client.scheduler_info()
    return dict(info.get("workers", {}))


def _task_of_key(key: str, prefix: str) -> str | None:
    """The task id of a dask key of this run ("v360-<run>-<task id>[-retry<n>]")."""
    if not key.startswith(prefix):
        return None
    return re.sub(r"-retry\d+$", "", key[len(prefix):])


def _gather_summaries(client, futures: list) -> dict:
    """{future key: execute_task's summary} of finished tasks, fetched in one round trip (object
    stores only: the summaries carry marker texts for the marker cache). Where one cannot be fetched
    (its worker gone), the batch's are left out: the caches then miss those markers, which costs
    reads at the next plan, never a wrong state."""
    if not futures:
        return {}
    try:
        results = client.gather(futures, errors="skip")
    except Exception:  # noqa: BLE001 - the cache is a hint
        return {}
    return dict(zip((f.key for f in futures), results)) if len(results) == len(futures) else {}


class _DaskRun:
    """One run's side of the cluster: the schedule's submissions as dask tasks (keys
    "v360-<run>-<task id>[-retry<n>]"), and finished futures as the schedule's events."""

    def __init__(self, client, todo, keep_going: bool):
        from distributed import as_completed

        self.client, self.todo, self.keep_going = client, todo, keep_going
        self.keep_markers = any(local_path(t.spec.store) is None for t in todo.values())  # an object store
        self.prefix = f"v360-{uuid.uuid4().hex[:8]}-"
        try:  # event times are the scheduler's clock
            self.since = float(client.run_on_scheduler(time.time)) - 1.0
        except Exception:  # noqa: BLE001 - the summary only
            self.since = time.time() - 60.0
        try:  # 0 on our own cluster: every death reaches the driver, which tells running from queued tasks
            self.driver_sees_deaths = client.run_on_scheduler(_allowed_failures) == 0
        except Exception:  # noqa: BLE001 - then the scheduler's event log names the tasks
            self.driver_sees_deaths = False
        workers = _workers(client)
        self.slots_by_worker = {addr: int(w.get("nthreads", 1) or 1) for addr, w in workers.items()}
        self.slots = sum(self.slots_by_worker.values()) or 1
        self.offered = {addr: dict(w.get("resources") or {}) for addr, w in workers.items()}
        self.futures = as_completed([], with_results=False)
        self.tid_of_key: dict[str, str] = {}  # in flight
        self.chain_keys: set[str] = set()
        self.started_at: dict[str, float] = {}  # submitted with a slot free: its time to completion is its run time

    def _key(self, tid: str, attempt: int) -> str:
        return self.prefix + tid + (f"-retry{attempt}" if attempt else "")

    def _track(self, tid: str, fut, timed: bool) -> None:
        if timed and len(self.tid_of_key) < self.slots:
            self.started_at[tid] = time.time()
        self.tid_of_key[fut.key] = tid
        self.futures.add(fut)

    def apply(self, instructions: list, progress) -> None:
        """Carry out the schedule's instructions: scene-affine tasks one by one (on their worker,
        with their priority), chains in one client.map, the other tasks in one per resource need."""
        singles, chains = [], []
        for ins in instructions:
            if isinstance(ins, Tally):
                progress.finished_task(self.todo[ins.tid].spec.stage, ins.seconds)
                progress.update(done=int(ins.ok), failed=int(not ins.ok),
                                running=min(self.slots, len(self.tid_of_key)), last=ins.tid)
                continue
            ins = ins.again if isinstance(ins, Resubmit) else ins
            if isinstance(ins, SubmitChain):
                chains.append(ins)
            elif isinstance(ins, Submit):
                singles.append(ins)
        by_resources: dict[tuple, list] = {}
        for ins in singles:
            spec = self.todo[ins.tid].spec
            if not ins.worker:
                by_resources.setdefault(tuple(sorted(dict(spec.resources).items())), []).append(ins)
                continue
            self._track(ins.tid, self.client.submit(
                execute_task, spec, key=self._key(ins.tid, ins.attempt), pure=False, retries=0, priority=ins.priority,
                workers=[ins.worker], allow_other_workers=True, resources=dict(spec.resources) or None), True)
        if chains:
            keys = [self._key(c.tids[0], c.attempt) for c in chains]
            self.chain_keys.update(keys)
            futs = self.client.map(execute_chain, [[self.todo[m].spec for m in c.tids] for c in chains],
                                   [self.keep_going] * len(chains), key=keys, pure=False, retries=0)
            for c, fut in zip(chains, futs):
                self._track(c.tids[0], fut, False)
        for res, group in by_resources.items():
            futs = self.client.map(execute_task, [self.todo[i.tid].spec for i in group],
                                   key=[self._key(i.tid, i.attempt) for i in group], pure=False, retries=0,
                                   resources=dict(res) or None)
            for i, fut in zip(group, futs):
                self._track(i.tid, fut, True)

    def events(self, batch: list) -> list:
        """A batch of finished futures as schedule events. Results of single tasks stay on the
        workers (fetching them costs a round trip, and one lost with its worker would be computed
        again) except marker texts on object stores; a chain's outcome is fetched."""
        now = time.time()
        finished = [f for f in batch if f.status == "finished"]
        chained = [f for f in finished if f.key in self.chain_keys]
        outcomes = dict(zip((f.key for f in chained), self.client.gather(chained))) if chained else {}
        summaries = _gather_summaries(self.client, [f for f in finished if f.key not in outcomes]) \
            if self.keep_markers else {}
        out = []
        for fut in batch:
            tid = self.tid_of_key.pop(fut.key)
            self.chain_keys.discard(fut.key)
            t0 = self.started_at.pop(tid, None)
            if fut.key in outcomes:
                out.append(ChainFinished(tid, tuple(outcomes[fut.key])))
            elif fut.status == "finished":
                out.append(TaskFinished(tid, None if t0 is None else now - t0, _marker_text(summaries.get(fut.key))))
            else:
                out.append(self._failure(tid, fut))
            fut.release()
        return out

    def _failure(self, tid: str, fut) -> TaskErred | WorkerLost:
        from distributed import KilledWorker

        try:
            exc = fut.exception()
            err = f"{type(exc).__name__}: {exc}"
        except Exception as e:  # noqa: BLE001 - e.g. cancelled, lost worker
            exc, err = e, f"{type(e).__name__}: {e}"
        if fut.status == "cancelled":
            err = "cancelled (worker lost or run stopped)"
        if not isinstance(exc, KilledWorker):
            return TaskErred(tid, err)
        # A worker died holding it: the scheduler gave up after allowed-failures + 1 deaths (1 on our
        # own cluster). It was running there unless the dead worker's last report of what it executed
        # says otherwise (none known: running); tasks only queued there go again uncounted.
        dead = getattr(exc, "last_worker", None)
        executing = getattr(dead, "executing", None) or {}
        return WorkerLost(str(getattr(dead, "address", "?")), tid, running=not executing or fut.key in executing,
                          deaths=int(getattr(exc, "allowed_failures", 0) or 0) + 1, error=err)

    def lost_workers(self) -> list[WorkerLost]:
        """Workers the scheduler removed unexpectedly during the run, from its event log, and (where
        the scheduler reran tasks itself before giving up, telling the driver nothing) this run's
        tasks that were on them."""
        try:
            log = self.client.get_events("all")
        except Exception:  # noqa: BLE001 - the summary only
            return []
        out = []
        for stamp, msg in log:
            if stamp < self.since or not isinstance(msg, dict) or msg.get("action") != "remove-worker":
                continue
            if msg.get("expected"):
                continue
            worker = str(msg.get("worker", "?"))
            out.append(WorkerLost(worker))
            for key in (msg.get("processing-tasks") or ()) if not self.driver_sees_deaths else ():
                tid = _task_of_key(str(key), self.prefix)
                if tid is not None:
                    out.append(WorkerLost(worker, tid))
        return out
