"""What a build on a local dask cluster prints when a task fails or Ctrl-C reaches the whole
process group (issue 16): v360's own messages, never distributed's log blocks or tracebacks.

Each case runs `build_main` in a subprocess with the framework's test stages
(tests/helpers/framework_stages.py; no Blender) on one worker process.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zarr

from helpers.env import env_with_tests

REG = "helpers.framework_stages:framework_registry"
BUILDING = "synthetic/t5"
CODE = "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())"


def _cmd(lst: Path, store: Path, *extra: str) -> list[str]:
    return [sys.executable, "-c", CODE, "--buildings", str(lst), "--out", str(store), "--registry", REG,
            "--set", "pipeline.views_per_shard=1", *extra]


def _list(tmp_path: Path) -> Path:
    lst = tmp_path / "buildings.txt"
    lst.write_text(f"{BUILDING}\n")
    return lst


def _arrays(store: Path) -> dict:
    g = zarr.open_group(str(store), mode="r")[BUILDING]
    return {name: np.asarray(a[:]) for name, a in g.arrays()}


def test_a_failing_task_prints_no_dask_traceback_under_quiet(tmp_path):
    lst = _list(tmp_path)
    r = subprocess.run(_cmd(lst, tmp_path / "s.zarr", "--workers", "1", "--quiet", "--keep-going",
                            "--set", "render.fail_building=t5"),
                       capture_output=True, text=True, env=env_with_tests(), timeout=300)
    both = r.stdout + r.stderr
    assert r.returncode == 1, both
    assert "injected failure for t5" in both, both  # v360's own line names the error
    assert "Compute Failed" not in both and "Traceback" not in both, both


def _markers(store: Path) -> dict:
    root = store / "_v360" / "markers"
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*.json")} if root.exists() else {}


def test_ctrl_c_to_the_process_group_is_v360s_message_and_a_rerun_resumes(tmp_path):
    """SIGINT to the group hits the driver and the worker process: the driver's message and exit
    130, no traceback from the worker; the finished tasks verify, and a rerun does only the rest."""
    lst = _list(tmp_path)
    store = tmp_path / "s.zarr"
    # SIGINT back to its default in the build: a test run started in the background of a
    # non-interactive shell ignores SIGINT, and an ignored signal is inherited (Python then never
    # installs its KeyboardInterrupt handler)
    p = subprocess.Popen(_cmd(lst, store, "--workers", "1", "--set", "render.delay=1.5"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env_with_tests(),
                         start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 240
        while len([m for m in _markers(store) if m.startswith(f"{BUILDING}/render/")]) < 2:
            assert time.time() < deadline and p.poll() is None, "the build did not get going"
            time.sleep(0.1)
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    err = err.decode()
    assert p.returncode == 130, err
    assert "interrupted; finished tasks are kept, run the same command again to resume" in err, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    deadline = time.time() + 30  # the worker processes go with the driver
    while True:
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            break
        assert time.time() < deadline, "processes of the interrupted build are left"
        time.sleep(0.2)

    kept = _markers(store)
    assert len(kept) >= 2
    # nothing half-written: every task that says done verifies against its marker
    v = subprocess.run([sys.executable, "-c", CODE, "--verify", "--out", str(store)], capture_output=True,
                       text=True, env=env_with_tests(), timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr
    r = subprocess.run(_cmd(lst, store, "--workers", "0", "--quiet"), capture_output=True, text=True,
                       env=env_with_tests(), timeout=300)
    assert r.returncode == 0, r.stderr
    after = _markers(store)
    assert all(after[k] == b for k, b in kept.items()), "a finished task was redone"
    assert len(after) > len(kept)
    clean = tmp_path / "clean.zarr"
    r = subprocess.run(_cmd(lst, clean, "--workers", "0", "--quiet"), capture_output=True, text=True,
                       env=env_with_tests(), timeout=300)
    assert r.returncode == 0, r.stderr
    got, want = _arrays(store), _arrays(clean)
    assert got.keys() == want.keys()
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
