"""Preload of the local cluster's worker processes (`LocalCluster(preload=[__name__])`).

Ctrl-C in a terminal reaches the whole process group, the worker processes too. A worker that
raised KeyboardInterrupt would print its traceback over the driver's one-line message; here it
ignores SIGINT instead, and the driver, which handles the interrupt, closes the cluster.
"""
from __future__ import annotations

import signal
import threading


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload hook's signature
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
