"""What a build on a local dask cluster prints when a task fails or Ctrl-C reaches the whole
process group (issue 16): v360's own messages, never distributed's log blocks or tracebacks.

Each case runs `build_main` in a subprocess with the framework's test stages
(tests/helpers/framework_stages.py; no Blender) on one worker process.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import zarr

from helpers.env import env_with_tests

REG = "helpers.framework_stages:framework_registry"
BUILDING = "synthetic/t5"
CODE = "import sys; from v360.pipeline.cli import build_main; sys.exit(build_main())"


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
