"""A moto S3 server on 127.0.0.1 for tests and benchmarks: one process, one bucket, and the AWS_*
variables pointing every s3fs (and v360's own) at it while the context is open."""
from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path


@contextlib.contextmanager
def moto_s3(work: Path, bucket: str, key: str = "v360-test"):
    """Yields an s3fs file system on a fresh moto server with `bucket` made; `work` holds the
    (absent) AWS config files, so no real credentials are read. Needs moto and s3fs."""
    import s3fs

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {"AWS_ACCESS_KEY_ID": f"{key}-key", "AWS_SECRET_ACCESS_KEY": f"{key}-secret",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
           "AWS_SHARED_CREDENTIALS_FILE": str(work / "no-aws"), "AWS_CONFIG_FILE": str(work / "no-aws")}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 60
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.time() > deadline:
                raise RuntimeError("moto server did not start within 60 s")
            time.sleep(0.2)
        s3fs.S3FileSystem.clear_instance_cache()  # no file system of another server's endpoint
        fs = s3fs.S3FileSystem(endpoint_url=env["AWS_ENDPOINT_URL"], key=env["AWS_ACCESS_KEY_ID"],
                               secret=env["AWS_SECRET_ACCESS_KEY"])
        fs.mkdir(bucket)
        yield fs
    finally:
        proc.terminate()
        proc.wait()
        s3fs.S3FileSystem.clear_instance_cache()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
