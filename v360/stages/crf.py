"""crf: 4-class layout map (ceiling, wall, floor, other) filled by a normal-guided dense CRF.

The layout classes come from the structural classes (structural_classes.tsv `layout` column):
ceiling -> ceiling; wall, door, column, beam -> wall; floor -> floor; everything else, and void
labels on a surface, -> other. A fully connected CRF (pydensecrf2) with 4 labels fills "other":

- unary: a known class gets `known_prob` (0.75) on itself and the rest spread evenly over the
  other 3 labels; "other" pixels get `normal_prior` (0.5) on the class their normal implies
  (up -> floor, down -> ceiling, else wall) and the rest evenly: without it an unlabelled wall,
  whose normal no labelled pixel shares, was filled from the floor and ceiling around it (issue 8).
- pairwise: a Gaussian over pixel position (sigma `sxy_gaussian` = 7 px) and a bilateral term
  over position (sigma `sxy_bilateral` = 35 px) and the world-frame *normal map* (sigma
  `snormal_bilateral` = 0.2), both Potts with weights `compat_gaussian` / `compat_bilateral`.
  The bilateral term is built with `create_pairwise_bilateral` + `addPairwiseEnergy`, which take
  float features (`addPairwiseBilateral` only takes uint8 images). The weights (3 and 20) are
  ours, the paper gives only the sigmas: a bilateral weight well above the Gaussian one lets the
  normals decide furniture (vertical -> wall, up -> floor, down -> ceiling) rather than the
  nearest labelled pixels (with 3 / 10 one analytic furniture view dropped to 96 % agreement
  with the normals, with 3 / 20 every view is above 99 %).
- `iterations` (5) mean-field steps.

The panorama wraps around horizontally: the map is padded circularly with `seam_pad` * W columns
on each side, inferred, and cropped, so a hole that crosses column 0 is filled like any other.
The result takes the most probable of the three layout classes (the "other" label only carries
uncertainty and is never output). A view with no ceiling/wall/floor label at all has nothing to
propagate: there every surface pixel takes the class its normal implies (up -> floor, down ->
ceiling, else wall). With `keep_known` (default) pixels that already had a layout
class keep it and the CRF decides only the "other" pixels; pixels without a surface (depth 0
or not finite) are 0.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.conventions import BLENDER_DEPTH_MISS, LAYOUT_NONE, LAYOUT_OTHER
from v360.labels.tables import semantic_to_layout, tables_for
from v360.framework.stage import ArraySpec, Params, Stage, TaskContext, param

N_LABELS = 4  # CRF labels 0 ceiling, 1 wall, 2 floor, 3 other (= layout id - 1)


@dataclass(frozen=True)
class CrfParams(Params):
    stage_name: ClassVar[str] = "crf"
    known_prob: float = param(0.75, gt=0.25, lt=1.0, doc="unary probability of a known layout class on itself")
    sxy_gaussian: float = param(7.0, gt=0.0, doc="Gaussian pairwise: position sigma (px)")
    compat_gaussian: float = param(3.0, ge=0.0, doc="Gaussian pairwise: Potts weight")
    sxy_bilateral: float = param(35.0, gt=0.0, doc="bilateral pairwise: position sigma (px)")
    snormal_bilateral: float = param(0.2, gt=0.0, doc="bilateral pairwise: normal-vector sigma")
    compat_bilateral: float = param(20.0, ge=0.0, doc="bilateral pairwise (position + normal): Potts weight")
    iterations: int = param(5, ge=1, le=100, doc="mean-field iterations")
    seam_pad: float = param(0.25, ge=0.0, le=1.0, doc="circular padding each side, as a fraction of W")
    keep_known: bool = param(True, doc="pixels with a known layout class keep it (the CRF fills 'other' only)")
    normal_prior: float = param(0.5, ge=0.25, lt=1.0,
                                doc="unary probability of an 'other' pixel on the class its normal implies "
                                    "(0.25 = uniform)")


def fill_layout(layout4: np.ndarray, normal: np.ndarray, params: CrfParams = CrfParams()) -> np.ndarray:
    """Fill "other" pixels of a 4-class layout map.

    layout4 uint8 (H, W): 0 no surface, 1 ceiling, 2 wall, 3 floor, 4 other.
    normal float32 (H, W, 3): world-frame unit normals (0 where no surface; NaN treated as 0).
    Returns layout uint8 (H, W): 1/2/3 wherever layout4 != 0, else 0.
    """
    import pydensecrf.densecrf as dcrf
    from pydensecrf.utils import create_pairwise_bilateral

    lay = np.asarray(layout4).astype(np.uint8)
    if lay.ndim != 2:
        raise ValueError(f"layout4 must be (H, W), got {lay.shape}")
    h, w = lay.shape
    nrm = np.nan_to_num(np.asarray(normal, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if nrm.shape != (h, w, 3):
        raise ValueError(f"normal must be {(h, w, 3)}, got {nrm.shape}")
    surface = lay != LAYOUT_NONE
    known = surface & (lay >= 1) & (lay <= 3)
    out = np.where(known, lay, LAYOUT_NONE).astype(np.uint8)
    todo = surface & ~known
    if params.keep_known and not todo.any():
        return out
    if not known.any():  # nothing to propagate from: take the class the normal implies
        out[surface] = normal_layout_class(nrm)[surface]
        return out
    pad = min(w, int(round(params.seam_pad * w)))
    idx = np.r_[np.arange(w - pad, w), np.arange(w), np.arange(pad)]
    lay_p = lay[:, idx]
    nrm_p = np.ascontiguousarray(nrm[:, idx], dtype=np.float32)
    wp = lay_p.shape[1]

    prob = np.full((N_LABELS, h, wp), 1.0 / N_LABELS, np.float32)
    # "other" pixels lean towards the class their normal implies: a surface whose normal no
    # labelled pixel shares (an unlabelled wall) is otherwise filled from the nearest labels only
    other = lay_p == LAYOUT_OTHER
    implied = normal_layout_class(nrm_p)
    off_n = (1.0 - params.normal_prior) / (N_LABELS - 1)
    for c in (1, 2, 3):
        m = other & (implied == c)
        prob[:, m] = off_n
        prob[c - 1, m] = params.normal_prior
    off = (1.0 - params.known_prob) / (N_LABELS - 1)
    for c in (1, 2, 3):
        m = lay_p == c
        prob[:, m] = off
        prob[c - 1, m] = params.known_prob
    unary = np.ascontiguousarray(-np.log(prob).reshape(N_LABELS, -1), dtype=np.float32)

    crf = dcrf.DenseCRF2D(wp, h, N_LABELS)
    crf.setUnaryEnergy(unary)
    if params.compat_gaussian > 0:
        crf.addPairwiseGaussian(sxy=params.sxy_gaussian, compat=params.compat_gaussian,
                                kernel=dcrf.DIAG_KERNEL, normalization=dcrf.NORMALIZE_SYMMETRIC)
    if params.compat_bilateral > 0:
        feats = create_pairwise_bilateral(sdims=(params.sxy_bilateral, params.sxy_bilateral),
                                          schan=(params.snormal_bilateral,) * 3, img=nrm_p, chdim=2)
        crf.addPairwiseEnergy(np.ascontiguousarray(feats, dtype=np.float32), compat=params.compat_bilateral,
                              kernel=dcrf.DIAG_KERNEL, normalization=dcrf.NORMALIZE_SYMMETRIC)
    q = np.asarray(crf.inference(params.iterations), np.float32).reshape(N_LABELS, h, wp)[:, :, pad:pad + w]
    filled = (np.argmax(q[:3], axis=0) + 1).astype(np.uint8)
    sel = todo if params.keep_known else surface
    out[sel] = filled[sel]
    return out


def normal_layout_class(normal: np.ndarray, cos_limit: float = np.cos(np.radians(45.0))) -> np.ndarray:
    """Layout class implied by a world-frame normal, uint8 (...): normal pointing up (n_z > cos 45 deg)
    -> 3 floor, pointing down -> 1 ceiling, otherwise (vertical surfaces, zero normals) -> 2 wall."""
    nz = np.asarray(normal)[..., 2]
    return np.where(nz > cos_limit, 3, np.where(nz < -cos_limit, 1, 2)).astype(np.uint8)


def layout_inputs(semantic: np.ndarray, depth: np.ndarray, tables) -> np.ndarray:
    """semantic uint8 (H, W) + depth float32 (H, W) -> 4-class layout uint8 (H, W) before the fill
    (0 where depth is not a finite positive number, or a renderer's miss value >= 1e9)."""

    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        surface = np.isfinite(d) & (d > 0) & (d < BLENDER_DEPTH_MISS)
    return semantic_to_layout(semantic, tables, surface)


def run(ctx: TaskContext) -> None:
    """Reads label_remap.semantic (V, 4, H, W), render.depth (V, 4, H, W), render.normal
    (V, 4, H, W, 3); writes layout and layout_unfilled uint8 (V, 4, H, W)."""

    tables = tables_for(ctx)
    sem = ctx.read("semantic")
    depth = ctx.read("depth")
    normal = ctx.read("normal")
    out = np.zeros(sem.shape, np.uint8)
    unfilled = np.zeros(sem.shape, np.uint8)
    for i in range(sem.shape[0]):
        for c in range(sem.shape[1]):
            unfilled[i, c] = layout_inputs(sem[i, c], depth[i, c], tables)
            out[i, c] = fill_layout(unfilled[i, c], normal[i, c], ctx.params)
            n_other = int((unfilled[i, c] == LAYOUT_OTHER).sum())
            if n_other and not np.isin(unfilled[i, c], (1, 2, 3)).any():
                ctx.warn("crf: no ceiling, wall or floor labels in this view; layout taken from the normals",
                         view=ctx.views[i], camera=c)
    ctx.write("layout", out)
    ctx.write("layout_unfilled", unfilled)


STAGE = Stage(
    name="crf",
    inputs=("semantic", "depth", "normal"),
    outputs=(
        ArraySpec("layout", "uint8", ("H", "W"), fill=0, doc="after the CRF fill: 1 ceiling, 2 wall, 3 floor (0 only where no surface)"),
        ArraySpec("layout_unfilled", "uint8", ("H", "W"), fill=0, doc="layout classes before the CRF: 1 ceiling, 2 wall, 3 floor, 4 other, 0 no surface"),
    ),
    params=CrfParams,
    version="2",
    run=run,
    doc="normal-guided dense CRF fill of the 4-class layout map (seam-aware)",
)
