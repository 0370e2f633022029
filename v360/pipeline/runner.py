"""Executing a plan on dask.distributed (a local cluster of worker processes, or an existing one).

The driver submits a task once every upstream task it needs has succeeded, so a failure skips
only that building's downstream tasks (with --keep-going) and nothing is ever computed from a
stale input. All state is in the store; the driver only tracks the current run.
"""
from __future__ import annotations

import logging
import os
import re
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field

from v360.fileio import local_path

from .placement import building_placement, fusable, is_dataset_task, scene_affine, shard_chain
from .plan import Plan, PlannedTask
from .progress import Progress
from .resources import check_resources, resources_needed
from .tasks import execute_chain, execute_task


@dataclass
class RunResult:
    succeeded: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # task id -> error
    skipped: dict[str, str] = field(default_factory=dict)  # task id -> why
    seconds: float = 0.0
    lost_workers: list[str] = field(default_factory=list)  # dask workers that died during the run
    retried: list[str] = field(default_factory=list)  # task ids rescheduled because their worker died
    markers: dict[str, str] = field(default_factory=dict)  # task id -> its marker's text (object stores)
    indexed: set[str] = field(default_factory=set)  # marker folders whose building index this run wrote

    @property
    def ok(self) -> bool:
        return not self.failed and not self.skipped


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
    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    # Blender (in render subprocesses) and numpy read this to size their thread pools.
    os.environ.setdefault("V360_THREADS_PER_WORKER", str(threads))
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    import dask

    # Every worker death reaches the driver at once as KilledWorker, which counts it against the
    # task's --max-worker-deaths and submits the task again (the scheduler's own count would stay silent).
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", resources=resources or None,
                               # v360 reports every failure itself, in one line: no "Compute Failed" block
                               silence_logs=logging.CRITICAL, preload=["v360.pipeline.worker_setup"])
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
    from v360.render import procs

    procs.sweep_stale()


def _allowed_failures(dask_scheduler) -> int:
    return dask_scheduler.allowed_failures


def _lost_workers(client, since: float, run_tag: str, todo, result: RunResult, tasks_too: bool = True) -> None:
    """Workers the scheduler removed unexpectedly since `since`, and (tasks_too) this run's tasks that
    were on them, from the scheduler's event log (a scheduler that reran a task itself, before
    giving up with KilledWorker, tells the driver nothing else)."""
    try:
        events = client.get_events("all")
    except Exception:  # noqa: BLE001 - the summary only
        return
    prefix = f"v360-{run_tag}-"
    lost, retried = set(result.lost_workers), set(result.retried)
    for stamp, msg in events:
        if stamp < since or not isinstance(msg, dict) or msg.get("action") != "remove-worker":
            continue
        if msg.get("expected"):
            continue
        worker = str(msg.get("worker", "?"))
        if worker not in lost:
            lost.add(worker)
            result.lost_workers.append(worker)
        for key in (msg.get("processing-tasks") or ()) if tasks_too else ():
            tid = _task_of_key(str(key), prefix)
            if tid in todo and tid not in retried:
                retried.add(tid)
                result.retried.append(tid)


def _task_of_key(key: str, prefix: str) -> str | None:
    """The task id of a dask key of this run ("v360-<run>-<task id>[-retry<n>]")."""
    if not key.startswith(prefix):
        return None
    return re.sub(r"-retry\d+$", "", key[len(prefix):])


