"""The QA report: pure statistics / encoders / HTML, the store wrapper on directly written stores,
the CLI path (`v360-stage report --rerun`), and the generated pages in headless Chromium."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from helpers import qa_store
from v360.conventions import theta_to_row
from v360.pipeline.cli import build as cli
from v360.pipeline.state import state
from v360.pipeline.store.store import Store
from v360 import report
from v360.report import qa

REG = "helpers.qa_store:qa_registry"


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def demo_store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("qa") / "360v.zarr"
    qa_store.make_store(path)
    return path


@pytest.fixture(scope="module")
def demo_report(demo_store, tmp_path_factory) -> tuple[Path, report.ReportResult]:
    out = tmp_path_factory.mktemp("qa_report") / "report"
    store = Store(str(demo_store), create=False)
    res = report.build_report(store, qa_store.qa_registry(), qa_store.all_params(), qa_store.building_list(), out)
    return out, res


def _pages(out: Path) -> dict[str, str]:
    return {str(p.relative_to(out)): p.read_text(encoding="utf-8") for p in out.rglob("*.html")}


# ---------------------------------------------------------------------------- pure parts
def test_lab_lightness_matches_known_values():
    L = qa.lab_lightness(np.array([[0, 0, 0], [255, 255, 255], [119, 119, 119], [255, 0, 0]], np.uint8))
    np.testing.assert_allclose(L[:2], [0.0, 100.0], atol=1e-6)
    assert abs(L[2] - 50.0) < 0.5  # sRGB 119 grey is L* ~ 50
    assert abs(L[3] - 53.24) < 0.05  # sRGB red


def test_moments_merge_equals_corrcoef():
    rng = np.random.default_rng(0)
    x = rng.normal(size=5000)
    y = 0.3 * x + rng.normal(size=5000) + 1e3  # large offset: merging must stay stable
    m = qa.Moments()
    for a in range(0, 5000, 700):
        m = m.merge(qa.Moments.of(x[a:a + 700], y[a:a + 700]))
    assert m.n == 5000
    assert abs(m.r - np.corrcoef(x, y)[0, 1]) < 1e-10
    assert math.isnan(qa.Moments().r) and math.isnan(qa.Moments.of([1, 1], [2, 3]).r)


def test_lighting_moments_uses_valid_pixels_only():
    depth = np.array([[1.0, 2.0, 4.0, 0.0]], np.float32)
    color = np.array([[[250] * 3, [150] * 3, [60] * 3, [0] * 3]], np.uint8)  # brighter = nearer
    m = qa.lighting_moments(color, depth, np.array([[True, True, True, True]]))
    assert m.n == 3 and m.r > 0.9  # the depth-0 pixel never counts
    m = qa.lighting_moments(color, depth, np.array([[True, False, True, False]]))
    assert m.n == 2


def test_outlier_rule_and_histogram():
    rule = qa.OutlierRule(near_m=0.5, near_frac=0.05, far_m=8.0, far_frac=0.25)
    depth = np.full((10, 10), 3.0, np.float32)
    depth[0, :6] = 0.3  # 6% near
    depth[1:4] = 9.0  # 30% far
    depth[9, 9] = 0.0  # a miss is neither
    valid = depth > 0
    near, far = rule.fractions(depth, valid)
    assert (near, far) == (0.06, 0.30)
    reasons = rule.reasons(near, far)
    assert len(reasons) == 2 and "nearer than 0.5 m" in reasons[0] and "farther than 8 m" in reasons[1]
    assert rule.reasons(0.05, 0.25) == []  # "more than"
    edges = np.array([0.0, 1.0, 2.0])
    np.testing.assert_array_equal(qa.histogram(np.array([0.5, 1.0, 1.5, 2.0, 99.0, -1.0]), edges), [1, 2, 2])


def test_png_encoder_round_trips_through_cv2():
    import cv2

    rng = np.random.default_rng(1)
    for shape in ((7, 13), (7, 13, 3), (5, 4, 4)):
        img = rng.integers(0, 256, size=shape, dtype=np.uint8)
        back = cv2.imdecode(np.frombuffer(qa.png_encode(img), np.uint8), cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            back = back[..., [2, 1, 0, 3][: img.shape[2]]]  # cv2 is BGR(A)
        np.testing.assert_array_equal(back, img)


def test_draw_boundaries_skips_invalid_columns_and_uses_theta_to_row():
    h, w = 32, 64
    img = np.zeros((h, w, 3), np.uint8)
    theta = np.full(w, 0.8, np.float32)
    theta[:10] = np.nan
    out = qa.draw_boundaries(img, h, [(theta, (0, 255, 0))])
    row = int(np.floor(theta_to_row(0.8, h)))
    assert (out[row, 10:] == (0, 255, 0)).all() and not out[:, :10].any()
    assert out.sum(axis=2).astype(bool).sum() == w - 10  # one pixel per drawn column, nothing else
    small = qa.draw_boundaries(qa.downscale(img, 2), h, [(theta, (255, 0, 255))])
    assert small.shape == (16, 32, 3) and (small[row // 2, 5:] == (255, 0, 255)).all() and not small[:, :5].any()
    masked = qa.masked_theta(np.ones(4), np.array([True, False, True, False]))
    assert np.isnan(masked[[1, 3]]).all() and (masked[[0, 2]] == 1).all()


def test_image_helpers():
    depth = np.array([[0.0, 1.0, 10.0, 50.0]], np.float32)
    rgb = qa.colorize_depth(depth, 10.0)
    assert rgb.shape == (1, 4, 3) and (rgb[0, 0] == 0).all() and (rgb[0, 2] == rgb[0, 3]).all()
    assert not (rgb[0, 1] == rgb[0, 2]).all()
    bar = qa.depth_colorbar(200, 10.0)
    assert bar.shape == (22, 200, 3) and (bar[bar.shape[0] - 6:] < 128).any()  # labels are drawn
    n = np.zeros((1, 2, 3), np.float32)
    n[0, 0] = (0, 0, 1)
    out = qa.normals_rgb(n)
    assert tuple(out[0, 0]) == (128, 128, 255) and not out[0, 1].any()
    pal = np.array([[0, 0, 0], [10, 20, 30]], np.uint8)
    assert tuple(qa.palette_image(np.array([[1, 7]]), pal)[0, 1]) == (10, 20, 30)
    assert qa.downscale(np.arange(16, dtype=np.uint8).reshape(4, 4), 2, "nearest").shape == (2, 2)
    for f in (2, 3, 5):  # nearest and mean agree on the size (the depth colour bar relies on it)
        img = np.zeros((256, 512, 3), np.uint8)
        assert qa.downscale(img, f, "nearest").shape == qa.downscale(img, f).shape == (256 // f, 512 // f, 3)
    assert qa.downscale_factor(512, 256) == 2 and qa.downscale_factor(512, 200) == 3 and qa.downscale_factor(64, 512) == 1


def test_html_helpers_escape_everything():
    assert qa.esc('<script>"&\'') == "&lt;script&gt;&quot;&amp;&#x27;"
    t = qa.table(["a<b"], [[(qa.esc("<x>"), "<x>")]])
    assert "<x>" not in t and "a&lt;b" in t and 'data-v="&lt;x&gt;"' in t
    svg = qa.hbar_chart([("<evil>", 0.5, "#123456", "<v>")], 1.0, title="<t>")
    assert "<evil>" not in svg and "<t>" not in svg and "&lt;evil&gt;" in svg
    page = qa.page("<title>", "<p>body</p>", "abc")
    assert "Content-Security-Policy" in page and "script-src 'nonce-abc'" in page and "<title>&lt;title&gt;" in page
    assert qa.fmt(float("nan")) == "–" and qa.fmt(None) == "–" and qa.fmt(12.345, 1, "%") == "12.3%"


def test_class_table_is_tolerant():
    t = report.parse_class_table("id\tname\tlayout\tcolor\n0\tvoid\tnone\t#000000\n1\twall\twall\t#aec7e8\n"
                                 "x\tbroken\n2\tfloor\tfloor\tnotacolour\n")
    assert t.names == {0: "void", 1: "wall", 2: "floor"} and t.colors[1] == (0xae, 0xc7, 0xe8)
    assert "1 malformed" in t.note and "not in the table" in t.name(9)
    assert report.parse_class_table("").note and report.parse_class_table("foo\tbar\n1\t2\n").names == {}
    assert tuple(t.palette()[1]) == (0xae, 0xc7, 0xe8) and tuple(t.palette()[200]) == (128, 128, 128)
    real = report.load_class_table()
    assert real.names.get(3) == "ceiling" or real.note  # the shipped table, or a note saying why not


def test_params_are_validated():
    from v360.framework.stage import ConfigError

    p = report.ReportParams()
    assert (p.near_m, p.near_frac, p.far_m, p.far_frac) == (0.5, 0.05, 8.0, 0.25)
    with pytest.raises(ConfigError, match="report.image_cameras"):
        report.ReportParams(image_cameras=("center", "left"))
    with pytest.raises(ConfigError, match="report.near_m"):
        report.ReportParams(near_m=9.0)
    with pytest.raises(ConfigError, match="report.near_frac"):
        report.ReportParams(near_frac=1.5)


# ---------------------------------------------------------------------------- run state
def test_shard_states_done_stale_failed_missing(tmp_path):
    store = qa_store.make_store(tmp_path / "s.zarr", buildings=(("synthetic", "box_room", 4, None),
                                                                ("synthetic", "broken", 2, "render_fails")))
    reg, params = qa_store.qa_registry(), qa_store.all_params()
    st = state.building_states(store, reg, params, "synthetic", "box_room", 2)
    assert all(s.state == "done" for sts in st.values() for s in sts)
    # code version of crf changed in shard 1's marker -> crf and everything after it stale there
    m = store.read_marker("crf", "synthetic", "box_room", 1)
    store.write_marker("crf", "synthetic", "box_room", 1, dataclasses.replace(m, version="0"))
    st = state.building_states(store, reg, params, "synthetic", "box_room", 2)
    assert st["crf"][1].state == "stale" and "code version" in st["crf"][1].reason
    assert st["edge_scan"][1].state == "stale" and st["validity"][1].state == "stale"
    assert st["label_remap"][1].state == "done" and st["crf"][0].state == "done"
    # a param changed -> stale; upstream recomputed (another output id) -> stale
    m = store.read_marker("render", "synthetic", "box_room", 0)
    store.write_marker("render", "synthetic", "box_room", 0, dataclasses.replace(m, output_id="new"))
    st = state.building_states(store, reg, params, "synthetic", "box_room", 2)
    assert st["render"][0].state == "done" and "recomputed" in st["matte_labels"][0].reason
    other = qa_store.all_params()
    other["render"] = type(other["render"])(height=qa_store.H, matte_ranks=qa_store.K, samples=99)
    st = state.building_states(store, reg, other, "synthetic", "box_room", 2)
    assert st["render"][1].state == "stale" and "render.samples" in st["render"][1].reason
    st = state.building_states(store, reg, params, "synthetic", "broken", 1)
    assert st["render"][0].state == "failed" and "boom" in st["render"][0].failure["error"]
    assert st["matte_labels"][0].state == "missing"


# ---------------------------------------------------------------------------- the report
def test_report_sections_escaping_images_and_failures(demo_report):
    out, res = demo_report
    pages = _pages(out)
    index = pages["index.html"]
    for section in ('id="summary"', 'id="failures"', 'id="buildings"', 'id="checks"', 'id="params"',
                    "Structural class frequency per source", "Depth histogram", "Layout validity rate",
                    "Lighting-bias check", "Outlier views", "Software versions", "Stage parameters"):
        assert section in index, section
    # every building listed, with its own page; the hostile id only ever appears escaped
    assert len(pages) == 1 + len(qa_store.DEMO)
    for source, bid, _, _ in qa_store.DEMO:
        slug = report.slug_for(source, bid)
        assert f'href="b/{slug}.html"' in index and f"b/{slug}.html" in pages
        assert qa.esc(bid) in index
    for name, text in pages.items():
        assert "<script>alert" not in text, name
        assert len(re.findall(r"<script\b", text)) == 1, name  # only our sorting script
        assert "http://" not in text.replace("http://www.w3.org/2000/svg", "") and "https://" not in text, name
    assert "evil&lt;script&gt;alert(1)&amp;&quot;&#x27;" in index
    # run summary: counts and failures (escaped error text, traceback)
    assert "<b>6</b> buildings" in index and "<b>18</b> views" in index and "<b>72</b> panoramas" in index
    assert "Failures (1)" in index and "RuntimeError: Blender exited with &lt;b&gt;boom&lt;/b&gt; &amp; &quot;quotes&quot;" in index
    assert "<b>boom</b>" not in index and "traceback" in index
    assert res.failures == 1
    # versions and params the data were built with
    for soft in ("v360", "numpy", "zarr", "dask", "blender"):
        assert f'data-v="{soft}"' in index, soft
    assert "5.0.1" in index and "matches the current configuration" in index
    # dataset checks: low lighting bias said in words, outliers flagged (view 1 stands 0.2 m from a wall)
    assert math.isfinite(res.overall_r) and abs(res.overall_r) < 0.3
    assert "low (|r| ≤ 0.3)" in index and "0.14" in index and "0.64" in index
    assert res.flagged >= 3 and "nearer than 0.5 m" in index
    # images: files next to the pages, decodable, referenced by the pages
    import cv2

    pngs = sorted((out / "img").rglob("*.png"))
    assert len(pngs) == res.images > 0
    for p in pngs[:: max(1, len(pngs) // 25)]:
        assert cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED) is not None, p
    refs = set(re.findall(r'src="([^"]+)"', "".join(pages.values())))
    for ref in refs:
        base = out if not ref.startswith("../") else out / "b"
        assert (base / ref).resolve().is_file(), ref
    thumbs = [p for p in pngs if p.name == "thumb.png"]
    assert len(thumbs) == len(qa_store.DEMO) - 1  # every building with colour; not the failed one
    assert len(re.findall(r"<img ", index)) == len(thumbs)  # the index shows thumbnails only


def test_building_pages_show_views_numbers_warnings(demo_report):
    out, _ = demo_report
    box = (out / "b" / f"{report.slug_for('synthetic', 'box_room')}.html").read_text()
    for kind in report.KINDS:
        assert f"-{kind}.png" in box
    for cam in ("center", "down", "up", "right"):
        assert f"v00000-{cam}-color.png" in box
    assert "87.5%" in box and "81.2%" in box  # valid top / bottom columns (7/8 and 13/16 of the columns)
    # why a view has no valid floor boundary (validity.bottom_reason), in the table and the view grid
    assert box.count("floor_height: 3% support") >= 2
    # issue 15: what each layout rule dropped, counted per building (views per rule, columns per check)
    assert "Layout rules: what was dropped and why" in box and "view: floor plane: too little support" in box
    assert "column: wall not one vertical plane" in box
    assert "flagged: " in box and "matte conf" in box and "wall_object" in box and "ceiling" in box
    assert "unknown source labels &lt;id 9999&gt;" in box
    mp = (out / "b" / f"{report.slug_for('matterport3d', '17DRP5sb8fy')}.html").read_text()
    assert "vertex colours &lt;fallback&gt;" in mp and "vertex_color" in mp and ">train<" in mp
    broken = (out / "b" / f"{report.slug_for('synthetic', 'broken')}.html").read_text()
    assert "Failures (1)" in broken and "&lt;b&gt;boom&lt;/b&gt;" in broken and "not computed" in broken
    half = (out / "b" / f"{report.slug_for('synthetic', 'half_done')}.html").read_text()
    assert "not run 1" in half
    assert "incomplete" in half
    # views 2, 3 have no validity: their numbers are '–', their images still show what exists
    row = re.search(r'<tr><td data-v="2\.0">.*?</tr>', half).group(0)
    assert "–" in row and "v00002-center-color.png" in half


def test_report_pages_split_and_rewrite(demo_store, tmp_path):
    store = Store(str(demo_store), create=False)
    out = tmp_path / "r"
    params = report.ReportParams(max_views_per_page=2, image_cameras=("center",), thumbnail_width=32)
    reg = qa_store.qa_registry()
    report.build_report(store, reg, qa_store.all_params(), [("synthetic", "box_room")], out, params)
    slug = report.slug_for("synthetic", "box_room")
    assert sorted(p.name for p in (out / "b").iterdir()) == [f"{slug}-p2.html", f"{slug}-p3.html", f"{slug}.html"]
    p3 = (out / "b" / f"{slug}-p3.html").read_text()
    assert 'id="v4"' in p3 and 'id="v0"' not in p3 and "-down-" not in p3
    assert f'href="{slug}-p3.html#v4"' in (out / "b" / f"{slug}.html").read_text()
    # files a user drops into the report folder, into b/ and into img/<building>/ (the folder is v360's own now)
    user = {"keep.txt": b"a user's file", "b/mine.html": b"<p>mine</p>", f"img/{slug}/mine.png": b"\x89PNG mine"}
    for rel, data in user.items():
        (out / rel).write_bytes(data)
    # a second run with fewer views per page and other cameras rewrites and deletes only v360's own files
    report.build_report(store, reg, qa_store.all_params(), [("synthetic", "box_room")], out, report.ReportParams())
    assert sorted(p.name for p in (out / "b").iterdir()) == ["mine.html", f"{slug}.html"]
    assert {rel: (out / rel).read_bytes() for rel in user} == user
    manifest = json.loads((out / ".v360-report.json").read_text())
    listed = set(manifest["files"])
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()} - {".v360-report.json"}
    assert on_disk == listed | set(user) and not listed & set(user)  # every other file is listed, and no user file
    assert not (out / ".v360-report.journal").exists() and not [p for p in on_disk if p.endswith(".v360-tmp")]


def test_report_lists_a_building_without_data(tmp_path):
    store = qa_store.make_store(tmp_path / "s.zarr", buildings=(("synthetic", "box_room", 2, None),))
    store.write_failure("render", "synthetic", "ghost", 0, {"key": "k", "task": "render/synthetic/ghost/shard-0",
                                                            "error": "SourceError: mesh <ghost.obj> missing"})
    out = tmp_path / "r"
    res = report.build_report(store, qa_store.qa_registry(), qa_store.all_params(),
                              [("synthetic", "box_room"), ("synthetic", "ghost")], out)
    index = (out / "index.html").read_text()
    assert res.failures == 1 and "no data" in index and "mesh &lt;ghost.obj&gt; missing" in index
    ghost = (out / "b" / f"{report.slug_for('synthetic', 'ghost')}.html").read_text()
    assert "no building group in the store" in ghost and "Failures (1)" in ghost


def test_report_stage_through_the_cli(demo_store, tmp_path, capsys):
    store = tmp_path / "360v.zarr"
    shutil.copytree(demo_store, store)
    roots = tmp_path / "roots"
    roots.mkdir()
    rep = tmp_path / "report"
    argv = ["report", "--rerun", "--out", str(store), "--workers", "0", "--quiet", "--registry", REG,
            "--report", str(rep), "--data-root", f"matterport3d={roots}", "--data-root", f"stanford2d3d={roots}",
            "--keep-going"] + [a for kv in qa_store.RENDER_SETS for a in ("--set", kv)]
    assert cli.stage_main(argv) == 0, capsys.readouterr().err
    assert (rep / "index.html").is_file()
    marker = json.loads((store / "_v360/markers/_dataset/report.json").read_text())
    assert marker["facts"]["failed_tasks"] == 1 and marker["facts"]["images"] > 0
    assert marker["facts"]["index"] == str(rep / "index.html")
    assert "evil&lt;script&gt;" in (rep / "index.html").read_text()


def test_report_cost_is_per_shard(demo_store, tmp_path, monkeypatch):
    """Reads go shard by shard (memory of one shard), never a whole building array at once."""
    store = Store(str(demo_store), create=False)
    shapes = []
    import zarr

    real = zarr.Array.__getitem__

    def spy(self, sel):
        out = real(self, sel)
        shapes.append(np.shape(out)[0] if np.ndim(out) else 0)
        return out

    real_region = Store.read_region

    def spy_region(self, source, building_id, name, views, array=None, vouched=None):
        shapes.append(len(views))
        return real_region(self, source, building_id, name, views, array=array, vouched=vouched)

    monkeypatch.setattr(zarr.Array, "__getitem__", spy)
    monkeypatch.setattr(Store, "read_region", spy_region)
    report.build_report(store, qa_store.qa_registry(), qa_store.all_params(), [("synthetic", "box_room")],
                        tmp_path / "r", report.ReportParams(image_cameras=("center",)))
    assert shapes and max(shapes) <= qa_store.VPS


# ---------------------------------------------------------------------------- in a real browser
@pytest.fixture(scope="session")
def chromium_exe():
    from helpers import chromium

    exe, why = chromium.find_or_install_chromium(timeout_s=900)
    if exe is None:
        msg = f"headless Chromium browser test not run: {why}"
        if os.environ.get("V360_REQUIRE_BROWSER") or os.environ.get("CI"):
            pytest.fail(msg)
        print(msg, file=sys.stderr)
        warnings.warn(msg)
        pytest.skip(msg)
    return exe


def test_report_in_headless_chromium(chromium_exe, demo_report, tmp_path):
    from helpers import chromium

    out, _ = demo_report
    with chromium.Browser(chromium_exe, tmp_path / "profile", timeout=60) as browser:
        res = browser.open((out / "index.html").as_uri())
        shot = browser.screenshot(tmp_path / "index.png")
        assert res["errors"] == [], res["errors"]
        assert res["images"] > 0 and res["broken"] == [], res["broken"]
        assert res["scripts"] == 1
        for source, bid, _, _ in qa_store.DEMO:
            assert bid in res["text"], bid  # rendered as text, not markup
            assert f"b/{report.slug_for(source, bid)}.html" in res["links"]
        sort = browser.evaluate(chromium.SORT_BY_VIEWS_JS)
        assert sort["asc"] == sorted(sort["asc"]) and sort["desc"] == sorted(sort["desc"], reverse=True)
        for source, bid, _, _ in qa_store.DEMO:
            page = browser.open((out / "b" / f"{report.slug_for(source, bid)}.html").as_uri())
            assert page["errors"] == [], (bid, page["errors"])
            assert page["broken"] == [], (bid, page["broken"])
            assert page["scripts"] == 1 and bid in page["text"]
        browser.screenshot(tmp_path / "building.png")
    assert shot.stat().st_size > 10_000 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"screenshots: {tmp_path / 'index.png'}, {tmp_path / 'building.png'}")


@pytest.mark.slow
def test_demo_build_report_in_headless_chromium(chromium_exe, tmp_path):
    """The real chain on the demo buildings (reduced size and samples to stay near a minute on two
    cores), then its report in Chromium: every section filled from real stage outputs."""
    import subprocess

    from helpers import chromium

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "v360.pipeline.cli.build", "--buildings", str(root / "manifests/demo.txt"),
           "--config", str(root / "manifests/demo_config.toml"), "--out", str(out / "360v.zarr"),
           "--set", "render.height=64", "--set", "render.samples=8", "--workers", "2", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    index = out / "360v.zarr.report" / "index.html"
    demo = [ln.split("#")[0].strip() for ln in (root / "manifests/demo.txt").read_text().splitlines()]
    demo = [d.split("/", 1) for d in demo if d]
    text = index.read_text()
    assert "No failures." in text and "Failures (0)" in text
    with chromium.Browser(chromium_exe, tmp_path / "profile", timeout=60) as browser:
        res = browser.open(index.as_uri())
        browser.screenshot(tmp_path / "demo-index.png")
        assert res["errors"] == [] and res["broken"] == [] and res["images"] == len(demo)
        for source, bid in demo:
            assert bid in res["text"]
            page = browser.open((out / "360v.zarr.report" / "b" / f"{report.slug_for(source, bid)}.html").as_uri())
            assert page["errors"] == [] and page["broken"] == [] and page["images"] > 0, (bid, page["errors"])
    for needle in ("r(L*, 1/depth) = <b>", "layout-usable", "Depth histogram", "v360"):
        assert needle in text, needle
    print(f"screenshot: {tmp_path / 'demo-index.png'}")


def test_report_collected_in_parallel_equals_one_process(demo_store, tmp_path):
    """Buildings collected in child processes (report.pool) give the same report: the same files, images
    byte for byte, pages equal but for their CSP nonce and the time they were made; the folder's manifest
    lists every file."""
    store = Store(str(demo_store), create=False)
    outs = {}
    for n in (1, 3):
        out = tmp_path / f"r{n}"
        res = report.build_report(store, qa_store.qa_registry(), qa_store.all_params(), qa_store.building_list(), out,
                                  processes=n)
        files = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
        files.pop(".v360-report.json")
        nonce = re.search(r"nonce-([0-9a-f]+)", files["index.html"].decode()).group(1)
        outs[n] = (res, {k: re.sub(rb"generated \d{4}-\d\d-\d\d \d\d:\d\d:\d\d", b"generated (time)",
                                  v.replace(nonce.encode(), b"NONCE")) for k, v in files.items()})
        manifest = json.loads((out / ".v360-report.json").read_text())
        assert sorted(manifest["files"]) == sorted(files), n
    (r1, f1), (r3, f3) = outs[1], outs[3]
    assert len(qa_store.building_list()) >= 2 and sum(k.endswith(".png") for k in f1) > 10
    assert f1.keys() == f3.keys()
    assert [k for k in f1 if f1[k] != f3[k]] == []
    assert (r1.images, r1.flagged, r1.failures) == (r3.images, r3.flagged, r3.failures)
