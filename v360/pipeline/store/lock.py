"""One build per store: an OS lock on `<store>/_v360/build.lock` held for the whole of a writing run.

Local paths: `fcntl.flock` (exclusive, non-blocking) on a file inside the store's own state folder.
The kernel drops the lock when the holding process dies, `kill -9` included, so a lock never outlives
its holder and needs no manual recovery. The holder writes who it is (host, pid, start time, command)
into the lock file, so a second run can refuse at once naming the holder. The lock file itself is
never deleted (deleting a flock file lets two processes lock two different files).

flock is only as good as the file system's support for it: on NFS it depends on the server, and
processes on different hosts sharing a local-looking path through other network file systems may not
exclude each other.

fsspec URLs (object stores): there is no lock; running one build per store is the user's
responsibility (see README).

Readers (`--status`, `--dry-run`, `v360.reader`) never take the lock.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time

from v360.errors import StoreLockedError  # noqa: F401 - re-exported
from v360.fileio import local_path
from v360.pipeline.state.state import LOCK_FILE

def _describe(holder: dict | None) -> str:
    if not holder:
        return "another v360 process (it has not yet recorded who it is)"
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(holder.get("started", 0)))
    return f"pid {holder.get('pid')} on host {holder.get('host')}, started {started} ({holder.get('command', '?')})"


class StoreLock:
    """Context manager: `with StoreLock(location): ...` holds the build lock (no-op for fsspec URLs)."""

    def __init__(self, location: str):
        self.location = location
        base = local_path(location)
        self.local = base is not None
        self.path = base / LOCK_FILE if base is not None else None
        self.fd: int | None = None

    def acquire(self) -> "StoreLock":
        if not self.local:
            return self
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreLockedError(f"store {self.location}: another v360 run is writing it: "
                                   f"{_describe(self._read_holder())}. Wait for it to finish (or stop it); "
                                   "--status and --dry-run work meanwhile") from None
        holder = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(),
                  "command": " ".join([os.path.basename(sys.argv[0] or "python")] + sys.argv[1:])[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode("utf-8"), 0)
        self.fd = fd
        return self

    def _read_holder(self) -> dict | None:
        # The holder writes its record right after locking; give it a moment if we caught it in between.
        for _ in range(10):
            try:
                return json.loads(self.path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                time.sleep(0.05)
        return None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock
            self.fd = None

    def __enter__(self) -> "StoreLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
