"""The driver's state machine (v360/pipeline/run/schedule.py) driven by event sequences, with no cluster:
readiness, chains, worker deaths under max_worker_deaths, keep-going, the dataset task, cancel.

The real-cluster versions of these cases are in tests/test_driver.py and tests/test_worker_death.py."""
from __future__ import annotations

import pytest

from v360.pipeline.plan.plan import PlannedTask
from v360.pipeline.run.schedule import (STOPPED, Cancel, ChainFinished, Finish, Resubmit, Schedule,
                                    SkipDownstream, Submit, SubmitChain, Tally, TaskErred, TaskFinished,
                                    WorkerLost)
from v360.pipeline.plan.plan import TaskSpec

CHAIN = ("render", "matte", "crf", "edge")


def _task(stage, building, shard, ups=()) -> PlannedTask:
    source, bid = (None, None) if building is None else ("synthetic", building)
    spec = TaskSpec(stage=stage, source=source, building_id=bid, shard=shard, view_start=0, view_stop=1,
                    key="k", upstream=(), store="", registry="", params={}, dims={},
                    scope="dataset" if building is None else "shard")
    return PlannedTask(spec=spec, upstream_ids=list(ups), action="run", reason="missing",
                       building=None if building is None else f"synthetic/{building}")


def _todo(buildings=("a", "b"), shards=1, stages=CHAIN) -> dict[str, PlannedTask]:
    """Plan order as the planner makes it: stage by stage, then the report over the last stage."""
    todo: dict[str, PlannedTask] = {}
    for i, stage in enumerate(stages):
        for b in buildings:
            for k in range(shards):
                ups = [f"{stages[i - 1]}/synthetic/{b}/shard-{k}"] if i else []
                t = _task(stage, b, k, ups)
                todo[t.id] = t
    rep = _task("report", None, None, ups=[t for t in todo if t.startswith(stages[-1] + "/")])
    todo[rep.id] = rep
    return todo


def tid(stage, b, k=0) -> str:
    return f"{stage}/synthetic/{b}/shard-{k}"


def _submitted(instructions) -> list[str]:
    """Task ids of the submissions among instructions (a chain by its first task)."""
    out = []
    for ins in instructions:
        ins = ins.again if isinstance(ins, Resubmit) else ins
        if isinstance(ins, Submit):
            out.append(ins.tid)
        elif isinstance(ins, SubmitChain):
            out.append(ins.tids[0])
    return out


def _run_all(sched: Schedule, outcome=lambda s: TaskFinished(s)) -> list:
    """A cluster that finishes every submission in submission order (chains: every task ok), one
    event per batch; `outcome(task id)` says what a single task's event is. Returns every instruction."""
    seen = sched.start()
    queue = list(seen)
    while queue:
        ins = queue.pop(0)
        ins = ins.again if isinstance(ins, Resubmit) else ins
        if isinstance(ins, SubmitChain):
            new = sched.handle(ChainFinished(ins.tids[0], tuple((m, 0.0, None, None) for m in ins.tids)))
        elif isinstance(ins, Submit):
            new = sched.handle(outcome(ins.tid))
        else:
            continue
        seen += new
        queue += new
    return seen


def _settled_once(todo, result):
    got = list(result.succeeded) + list(result.failed) + list(result.skipped)
    assert sorted(got) == sorted(todo), "every task settles exactly once"


def test_every_task_runs_once_and_the_report_last():
    todo = _todo(shards=2)
    sched = Schedule(todo)
    seen = _run_all(sched)
    subs = _submitted(seen)
    assert sorted(subs) == sorted(todo) and subs[-1] == "report"
    assert isinstance(seen[-1], Finish) and seen[-1].skipped == ()
    assert sched.result.ok and sched.finished
    _settled_once(todo, sched.result)


