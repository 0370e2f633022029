"""Where the export's jobs run: in the driver (`run_here`), or on dask (`ClusterStart`, `run_on_dask`),
and how units are cut into jobs (`guided_batches`).

The local cluster starts in a thread of its own while the driver plans the export (the store's
index and verdicts: about as long as the cluster's start), and its workers import what the jobs
use and open the run's dataset before the first job (`jobs.warm`). Jobs are cut by guided
self-scheduling: each is a run of consecutive shards holding about a (2 x slots)th of the views
not yet given out (at most MAX_JOB_VIEWS, at least one shard), so the first jobs are large (few
dask tasks: the scheduler's and driver's CPU per task is taken from the workers once every core is
busy) and the last ones one shard each (the workers end together). Measured in bench/README.md,
"bench/export.py".
"""
from __future__ import annotations

import contextlib
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

from v360.export import files as F
from v360.export.jobs import ExportJob, run_job, use_dataset, warm

MAX_JOB_ATTEMPTS = 3  # a job whose worker died is submitted again, up to this many attempts in all
MAX_JOB_VIEWS = 32    # the most units in one job: the progress bar moves at least every 32 units


def guided_batches(sizes: list[int], slots: int, most: int = MAX_JOB_VIEWS) -> list[tuple[int, int]]:
    """Cut groups of `sizes` units (in order) into consecutive runs [(start, stop), ...]: each run
    takes groups while it stays within max(1, min(most, ceil(remaining / (2 * slots)))) units, and
    at least one group (module docstring)."""
    out, i, remaining = [], 0, sum(sizes)
    while i < len(sizes):
        target = max(1, min(most, math.ceil(remaining / (2 * max(1, slots)))))
        j, n = i + 1, sizes[i]
        while j < len(sizes) and n + sizes[j] <= target:
            n += sizes[j]
            j += 1
        out.append((i, j))
        remaining -= n
        i = j
    return out


def run_here(jobs: list, ds, done) -> None:
    """Every job in this process, in order, reading through the export's open dataset `ds`."""
    from v360.reader import ReaderError

    if jobs:
        use_dataset(jobs[0].run, jobs[0].store, ds)
    for job in jobs:
        try:
            done(job, run_job(job), None)
        except (F.ExportError, ReaderError, OSError, ValueError) as e:
            done(job, None, f"{type(e).__name__}: {e}")


class ClusterStart:
    """A dask client (runner.dask_client: a local cluster of `workers` processes, or `scheduler`),
    started in a thread while the caller goes on. `client()` waits for it; `close()` closes whatever
    was started (also after a failed start). `warm` = (run, store): each local worker runs
    jobs.warm(run, store) once it is up."""

    def __init__(self, workers: int, scheduler: str | None, *, quiet: bool, warm: tuple | None = None):
        self._stack = contextlib.ExitStack()
        self._t0 = time.perf_counter()
        self.start_s: float | None = None  # seconds until the client was connected
        self.wait_s = 0.0                   # of them, the seconds client() waited
        self._warmups: list = []            # the futures of the workers' warm-up tasks (kept until close)
        if not scheduler:
            from v360.pipeline.run.runner import local_worker_environment

            local_worker_environment(max(1, workers))  # here, not beside this thread's other work
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="v360-export-cluster")
        self._future = self._pool.submit(self._start, workers, scheduler, quiet, warm)

    def _start(self, workers, scheduler, quiet, warm_args):
        import dask
        import distributed  # noqa: F401 - its config defaults first: a config.set before would drop them on exit

        from v360.pipeline.run.runner import dask_client

        # the workers' statistical profiler samples every thread's stack every 10 ms: CPU the jobs need
        # (runner.dask_client also starts local workers without dask's MALLOC_TRIM_THRESHOLD_)
        self._stack.enter_context(dask.config.set({"distributed.worker.profile.enabled": False}))
        client = self._stack.enter_context(dask_client(max(1, workers), scheduler, quiet=quiet))
        self.start_s = round(time.perf_counter() - self._t0, 3)
        if warm_args is not None and not scheduler:
            # a task on each worker, ahead of the jobs, in the thread the jobs run in (client.run would
            # run it in the worker's event loop thread)
            self._warmups = [client.submit(warm, *warm_args, workers=[w], allow_other_workers=False, pure=False,
                                           key=f"v360-export-warm-{warm_args[0]}-{i}")
                             for i, w in enumerate(client.scheduler_info()["workers"])]
        return client

    def client(self):
        t = time.perf_counter()
        try:
            return self._future.result()
        finally:
            self.wait_s = round(time.perf_counter() - t, 3)

    def close(self) -> None:
        with contextlib.suppress(BaseException):
            self._future.result()  # a start still under way is waited for, then closed
        self._warmups.clear()
        self._stack.close()
        self._pool.shutdown()


def run_on_dask(jobs: list, client, folder, done) -> None:
    """Run the jobs on the dask `client`; `done(job, result, error)` as each ends. A job whose
    worker died is submitted again (a new part journal) up to MAX_JOB_ATTEMPTS attempts."""
    from distributed import KilledWorker, as_completed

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
            # the new attempt finds the files the dead one wrote holding the same bytes: skipped; the
            # dead attempt's part journal is folded with the others at the end (its names stay v360's)
            submit(replace(job, part=folder.new_part(job.part.rsplit("/", 1)[-1].split("-", 1)[0])))
            continue
        why = "worker died" if isinstance(exc, KilledWorker) else ""
        done(job, None, f"{type(exc).__name__}: {exc}" + (f" ({why} {attempts[first]} times)" if why else ""))
