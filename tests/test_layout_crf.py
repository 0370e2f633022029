"""Unit tests of the crf stage on small hand-made layout maps."""
from __future__ import annotations

import time

import numpy as np
import pytest

from helpers.analytic import StoreContext
from v360.conventions import pixel_lon_lat
from v360.framework.stage import ConfigError
from v360.stages import crf
from v360.stages.crf import CrfParams, fill_layout, layout_inputs, normal_layout_class
from v360.labels import load_label_tables

H, W = 32, 64


def room_map(h=H, w=W, top=8, bottom=24):
    """Ceiling rows [0, top), wall [top, bottom), floor below; matching camera-facing normals."""
    lay = np.full((h, w), 2, np.uint8)
    lay[:top] = 1
    lay[bottom:] = 3
    lon, _ = pixel_lon_lat(h, w)
    nrm = np.zeros((h, w, 3), np.float32)
    nrm[..., 0] = -np.sin(lon)[None]
    nrm[..., 1] = -np.cos(lon)[None]
    nrm[:top] = (0, 0, -1)
    nrm[bottom:] = (0, 0, 1)
    return lay, nrm


def test_fill_hole_with_surrounding_class():
    lay, nrm = room_map()
    hole = lay.copy()
    hole[12:20, 20:30] = 4  # a picture on the wall
    hole[2:6, 40:50] = 4  # a lamp on the ceiling
    out = fill_layout(hole, nrm)
    assert out.dtype == np.uint8 and out.shape == (H, W)
    assert np.array_equal(out, lay)


def test_seam_hole_filled_like_any_other():
    h, w = 128, 256  # large enough against the 35 px bilateral sigma
    lay, nrm = room_map(h, w, 32, 96)
    # a wide hole ending at the seam: its wall pixels' normals match only columns across the seam
    hole = lay.copy()
    hole[16:112, w - w // 4:] = 4
    assert np.array_equal(fill_layout(hole, nrm), lay)
    unpadded = fill_layout(hole, nrm, CrfParams(seam_pad=0.0, normal_prior=0.25))
    assert (unpadded != lay).sum() > 500  # what the padding is for (without the normal prior)
    # a hole crossing column 0 is filled exactly like the same hole away from the seam
    hole = lay.copy()
    hole[16:112, np.r_[w - w // 4:w, 0:w // 8]] = 4
    out = fill_layout(hole, nrm)
    s = w // 2
    shifted = fill_layout(np.roll(hole, s, axis=1), np.roll(nrm, s, axis=1))
    assert np.array_equal(out, lay) and np.array_equal(np.roll(shifted, -s, axis=1), out)


def test_unlabelled_wall_with_its_own_normal_is_wall():
    """Issue 8: a whole wall unlabelled, with a normal no labelled pixel shares (a wall at an angle
    the others are not), was filled from the ceiling and floor around it; the normal prior makes
    it wall."""
    h, w = 128, 256
    lay, nrm = room_map(h, w, 32, 96)
    hole = lay.copy()
    cols = slice(40, 216)  # wide: the labelled walls are far beyond the bilateral sigma
    hole[32:96, cols] = 4
    nrm[32:96, cols] = (0.96, 0.28, 0.0)
    assert np.array_equal(fill_layout(hole, nrm), lay)
    uniform = fill_layout(hole, nrm, CrfParams(normal_prior=0.25))
    assert (uniform[32:96, cols] != 2).mean() > 0.2  # what the prior is for


def test_all_other_uses_normals():
    lay, nrm = room_map()
    other = np.where(lay > 0, 4, 0).astype(np.uint8)
    out = fill_layout(other, nrm)
    assert np.array_equal(out, lay)
    # no normals either: still only layout classes where a surface exists
    out0 = fill_layout(other, np.zeros_like(nrm))
    assert set(np.unique(out0)) <= {1, 2, 3}
    assert np.all(normal_layout_class(np.zeros((2, 3))) == 2)


def test_no_surface_stays_zero_and_nan_inputs():
    tables = load_label_tables("mp3d_category")
    sem = np.full((H, W), 1, np.uint8)  # wall
    sem[:8] = 3
    sem[24:] = 2
    sem[10:14, 10:14] = 11  # wall object
    depth = np.full((H, W), 2.0, np.float32)
    depth[0:2] = np.nan  # NaN depth -> no surface
    depth[30:] = 0.0
    depth[12, 12] = np.inf
    l4 = layout_inputs(sem, depth, tables)
    assert np.all(l4[:2] == 0) and np.all(l4[30:] == 0) and l4[12, 12] == 0
    assert np.all(l4[10:14, 10:14][l4[10:14, 10:14] > 0] == 4)
    _, nrm = room_map()
    nrm[5, 5] = np.nan
    out = fill_layout(l4, nrm)
    assert np.all(out[l4 == 0] == 0) and np.all(out[l4 > 0] > 0) and out.max() <= 3
    assert np.all(out[10:14, 10:14][l4[10:14, 10:14] > 0] == 2)


def test_non_contiguous_and_other_dtypes_do_not_crash():
    lay, nrm = room_map()
    hole = lay.copy()
    hole[12:20, 20:30] = 4
    big = np.zeros((W, H, 3), np.float64)  # transposed (non-C-contiguous) float64 view
    nrm_view = big.transpose(1, 0, 2)
    nrm_view[...] = nrm
    lay_view = np.asfortranarray(hole.astype(np.int64))
    out = fill_layout(lay_view, nrm_view)
    assert np.array_equal(out, lay)


def test_keep_known_param():
    lay, nrm = room_map()
    noisy = lay.copy()
    noisy[15, 30] = 1  # a single wrong "ceiling" pixel in the wall
    assert fill_layout(noisy, nrm)[15, 30] == 1  # known pixels are kept by default
    free = fill_layout(noisy, nrm, CrfParams(keep_known=False))
    assert free.max() <= 3 and set(np.unique(free)) <= {1, 2, 3}


def test_params_validated():
    with pytest.raises(ConfigError, match="crf.known_prob"):
        CrfParams(known_prob=1.5)
    with pytest.raises(ConfigError, match="crf.iterations"):
        CrfParams(iterations=0)
    assert CrfParams().significant()["sxy_gaussian"] == 7.0


def test_wrapper_and_timing(capsys):
    tables = load_label_tables("mp3d_category")
    h, w = 256, 512
    lay, nrm = room_map(h, w, 60, 190)
    sem = np.select([lay == 1, lay == 2, lay == 3], [3, 1, 2]).astype(np.uint8)
    sem[100:140, 100:200] = 11
    arrays = {"semantic": np.stack([sem] * 4)[None], "depth": np.ones((1, 4, h, w), np.float32),
              "normal": np.stack([nrm] * 4)[None], "matte_label": np.zeros((1, 4, h, w, 6), np.int32)}
    arrays["semantic"][0, 3] = 14  # a camera with nothing but objects
    ctx = StoreContext(crf.STAGE, arrays)
    t = time.perf_counter()
    crf.STAGE.run(ctx)
    dt = (time.perf_counter() - t) / 4
    assert np.array_equal(arrays["layout"][0, 0], lay)
    assert np.all(arrays["layout_unfilled"][0, 0][100:140, 100:200] == 4)
    assert [(v, c) for _, v, c in ctx.warnings] == [(0, 3)]
    with capsys.disabled():
        print(f"\n  crf wrapper: {dt:.3f} s per 512x256 view (incl. 1.5x seam padding)")
