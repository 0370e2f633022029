"""Executing a plan on dask.distributed (a local cluster of worker processes, or an existing one).

The driver submits a task once every upstream task it needs has succeeded, so a failure skips
only that building's downstream tasks (with --keep-going) and nothing is ever computed from a
stale input. All state is in the store; the driver only tracks the current run.
"""
from __future__ import annotations

import os
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field

from .plan import Plan, PlannedTask
from .resources import check_resources, resources_needed
from .tasks import execute_task


@dataclass
class RunResult:
    succeeded: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # task id -> error
    skipped: dict[str, str] = field(default_factory=dict)  # task id -> why
    seconds: float = 0.0
    lost_workers: list[str] = field(default_factory=list)  # dask workers that died during the run
    retried: list[str] = field(default_factory=list)  # task ids rescheduled because their worker died

    @property
    def ok(self) -> bool:
        return not self.failed and not self.skipped


class Progress:
    """A live bar on a terminal, periodic plain lines otherwise, nothing with quiet=True."""

    def __init__(self, total: int, quiet: bool = False, stream=None, interval: float = 10.0,
                 stages: list[str] | None = None, slots: int = 1):
        """stages: the stage name of every task to run (for a per-stage ETA); slots: parallel workers."""
        self.total, self.done, self.running, self.failed = total, 0, 0, 0
        self.remaining: dict[str, int] = {}
        for name in stages or []:
            self.remaining[name] = self.remaining.get(name, 0) + 1
        self.seconds: dict[str, list[float]] = {}
        self.slots = max(1, slots)
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval = interval
        self.start = time.time()
        self._last = 0.0
        self._bar = None
        if not quiet and self.tty and total:
            from tqdm import tqdm

            import shutil

            width = shutil.get_terminal_size((0, 0)).columns
            self._bar = tqdm(total=total, file=self.stream, unit="task", desc="v360",
                             dynamic_ncols=width > 0, ncols=None if width > 0 else 100)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._beat = None
        if not quiet and total:
            # long tasks (renders) must not leave the log silent: a heartbeat repeats the state
            self._beat = threading.Thread(target=self._heartbeat, daemon=True)
            self._beat.start()

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.interval if self._bar is None else 1.0):
            with self._lock:
                if self._bar is not None:
                    self._bar.refresh()
                elif time.time() - self._last >= self.interval:
                    self._line("")

    def eta(self) -> str:
        """Remaining time: per stage, tasks left x that stage's mean task time (stages with no finished
        task yet use the slowest known stage), over the parallel slots. Renders dominate and vary."""
        finished = self.done + self.failed
        if not finished:
            return "?"
        if not self.seconds:
            rate = (time.time() - self.start) / finished
            s = int(rate * (self.total - finished))
        else:
            means = {k: sum(v) / len(v) for k, v in self.seconds.items()}
            slowest = max(means.values())
            s = int(sum(n * means.get(k, slowest) for k, n in self.remaining.items()) / self.slots)
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"

    def finished_task(self, stage: str, seconds: float | None) -> None:
        """Record one finished (or failed) task of `stage` for the ETA."""
        with self._lock:
            if stage in self.remaining:
                self.remaining[stage] = max(0, self.remaining[stage] - 1)
            if seconds is not None:
                self.seconds.setdefault(stage, []).append(float(seconds))

    def update(self, *, done: int = 0, failed: int = 0, running: int | None = None, last: str = "") -> None:
        self.done += done
        self.failed += failed
        if running is not None:
            self.running = running
        if self.quiet:
            return
        if self._bar is not None:
            with self._lock:
                self._bar.update(done + failed)
                self._bar.set_postfix_str(f"running {self.running}, failed {self.failed}", refresh=True)
            return
        with self._lock:
            if time.time() - self._last >= self.interval or self.done + self.failed == self.total:
                self._line(last)

    def _line(self, last: str) -> None:
        self._last = time.time()
        print(f"[v360] {self.done}/{self.total} tasks done, {self.running} running, {self.failed} failed, "
              f"elapsed {int(self._last - self.start)} s, ETA {self.eta()}" + (f" (last: {last})" if last else ""),
              file=self.stream, flush=True)

    def close(self) -> None:
        self._stop.set()
        if self._bar is not None:
            self._bar.close()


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
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=40, resources=resources or None)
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
                 quiet: bool = False) -> RunResult:
    """Run every task of the plan whose action is "run". workers=0 runs them in this process."""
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
                _run_dask(client, todo, result, progress, keep_going)
    finally:
        progress.close()
        _sweep_render_temp()
    result.seconds = time.time() - start
    return result


def _sweep_render_temp() -> None:
    """Remove render temp folders of dead processes on this host (a killed worker's, say)."""
    from v360.render import procs

    procs.sweep_stale()


def _lost_workers(client, since: float, run_tag: str, todo, result: RunResult) -> None:
    """Workers the scheduler removed unexpectedly since `since`, and this run's tasks that were
    running on them (the scheduler runs those again elsewhere), from the scheduler's event log."""
    try:
        events = client.get_events("all")
    except Exception:  # noqa: BLE001 - the summary only
        return
    prefix = f"v360-{run_tag}-"
    for stamp, msg in events:
        if stamp < since or not isinstance(msg, dict) or msg.get("action") != "remove-worker":
            continue
        if msg.get("expected"):
            continue
        result.lost_workers.append(str(msg.get("worker", "?")))
        for key in msg.get("processing-tasks") or ():
            key = str(key)
            if key.startswith(prefix) and key[len(prefix):] in todo and key[len(prefix):] not in result.retried:
                result.retried.append(key[len(prefix):])


