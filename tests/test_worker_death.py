"""Worker death (issue 9): a dask worker killed mid-render takes its Blender process with it, leaves
no temp folder behind, its task runs again elsewhere, the store equals a clean run, and the end
summary says a worker was lost. Plus the pieces: temp-folder sweeping by owner liveness."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from v360.framework import procs

SMALL = ["--set", "render.height=32", "--set", "render.samples=1", "--set", "pipeline.views_per_shard=1"]


def _render_processes(tmpdir: Path) -> dict[int, int]:
    """{pid: parent pid} of live render subprocesses (python -m v360.render.worker) whose
    V360_TMPDIR is `tmpdir` (so other tests' and other users' processes are not counted)."""
    out = {}
    want = f"V360_TMPDIR={tmpdir}".encode()
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{name}/cmdline").read_bytes()
            if b"v360.render.worker" not in cmd or want not in Path(f"/proc/{name}/environ").read_bytes().split(b"\0"):
                continue
            stat = Path(f"/proc/{name}/stat").read_text()
            if stat[stat.rindex(")") + 2] == "Z":
                continue
            out[int(name)] = int(stat[stat.rindex(")") + 2:].split()[1])
        except (OSError, ValueError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def _arrays(store: Path, building: str) -> dict:
    g = zarr.open_group(str(store), mode="r")[building]
    return {name: np.asarray(a[:]) for name, a in g.arrays()}


def _build(tmp: Path, out: Path, *extra: str, env: dict) -> list[str]:
    return [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
            "--buildings", str(tmp / "list.txt"), "--out", str(out), "--data-root", f"synthetic={tmp / 'src'}",
            "--report", str(tmp / f"report-{out.stem}"), *SMALL, *extra]


@pytest.mark.slow
@pytest.mark.blender
def test_killed_worker_mid_render_completes_like_a_clean_run(tmp_path):
    (tmp_path / "list.txt").write_text("synthetic/box_room\n")
    render_tmp = tmp_path / "render-tmp"
    env = {**os.environ, "V360_TMPDIR": str(render_tmp)}
    clean, chaos = tmp_path / "clean.zarr", tmp_path / "chaos.zarr"
    r = subprocess.run(_build(tmp_path, clean, "--workers", "0", "--quiet", env=env), env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]

    proc = subprocess.Popen(_build(tmp_path, chaos, "--workers", "2", env=env), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    killed_worker = blender = None
    try:
        deadline = time.time() + 300
        while time.time() < deadline and killed_worker is None and proc.poll() is None:
            # a shard is being rendered while its folder exists (it goes once the arrays are written)
            for d in render_tmp.glob(f"{procs.PREFIX}*/shard-*"):
                owner = procs._owner(d.parent.name)
                children = [p for p, ppid in _render_processes(render_tmp).items() if owner and ppid == owner[1]]
                if owner and children:
                    killed_worker, blender = owner[1], children[0]
                    os.kill(killed_worker, signal.SIGKILL)
                    break
            time.sleep(0.02)
        assert killed_worker is not None, "no render was caught in flight; the test proves nothing"
        gone_by = time.time() + 5
        while _alive(blender) and time.time() < gone_by:
            time.sleep(0.05)
        assert not _alive(blender), "the Blender process outlived the dask worker that started it"
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr[-3000:]
    assert "1 worker(s) lost during the run" in stderr, stderr[-3000:]
    # Both renders of the building queue on its worker (scene affinity); the dead worker's last
    # heartbeat may not yet say which one was executing, and then both count as retried.
    retried = re.search(r"(\d+) task\(s\) retried on other workers: (.*)", stderr)
    assert retried and int(retried.group(1)) in (1, 2), stderr[-3000:]
    assert all(t.startswith("render/synthetic/box_room/shard-") for t in retried.group(2).split(", ")), stderr[-3000:]
    assert _render_processes(render_tmp) == {}, "render processes left after the run"
    assert not render_tmp.exists() or list(render_tmp.iterdir()) == [], list(render_tmp.iterdir())
    a, e = _arrays(chaos, "synthetic/box_room"), _arrays(clean, "synthetic/box_room")
    assert a.keys() == e.keys() and "boundary_bottom" in e
    for name in e:
        np.testing.assert_array_equal(a[name], e[name], err_msg=name)


def test_sweep_removes_only_dead_owners_folders_on_this_host(tmp_path, monkeypatch):
    monkeypatch.setenv("V360_TMPDIR", str(tmp_path))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = procs._host()
    owners = {"me": f"{host}-{os.getpid()}-{procs._start_ticks(os.getpid())}",
              "gone": f"{host}-{dead.pid}-123",
              "reused": f"{host}-{os.getpid()}-1",  # my pid, another start time: a dead owner
              "other_host": f"otherhost-{dead.pid}-123"}
    d = {k: tmp_path / f"{procs.PREFIX}{o}-ab12cd" for k, o in owners.items()}
    for k, o in owners.items():
        d[k].mkdir()
        (d[k] / "f").write_text("x")
        (d[k] / procs.OWNER_MARK).write_text(o + "\n")
    foreign = tmp_path / "v360-render-notes"
    foreign.mkdir()
    # a dead owner's name but no owner mark (a planted folder), and a wrong mark: not v360's
    unmarked = tmp_path / f"{procs.PREFIX}{host}-{dead.pid}-123-zz99"
    unmarked.mkdir()
    wrong_mark = tmp_path / f"{procs.PREFIX}{host}-{dead.pid}-123-yy88"
    wrong_mark.mkdir()
    (wrong_mark / procs.OWNER_MARK).write_text(owners["me"] + "\n")
    # a link with a dead owner's name, to a marked folder elsewhere: never followed
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / procs.OWNER_MARK).write_text(f"{host}-{dead.pid}-123\n")
    (target / "keep").write_text("x")
    link = tmp_path / f"{procs.PREFIX}{host}-{dead.pid}-123-ln77"
    link.symlink_to(target)
    removed = procs.sweep_stale()
    assert sorted(removed) == sorted([d["gone"], d["reused"]])
    assert d["me"].is_dir() and d["other_host"].is_dir() and foreign.is_dir()
    assert not d["gone"].exists() and not d["reused"].exists()
    assert unmarked.is_dir() and wrong_mark.is_dir() and link.is_symlink() and (target / "keep").is_file()


def test_own_dir_is_new_private_and_never_a_planted_one(tmp_path, monkeypatch):
    """The render temp folder is made by mkdtemp (0700, unpredictable name): a folder or link planted
    at the old predictable name is not adopted."""
    monkeypatch.setenv("V360_TMPDIR", str(tmp_path))
    monkeypatch.setattr(procs, "_own_dir", None)
    host = procs._host()
    predictable = tmp_path / f"{procs.PREFIX}{host}-{os.getpid()}-{procs._start_ticks(os.getpid())}"
    predictable.mkdir(mode=0o777)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / f"{predictable.name}-x").symlink_to(elsewhere)
    mine = procs.own_dir()
    try:
        assert mine.parent == tmp_path and mine not in (predictable, elsewhere) and not mine.is_symlink()
        assert (mine.stat().st_mode & 0o777) == 0o700
        assert procs._owner(mine.name)[1] == os.getpid()
        assert list(elsewhere.iterdir()) == [] and list(predictable.iterdir()) == []
    finally:
        import shutil
        shutil.rmtree(mine)
        monkeypatch.setattr(procs, "_own_dir", None)


def test_render_subprocess_dies_with_its_parent(tmp_path):
    """A process that spawns a child through procs.spawn and is then SIGKILLed: the child dies too."""
    code = ("import sys, time; from v360.framework import procs; "
            "p = procs.spawn([sys.executable, '-c', 'import time; time.sleep(120)']); "
            "print(p.pid, flush=True); time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.kill()
    parent.wait()
    deadline = time.time() + 5
    while _alive(child) and time.time() < deadline:
        time.sleep(0.05)
    assert not _alive(child)
