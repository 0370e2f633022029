"""The driver's decisions as a state machine: events in, instructions out (no dask, no clock, no IO).

In the style of distributed's worker_state_machine. The loops around it (runner.py: on a dask
cluster, or every task in this process) turn what happened into events, give them to
`Schedule.handle` and carry out the instructions it returns. Everything a run decides is here:
- readiness: a shard task once every upstream task of this run has succeeded (a count per task,
  counted down as they succeed); a dataset-scope task (the report) once every shard task has
  finished, failed or been skipped, dataset tasks one after another in plan order;
- fusion: a shard's ready post-render tasks go as one chain (one dask task, placement.shard_chain);
- placement: a building's scene-affine tasks (its renders) to its worker, with its turn there;
- retries: a task lost with its worker goes again, counted against max_worker_deaths only if it
  was running there;
- keep-going: a failure skips its downstream tasks; without keep_going it also stops the run
  (nothing more is submitted; what was submitted still reports).
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import NamedTuple, Union

from v360.pipeline.plan.plan import PlannedTask
from v360.pipeline.run.placement import fusable, is_dataset_task, scene_affine, shard_chain

STOPPED = "run stopped after a failure (use --keep-going to continue)"
NOT_READY = "upstream not done"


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


# ---------------------------------------------------------------------------------------- events
class TaskFinished(NamedTuple):
    """A task submitted alone succeeded (seconds: its run time where known; marker: its text, object stores)."""
    tid: str
    seconds: float | None = None
    marker: str | None = None


class TaskErred(NamedTuple):
    """A submitted task (or the chain it heads) failed as a whole with `error`."""
    tid: str
    error: str


class ChainFinished(NamedTuple):
    """A chain ran: one (task id, seconds or None, error or None, marker text or None) per task that
    ran, in order (tasks.execute_chain's outcome)."""
    tid: str
    outcome: tuple


class WorkerLost(NamedTuple):
    """A worker died. tid: a submitted task (or chain head) it held, whose future came back lost
    (running: it was executing there, not only queued; deaths: how many deaths that was, the
    scheduler's allowed failures + 1); a settled tid: one the scheduler ran again itself (its log)."""
    worker: str
    tid: str | None = None
    running: bool = True
    deaths: int = 1
    error: str = ""


class Cancel(NamedTuple):
    """The run stops now (interrupted): nothing more is submitted; what is not settled is skipped."""
    reason: str


Event = Union[TaskFinished, TaskErred, ChainFinished, WorkerLost, Cancel]


# ---------------------------------------------------------------------------------- instructions
class Submit(NamedTuple):
    """Run one task as one dask task; worker: its building's worker (a loose restriction), priority its turn there."""
    tid: str
    worker: str | None = None
    priority: int = 0
    attempt: int = 0


class SubmitChain(NamedTuple):
    """Run these tasks of one shard, in order, as one dask task (tasks.execute_chain), keyed by the first."""
    tids: tuple
    attempt: int = 0


class Resubmit(NamedTuple):
    """The same submission again, under a new attempt number (its worker died)."""
    again: Union[Submit, SubmitChain]


class SkipDownstream(NamedTuple):
    """`tid` failed: these tasks that depend on it are skipped (recorded in the result)."""
    tid: str
    skipped: tuple
    why: str


class Tally(NamedTuple):
    """One task finished or failed, for the progress counts (ok: it succeeded)."""
    tid: str
    ok: bool
    seconds: float | None = None


class Finish(NamedTuple):
    """Nothing is in flight and nothing more will be submitted: the result is complete. skipped:
    the tasks never submitted, skipped now."""
    skipped: tuple = ()


Instruction = Union[Submit, SubmitChain, Resubmit, SkipDownstream, Tally, Finish]


class _Readiness:
    """Which tasks may start, kept up to date in time proportional to a finished task's dependents;
    records outcomes in `result`. All membership is in sets."""

    def __init__(self, todo: dict[str, PlannedTask], result: RunResult):
        self.result = result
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

    def initial(self) -> list[str]:
        """The tasks ready before anything ran, in plan order."""
        return [tid for tid, n in self.waiting.items() if n == 0] + self.dataset_ready()

    def _settle(self, tid: str) -> None:
        self.settled.add(tid)
        if tid in self.waiting:
            self.open_shard_tasks -= 1

    def dataset_ready(self) -> list[str]:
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
        return ready + self.dataset_ready()

    def fail(self, tid: str, error: str) -> list[str]:
        """Record a failure and skip what depends on it; returns the tasks skipped."""
        self.result.failed[tid] = error
        self._settle(tid)
        stack, why, skipped = list(self.dependents[tid]), f"upstream {tid} failed", []
        while stack:
            d = stack.pop()
            if d in self.settled:
                continue
            self.skip(d, why)
            skipped.append(d)
            stack.extend(self.dependents[d])
        return skipped

    def skip(self, tid: str, why: str) -> None:
        self.result.skipped[tid] = why
        self._settle(tid)


class Schedule:
    """The run's state: `start()` once, then `handle(*events)` per batch of events; each returns
    the instructions to carry out, in order. window: at most that many submissions in flight, the
    ready ones held in plan order (1: the inline loop); None: every ready task is submitted at once.
    placement: {building: worker} of the scene-affine tasks (placement.building_placement);
    fuse: a shard's ready fusable tasks go as one chain."""

    def __init__(self, todo: dict[str, PlannedTask], result: RunResult | None = None, *, keep_going: bool = False,
                 max_worker_deaths: int = 3, placement: dict[str, str] | None = None, fuse: bool = False,
                 window: int | None = None):
        self.todo, self.result = todo, result if result is not None else RunResult()
        self.keep_going, self.max_worker_deaths, self.fuse, self.window = keep_going, max_worker_deaths, fuse, window
        self.ready = _Readiness(todo, self.result)
        self.placement = dict(placement or {})
        self.rank: dict[str, int] = {}  # a building's turn on its worker (placement lists them in that order)
        per_worker: dict[str, int] = {}
        for b, w in self.placement.items():
            self.rank[b] = per_worker.get(w, 0)
            per_worker[w] = self.rank[b] + 1
        self.shard_tasks: dict[tuple, list[str]] = {}  # (source, building, shard) -> its fusable tasks, plan order
        for tid, t in todo.items():
            if fuse and fusable(t):
                self.shard_tasks.setdefault((t.spec.source, t.spec.building_id, t.spec.shard), []).append(tid)
        self.order = {tid: i for i, tid in enumerate(todo)} if window else {}
        self.held: list[tuple[int, str]] = []  # ready, not yet submitted (window): a heap in plan order
        self.submitted: set[str] = set()  # every task handed to a submission (chain members too)
        self.in_flight: set[str] = set()  # submissions (task or chain head) not yet reported back
        self.chains: dict[str, list[str]] = {}  # chain head -> its tasks
        self.attempts: dict[str, int] = {}
        self.deaths: dict[str, list[str]] = {}  # task id -> workers that died running it
        self.lost: set[str] = set()
        self.retried: set[str] = set()
        self.stopped: str | None = None  # why nothing more is submitted
        self.finished = False
        self._on = {TaskFinished: self._task_finished, TaskErred: self._task_erred, ChainFinished: self._chain_finished,
                    WorkerLost: self._worker_lost, Cancel: self._cancel}

    # ------------------------------------------------------------------------------- the interface
    def start(self) -> list[Instruction]:
        return self._release(self.ready.initial(), [])

    def handle(self, *events: Event) -> list[Instruction]:
        """Record a batch of events; returns what to do. Tasks made ready by the batch are submitted
        after it, unless an event of the batch stopped the run."""
        out: list[Instruction] = []
        ready: list[str] = []
        for ev in events:
            if self.finished and not isinstance(ev, (WorkerLost, Cancel)):
                raise ValueError(f"schedule: {type(ev).__name__} for {ev[0]} after the run finished")
            ready += self._on[type(ev)](ev, out)
        return self._release(ready, out) if not self.finished else out

    # ---------------------------------------------------------------------------------- handlers
    def _task_finished(self, ev: TaskFinished, out: list) -> list[str]:
        self.in_flight.discard(ev.tid)
        out.append(Tally(ev.tid, True, ev.seconds))
        if isinstance(ev.marker, str):
            self.result.markers[ev.tid] = ev.marker
        return self.ready.succeed(ev.tid)

    def _task_erred(self, ev: TaskErred, out: list) -> list[str]:
        self.in_flight.discard(ev.tid)
        out.append(Tally(ev.tid, False, None))
        return self._fail_submission(ev.tid, ev.error, out)

    def _chain_finished(self, ev: ChainFinished, out: list) -> list[str]:
        """What a chain's tasks did, one by one as if each had been a dask task of its own."""
        self.in_flight.discard(ev.tid)
        ready: list[str] = []
        for mid, seconds, err, marker in ev.outcome:
            if err is None:
                ready += self.ready.succeed(mid)
                if isinstance(marker, str):
                    self.result.markers[mid] = marker
            else:
                ready += self._fail(mid, err, out)
                self._stop_after_failure()
            out.append(Tally(mid, err is None, seconds))
        for mid in self.chains.pop(ev.tid):
            if mid not in self.ready.settled:  # not run: the chain stopped after a failure
                self.ready.skip(mid, self.stopped or NOT_READY)
        return ready

    def _worker_lost(self, ev: WorkerLost, out: list) -> list[str]:
        if ev.worker not in self.lost:
            self.lost.add(ev.worker)
            self.result.lost_workers.append(ev.worker)
            # no more tasks tied to it: dask never releases a task restricted to a vanished worker
            # from "no-worker", even with loose restrictions
            self.placement = {b: w for b, w in self.placement.items() if w != ev.worker}
        if ev.tid is None:
            return []
        if ev.tid not in self.in_flight:  # from the scheduler's log: it ran the task again itself
            if ev.running and ev.tid in self.todo:
                self._note_retried([ev.tid])
            return []
        tid = ev.tid
        self.in_flight.discard(tid)
        if ev.running:
            self.deaths.setdefault(tid, []).extend([ev.worker] * ev.deaths)
        deaths = self.deaths.get(tid, [])
        if len(deaths) <= self.max_worker_deaths and not self.stopped:
            if ev.running:  # only queued there (a building's renders): again, uncounted
                self._note_retried(self.chains.get(tid, [tid]))
            self.attempts[tid] = self.attempts.get(tid, 0) + 1
            out.append(Resubmit(self._submission(tid)))
            return []
        if not deaths:  # only queued on the lost worker, and the run is stopping: it never ran
            for mid in self.chains.pop(tid, [tid]):
                if mid not in self.ready.settled:
                    self.ready.skip(mid, self.stopped)
            return []
        err = (f"WorkerLost: {len(deaths)} worker(s) died while running this task "
               f"({', '.join(dict.fromkeys(deaths))}); --max-worker-deaths is {self.max_worker_deaths}; "
               f"last error: {ev.error}")
        out.append(Tally(tid, False, None))
        return self._fail_submission(tid, err, out)

    def _cancel(self, ev: Cancel, out: list) -> list[str]:
        """Stop now: tasks in flight are left to the cluster (their markers say what they did)."""
        self.stopped = self.stopped or ev.reason
        for tid in self.in_flight:
            for mid in self.chains.get(tid, [tid]):
                if mid not in self.ready.settled:
                    self.ready.skip(mid, ev.reason)
        self.in_flight.clear()
        return []

    # ---------------------------------------------------------------------------------- helpers
    def _fail(self, tid: str, err: str, out: list) -> list[str]:
        """Record a failure; returns the tasks that became ready (a dataset task, perhaps)."""
        skipped = self.ready.fail(tid, err)
        if skipped:
            out.append(SkipDownstream(tid, tuple(skipped), f"upstream {tid} failed"))
        return self.ready.dataset_ready()

    def _fail_submission(self, tid: str, err: str, out: list) -> list[str]:
        """A submission failed as a whole: its task, and the rest of its chain (which did not run either)."""
        ready = self._fail(tid, err, out)
        for mid in self.chains.pop(tid, [])[1:]:
            if mid not in self.ready.settled:
                ready += self._fail(mid, err, out)
        self._stop_after_failure()
        return ready

    def _stop_after_failure(self) -> None:
        if not self.keep_going and not self.stopped:
            self.stopped = STOPPED

    def _note_retried(self, tids) -> None:
        for mid in tids:
            if mid not in self.retried:
                self.retried.add(mid)
                self.result.retried.append(mid)

    def _submission(self, tid: str) -> Submit | SubmitChain:
        """A task's submission again: its chain, or the task on its building's worker if that lives."""
        attempt = self.attempts.get(tid, 0)
        self.in_flight.add(tid)
        if tid in self.chains:
            return SubmitChain(tuple(self.chains[tid]), attempt)
        t = self.todo[tid]
        where = self.placement.get(t.building) if scene_affine(t) else None
        return Submit(tid, where, -self.rank[t.building] if where else 0, attempt)

    def _release(self, ready: list[str], out: list) -> list[Instruction]:
        """Submit what became ready (held in plan order where a window limits the submissions in
        flight), or Finish once nothing is in flight and nothing more will go."""
        if not self.stopped:
            fresh = [tid for tid in ready if tid not in self.submitted and tid not in self.ready.settled]
            if self.window is None:
                out += self._submissions(fresh)
            else:
                for tid in fresh:
                    heapq.heappush(self.held, (self.order[tid], tid))
                n = max(0, self.window - len(self.in_flight))
                out += self._submissions([heapq.heappop(self.held)[1] for _ in range(min(n, len(self.held)))])
        if not self.in_flight and not self.finished:
            out.append(self._finish())
        return out

    def _submissions(self, tids: list[str]) -> list[Instruction]:
        """Submissions of ready tasks: fusable ones as chains; scene-affine tasks on their building's
        worker, the k-th task of every building before the (k+1)-th (so no worker sits idle while
        the first building's renders arrive, which work stealing would answer by taking some), each
        with the priority of its building's turn on its worker. Order: affine, chains, the rest."""
        affine, chains, rest, turn = [], [], [], {}
        for tid in tids:
            if tid in self.submitted:  # already in a chain of this batch
                continue
            t = self.todo[tid]
            where = self.placement.get(t.building) if scene_affine(t) else None
            if where:
                turn[t.building] = turn.get(t.building, -1) + 1
                affine.append((turn[t.building], self.rank[t.building], tid, where))
            elif self.fuse and fusable(t):
                chain = shard_chain(self.todo, self.shard_tasks[(t.spec.source, t.spec.building_id, t.spec.shard)],
                                    tid, self.ready.succeeded.__contains__,
                                    lambda m: m in self.submitted or m in self.ready.settled)
                self.chains[tid] = chain
                self.submitted.update(chain)
                chains.append(SubmitChain(tuple(chain)))
            else:
                rest.append(Submit(tid))
            self.submitted.add(tid)
            self.in_flight.add(tid)
        return [Submit(tid, where, -r) for _, r, tid, where in sorted(affine)] + chains + rest

    def _finish(self) -> Finish:
        """Every task not submitted is skipped: the run stopped, or its upstream never succeeded."""
        self.finished = True
        skipped = tuple(tid for tid in self.todo if tid not in self.submitted and tid not in self.ready.settled)
        for tid in skipped:
            self.ready.skip(tid, self.stopped or NOT_READY)
        return Finish(skipped)
