"""Test-only registry: an analytic "render" stage (tests/helpers/analytic.py) + the six product label/layout
stages, run through the real pipeline (store, markers, CLI). Never used by the product."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from helpers.analytic import box_room, furniture_room, render
from v360.framework.registry import Registry
from v360.framework.stage import Params, Stage, param
from v360.sources.building import ScanPositions
from v360.stages import bottom_boundary, crf, edge_scan, label_remap, matte_labels, validity
from v360.render import stage as product_render

SCENES = {"box_room": box_room, "furniture_room": furniture_room}


def scene_of(building_id):
    scene, scan = SCENES[building_id]()
    scans = np.stack([scan, scan + np.array([0.6, -0.4, 0.0])])
    return scene, scans


class AnalyticSources:
    @staticmethod
    def scan_positions(source, building_id, data_root):
        _, xyz = scene_of(building_id)
        return ScanPositions(names=[f"p{i}" for i in range(len(xyz))], xyz=xyz)

    @staticmethod
    def label_space(source, building_id):
        return "mp3d_category"


@dataclass(frozen=True)
class AnalyticRenderParams(Params):
    stage_name: ClassVar[str] = "render"
    height: int = param(64, ge=8)
    matte_ranks: int = param(6, ge=1)
    baseline: float = param(0.26, gt=0)


def _render(ctx):
    scene, _ = scene_of(ctx.building_id)
    xyz = ctx.scan_xyz[ctx.views.start:ctx.views.stop]
    out = {k: [] for k in ("color", "depth", "normal", "matte_label", "matte_coverage")}
    for scan in xyz:
        views = [render(scene, scan + off, ctx.params.height, 4, ctx.params.matte_ranks) for off in ctx.rig]
        for k in out:
            if k == "color":
                out[k].append(np.zeros((4, ctx.dims["H"], ctx.dims["W"], 3), np.uint8))
            else:
                out[k].append(np.stack([v[k] for v in views]))
    for k, v in out.items():
        ctx.write(k, np.stack(v))


def layout_registry() -> Registry:
    analytic_render = Stage("render", (), product_render.STAGE.outputs, AnalyticRenderParams, "1", _render,
                            dims=product_render.render_dims)
    return Registry([analytic_render, matte_labels.STAGE, label_remap.STAGE, crf.STAGE, edge_scan.STAGE,
                     bottom_boundary.STAGE, validity.STAGE], sources=AnalyticSources(),
                    default_config="")
