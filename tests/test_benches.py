"""Every benchmark runs: each bench/*.py (helpers named _*.py aside) is run with --smoke as a
subprocess, must exit 0, and must end its output with a JSON object. The benches this file knows
have their JSON's keys and types checked (the values mean nothing at smoke sizes); a bench added
later is run and its JSON line required without further edits here, and one without --smoke
fails (argparse refuses the option)."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHES = sorted(p for p in (ROOT / "bench").glob("*.py") if not p.name.startswith("_"))
NUM = (int, float)


def _num(x) -> bool:
    return isinstance(x, NUM) and not isinstance(x, bool)


def _keys(d: dict, spec: dict, where: str) -> None:
    """spec: {key: type, or a predicate}."""
    assert isinstance(d, dict), f"{where}: {d!r} is not an object"
    for k, t in spec.items():
        assert k in d, f"{where}: no key {k!r} in {sorted(d)}"
        ok = t(d[k]) if callable(t) and not isinstance(t, type) else isinstance(d[k], t)
        assert ok, f"{where}.{k} = {d[k]!r}: not {getattr(t, '__name__', t)}"


def _check_sampling(j: dict) -> None:
    _keys(j, {"speedup_rig": _num, "speedup_rig_cpu": _num, "quality_equivalent": bool, "target_met": bool,
              "seeds": dict, "settings": dict, "buildings": list, "load_avg_1m": _num}, "sampling")
    seeds = j["seeds"]
    assert set(seeds) == {"reference", "(i) fixed", "(ii) fast"} and all(isinstance(v, int) for v in seeds.values())
    assert seeds["reference"] not in (seeds["(i) fixed"], seeds["(ii) fast"]), seeds
    assert j["settings"]["smoke"] is True and j["settings"]["seeds"] == seeds
    textures = [b["textures"] for b in j["buildings"]]
    assert len(textures) == 3 and textures[0] == "flat" and textures[1] == "white" and \
        textures[2].startswith("photo"), textures
    for b in j["buildings"]:
        _keys(b, {"building": str, "reference": dict, "routes": dict, "checks": dict, "quality_equivalent": bool,
                  "speedup_rig": _num, "speedup_rig_cpu": _num, "depth_max_abs_diff_m": _num,
                  "normal_max_abs_diff": _num}, b["building"])
        _keys(b["reference"], {"cached": bool, "key": str, "seed": int, "code_versions": dict,
                               "generator_version": lambda v: v is not None, "bpy": str}, "reference")
        assert b["reference"]["cached"] is False and b["reference"]["seed"] == seeds["reference"]
        assert set(b["routes"]) == {"(i) fixed", "(ii) fast"}
        for name, r in b["routes"].items():
            _keys(r, {k: _num for k in ("color_rmse", "label_disagreement", "coverage_mae", "top_rmse_px",
                                        "bottom_rmse_px", "rig_s", "rig_cpu_s", "render_s", "fixed_s")}, name)
            _keys(r, {"boundary_columns": int, "per_camera": list}, name)
            assert len(r["per_camera"]) == 4
        assert set(b["checks"]) == {"color_rmse", "label_disagreement", "coverage_mae", "top_rmse_px",
                                    "bottom_rmse_px", "boundary_columns"}
        assert all(isinstance(v, bool) for v in b["checks"].values())
        assert b["quality_equivalent"] == all(b["checks"].values())


def _check_render(j: dict) -> None:
    _keys(j, {"settings": dict, "buildings": list}, "render")
    assert j["settings"]["smoke"] is True and "3D60/Pano3D" in j["settings"]["a"] and "Embree" in j["settings"]["b"]
    assert len(j["buildings"]) == 2
    embree = importlib.util.find_spec("embreex") is not None
    for b in j["buildings"]:
        _keys(b, {"building": str, "faces": int, "ours": dict, "a": dict, "hit_fraction": _num}, "render")
        _keys(b["ours"], {"cams_s": list, "first_cam_s": _num, "later_cam_s": _num, "rig_s": _num, "cpu": dict,
                          "rig_estimated": bool}, "ours")
        assert len(b["ours"]["cams_s"]) == 4 and b["ours"]["rig_estimated"] is False
        _keys(b["a"], {"cams_s": list, "first_cam_s": _num, "later_cam_s": _num, "rig_s": _num, "cameras": int,
                       "over_ours": dict, "rig_estimated": bool}, "a")
        assert len(b["a"]["cams_s"]) == b["a"]["cameras"] == 2 and b["a"]["rig_estimated"] is True
        _keys(b["a"]["over_ours"], {k: _num for k in ("first_cam", "later_cam", "rig", "rig_cpu")}, "a.over_ours")
        if embree:
            _keys(b, {"b": dict}, "render")
            _keys(b["b"], {"cams_s": list, "first_cam_s": _num, "later_cam_s": _num, "rig_s": _num, "build_s": _num,
                           "ours_over": dict}, "b")
            assert len(b["b"]["cams_s"]) == 4


def _check_fixed_cost(j: dict) -> None:
    _keys(j, {"smoke": bool, "identical": bool, "rig_render_s": _num, "fresh_over_warm_fixed": _num,
              "mb_per_view": _num}, "fixed_cost")
    assert j["smoke"] is True
    assert j["identical"] is True  # fresh and warm shards give the same arrays, at any size
    for route in ("fresh", "cold", "warm"):
        _keys(j[route], {k: _num for k in ("fixed_shard_s", "fixed_view_s", "fraction_of_rig",
                                           "fraction_of_fast_rig")}, route)


def _check_scale(j: dict) -> None:
    _keys(j, {"smoke": bool, "cores": int, "runs": list, "scaling_ratio_2_over_1": _num, "projection": list},
          "scale")
    assert j["smoke"] is True and [r["workers"] for r in j["runs"]] == [1, 2]
    for r in j["runs"]:
        _keys(r, {"rigs": int, "tasks": int, "span_s": _num, "rigs_per_hour": _num, "s_per_rig": _num}, "run")
        assert r["rigs"] > 0
    assert all(_num(p["hours"]) for p in j["projection"])


def _check_driver(j: dict) -> None:
    _keys(j, {k: _num for k in ("overhead_ms_per_task", "growth", "plan_s", "status_s",
                                "inline_overhead_ms_per_task")} | {"smoke": bool, "tasks": int, "rows": list,
                                                                   "targets_checked": bool}, "driver")
    assert all(j[k] >= 0 for k in ("overhead_ms_per_task", "growth", "plan_s", "status_s"))
    assert j["smoke"] is True and j["targets_checked"] is False and j["tasks"] > 200
    assert len(j["rows"]) == 2 and j["rows"][0]["tasks"] < j["rows"][1]["tasks"]
    s3 = ("s3_plan_s", "s3_status_s", "s3_plan_cold_s", "s3_status_cold_s")  # warm and cold: all or none
    assert all(_num(j[k]) for k in s3) or all(j[k] is None for k in s3), {k: j[k] for k in s3}


def _check_rehearsal(j: dict) -> None:
    _keys(j, {"smoke": bool, "buildings": int, "views": int, "tasks": int, "build_wall_s": _num, "driver_share": _num,
              "render_shards": int, "scene_builds": int, "status_s": _num, "dry_run_s": _num, "report_s": _num,
              "report_bytes": int, "index_bytes": int, "store_bytes": int, "store_files": int}, "rehearsal")
    assert j["smoke"] is True and j["views"] > 0 and j["tasks"] > 0
    assert 0 < j["scene_builds"] <= j["render_shards"]


def _check_reader(j: dict) -> None:
    _keys(j, {k: _num for k in ("reader_samples_per_s", "raw_zarr_samples_per_s", "reader_over_raw",
                                "reader_median_samples_per_s", "raw_zarr_median_samples_per_s", "build_s",
                                "shuffled_samples_per_s", "files_shuffled_samples_per_s", "files_samples_per_s",
                                "shuffled_over_files", "export_s", "load_avg_1m")}
          | {"smoke": bool, "samples_per_pass": int, "checksummed": bool, "v360": str, "reader_s": list,
             "shuffled_s": list, "files_shuffled_s": list, "torch": bool}, "reader")
    assert j["smoke"] is True and j["samples_per_pass"] == 2 * 4  # box_room: 2 views x 4 cameras
    assert j["checksummed"] is True and len(j["reader_s"]) == len(j["shuffled_s"]) == j["passes"] == 1
    assert j["height"] == 256  # Pano3D files are 512x256 only


def _check_report_browser(j: dict) -> None:
    assert j["smoke"] is True
    if j["usable"] is None:  # no Chromium here: said so
        assert j["why"]
        return
    _keys(j, {"index_open_s": _num, "sort_ms": _num, "rows": int, "index_links": int, "building_pages": list},
          "report_browser")
    assert j["usable"] is True, j
    assert j["rows"] == 1 and j["index_links"] > 0 and len(j["building_pages"]) == 1


def _check_export(j: dict) -> None:
    _keys(j, {k: _num for k in ("views_per_s_1", "views_per_s_n", "views_per_s_today", "views_per_s_inline",
                                "n_over_1", "n_over_1_after_start", "n_over_today", "bytes_over_today",
                                "cluster_start_s_1", "cluster_start_s_n", "n_over_1_median_pair")}
          | {"n_over_1_pairs": list, "smoke": bool, "workers": int, "views": int, "identical": bool, "exr_compression": str, "codecs": list,
             "runs": dict, "load_avg_start": list, "targets_met": bool, "cpu_s_per_view": dict}, "export")
    assert j["smoke"] is True and j["workers"] >= 2 and j["views"] == 2
    assert j["identical"] is True  # 1 and N workers wrote the bytes of one process
    assert set(j["runs"]) == {"today", "inline", "1", "n"}
    for name, r in j["runs"].items():
        _keys(r, {"wall_s": _num, "views_per_s": _num, "bytes": int, "jobs": int, "phases_s": dict}, name)
        assert set(r["phases_s"]) == {"read", "convert", "encode", "write"}
        assert (r["cluster_start_s"] is None) == (name in ("today", "inline"))  # only the dask runs start one
    assert j["n_over_1"] == round(j["views_per_s_n"] / j["views_per_s_1"], 3)  # the ratio is to one worker
    assert len(j["n_over_1_pairs"]) == 1 and j["n_over_1_median_pair"] == j["n_over_1_pairs"][0]  # --smoke: one pair
    assert j["targets_met"] == (j["views_per_s_n"] >= 3 and j["n_over_1_median_pair"] >= 1.8)
    chosen = next(c for c in j["codecs"] if c["compression"] == j["exr_compression"])
    assert chosen["lossless"] is True  # whatever the figures, the chosen codec must round-trip
    assert {c["compression"] for c in j["codecs"]} >= {"zip", "opencv-zip", "opencv-piz", "opencv-dwaa"}


CHECKS = {"export": _check_export, "report_browser": _check_report_browser, "sampling": _check_sampling, "render": _check_render, "fixed_cost": _check_fixed_cost,
          "scale": _check_scale, "driver": _check_driver, "rehearsal": _check_rehearsal, "reader": _check_reader}


def test_the_benches_are_found():
    assert {p.stem for p in BENCHES} >= set(CHECKS), [p.name for p in BENCHES]


@pytest.mark.slow
@pytest.mark.blender
@pytest.mark.parametrize("bench", BENCHES, ids=[p.stem for p in BENCHES])
def test_bench_smoke(bench):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, str(bench), "--smoke"], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    took = time.perf_counter() - t0
    assert r.returncode == 0, f"{bench.name} --smoke exited {r.returncode} after {took:.0f} s:\n" \
                              f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert lines, f"{bench.name} --smoke printed nothing"
    try:
        last = json.loads(lines[-1])
    except json.JSONDecodeError as e:
        raise AssertionError(f"{bench.name} --smoke: the last line is not JSON ({e}): {lines[-1][:300]!r}")
    assert isinstance(last, dict) and last, f"{bench.name} --smoke: the last line is not a JSON object"
    check = CHECKS.get(bench.stem)
    if check is not None:
        check(last)
    print(f"{bench.name} --smoke: {took:.1f} s")


@pytest.mark.slow
@pytest.mark.blender
def test_rehearsal_one_percent_end_to_end():
    """bench/rehearsal.py --fraction 0.01: one building of median size (the real view count), the
    whole chain through v360-build on 2 workers, the report, --status and --dry-run, and its figures:
    every task done, scene builds within buildings + workers, each worker's Blender on CPUs of its own
    (framework/cpus.py) where there are 2 CPUs."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import rehearsal
    finally:
        sys.path.remove(str(ROOT / "bench"))
    picked = rehearsal.choose(rehearsal.read_counts(), 0.01)
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "rehearsal.py"), "--fraction", "0.01"], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"rehearsal exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    j = json.loads(r.stdout.strip().splitlines()[-1])
    _check_rehearsal({**j, "smoke": True})
    views = sum(n for _, _, n in picked)
    shards = -(-views // 4)
    assert (j["buildings"], j["views"], j["render_shards"]) == (len(picked), views, shards)
    assert j["tasks"] == 7 * shards + 1  # 7 shard stages and the report, every one done
    assert j["scene_builds"] <= j["buildings"] + j["workers"] + (shards // 16) * j["buildings"]  # + recycling
    if hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) >= 2:
        sets = [set(c) for c in j["render_cpu_sets"]]
        assert len(sets) == 2 and not sets[0] & sets[1], j["render_cpu_sets"]
    assert j["report_files"] > views and j["index_bytes"] > 0 and j["store_files"] > 0
