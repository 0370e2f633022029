"""The fault suite: bad inputs, two builds on one store, a full disk, foreign output locations.

Every case is tiny (Matterport3D-layout copies of the synthetic box_room: 2 views, no Blender; the
stages are helpers/fault_stages.py and helpers/framework_stages.py) and asserts its exact outcome. The
bad-input cases run as ONE `--keep-going` build over a list that mixes them with good buildings, so
the suite also proves that good buildings in the same list are built and that `--status` agrees.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from v360.pipeline.cli import build as cli
from v360.pipeline.state import inputs
from v360.pipeline.state import state
from v360.sources import synthetic
from v360.sources.ply import read_house_ply, write_house_ply

from helpers.env import env_with_tests
from helpers.store_files import building_arrays
FAULT_REG = "helpers.fault_stages:fault_registry"
FRAME_REG = "helpers.framework_stages:framework_registry"


def run_build(*args: str, registry: str = FAULT_REG) -> int:
    return cli.build_main([*args, "--workers", "0", "--registry", registry])


def snapshot(folder: Path) -> dict:
    """Every file and folder under `folder`: relative path -> bytes (None for folders)."""
    return {str(p.relative_to(folder)): (None if p.is_dir() else p.read_bytes()) for p in sorted(folder.rglob("*"))}


def leftovers(folder: Path) -> list[str]:
    """Temp files a writer could leave behind (our atomic writes, zarr's partial chunk files)."""
    return sorted(str(p) for p in folder.rglob("*") if p.name.endswith((".tmp", ".partial")))


# ------------------------------------------------------------------------------------------
# The corpus: one good template, and one defect per building
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("template")
    synthetic.generate("box_room", root)
    return root / "box_room"


def add_house(root: Path, template: Path, name: str) -> dict:
    """Copy the template as Matterport3D building `name`; returns its file paths."""
    d = root / name
    shutil.copytree(template, d)
    seg = d / "house_segmentations"
    (seg / "box_room.house").rename(seg / f"{name}.house")
    (seg / "box_room.ply").rename(seg / f"{name}.ply")
    obj = next((d / "matterport_mesh").rglob("*.obj"))
    house = seg / f"{name}.house"
    p0, p1 = [ln.split()[1] for ln in house.read_text().splitlines() if ln.startswith("P ")][:2]  # its panoramas
    return {"house": house, "ply": seg / f"{name}.ply", "obj": obj, "mtl": obj.with_suffix(".mtl"),
            "dir": d, "p0": p0, "p1": p1}


def _edit_house(path: Path, fn) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


def _p_lines(lines):
    return [i for i, ln in enumerate(lines) if ln.startswith("P ")]


def _with_p(lines, j, fn):
    i = _p_lines(lines)[j]
    tok = lines[i].split()
    lines[i] = " ".join(fn(tok))
    return lines


def _rewrite_ply(path: Path, fn) -> None:
    m = read_house_ply(path)
    v, f = fn(m.vertices.copy(), m.faces.copy())
    per_face = {k: a[: len(f)] for k, a in (("material_id", m.material_id), ("segment_id", m.segment_id),
                                            ("category_id", m.category_id))}
    write_house_ply(path, v, f, normals=m.normals, uv=m.uv, colors=m.colors, **per_face)


# Each defect: name -> (edit of the building's files, the stage it fails in, its exact error).
# "{house}", "{ply}", "{obj}", "{mtl}", "{dir}" in the error stand for that building's paths.
def _truncate(p: Path, keep: int | None = None, cut: int = 100):
    data = p.read_bytes()
    p.write_bytes(data[:keep] if keep is not None else data[:-cut])


def _nan_vertex(v, f):
    v[5] = np.nan
    return v, f


def _bad_index(v, f):
    f[3, 2] = len(v) + 7
    return v, f


SOURCE_DEFECTS = {
    "house_bad_header": (lambda f: f["house"].write_text(f["house"].read_text().replace("ASCII 1.1", "ASCII 2.0", 1)),
                         "(inspect)", "{house}: bad .house header: first line is 'ASCII 2.0', expected 'ASCII 1.1'"),
    "house_counts_not_int": (lambda f: _edit_house(f["house"], lambda ls: [ls[0], ls[1].replace(" 36 2 ", " 36 x ", 1)]
                                                   + ls[2:]),
                             "(inspect)", "{house}: bad .house header: H line (line 2) counts are not integers: "
                                          "'36 x 4 1 8 8 1659 1 0 1'"),  # 1659 C lines, as real houses
    "house_short_h": (lambda f: _edit_house(f["house"], lambda ls: [ls[0], "H short - 36 2"] + ls[2:]),
                      "(inspect)", "{house}: bad .house header: H line (line 2) has 5 tokens, expected at least 13 "
                                   "(H name label #images #panoramas #vertices #surfaces #segments #objects "
                                   "#categories #regions #portals #levels)"),
    "house_no_p_lines": (lambda f: _edit_house(f["house"], lambda ls: [x for x in ls if not x.startswith("P ")]),
                         "(inspect)", "{house}: the H line promises 0 portal + 2 panorama P lines, the file has 0 "
                                      "P lines (truncated or inconsistent file)"),
    "house_empty": (lambda f: f["house"].write_text(""), "(inspect)", "{house}: bad .house header: the file is empty"),
    "house_missing": (lambda f: f["house"].unlink(), "(inspect)", "{house}: file not found"),
    "house_dup_pano": (lambda f: _edit_house(f["house"], lambda ls: _with_p(ls, 1, lambda t: t[:1] + [f["p0"]] + t[2:])),
                       "(inspect)", "{house}: line 11: panorama name '{p0}' is a duplicate of line 10"),
    "house_pos_text": (lambda f: _edit_house(f["house"], lambda ls: _with_p(ls, 0, lambda t: t[:5] + ["a", "b", "c"]
                                                                             + t[8:])),
                       "(inspect)", "{house}: line 10: panorama P line has a non-numeric position 'a b c'"),
    "house_pos_nan": (lambda f: _edit_house(f["house"], lambda ls: _with_p(ls, 1, lambda t: t[:5] + ["nan"] + t[6:])),
                      "(inspect)", "{house}: line 11: panorama {p1} has a non-finite position"),
    "house_short_p": (lambda f: _edit_house(f["house"], lambda ls: _with_p(ls, 0, lambda t: t[:4])),
                      "(inspect)", "{house}: line 10: panorama P line has 4 tokens, expected 'P name panorama_index "
                                   "region_index 0 px py pz ...'"),
    "house_no_folder": (lambda f: shutil.rmtree(f["dir"]), "(inspect)", "{dir}: house folder not found"),
    "ply_truncated": (lambda f: _truncate(f["ply"]), "render",
                      "SourceError: {ply}: truncated: the header promises 594 vertices and 888 triangles (42990 data "
                      "bytes), the file has only 42890 data bytes"),
    "ply_cut_in_header": (lambda f: _truncate(f["ply"], keep=200), "render",
                          "SourceError: {ply}: bad PLY header: no 'end_header' line in the first 64 KiB"),
    "ply_nan_vertex": (lambda f: _rewrite_ply(f["ply"], _nan_vertex), "render",
                       "SourceError: {ply}: non-finite vertex coordinates: 1 of 594 vertices (first: vertex 5)"),
    "ply_no_faces": (lambda f: _rewrite_ply(f["ply"], lambda v, fc: (v, fc[:0])), "render",
                     "SourceError: {ply}: no faces (element face 0)"),
    "ply_face_out_of_range": (lambda f: _rewrite_ply(f["ply"], _bad_index), "render",
                              "SourceError: {ply}: vertex index out of range: face 3 references [1, 9, 601], the "
                              "file has 594 vertices"),
    "ply_missing": (lambda f: f["ply"].unlink(), "render", "SourceError: {ply}: file not found"),
    "ply_big_endian": (lambda f: f["ply"].write_bytes(f["ply"].read_bytes().replace(
        b"binary_little_endian", b"binary_big_endian", 1)), "render",
        "SourceError: {ply}: unsupported PLY format 'binary_big_endian 1.0'; expected 'binary_little_endian 1.0'"),
    "obj_nan_vertex": (lambda f: f["obj"].write_text(f["obj"].read_text().replace("v ", "v nan ", 1)), "render",
                       "SourceError: {obj}: non-finite vertex coordinates: 1 of 594 vertices (first at line 3)"),
    "mtl_missing": (lambda f: f["mtl"].unlink(), "render", "SourceError: {mtl}: file not found"),
}

# List lines that are bad by themselves: line text -> the exact error after "line N: ".
LIST_DEFECTS = {
    "matterport3d/./good": "building id './good' has a '.' path segment",
    "matterport3d/good/../good2": "building id 'good/../good2' has a '..' path segment",
    "matterport3d/zarr.json": "building id 'zarr.json' uses the reserved name 'zarr.json'",
    "matterport3d/_v360": "building id '_v360' uses the reserved name '_v360'",
    "matterport3d/.zgroup": "building id '.zgroup' uses the reserved name '.zgroup'",
    "matterport3d/__meta": "building id '__meta' uses the reserved name '__meta'",
    "matterport3d/good/": "building id 'good/' ends with '/'",
    "matterport3d/a//b": "building id 'a//b' has an empty path segment ('//' or a leading '/')",
    "matterport3d/.hidden": "building id '.hidden' has a segment '.hidden' that starts with '.'",
    "matterport3d/café": "building id 'café' has characters that are not safe in zarr paths ('é'); use ASCII "
                         "letters, digits, '_', '-' and '.' (not first)",
    "matterport3d/a:b": "building id 'a:b' has characters that are not safe in zarr paths (':'); use ASCII "
                        "letters, digits, '_', '-' and '.' (not first)",
    "scannet/scene0000": "unknown source 'scannet' (known: matterport3d, stanford2d3d, synthetic)",
    "justaname": "'justaname' is not <source>/<building_id>",
    "matterport3d/good": "matterport3d/good is a duplicate of line 1",  # the list's first line is the same
}


def _failed_lines(err: str) -> dict:
    """`FAILED name [stage]: error` lines of the end summary -> {name: (stage, error)}."""
    out = {}
    for ln in err.splitlines():
        ln = ln.strip()
        if ln.startswith("FAILED "):
            head, _, error = ln[len("FAILED "):].partition("]: ")
            name, _, stage = head.rpartition(" [")
            assert name not in out, f"{name} reported twice"
            out[name] = (stage, error)
    return out


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, template):
    """The bad-input build, run once: (paths, list file, store, build stderr, status stdout)."""
    tmp = tmp_path_factory.mktemp("corpus")
    root = tmp / "mp3d"
    root.mkdir()
    paths = {"good": add_house(root, template, "good"), "good_warn": add_house(root, template, "good_warn")}
    _edit_house(paths["good_warn"]["house"], lambda ls: ls[:3] + ["X a record type from the future 1 2 3"] + ls[3:])
    for name, (edit, _, _) in SOURCE_DEFECTS.items():
        paths[name] = add_house(root, template, name)
        edit(paths[name])
    syn = tmp / "syn"
    (syn / "box_room").mkdir(parents=True)
    (syn / "box_room" / "notes.txt").write_text("a user's folder that happens to share the name")
    lines = (["matterport3d/good", "matterport3d/good_warn"] + [f"matterport3d/{n}" for n in SOURCE_DEFECTS]
             + list(LIST_DEFECTS) + ["synthetic/box_room"])
    lst = tmp / "buildings.txt"
    lst.write_text("\n".join(lines) + "\n", encoding="utf-8")
    out = tmp / "s.zarr"
    common = ["--buildings", str(lst), "--out", str(out), "--data-root", f"matterport3d={root}",
              "--data-root", f"synthetic={syn}", "--keep-going"]
    r = subprocess.run([sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; "
                        "sys.exit(build_main())", *common, "--workers", "0", "--registry", FAULT_REG],
                       env=env_with_tests(), capture_output=True, text=True, timeout=300)
    st = subprocess.run([sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; "
                         "sys.exit(build_main())", *common, "--status", "--registry", FAULT_REG],
                        env=env_with_tests(), capture_output=True, text=True, timeout=300)
    return dict(paths=paths, lines=lines, lst=lst, out=out, syn=syn, rc=r.returncode, err=r.stderr,
                status_rc=st.returncode, status=st.stdout, status_err=st.stderr)


