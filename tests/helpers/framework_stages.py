"""Test-only stages and buildings for exercising the pipeline framework without Blender.

Never used by the product: the CLI loads them only through the hidden --registry option.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from v360.framework.registry import Registry
from v360.framework.stage import ArraySpec, Params, Stage, param
from v360.sources.building import ScanPositions

# Buildings: "synthetic/tN" has N scan positions; "synthetic/bad" cannot be read.
class FakeSources:
    @staticmethod
    def scan_positions(source, building_id, data_root):
        if building_id == "bad":
            raise ValueError("synthetic/bad: scan list file /nowhere/bad.house is missing")
        n = int(building_id.lstrip("t"))
        xyz = np.stack([np.arange(n) * 0.5, np.zeros(n), np.full(n, 1.5)], axis=1)
        return ScanPositions(names=[f"{FakeSources.scan_prefix}{i}" for i in range(n)], xyz=xyz)

    @staticmethod
    def label_space(source, building_id):
        return "mp3d_category"

    # what the buildings are "made of"; test_state changes these in turn
    scan_prefix = "p"
    input_files = {"t.house": 100}

    @classmethod
    def input_fingerprint(cls, source, building_id, data_root):
        return dict(cls.input_files)


def _trace(stage: str, ctx) -> None:
    """Append `stage building first_view` to $V360_TEST_TRACE (tests count which tasks ran)."""
    trace = os.environ.get("V360_TEST_TRACE")
    if trace:
        with open(trace, "a") as f:
            f.write(f"{stage} {ctx.building_id} {ctx.views.start}\n")


@dataclass(frozen=True)
class GenParams(Params):
    stage_name: ClassVar[str] = "render"
    height: int = param(8, ge=2)
    matte_ranks: int = param(2, ge=1)
    baseline: float = param(0.26, gt=0)
    scale: float = param(1.0)
    delay: float = param(0.0, ge=0, significant=False)
    fail_building: str = param("", doc="building id whose tasks fail (tests --keep-going)")


def _gen(ctx):
    p = ctx.params
    if p.fail_building and ctx.building_id == p.fail_building:
        raise RuntimeError(f"injected failure for {ctx.building_id}")
    time.sleep(p.delay)
    h, w = ctx.dims["H"], ctx.dims["W"]
    xyz = ctx.scan_xyz[ctx.views.start:ctx.views.stop]
    cams = xyz[:, None, :] + ctx.rig[None]
    base = np.arange(h * w, dtype=np.float32).reshape(h, w) * p.scale
    depth = base[None, None] + cams[..., 0, None, None].astype(np.float32) * 100
    ctx.write("depth", depth.astype(np.float32))
    _trace("gen", ctx)


@dataclass(frozen=True)
class DoubleParams(Params):
    stage_name: ClassVar[str] = "double"
    factor: float = param(2.0)


def _double(ctx):
    d = ctx.read("depth")
    ctx.write("twice", (d * ctx.params.factor).astype(np.float32))
    ctx.write("colsum", d.sum(axis=2).astype(np.float32))
    _trace("double", ctx)


@dataclass(frozen=True)
class SummaryParams(Params):
    stage_name: ClassVar[str] = "summary"


def _summary(ctx):
    total = {}
    for source, bid in ctx.buildings:
        total[f"{source}/{bid}"] = float(np.asarray(ctx.store.array(source, bid, "twice")[:]).sum())
    Path(ctx.report_dir).mkdir(parents=True, exist_ok=True)
    Path(ctx.report_dir, "summary.json").write_text(json.dumps(total))


def gen_dims(p: GenParams) -> dict:
    return {"H": p.height, "W": 2 * p.height, "K": p.matte_ranks, "baseline": p.baseline}


def framework_registry() -> Registry:
    return Registry([
        Stage("render", (), (ArraySpec("depth", "float32", ("H", "W")),), GenParams, "1", _gen, dims=gen_dims),
        Stage("double", ("render",), (ArraySpec("twice", "float32", ("H", "W")),
                                      ArraySpec("colsum", "float32", ("W",))), DoubleParams, "1", _double,
              inputs=("depth",)),
        Stage("summary", ("double",), (), SummaryParams, "1", _summary, scope="dataset"),
    ], sources=FakeSources(), default_config="")


def state_registry(double_version: str = "1") -> Registry:
    """render -> double -> the product's QA report (test_state: every view of task state)."""
    from v360 import report

    return Registry([
        Stage("render", (), (ArraySpec("depth", "float32", ("H", "W")),), GenParams, "1", _gen, dims=gen_dims),
        Stage("double", ("render",), (ArraySpec("twice", "float32", ("H", "W")),
                                      ArraySpec("colsum", "float32", ("W",))), DoubleParams, double_version,
              _double, inputs=("depth",)),
        dataclasses.replace(report.STAGE, upstream=("double",)),
    ], sources=FakeSources(), default_config="")


def state_registry_double_v2() -> Registry:
    return state_registry(double_version="2")


@dataclass(frozen=True)
class DeviceGenParams(GenParams):
    """GenParams with a render device and the dask resource a non-CPU render asks for (test_render_device)."""

    device: str = param("cpu", significant=False)
    resource: str = param("FAKE_GPU", significant=False)


def _device_resources(p: DeviceGenParams) -> dict:
    return {} if p.device == "cpu" else {p.resource: 1}


def device_registry() -> Registry:
    """framework_registry whose render asks for a dask resource unless render.device is "cpu"."""
    reg = framework_registry()
    render = dataclasses.replace(reg.get("render"), params=DeviceGenParams, resources=_device_resources)
    return Registry([render] + [s for s in reg.stages if s.name != "render"], sources=FakeSources(),
                    default_config="")