def test_a_worker_lost_twice_is_resubmitted_then_done():
    todo = _todo(buildings=("a",), stages=("render", "matte"))
    sched = Schedule(todo, max_worker_deaths=3)
    r = tid("render", "a")
    assert sched.start() == [Submit(r)]
    assert sched.handle(WorkerLost("tcp://w1", r, error="KilledWorker: x")) == [Resubmit(Submit(r, attempt=1))]
    assert sched.handle(WorkerLost("tcp://w2", r, error="KilledWorker: y")) == [Resubmit(Submit(r, attempt=2))]
    out = sched.handle(TaskFinished(r, 1.5))
    assert out == [Tally(r, True, 1.5), Submit(tid("matte", "a"))]
    assert sched.result.lost_workers == ["tcp://w1", "tcp://w2"]
    assert sched.result.retried == [r]  # once, however often
    assert sched.result.succeeded == [r] and not sched.result.failed


def test_past_max_worker_deaths_the_task_fails_naming_the_workers():
    todo = _todo(stages=("render", "matte"))
    sched = Schedule(todo, max_worker_deaths=1, keep_going=True)
    ra, rb = tid("render", "a"), tid("render", "b")
    sched.start()
    assert sched.handle(WorkerLost("tcp://w1", ra, error="KilledWorker: x")) == [Resubmit(Submit(ra, attempt=1))]
    out = sched.handle(WorkerLost("tcp://w2", ra, error="KilledWorker: y"))
    assert out[0] == Tally(ra, False, None)
    assert out[1] == SkipDownstream(ra, (tid("matte", "a"),), f"upstream {ra} failed")
    err = sched.result.failed[ra]
    assert err == ("WorkerLost: 2 worker(s) died while running this task (tcp://w1, tcp://w2); "
                   "--max-worker-deaths is 1; last error: KilledWorker: y")
    # the other building goes on (keep-going), and the report runs over the partial results
    assert _submitted(sched.handle(TaskFinished(rb))) == [tid("matte", "b")]
    assert _submitted(sched.handle(TaskFinished(tid("matte", "b")))) == ["report"]
    assert isinstance(sched.handle(TaskFinished("report"))[-1], Finish)
    _settled_once(todo, sched.result)


def test_a_task_only_queued_on_the_lost_worker_goes_again_uncounted_and_off_that_worker():
    todo = _todo(buildings=("a", "b"), shards=2, stages=("render",))
    place = {"synthetic/a": "tcp://w1", "synthetic/b": "tcp://w2"}
    sched = Schedule(todo, max_worker_deaths=0, placement=place)
    first = sched.start()
    # the k-th render of every building before the (k+1)-th, each with its building's turn on its worker
    assert first == [Submit(tid("render", "a", 0), "tcp://w1", 0), Submit(tid("render", "b", 0), "tcp://w2", 0),
                     Submit(tid("render", "a", 1), "tcp://w1", 0), Submit(tid("render", "b", 1), "tcp://w2", 0)]
    out = sched.handle(WorkerLost("tcp://w1", tid("render", "a", 1), running=False))
    assert out == [Resubmit(Submit(tid("render", "a", 1), None, 0, 1))]  # w1 is gone: no longer tied to it
    assert sched.result.retried == [] and sched.result.lost_workers == ["tcp://w1"]
    # running there: with max_worker_deaths=0 that is a failure at once
    sched.handle(WorkerLost("tcp://w1", tid("render", "a", 0), running=True, error="KilledWorker: z"))
    assert "1 worker(s) died while running this task (tcp://w1)" in sched.result.failed[tid("render", "a", 0)]


def test_a_chain_that_fails_midway_without_keep_going_stops_the_run():
    todo = _todo(buildings=("a", "b"), stages=CHAIN)
    sched = Schedule(todo, fuse=True, keep_going=False)
    ra, rb = tid("render", "a"), tid("render", "b")
    assert sched.start() == [Submit(ra), Submit(rb)]
    chain = (tid("matte", "a"), tid("crf", "a"), tid("edge", "a"))
    assert sched.handle(TaskFinished(ra)) == [Tally(ra, True, None), SubmitChain(chain)]
    out = sched.handle(ChainFinished(chain[0], ((chain[0], 0.2, None, "marker text"),
                                                (chain[1], None, "RuntimeError: crf broke", None))))
    assert out == [Tally(chain[0], True, 0.2), SkipDownstream(chain[1], (chain[2],), f"upstream {chain[1]} failed"),
                   Tally(chain[1], False, None)]
    r = sched.result
    assert r.succeeded == [ra, chain[0]] and r.failed == {chain[1]: "RuntimeError: crf broke"}
    assert r.skipped == {chain[2]: f"upstream {chain[1]} failed"} and r.markers == {chain[0]: "marker text"}
    # b's render was in flight: it still reports, but nothing more is submitted
    out = sched.handle(TaskFinished(rb))
    assert _submitted(out) == [] and isinstance(out[-1], Finish)
    assert set(out[-1].skipped) == {tid("matte", "b"), tid("crf", "b"), tid("edge", "b"), "report"}
    assert all(r.skipped[t] == STOPPED for t in out[-1].skipped)
    _settled_once(todo, r)


