"""The persistent render process (v360.render.server): shards rendered by one reused Blender process
are bit-identical to a fresh process per shard (also after it rendered another building), it is
recycled as configured, and failures and timeouts come back as errors and end the process."""
from __future__ import annotations


import dataclasses

import numpy as np
import pytest

from v360 import conventions
from v360.errors import RenderError, SourceError
from v360.render import params as render_params, server, worker
from v360.framework import procs

pytestmark = pytest.mark.blender

PARAMS = render_params.RenderParams(height=32, samples=4, threads=2)


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    """Data root with box_room and l_room (Matterport3D format) and their scan positions."""
    from v360.sources import scan_positions, synthetic

    root = tmp_path_factory.mktemp("rooms")
    for name in ("box_room", "l_room"):
        synthetic.generate(name, root)
    return str(root), {name: np.asarray(scan_positions("matterport3d", name, str(root)).xyz)
                       for name in ("box_room", "l_room")}


def _job(rooms, name: str, views: slice, params=PARAMS) -> worker.RenderJob:
    root, scans = rooms
    cams = conventions.rig_positions(scans[name][views], params.baseline)
    return worker.RenderJob("matterport3d", name, root, cams.tolist(), params.resolved())


def _server_render(job, params=PARAMS):
    with server.render_shard(job, params) as (arrays, meta):
        return {k: np.array(v) for k, v in arrays.items()}, meta


def _assert_identical(a, b, what):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, (what, k)
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{what}: {k}")


def test_reused_process_is_bit_identical_to_a_fresh_process_per_shard(rooms):
    server.POOL.close_all()
    shards = [("box_room", slice(0, 1)), ("box_room", slice(1, 2)), ("l_room", slice(0, 1)),
              ("box_room", slice(0, 2))]
    fresh = [worker.run_job(_job(rooms, name, views))[0] for name, views in shards]
    started = server.POOL.started
    pids, reused = set(), []
    for (name, views), expect in zip(shards, fresh):
        got, meta = _server_render(_job(rooms, name, views))
        _assert_identical(got, expect, f"{name} views {views}")
        pids.add(meta.pid)
        reused.append(meta.timings["scene_reused"])
    assert len(pids) == 1 and server.POOL.started == started + 1  # one process rendered all four
    assert reused == [False, True, False, False]  # the scene is kept for the same building only
    assert fresh[0]["matte_coverage"].max() > 0 and (fresh[0]["depth"] > 0).all()


def test_reused_process_keeps_the_adaptive_route_bit_identical(rooms):
    """The reset between shards restores the sampling route (adaptive is switched off for the
    1-sample normal renders of the shard before)."""
    server.POOL.close_all()
    p = render_params.RenderParams(height=32, samples=64, threads=2, sampling="adaptive",
                                   adaptive_threshold=0.5, adaptive_min_samples=4)
    shards = [slice(0, 1), slice(1, 2)]
    fresh = [worker.run_job(_job(rooms, "box_room", v, p))[0] for v in shards]
    fixed = worker.run_job(_job(rooms, "box_room", shards[1], dataclasses.replace(p, sampling="fixed")))[0]
    assert not np.array_equal(fixed["matte_coverage"], fresh[1]["matte_coverage"])  # the routes differ here
    for views, expect in zip(shards, fresh):
        got, meta = _server_render(_job(rooms, "box_room", views, p), p)
        _assert_identical(got, expect, f"adaptive views {views}")
    assert meta.timings["scene_reused"]


def test_recycled_after_process_shards(rooms):
    server.POOL.close_all()
    p = render_params.RenderParams(height=16, samples=1, threads=2, process_shards=2)
    pids = [_server_render(_job(rooms, "box_room", slice(v % 2, v % 2 + 1), p), p)[1].pid for v in range(4)]
    assert pids[0] == pids[1] != pids[2] == pids[3]
    assert not procs._start_ticks(pids[0])  # the replaced process is gone
    p1 = render_params.RenderParams(height=16, samples=1, threads=2, process_shards=1)
    pids = [_server_render(_job(rooms, "box_room", slice(0, 1), p1), p1)[1].pid for _ in range(2)]
    assert pids[0] != pids[1]
    server.POOL.close_all()
    assert not procs._start_ticks(pids[1])


def test_failure_in_the_process_is_an_error_and_ends_it(rooms, tmp_path):
    server.POOL.close_all()
    p = render_params.RenderParams(height=16, samples=1, threads=2)
    first = _server_render(_job(rooms, "box_room", slice(0, 1), p), p)[1].pid
    job = worker.RenderJob("test", "nope", None, [[[0.0, 0.0, 0.0]] * 4], p.resolved(),
                           building_pickle=str(tmp_path / "missing.pkl"))
    with pytest.raises(RenderError) as e:
        _server_render(job, p)
    assert "test/nope" in str(e.value) and "missing.pkl" in str(e.value) and "log tail" in str(e.value)
    assert not procs._start_ticks(first)  # it rendered the failed job, then exited
    job = worker.RenderJob("matterport3d", "no_such_house", rooms[0], [[[0.0, 0.0, 0.0]] * 4], p.resolved())
    with pytest.raises(SourceError):
        _server_render(job, p)
    assert server.POOL.idle == []


def test_timeout_kills_the_process(rooms):
    server.POOL.close_all()
    p = render_params.RenderParams(height=64, samples=256, threads=1, timeout_s=0.5)
    with pytest.raises(RenderError, match="timed out after 0.5 s"):
        _server_render(_job(rooms, "box_room", slice(0, 2), p), p)
    assert server.POOL.idle == []
