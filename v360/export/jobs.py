"""Export jobs: the units of a run of consecutive shards (parallel.guided_batches), read, converted,
encoded and written by one process (a dask worker, or the driver with --workers 0).

A job is pure data (`ExportJob`: where the store and the folder are, its units, which of its file
names are v360's already, its part journal) and `run_job` returns what it did (`JobResult`): per
unit a record, an exclusion or a failure, the files written and skipped, and the seconds of each
phase (read, convert, encode, write). Writing goes through files.PartWriter (files.py).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

from v360.export import files as F
from v360.export.formats import FORMATS, Format
from v360.layout.corners import CornerError

PHASES = ("read", "convert", "encode", "write")


@dataclass(frozen=True)
class ExportJob:
    store: str                 # the store's location (an absolute path or a URL)
    fmt: str                   # a FORMATS key
    out: str                   # the export folder (absolute)
    units: tuple               # ((index, unit, label), ...): index in the export's unit order
    owned: frozenset           # the names of these units' files that are v360's already
    part: str                  # this attempt's part journal (files.PartWriter)
    run: str                   # the export run's id (a worker keeps one dataset per run)
    path_prefix: str = ""      # 3d60 --absolute-paths
    exr_compression: str | None = None  # None: files.EXR_COMPRESSION


@dataclass
class JobResult:
    part: str
    records: list = field(default_factory=list)    # [(index, record)]
    excluded: list = field(default_factory=list)   # [(index, label, reason)]
    failed: list = field(default_factory=list)     # [(index, label, reason)]
    written: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    seconds: dict = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))      # wall, per phase
    cpu_seconds: dict = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))  # this thread's CPU
    process_cpu_s: float = 0.0  # the CPU of the whole process while the job ran (zarr's threads included)


_DATASET: dict = {}  # (run, store) -> the V360Dataset a worker process keeps for the run's jobs


def _dataset(run: str, store: str):
    from v360.reader import open_dataset

    key = (run, store)
    if key not in _DATASET:
        _DATASET.clear()  # one run at a time per process: an earlier run's judgements are dropped
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the driver reports damaged buildings
            _DATASET[key] = open_dataset(store)
    return _DATASET[key]


def warm(run: str, store: str) -> None:
    """Import what jobs use and open export run `run`'s dataset in this process (a local worker,
    while the driver plans): its first job then starts at once. Failures are the jobs' to report."""
    F.opencv()
    _dataset(run, store)


def use_dataset(run: str, store: str, ds) -> None:
    """Let this process's jobs of export run `run` read through the open dataset `ds` (--workers 0)."""
    _DATASET.clear()
    _DATASET[(run, store)] = ds


def format_of(name: str, path_prefix: str = "") -> Format:
    fmt = FORMATS[name]
    return fmt.with_absolute_paths(path_prefix.rstrip("/")) if path_prefix else fmt


def run_job(job: ExportJob) -> JobResult:
    """Export the units of `job` (module docstring). A unit that fails is named in the result; the
    job raises only when it cannot start (the folder cannot be seen or its part journal created)."""
    from v360.reader import ReaderError

    fmt = format_of(job.fmt, job.path_prefix)
    result = JobResult(part=job.part)
    sec, cpu = result.seconds, result.cpu_seconds
    clock = [time.perf_counter(), time.thread_time()]

    def lap(phase: str) -> None:  # the time since the last lap goes to `phase`
        now = (time.perf_counter(), time.thread_time())
        sec[phase] += now[0] - clock[0]
        cpu[phase] += now[1] - clock[1]
        clock[:] = now
    writer = F.PartWriter(job.out, fmt.name, job.owned, job.part)
    cpu0 = time.process_time()
    try:
        ds = _dataset(job.run, job.store)
        for index, unit, label in job.units:
            try:
                clock[:] = (time.perf_counter(), time.thread_time())
                meta = ds.building(unit[0])
                cams = fmt.cameras if fmt.per_view else (unit[2],)
                samples = {c: ds.sample(unit[0], unit[1], c, arrays=list(fmt.arrays)) for c in cams}
                lap("read")
                items, rec = fmt.unit_items(meta, unit, samples)
                lap("convert")
                files = [(rel, F.encode(kind, payload, job.exr_compression)) for rel, kind, payload in items]
                lap("encode")
                for rel, data in files:
                    (result.written if writer.write(rel, data) == "written" else result.skipped).append(rel)
                lap("write")
                rec.update({"source": meta.source, "building_id": meta.building_id, "view": int(unit[1]),
                            "scan_name": samples[cams[0]]["scan_name"], "cameras": list(cams)})
                result.records.append((index, rec))
            except CornerError as e:
                result.excluded.append((index, label, f"no Manhattan wall corners: {e}"))
            except (F.ExportError, ReaderError, OSError, ValueError) as e:
                result.failed.append((index, label, f"{type(e).__name__}: {e}"))
    finally:
        writer.close()
        result.process_cpu_s = time.process_time() - cpu0
    return result
