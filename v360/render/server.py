"""Persistent Blender processes, one per pipeline worker thread, reused across shards.

A shard's fixed cost with a fresh process is the process start (importing bpy), the building
load and the scene build, about 7 s on a 1M-face building, plus handing ~35 MB per view back
through a compressed-free npz on disk. Here a `RenderServer` is a `python -m v360.render.worker
--serve` process (v360.render.worker.serve_main) that keeps the scene of the building it last
rendered, so the next shard of that building starts rendering at once; its arrays are written
straight into memory-mapped .npy files in the worker's render temp folder (on /dev/shm where
there is one: memory, no disk) and read in place by the stage wrapper, which writes them to the
store; they are removed right after.

A server is replaced by a fresh process after `render.process_shards` shards, or after a shard
once its resident memory has grown by more than `render.process_max_growth_mb` since its first
shard (Blender's memory goes back to the system when the process exits), or after any failure.
It dies with its parent (v360.framework.procs: PR_SET_PDEATHSIG, own process group, watchdog), and
at this process's normal exit (atexit). Results are bit-identical to a fresh process per shard:
each shard starts from the state of a new scene (shard.render_views), which tests check.
"""
from __future__ import annotations

import atexit
import json
import os
import select
import shutil
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Iterator

import numpy as np

from v360.errors import RenderError

from v360.framework import procs
from .params import OUTPUT_NAMES, RenderParams
from .worker import RenderJob, RenderMeta, log_tail, job_error, subprocess_env

_EXIT_GRACE_S = 5.0


class RenderServer:
    """One persistent render process and the pipes to it."""

    def __init__(self):
        self.dir = procs.new_dir("server-")
        self.log_path = str(self.dir / "blender.log")
        read_fd, write_fd = os.pipe()
        with open(self.log_path, "ab") as log:
            try:
                self.proc = procs.spawn([sys.executable, "-m", "v360.render.worker", "--serve", str(write_fd),
                                         str(self.dir)],
                                        stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                                        pass_fds=(write_fd,), env=subprocess_env())
            finally:
                os.close(write_fd)
        self._read_fd = read_fd
        self._buffer = b""
        self.shards = 0
        self.scene_key: str | None = None
        self.first_rss_kb: int | None = None
        self.closed = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return not self.closed and self.proc.poll() is None

    def rss_kb(self) -> int | None:
        """Resident memory of the process (KiB, from /proc), None where unknown."""
        try:
            with open(f"/proc/{self.proc.pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1])
        except (OSError, ValueError):
            return None
        return None

    def _read_line(self, deadline: float | None) -> bytes | None:
        """One answer line; None when the process closed the pipe (it died). Raises TimeoutError."""
        while b"\n" not in self._buffer:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if wait is not None and wait == 0.0:
                raise TimeoutError
            ready, _, _ = select.select([self._read_fd], [], [], wait if wait is not None else 5.0)
            if not ready:
                continue
            chunk = os.read(self._read_fd, 65536)
            if not chunk:
                return None
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line

    def render(self, job: RenderJob, timeout_s: float | None) -> tuple[dict[str, np.ndarray], RenderMeta, Path]:
        """Render one shard; returns (arrays as read-only memory maps shaped (V, 4) + per-camera
        shape, meta, the folder holding the maps: the caller removes it when done with them).
        On any failure the process is closed and the error raised (SourceError as it was)."""
        out_dir = Path(procs.new_dir("shard-"))
        log_from = os.path.getsize(self.log_path)
        try:
            request = json.dumps({"job": asdict(job), "out_dir": str(out_dir)}) + "\n"
            try:
                self.proc.stdin.write(request.encode("utf-8"))
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError):
                pass  # it died; the answer read below says so
            deadline = time.monotonic() + timeout_s if timeout_s else None
            try:
                line = self._read_line(deadline)
            except TimeoutError:
                self.close()
                raise RenderError(f"render of {job.name} timed out after {timeout_s} s; log tail:\n"
                                  f"{log_tail(self.log_path, start=log_from)}") from None
            if line is None:
                self.close()
                raise job_error(job, self.proc.returncode, None, self.log_path, log_from=log_from)
            answer = json.loads(line)
            if not answer.get("ok"):
                self.close()
                raise job_error(job, self.proc.returncode, None, self.log_path, record=answer.get("error"),
                                log_from=log_from)
            lead = tuple(answer["lead"])
            arrays = {}
            for name in OUTPUT_NAMES:
                arr = np.load(out_dir / f"{name}.npy", mmap_mode="r", allow_pickle=False)
                arrays[name] = arr.reshape(lead + arr.shape[1:])
            self.shards += 1
            self.scene_key = job.scene_key()
            return arrays, RenderMeta.from_dict(answer["meta"]), out_dir
        except BaseException:
            shutil.rmtree(out_dir, ignore_errors=True)
            if not isinstance(sys.exc_info()[1], Exception):  # KeyboardInterrupt and the like
                self.close()
            raise

    def close(self) -> None:
        """Stop the process (asked to exit, killed after a grace time) and remove its folder."""
        if self.closed:
            return
        self.closed = True
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(b'{"op": "exit"}\n')
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                pass
        try:
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        procs.kill_tree(self.proc, grace_s=_EXIT_GRACE_S)
        os.close(self._read_fd)
        shutil.rmtree(self.dir, ignore_errors=True)


class _Pool:
    """Idle servers of this process; a render takes one (preferring one holding its scene)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.idle: list[RenderServer] = []
        self.started = 0  # servers started by this process (tests and the bench read it)

    def acquire(self, scene_key: str) -> RenderServer:
        with self.lock:
            for s in [s for s in self.idle if not s.alive()]:
                self.idle.remove(s)
                s.close()
            for s in self.idle:
                if s.scene_key == scene_key:
                    self.idle.remove(s)
                    return s
            if self.idle:
                return self.idle.pop()
            self.started += 1
        return RenderServer()

    def release(self, server: RenderServer, params: RenderParams) -> None:
        """Back to the pool, or closed when it is due for recycling."""
        if not server.alive():
            server.close()
            return
        rss = server.rss_kb()
        if server.first_rss_kb is None:
            server.first_rss_kb = rss
        grown_mb = ((rss - server.first_rss_kb) / 1024.0) if (rss is not None and server.first_rss_kb) else 0.0
        if server.shards >= params.process_shards or (
                params.process_max_growth_mb and grown_mb > params.process_max_growth_mb):
            server.close()
            return
        with self.lock:
            self.idle.append(server)

    def close_all(self) -> None:
        with self.lock:
            idle, self.idle = self.idle, []
        for s in idle:
            s.close()


POOL = _Pool()
atexit.register(POOL.close_all)


@contextmanager
def render_shard(job: RenderJob, params: RenderParams) -> Iterator[tuple[dict[str, np.ndarray], RenderMeta]]:
    """Render one shard on a persistent server of this process; yields (arrays, meta) with the
    arrays as read-only memory maps, valid inside the `with` block only."""
    procs.sweep_stale()  # folders left by killed workers on this host
    server = POOL.acquire(job.scene_key())
    try:
        arrays, meta, out_dir = server.render(job, params.timeout_s or None)
    except BaseException:
        server.close()
        raise
    try:
        yield arrays, meta
    finally:
        del arrays
        shutil.rmtree(out_dir, ignore_errors=True)
        POOL.release(server, params)
