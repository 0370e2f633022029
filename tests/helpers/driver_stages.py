"""Test-only stages for the driver at scale, scene affinity and worker death (issue 17).

chain_registry: the product's task graph shape with no work: seven chained shard stages that write
  no arrays, then a dataset-scope task (bench/driver.py times the planner, runner and store on it).
scene_registry: a render stage that keeps the last building's "scene" per worker process, as the
  render server does, and records whether it built one (marker facts "scene_reused"); it can also
  kill its own worker process on its first attempts (V360_TEST_DEATHS: a folder counting attempts).

Never used by the product: the CLI loads them only through the hidden --registry option.
"""
from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from v360.framework.registry import Registry
from v360.framework.stage import Params, Stage, param

from .framework_stages import FakeSources, GenParams, gen_dims

class ChainSources(FakeSources):
    """Buildings "synthetic/<name>-v<N>": N scan positions (any number of distinct buildings of one size)."""

    @staticmethod
    def scan_positions(source, building_id, data_root):
        return FakeSources.scan_positions(source, "t" + building_id.rsplit("-v", 1)[-1], data_root)


CHAIN = ("render", "matte_labels", "label_remap", "crf", "edge_scan", "bottom_boundary", "validity")


def _noop(ctx) -> None:
    """Nothing, except where $V360_TEST_FAIL is "<stage>:<building id>": that stage's tasks of that
    building fail (tests a failure inside a fused chain of a shard's tasks)."""
    spec = getattr(ctx, "spec", None)
    if spec is not None and os.environ.get("V360_TEST_FAIL") == f"{spec.stage}:{spec.building_id}":
        raise RuntimeError(f"injected failure of {spec.stage} for {spec.building_id}")


def _params_class(stage: str) -> type[Params]:
    """An empty Params class for `stage`, kept as a module attribute (picklable by name)."""
    name = f"{stage.title().replace('_', '')}Params"
    cls = dataclass(frozen=True)(type(name, (Params,), {"__annotations__": {"stage_name": ClassVar[str]},
                                                        "stage_name": stage, "__module__": __name__}))
    globals()[name] = cls
    return cls


_CHAIN_PARAMS = {name: _params_class(name) for name in CHAIN[1:] + ("report",)}


def chain_registry() -> Registry:
    stages = [Stage("render", (), (), GenParams, "1", _noop, dims=gen_dims)]
    for prev, name in zip(CHAIN, CHAIN[1:]):
        stages.append(Stage(name, (prev,), (), _CHAIN_PARAMS[name], "1", _noop))
    stages.append(Stage("report", (CHAIN[-1],), (), _CHAIN_PARAMS["report"], "1", _noop, scope="dataset"))
    return Registry(stages, sources=ChainSources(), default_config="")


@dataclass(frozen=True)
class SceneParams(Params):
    stage_name: ClassVar[str] = "render"
    height: int = param(4, ge=2)
    matte_ranks: int = param(1, ge=1)
    baseline: float = param(0.26, gt=0)
    scene_s: float = param(0.3, ge=0, significant=False, doc="seconds a scene build takes")
    shard_s: float = param(0.1, ge=0, significant=False, doc="seconds a shard takes once the scene is built")
    die_building: str = param("", significant=False, doc="building whose shard 0 kills its worker process")
    die_times: int = param(0, ge=0, significant=False, doc="how many attempts of that task kill their worker")


_scene: dict = {"building": None}  # per worker process, like the render server's scene


def _render(ctx) -> None:
    p = ctx.params
    if p.die_building == ctx.building_id and ctx.views.start == 0 and p.die_times:
        tally = Path(os.environ["V360_TEST_DEATHS"]) / f"{ctx.building_id}-attempts"
        with open(tally, "a") as f:
            f.write(f"{os.getpid()}\n")
        if len(tally.read_text().split()) <= p.die_times:
            time.sleep(2.0)  # mid-task (the worker has reported it as executing)
            os.kill(os.getpid(), signal.SIGKILL)
    reused = _scene["building"] == (ctx.source, ctx.building_id)
    if not reused:
        time.sleep(p.scene_s)
        _scene["building"] = (ctx.source, ctx.building_id)
    time.sleep(p.shard_s)
    ctx.record("render", {"scene_reused": reused, "pid": os.getpid()})


@dataclass(frozen=True)
class AfterParams(Params):
    stage_name: ClassVar[str] = "after"


def scene_registry() -> Registry:
    return Registry([
        Stage("render", (), (), SceneParams, "1", _render, dims=lambda p: {"H": p.height, "W": 2 * p.height,
                                                                            "K": p.matte_ranks, "baseline": p.baseline}),
        Stage("after", ("render",), (), AfterParams, "1", _noop),
        Stage("report", ("after",), (), _CHAIN_PARAMS["report"], "1", _noop, scope="dataset"),
    ], sources=ChainSources(), default_config="")
