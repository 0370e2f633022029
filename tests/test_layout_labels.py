"""Unit and property tests of matte_labels and label_remap (tables, strict loading, remap)."""
from __future__ import annotations

import importlib.resources
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from v360.labels import tables as lr
from v360.stages.matte_labels import MatteLabelsParams, vote_labels

MANIFESTS = importlib.resources.files("v360.manifests")


def texts(space):
    return {f: (MANIFESTS / f).read_text(encoding="utf-8") for f in lr.TABLE_FILES[space]}


# ----------------------------------------------------------------------------- matte_labels
def test_vote_sums_ranks_sharing_a_label():
    # ranks: wall .3, floor .35, wall .25, none -> wall wins with .55 although floor has the top rank
    lab = np.array([[[4, 1, 1, -1]]], np.int32)
    cov = np.array([[[0.35, 0.3, 0.25, 0.0]]], np.float32)
    out, conf = vote_labels(lab, cov)
    assert out.dtype == np.int32 and conf.dtype == np.float32 and out.shape == (1, 1)
    assert out[0, 0] == 1 and conf[0, 0] == pytest.approx(0.55 / 0.9)


def test_vote_no_coverage_is_void_and_never_blends():
    lab = np.array([[[3, 7], [-1, -1]], [[2, 9], [5, 5]]], np.int32)
    cov = np.array([[[0.0, 0.0], [0.0, 0.0]], [[0.5, 0.5], [np.nan, 0.4]]], np.float32)
    out, conf = vote_labels(lab, cov)
    assert out.tolist() == [[-1, -1], [2, 5]]  # tie -> lower rank; NaN coverage ignored
    assert conf.tolist() == [[0.0, 0.0], [0.5, 1.0]]
    assert set(out.ravel()) <= set(lab.ravel()) | {-1}


def test_vote_min_coverage_param():
    lab = np.array([[[3]]], np.int32)
    out, _ = vote_labels(lab, np.array([[[0.05]]], np.float32), MatteLabelsParams(min_coverage=0.1).min_coverage)
    assert out[0, 0] == -1


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(1, 6).flatmap(lambda k: st.tuples(
    hnp.arrays(np.int32, (3, 4, k), elements=st.integers(-1, 4)),
    hnp.arrays(np.float32, (3, 4, k), elements=st.floats(0, 1, width=32)),
    st.permutations(list(range(k))))))
def test_vote_properties(data):
    lab, cov, perm = data
    out, conf = vote_labels(lab, cov)
    for idx in np.ndindex(lab.shape[:-1]):
        sums = {}
        for l, c in zip(lab[idx], cov[idx]):
            if c > 0:
                sums[int(l)] = sums.get(int(l), 0.0) + float(c)
        if not sums:
            assert out[idx] == -1 and conf[idx] == 0
            continue
        best = max(sums.values())
        assert sums[int(out[idx])] == pytest.approx(best, rel=1e-5)  # winner has the largest summed coverage
        assert conf[idx] == pytest.approx(best / sum(sums.values()), rel=1e-5)
        assert 0 < conf[idx] <= 1 + 1e-6
    # rank order only breaks ties: the winning coverage is permutation invariant
    out_p, conf_p = vote_labels(lab[..., perm], cov[..., perm])
    np.testing.assert_allclose(conf_p, conf, rtol=1e-5)


# ----------------------------------------------------------------------------- tables
def test_tables_cover_every_class():
    mp = lr.load_label_tables("mp3d_category")
    s2 = lr.load_label_tables("s2d3d_class")
    # every mpcat40 class mapped, every category row known
    rows = lr.read_tsv(texts("mp3d_category")["mpcat40_structural.tsv"], "m", ("mpcat40index",))
    assert sorted(r.integer("mpcat40index") for r in rows) == list(range(42))
    assert mp.known[2:].all() and not mp.known[1] and mp.known.size == 1659 + 2
    assert s2.known.all() and s2.known.size == 15
    assert mp.structural_names == lr.STRUCTURAL_NAMES and len(lr.STRUCTURAL_NAMES) == 16
    # layout classes of the structural classes (conventions.md)
    lay = dict(zip(mp.structural_names, mp.structural_layout))
    assert [lay[n] for n in ("ceiling", "wall", "door", "column", "beam", "floor")] == [1, 2, 2, 2, 2, 3]
    assert all(lay[n] == 4 for n in lr.STRUCTURAL_NAMES[8:] + ("window",))
    assert lay["void"] == 0


