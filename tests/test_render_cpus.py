"""v360.framework.cpus: which CPUs a worker's Blender process is held to (why: cpus.py's docstring)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from v360.framework.cpus import render_cpus


def test_blocks_per_worker_slot_do_not_overlap():
    allowed = [0, 1, 2, 3, 4, 5, 6, 7]
    assert render_cpus(2, 0, allowed) == [0, 1]
    assert render_cpus(2, 3, allowed) == [6, 7]
    assert render_cpus(2, 4, allowed) == [0, 1]  # more workers than blocks: wraps around
    assert render_cpus(3, 2, allowed) == [6, 7, 0]
    blocks = [set(render_cpus(1, s, [4, 9])) for s in range(2)]
    assert blocks == [{4}, {9}]  # the CPUs the process may use, not 0..n-1


def test_free_when_not_below_the_cpus_or_unknown():
    assert render_cpus(0, 0, [0, 1]) is None
    assert render_cpus(2, 1, [0, 1]) is None
    assert render_cpus(4, 0, [0, 1]) is None


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs CPU affinity and 2 CPUs")
@pytest.mark.parametrize("threads,share,slot,held", [(1, 1, 1, True), (1, 1, 0, True), (2, 1, 1, False),
                                                     (1, 0, 0, False)])
def test_a_render_process_is_held_only_to_the_pipelines_share(threads, share, slot, held):
    """hold_render_cpus in a fresh process: held to its slot's block when the job's thread count is the
    pipeline's share per worker, else left on every CPU; decided once."""
    code = ("import json, os; from v360.framework.cpus import hold_render_cpus as h; "
            f"a = h({threads}); b = h(1); print(json.dumps([a, b, sorted(os.sched_getaffinity(0))]))")
    env = {**os.environ, "V360_THREADS_PER_WORKER": str(share), "V360_WORKER_SLOT": str(slot)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    first, again, now = json.loads(out.stdout)
    allowed = sorted(os.sched_getaffinity(0))
    if held:
        assert first == again == now == render_cpus(threads, slot, allowed)
    else:
        assert first is None and again is None and now == allowed
