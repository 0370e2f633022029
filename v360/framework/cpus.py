"""Which CPUs a Blender render process may run on.

Why: Blender's task scheduler (oneTBB) sizes its thread pool from the CPUs the process may use when
it first runs parallel work, whatever `render.threads` says, and its idle threads spin. With two
pipeline workers on two cores, each worker's Blender process then kept threads spinning on both
cores while the other worker ran its numpy stages: at the rehearsal's size every post-render task
took about 5x its time alone, and the whole build ran slower on two workers than inline (measured,
bench/README.md, issue 17). So a render process whose thread count is the pipeline's share per
worker ($V360_THREADS_PER_WORKER, the cores over the workers; `render.threads` = 0 resolves to it)
is held to that many CPUs before Blender loads: worker slot k gets the k-th block of them, so the
workers' Blender processes do not share CPUs. Another thread count, or one that is not below the
CPUs available, leaves the process free.
"""
from __future__ import annotations

import os
import zlib

SLOT_ENV = "V360_WORKER_SLOT"


def worker_slot() -> int:
    """This process's place among the pipeline's workers: a local dask worker's name (0, 1, ...;
    another name: a number derived from it), else 0 (the driver itself, --workers 0)."""
    try:
        from distributed import get_worker

        name = get_worker().name
    except (ImportError, ValueError):
        return 0
    try:
        return max(0, int(name))
    except (TypeError, ValueError):
        return zlib.crc32(str(name).encode())


def render_cpus(threads: int, slot: int, allowed: list[int]) -> list[int] | None:
    """The CPUs of worker `slot`'s render process: block `slot` of `threads` CPUs out of `allowed`
    (wrapping around), None when the process should stay free (threads 0 or not below len(allowed))."""
    allowed = sorted(allowed)
    if threads <= 0 or threads >= len(allowed):
        return None
    start = (slot * threads) % len(allowed)
    return [allowed[(start + i) % len(allowed)] for i in range(threads)]


_held: tuple = ()  # (the CPUs held to, or None) once decided in this process


def hold_render_cpus(threads: int) -> list[int] | None:
    """In a render subprocess, before Blender loads: hold it to its worker's CPUs (render_cpus of
    `threads` and $V360_WORKER_SLOT) when `threads` (render.threads as resolved for the job) is the
    pipeline's share per worker ($V360_THREADS_PER_WORKER); another count leaves it free. Decided
    once per process (Blender's pool is sized once); returns the CPUs held to, or None."""
    global _held
    if _held:
        return _held[0]
    cpus = None
    try:
        share = int(os.environ.get("V360_THREADS_PER_WORKER", "0") or 0)
        slot = int(os.environ.get(SLOT_ENV, "0") or 0)
    except ValueError:
        share = 0
    if threads > 0 and threads == share and hasattr(os, "sched_setaffinity"):
        cpus = render_cpus(threads, slot, list(os.sched_getaffinity(0)))
        if cpus is not None:
            os.sched_setaffinity(0, cpus)
    _held = (cpus,)
    return cpus
