"""Building sources: format readers/writers, the three adapters and the synthetic generator (no Blender)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from v360 import conventions
from v360.sources import (SOURCES, UNLABELLED, SourceError, check_data_root, label_space, load_building,
                          matterport3d, scan_positions, stanford2d3d, synthetic)
from v360.sources.obj import read_mtl, read_obj, strip_blender_suffix, write_obj
from v360.sources.ply import read_house_ply, write_house_ply
from v360.sources.tables import mp3d_categories, s2d3d_classes

DEMO = synthetic.DEMO_BUILDINGS
ROUNDTRIP = DEMO + ("s2d3d_box_room",)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """A data root with every demo building generated through the synthetic adapter."""
    r = tmp_path_factory.mktemp("synthetic")
    for name in ROUNDTRIP:
        synthetic.ensure_generated(name, r)
    return r


def fresh(tmp_path: Path, name: str = "box_room", layout: str = "flat") -> synthetic.Truth:
    return synthetic.generate(name, tmp_path, layout=layout)


def raises(match_path, *words):
    """Context: SourceError whose message names `match_path` and contains every word."""
    class _Ctx:
        def __enter__(self):
            self.cm = pytest.raises(SourceError)
            self.info = self.cm.__enter__()
            return self.info

        def __exit__(self, *exc):
            ok = self.cm.__exit__(*exc)
            msg = str(self.info.value)
            assert str(match_path) in msg, msg
            for w in words:
                assert w in msg, msg
            return ok
    return _Ctx()


def face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ------------------------------------------------------------------------------------------
# Round trips through the adapters
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ROUNDTRIP)
def test_roundtrip_synthetic(root, name):
    tr = synthetic.truth(name)
    b = load_building("synthetic", name, root)
    m = b.mesh
    assert b.source == "synthetic" and b.building_id == name
    assert b.label_space == tr.label_space
    assert b.warnings == [] and b.attrs["flagged_views"] == []
    assert len(m.vertices) == tr.n_vertices and len(m.faces) == tr.n_faces
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    assert m.face_label.dtype == np.int32 and m.face_material.dtype == np.int32
    np.testing.assert_array_equal(m.face_label, tr.face_label)  # transferred exactly
    assert b.scans.names == tr.scan_names
    np.testing.assert_allclose(b.scans.xyz, tr.scan_xyz, atol=1e-9)
    assert m.color_source == "texture" and m.face_uv is not None and m.face_uv.shape == (len(m.faces), 3, 2)
    assert (m.face_uv >= -1e-6).all() and (m.face_uv <= 1 + 1e-6).all()
    # Geometry: every face lies on its truth surface with the truth normal (faces face the viewer side).
    surf_n = np.array([s.normal for s in tr.surfaces])[tr.face_surface]
    np.testing.assert_allclose(face_normals(m.vertices, m.faces), surf_n, atol=1e-5)
    S = tr.surfaces
    o, u, v = (np.array([getattr(s, k) for s in S])[tr.face_surface] for k in ("origin", "u", "v"))
    for corner in range(3):
        p = m.vertices[m.faces[:, corner]] - o
        assert np.abs((p * surf_n).sum(1)).max() < 1e-5  # on the surface's plane
        for e in (u, v):
            a = (p * e).sum(1) / (e * e).sum(1)
            assert a.min() > -1e-5 and a.max() < 1 + 1e-5  # inside its rectangle
    # Every face's texture holds exactly the truth texel colour of its surface.
    tex_color = {}
    for i, mat in enumerate(m.materials):
        img = cv2.imread(mat.texture, cv2.IMREAD_COLOR)
        assert img is not None, mat.texture
        assert (img == img[0, 0]).all()
        tex_color[i] = tuple(int(c) for c in img[0, 0, ::-1])
        np.testing.assert_allclose(mat.color, np.array(tex_color[i]) / 255, atol=1e-6)
    got = [tex_color[int(k)] for k in m.face_material]
    want = [tr.surfaces[s].color for s in tr.face_surface]
    assert got == want
    json.dumps(b.attrs)  # attrs are JSON-serialisable


def test_scan_positions_cheap(tmp_path):
    tr = fresh(tmp_path, "two_rooms")
    # No mesh is needed: delete it and the PLY; scan positions still come from the .house.
    Path(tr.files["ply"]).unlink()
    shutil.rmtree(Path(tr.files["house_dir"]) / "matterport_mesh")
    sp = scan_positions("matterport3d", "two_rooms", tmp_path)
    assert sp.names == tr.scan_names and len(sp.names) == 5
    np.testing.assert_allclose(sp.xyz, tr.scan_xyz)
    house = matterport3d.parse_house(tr.files["house"])
    assert house.counts["portals"] == 0 and house.counts["panoramas"] == 5  # real houses have no portals
    assert house.warnings == []
    # as real houses: a C line per category_mapping.tsv row, index = mapping index - 1, raw names
    cats = mp3d_categories()
    assert len(house.categories) == len(cats) == 1659
    assert all(c.category_index == c.mapping_index - 1 for c in house.categories)
    assert [c.mapping_name for c in house.categories] == [cats[i]["raw_category"] for i in sorted(cats)]
    assert set(tr.category_index.values()) <= {c.mapping_index for c in house.categories}
    text = Path(tr.files["house"]).read_text()
    assert all(ln.split()[3] in tr.scan_names for ln in text.splitlines() if ln.startswith("I "))
    # a portal P line (older files) comes before the panorama lines and is skipped
    lines = text.splitlines()
    head = lines[1].split()
    head[11] = "1"
    first_p = next(i for i, ln in enumerate(lines) if ln.startswith("P "))
    lines[1] = " ".join(head)
    lines.insert(first_p, "P  0 0 1 door  3.9 1.2 0.0  4.1 2.1 2.1  0 0 0 0")
    Path(tr.files["house"]).write_text("\n".join(lines) + "\n")
    again = matterport3d.parse_house(tr.files["house"])
    assert again.panorama_names == tr.scan_names and again.warnings == []


def test_scan_positions_s2d3d_sorted(root):
    tr = synthetic.truth("s2d3d_office")
    sp = scan_positions("synthetic", "s2d3d_office", root)
    assert sp.names == tr.scan_names == sorted(sp.names)
    assert all(n.startswith("camera_") and n.endswith("_office_1") for n in sp.names)
    np.testing.assert_allclose(sp.xyz, tr.scan_xyz)


def test_both_mp3d_layouts(tmp_path):
    fresh(tmp_path / "flat", "box_room", "flat")
    tr = fresh(tmp_path / "nested", "box_room", "nested")
    assert (tmp_path / "nested" / "box_room" / "box_room" / "house_segmentations").is_dir()
    a = matterport3d.load_building("box_room", tmp_path / "flat")
    b = matterport3d.load_building("box_room", tmp_path / "nested")
    for x in (a, b):
        np.testing.assert_array_equal(x.mesh.face_label, tr.face_label)
        assert x.scans.names == tr.scan_names and x.source == "matterport3d"
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)


def test_vertex_colour_fallback(tmp_path):
    tr = fresh(tmp_path, "cluttered_room")
    shutil.rmtree(Path(tr.files["house_dir"]) / "matterport_mesh")
    b = matterport3d.load_building("cluttered_room", tmp_path)
    m = b.mesh
    assert m.color_source == "vertex_color" and b.attrs["color_source"] == "vertex_color"
    assert any("textured mesh missing" in w for w in b.warnings)
    assert b.attrs["warnings"] == b.warnings
    assert m.vertex_colors.dtype == np.uint8 and m.vertex_colors.shape == (tr.n_vertices, 3)
    assert m.face_uv is None and len(m.faces) == tr.n_faces
    # PLY order: labels are the PLY's category ids (including -1 for the unlabelled box).
    ply = read_house_ply(tr.files["ply"])
    np.testing.assert_array_equal(m.face_label, ply.category_id)
    assert (m.face_label == UNLABELLED).any()
    assert np.array_equal(np.sort(m.face_label), np.sort(tr.face_label))
    # Vertex colours are the surface colours.
    col = m.vertex_colors[m.faces[:, 0]]
    surf_of_face = np.array([tr.surfaces[s].color for s in tr.face_surface])
    assert {tuple(c) for c in col} == {tuple(c) for c in surf_of_face}


def test_synthetic_cache_is_atomic_and_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    default = synthetic.default_cache_dir()
    assert default == tmp_path / "xdg" / "v360" / f"synthetic-{synthetic.GENERATOR_VERSION}"
    check_data_root("synthetic", None)
    b = load_building("synthetic", "l_room", None)
    assert b.attrs["synthetic_generator_version"] == synthetic.GENERATOR_VERSION
    assert sorted(p.name for p in default.iterdir()) == ["l_room"]  # no temp folders left
    ply = default / "l_room" / "house_segmentations" / "l_room.ply"
    t0 = ply.stat().st_mtime_ns
    load_building("synthetic", "l_room", None)
    assert ply.stat().st_mtime_ns == t0  # reused, not regenerated


# ------------------------------------------------------------------------------------------
# Truth of the generator
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["box_room", "s2d3d_box_room"])
def test_box_room_markers_at_expected_columns(name):
    tr = synthetic.truth(name)
    (room,) = tr.rooms
    np.testing.assert_allclose(room.hi - room.lo, [5.0, 4.0, 2.7])
    assert not np.allclose((room.lo + room.hi)[:2] / 2, 0)  # not centred at the origin
    H, W = 64, 128
    d = conventions.pixel_directions(H, W)
    row = H // 2  # just below the horizon
    for key, col in (("+x", 3 * W // 4), ("+y", W // 2)):
        mk = tr.markers[key]
        assert mk.kind == "inset" and mk.label == "wall"
        assert mk.color not in [s.color for s in tr.surfaces if s.name != mk.name]
        for cams in conventions.rig_positions(tr.scan_xyz):
            for c in cams:
                ray = d[row, col]
                t = np.dot(mk.origin - c, mk.normal) / np.dot(ray, mk.normal)
                p = c + t * ray - mk.origin
                a, b = np.dot(p, mk.u) / np.dot(mk.u, mk.u), np.dot(p, mk.v) / np.dot(mk.v, mk.v)
                assert t > 0 and 0 < a < 1 and 0 < b < 1, (key, c)
    # Scan positions are off-centre and inside the room.
    for p in tr.scan_xyz:
        assert room.contains(p) and np.linalg.norm(p[:2] - (room.lo + room.hi)[:2] / 2) > 0.3


def test_generator_truth_facts():
    cl = synthetic.truth("cluttered_room")
    assert cl.floor_wall_hidden_fraction >= 0.5
    assert {"picture", "light", "door", "window"} <= set(cl.category_index)
    lr = synthetic.truth("l_room")
    assert len(lr.rooms) == 2 and {"column", "beam"} <= set(lr.category_index)
    tw = synthetic.truth("two_rooms")
    assert len(tw.rooms) == 2 and len(tw.openings) == 1 and len(tw.scan_xyz) >= 4
    for tr in (cl, lr, tw):
        cats = mp3d_categories()
        for label, idx in tr.category_index.items():
            assert cats[idx]["raw_category"] == synthetic.MP3D_RAW[label]  # looked up by index, not row
        for s in tr.surfaces:
            if s.kind == "decal":  # 1-2 mm in front of a wall of some room
                assert any(1e-3 <= abs(np.dot(s.origin - w.origin, w.normal)) <= 2e-3
                           for w in tr.surfaces if w.kind == "room" and abs(np.dot(w.normal, s.normal) - 1) < 1e-9)
    off = synthetic.truth("s2d3d_office")
    assert off.label_space == "s2d3d_class"
    assert {"board", "bookcase", "table", "chair", "clutter", "beam", "column"} <= set(off.category_index)
    assert (off.face_label == UNLABELLED).any()  # the <UNK> box


def test_s2d3d_class_table_is_stable():
    assert s2d3d_classes() == {"<UNK>": 0, "ceiling": 1, "floor": 2, "wall": 3, "beam": 4, "column": 5, "window": 6,
                               "door": 7, "table": 8, "chair": 9, "sofa": 10, "bookcase": 11, "board": 12,
                               "clutter": 13}


def test_generate_large_small_count(tmp_path):
    tr = synthetic.generate_large(tmp_path, n_faces=20_000)
    assert 15_000 < tr.n_faces < 26_000
    b = matterport3d.load_building("large_room", tmp_path)
    np.testing.assert_array_equal(b.mesh.face_label, tr.face_label)


# ------------------------------------------------------------------------------------------
# Format readers
# ------------------------------------------------------------------------------------------
def test_obj_reader_forms(tmp_path):
    (tmp_path / "t.mtl").write_text("newmtl red\nKd 1 0 0\nmap_Kd -s 1 1 1 tex\\red.png\nnewmtl blue\nKd 0 0 1\n")
    (tmp_path / "t.obj").write_text(
        "mtllib t.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
        "usemtl red.001\nf 1/1/1 2/2/1 3/3/1 4/4/1\nusemtl blue\nf -4/-4 -3/-3 -2/-2\n\tf 1//1 2//1 3//1\n"
        "v 2 2 2\nf -1 1 2\n")
    o = read_obj(tmp_path / "t.obj")
    assert o.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 1, 2], [4, 0, 1]]
    assert o.face_uv.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2], [-1, -1, -1], [-1, -1, -1]]
    assert o.face_material.tolist() == [0, 0, 1, 1, 1]
    assert o.material_names == ["red", "blue"] and o.raw_material_names == ["red.001", "blue"]
    assert o.face_polygon.tolist() == [0, 0, 1, 2, 3]
    mtl = read_mtl(tmp_path / "t.mtl")
    assert mtl["red"].kd == (1.0, 0.0, 0.0) and mtl["red"].map_kd == str(tmp_path / "tex" / "red.png")
    y = read_obj(tmp_path / "t.obj", up="y")
    np.testing.assert_array_equal(y.vertices[2], [1, 0, 1])  # (x, y, z) -> (x, -z, y)
    assert strip_blender_suffix("wall_1_office_1_1.001") == "wall_1_office_1_1"


def test_obj_writer_roundtrip_y_up(tmp_path):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3))
    f = rng.integers(0, 50, size=(80, 3))
    uv = rng.random((50, 2))
    fm = np.sort(rng.integers(0, 3, size=80))
    write_obj(tmp_path / "a.obj", v, f, uv=uv, face_uv=f, normals=v, face_material=fm,
              material_names=["a", "b", "c"], up="y")
    o = read_obj(tmp_path / "a.obj", up="y")
    np.testing.assert_allclose(o.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(o.faces, f)
    np.testing.assert_array_equal(o.face_uv, f)
    np.testing.assert_array_equal(o.face_material, fm)
    np.testing.assert_allclose(o.uv, uv, atol=1e-6)


def test_ply_property_order_tolerated(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    vdt = np.dtype([("red", "u1"), ("x", "<f4"), ("green", "u1"), ("y", "<f4"), ("blue", "u1"), ("z", "<f4"),
                    ("tx", "<f4"), ("ty", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"), ("quality", "<f8")])
    va = np.zeros(3, vdt)
    va["x"], va["y"], va["z"], va["red"] = v[:, 0], v[:, 1], v[:, 2], [10, 20, 30]
    fdt = np.dtype([("category_id", "<i4"), ("n", "u1"), ("vi", "<i4", (3,)), ("segment_id", "<i4"),
                    ("material_id", "<i4")])
    fa = np.zeros(1, fdt)
    fa["n"], fa["vi"], fa["category_id"] = 3, [[0, 1, 2]], 4
    types = {"u1": "uchar", "<f4": "float", "<f8": "double", "<i4": "int"}
    hdr = ["ply", "format binary_little_endian 1.0", "comment reordered", "element vertex 3"]
    hdr += [f"property {types[vdt[n].str.replace('|', '')]} {n}" for n in vdt.names]
    hdr += ["element face 1", "property int category_id", "property list uchar int vertex_indices",
            "property int segment_id", "property int material_id", "end_header"]
    p = tmp_path / "r.ply"
    p.write_bytes(("\n".join(hdr) + "\n").encode() + va.tobytes() + fa.tobytes())
    m = read_house_ply(p)
    np.testing.assert_array_equal(m.vertices, v)
    assert m.colors[:, 0].tolist() == [10, 20, 30]
    assert m.faces.tolist() == [[0, 1, 2]] and m.category_id.tolist() == [4]


# ------------------------------------------------------------------------------------------
# Bad inputs
# ------------------------------------------------------------------------------------------
def _ply_args(path):
    m = read_house_ply(path)
    return m, dict(normals=m.normals, uv=m.uv, colors=m.colors, material_id=m.material_id,
                   segment_id=m.segment_id, category_id=m.category_id)


def test_missing_files(tmp_path):
    with raises(tmp_path / "nowhere", "not found"):
        check_data_root("matterport3d", tmp_path / "nowhere")
    with raises(tmp_path / "nohouse", "house folder not found"):
        matterport3d.load_building("nohouse", tmp_path)
    tr = fresh(tmp_path, "box_room")
    ply = Path(tr.files["ply"])
    ply.rename(ply.with_suffix(".bak"))
    with raises(ply, "file not found"):
        matterport3d.load_building("box_room", tmp_path)
    ply.with_suffix(".bak").rename(ply)
    house = Path(tr.files["house"])
    house.rename(house.with_suffix(".bak"))
    with raises(house, "file not found"):
        load_building("matterport3d", "box_room", tmp_path)
    with raises(house, "file not found"):
        scan_positions("matterport3d", "box_room", tmp_path)
    house.with_suffix(".bak").rename(house)
    mtl = Path(tr.files["mtl"])
    tex = next(mtl.parent.glob("*.png"))
    tex.unlink()
    with raises(tex, "texture", "not found"):
        matterport3d.load_building("box_room", tmp_path)
    mtl.unlink()
    with raises(mtl, "file not found"):
        matterport3d.load_building("box_room", tmp_path)
    shutil.rmtree(Path(tr.files["house_dir"]) / "house_segmentations")
    with raises(tmp_path / "box_room", "no house_segmentations"):
        matterport3d.load_building("box_room", tmp_path)


def test_missing_s2d3d_files(tmp_path):
    tr = fresh(tmp_path, "s2d3d_office")
    sem = Path(tr.files["semantic"])
    sem.unlink()
    with raises(sem, "file not found"):
        stanford2d3d.load_building("s2d3d_office", tmp_path)
    with raises(tmp_path / "area_9", "area folder not found"):
        load_building("stanford2d3d", "area_9", tmp_path)


def test_missing_pose_dir(tmp_path):
    tr = fresh(tmp_path, "s2d3d_office")
    shutil.rmtree(tr.files["pose_dir"])
    with raises(tr.files["pose_dir"], "pose folder not found"):
        stanford2d3d.load_building("s2d3d_office", tmp_path)
    with raises(tr.files["pose_dir"], "pose folder not found"):
        scan_positions("stanford2d3d", "s2d3d_office", tmp_path)
    Path(tr.files["pose_dir"]).mkdir()
    with raises(tr.files["pose_dir"], "no *_pose.json"):
        scan_positions("stanford2d3d", "s2d3d_office", tmp_path)
    bad = Path(tr.files["pose_dir"]) / "camera_x_office_1_frame_equirectangular_domain_pose.json"
    bad.write_text(json.dumps({"camera_uuid": "x"}))
    with raises(bad, "camera_location"):
        scan_positions("stanford2d3d", "s2d3d_office", tmp_path)


def test_truncated_ply(tmp_path):
    tr = fresh(tmp_path)
    p = Path(tr.files["ply"])
    data = p.read_bytes()
    p.write_bytes(data[:-100])
    with raises(p, "truncated", "promises"):
        matterport3d.load_building("box_room", tmp_path)
    p.write_bytes(data[:200])  # cut inside the header
    with raises(p, "header"):
        read_house_ply(p)


def test_non_finite_vertices(tmp_path):
    tr = fresh(tmp_path)
    p = Path(tr.files["ply"])
    m, kw = _ply_args(p)
    v = m.vertices.copy()
    v[5, 1] = np.nan
    write_house_ply(p, v, m.faces, **kw)
    with raises(p, "non-finite"):
        matterport3d.load_building("box_room", tmp_path)
    o = Path(tr.files["obj"])
    o.write_text(o.read_text().replace("v ", "v nan ", 1))
    with raises(o, "non-finite"):
        read_obj(o)


def test_no_faces(tmp_path):
    tr = fresh(tmp_path)
    p = Path(tr.files["ply"])
    m, kw = _ply_args(p)
    write_house_ply(p, m.vertices, np.zeros((0, 3), int), normals=m.normals, uv=m.uv, colors=m.colors)
    with raises(p, "no faces"):
        matterport3d.load_building("box_room", tmp_path)
    o = Path(tr.files["obj"])
    o.write_text("\n".join(ln for ln in o.read_text().splitlines() if not ln.startswith("f ")))
    with raises(o, "no faces"):
        read_obj(o)


def test_bad_ply_contents(tmp_path):
    tr = fresh(tmp_path)
    p = Path(tr.files["ply"])
    m, kw = _ply_args(p)
    f = m.faces.copy()
    f[3, 2] = len(m.vertices) + 7
    write_house_ply(p, m.vertices, f, **kw)
    with raises(p, "out of range", "face 3"):
        read_house_ply(p)
    write_house_ply(p, m.vertices, m.faces, **kw)
    good = p.read_bytes()
    data = bytearray(good)
    hdr_end = data.index(b"end_header\n") + len(b"end_header\n")
    data[hdr_end + len(m.vertices) * 35] = 4  # first face's list count
    p.write_bytes(bytes(data))
    with raises(p, "face 0 has 4 vertices", "triangle"):
        read_house_ply(p)
    for old, new, words in ((b"property float x", b"property double x", ("x", "double", "expected float")),
                            (b"binary_little_endian", b"binary_big_endian", ("format",)),
                            (b"property int category_id", b"property int category", ("category_id",)),
                            (b"list uchar int", b"list int int", ("list uchar int",)),
                            (b"element face", b"element faces", ("elements",))):
        p.write_bytes(good.replace(old, new, 1))
        with raises(p, "PLY", *words):
            read_house_ply(p)
    o = Path(tr.files["obj"])
    o.write_text(o.read_text() + "f 1/1 2/2 99999/1\n")
    with raises(o, "out of range"):
        read_obj(o)


def test_unknown_label_ids_warn(tmp_path):
    tr = fresh(tmp_path, "cluttered_room")
    p = Path(tr.files["ply"])
    m, kw = _ply_args(p)
    cat = m.category_id.copy()
    cat[:10] = 99999
    cat[10:13] = 0  # not a category_mapping index either (it is 1-based)
    kw["category_id"] = cat
    write_house_ply(p, m.vertices, m.faces, **kw)
    b = matterport3d.load_building("cluttered_room", tmp_path)
    w = [x for x in b.warnings if "category_id" in x]
    assert len(w) == 1 and str(p) in w[0] and "13 faces" in w[0] and "99999" in w[0]
    assert b.attrs["unknown_category_ids"] == {"0": 3, "99999": 10}
    # Those faces are UNLABELLED after the transfer; the rest is unchanged.
    ply_c = matterport3d.sanitize_categories(cat, p)[0]
    assert (ply_c[:13] == UNLABELLED).all()
    assert (b.mesh.face_label == UNLABELLED).sum() == (tr.face_label == UNLABELLED).sum() + 13


def test_s2d3d_unknown_class_warns(tmp_path):
    tr = fresh(tmp_path, "s2d3d_office")
    sem = Path(tr.files["semantic"])
    sem.write_text(sem.read_text().replace("usemtl table_0_office_1_1", "usemtl tabel_0_office_1_1"))
    b = stanford2d3d.load_building("s2d3d_office", tmp_path)
    assert any("tabel" in w and str(sem) in w for w in b.warnings)
    assert "tabel" in b.attrs["unknown_classes"]
    table = s2d3d_classes()["table"]
    assert (b.mesh.face_label == table).sum() == 0 and (tr.face_label == table).sum() > 0


def test_scan_outside_mesh_flagged(tmp_path):
    tr = fresh(tmp_path, "two_rooms")
    h = Path(tr.files["house"])
    name = tr.scan_names[2]
    lines = h.read_text().splitlines()
    for i, ln in enumerate(lines):
        tok = ln.split()
        if tok and tok[0] == "P" and tok[1] == name:
            tok[5:8] = ["40.0", "1.0", "1.5"]
            lines[i] = " ".join(tok)
    h.write_text("\n".join(lines) + "\n")
    b = load_building("matterport3d", "two_rooms", tmp_path)
    assert b.attrs["flagged_views"] == [2]
    w = [x for x in b.warnings if "outside" in x]
    assert len(w) == 1 and name in w[0] and "scan 2" in w[0]
    # Stanford2D3D poses too.
    tr2 = fresh(tmp_path, "s2d3d_office")
    pose = sorted(Path(tr2.files["pose_dir"]).iterdir())[0]
    d = json.loads(pose.read_text())
    d["camera_location"] = [0.0, 0.0, 50.0]
    pose.write_text(json.dumps(d))
    b2 = load_building("stanford2d3d", "s2d3d_office", tmp_path)
    assert b2.attrs["flagged_views"] == [0] and tr2.scan_names[0] in b2.warnings[0]


def test_bad_house_file(tmp_path):
    tr = fresh(tmp_path)
    h = Path(tr.files["house"])
    good = h.read_text()
    h.write_text(good.replace("ASCII 1.1", "ASCII 2.0", 1))
    with raises(h, "bad .house header", "ASCII 1.1"):
        matterport3d.load_building("box_room", tmp_path)
    lines = good.splitlines()
    h.write_text("\n".join([lines[0], "H box_room - 36 2 x"] + lines[2:]))
    with raises(h, "bad .house header", "H line"):
        scan_positions("matterport3d", "box_room", tmp_path)
    h.write_text("\n".join([lines[0], lines[1].replace(" 36 2 ", " 36 x ", 1)] + lines[2:]))
    with raises(h, "bad .house header", "not integers"):
        matterport3d.parse_house(h)
    h.write_text("\n".join(ln for ln in lines if not ln.startswith("P ")) + "\n")  # P lines lost
    with raises(h, "promises", "2 panorama", "0 P lines"):
        matterport3d.parse_house(h)
    h.write_text("")
    with raises(h, "empty"):
        matterport3d.parse_house(h)


def test_registry_errors(tmp_path):
    assert SOURCES == ("matterport3d", "stanford2d3d", "synthetic")
    assert label_space("matterport3d", "17DRP5sb8fy") == "mp3d_category"
    assert label_space("stanford2d3d", "area_1") == "s2d3d_class"
    assert [label_space("synthetic", n) for n in ("box_room", "s2d3d_office")] == ["mp3d_category", "s2d3d_class"]
    with raises("nope", "unknown source"):
        load_building("nope", "x", tmp_path)
    with raises("no_such_room", "unknown synthetic building"):
        load_building("synthetic", "no_such_room", tmp_path)
    f = tmp_path / "file"
    f.write_text("")
    with raises(f, "not a directory"):
        check_data_root("stanford2d3d", f)
    with raises("--data-root", "matterport3d"):
        check_data_root("matterport3d", None)


def test_label_transfer_between_different_triangulations_of_one_surface():
    """The textured OBJ and the labelled PLY of a real house triangulate the same surfaces
    differently: labels still transfer by surface distance, not centroid distance."""
    from v360.sources.common import closest_points_on_triangles, transfer_face_labels

    # source: a 4 m x 2 m wall plane (y = 0) in 0.1 m cells, left half label 1, right half label 2
    n = 40
    xs, zs = np.meshgrid(np.linspace(0, 4, n + 1), np.linspace(0, 2, 21), indexing="ij")
    sv = np.stack([xs.ravel(), np.zeros(xs.size), zs.ravel()], axis=1)
    vid = np.arange(xs.size).reshape(xs.shape)
    sf = np.concatenate([np.stack([vid[:-1, :-1].ravel(), vid[1:, :-1].ravel(), vid[1:, 1:].ravel()], 1),
                         np.stack([vid[:-1, :-1].ravel(), vid[1:, 1:].ravel(), vid[:-1, 1:].ravel()], 1)])
    cx = sv[sf].mean(axis=1)[:, 0]
    sl = np.where(cx < 2.0, 1, 2).astype(np.int32)
    # destination: two big triangles per half, centroids far (> 0.3 m) from every source centroid's
    # neighbourhood tolerance of 5 cm, but lying on the source surface; plus one face 0.5 m off it
    dv = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 2], [0, 0, 2], [4, 0, 0], [4, 0, 2],
                   [1, -0.5, 1], [1.2, -0.5, 1], [1.1, -0.5, 1.2]], float)
    df = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2], [6, 7, 8]])
    labels, stats = transfer_face_labels(sv, sf, sl, dv, df, tolerance=0.05)
    np.testing.assert_array_equal(labels, [1, 1, 2, 2, -1])
    assert stats["n_beyond_tolerance"] == 1 and abs(stats["max_distance_m"] - 0.5) < 1e-9
    # closest points: interior, edge and vertex regions
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    pts = np.array([[0.2, 0.2, 1.0], [0.5, -1.0, 0.0], [2.0, -1.0, 0.0], [-1.0, -1.0, 3.0], [1.0, 1.0, 0.0]])
    got = closest_points_on_triangles(pts, a, b, c)
    np.testing.assert_allclose(got, [[0.2, 0.2, 0], [0.5, 0, 0], [1, 0, 0], [0, 0, 0], [0.5, 0.5, 0]], atol=1e-12)


def test_label_transfer_with_coplanar_furniture_bottoms(tmp_path):
    """scan_like: the textured OBJ is triangulated on another grid than the PLY, and furniture
    bottom faces lie in the floor plane. A floor face whose centroid lies under a sofa touches the
    sofa's bottom too; it must stay floor (issue 8, defect 3: a strip beside the sofa rendered as
    sofa). Only faces hidden wholly under furniture may take either label."""
    tr = synthetic.generate("scan_like", tmp_path)
    b = load_building("matterport3d", "scan_like", tmp_path)
    assert b.attrs["label_transfer"]["n_beyond_tolerance"] == 0
    wrong = np.flatnonzero(b.mesh.face_label != tr.face_label)
    inv = np.linalg.inv(tr.frame)
    for f in wrong:
        local = b.mesh.vertices[b.mesh.faces[f]] @ inv[:3, :3].T + inv[:3, 3]
        hidden = any(((local[:, :2] >= box.lo[:2] - 1e-6) & (local[:, :2] <= box.hi[:2] + 1e-6)).all()
                     and np.allclose(local[:, 2], box.lo[2], atol=1e-6) for _, box in tr.obstacles)
        assert hidden, (f, tr.face_label[f], b.mesh.face_label[f], local)
    assert len(wrong) < 0.03 * len(tr.face_label)


def test_obj_faces_without_uv_get_the_flat_colour_and_missing_usemtl_warns(tmp_path):
    """Faces with no vt index in a textured file use their material's Kd (a copy without texture),
    counted in a warning; an OBJ without usemtl warns; several mtllib files on one line are read."""
    import cv2

    from v360.sources.common import render_mesh_from_obj

    cv2.imwrite(str(tmp_path / "t.png"), np.full((4, 4, 3), 200, np.uint8))
    (tmp_path / "a.mtl").write_text("newmtl tex\nKd 0.2 0.4 0.6\nmap_Kd t.png\n")
    (tmp_path / "b.mtl").write_text("newmtl flat\nKd 0.9 0.1 0.1\n")
    (tmp_path / "m.obj").write_text(
        "mtllib a.mtl b.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "usemtl tex\nf 1/1 2/2 3/3\nf 1 3 4\nf 1 2 4\n"  # one face with uv, two without
        "usemtl flat\nf 2 3 4\n")
    warnings: list[str] = []
    mesh, _ = render_mesh_from_obj(tmp_path / "m.obj", "z", warnings)
    mats = [mesh.materials[i] for i in mesh.face_material]
    assert mats[0].texture is not None and mats[0].texture.endswith("t.png")
    for m in mats[1:3]:
        assert m.texture is None and m.color == pytest.approx((0.2, 0.4, 0.6)) and m.name == "tex"
    assert mats[3].texture is None and mats[3].color == pytest.approx((0.9, 0.1, 0.1))  # from the second mtllib
    assert [w for w in warnings if "2 of 4 faces" in w and "no texture coordinates" in w], warnings

    (tmp_path / "n.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n")
    warnings = []
    render_mesh_from_obj(tmp_path / "n.obj", "z", warnings)
    assert [w for w in warnings if "no usemtl" in w], warnings


def test_rgba_texture_with_alpha_below_one_warns_naming_the_texture(tmp_path):
    """The renderer ignores texture alpha; a texture that has alpha < 1 somewhere gets a warning
    naming it (once, however many materials use it); opaque RGBA, RGB and grey+alpha opaque do not."""
    import cv2

    from v360.sources.common import render_mesh_from_obj, translucent_texels

    half = np.full((4, 8, 4), 200, np.uint8)
    half[..., 3] = 255
    half[:2, :, 3] = 128  # 16 of 32 texels see-through
    cv2.imwrite(str(tmp_path / "half.png"), half)
    cv2.imwrite(str(tmp_path / "opaque.png"), np.full((4, 4, 4), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "rgb.png"), np.full((4, 4, 3), 90, np.uint8))
    cv2.imwrite(str(tmp_path / "half.tiff"), half)  # not a PNG: decoded to look
    assert translucent_texels(str(tmp_path / "half.png")) == (16, 32)
    assert translucent_texels(str(tmp_path / "half.tiff")) == (16, 32)
    assert translucent_texels(str(tmp_path / "opaque.png")) is None
    assert translucent_texels(str(tmp_path / "rgb.png")) is None
    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Kd half.png\nnewmtl b\nmap_Kd half.png\n"
                                    "newmtl c\nmap_Kd opaque.png\nnewmtl d\nmap_Kd rgb.png\n")
    (tmp_path / "m.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\n"
        + "".join(f"usemtl {m}\nf 1/1 2/2 3/3\n" for m in "abcd"))
    warnings: list[str] = []
    mesh, _ = render_mesh_from_obj(tmp_path / "m.obj", "z", warnings)
    alpha = [w for w in warnings if "alpha" in w]
    assert len(alpha) == 1 and str(tmp_path / "half.png") in alpha[0] and "16 of 32 texels" in alpha[0], warnings
    assert "alpha is ignored" in alpha[0]
    assert mesh.materials[0].texture == str(tmp_path / "half.png")  # still textured: colour taken as is