def test_a_chain_that_stopped_after_a_failure_skips_its_tasks_that_did_not_run():
    """execute_chain without keep-going stops at a failure: a later task of the chain that does not
    depend on the failed one did not run either."""
    todo = {}
    for t in (_task("render", "a", 0), _task("matte", "a", 0, [tid("render", "a")]),
              _task("crf", "a", 0, [tid("matte", "a")]), _task("side", "a", 0, [tid("render", "a")])):
        todo[t.id] = t
    sched = Schedule(todo, fuse=True)
    sched.start()
    out = sched.handle(TaskFinished(tid("render", "a")))
    chain = (tid("matte", "a"), tid("crf", "a"), tid("side", "a"))
    assert out[-1] == SubmitChain(chain)
    out = sched.handle(ChainFinished(chain[0], ((chain[0], None, "ValueError: v", None),)))
    assert sched.result.skipped == {chain[1]: f"upstream {chain[0]} failed", chain[2]: STOPPED}
    assert isinstance(out[-1], Finish)


def test_a_chain_lost_with_its_worker_goes_again_as_a_chain_and_fails_whole_past_the_limit():
    todo = _todo(buildings=("a",), stages=CHAIN)
    sched = Schedule(todo, fuse=True, max_worker_deaths=1, keep_going=True)
    sched.start()
    chain = (tid("matte", "a"), tid("crf", "a"), tid("edge", "a"))
    sched.handle(TaskFinished(tid("render", "a")))
    assert sched.handle(WorkerLost("tcp://w1", chain[0])) == [Resubmit(SubmitChain(chain, 1))]
    assert sched.result.retried == list(chain)  # every task of the chain ran again
    out = sched.handle(WorkerLost("tcp://w2", chain[0], error="KilledWorker: k"))
    assert list(sched.result.failed) == [chain[0]]  # the rest of its chain depends on it: skipped
    assert sched.result.failed[chain[0]].startswith("WorkerLost: 2 worker(s) died while running this task")
    assert sched.result.skipped == {m: f"upstream {chain[0]} failed" for m in chain[1:]}
    assert _submitted(out) == ["report"]  # keep-going: the report still runs


def test_keep_going_with_a_failed_building_skips_only_its_downstream():
    todo = _todo(buildings=("a", "b", "c"), shards=2, stages=("render", "matte", "crf"))
    sched = Schedule(todo, keep_going=True)
    failing = {tid("render", "b", 1), tid("matte", "c", 0)}
    seen = _run_all(sched, lambda t: TaskErred(t, "RuntimeError: x") if t in failing else TaskFinished(t))
    r = sched.result
    assert set(r.failed) == failing
    assert r.skipped == {tid("matte", "b", 1): f"upstream {tid('render', 'b', 1)} failed",
                         tid("crf", "b", 1): f"upstream {tid('render', 'b', 1)} failed",
                         tid("crf", "c", 0): f"upstream {tid('matte', 'c', 0)} failed"}
    assert "report" in r.succeeded and _submitted(seen)[-1] == "report"
    assert sum(isinstance(i, Tally) and not i.ok for i in seen) == 2
    assert seen[-1] == Finish(())
    _settled_once(todo, r)


def test_without_keep_going_a_failure_skips_what_was_not_yet_submitted():
    todo = _todo(buildings=("a", "b"), stages=("render", "matte"))
    sched = Schedule(todo)
    seen = _run_all(sched, lambda t: TaskErred(t, "RuntimeError: x") if t == tid("render", "a") else TaskFinished(t))
    r = sched.result
    assert r.failed == {tid("render", "a"): "RuntimeError: x"}
    assert r.succeeded == [tid("render", "b")]  # it was in flight: its success counts
    assert r.skipped == {tid("matte", "a"): f"upstream {tid('render', 'a')} failed",
                         tid("matte", "b"): STOPPED, "report": STOPPED}
    assert seen[-1] == Finish((tid("matte", "b"), "report"))