class _BuildingIndexes:
    """Object stores: each building's index (marker_cache.write_building_index) written as soon as the
    last of its tasks in this run settled (succeeded, failed or skipped), from the marker texts its
    tasks returned; `flush` writes those due (called where the texts are in `result.markers`)."""

    def __init__(self, todo: dict[str, PlannedTask], result: RunResult):
        from .marker_cache import marker_prefix
        from .state import marker_rel, parse_task_id

        self.result, self.files = result, None
        self.prefix: dict[str, str] = {}  # task id -> its marker folder
        self.tasks: dict[str, list[str]] = {}  # marker folder -> its task ids
        self.open: dict[str, int] = {}  # marker folder -> tasks not yet settled
        self.due: list[str] = []
        stores = {t.spec.store for t in todo.values()}
        if len(stores) != 1 or local_path(next(iter(stores))) is not None:
            return  # local stores have no index
        from .files import Files

        self.files = Files(next(iter(stores)))
        for tid in todo:
            p = self.prefix[tid] = marker_prefix(marker_rel(*parse_task_id(tid)))
            self.tasks.setdefault(p, []).append(tid)
            self.open[p] = self.open.get(p, 0) + 1

    def settled(self, tid: str) -> None:
        p = self.prefix.get(tid)
        if p is not None:
            self.open[p] -= 1
            if self.open[p] == 0:
                self.due.append(p)

    def flush(self) -> None:
        from .marker_cache import write_building_index
        from .state import marker_rel, parse_task_id

        due, self.due = self.due, []
        for p in due:
            texts = {marker_rel(*parse_task_id(t)): self.result.markers[t] for t in self.tasks[p]
                     if t in self.result.markers}
            if texts and write_building_index(self.files, p, texts):
                self.result.indexed.add(p)


class _Schedule:
    """Which tasks may start, kept up to date in time proportional to a finished task's dependents.

    A shard task is ready once every upstream task of this run succeeded (a count per task, counted
    down by its upstream tasks as they succeed); a dataset-scope task (the report) once every other
    task has finished, failed or been skipped (one count for the whole run), dataset tasks in plan
    order. All membership is in sets; results go to `result` as before.
    """

    def __init__(self, todo: dict[str, PlannedTask], result: RunResult):
        self.todo, self.result = todo, result
        self.dependents: dict[str, list[str]] = {tid: [] for tid in todo}
        self.waiting: dict[str, int] = {}  # shard task -> upstream tasks of this run not yet succeeded
        self.dataset: list[str] = []  # dataset-scope tasks, in plan order
        for tid, t in todo.items():
            if is_dataset_task(t):
                self.dataset.append(tid)
                continue
            needs = {u for u in t.upstream_ids if u in todo and not is_dataset_task(todo[u])}
            self.waiting[tid] = len(needs)
            for u in needs:
                self.dependents[u].append(tid)
        self.succeeded: set[str] = set()
        self.settled: set[str] = set()  # succeeded, failed or skipped
        self.open_shard_tasks = len(self.waiting)  # shard tasks not yet settled
        self.next_dataset = 0  # index into self.dataset of the next dataset task to release
        self.indexes = _BuildingIndexes(todo, result)

    def initial(self) -> list[str]:
        """The tasks ready before anything ran, in plan order."""
        out = [tid for tid, n in self.waiting.items() if n == 0]
        return out + self._dataset_ready()

    def is_ready(self, tid: str) -> bool:
        if tid in self.waiting:
            return self.waiting[tid] == 0
        i = self.dataset.index(tid)
        return self.open_shard_tasks == 0 and all(d in self.settled for d in self.dataset[:i])

    def _settle(self, tid: str) -> None:
        self.settled.add(tid)
        self.indexes.settled(tid)
        if tid in self.waiting:
            self.open_shard_tasks -= 1

    def _dataset_ready(self) -> list[str]:
        """The next dataset task, once every shard task and every earlier dataset task has settled."""
        if self.open_shard_tasks or self.next_dataset >= len(self.dataset):
            return []
        if self.next_dataset and self.dataset[self.next_dataset - 1] not in self.settled:
            return []
        tid = self.dataset[self.next_dataset]
        self.next_dataset += 1
        return [] if tid in self.settled else [tid]

    def succeed(self, tid: str) -> list[str]:
        """Record a success; returns the tasks that became ready by it."""
        self.result.succeeded.append(tid)
        self.succeeded.add(tid)
        self._settle(tid)
        ready = []
        for d in self.dependents[tid]:
            self.waiting[d] -= 1
            if self.waiting[d] == 0 and d not in self.settled:
                ready.append(d)
        return ready + self._dataset_ready()

    def fail(self, tid: str, error: str) -> list[str]:
        """Record a failure and skip what depends on it; returns the tasks that became ready."""
        self.result.failed[tid] = error
        self._settle(tid)
        stack, why = list(self.dependents[tid]), f"upstream {tid} failed"
        while stack:
            d = stack.pop()
            if d in self.settled:
                continue
            self.skip(d, why)
            stack.extend(self.dependents[d])
        return self._dataset_ready()

    def skip(self, tid: str, why: str) -> None:
        self.result.skipped[tid] = why
        self._settle(tid)


