"""Render parameters that cannot change the output do not enter the task key: on the fixed route the
adaptive_* settings are unused, and gamma 1.0 is no gamma. Judged through the real plan (state.py)
on a store built by a fake render stage that takes the real RenderParams (no Blender)."""
from __future__ import annotations

import pytest

from v360.pipeline.cli import build as cli
from v360.pipeline.plan.config import resolve_config
from v360.pipeline.plan import build_plan, inspect_buildings, read_building_list
from v360.framework.registry import load_registry
from v360.pipeline.store.store import Store
from v360.render.params import RenderParams

REG = "helpers.render_key_stages:render_params_registry"
BASE = ["render.height=8", "render.samples=16", "pipeline.views_per_shard=2"]


def _states(tmp_path, lst, sets) -> dict:
    registry = load_registry(REG)
    config = resolve_config(registry, [], BASE + sets)
    infos = inspect_buildings(read_building_list(lst), {}, config.pipeline.views_per_shard, registry.sources)
    out = str(tmp_path / "s.zarr")
    plan = build_plan(registry, config, infos, Store(out, create=False), out, REG)
    return {t: (ts.state.state, ts.state.reason) for t, ts in plan.tasks.items()}


def _build(tmp_path, lst, sets) -> None:
    argv = ["--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), "--workers", "0", "--quiet",
            "--registry", REG]
    assert cli.build_main(argv + [a for kv in BASE + sets for a in ("--set", kv)]) == 0


def test_significant_normalises_what_cannot_change_the_output():
    fixed = RenderParams().significant()
    assert RenderParams(adaptive_threshold=0.05, adaptive_min_samples=3).significant() == fixed
    assert RenderParams(gamma=1.0).significant() == fixed
    assert RenderParams(gamma=2.2).significant() != fixed
    a = RenderParams(sampling="adaptive").significant()
    assert a != fixed
    assert RenderParams(sampling="adaptive", adaptive_threshold=0.05).significant() != a
    assert RenderParams(sampling="adaptive", adaptive_min_samples=3).significant() != a
    # the defaults keep their values, so keys of stores written with the defaults do not change
    assert (fixed["adaptive_threshold"], fixed["adaptive_min_samples"], fixed["gamma"]) == (0.0003, 16, None)
    # resolved() (the marker's record of what was asked for) keeps the values as given
    assert RenderParams(adaptive_threshold=0.05, gamma=1.0).resolved()["adaptive_threshold"] == 0.05


def test_adaptive_settings_change_nothing_on_the_fixed_route(tmp_path, fake_sources, one_building):
    _build(tmp_path, one_building, [])
    st = _states(tmp_path, one_building, [])
    assert st and all(s == ("done", "done") for s in st.values()), st

    st = _states(tmp_path, one_building, ["render.adaptive_threshold=0.05", "render.adaptive_min_samples=3",
                                          "render.gamma=1.0"])
    assert all(s == ("done", "done") for s in st.values()), st

    # the adaptive route: the render tasks are stale, and so is everything downstream
    st = _states(tmp_path, one_building, ["render.sampling=adaptive"])
    render = {t: s for t, s in st.items() if t.startswith("render/")}
    assert render and all(s == ("stale", "param render.sampling changed ('fixed' -> 'adaptive')")
                          for s in render.values()), st
    assert all(s[0] == "stale" for s in st.values()), st


@pytest.mark.parametrize("name,value,old,new", [("adaptive_threshold", "0.05", "0.0003", "0.05"),
                                                 ("adaptive_min_samples", "3", "16", "3")])
def test_adaptive_settings_make_the_adaptive_route_stale(tmp_path, fake_sources, one_building, name, value, old, new):
    _build(tmp_path, one_building, ["render.sampling=adaptive"])
    assert all(s == ("done", "done") for s in _states(tmp_path, one_building, ["render.sampling=adaptive"]).values())
    st = _states(tmp_path, one_building, ["render.sampling=adaptive", f"render.{name}={value}"])
    render = [s for t, s in st.items() if t.startswith("render/")]
    assert render and all(s == ("stale", f"param render.{name} changed ({old} -> {new})") for s in render), st
