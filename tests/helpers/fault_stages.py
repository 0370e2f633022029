"""Test-only stages for the fault suite: the product's real source adapters (so every bad-input error
is the one a user would see) feeding cheap non-Blender stages.

  render  (shard): load_building() for real (house, PLY, OBJ, label transfer), write the face count
                   per view, and pass on every source warning as a task warning. With V360_TEST_GATE=FILE
                   it first creates FILE.reached, then waits until FILE exists (so a test can hold a build while
                   it holds the lock, and kill it at a known point).
  double  (shard): a deterministic pseudo-random (H, W) array per view and camera: incompressible, so
                   a full disk fails on its shard write.
  summary (dataset): writes report_dir/index.html (16 KiB) listing every building's face count.

Never used by the product: the CLI loads it only through the hidden --registry option.
"""
from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from v360 import sources as real_sources
from v360.framework.registry import Registry
from v360.framework.stage import ArraySpec, Params, Stage, param


@dataclass(frozen=True)
class LoadParams(Params):
    stage_name: ClassVar[str] = "render"
    height: int = param(8, ge=2)
    matte_ranks: int = param(2, ge=1)
    baseline: float = param(0.26, gt=0)


def _load(ctx):
    gate = os.environ.get("V360_TEST_GATE")  # concurrency tests: hold the run here until the file exists
    if gate:
        Path(gate + ".reached").touch()  # ... and say that the run is there (between two writes)
        deadline = time.time() + 120
        while not os.path.exists(gate) and time.time() < deadline:
            time.sleep(0.05)
    b = real_sources.load_building(ctx.source, ctx.building_id, ctx.data_root)
    for w in b.warnings:
        ctx.warn(w)
    ctx.write("n_faces", np.full(len(ctx.views), len(b.mesh.faces), np.int32))


@dataclass(frozen=True)
class NoiseParams(Params):
    stage_name: ClassVar[str] = "double"


def _noise(ctx):
    n = ctx.read("n_faces")
    seed = int.from_bytes(hashlib.sha256(f"{ctx.source}/{ctx.building_id}/{ctx.views.start}".encode()).digest()[:8],
                          "little")
    noise = np.random.default_rng(seed).random((len(ctx.views), 4, ctx.dims["H"], ctx.dims["W"]), np.float32)
    ctx.write("noise", noise + n[:, None, None, None].astype(np.float32))


@dataclass(frozen=True)
class SummaryParams(Params):
    stage_name: ClassVar[str] = "summary"


def _summary(ctx):
    rows = []
    for source, bid in ctx.buildings:
        rows.append(f"<li>{source}/{bid}: {int(np.asarray(ctx.store.array(source, bid, 'n_faces')[:]).max())}</li>")
    html = "<html><body><ul>" + "".join(rows) + "</ul><!--" + "x" * 16384 + "--></body></html>"
    Path(ctx.report_dir).mkdir(parents=True, exist_ok=True)
    Path(ctx.report_dir, "index.html").write_text(html)


def _dims(p: LoadParams) -> dict:
    return {"H": p.height, "W": 2 * p.height, "K": p.matte_ranks, "baseline": p.baseline}


def fault_registry() -> Registry:
    return Registry([
        Stage("render", (), (ArraySpec("n_faces", "int32", (), per_camera=False),), LoadParams, "1", _load,
              dims=_dims),
        Stage("double", ("render",), (ArraySpec("noise", "float32", ("H", "W")),), NoiseParams, "1", _noise,
              inputs=("n_faces",)),
        Stage("summary", ("double",), (), SummaryParams, "1", _summary, scope="dataset"),
    ], sources=real_sources, default_config="")