def _expected_failures(corpus) -> dict:
    """{name in the summary: (stage, exact error)} for every bad building of the corpus."""
    exp = {}
    for name, (_, stage, error) in SOURCE_DEFECTS.items():
        f = corpus["paths"][name]
        exp[f"matterport3d/{name}"] = (stage, error.format(**{k: str(v) for k, v in f.items()}))
    for no, line in enumerate(corpus["lines"], start=1):
        if line in LIST_DEFECTS and no > 1:
            source, slash, bid = line.partition("/")
            exp[f"{line} (line {no})" if slash else f"{line} (line {no})"] = (
                "(inspect)", f"building list {corpus['lst']}, line {no}: {LIST_DEFECTS[line]}")
    exp["synthetic/box_room"] = ("(inspect)", f"synthetic building folder {corpus['syn'] / 'box_room'}: exists but "
                                 "was not written by v360's synthetic generator (no valid v360_synthetic.json); "
                                 "v360 never deletes it: move it away or choose another --data-root synthetic=DIR")
    return exp


def test_bad_inputs_fail_alone_with_exact_errors(corpus):
    assert corpus["rc"] == 1, corpus["err"]
    assert "Traceback" not in corpus["err"]
    expected = _expected_failures(corpus)
    assert len(expected) >= 25
    got = _failed_lines(corpus["err"])
    assert set(got) == set(expected)
    for name, exp in expected.items():
        assert got[name] == exp, name


