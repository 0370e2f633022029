"""Collecting the report's buildings in parallel, in child processes (`python -m v360.report.pool`).

The report runs after every other task of a build, so the machine's cores are free; one building's
collection (read its shards, make its images) is independent of the others'. Each child collects
whole buildings and hands back each building's result with its images as bytes; the parent alone
writes the images, through its ReportFolder, so the folder's manifest and journal stay exact.
Subprocesses, not multiprocessing: a dask worker process is daemonic and may not start
multiprocessing children. Each child dies with its parent (framework.procs.spawn).
"""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

from v360.errors import TaskError

from .collect import BuildingResult, collect_building


class ImageSink:
    """Stands in for the ReportFolder in a child: keeps each image's bytes instead of writing them."""

    def __init__(self):
        self.files: dict[str, bytes] = {}

    def write_bytes(self, rel: str, data: bytes) -> str:
        self.files[rel] = data
        return rel


def processes_for(n_buildings: int) -> int:
    """How many collecting processes: one per CPU this process may use, at most one per building."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, n_buildings))


def collect_buildings(store, registry, params, all_params: dict, buildings: list[tuple[str, str]], folder, classes,
                      states: dict | None, processes: int) -> list[BuildingResult]:
    """collect_building for each building, in `processes` child processes (1: here, one after another);
    results in the order of `buildings`, their images written into `folder`."""
    if processes <= 1 or len(buildings) <= 1:
        return [collect_building(store, registry, params, all_params, s, b, folder, classes, states)
                for s, b in buildings]
    views = {b: _views(store, *b) for b in buildings}
    shares: list[list[int]] = [[] for _ in range(processes)]
    load = [0] * processes
    for i in sorted(range(len(buildings)), key=lambda i: -views[buildings[i]]):  # largest first, least loaded
        k = load.index(min(load))
        shares[k].append(i)
        load[k] += max(1, views[buildings[i]])
    results: list[BuildingResult | None] = [None] * len(buildings)
    from v360.framework import procs

    with tempfile.TemporaryDirectory(prefix="v360-report-") as tmp:
        running = []
        try:
            for k, share in enumerate(s for s in shares if s):
                jobs = [(store.location, registry, params, all_params, buildings[i], classes,
                         _states_of(states, buildings[i])) for i in share]
                job_file, out_file, log = (Path(tmp) / f"{name}-{k}" for name in ("jobs", "out", "log"))
                job_file.write_bytes(pickle.dumps(list(sys.path)) + pickle.dumps(jobs))  # modules found as here
                with open(log, "wb") as err:
                    proc = procs.spawn([sys.executable, "-m", "v360.report.pool", str(job_file), str(out_file)],
                                       stdout=subprocess.DEVNULL, stderr=err, env=procs.subprocess_env())
                running.append((proc, share, out_file, log))
            for proc, share, out_file, log in running:
                proc.wait()
                if proc.returncode != 0 or not out_file.exists():
                    names = ", ".join(f"{s}/{b}" for s, b in (buildings[i] for i in share))
                    raise TaskError(f"report: the process collecting {names} exited {proc.returncode}: "
                                    f"{log.read_bytes().decode('utf-8', 'replace')[-2000:]}")
                outcome = pickle.loads(out_file.read_bytes())
                if isinstance(outcome, BaseException):
                    raise outcome
                for i, (res, files) in zip(share, outcome):
                    for rel, data in files.items():
                        folder.write_bytes(rel, data)
                    results[i] = res
        finally:
            for proc, *_ in running:
                if proc.poll() is None:
                    procs.kill_tree(proc)
    return results


def _views(store, source: str, building_id: str) -> int:
    try:
        return int(store.building_group(source, building_id).attrs.get("n_views") or 0)
    except KeyError:
        return 0


def _states_of(states: dict | None, building: tuple[str, str]) -> dict | None:
    """The task states of one building's tasks (task ids "<stage>/<source>/<building id>/shard-<k>")."""
    if states is None:
        return None
    mid = f"/{building[0]}/{building[1]}/"
    return {tid: st for tid, st in states.items() if mid in tid}


def _child(job_file: str, out_file: str) -> int:
    from v360.pipeline.store.store import Store
    from v360.framework import procs

    procs.start_watchdog()  # exits once the parent is gone (where PR_SET_PDEATHSIG is not there)

    try:
        out = []
        with open(job_file, "rb") as fh:
            sys.path[:] = pickle.load(fh)  # the parent's: its registry's modules (a test's stages) load here too
            jobs = pickle.load(fh)
        for location, registry, params, all_params, (source, bid), classes, states in jobs:
            sink = ImageSink()
            res = collect_building(Store(location, create=False), registry, params, all_params, source, bid, sink,
                                   classes, states)
            out.append((res, sink.files))
        data = pickle.dumps(out)
    except Exception as e:  # noqa: BLE001 - handed to the parent, which raises it
        try:
            data = pickle.dumps(e)
        except Exception:  # noqa: BLE001 - an error that does not pickle: its text
            data = pickle.dumps(TaskError(f"report: {type(e).__name__}: {e}"))
    Path(out_file).write_bytes(data)
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1], sys.argv[2]))
