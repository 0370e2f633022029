"""matte_labels: per-pixel majority vote over the render's Cryptomatte-style matte ranks.

The render stage stores, per pixel, K (label, coverage) ranks. Several ranks may carry the same
source label (e.g. two objects or materials of one category), so coverage is summed per distinct
label first; the winner is the label with the largest summed coverage. Labels are never blended.
Ranks with coverage <= 0 (or non-finite) are empty. Label -1 (unlabelled faces) with coverage
is a real surface and takes part in the vote like any other label.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.framework.stage import ArraySpec, Params, Stage, TaskContext, param


@dataclass(frozen=True)
class MatteLabelsParams(Params):
    stage_name: ClassVar[str] = "matte_labels"
    min_coverage: float = param(0.0, ge=0.0, lt=1.0,
                                doc="pixels whose total matte coverage is at or below this are void (-1)")


def vote_labels(matte_label: np.ndarray, matte_coverage: np.ndarray,
                min_coverage: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Majority vote over matte ranks.

    matte_label int32 (..., K), matte_coverage float32 (..., K) ->
    source_label int32 (...) (-1 where there is no coverage) and
    matte_confidence float32 (...) = winner's summed coverage / total coverage (0 where none).
    Ties go to the label of the lowest rank (rank 0 = highest coverage in the render).
    """
    lab = np.asarray(matte_label)
    cov = np.asarray(matte_coverage, dtype=np.float64)
    if lab.shape != cov.shape:
        raise ValueError(f"matte_label {lab.shape} and matte_coverage {cov.shape} differ")
    cov = np.where(np.isfinite(cov) & (cov > 0), cov, 0.0)
    k = lab.shape[-1]
    summed = np.zeros(cov.shape, np.float64)
    for j in range(k):  # summed[..., i] = coverage of all ranks sharing rank i's label
        summed += np.where(lab == lab[..., j:j + 1], cov[..., j:j + 1], 0.0)
    summed = np.where(cov > 0, summed, -1.0)  # empty ranks never win
    win = np.argmax(summed, axis=-1)[..., None]
    best = np.take_along_axis(summed, win, axis=-1)[..., 0]
    total = cov.sum(axis=-1)
    label = np.take_along_axis(lab, win, axis=-1)[..., 0].astype(np.int32)
    has = (total > min_coverage) & (best > 0)
    label = np.where(has, label, -1).astype(np.int32)
    conf = np.where(has, best / np.where(total > 0, total, 1.0), 0.0).astype(np.float32)
    return label, conf


def run(ctx: TaskContext) -> None:
    """Reads render.matte_label / matte_coverage (V, 4, H, W, K); writes source_label int32 and
    matte_confidence float32 (V, 4, H, W)."""
    lab = ctx.read("matte_label")
    cov = ctx.read("matte_coverage")
    out_l = np.full(lab.shape[:-1], -1, np.int32)
    out_c = np.zeros(lab.shape[:-1], np.float32)
    for i in range(lab.shape[0]):
        for c in range(lab.shape[1]):
            out_l[i, c], out_c[i, c] = vote_labels(lab[i, c], cov[i, c], ctx.params.min_coverage)
    ctx.write("source_label", out_l)
    ctx.write("matte_confidence", out_c)


STAGE = Stage(
    name="matte_labels",
    inputs=("matte_label", "matte_coverage"),
    outputs=(
        ArraySpec("source_label", "int32", ("H", "W"), fill=-1, doc="majority-vote source label (Matterport3D category index / Stanford2D3D class id); −1 = void"),
        ArraySpec("matte_confidence", "float32", ("H", "W"), fill=0.0, doc="coverage share of the winning label"),
    ),
    params=MatteLabelsParams,
    version="1",
    run=run,
    doc="majority vote of the matte ranks (labels are never blended)",
)