def test_good_buildings_in_the_same_list_are_built(corpus):
    for name in ("good", "good_warn"):
        a = building_arrays(corpus["out"], f"matterport3d/{name}")
        assert a["n_faces"].tolist() == [888, 888]
        assert a["noise"].shape == (2, 4, 8, 16) and (a["noise"] >= 888).all()
    bad_in_store = {b for b in zarr.open_group(str(corpus["out"]), mode="r")["matterport3d"].group_keys()}
    # every building that passed the inspection has its group; no group exists for a refused line
    assert bad_in_store == {"good", "good_warn"} | {n for n, (_, st, _) in SOURCE_DEFECTS.items() if st == "render"}
    assert "[v360] QA report: " in corpus["err"]
    html = (corpus["out"].parent / "s.zarr.report" / "index.html").read_text()
    assert "matterport3d/good: 888" in html and "matterport3d/good_warn: 888" in html


def test_unknown_house_record_is_a_warning_on_the_building(corpus):
    marker = json.loads((corpus["out"] / "_v360/markers/matterport3d/good_warn/render/shard-00000.json").read_text())
    house = corpus["paths"]["good_warn"]["house"]
    assert [w["message"] for w in marker["warnings"] if "record type" in w["message"]] == [
        f"{house}: line 4: unknown record type 'X' ignored (known: C E H I L O P R S V)"]
    good = json.loads((corpus["out"] / "_v360/markers/matterport3d/good/render/shard-00000.json").read_text())
    assert not [w for w in good["warnings"] if "record type" in w["message"]]


def test_status_agrees_with_the_build(corpus):
    assert corpus["status_rc"] == 0, corpus["status_err"]
    out = corpus["status"]
    expected = _expected_failures(corpus)
    blocks, current = {}, None
    for ln in out.splitlines():
        if not ln.startswith(" ") and ": cannot be read: " not in ln:
            current = ln
            blocks[current] = []
        elif ln.startswith(" "):
            blocks[current].append(ln.strip())
    for name, (stage, error) in expected.items():
        if stage == "(inspect)":
            assert f"{name}: cannot be read: {error}" in out.splitlines()
        else:
            assert blocks[name] == ["render           failed 1", f"error: {error}", "double           pending 1"]
    assert blocks["matterport3d/good"] == ["render           done 1", "double           done 1"]
    assert blocks["matterport3d/good_warn"] == ["render           done 1, warnings 1", "double           done 1"]
    # the report ran over the partial result; it is stale because the failed buildings' tasks would run again
    assert blocks["(dataset)"] == ["summary          stale 1",
                                   "why: upstream double will be recomputed (it is missing)"]


def test_warnings_reach_the_summary_and_status(corpus, capsys):
    house = corpus["paths"]["good_warn"]["house"]
    text = f"{house}: line 4: unknown record type 'X' ignored (known: C E H I L O P R S V)"
    assert "[v360] 1 warning(s): matterport3d/good_warn [render] 1; --status --verbose lists them" \
        in corpus["err"].splitlines()
    assert corpus["status"].splitlines()[-1] == "1 warning(s); --status --verbose prints them"
    common = ["--buildings", str(corpus["lst"]), "--out", str(corpus["out"]), "--data-root",
              f"matterport3d={corpus['paths']['good']['dir'].parent}", "--data-root", f"synthetic={corpus['syn']}",
              "--keep-going", "--status", "--verbose"]
    assert run_build(*common) == 0
    lines = capsys.readouterr().out.splitlines()
    i = lines.index("matterport3d/good_warn")
    assert lines[i + 1:i + 4] == ["  render           done 1, warnings 1", f"    warning: shard 0: {text}",
                                  "  double           done 1"]
    assert sum(ln.startswith("    warning: ") for ln in lines) == 1 and "--status --verbose" not in lines[-1]


