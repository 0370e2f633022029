"""Test-only registry: the render stage's real parameters (RenderParams) on a fake render function,
so tests can judge which render parameters make tasks stale without running Blender."""
from __future__ import annotations

import numpy as np

from v360.framework.registry import Registry
from v360.framework.stage import ArraySpec, Stage
from v360.render.params import RenderParams, render_dims

from helpers.framework_stages import DoubleParams, FakeSources, _double


def _fake_render(ctx):
    h, w = ctx.dims["H"], ctx.dims["W"]
    n = ctx.views.stop - ctx.views.start
    ctx.write("depth", np.ones((n, 4, h, w), np.float32))


def render_params_registry() -> Registry:
    """render (RenderParams, fake run) -> double."""
    return Registry([
        Stage("render", (), (ArraySpec("depth", "float32", ("H", "W")),), RenderParams, "1", _fake_render,
              dims=render_dims),
        Stage("double", ("render",), (ArraySpec("twice", "float32", ("H", "W")),
                                      ArraySpec("colsum", "float32", ("W",))), DoubleParams, "1", _double,
              inputs=("depth",)),
    ], sources=FakeSources(), default_config="")