def test_mp3d_lookup_by_index_value():
    mp = lr.load_label_tables("mp3d_category")
    src = np.array([-1, 1, 2, 3, 4, 5, 30, 59, 32, 31, 14, 23, 1240, 9, 40], np.int32)
    sem, nyu, unknown = lr.remap_labels(src, mp)
    names = [lr.STRUCTURAL_NAMES[s] for s in sem]
    assert names == ["void", "wall", "door", "ceiling", "floor", "wall_object", "column", "beam", "stairs",
                     "railing", "window_covering", "storage", "object", "void", "void"]
    assert nyu.tolist() == [0, 1, 8, 22, 2, 11, 38, 38, 38, 38, 16, 15, 40, 0, 40]
    assert not unknown.any()
    assert sem.dtype == np.uint8 and nyu.dtype == np.uint8


def test_s2d3d_classes_and_instance_names():
    s2 = lr.load_label_tables("s2d3d_class")
    sem, nyu, unknown = lr.remap_labels(np.arange(-1, 14), s2)
    assert [lr.STRUCTURAL_NAMES[s] for s in sem] == [
        "void", "void", "ceiling", "floor", "wall", "beam", "column", "window", "door", "furniture", "furniture",
        "furniture", "storage", "wall_object", "object"]
    assert nyu.tolist() == [0, 0, 22, 2, 1, 38, 38, 9, 8, 7, 5, 6, 10, 30, 40]
    # every class in the dataset's instance list has a row
    names = json.loads((MANIFESTS / "s2d3d_semantic_labels.json").read_text())
    assert {n.split("_")[0] for n in names} == set(lr.S2D3D_CLASSES)


def test_unknown_labels_are_void_and_flagged():
    mp = lr.load_label_tables("mp3d_category")
    sem, nyu, unknown = lr.remap_labels(np.array([[0, 1660, -2, 99999, 1]]), mp)
    assert unknown.tolist() == [[True, True, True, True, False]]
    assert sem.tolist() == [[0, 0, 0, 0, 1]] and nyu.tolist() == [[0, 0, 0, 0, 1]]


def _broken(space, name, edit):
    t = texts(space)
    t[name] = edit(t[name])
    return t


@pytest.mark.parametrize("space,name,edit,message", [
    ("mp3d_category", "mpcat40_structural.tsv", lambda s: s + "5\ttable\tfurniture\n", "mpcat40_structural.tsv:44: duplicate"),
    ("mp3d_category", "mpcat40_structural.tsv", lambda s: s.replace("24\tcolumn\tcolumn", "24\tcolumn\tpillar"),
     "mpcat40_structural.tsv:26: unknown structural class 'pillar'"),
    ("mp3d_category", "mpcat40_structural.tsv", lambda s: s.replace("24\tcolumn\tcolumn", "24\tcolumns\tcolumn"),
     "mpcat40_structural.tsv:26: mpcat40 24 is 'column'"),
    ("mp3d_category", "mpcat40_structural.tsv", lambda s: s.replace("30\trailing\trailing\n", ""),
     "mpcat40_structural.tsv: missing rows for mpcat40index [30]"),
    ("mp3d_category", "mp3d_nyu40_fill.tsv", lambda s: s.splitlines()[0] + "\n", "no data rows"),
    ("mp3d_category", "mp3d_category_mapping.tsv", lambda s: s.replace("\n1240\t", "\n1241\t", 1),
     "mp3d_category_mapping.tsv:1242: duplicate index 1241"),
    ("mp3d_category", "mp3d_category_mapping.tsv", lambda s: s.replace("\t2\tfloor\n", "\t2\tflor\n", 1),
     "mp3d_category_mapping.tsv:5: mpcat40 2 is 'floor', not 'flor'"),
    ("mp3d_category", "mp3d_category_mapping.tsv", lambda s: "\n".join(l for l in s.split("\n") if not l.startswith("77\t")),
     "index values must be 1..1659; missing [77]"),
    ("mp3d_category", "mp3d_category_mapping.tsv", lambda s: s.replace("\n4\tfloor\tfloor\t2252\t11\t2\t", "\n4\tfloor\tfloor\t2252\t11\t\t", 1),
     "mp3d_category_mapping.tsv:5: empty nyu40id and no row in mp3d_nyu40_fill.tsv"),
    ("mp3d_category", "structural_classes.tsv", lambda s: s.replace("6\tcolumn\twall", "6\tcolumn\tpillar"),
     "structural_classes.tsv:8: unknown layout class 'pillar'"),
    ("mp3d_category", "structural_classes.tsv", lambda s: s.replace("\n7\tbeam", "\n6\tbeam"),
     "structural_classes.tsv:9: duplicate id 6"),
    ("s2d3d_class", "s2d3d_classes_map.tsv", lambda s: s.replace("board\twall_object", "board\tart"),
     "s2d3d_classes_map.tsv:14: unknown structural class 'art'"),
    ("s2d3d_class", "s2d3d_classes_map.tsv", lambda s: s.replace("13\tclutter\tobject\t40\totherprop\n", ""),
     "s2d3d_classes_map.tsv: missing rows for id [13]"),
    ("s2d3d_class", "s2d3d_classes_map.tsv", lambda s: s.replace("9\twindow", "9\twindw"),
     "s2d3d_classes_map.tsv:8: nyu40 9 'windw' does not match"),
    ("s2d3d_class", "s2d3d_classes_map.tsv", lambda s: s.replace("10\tsofa\tfurniture\t6", "10\tsofa\tfurniture"),
     "s2d3d_classes_map.tsv:12: 4 fields, header has 5"),
])
def test_strict_loading_names_file_and_line(space, name, edit, message):
    with pytest.raises(lr.LabelTableError) as e:
        lr.build_label_tables(space, _broken(space, name, edit))
    assert message in str(e.value)


