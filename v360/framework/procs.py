"""Lifecycle of render subprocesses: where their temp files live, and how they die with their parent.

Temp files. Every process that starts Blender subprocesses (a dask worker, or the driver with
--workers 0) owns one folder, `<base>/v360-render-<host>-<pid>-<start>-<random>` (made by mkdtemp: new, 0700,
an unpredictable name; it holds the owner mark `.v360-render-owner`), where <base> is
$V360_TMPDIR, else /dev/shm where it has 2 GiB free (memory, so the arrays handed back by a
render never touch a disk; a container's default 64 MiB /dev/shm is not used), else the system
temp dir, and <start> is the process's start time (clock ticks since boot, from
/proc) so a reused pid never makes a dead owner look alive. Everything a render writes (job
files, Blender's EXR, the arrays handed back, logs) goes under it. `sweep_stale()` removes the
folders of owners on this host that are no longer alive (only folders with v360's owner mark,
never through a link); it runs before every render and at the
end of every run, so a folder left by a killed worker is gone by the next render or run.

Death. A Blender subprocess is started (`spawn`) with PR_SET_PDEATHSIG = SIGKILL (Linux), from
one long-lived thread of its parent: Linux sends the death signal when the *thread* that forked
the child exits, so forking from a short-lived executor thread would kill the child early. It
runs in its own process group (so `kill_tree` also takes anything it started) and runs
`start_watchdog()`: a thread that exits the process once its parent pid changes (the parent
died; the fallback where PR_SET_PDEATHSIG does not exist).
"""
from __future__ import annotations

import atexit
import ctypes
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

PREFIX = "v360-render-"
OWNER_MARK = ".v360-render-owner"  # inside every folder own_dir() made: "<host>-<pid>-<start>"
_PR_SET_PDEATHSIG = 1
_lock = threading.Lock()
_own_dir: Path | None = None
_spawner: ThreadPoolExecutor | None = None


def _host() -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in socket.gethostname())[:40] or "host"


