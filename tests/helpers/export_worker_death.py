"""Worker preload for tests/test_export.py: the first export job on any worker of the cluster runs
to its end (its files and part journal written) and then its worker dies (os._exit) before the
result is sent, once per $V360_TEST_DEATH_DIR (a flag file there, created exclusively)."""
from __future__ import annotations

import os


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload hook's signature
    from v360.export import jobs

    real = jobs.run_job

    def run_job_then_die_once(job):
        result = real(job)
        try:
            fd = os.open(os.path.join(os.environ["V360_TEST_DEATH_DIR"], "died"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return result
        os.close(fd)
        os._exit(1)

    jobs.run_job = run_job_then_die_once  # the driver submits jobs.run_job by name: this one runs