def test_non_utf8_list_and_config_are_clear_errors(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_bytes(b"synthetic/t2\nsynthetic/caf\xe9\n")
    assert run_build("--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), registry=FRAME_REG) == 2
    assert capsys.readouterr().err == (f"v360: error: building list {lst}, line 2: not UTF-8 text (byte 0xe9 at "
                                       "offset 26); save the list as UTF-8\n")
    lst.write_text("synthetic/t2\n")
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(b"[render]\n# h\xf6he\nheight = 8\n")
    assert run_build("--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), "--config", str(cfg),
                     registry=FRAME_REG) == 2
    assert capsys.readouterr().err == (f"v360: error: config file {cfg}, line 2: not UTF-8 text (byte 0xf6 at "
                                       "offset 12); TOML files must be UTF-8\n")
    assert not (tmp_path / "s.zarr").exists()


def test_bad_list_line_without_keep_going_stops_before_any_work(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t2\nsynthetic/zarr.json\n")
    assert run_build("--buildings", str(lst), "--out", str(tmp_path / "s.zarr"), registry=FRAME_REG) == 2
    assert capsys.readouterr().err == (f"v360: error: building list {lst}, line 2: building id 'zarr.json' uses "
                                       "the reserved name 'zarr.json'\n")
    assert not (tmp_path / "s.zarr").exists()


# ------------------------------------------------------------------------------------------
# Ownership: locations v360 did not create are refused, untouched
# ------------------------------------------------------------------------------------------
def _foreign_locations(tmp: Path) -> dict:
    """name -> (location, the exact reason in the refusal)."""
    user = tmp / "user_dir"
    (user / "sub").mkdir(parents=True)
    (user / "thesis.tex").write_text("\\section{mine}")
    (user / "sub" / "data.bin").write_bytes(bytes(range(256)))
    v2 = tmp / "v2.zarr"
    g = zarr.open_group(str(v2), mode="w", zarr_format=2)
    g.attrs["owner"] = "someone else"
    g.create_array("x", shape=(4,), dtype="f4", fill_value=1.5)
    v3 = tmp / "v3.zarr"
    zarr.open_group(str(v3), mode="w", zarr_format=3).create_array("y", shape=(2,), dtype="i2")
    empty_v3 = tmp / "empty_v3.zarr"
    zarr.open_group(str(empty_v3), mode="w", zarr_format=3)
    a_file = tmp / "a_file.zarr"
    a_file.write_text("not a store")
    return {
        "user files": (user, "is a directory holding 2 entries v360 did not write (sub, thesis.tex)"),
        "zarr v2 group": (v2, "is a zarr v2 store, not a v360 store (.zgroup, .zattrs)"),
        "foreign zarr v3": (v3, "is a zarr v3 store but not a v360 store (no v360_schema attribute)"),
        "empty zarr v3 group": (empty_v3, "is a zarr v3 store but not a v360 store (no v360_schema attribute)"),
        "a file": (a_file, None),
    }


def test_foreign_locations_are_refused_and_untouched(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t2\n")
    cases = _foreign_locations(tmp_path / "places")
    before = snapshot(tmp_path / "places")
    for name, (loc, why) in cases.items():
        for extra in ([], ["--keep-going"]):
            assert run_build("--buildings", str(lst), "--out", str(loc), "--quiet", *extra, registry=FRAME_REG) == 2
            err = capsys.readouterr().err
            if why is None:
                assert err == f"v360: error: store {loc}: is a file, not a v360 store; choose another --out\n", name
            else:
                assert err == (f"v360: error: store {loc}: {why}; v360 writes only into a location it created. "
                               "Choose another --out (nothing was written there)\n"), name
        # v360-stage too; and the read-only commands write nothing either
        assert cli.stage_main(["render", "--buildings", str(lst), "--out", str(loc), "--workers", "0", "--quiet",
                               "--registry", FRAME_REG]) == 2
        capsys.readouterr()
        for ro in ("--status", "--dry-run"):
            run_build("--buildings", str(lst), "--out", str(loc), ro, registry=FRAME_REG)
            capsys.readouterr()
    assert snapshot(tmp_path / "places") == before  # every user file byte for byte, and nothing added
    assert not list((tmp_path / "places").glob("*.report"))


def test_own_store_and_empty_folder_are_accepted(tmp_path):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t2\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_build("--buildings", str(lst), "--out", str(empty), "--quiet", registry=FRAME_REG) == 0
    owner = json.loads((empty / "_v360/owner.json").read_text())
    assert owner["created_by"] == "v360" and owner["pid"] == os.getpid()
    assert run_build("--buildings", str(lst), "--out", str(empty), "--quiet", registry=FRAME_REG) == 0
    # a store written before owner.json existed (v360 zarr.json only) is still v360's own
    (empty / "_v360/owner.json").unlink()
    assert run_build("--buildings", str(lst), "--out", str(empty), "--quiet", registry=FRAME_REG) == 0


# ------------------------------------------------------------------------------------------
# Report folders: v360 writes only into its own, and replaces only its own files there
# ------------------------------------------------------------------------------------------
def _refused_report(folder: Path, why: str) -> str:
    return (f"v360: error: report folder {folder}: {why}. Choose another --report, or move it away "
            "(nothing was written there)\n")


def test_report_folder_with_user_files_is_refused_before_any_work(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t2\n")
    places = tmp_path / "places"
    mine = places / "mine"  # a user's folder named by --report
    (mine / "img").mkdir(parents=True)
    (mine / "index.html").write_text("<h1>my homepage</h1>")
    (mine / "img" / "me.png").write_bytes(bytes(range(256)))
    default = places / "s.zarr.report"  # the default location of s.zarr's report, already taken by a user
    default.mkdir()
    (default / "notes.txt").write_text("not a report")
    legacy = places / "old"  # a report of an older v360: a mark, no list of its files
    (legacy / "b").mkdir(parents=True)
    (legacy / ".v360-report").write_text("written by the v360 report stage\n")
    (legacy / "index.html").write_text("<h1>old report</h1>")
    (legacy / "b" / "user.html").write_text("a user's page")
    a_file = places / "report.html"
    a_file.write_text("<h1>a file</h1>")
    cases = {
        "user files": (["--report", str(mine)], mine,
                       "holds 2 entries v360 did not write (img, index.html); v360 writes a report only into a "
                       "new or empty folder, or its own report folder"),
        "default taken": ([], default, "holds 1 entry v360 did not write (notes.txt); v360 writes a report only "
                                       "into a new or empty folder, or its own report folder"),
        "older v360": (["--report", str(legacy)], legacy,
                       "holds a report of an older v360 (.v360-report without a list of its files), so v360 cannot "
                       "tell its files from yours"),
    }
    before = snapshot(places)
    out = places / "s.zarr"
    for name, (extra, folder, why) in cases.items():
        for keep_going in ([], ["--keep-going"]):
            assert run_build("--buildings", str(lst), "--out", str(out), *extra, *keep_going,
                             registry=FRAME_REG) == 2, name
            assert capsys.readouterr().err == _refused_report(folder, why), name
        assert not out.exists(), name  # refused before any work: not even the store was created
    assert run_build("--buildings", str(lst), "--out", str(out), "--report", str(a_file), registry=FRAME_REG) == 2
    assert capsys.readouterr().err == (f"v360: error: report folder {a_file}: is a file, not a folder; choose "
                                       "another --report\n")
    # the report stage alone is refused the same way; stages that write no report are not
    assert run_build("--buildings", str(lst), "--out", str(out), "--report", str(places / "ok"), "--quiet",
                     registry=FRAME_REG) == 0
    capsys.readouterr()
    stage = ["--buildings", str(lst), "--out", str(out), "--workers", "0", "--quiet", "--registry", FRAME_REG]
    assert cli.stage_main(["summary", "--rerun", *stage, "--report", str(mine)]) == 2
    assert capsys.readouterr().err == _refused_report(mine, cases["user files"][2])
    assert cli.stage_main(["render", "--rerun", *stage, "--report", str(mine)]) == 0
    # another store's report folder is not this one's
    other = places / "other.zarr"
    assert run_build("--buildings", str(lst), "--out", str(other), "--report", str(places / "ok"),
                     registry=FRAME_REG) == 2
    assert capsys.readouterr().err == (f"v360: error: report folder {places / 'ok'}: holds the report of another "
                                       f"store ({out}); a report folder belongs to one store. Choose another "
                                       "--report (nothing was written there)\n")
    after = snapshot(places)
    assert {k: v for k, v in after.items() if k in before} == before  # every user file, byte for byte
    assert sorted({k.split("/")[0] for k in set(after) - set(before)}) == ["ok", "s.zarr"]


def test_two_stores_in_one_folder_get_two_reports(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("synthetic/t2\n")
    b.write_text("synthetic/t3\n")
    for lst, name in ((a, "a.zarr"), (b, "b.zarr")):
        assert run_build("--buildings", str(lst), "--out", str(tmp_path / name), "--quiet", registry=FRAME_REG) == 0
    assert json.loads((tmp_path / "a.zarr.report" / "summary.json").read_text()).keys() == {"synthetic/t2"}
    assert json.loads((tmp_path / "b.zarr.report" / "summary.json").read_text()).keys() == {"synthetic/t3"}
    for name in ("a.zarr", "b.zarr"):
        manifest = json.loads((tmp_path / f"{name}.report" / ".v360-report.json").read_text())
        assert manifest["store"] == str(tmp_path / name)
    assert not (tmp_path / "report").exists()


def test_user_file_in_an_owned_report_folder_survives_reruns(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t2\n")
    out, rep = tmp_path / "s.zarr", tmp_path / "s.zarr.report"
    assert run_build("--buildings", str(lst), "--out", str(out), "--quiet", registry=FRAME_REG) == 0
    (rep / "b").mkdir()
    user = {"notes.txt": b"my notes", "b/mine.html": b"<p>mine</p>"}
    for rel, data in user.items():
        (rep / rel).write_bytes(data)
    assert cli.stage_main(["summary", "--rerun", "--out", str(out), "--workers", "0", "--quiet",
                           "--registry", FRAME_REG]) == 0
    lst.write_text("synthetic/t2\nsynthetic/t3\n")
    assert run_build("--buildings", str(lst), "--out", str(out), "--quiet", registry=FRAME_REG) == 0
    assert json.loads((rep / "summary.json").read_text()).keys() == {"synthetic/t2", "synthetic/t3"}
    assert {rel: (rep / rel).read_bytes() for rel in user} == user


def test_killed_report_run_is_recognised_and_user_files_are_never_replaced(tmp_path):
    from v360.errors import OwnershipError
    from v360.pipeline.ownership import ReportFolder

    rep, store = tmp_path / "r", str(tmp_path / "s.zarr")
    first = ReportFolder(rep, store)
    first.begin()
    first.write_text("index.html", "old")
    first.write_bytes("img/gone/v0.png", b"png")
    first.close()  # killed before finish(): the manifest lists nothing yet, the journal names both files
    (rep / "b").mkdir()
    (rep / "b" / "mine.html").write_text("a user's page")
    second = ReportFolder(rep, store)
    second.begin()
    second.write_text("index.html", "new")  # v360's own (from the journal): replaced
    with pytest.raises(OwnershipError) as e:
        second.write_text("b/mine.html", "a report page")
    assert str(e.value) == (f"report folder {rep}: b/mine.html exists and was not written by v360; v360 never "
                            "replaces it: move it away")
    second.finish()
    assert (rep / "index.html").read_text() == "new" and (rep / "b" / "mine.html").read_text() == "a user's page"
    assert not (rep / "img").exists()  # the killed run's image is deleted, and the folders it emptied
    assert json.loads((rep / ".v360-report.json").read_text())["files"] == ["index.html"]
    assert sorted(str(p.relative_to(rep)) for p in rep.rglob("*")) == [".v360-report.json", "b", "b/mine.html",
                                                                       "index.html"]


# ------------------------------------------------------------------------------------------
# v360-stage on a store without the upstream
# ------------------------------------------------------------------------------------------
def test_stage_rerun_on_missing_store_creates_nothing(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t2\n")
    out = tmp_path / "never.zarr"
    for extra in ([], ["--keep-going"]):
        assert cli.stage_main(["double", "--rerun", "--buildings", str(lst), "--out", str(out), "--workers", "0",
                               "--quiet", "--registry", FRAME_REG, *extra]) == 1
        err = capsys.readouterr().err
        assert "stage 'double' cannot run: its upstream is not done for 1 task(s)" in err
        assert "double/synthetic/t2/shard-0: upstream render/synthetic/t2/shard-0 is not done (missing)" in err
        assert not out.exists()


def test_stage_keep_going_refuses_only_buildings_lacking_upstream(tmp_path, capsys):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/t3\nsynthetic/t6\n")
    out = tmp_path / "s.zarr"
    assert run_build("--buildings", str(lst), "--out", str(out), "--quiet", "--keep-going",
                     "--set", "render.fail_building=t6", registry=FRAME_REG) == 1
    capsys.readouterr()
    done = out / "_v360/markers/synthetic/t3/double/shard-00000.json"
    first = json.loads(done.read_text())["output_id"]
    args = ["double", "--rerun", "--buildings", str(lst), "--out", str(out), "--workers", "0", "--registry",
            FRAME_REG, "--set", "render.fail_building=t6"]
    assert cli.stage_main(args) == 1
    capsys.readouterr()
    assert json.loads(done.read_text())["output_id"] == first  # without --keep-going nothing ran
    assert cli.stage_main(args + ["--keep-going"]) == 1
    err = capsys.readouterr().err
    assert "FAILED synthetic/t6 [(inspect)]: stage 'double': upstream not done" in err
    assert "FAILED synthetic/t3" not in err
    assert json.loads(done.read_text())["output_id"] != first  # t3 was recomputed
    assert not (out / "_v360/markers/synthetic/t6/double").exists()


# ------------------------------------------------------------------------------------------
# The reader on unfinished views
# ------------------------------------------------------------------------------------------
def test_reader_sample_refuses_unfinished_view(tmp_path):
    from helpers import qa_store
    from v360.reader import ReaderError, open_dataset

    path = tmp_path / "s.zarr"
    qa_store.make_store(path, buildings=(("synthetic", "half_done", 4, "validity_missing_shard1"),))
    ds = open_dataset(str(path))
    ds.sample("synthetic/half_done", 1, 0)  # shard 0 is complete
    with pytest.raises(ReaderError) as e:
        ds.sample("synthetic/half_done", 2, 0)
    assert str(e.value) == ("synthetic/half_done: view 2 is not finished for boundary_top_valid, boundary_bottom_valid, "
                            "depth_valid (stage validity has no completion marker for it); its values "
                            "would be fill values. Finish the build, or pass done_only=False to read them anyway")
    s = ds.sample("synthetic/half_done", 2, 0, done_only=False)
    assert not s["depth_valid"].any()  # the fill value
    assert ds.sample("synthetic/half_done", 2, 0, arrays=["color", "depth"])["depth"].shape  # render is done


# ------------------------------------------------------------------------------------------
# One build per store
# ------------------------------------------------------------------------------------------
def _build_cmd(lst, out, root, *extra) -> list[str]:
    return [sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())",
            "--buildings", str(lst), "--out", str(out), "--data-root", f"matterport3d={root}", "--workers", "0",
            "--quiet", "--registry", FAULT_REG, *extra]


@pytest.fixture
def two_houses(tmp_path, template):
    root = tmp_path / "mp3d"
    root.mkdir()
    for name in ("h1", "h2"):
        add_house(root, template, name)
    lst = tmp_path / "buildings.txt"
    lst.write_text("matterport3d/h1\nmatterport3d/h2\n")
    ref = tmp_path / "ref.zarr"
    assert run_build("--buildings", str(lst), "--out", str(ref), "--data-root", f"matterport3d={root}",
                     "--quiet") == 0
    return root, lst, ref


def _same_as(store: Path, ref: Path) -> None:
    for b in ("matterport3d/h1", "matterport3d/h2"):
        a, e = building_arrays(store, b), building_arrays(ref, b)
        assert a.keys() == e.keys()
        for name in e:
            np.testing.assert_array_equal(a[name], e[name], err_msg=f"{b}/{name}")
    markers = lambda s: sorted(str(p.relative_to(s)) for p in (s / "_v360/markers").rglob("*.json"))  # noqa: E731
    assert markers(store) == markers(ref)
    assert leftovers(store) == []


def _wait_for_holder(store: Path, pid: int) -> dict:
    lock = store / "_v360/build.lock"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            holder = json.loads(lock.read_text())
            if holder.get("pid") == pid:
                return holder
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"pid {pid} never took the lock of {store}")


def _refusal_text(store: Path, holder: dict) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(holder["started"]))
    return (f"v360: error: store {store}: another v360 run is writing it: pid {holder['pid']} on host "
            f"{holder['host']}, started {started} ({holder['command']}). Wait for it to finish (or stop it); "
            "--status and --dry-run work meanwhile\n")


def test_second_build_started_apart_refuses_naming_the_holder(tmp_path, two_houses):
    root, lst, ref = two_houses
    out, gate = tmp_path / "s.zarr", tmp_path / "gate"
    first = subprocess.Popen(_build_cmd(lst, out, root), env=env_with_tests(V360_TEST_GATE=str(gate)),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        holder = _wait_for_holder(out, first.pid)
        import socket

        assert holder["host"] == socket.gethostname()
        second = subprocess.run(_build_cmd(lst, out, root), env=env_with_tests(), capture_output=True, text=True,
                                timeout=120)
        assert second.returncode == 2 and second.stderr == _refusal_text(out, holder)
        st = subprocess.run([sys.executable, "-c", "import sys; from v360.pipeline.cli.build import stage_main; "
                             "sys.exit(stage_main())", "double", "--buildings", str(lst), "--out", str(out),
                             "--data-root", f"matterport3d={root}", "--workers", "0", "--registry", FAULT_REG],
                            env=env_with_tests(), capture_output=True, text=True, timeout=120)
        assert st.returncode == 2 and st.stderr == _refusal_text(out, holder)
        # readers work while the build runs (and take no lock)
        status = subprocess.run(_build_cmd(lst, out, root, "--status"), env=env_with_tests(), capture_output=True,
                                text=True, timeout=120)
        assert status.returncode == 0 and status.stdout.splitlines()[:3] == [
            "matterport3d/h1", "  render           pending 1", "  double           pending 1"], status
        dry = subprocess.run(_build_cmd(lst, out, root, "--dry-run"), env=env_with_tests(), capture_output=True,
                             text=True, timeout=120)
        assert dry.returncode == 0 and dry.stdout.splitlines()[-1] == "5 task(s) to run, 0 done", dry
    finally:
        gate.write_text("open")
        _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    _same_as(out, ref)


def test_two_builds_started_together_one_refuses(tmp_path, two_houses):
    root, lst, ref = two_houses
    out, gate = tmp_path / "s.zarr", tmp_path / "gate"
    env = env_with_tests(V360_TEST_GATE=str(gate))
    procs = [subprocess.Popen(_build_cmd(lst, out, root), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True) for _ in range(2)]
    try:
        deadline = time.time() + 120  # the loser exits at once; the winner waits at the gate
        while all(p.poll() is None for p in procs) and time.time() < deadline:
            time.sleep(0.05)
        loser = next(p for p in procs if p.poll() is not None)
        winner = next(p for p in procs if p is not loser)
    finally:
        gate.write_text("open")
    results = {p.pid: (p.wait(timeout=120), p.stderr.read()) for p in procs}
    assert results[winner.pid][0] == 0, results[winner.pid][1]
    rc, err = results[loser.pid]
    assert rc == 2 and "Traceback" not in err
    assert err.startswith(f"v360: error: store {out}: another v360 run is writing it: pid {winner.pid} on host ")
    _same_as(out, ref)


def test_lock_of_a_killed_build_is_recovered(tmp_path, two_houses):
    import signal

    root, lst, ref = two_houses
    out, gate = tmp_path / "s.zarr", tmp_path / "gate"
    first = subprocess.Popen(_build_cmd(lst, out, root), env=env_with_tests(V360_TEST_GATE=str(gate)),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    _wait_for_holder(out, first.pid)
    reached = Path(str(gate) + ".reached")
    deadline = time.time() + 120
    while not reached.exists() and time.time() < deadline:  # killed in a task, not inside a zarr write
        time.sleep(0.05)
    assert reached.exists()
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    r = subprocess.run(_build_cmd(lst, out, root), env=env_with_tests(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    _same_as(out, ref)


# ------------------------------------------------------------------------------------------
# Temp files a killed run left in the store
# ------------------------------------------------------------------------------------------
class _Killed(BaseException):
    """Stops a writer like `kill -9` does: none of its except clauses (which delete the temp file) run."""


def _killed_writes(store: Path) -> list[Path]:
    """The temp files zarr's LocalStore and v360's write_json really leave when stopped mid-write."""
    from unittest import mock

    from zarr.storage._local import _atomic_write

    from v360.pipeline.store.store import Files

    before = set(store.rglob("*"))
    with pytest.raises(_Killed), _atomic_write(store / "matterport3d/h2/noise/c/0/0/0/0", "wb") as f:
        f.write(b"half a shard")
        raise _Killed
    with pytest.raises(_Killed), mock.patch("os.fsync", side_effect=_Killed):
        Files(str(store)).write_json("_v360/markers/matterport3d/h2/render/shard-00000.json", {"torn": 1})
    left = sorted(set(store.rglob("*")) - before)
    assert len(left) == 2, left
    return left


def _plant_interrupted_writes(store: Path, user_file: Path) -> tuple[list[Path], dict]:
    """Plant what a `kill -9` mid-write leaves (zarr's and v360's temp names) and decoys that merely look
    similar. Returns (the temps, decoy path -> its bytes or ("link", target))."""
    import uuid

    hx = lambda: uuid.uuid4().hex  # noqa: E731 - the 32 hex digits both writers use
    temps = [store / rel for rel in (
        f"zarr.{hx()}.partial",  # root group metadata (zarr: zarr.json -> zarr.<hex>.partial)
        f"matterport3d/h1/noise/zarr.{hx()}.partial",  # array metadata
        f"matterport3d/h1/noise/c/0/0/0/0.{hx()}.partial",  # a shard
        f"matterport3d/h2/n_faces/c/0.{hx()}.partial",
        f"_v360/.owner.json.{hx()}.tmp",  # v360: .<name>.<hex>.tmp
        f"_v360/.input-hashes.json.{hx()}.tmp",
        f"_v360/markers/matterport3d/h1/render/.shard-00000.json.{hx()}.tmp",
    )]
    for i, p in enumerate(temps):
        p.write_bytes(b'{"torn' if p.suffix == ".tmp" else bytes(range(i, 200)))
    temps += _killed_writes(store)
    decoys = {store / rel: f"not v360's: {rel}\n".encode() for rel in (
        "matterport3d/h1/noise/user.partial.txt",
        "matterport3d/h1/notes.tmp",
        "_v360/markers/matterport3d/h1/render/.shard-00000.json.tmp",  # no hex part
        "_v360/.owner.json.0123abcd.tmp",  # too few hex digits
        f"_v360/.owner.json.{hx().upper()}.tmp",  # not lowercase hex
        f"notes.{hx()}.tmp",  # no leading dot
        f"matterport3d/h1/noise/zarr.{hx()}.partial.orig",
        f"matterport3d/h1/noise/c/0/0/0/0.{hx()[:31]}.partial",
        f"_v360/zarr.{hx()}.partial",  # zarr never writes into v360's state folder
        f"_v360/.x.{hx()}.tmp/keep.txt",  # a folder with v360's temp name is not a temp file
    )}
    for p, data in decoys.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    link = store / f"matterport3d/h1/n_faces/c/0.{hx()}.partial"  # a symlink is never v360's
    link.symlink_to(user_file)
    decoys[link] = ("link", str(user_file))
    return temps, decoys


def _decoys_intact(decoys: dict) -> None:
    for p, want in decoys.items():
        if isinstance(want, tuple):
            assert p.is_symlink() and os.readlink(p) == want[1], p
        else:
            assert p.read_bytes() == want, p


def test_rerun_removes_exactly_the_temp_files_a_killed_run_left(tmp_path, two_houses, capsys):
    root, lst, ref = two_houses
    out = tmp_path / "s.zarr"
    common = ("--buildings", str(lst), "--out", str(out), "--data-root", f"matterport3d={root}")
    assert run_build(*common, "--quiet") == 0
    user_file = tmp_path / "mine.txt"
    user_file.write_bytes(b"the user's own file\n")
    temps, decoys = _plant_interrupted_writes(out, user_file)
    planted = snapshot(out)
    capsys.readouterr()

    # readers take no lock, so they never remove anything
    assert run_build(*common, "--status") == 0 and run_build(*common, "--dry-run") == 0
    assert snapshot(out) == planted
    assert "removed" not in capsys.readouterr().err

    assert run_build(*common) == 0
    err = capsys.readouterr().err
    assert f"[v360] removed {len(temps)} temp file(s) left by an interrupted run\n" in err
    assert "0 to run" in err
    assert [p for p in temps if os.path.lexists(p)] == []
    _decoys_intact(decoys)
    assert user_file.read_bytes() == b"the user's own file\n"
    for p in decoys:  # without the decoys, the store is a clean run's
        p.unlink()
        if p.name == "keep.txt":
            p.parent.rmdir()
    _same_as(out, ref)

    assert run_build(*common) == 0  # nothing left to remove: nothing said
    assert "removed" not in capsys.readouterr().err


def test_owner_claim_whose_temp_the_lock_holder_swept_finds_the_owner_file(tmp_path, monkeypatch):
    # A second run claims a new store while the first, which created the owner file and took the lock,
    # sweeps: the second's temp file vanishes before it is linked into place.
    from v360.pipeline import ownership

    store = tmp_path / "s.zarr"
    ownership.claim_location(str(store))
    owner = store / state.OWNER_FILE
    mine = owner.read_bytes()
    real_link = os.link

    def link_after_sweep(src, dst):
        os.unlink(src)
        return real_link(src, dst)

    monkeypatch.setattr(ownership.os, "link", link_after_sweep)
    assert ownership._create_exclusive(owner, b"{}") is False
    assert owner.read_bytes() == mine
    with pytest.raises(FileNotFoundError):  # no owner file: a vanished temp is still an error
        ownership._create_exclusive(store / "_v360" / "other.json", b"{}")
    assert sorted(os.listdir(store / "_v360")) == ["owner.json"]


# ------------------------------------------------------------------------------------------
# A full disk
# ------------------------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (needs root: mount)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("the disk-full case mounts a small tmpfs, which needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (no CAP_SYS_ADMIN?): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def _fill(mnt: Path, name: str, leave_pages: int) -> Path:
    """Fill the file system with file `name`, then free `leave_pages` pages (4 KiB each)."""
    ballast = mnt / name
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError:
        pass
    finally:
        os.close(fd)
    size = ballast.stat().st_size // 4096 * 4096
    os.truncate(ballast, max(0, size - 4096 * leave_pages))
    return ballast


def test_disk_full_names_the_path_leaves_nothing_and_resumes(tmp_path, template, small_disk, capsys):
    root = tmp_path / "mp3d"
    root.mkdir()
    add_house(root, template, "h1")
    lst = tmp_path / "buildings.txt"
    lst.write_text("matterport3d/h1\n")
    common = ["--buildings", str(lst), "--data-root", f"matterport3d={root}", "--set", "render.height=32"]
    ref = tmp_path / "ref.zarr"
    assert run_build(*common, "--out", str(ref), "--quiet") == 0
    out = small_disk / "s.zarr"
    assert cli.stage_main(["render", *common, "--out", str(out), "--workers", "0", "--quiet",
                           "--registry", FAULT_REG]) == 0
    capsys.readouterr()
    ballast = _fill(small_disk, "ballast", leave_pages=1)  # small probes fit, the data does not
    assert run_build(*common, "--out", str(out)) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "QA report:" not in err
    assert _failed_lines(err) == {"matterport3d/h1": (
        "double", f"OSError: [Errno 28] No space left on device (writing {out}/matterport3d/h1/noise, views 0-1)")}
    assert "[v360] 1 task(s) skipped because of failures" in err  # the report
    assert leftovers(small_disk) == []
    # the failure record took the last page: now not even the start-up probe fits, and that is said up front
    assert run_build(*common, "--out", str(out), "--keep-going") == 2
    assert capsys.readouterr().err == f"v360: error: output location {out}: cannot write there (No space left on device)\n"
    assert leftovers(small_disk) == []
    os.truncate(ballast, ballast.stat().st_size - 4096)
    # --keep-going: the report runs over the partial result, and cannot be written either
    assert run_build(*common, "--out", str(out), "--keep-going") == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    failed = _failed_lines(err)
    assert failed == {
        "matterport3d/h1": ("double", f"OSError: [Errno 28] No space left on device (writing {out}/matterport3d/h1/"
                                      "noise, views 0-1)"),
        "-": ("summary", f"OSError: [Errno 28] No space left on device (task summary, writing under "
                         f"{small_disk / 's.zarr.report'})"),
    }
    assert "QA report:" not in err  # the report was not written
    assert leftovers(small_disk) == []
    status = subprocess.run([sys.executable, "-c", "import sys; from v360.pipeline.cli.build import build_main; "
                             "sys.exit(build_main())", *common, "--out", str(out), "--status", "--registry",
                             FAULT_REG], env=env_with_tests(), capture_output=True, text=True, timeout=120)
    assert status.stdout.splitlines() == [
        "matterport3d/h1", "  render           done 1", "  double           failed 1",
        f"    error: {failed['matterport3d/h1'][1]}", "(dataset)", "  summary          pending 1"], status.stdout
    # the store's atomic JSON write on a completely full disk: the error names the file, no temp is left
    from v360.pipeline.store.store import Store

    full = _fill(small_disk, "ballast2", leave_pages=0)
    store = Store(str(out), create=False)
    target = out / "_v360/markers/matterport3d/h1/double/shard-00000.failed.json"
    with pytest.raises(OSError) as e:
        store.write_failure("double", "matterport3d", "h1", 0, {"error": "x" * 20000})
    assert str(e.value) == f"[Errno 28] No space left on device (writing {target})"
    assert leftovers(small_disk) == []
    full.unlink()
    ballast.unlink()
    assert run_build(*common, "--out", str(out)) == 0
    err = capsys.readouterr().err
    assert f"[v360] QA report: {small_disk / 's.zarr.report' / 'index.html'}" in err
    a, e = building_arrays(out, "matterport3d/h1"), building_arrays(ref, "matterport3d/h1")
    for name in e:
        np.testing.assert_array_equal(a[name], e[name], err_msg=name)
    assert leftovers(small_disk) == []


# ------------------------------------------------------------------------------------------
# Content fingerprints: an edit that keeps the size makes exactly that building stale
# ------------------------------------------------------------------------------------------
def _age(folder: Path, seconds: int = 3600) -> None:
    """Date every file back, as inputs usually are: the hash cache trusts only entries of files
    that were not changed just before they were hashed (inputs.InputHashes.RACY_NS)."""
    t = time.time_ns() - seconds * 10**9
    for p in folder.rglob("*"):
        if p.is_file():
            os.utime(p, ns=(t, t))


@pytest.fixture
def hash_calls(monkeypatch) -> list:
    """Names of the files inputs.sha256_file reads (every content hash goes through it)."""
    calls, real = [], inputs.sha256_file
    monkeypatch.setattr(inputs, "sha256_file", lambda p: calls.append(os.path.relpath(p)) or real(p))
    return calls


def test_same_size_edit_makes_exactly_that_building_stale(tmp_path, template, hash_calls, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "mp3d"
    root.mkdir()
    files = {n: add_house(root, template, n) for n in ("h1", "h2")}
    _age(root)
    lst = tmp_path / "buildings.txt"
    lst.write_text("matterport3d/h1\nmatterport3d/h2\n")
    out = tmp_path / "s.zarr"
    common = ["--buildings", str(lst), "--out", str(out), "--data-root", f"matterport3d={root}"]
    inputs = sorted(os.path.relpath(p) for p in root.rglob("*") if p.is_file())  # .house, .ply, .obj, .mtl, textures
    assert len(inputs) >= 8
    assert run_build(*common, "--quiet") == 0
    assert sorted(hash_calls) == inputs  # each input file read once
    cache = json.loads((out / "_v360/input-hashes.json").read_text())
    assert sorted(os.path.relpath(k) for k in cache["files"]) == inputs
    # an unchanged building costs no rehash: not on a dry run, not on a build
    hash_calls.clear()
    capsys.readouterr()
    assert run_build(*common, "--dry-run") == 0
    assert capsys.readouterr().out.splitlines() == ["0 task(s) to run, 5 done"]
    assert run_build(*common, "--quiet") == 0
    assert hash_calls == []
    # relabel every face of h1's PLY: same size, other bytes
    ply = files["h1"]["ply"]
    size, old = ply.stat().st_size, ply.read_bytes()
    _relabel_every_face(ply)
    assert ply.stat().st_size == size and ply.read_bytes() != old
    assert (read_house_ply(ply).category_id != read_house_ply(files["h2"]["ply"]).category_id).all()
    capsys.readouterr()
    assert run_build(*common, "--dry-run") == 0
    assert hash_calls == [os.path.relpath(ply)]  # only the changed file is read again
    lines = capsys.readouterr().out.splitlines()
    old_hash, new_hash = _sha256(old), _sha256(ply.read_bytes())
    assert lines == [
        f"run   render/matterport3d/h1/shard-0: stale: input file house_segmentations/h1.ply changed "
        f"(sha256 {old_hash[:12]} -> sha256 {new_hash[:12]})",
        "run   double/matterport3d/h1/shard-0: stale: upstream render will be recomputed (it is stale)",
        "run   summary: stale: upstream double will be recomputed (it is stale)",
        "3 task(s) to run, 2 done"], lines
    render_ids = lambda: {h: json.loads((out / f"_v360/markers/matterport3d/{h}/render/shard-00000.json")  # noqa: E731
                                        .read_text())["output_id"] for h in ("h1", "h2")}
    before = render_ids()
    assert run_build(*common, "--quiet") == 0
    after = render_ids()
    assert after["h1"] != before["h1"] and after["h2"] == before["h2"]  # exactly that building re-ran
    capsys.readouterr()
    assert run_build(*common, "--dry-run") == 0
    assert capsys.readouterr().out.splitlines() == ["0 task(s) to run, 5 done"]


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _relabel_every_face(ply: Path) -> None:
    """Add 1 to the category_id of every face, in place: the file keeps its size (and inode)."""
    data = bytearray(ply.read_bytes())
    start = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:start].decode()
    assert "property list uchar int vertex_indices\nproperty int material_id\nproperty int segment_id\n" \
           "property int category_id\nend_header" in header  # the generator's layout
    n_vert = int(header.split("element vertex ")[1].split()[0])
    n_face = int(header.split("element face ")[1].split()[0])
    faces = start + n_vert * (8 * 4 + 3)  # x y z nx ny nz tx ty (float32) + r g b (uint8)
    rec = np.dtype([("n", "u1"), ("v", "<i4", 3), ("material", "<i4"), ("segment", "<i4"), ("category", "<i4")])
    f = np.frombuffer(bytes(data[faces:faces + n_face * rec.itemsize]), rec).copy()
    assert (f["n"] == 3).all() and len(data) == faces + n_face * rec.itemsize
    f["category"] += 1
    data[faces:] = f.tobytes()
    with open(ply, "r+b") as out:
        out.write(data)


def test_input_hash_cache_keys_on_size_mtime_and_inode(tmp_path, hash_calls):
    from v360.pipeline.store.store import Store

    store = Store(str(tmp_path / "s.zarr"))
    f = tmp_path / "in.bin"
    f.write_bytes(b"a" * 100)
    _age(tmp_path)
    first = inputs.InputHashes(store.files)
    digest = first.digest(f)
    assert digest == "sha256:" + _sha256(b"a" * 100) and len(hash_calls) == 1
    first.save()
    again = inputs.InputHashes(store.files)  # a later run: the saved cache answers
    assert again.digest(f) == digest and len(hash_calls) == 1
    # same size and same mtime, but another file (inode): hashed again
    g = tmp_path / "other.bin"
    g.write_bytes(b"b" * 100)
    os.utime(g, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns))
    os.replace(g, f)
    assert again.digest(f) == "sha256:" + _sha256(b"b" * 100) and len(hash_calls) == 2
    # a file changed just before it was hashed is not trusted (its next edit could keep size and mtime)
    f.write_bytes(b"c" * 100)
    assert again.digest(f) == again.digest(f) == "sha256:" + _sha256(b"c" * 100)
    assert len(hash_calls) == 4
    assert again.digest(tmp_path / "absent.bin") is None and len(hash_calls) == 4
