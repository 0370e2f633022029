"""A real dask cluster of separate processes (`dask scheduler` + `dask worker`s, tests/ on their
PYTHONPATH) on 127.0.0.1, for tests of `v360-build --scheduler`; every process is killed at the end."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .env import env_with_tests


@contextlib.contextmanager
def dask_cluster(tmp: Path, workers: list[list[str]]):
    """Yields the scheduler's address once it is up; one worker per entry of `workers` (extra
    `dask worker` arguments, e.g. ["--resources", "GPU=1"]), each single-threaded. The caller waits
    for its workers (Client.wait_for_workers)."""
    sched_file = tmp / "scheduler.json"
    quiet = dict(env=env_with_tests(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
                               str(sched_file)], **quiet)]
    try:
        deadline = time.time() + 60
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        assert sched_file.exists(), "dask scheduler did not start"
        time.sleep(0.5)  # the file appears before the scheduler listens
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                  "--host", "127.0.0.1", "--no-dashboard"]
        for extra in workers:
            procs.append(subprocess.Popen(worker + list(extra), **quiet))
        yield address
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
