"""The real chain, render (Blender) to report, through `v360-build` on synthetic buildings written in
the Matterport3D formats, checked against the generator's analytic truth."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from helpers.analytic import Box, Scene, analytic_boundaries, cast
from v360 import conventions
from v360.sources import synthetic

pytestmark = [pytest.mark.slow, pytest.mark.blender]

SAMPLES = 16


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    code = "import sys; from v360.pipeline.cli.build import build_main, stage_main; sys.exit({}())"
    name, rest = (("stage_main", args[1:]) if args[0] == "stage" else ("build_main", args))
    return subprocess.run([sys.executable, "-c", code.format(name), *rest], cwd=cwd, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    (tmp / "list.txt").write_text("synthetic/box_room\nsynthetic/cluttered_room\n")
    r = _cli("--buildings", "list.txt", "--out", "out/360v.zarr", "--set", f"render.samples={SAMPLES}",
             "--workers", "2", "--data-root", f"synthetic={tmp / 'src'}", cwd=tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp


def _room_scene(name: str) -> Scene:
    t = synthetic.truth(name)
    assert len(t.rooms) == 1
    return Scene(rooms=(Box(tuple(t.rooms[0].lo), tuple(t.rooms[0].hi)),))


def _rows(theta):
    return conventions.theta_to_row(theta)


def _rmse(a, b):
    return float(np.sqrt(np.nanmean((_rows(a) - _rows(b)) ** 2)))


def test_box_room_depth_and_boundaries_match_analytic_truth(built):
    g = zarr.open_group(str(built / "out/360v.zarr"), mode="r")["synthetic/box_room"]
    scene = _room_scene("box_room")
    cams = conventions.rig_positions(np.asarray(g.attrs["scan_xyz"]), g.attrs["baseline_m"])
    dirs = conventions.pixel_directions(256).reshape(-1, 3)
    depth, semantic, conf = g["depth"][:], g["semantic"][:], g["matte_confidence"][:]
    normal = g["normal"][:]
    for v in range(cams.shape[0]):
        for c in range(4):
            cam = cams[v, c]
            t, _, _ = cast(scene.rooms, (), np.broadcast_to(cam, dirs.shape), dirs)
            np.testing.assert_allclose(depth[v, c].reshape(-1), t, rtol=1e-4)
            top, bottom = analytic_boundaries(scene, cam)
            assert _rmse(g["boundary_top"][v, c], top) <= 0.35
            assert _rmse(g["boundary_bottom"][v, c], bottom) <= 0.5
            assert g["boundary_top_valid"][v, c].all() and g["boundary_bottom_valid"][v, c].all()
            assert g["layout_usable"][v, c]
            # semantic: exact wherever the pixel footprint saw one face (confidence 1)
            nz = normal[v, c, ..., 2]
            expect = np.where(nz > 0.9, 2, np.where(nz < -0.9, 3, 1))
            single = conf[v, c] >= 1.0 - 1e-6
            assert single.mean() > 0.9
            np.testing.assert_array_equal(semantic[v, c][single], expect[single])
            layout = g["layout"][v, c]
            np.testing.assert_array_equal(layout[single], np.array([0, 2, 3, 1])[expect[single]])


def test_cluttered_room_reconstructed_floor_boundary_beats_raw_scan(built):
    g = zarr.open_group(str(built / "out/360v.zarr"), mode="r")["synthetic/cluttered_room"]
    scene = _room_scene("cluttered_room")
    cams = conventions.rig_positions(np.asarray(g.attrs["scan_xyz"]), g.attrs["baseline_m"])
    for v in range(cams.shape[0]):
        for c in range(4):
            top, bottom = analytic_boundaries(scene, cams[v, c])
            assert _rmse(g["boundary_top"][v, c], top) <= 0.5
            rec = _rmse(g["boundary_bottom"][v, c], bottom)
            # the raw floor scan has no transition where furniture hides the floor edge (furniture
            # fronts are no wall evidence); the reconstruction has the boundary there too
            raw_cover = float(np.isfinite(g["boundary_bottom_raw"][v, c]).mean())
            valid = float(g["boundary_bottom_valid"][v, c].mean())
            assert rec <= 1.0 and raw_cover < valid - 0.1, (v, c, rec, raw_cover, valid)
            assert valid > 0.9


def test_report_written_and_rebuild_is_a_no_op(built):
    index = built / "out/360v.zarr.report/index.html"
    assert index.is_file()
    assert "render device" in index.read_text(encoding="utf-8")  # the software versions list the device
    # render.device is not in the task key (docs/conventions.md): `auto` re-renders nothing, says once what it chose
    r = _cli("--buildings", "list.txt", "--out", "out/360v.zarr", "--set", f"render.samples={SAMPLES}",
             "--set", "render.device=auto", "--workers", "0", "--data-root", f"synthetic={built / 'src'}", cwd=built)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "0 to run" in r.stderr and r.stderr.count("v360: note: render.device = 'auto': ") == 1, r.stderr
    r = _cli("--buildings", "list.txt", "--out", "out/360v.zarr", "--status", "--set", f"render.samples={SAMPLES}",
             "--data-root", f"synthetic={built / 'src'}", cwd=built)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "stale" not in r.stdout and "render devices: cpu (2 shards)\n" in r.stdout, r.stdout
    assert "not in the task key" in r.stdout


def _shard_bytes(root: Path, building: str, arrays=("color", "depth", "normal", "matte_label", "matte_coverage")):
    out = {}
    for a in arrays:
        for p in sorted((root / building / a).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


def test_stage_crf_rerun_leaves_render_outputs_byte_identical(built):
    store = built / "out/360v.zarr"
    before = _shard_bytes(store, "synthetic/box_room")
    common = ("--out", "out/360v.zarr", "--set", f"render.samples={SAMPLES}", "--workers", "0",
              "--data-root", f"synthetic={built / 'src'}", "--quiet")
    r = _cli("stage", "crf", "--rerun", *common, cwd=built)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _shard_bytes(store, "synthetic/box_room") == before
    r = _cli("--buildings", "list.txt", "--status", *common, cwd=built)
    assert "edge_scan        stale 1" in r.stdout and "render           done 1" in r.stdout, r.stdout
    r = _cli("stage", "crf", "--downstream", *common, cwd=built)
    assert r.returncode == 0, r.stderr[-2000:]
    r = _cli("--buildings", "list.txt", "--status", *common, cwd=built)
    assert "stale" not in r.stdout and "pending" not in r.stdout, r.stdout
    assert _shard_bytes(store, "synthetic/box_room") == before


def test_matterport_house_without_textured_mesh_falls_back_to_vertex_colours(tmp_path):
    """A real-format house (written by the generator) with matterport_mesh/ removed: the build says so
    in the building's attrs, the render marker and the QA report."""
    import json
    import shutil

    synthetic.generate("box_room", tmp_path / "mp3d")
    house = next((tmp_path / "mp3d").iterdir())
    mesh_dirs = list(house.rglob("matterport_mesh"))
    assert mesh_dirs
    for d in mesh_dirs:
        shutil.rmtree(d)
    (tmp_path / "list.txt").write_text(f"matterport3d/{house.name}\n")
    r = _cli("--buildings", "list.txt", "--out", "out/360v.zarr", "--set", "render.samples=4",
             "--set", "render.height=64", "--workers", "0", "--quiet",
             "--data-root", f"matterport3d={tmp_path / 'mp3d'}", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    g = zarr.open_group(str(tmp_path / "out/360v.zarr"), mode="r")[f"matterport3d/{house.name}"]
    assert g.attrs["color_source"] == "vertex_color"
    marker = json.loads(next((tmp_path / "out/360v.zarr/_v360/markers").rglob("render/shard-00000.json")).read_text())
    assert marker["facts"]["color_source"] == "vertex_color"
    assert any("vertex colour" in w["message"] or "vertex color" in w["message"] for w in marker["warnings"])
    assert g["color"][:].any()
    index = (tmp_path / "out/360v.zarr.report/index.html").read_text()
    assert "vertex_color" in index