def _start_ticks(pid: int) -> str | None:
    """Start time of process `pid` (clock ticks since boot), None if it does not exist. Where
    /proc is missing: "0" for a live pid (no reuse protection there)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            data = fh.read().decode("ascii", "replace")
        return data[data.rindex(")") + 2:].split()[19]  # field 22 (starttime), counted after "(comm)"
    except FileNotFoundError:
        return None
    except OSError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return "0"


_SHM_MIN_FREE = 2 << 30  # bytes: a shard's arrays and EXR files must fit (a full tmpfs is a SIGBUS)


def temp_base() -> Path:
    """Where render temp folders live: $V360_TMPDIR, else /dev/shm (with 2 GiB free), else the
    system temp dir."""
    env = os.environ.get("V360_TMPDIR")
    if env:
        return Path(env)
    shm = Path("/dev/shm")
    try:
        if shm.is_dir() and os.access(shm, os.W_OK | os.X_OK):
            st = os.statvfs(shm)
            if st.f_bavail * st.f_frsize >= _SHM_MIN_FREE:
                return shm
    except OSError:
        pass
    return Path(tempfile.gettempdir())


def own_dir() -> Path:
    """This process's render temp folder (created on first use, removed at normal exit and on SIGTERM)."""
    global _own_dir
    with _lock:
        if _own_dir is None or not _own_dir.is_dir():
            base = temp_base()
            base.mkdir(parents=True, exist_ok=True)
            owner = f"{_host()}-{os.getpid()}-{_start_ticks(os.getpid()) or '0'}"
            # mkdtemp: a new folder (never one planted there), mode 0700, under an unpredictable name
            d = Path(tempfile.mkdtemp(prefix=f"{PREFIX}{owner}-", dir=base))
            fd = os.open(d / OWNER_MARK, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(owner + "\n")
            if _own_dir is None:
                atexit.register(_remove_own_dir)
            _own_dir = d
        return _own_dir


def _remove_own_dir() -> None:
    if _own_dir is not None:
        shutil.rmtree(_own_dir, ignore_errors=True)


def new_dir(prefix: str) -> Path:
    """A fresh folder under this process's render temp folder."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir=own_dir()))


def _owner(name: str) -> tuple[str, int, str] | None:
    """(host, pid, start) from a folder name made by own_dir() ("<PREFIX><host>-<pid>-<start>-<random>"),
    None for any other name."""
    if not name.startswith(PREFIX):
        return None
    parts = name[len(PREFIX):].rsplit("-", 3)
    if len(parts) != 4 or not parts[1].isdigit() or not parts[2].isdigit() or not parts[3]:
        return None
    return parts[0], int(parts[1]), parts[2]


def _is_ours(path: Path, owner: tuple[str, int, str]) -> bool:
    """The folder at `path` was made by own_dir(): a real folder (not a link) of this user, holding
    a regular OWNER_MARK file (not a link) that names the owner its name gives."""
    try:
        st = os.lstat(path)
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid():
            return False
        fd = os.open(path / OWNER_MARK, os.O_RDONLY | os.O_NOFOLLOW)
        with os.fdopen(fd) as f:
            text = f.read(200).strip()
    except OSError:
        return False
    return text == f"{owner[0]}-{owner[1]}-{owner[2]}"


def sweep_stale(base: Path | None = None) -> list[Path]:
    """Remove the render temp folders (under `base`; default: every place temp_base() may pick)
    whose owner process on this host is gone; returns what was removed. Only folders own_dir() made
    (its name and its owner mark) are removed, never through a link; folders of other hosts (a
    shared temp dir) and anything else are left alone."""
    if base is None:
        env = os.environ.get("V360_TMPDIR")
        bases = [Path(env)] if env else [Path("/dev/shm"), Path(tempfile.gettempdir())]
        return [p for b in dict.fromkeys(bases) for p in sweep_stale(b)]
    base = Path(base)
    removed = []
    try:
        names = os.listdir(base)
    except OSError:
        return removed
    host = _host()
    for name in names:
        owner = _owner(name)
        if owner is None or owner[0] != host:
            continue
        _, pid, start = owner
        alive = _start_ticks(pid)
        if alive is not None and (alive == start or alive == "0" or start == "0"):
            continue
        path = base / name
        if _is_ours(path, owner):
            shutil.rmtree(path, ignore_errors=True)  # rmtree never follows links inside
            removed.append(path)
    return removed


def _set_pdeathsig(parent_pid: int) -> None:
    """In the child, between fork and exec: SIGKILL me when my parent thread dies; exit now if the
    parent is already gone (it died before the prctl call)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the watchdog thread is the fallback
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def subprocess_env() -> dict:
    """The environment of a render subprocess: ours, with this checkout first on PYTHONPATH and this
    worker's slot (cpus.py)."""
    from v360.framework.cpus import SLOT_ENV, worker_slot

    env = dict(os.environ)
    env[SLOT_ENV] = str(worker_slot())  # which CPUs its Blender may use (cpus.py)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def spawn(cmd: list[str], **popen_kwargs) -> subprocess.Popen:
    """Start a render subprocess that dies with this process: PR_SET_PDEATHSIG from one long-lived
    thread, its own process group, and $V360_PARENT_PID for its watchdog."""
    global _spawner
    env = dict(popen_kwargs.pop("env", None) or os.environ)
    env["V360_PARENT_PID"] = str(os.getpid())
    parent = os.getpid()
    with _lock:
        if _spawner is None:
            _spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="v360-render-spawner")

    def start() -> subprocess.Popen:
        return subprocess.Popen(cmd, env=env, start_new_session=True,
                                preexec_fn=(lambda: _set_pdeathsig(parent)) if sys.platform == "linux" else None,
                                **popen_kwargs)

    return _spawner.submit(start).result()


def kill_tree(proc: subprocess.Popen, grace_s: float = 0.0) -> None:
    """Kill a process started by `spawn` and its process group; wait for it."""
    if proc.poll() is None and grace_s > 0:
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.kill()
    except ProcessLookupError:
        pass
    proc.wait()


def start_watchdog(interval_s: float = 0.5) -> None:
    """In a render subprocess: exit at once when the parent that started it (V360_PARENT_PID) is
    gone, even in the middle of a render (a daemon thread; Blender releases the GIL while it
    renders)."""
    want = os.environ.get("V360_PARENT_PID")
    if not want or not want.isdigit():
        return
    parent = int(want)

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(interval_s)

    threading.Thread(target=watch, name="v360-parent-watchdog", daemon=True).start()