def test_a_lost_worker_after_the_last_task_changes_nothing_but_the_summary():
    todo = _todo(buildings=("a",), stages=("render",))
    sched = Schedule(todo)
    seen = _run_all(sched)
    assert isinstance(seen[-1], Finish)
    # the scheduler's log, read after the run: a worker removed, and a task it had rerun itself
    assert sched.handle(WorkerLost("tcp://w3"), WorkerLost("tcp://w3", tid("render", "a"))) == []
    assert sched.result.lost_workers == ["tcp://w3"] and sched.result.retried == [tid("render", "a")]
    assert sched.result.ok and sched.result.succeeded == [tid("render", "a"), "report"]
    with pytest.raises(ValueError, match="after the run finished"):
        sched.handle(TaskFinished("report"))


def test_cancel_stops_at_once_and_settles_everything():
    todo = _todo(buildings=("a", "b"), stages=("render", "matte"))
    sched = Schedule(todo)
    sched.start()
    sched.handle(TaskFinished(tid("render", "a")))  # matte a goes; render b still in flight
    out = sched.handle(Cancel("run interrupted"))
    assert out == [Finish((tid("matte", "b"), "report"))]
    r = sched.result
    assert r.succeeded == [tid("render", "a")]
    assert r.skipped == {tid("render", "b"): "run interrupted", tid("matte", "a"): "run interrupted",
                         tid("matte", "b"): "run interrupted", "report": "run interrupted"}
    _settled_once(todo, r)


def test_a_lost_worker_while_stopping_fails_or_skips_its_task_but_never_resubmits():
    todo = _todo(buildings=("a", "b", "c"), stages=("render",))
    sched = Schedule(todo)
    sched.start()
    sched.handle(TaskErred(tid("render", "a"), "RuntimeError: x"))  # the run stops
    assert sched.handle(WorkerLost("tcp://w1", tid("render", "b"), running=False)) == []
    assert sched.result.skipped[tid("render", "b")] == STOPPED  # it never ran
    out = sched.handle(WorkerLost("tcp://w1", tid("render", "c"), running=True, error="KilledWorker: k"))
    assert _submitted(out) == [] and isinstance(out[-1], Finish)
    assert sched.result.failed[tid("render", "c")].startswith("WorkerLost: 1 worker(s) died")


def test_a_window_of_one_runs_in_plan_order_like_the_inline_loop():
    todo = _todo(buildings=("a", "b"), shards=2, stages=("render", "matte", "crf"))
    first = tid("render", "a", 0)
    assert Schedule(todo, window=1).start() == [Submit(first)]  # one at a time
    sched = Schedule(todo, window=1)
    seen = _run_all(sched)
    assert _submitted(seen) == list(todo)
    # without keep-going the first failure stops the inline run: nothing after it runs
    sched = Schedule(todo, window=1)
    seen = _run_all(sched, lambda t: TaskErred(t, "E: e") if t == tid("render", "a", 1) else TaskFinished(t))
    assert _submitted(seen) == [first, tid("render", "a", 1)]
    assert sched.result.succeeded == [first] and len(sched.result.skipped) == len(todo) - 2
    sched = Schedule(todo, window=1, keep_going=True)
    seen = _run_all(sched, lambda t: TaskErred(t, "E: e") if t == tid("matte", "a", 1) else TaskFinished(t))
    assert _submitted(seen) == [t for t in todo if t not in (tid("crf", "a", 1),)]
    assert sched.result.skipped == {tid("crf", "a", 1): f"upstream {tid('matte', 'a', 1)} failed"}


def test_a_task_whose_upstream_is_outside_the_run_is_not_waited_for():
    matte = _task("matte", "a", 0, ups=["render/synthetic/a/shard-0"])  # its render was done before the run
    sched = Schedule({matte.id: matte})
    assert sched.start() == [Submit(matte.id)]
    assert sched.handle(TaskFinished(matte.id)) == [Tally(matte.id, True, None), Finish(())]