def _dependents(todo: dict[str, PlannedTask]) -> dict[str, list[str]]:
    deps: dict[str, list[str]] = {tid: [] for tid in todo}
    for tid, t in todo.items():
        for u in _needs(t, todo):
            deps[u].append(tid)
    return deps


def _needs(t: PlannedTask, todo: dict[str, PlannedTask]) -> list[str]:
    return [u for u in t.upstream_ids if u in todo]


def _is_dataset(t: PlannedTask) -> bool:
    return t.spec.source is None


def _ready(t: PlannedTask, todo, result: RunResult) -> bool:
    needs = _needs(t, todo)
    if _is_dataset(t):
        # dataset-scope tasks (the report) run once everything else has finished, failures included
        others = [x for x in todo if x != t.id]
        return all(x in result.succeeded or x in result.failed or x in result.skipped for x in others)
    return all(u in result.succeeded for u in needs)


def _skip_downstream(tid: str, todo, deps, result: RunResult, why: str) -> None:
    stack = list(deps[tid])
    while stack:
        d = stack.pop()
        if _is_dataset(todo[d]) or d in result.skipped:
            continue
        result.skipped[d] = why
        stack.extend(deps[d])


def _run_inline(todo, result, progress, keep_going) -> None:
    deps = _dependents(todo)
    for tid, t in todo.items():  # plan order is topological
        if tid in result.skipped:
            continue
        if result.failed and not keep_going:
            result.skipped[tid] = "run stopped after a failure (use --keep-going to continue)"
            continue
        if not _ready(t, todo, result):
            result.skipped[tid] = "upstream not done"
            continue
        progress.update(running=1)
        t0 = time.time()
        try:
            execute_task(t.spec)
        except Exception as e:  # noqa: BLE001 - recorded, reported in the summary
            result.failed[tid] = f"{type(e).__name__}: {e}"
            _skip_downstream(tid, todo, deps, result, f"upstream {tid} failed")
            progress.finished_task(t.spec.stage, None)
            progress.update(failed=1, running=0, last=tid)
        else:
            result.succeeded.append(tid)
            progress.finished_task(t.spec.stage, time.time() - t0)
            progress.update(done=1, running=0, last=tid)


def _run_dask(client, todo, result, progress, keep_going) -> None:
    from distributed import as_completed

    deps = _dependents(todo)
    submitted: dict[str, object] = {}
    run_tag = uuid.uuid4().hex[:8]
    try:  # event times are the scheduler's clock
        since = float(client.run_on_scheduler(time.time)) - 1.0
    except Exception:  # noqa: BLE001 - the summary only
        since = time.time() - 60.0
    futures = as_completed([], with_results=False)
    stop = False

    def submit_ready() -> None:
        for tid, t in todo.items():
            if stop or tid in submitted or tid in result.skipped:
                continue
            if _ready(t, todo, result):
                fut = client.submit(execute_task, t.spec, key=f"v360-{run_tag}-{tid}", pure=False, retries=0,
                                    resources=dict(t.spec.resources) or None)
                submitted[tid] = fut
                futures.add(fut)

    try:
        slots = sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()) or 1
    except Exception:  # noqa: BLE001 - only used for the progress display
        slots = 1
    progress.slots = slots
    submit_ready()
    progress.update(running=min(slots, len(submitted)))
    by_key = {}
    while True:
        by_key.update({f.key: tid for tid, f in submitted.items()})
        try:
            fut = next(futures)
        except StopIteration:
            break
        tid = by_key[fut.key]
        if fut.status == "finished":
            result.succeeded.append(tid)
            done, failed = 1, 0
            try:
                progress.finished_task(todo[tid].spec.stage, fut.result().get("seconds"))
            except Exception:  # noqa: BLE001 - only the ETA depends on it
                progress.finished_task(todo[tid].spec.stage, None)
        else:
            try:
                exc = fut.exception()
                err = f"{type(exc).__name__}: {exc}"
            except Exception as e:  # noqa: BLE001 - e.g. cancelled, lost worker
                err = f"{type(e).__name__}: {e}"
            if fut.status == "cancelled":
                err = "cancelled (worker lost or run stopped)"
            result.failed[tid] = err
            progress.finished_task(todo[tid].spec.stage, None)
            _skip_downstream(tid, todo, deps, result, f"upstream {tid} failed")
            done, failed = 0, 1
            if not keep_going:
                stop = True
        fut.release()
        submit_ready()
        queued = sum(1 for t in submitted if t not in result.succeeded and t not in result.failed)
        progress.update(done=done, failed=failed, running=min(slots, queued), last=tid)
    for tid in todo:
        if tid not in submitted and tid not in result.skipped:
            result.skipped[tid] = ("run stopped after a failure (use --keep-going to continue)" if stop
                                   else "upstream not done")
    _lost_workers(client, since, run_tag, todo, result)
