"""Scale-out on a real cluster layout (issue 11): a local S3-compatible object store (moto in server
mode on 127.0.0.1, reached through s3fs), a `dask scheduler` and two `dask worker` processes; the
build goes to s3://<bucket>/360v.zarr with the credentials in the environment only, and equals a
local build array by array. Every completion marker is one PUT, after the PUTs of its shard's
arrays (read from the object store's own request log)."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

pytest.importorskip("s3fs")
pytest.importorskip("moto")

pytestmark = [pytest.mark.slow, pytest.mark.blender]

BUCKET = "v360-cluster-test"
SMALL = ["--set", "render.height=32", "--set", "render.samples=1", "--set", "pipeline.views_per_shard=1"]
TESTS = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(what: str, ok, timeout: float = 60.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if ok():
            return
        time.sleep(0.2)
    raise AssertionError(f"{what} did not start within {timeout:.0f} s")


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture
def s3_cluster(tmp_path):
    """(scheduler address, env with the object store's credentials, moto request log path)."""
    port = _free_port()
    env = {**os.environ, "AWS_ACCESS_KEY_ID": "v360-test-key", "AWS_SECRET_ACCESS_KEY": "v360-test-secret",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
           "V360_THREADS_PER_WORKER": "1", "V360_TMPDIR": str(tmp_path / "render-tmp")}
    for var in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_CONFIG_FILE", "AWS_SHARED_CREDENTIALS_FILE"):
        env.pop(var, None)
    env["AWS_SHARED_CREDENTIALS_FILE"] = env["AWS_CONFIG_FILE"] = str(tmp_path / "no-aws-config")
    log = tmp_path / "moto.log"
    procs = []
    with open(log, "wb") as fh:
        procs.append(subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                                      env=env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True))
    try:
        _wait_for("moto server", lambda: _port_open(port))
        sched_file = tmp_path / "scheduler.json"
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                       "--port", "0", "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
                                       str(sched_file)], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))
        _wait_for("dask scheduler", sched_file.exists)
        time.sleep(0.5)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads",
                                           "1", "--host", "127.0.0.1", "--no-dashboard"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        import s3fs

        fs = s3fs.S3FileSystem(endpoint_url=env["AWS_ENDPOINT_URL"], key=env["AWS_ACCESS_KEY_ID"],
                               secret=env["AWS_SECRET_ACCESS_KEY"])
        fs.mkdir(BUCKET)
        yield address, env, log
    finally:
        for p in reversed(procs):
            try:
                os.killpg(p.pid, signal.SIGTERM if p is procs[0] else signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
            *args]


def test_cluster_build_into_object_store_equals_local_build(tmp_path, s3_cluster):
    address, env, log = s3_cluster
    (tmp_path / "list.txt").write_text("synthetic/box_room\n")
    url = f"s3://{BUCKET}/360v.zarr"
    common = ["--buildings", str(tmp_path / "list.txt"), "--data-root", f"synthetic={tmp_path / 'src'}", *SMALL,
              "--quiet"]
    cmd = _cli(*common, "--out", url, "--scheduler", address, "--report", str(tmp_path / "report-s3"))
    assert not any("v360-test-secret" in a or "v360-test-key" in a for a in cmd)  # environment only
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    local = tmp_path / "local.zarr"
    local_env = {k: v for k, v in env.items() if not k.startswith("AWS_")}
    r = subprocess.run(_cli(*common, "--out", str(local), "--workers", "0", "--report", str(tmp_path / "report-l")),
                       env=local_env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]

    opts = {"endpoint_url": env["AWS_ENDPOINT_URL"], "key": env["AWS_ACCESS_KEY_ID"],
            "secret": env["AWS_SECRET_ACCESS_KEY"]}
    remote = zarr.open_group(url, mode="r", storage_options=opts)["synthetic/box_room"]
    here = zarr.open_group(str(local), mode="r")["synthetic/box_room"]
    names = sorted(n for n, _ in here.arrays())
    assert sorted(n for n, _ in remote.arrays()) == names and "boundary_bottom" in names
    for name in names:
        np.testing.assert_array_equal(remote[name][:], here[name][:], err_msg=name)

    # Markers: one PUT each, after every PUT of the arrays of its stage's shard.
    from v360.product import default_registry

    owner = default_registry().array_owner  # array -> stage
    puts = re.findall(r'"PUT /' + BUCKET + r'/360v\.zarr/(\S+) HTTP', log.read_text(errors="replace"))
    markers = [(i, p) for i, p in enumerate(puts) if p.startswith("_v360/markers/")]
    shard_markers = [(i, p) for i, p in markers if re.search(r"/shard-\d+\.json$", p)]
    assert len(shard_markers) == 7 * 2, markers  # 7 shard stages x 2 views (one view per shard)
    assert len({p for _, p in markers}) == len(markers), "a marker was PUT more than once"
    for i, p in shard_markers:
        m = re.fullmatch(r"_v360/markers/synthetic/box_room/(\w+)/shard-(\d+)\.json", p)
        stage, shard = m.group(1), int(m.group(2))
        chunk_puts = [j for j, q in enumerate(puts)
                      if (a := re.fullmatch(r"synthetic/box_room/(\w+)/c/(\d+)/.*", q))
                      and owner.get(a.group(1)) == stage and int(a.group(2)) == shard]
        assert chunk_puts and max(chunk_puts) < i, (p, chunk_puts, i)