_STOPPED = "run stopped after a failure (use --keep-going to continue)"


def _keep_marker(result: RunResult, tid: str, summary: dict | None) -> None:
    """Keep the text of a task's marker that execute_task returned (object stores only)."""
    text = summary.get("marker") if isinstance(summary, dict) else None
    if isinstance(text, str):
        result.markers[tid] = text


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


def _run_inline(todo, result, progress, keep_going) -> None:
    sched = _Schedule(todo, result)
    for tid, t in todo.items():  # plan order is topological
        if tid in sched.settled:
            continue
        if result.failed and not keep_going:
            sched.skip(tid, _STOPPED)
            continue
        if not sched.is_ready(tid):
            sched.skip(tid, "upstream not done")
            continue
        progress.update(running=1)
        t0 = time.time()
        try:
            summary = execute_task(t.spec)
        except Exception as e:  # noqa: BLE001 - recorded, reported in the summary
            sched.fail(tid, f"{type(e).__name__}: {e}")
            progress.finished_task(t.spec.stage, None)
            progress.update(failed=1, running=0, last=tid)
        else:
            sched.succeed(tid)
            _keep_marker(result, tid, summary)
            progress.finished_task(t.spec.stage, time.time() - t0)
            progress.update(done=1, running=0, last=tid)
        sched.indexes.flush()
    sched.indexes.flush()


def _workers(client) -> dict[str, dict]:
    """{worker address: dask's info on it (nthreads, resources, ...)} of the cluster now."""
    try:
        info = client.scheduler_info(n_workers=-1)
    except TypeError:  # older distributed: every worker is listed
        info = client.scheduler_info()
    return dict(info.get("workers", {}))