def test_packaged_tables_load_strictly_as_shipped():
    for space in lr.LABEL_SPACES:
        t = lr.build_label_tables(space, texts(space))
        assert t.label_space == space
    with pytest.raises(lr.LabelTableError):
        lr.load_label_tables("scannet")


MP = lr.load_label_tables("mp3d_category")


@settings(max_examples=80, deadline=None)
@given(hnp.arrays(np.int32, hnp.array_shapes(min_dims=1, max_dims=3, max_side=12), elements=st.integers(-3, 1700)))
def test_remap_properties(src):
    sem, nyu, unknown = lr.remap_labels(src, MP)
    assert sem.shape == src.shape == nyu.shape == unknown.shape
    assert sem.max(initial=0) <= 15 and nyu.max(initial=0) <= 40
    assert np.array_equal(unknown, (src < -1) | (src == 0) | (src > 1659))
    assert np.all(sem[unknown] == 0) and np.all(nyu[unknown] == 0)
    assert np.all(sem[src == -1] == 0) and np.all(nyu[src == -1] == 0)
    # pixelwise: remapping a flattened copy gives the same values
    s2, n2, _ = lr.remap_labels(src.ravel(), MP)
    assert np.array_equal(s2, sem.ravel()) and np.array_equal(n2, nyu.ravel())
    # structural ids feed the layout classes consistently
    lay = lr.semantic_to_layout(sem, MP)
    assert set(np.unique(lay)) <= {1, 2, 3, 4}
    assert np.all(lay[sem == 0] == 4)


def test_semantic_to_layout_no_surface():
    sem = np.array([[3, 1, 2], [4, 13, 0]], np.uint8)
    surface = np.array([[True, True, True], [True, True, False]])
    assert lr.semantic_to_layout(sem, MP, surface).tolist() == [[1, 2, 3], [2, 4, 0]]


def test_remap_wrapper_warns_about_unknown_labels():
    from helpers.analytic import StoreContext
    from v360.stages import label_remap

    src = np.full((2, 4, 8, 16), 1, np.int32)
    src[1, 2, 0, :3] = [5000, 0, 5000]
    arrays = {"source_label": src, "depth": np.ones((2, 4, 8, 16), np.float32),
              "matte_label": np.zeros((2, 4, 8, 16, 6), np.int32)}
    ctx = StoreContext(label_remap.STAGE, arrays)
    label_remap.STAGE.run(ctx)
    assert arrays["semantic"].dtype == np.uint8 and arrays["semantic"].shape == (2, 4, 8, 16)
    assert [(v, c) for _, v, c in ctx.warnings] == [(1, 2)]
    assert "3 pixels" in ctx.warnings[0][0] and "[0, 5000]" in ctx.warnings[0][0]
    assert np.all(arrays["semantic"][1, 2, 0, :3] == 0) and np.all(arrays["nyu40"][0] == 1)