def _run_dask(client, todo, result, progress, keep_going, max_worker_deaths: int = 3,
              affinity: bool = True, fuse: bool = True) -> None:
    from distributed import KilledWorker, as_completed

    sched = _Schedule(todo, result)
    keep_markers = any(local_path(t.spec.store) is None for t in todo.values())  # an object store
    run_tag = uuid.uuid4().hex[:8]
    prefix = f"v360-{run_tag}-"
    try:  # event times are the scheduler's clock
        since = float(client.run_on_scheduler(time.time)) - 1.0
    except Exception:  # noqa: BLE001 - the summary only
        since = time.time() - 60.0
    try:  # 0 on our own cluster: every death reaches the driver, which tells running from queued tasks
        driver_sees_deaths = client.run_on_scheduler(_allowed_failures) == 0
    except Exception:  # noqa: BLE001 - then the scheduler's event log names the tasks
        driver_sees_deaths = False
    workers = _workers(client)
    slots_by_worker = {addr: int(w.get("nthreads", 1) or 1) for addr, w in workers.items()}
    slots = sum(slots_by_worker.values()) or 1
    offered = {addr: dict(w.get("resources") or {}) for addr, w in workers.items()}
    placement = building_placement(todo, slots_by_worker, offered) if affinity else {}
    rank: dict[str, int] = {}  # a building's turn on its worker (placement lists them in that order)
    per_worker: dict[str, int] = {}
    for b, w in placement.items():
        rank[b] = per_worker.get(w, 0)
        per_worker[w] = rank[b] + 1
    shard_tasks: dict[tuple, list[str]] = {}  # (source, building, shard) -> its fusable tasks, plan order
    for tid, t in todo.items():
        if fuse and fusable(t):
            shard_tasks.setdefault((t.spec.source, t.spec.building_id, t.spec.shard), []).append(tid)
    futures = as_completed([], with_results=False)
    submitted: set[str] = set()
    tid_of_key: dict[str, str] = {}
    chains: dict[str, list[str]] = {}  # first task id -> the tasks of its chain (one dask task)
    attempts: dict[str, int] = {}
    started_at: dict[str, float] = {}
    deaths: dict[str, list[str]] = {}  # task id -> workers that died running it
    lost, retried = set(result.lost_workers), set(result.retried)
    in_flight = 0
    stop = False

    def key_of(tid: str) -> str:
        return prefix + tid + (f"-retry{attempts[tid]}" if attempts.get(tid) else "")

    def submit(tids: list[str]) -> None:
        """Submit tasks: a batch of dependents in one message (fusable ones as chains); scene-affine
        tasks one by one, the k-th task of every building before the (k+1)-th (so no worker sits idle
        while the first building's renders arrive, which work stealing would answer by taking some),
        each with the priority of its building's turn on its worker (a worker renders one building
        after another, whatever the order they arrived in)."""
        affine, rest, turn, new_chains, absorbed = [], [], {}, [], set()
        for tid in tids:
            t = todo[tid]
            where = placement.get(t.building) if scene_affine(t) else None
            if tid in chains:  # a chain submitted again (its worker died)
                new_chains.append(tid)
            elif tid in absorbed:  # already in a chain of this batch
                continue
            elif where:
                turn[t.building] = turn.get(t.building, -1) + 1
                affine.append((turn[t.building], rank[t.building], tid, where))
            elif fuse and fusable(t):
                chain = shard_chain(todo, shard_tasks[(t.spec.source, t.spec.building_id, t.spec.shard)], tid,
                                    sched.succeeded.__contains__, lambda m: m in submitted or m in sched.settled)
                chains[tid] = chain
                submitted.update(chain)
                absorbed.update(chain)
                new_chains.append(tid)
            else:
                rest.append(tid)
        for _, r, tid, where in sorted(affine):
            if in_flight < slots:  # a free slot: it starts now, so its time to completion is its run time
                started_at[tid] = time.time()
            fut = client.submit(execute_task, todo[tid].spec, key=key_of(tid), pure=False, retries=0, priority=-r,
                                workers=[where], allow_other_workers=True,
                                resources=dict(todo[tid].spec.resources) or None)
            _track(tid, fut)
        if new_chains:
            keys = [key_of(tid) for tid in new_chains]
            specs = [[todo[m].spec for m in chains[tid]] for tid in new_chains]
            for tid, fut in zip(new_chains, client.map(execute_chain, specs, [keep_going] * len(specs), key=keys,
                                                       pure=False, retries=0)):
                _track(tid, fut)
        by_resources: dict[tuple, list[str]] = {}  # one client.map per resource requirement
        for tid in rest:
            by_resources.setdefault(tuple(sorted(dict(todo[tid].spec.resources).items())), []).append(tid)
        for res, group in by_resources.items():
            now = time.time()
            for i, tid in enumerate(group):
                if in_flight + i < slots:
                    started_at[tid] = now
            for tid, fut in zip(group, client.map(execute_task, [todo[tid].spec for tid in group],
                                                  key=[key_of(tid) for tid in group], pure=False, retries=0,
                                                  resources=dict(res) or None)):
                _track(tid, fut)

    def _track(tid: str, fut) -> None:
        nonlocal in_flight
        submitted.add(tid)
        tid_of_key[fut.key] = tid
        futures.add(fut)
        in_flight += 1

    def release(ready: list[str]) -> None:
        if not stop:
            submit([tid for tid in ready if tid not in submitted and tid not in sched.settled])

    def chain_done(tid: str, outcome: list[tuple]) -> list[str]:
        """Record what a chain's tasks did, one by one as if each had been a dask task of its own."""
        nonlocal stop
        ready: list[str] = []
        for mid, seconds, err, marker in outcome:
            stage = todo[mid].spec.stage
            progress.finished_task(stage, seconds)
            if err is None:
                ready += sched.succeed(mid)
                _keep_marker(result, mid, {"marker": marker})
            else:
                ready += sched.fail(mid, err)
                stop = stop or not keep_going
            progress.update(done=int(err is None), failed=int(err is not None), running=min(slots, in_flight),
                            last=mid)
        for mid in chains.pop(tid):
            if mid not in sched.settled:  # not run: the chain stopped after a failure
                sched.skip(mid, _STOPPED if stop else "upstream not done")
        return ready

    progress.slots = slots
    release(sched.initial())
    progress.update(running=min(slots, in_flight))
    for batch in futures.batches():
        now = time.time()
        ready: list[str] = []
        finished_chains = [f for f in batch if f.status == "finished" and tid_of_key[f.key] in chains]
        outcomes = dict(zip((f.key for f in finished_chains), client.gather(finished_chains))) if finished_chains else {}
        summaries = _gather_summaries(client, [f for f in batch if f.status == "finished" and f.key not in outcomes]) \
            if keep_markers else {}
        for fut in batch:
            tid = tid_of_key.pop(fut.key)
            in_flight -= 1
            stage = todo[tid].spec.stage
            if fut.key in outcomes:
                fut.release()
                ready += chain_done(tid, outcomes[fut.key])
                continue
            if fut.status == "finished":
                # Results stay on the workers (fetching them costs a round trip, and one lost with its
                # worker would be computed again): the ETA takes the time of tasks that started at once.
                fut.release()
                t_sub = started_at.pop(tid, None)
                progress.finished_task(stage, None if t_sub is None else now - t_sub)
                ready += sched.succeed(tid)
                _keep_marker(result, tid, summaries.get(fut.key))
                done, failed = 1, 0
            else:
                try:
                    exc = fut.exception()
                    err = f"{type(exc).__name__}: {exc}"
                except Exception as e:  # noqa: BLE001 - e.g. cancelled, lost worker
                    exc, err = e, f"{type(e).__name__}: {e}"
                if fut.status == "cancelled":
                    err = "cancelled (worker lost or run stopped)"
                if isinstance(exc, KilledWorker):
                    # A worker died holding it: the scheduler gave up after allowed-failures + 1 deaths
                    # (1 on our own cluster). It counts against --max-worker-deaths only if it was
                    # running there (the dead worker's last report of what it executed; none known:
                    # counted); tasks only queued there (a building's renders) go again uncounted.
                    dead = getattr(exc, "last_worker", None)
                    worker = str(getattr(dead, "address", "?"))
                    executing = getattr(dead, "executing", None) or {}
                    if worker not in lost:
                        lost.add(worker)
                        result.lost_workers.append(worker)
                        # no more tasks tied to it: dask never releases a task restricted to a
                        # vanished worker from "no-worker", even with loose restrictions
                        placement = {b: w for b, w in placement.items() if w != worker}
                    running = not executing or fut.key in executing
                    if running:
                        n_dead = int(getattr(exc, "allowed_failures", 0) or 0) + 1
                        deaths.setdefault(tid, []).extend([worker] * n_dead)
                    if len(deaths.get(tid, ())) <= max_worker_deaths and not stop:
                        for mid in chains.get(tid, [tid]) if running else ():
                            if mid not in retried:
                                retried.add(mid)
                                result.retried.append(mid)
                        attempts[tid] = attempts.get(tid, 0) + 1
                        fut.release()
                        submit([tid])
                        continue
                    workers_lost = ", ".join(dict.fromkeys(w for w in deaths[tid]))
                    err = (f"WorkerLost: {len(deaths[tid])} worker(s) died while running this task "
                           f"({workers_lost}); --max-worker-deaths is {max_worker_deaths}; last error: {err}")
                progress.finished_task(stage, None)
                ready += sched.fail(tid, err)
                for mid in chains.pop(tid, [])[1:]:  # the rest of its chain did not run either
                    if mid not in sched.settled:
                        ready += sched.fail(mid, err)
                done, failed = 0, 1
                if not keep_going:
                    stop = True
            fut.release()
            progress.update(done=done, failed=failed, running=min(slots, in_flight), last=tid)
        release(ready)
        sched.indexes.flush()
    for tid in todo:
        if tid not in submitted and tid not in sched.settled:
            sched.skip(tid, _STOPPED if stop else "upstream not done")
    sched.indexes.flush()
    _lost_workers(client, since, run_tag, todo, result, tasks_too=not driver_sees_deaths)
