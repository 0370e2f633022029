"""Render stage: pure helpers (no Blender) and golden renders (Blender) against analytic truth.

Golden cases:
- a box room built here as a RenderMesh (mesh-level details: mixed winding, flat Kd colour,
  two colour materials with one label), rendered through the worker subprocess;
- the synthetic `box_room` written in the Matterport3D formats and `s2d3d_office` written in the
  Stanford2D3D formats (v360.sources.synthetic), rendered through `run(ctx)`, i.e. the real
  adapters inside the render subprocess, and checked against the generator's analytic surfaces.
"""
from __future__ import annotations

import pickle
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from v360 import conventions
from v360.framework.stage import ConfigError
from v360.sources.building import Building, Material, RenderMesh, ScanPositions
from v360.render import cryptomatte, params as render_params, stage as render_stage, worker

# ----------------------------------------------------------------------------- pure helpers


def test_import_does_not_start_blender():
    code = "import sys, v360.render.stage, v360.render.worker, v360.render.scene; assert 'bpy' not in sys.modules, 'bpy imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_params_defaults_and_checks():
    p = render_params.RenderParams()
    assert (p.height, p.width, p.samples, p.baseline, p.matte_ranks, p.gamma) == (256, 512, 512, 0.26, 6, None)
    assert "threads" not in p.significant() and "timeout_s" not in p.significant()
    assert render_params.RenderParams(gamma=2.2).gamma == 2.2
    with pytest.raises(ConfigError, match="render.gamma"):
        render_params.RenderParams(gamma=-1.0)
    with pytest.raises(ConfigError, match="render.height"):
        render_params.RenderParams(height=2)
    assert render_stage.STAGE.name == "render" and render_stage.STAGE.params is render_params.RenderParams
    assert [s.name for s in render_stage.STAGE.outputs] == list(render_params.OUTPUT_NAMES)


def test_sampling_params_defaults_and_checks():
    p = render_params.RenderParams()
    assert (p.sampling, p.adaptive_threshold, p.adaptive_min_samples) == ("fixed", 0.0003, 16)
    assert {"sampling", "adaptive_threshold", "adaptive_min_samples"} <= set(p.significant())
    assert render_params.RenderParams(sampling="adaptive", samples=64, adaptive_min_samples=64).adaptive_min_samples == 64
    with pytest.raises(ConfigError, match="render.sampling"):
        render_params.RenderParams(sampling="fast-ish")
    with pytest.raises(ConfigError, match="render.adaptive_min_samples"):
        render_params.RenderParams(sampling="adaptive", samples=32, adaptive_min_samples=64)
    with pytest.raises(ConfigError, match="render.adaptive_threshold"):
        render_params.RenderParams(adaptive_threshold=-0.1)
    with pytest.raises(ConfigError, match="render.adaptive_min_samples"):
        render_params.RenderParams(adaptive_min_samples=-1)
    # the fixed route ignores the adaptive settings, so they need not fit its sample count
    assert render_params.RenderParams(samples=4, adaptive_min_samples=16).samples == 4


def test_material_names_roundtrip():
    for label, cm in [(1, 0), (-1, 3), (1659, -1), (0, 12)]:
        assert cryptomatte.label_from_material_name(cryptomatte.material_name(label, cm)) == label
    assert cryptomatte.label_from_material_name("default_surface") is None


def test_cryptomatte_hash_matches_blender_manifest():
    # Values from a manifest Blender 5.0.1 wrote.
    assert cryptomatte.cryptomatte_id("v360_L0_M0") == 0x35478DD6
    assert cryptomatte.cryptomatte_id("v360_L5_M0") == 0x7E00EC5E
    assert cryptomatte.cryptomatte_id("default_surface") == 0x78D05529


def test_decode_cryptomatte_merges_same_label_and_sorts():
    ida, idb, idc = 0x35478DD6, 0x7E00EC5E, 0x78D05529
    table = {ida: 7, idb: 7, idc: 9}

    def f(bits):
        return np.array(bits, np.uint32).view(np.float32)

    ids = np.stack([f([idc, ida, 0, 0]), f([ida, idb, 0, 0])])[None]  # (1, 2, 4)
    cov = np.array([[[0.4, 0.35, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]]], np.float32)
    lab, c = cryptomatte.decode_cryptomatte(ids, cov, table, 3)
    assert lab.shape == (1, 2, 3) and c.dtype == np.float32
    np.testing.assert_array_equal(lab[0, 0], [9, 7, -1])
    np.testing.assert_allclose(c[0, 0], [0.4, 0.35, 0.0])
    np.testing.assert_array_equal(lab[0, 1], [7, -1, -1])  # two materials of label 7 merged
    np.testing.assert_allclose(c[0, 1], [1.0, 0.0, 0.0])


def test_face_material_groups():
    mesh = RenderMesh(vertices=np.zeros((3, 3)), faces=np.zeros((4, 3), np.int64),
                      face_material=np.array([0, 1, 0, 0], np.int32), materials=[Material("a"), Material("b")],
                      face_label=np.array([5, 5, -1, 5], np.int32))
    g, groups = cryptomatte.face_material_groups(mesh)
    assert sorted(groups) == groups and set(groups) == {(0, 5), (1, 5), (0, -1)}
    assert [groups[i] for i in g] == [(0, 5), (1, 5), (0, -1), (0, 5)]


def test_encode_color_and_depth_cleanup():
    lin = conventions.srgb_decode(np.array([[0.0, 0.5, 1.0]]))
    np.testing.assert_array_equal(cryptomatte.encode_color(lin), [[0, 128, 255]])
    assert cryptomatte.encode_color(lin, 2.0)[0, 1] == round(255 * 0.5 ** 0.5)
    np.testing.assert_array_equal(cryptomatte.clean_depth(np.array([1e10, 2.5, 0.0])), [0.0, 2.5, 0.0])


def _tiny_mesh(**kw):
    base = dict(vertices=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), faces=np.array([[0, 1, 2]]),
                face_material=np.array([0], np.int32), materials=[Material("a")], face_label=np.array([1], np.int32))
    base.update(kw)
    return RenderMesh(**base)


@pytest.mark.parametrize("kw, match", [
    (dict(faces=np.zeros((0, 3), np.int64), face_material=np.zeros(0, np.int32), face_label=np.zeros(0, np.int32)),
     "no faces"),
    (dict(vertices=np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0.0]])), "non-finite"),
    (dict(faces=np.array([[0, 1, 3]])), "out of range"),
    (dict(face_material=np.array([1], np.int32)), "face_material index"),
    (dict(face_label=np.array([1, 2], np.int32)), "one entry per face"),
    (dict(color_source="vertex_color"), "vertex_colors"),
    (dict(face_uv=np.zeros((1, 2, 2), np.float32)), "face_uv"),
])
def test_bad_render_mesh_is_a_source_error(kw, match):
    from v360.sources.building import SourceError

    with pytest.raises(SourceError, match=match):
        cryptomatte.check_mesh(_tiny_mesh(**kw))


# ----------------------------------------------------------------------------- mesh-level box room
# Built here as a RenderMesh: each face a grid of triangles with randomly flipped winding (normals
# must still face the camera), textured walls with markers, a flat-Kd ceiling (no texture), and a
# floor split over two colour materials with one label (matte ranks must merge them).

LO = np.array([-2.0, -1.5, 0.0])
HI = np.array([3.0, 2.5, 2.8])
SCAN = np.array([0.7, -0.4, 1.3])       # off-centre scan position
# Face order: axis * 2 + (0 = lo side, 1 = hi side): -x, +x, -y, +y, floor, ceiling.
FACE_LABELS = [101, 102, 103, 104, 105, 106]
WALL_TEXEL = {0: (200, 120, 40), 1: (30, 60, 90), 2: (90, 180, 60), 3: (240, 240, 240), 4: (60, 40, 20)}
CEILING_KD = (0.3, 0.6, 0.9)            # flat sRGB Kd, no texture
MARKER = {1: (255, 0, 255), 3: (0, 128, 255)}   # +x wall, +y wall
MARKER_HALF = 0.3                        # metres
H = 128
SAMPLES = 16


def _face_grid(axis: int, side: int, n: int):
    """Vertices (n+1)^2 x 3 and (a, b) parameter axes of one box face."""
    a, b = [k for k in range(3) if k != axis]
    g = np.linspace(0.0, 1.0, n + 1)
    A, B = np.meshgrid(g, g, indexing="ij")
    p = np.zeros(A.shape + (3,))
    p[..., axis] = (LO, HI)[side][axis]
    p[..., a] = LO[a] + A * (HI[a] - LO[a])
    p[..., b] = LO[b] + B * (HI[b] - LO[b])
    return p.reshape(-1, 3), a, b


def _texture(path, face: int, a: int, b: int, size: int = 64) -> None:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = WALL_TEXEL[face]
    if face in MARKER:
        # Marker centred where the centre camera's axis ray meets the wall (u along a, v along b).
        uc = (SCAN[a] - LO[a]) / (HI[a] - LO[a])
        vc = (SCAN[b] - LO[b]) / (HI[b] - LO[b])
        du = MARKER_HALF / (HI[a] - LO[a])
        dv = MARKER_HALF / (HI[b] - LO[b])
        cols = np.arange(size) + 0.5
        rows = np.arange(size) + 0.5
        cu = np.abs(cols / size - uc) < du
        rv = np.abs((1.0 - rows / size) - vc) < dv       # image row 0 = top = v 1
        img[np.ix_(rv, cu)] = MARKER[face]
    cv2.imwrite(str(path), img[..., ::-1])


def box_room_building(tex_dir, n: int = 4, seed: int = 0) -> Building:
    """The golden box room as a Building (6 faces, 2 n^2 triangles each)."""
    rng = np.random.default_rng(seed)
    verts, faces, uvs, fmat, flab = [], [], [], [], []
    materials = []
    off = 0
    for axis in range(3):
        for side in (0, 1):
            face = axis * 2 + side
            p, a, b = _face_grid(axis, side, n)
            idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
            q0, q1, q2, q3 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
            tri = np.concatenate([np.stack([q0, q1, q2], 1), np.stack([q0, q2, q3], 1)])
            flip = rng.random(len(tri)) < 0.5                 # mixed winding: normals must still face the camera
            tri[flip] = tri[flip][:, ::-1]
            uv = np.stack([(p[:, a] - LO[a]) / (HI[a] - LO[a]), (p[:, b] - LO[b]) / (HI[b] - LO[b])], 1)
            if face == 5:
                mat = len(materials)
                materials.append(Material("ceiling", None, CEILING_KD))
                m = np.full(len(tri), mat)
            else:
                path = tex_dir / f"wall{face}.png"
                _texture(path, face, a, b)
                mat = len(materials)
                materials.append(Material(f"wall{face}", str(path)))
                m = np.full(len(tri), mat)
                if face == 4:                                 # floor: second colour material, same label
                    materials.append(Material("floor_b", str(path)))
                    m[: len(tri) // 2] = mat + 1
            verts.append(p)
            faces.append(tri + off)
            uvs.append(uv[tri].astype(np.float32))
            fmat.append(m)
            flab.append(np.full(len(tri), FACE_LABELS[face]))
            off += len(p)
    mesh = RenderMesh(vertices=np.concatenate(verts), faces=np.concatenate(faces).astype(np.int64),
                      face_material=np.concatenate(fmat).astype(np.int32), materials=materials,
                      face_label=np.concatenate(flab).astype(np.int32), face_uv=np.concatenate(uvs))
    scans = ScanPositions(names=["scan0"], xyz=SCAN[None].copy())
    return Building("test", "box_room", scans, mesh, "mp3d_category")


def box_hit(o, d):
    """Analytic ray-box: t (...), face id (...), second-nearest face distance t2 (...)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(d > 0, (HI - o) / d, np.where(d < 0, (LO - o) / d, np.inf))
    order = np.argsort(t_axis, axis=-1)
    ax = order[..., 0]
    t = np.take_along_axis(t_axis, order[..., :1], -1)[..., 0]
    t2 = np.take_along_axis(t_axis, order[..., 1:2], -1)[..., 0]
    side = (np.take_along_axis(d, ax[..., None], -1)[..., 0] > 0).astype(int)
    return t, ax * 2 + side, t2


def face_normal(face):
    n = np.zeros(face.shape + (3,))
    ax, side = face // 2, face % 2
    np.put_along_axis(n, ax[..., None], np.where(side == 1, -1.0, 1.0)[..., None], -1)  # inward
    return n


def footprint_faces(o, h, half=0.5, s=7):
    """Faces seen across each pixel's footprint (+-half px; the default box filter of width 1 covers
    exactly the pixel): (min face, max face) (H, W)."""
    w = 2 * h
    offs = np.linspace(-half, half, s)
    fmin = np.full((h, w), 99)
    fmax = np.full((h, w), -1)
    u = np.arange(w)[None, :] + 0.5
    v = np.arange(h)[:, None] + 0.5
    for dv in offs:
        for du in offs:
            lon = 2 * np.pi * ((u + du) / w - 0.5)
            lat = np.pi * (0.5 - (v + dv) / h)
            d = conventions.lon_lat_to_direction(lon, lat)
            _, f, _ = box_hit(o, d)
            fmin = np.minimum(fmin, f)
            fmax = np.maximum(fmax, f)
    return fmin, fmax


@pytest.fixture(scope="module")
def box_render(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("box_room")
    building = box_room_building(tmp)
    with open(tmp / "building.pkl", "wb") as fh:
        pickle.dump(building, fh)
    params = render_params.RenderParams(height=H, samples=SAMPLES, threads=2)
    cams = conventions.rig_positions(SCAN[None], params.baseline)      # (1, 4, 3)
    job = {"source": "test", "building_id": "box_room", "data_root": None, "camera_xyz": cams.tolist(),
           "params": params.resolved(), "building_pickle": str(tmp / "building.pkl")}
    arrays, meta = worker.render_in_subprocess(job, timeout_s=300)
    return building, cams[0], arrays, meta


@pytest.mark.blender
def test_box_shapes_and_dtypes(box_render):
    _, _, a, meta = box_render
    k = 6
    assert a["color"].shape == (1, 4, H, 2 * H, 3) and a["color"].dtype == np.uint8
    assert a["depth"].shape == (1, 4, H, 2 * H) and a["depth"].dtype == np.float32
    assert a["normal"].shape == (1, 4, H, 2 * H, 3) and a["normal"].dtype == np.float32
    assert a["matte_label"].shape == (1, 4, H, 2 * H, k) and a["matte_label"].dtype == np.int32
    assert a["matte_coverage"].shape == (1, 4, H, 2 * H, k) and a["matte_coverage"].dtype == np.float32
    assert meta["warnings"] == []
    assert len(meta["timings"]["full_s"]) == 4 and len(meta["timings"]["centre_s"]) == 4


@pytest.mark.blender
def test_box_depth_is_analytic_at_every_pixel_centre(box_render):
    """Also places the rig: each camera's depth only matches the ray-box distance from its own centre."""
    _, cams, a, _ = box_render
    d = conventions.pixel_directions(H, 2 * H)
    for c in range(4):
        t, _, _ = box_hit(cams[c], d)
        rel = np.abs(a["depth"][0, c].astype(np.float64) / t - 1.0)
        assert rel.max() < 1e-4, (conventions.CAMERAS[c], rel.max())
    # the rig really is offset as in conventions.md (a wrong offset fails the check above by far)
    np.testing.assert_allclose(cams - SCAN, conventions.rig_offsets(0.26))
    t_wrong, _, _ = box_hit(SCAN, d)
    assert np.abs(a["depth"][0, 3] / t_wrong - 1).max() > 1e-2


@pytest.mark.blender
def test_box_normals_are_unit_face_normals_towards_camera(box_render):
    _, cams, a, _ = box_render
    d = conventions.pixel_directions(H, 2 * H)
    for c in range(4):
        t, face, t2 = box_hit(cams[c], d)
        # Rays within 1e-4 (relative) of a room edge may hit either face: both normals are right.
        clear = (t2 - t) > 1e-4 * t
        assert clear.mean() > 0.995
        n = a["normal"][0, c].astype(np.float64)
        err = np.abs(n - face_normal(face)).max(-1)
        assert err[clear].max() < 1e-4, (conventions.CAMERAS[c], err[clear].max())
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
        assert (np.sum(n * d, -1) < 0).all()


@pytest.mark.blender
def test_box_labels_exact_where_footprint_sees_one_face(box_render):
    _, cams, a, _ = box_render
    for c in range(4):
        fmin, fmax = footprint_faces(cams[c], H)
        single = fmin == fmax
        assert single.mean() > 0.9
        lab = a["matte_label"][0, c]
        cov = a["matte_coverage"][0, c]
        expect = np.asarray(FACE_LABELS)[fmin]
        np.testing.assert_array_equal(lab[single, 0], expect[single])
        assert cov[single, 0].min() > 0.999
        assert (lab[single, 1:] == -1).all() and (cov[single, 1:] == 0).all()
        # mixed pixels: rank 0 is one of the faces in the footprint, coverages sum to <= 1
        mixed = ~single
        lab0 = lab[mixed, 0]
        ok = np.isin(lab0, FACE_LABELS)
        assert ok.all()
        assert (cov.sum(-1) <= 1.0 + 1e-5).all()
        assert (np.diff(cov, axis=-1) <= 1e-7).all()                  # sorted by coverage


@pytest.mark.blender
def test_box_markers_no_mirroring(box_render):
    _, _, a, _ = box_render
    w = 2 * H
    img = a["color"][0, 0].astype(int)
    for face, col_expect in ((1, 3 * w / 4), (3, w / 2)):
        m = np.all(np.abs(img - MARKER[face]) <= 1, axis=-1)
        assert m.sum() > 10, face
        rows, cols = np.nonzero(m)
        assert abs(cols.mean() + 0.5 - col_expect) < 1.5, (face, cols.mean())
        assert abs(rows.mean() + 0.5 - H / 2) < 1.5, (face, rows.mean())
        assert np.ptp(cols) < w / 8


@pytest.mark.blender
def test_box_flat_colour_is_texel_value(box_render):
    _, cams, a, _ = box_render
    for c in range(4):
        fmin, fmax = footprint_faces(cams[c], H, half=1.0)   # texels blur over ~1 px
        img = a["color"][0, c].astype(int)
        for face in range(6):
            sel = (fmin == face) & (fmax == face)
            if face in MARKER:   # keep away from the marker (its texels blur over ~2 texels)
                u, v = np.meshgrid(np.arange(2 * H), np.arange(H))
                lon = 2 * np.pi * ((u + 0.5) / (2 * H) - 0.5)
                target = np.pi / 2 if face == 1 else 0.0        # +x wall at lon pi/2, +y at 0
                sel &= (np.abs(lon - target) > 0.6) | (np.abs(v + 0.5 - H / 2) > H / 6)
            assert sel.sum() > 50
            if face == 5:
                expect = np.rint(np.array(CEILING_KD) * 255)
            else:
                expect = np.array(WALL_TEXEL[face])
            assert np.abs(img[sel] - expect).max() <= 1, (c, face, np.abs(img[sel] - expect).max())


@pytest.mark.blender
def test_rgba_texture_alpha_is_ignored_not_darkening(tmp_path):
    """Every wall texture as RGBA with alpha 0.5: the colour is the texel's RGB (issue 16: it came
    out darker, Cycles premultiplies a texture's colour by its alpha)."""
    building = box_room_building(tmp_path)
    for path in sorted(tmp_path.glob("wall*.png")):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        cv2.imwrite(str(path), np.dstack([bgr, np.full(bgr.shape[:2], 128, np.uint8)]))
    with open(tmp_path / "b.pkl", "wb") as fh:
        pickle.dump(building, fh)
    h = 32
    params = render_params.RenderParams(height=h, samples=4, threads=2)
    cams = conventions.rig_positions(SCAN[None], params.baseline)[0]
    job = {"source": "test", "building_id": "box_room", "data_root": None, "camera_xyz": cams[:1].tolist(),
           "params": params.resolved(), "building_pickle": str(tmp_path / "b.pkl")}
    arrays, _ = worker.render_in_subprocess(job, timeout_s=300)
    fmin, fmax = footprint_faces(cams[0], h, half=1.0)
    img = arrays["color"][0].astype(int)
    for face in (0, 2, 4):  # the textured faces without a marker
        sel = (fmin == face) & (fmax == face)
        assert sel.sum() > 20
        err = np.abs(img[sel] - np.array(WALL_TEXEL[face])).max()
        assert err <= 1, (face, err)


@pytest.mark.blender
def test_no_temporary_files_left_and_deterministic(tmp_path, monkeypatch):
    import tempfile

    work = tmp_path / "tmp"
    work.mkdir()
    building = box_room_building(tmp_path)
    with open(tmp_path / "b.pkl", "wb") as fh:
        pickle.dump(building, fh)
    monkeypatch.setenv("TMPDIR", str(work))
    monkeypatch.setattr(tempfile, "tempdir", str(work))
    params = render_params.RenderParams(height=16, samples=4, threads=1)
    job = {"source": "test", "building_id": "box_room", "data_root": None, "camera_xyz": [SCAN.tolist()] * 2,
           "params": params.resolved(), "building_pickle": str(tmp_path / "b.pkl")}
    arrays, _ = worker.render_in_subprocess(job)
    assert arrays["depth"].shape == (2, 16, 32)
    assert list(work.iterdir()) == []
    for name, a in arrays.items():  # deterministic: the same camera twice gives the same arrays
        np.testing.assert_array_equal(a[0], a[1], err_msg=name)


@pytest.mark.blender
def test_adaptive_route_renders_same_geometry_and_near_colours(tmp_path):
    """The adaptive route at a small size: same shapes, the same pixel-centre depth and normals as
    the fixed route (sample 0 and the 1-sample render do not depend on the route), colour and
    labels close to the fixed route's, and a full coverage where the pixel sees one face."""
    building = box_room_building(tmp_path)
    with open(tmp_path / "b.pkl", "wb") as fh:
        pickle.dump(building, fh)
    cams = conventions.rig_positions(SCAN[None], 0.26)[:, :2]      # (1, 2, 3): centre and down
    out = {}
    for route in ("fixed", "adaptive"):
        params = render_params.RenderParams(height=32, samples=32, threads=1, sampling=route, adaptive_threshold=0.01,
                                adaptive_min_samples=8)
        job = {"source": "test", "building_id": "box_room", "data_root": None, "camera_xyz": cams.tolist(),
               "params": params.resolved(), "building_pickle": str(tmp_path / "b.pkl")}
        out[route], _ = worker.render_in_subprocess(job, timeout_s=300)
    fixed, fast = out["fixed"], out["adaptive"]
    for name in render_params.OUTPUT_NAMES:
        assert fast[name].shape == fixed[name].shape and fast[name].dtype == fixed[name].dtype, name
    np.testing.assert_array_equal(fast["depth"], fixed["depth"])
    np.testing.assert_array_equal(fast["normal"], fixed["normal"])
    diff = np.abs(fast["color"].astype(int) - fixed["color"].astype(int))
    assert np.median(diff) == 0 and diff.mean() < 2.0, diff.mean()
    assert (diff > 0).any()  # the route is applied: pixels that stopped early differ from the fixed route
    single = fixed["matte_coverage"][..., 0] == 1.0               # footprint inside one face
    assert single.mean() > 0.8
    np.testing.assert_array_equal(fast["matte_label"][..., 0][single], fixed["matte_label"][..., 0][single])
    np.testing.assert_allclose(fast["matte_coverage"][..., 0][single], 1.0, atol=1e-6)


# ----------------------------------------------------------------------------- analytic helpers


def surface_arrays(surfaces):
    """Truth surfaces -> arrays: origin, u, v, normal (S, 3); label (S,); color (S, 3); holes list."""
    return {
        "origin": np.array([s.origin for s in surfaces], float),
        "u": np.array([s.u for s in surfaces], float),
        "v": np.array([s.v for s in surfaces], float),
        "normal": np.array([s.normal for s in surfaces], float),
        "label": np.array([s.label_id for s in surfaces], np.int64),
        "color": np.array([s.color for s in surfaces], np.int64),
        "holes": [list(s.holes) for s in surfaces],
    }


def cast_surfaces(S, o, d):
    """Nearest truth rectangle along rays o + t d, d (N, 3) -> index (N,) (-1 = none), t (N,)."""
    n = len(d)
    best_t = np.full(n, np.inf)
    best = np.full(n, -1)
    for i in range(len(S["origin"])):
        nrm = S["normal"][i]
        den = d @ nrm
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((S["origin"][i] - o) @ nrm) / den
        p = o + t[:, None] * d - S["origin"][i]
        a = p @ S["u"][i] / (S["u"][i] @ S["u"][i])
        b = p @ S["v"][i] / (S["v"][i] @ S["v"][i])
        ok = np.isfinite(t) & (t > 1e-9) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        for a0, a1, b0, b1 in S["holes"][i]:
            ok &= ~((a > a0) & (a < a1) & (b > b0) & (b < b1))
        closer = ok & (t < best_t)
        best_t[closer] = t[closer]
        best[closer] = i
    return best, best_t


def _dirs(h, du=0.0, dv=0.0):
    w = 2 * h
    lon = 2 * np.pi * ((np.arange(w)[None, :] + 0.5 + du) / w - 0.5)
    lat = np.pi * (0.5 - (np.arange(h)[:, None] + 0.5 + dv) / h)
    return conventions.lon_lat_to_direction(lon, lat)


def analytic_view(S, o, h, half=0.55, s=7, eps=0.01):
    """Analytic truth of one camera: centre surface idx (H, W) and distance t (H, W); candidate
    surfaces of rays eps px around the centre (H, W, 5); footprint surface min/max and label min/max
    over an s x s grid of +-half px (H, W)."""
    w = 2 * h
    o = np.asarray(o, float)
    d0 = _dirs(h).reshape(-1, 3)
    idx0, t0 = cast_surfaces(S, o, d0)
    cand = [idx0]
    for du, dv in ((eps, 0), (-eps, 0), (0, eps), (0, -eps)):
        cand.append(cast_surfaces(S, o, _dirs(h, du, dv).reshape(-1, 3))[0])
    smin = np.full(h * w, 10**9)
    smax = np.full(h * w, -(10**9))
    lmin = np.full(h * w, 10**9)
    lmax = np.full(h * w, -(10**9))
    for dv in np.linspace(-half, half, s):
        for du in np.linspace(-half, half, s):
            i, _ = cast_surfaces(S, o, _dirs(h, du, dv).reshape(-1, 3))
            li = np.where(i >= 0, S["label"][np.maximum(i, 0)], -(10**6))
            smin, smax = np.minimum(smin, i), np.maximum(smax, i)
            lmin, lmax = np.minimum(lmin, li), np.maximum(lmax, li)
    r = lambda a: a.reshape(h, w, *a.shape[1:])  # noqa: E731
    return {"idx": r(idx0), "t": r(t0), "cand": r(np.stack(cand, -1)), "dirs": r(d0),
            "smin": r(smin), "smax": r(smax), "lmin": r(lmin), "lmax": r(lmax)}


def check_view_against_truth(S, o, arr, h, what, s=7):
    """Depth, normal, label and colour checks of one rendered camera against the truth surfaces.
    arr: {name: array of this camera}; s: footprint grid size. Returns the analytic view."""
    A = analytic_view(S, o, h, s=s)
    d = A["dirs"]
    cand = A["cand"]
    stable = np.all(cand == cand[..., :1], axis=-1)
    assert stable.mean() > 0.99, (what, stable.mean())
    # depth: at every pixel the distance along the pixel-centre ray to (the plane of) a surface the
    # centre ray hits; at stable pixels that of the one surface it hits
    depth = arr["depth"].astype(np.float64)
    rel = np.full(depth.shape + (cand.shape[-1],), np.inf)
    nerr = np.full(depth.shape + (cand.shape[-1],), np.inf)
    normal = arr["normal"].astype(np.float64)
    for k in range(cand.shape[-1]):
        c = cand[..., k]
        ci = np.maximum(c, 0)
        nrm = S["normal"][ci]
        den = np.sum(d * nrm, -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            tk = np.sum((S["origin"][ci] - o) * nrm, -1) / den
            rel[..., k] = np.where(c >= 0, np.abs(depth / tk - 1.0), np.where(depth == 0, 0.0, np.inf))
        oriented = np.where((den > 0)[..., None], -nrm, nrm)
        nerr[..., k] = np.where(c >= 0, np.abs(normal - oriented).max(-1), np.abs(normal).max(-1))
    assert rel[stable, 0].max() < 1e-4, (what, "depth", rel[stable, 0].max())
    assert rel.min(-1).max() < 1e-4, (what, "depth anywhere", rel.min(-1).max())
    assert nerr[stable, 0].max() < 1e-4, (what, "normal", nerr[stable, 0].max())
    assert nerr.min(-1).max() < 1e-4, (what, "normal anywhere", nerr.min(-1).max())
    hit = depth > 0
    np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=-1), 1.0, atol=1e-6)
    assert (np.sum(normal * d, -1)[hit] < 0).all()
    assert (normal[~hit] == 0).all()
    # labels exact where the footprint sees one label (and hits)
    one = (A["lmin"] == A["lmax"]) & (A["lmin"] > -(10**6))
    assert one.mean() > 0.8, (what, one.mean())
    lab, cov = arr["matte_label"], arr["matte_coverage"]
    np.testing.assert_array_equal(lab[one, 0], A["lmin"][one], err_msg=what)
    assert cov[one, 0].min() > 0.999, (what, cov[one, 0].min())
    assert (lab[one, 1:] == -1).all() and (cov[one, 1:] == 0).all()
    assert (cov.sum(-1) <= 1 + 1e-5).all() and (np.diff(cov, axis=-1) <= 1e-7).all()
    assert np.isin(lab[cov > 0], S["label"]).all()
    # colour: the texel value where the footprint sees one surface
    single = (A["smin"] == A["smax"]) & (A["smin"] >= 0)
    expect = S["color"][np.maximum(A["smin"], 0)]
    err = np.abs(arr["color"].astype(np.int64) - expect).max(-1)
    assert err[single].max() <= 1, (what, "colour", err[single].max())
    return A


class FakeCtx:
    """The parts of TaskContext the render wrapper uses."""

    def __init__(self, source, building_id, data_root, scan_xyz, params, views=None):
        self.source, self.building_id, self.data_root = source, building_id, data_root
        self.scan_xyz = np.asarray(scan_xyz, float)
        self.views = range(len(self.scan_xyz)) if views is None else views
        self.params = params
        self.all_params = {"render": params}
        self.dims = {"H": params.height, "W": params.width, "K": params.matte_ranks}
        self.written: dict[str, np.ndarray] = {}
        self.warnings: list[str] = []
        self.facts: dict = {}
        self.scan_names: list[str] = []
        self.input_fingerprint = None

    def record(self, key, value):
        self.facts[key] = value

    def write(self, name, data):
        self.written[name] = np.asarray(data)

    def warn(self, message, view=None, camera=None):
        self.warnings.append(message)


def render_through_adapter(source, name, root, params):
    """Write nothing; render building `name` of `source` under `root` through run(ctx)."""
    from v360.sources import scan_positions

    scans = scan_positions(source, name, str(root))
    ctx = FakeCtx(source, name, str(root), scans.xyz, params)
    render_stage.run(ctx)
    return ctx


# ----------------------------------------------------------------------------- Matterport3D path

MP3D_H = 128


@pytest.fixture(scope="module")
def mp3d_box(tmp_path_factory):
    from v360.sources import synthetic

    root = tmp_path_factory.mktemp("mp3d")
    truth = synthetic.generate("box_room", root)
    params = render_params.RenderParams(height=MP3D_H, samples=16, threads=2)
    ctx = render_through_adapter("matterport3d", "box_room", root, params)
    return truth, params, ctx


@pytest.mark.blender
def test_mp3d_box_room_golden(mp3d_box):
    truth, params, ctx = mp3d_box
    S = surface_arrays(truth.surfaces)
    np.testing.assert_allclose(ctx.scan_xyz, truth.scan_xyz)
    assert ctx.written["color"].shape == (len(truth.scan_xyz), 4, MP3D_H, 2 * MP3D_H, 3)
    assert ctx.written["matte_label"].shape == (len(truth.scan_xyz), 4, MP3D_H, 2 * MP3D_H, 6)
    assert ctx.warnings == []
    fact = ctx.facts["render"]
    assert fact["blender"].startswith("5.") and len(fact["camera_s"]) == 4 * len(truth.scan_xyz)
    assert all(abs(x) < 2e-3 for x in fact["centre_offset_px"])
    assert ctx.facts["render_device"] == {"requested": "cpu", "backend": "cpu", "ids": [], "names": []}
    cams = conventions.rig_positions(truth.scan_xyz, 0.26)
    for v in range(len(truth.scan_xyz)):
        for c in range(4):
            arr = {k: a[v, c] for k, a in ctx.written.items()}
            check_view_against_truth(S, cams[v, c], arr, MP3D_H, f"view {v} {conventions.CAMERAS[c]}")


@pytest.mark.blender
def test_mp3d_box_room_rig_placement(mp3d_box):
    truth, _, ctx = mp3d_box
    S = surface_arrays(truth.surfaces)
    scan = truth.scan_xyz[0]
    d = _dirs(MP3D_H).reshape(-1, 3)
    for c, name in enumerate(conventions.CAMERAS):
        depth = ctx.written["depth"][0, c].reshape(-1).astype(float)
        for c2 in range(4):
            _, t = cast_surfaces(S, scan + conventions.rig_offsets(0.26)[c2], d)
            err = np.abs(depth / t - 1).max()
            assert (err < 1e-4) == (c2 == c), (name, conventions.CAMERAS[c2], err)


@pytest.mark.blender
def test_mp3d_box_room_markers_not_mirrored(mp3d_box):
    truth, _, ctx = mp3d_box
    h, w = MP3D_H, 2 * MP3D_H
    img = ctx.written["color"][0, 0].astype(int)
    S = surface_arrays(truth.surfaces)
    idx, _ = cast_surfaces(S, truth.scan_xyz[0], _dirs(h).reshape(-1, 3))
    idx = idx.reshape(h, w)
    for key, col in (("+x", 3 * w / 4), ("+y", w / 2)):
        surf = next(i for i, s in enumerate(truth.surfaces) if s.name == f"marker_{key}")
        colour = np.array(truth.markers[key].color)
        seen = np.all(np.abs(img - colour) <= 1, -1)
        rows, cols = np.nonzero(seen)
        assert seen.sum() > 100, key
        assert abs(cols.mean() + 0.5 - col) < w / 16, (key, cols.mean())
        # the pixel looking exactly along the axis sees the marker
        assert seen[h // 2, int(col)] and seen[h // 2 - 1, int(col) - 1], key
        # and the marker pixels are where the analytic marker is (IoU)
        truth_mask = idx == surf
        iou = (seen & truth_mask).sum() / (seen | truth_mask).sum()
        assert iou > 0.9, (key, iou)


@pytest.mark.blender
def test_run_renders_only_its_shard(tmp_path):
    from v360.sources import synthetic

    truth = synthetic.generate("box_room", tmp_path)
    params = render_params.RenderParams(height=16, samples=1, threads=1)
    ctx = FakeCtx("matterport3d", "box_room", str(tmp_path), truth.scan_xyz, params, views=range(1, 2))
    render_stage.run(ctx)
    assert ctx.written["depth"].shape == (1, 4, 16, 32)
    S = surface_arrays(truth.surfaces)
    _, t = cast_surfaces(S, truth.scan_xyz[1] + conventions.rig_offsets(0.26)[2], _dirs(16).reshape(-1, 3))
    assert np.abs(ctx.written["depth"][0, 2].reshape(-1) / t - 1).max() < 1e-4


@pytest.mark.blender
def test_mp3d_vertex_colour_fallback(tmp_path):
    """Without the textured OBJ the adapter falls back to PLY vertex colours: colour comes from
    the colour attribute; depth, normals and labels are unchanged."""
    from v360.sources import synthetic

    truth = synthetic.generate("box_room", tmp_path)
    shutil.rmtree(tmp_path / "box_room" / "matterport_mesh")
    params = render_params.RenderParams(height=64, samples=4, threads=2)
    ctx = FakeCtx("matterport3d", "box_room", str(tmp_path), truth.scan_xyz[:1], params)
    render_stage.run(ctx)
    from v360.sources import load_building

    b = load_building("matterport3d", "box_room", str(tmp_path))
    assert b.mesh.color_source == "vertex_color"
    S = surface_arrays(truth.surfaces)
    cam = conventions.rig_positions(truth.scan_xyz[:1], 0.26)[0, 0]
    A = analytic_view(S, cam, 64)
    depth = ctx.written["depth"][0, 0].astype(float)
    stable = np.all(A["cand"] == A["cand"][..., :1], -1)
    assert np.abs(depth / A["t"] - 1)[stable].max() < 1e-4
    one = (A["lmin"] == A["lmax"])
    np.testing.assert_array_equal(ctx.written["matte_label"][0, 0][one, 0], A["lmin"][one])
    # colour: the interpolated PLY vertex colours; where all 3 vertices of the hit face share the
    # colour of its surface (the generator colours vertices per surface) it is that colour
    img = ctx.written["color"][0, 0].astype(int)
    vc = b.mesh.vertex_colors.astype(int)
    assert (img.reshape(-1, 3) > 0).all(axis=1).mean() > 0.99
    assert np.abs(img.reshape(-1, 3).mean(0) - vc.mean(0)).max() < 60


# ----------------------------------------------------------------------------- Stanford2D3D path

S2D_H = 64


@pytest.mark.blender
def test_s2d3d_office_golden(tmp_path):
    from v360.sources import synthetic

    truth = synthetic.generate("s2d3d_office", tmp_path)
    params = render_params.RenderParams(height=S2D_H, samples=16, threads=2)
    ctx = render_through_adapter("stanford2d3d", "s2d3d_office", tmp_path, params)
    np.testing.assert_allclose(ctx.scan_xyz, truth.scan_xyz)
    S = surface_arrays(truth.surfaces)
    cams = conventions.rig_positions(truth.scan_xyz, 0.26)
    assert ctx.written["depth"].shape == (len(truth.scan_xyz), 4, S2D_H, 2 * S2D_H)
    for v in range(len(truth.scan_xyz)):
        for c in range(4):
            arr = {k: a[v, c] for k, a in ctx.written.items()}
            check_view_against_truth(S, cams[v, c], arr, S2D_H, f"view {v} {conventions.CAMERAS[c]}", s=5)
    # the <UNK> box (UNLABELLED) is seen: label -1 with full coverage
    lab0, cov0 = ctx.written["matte_label"][..., 0], ctx.written["matte_coverage"][..., 0]
    assert ((lab0 == -1) & (cov0 > 0.999)).sum() > 10


# ----------------------------------------------------------------------------- failures


@pytest.mark.blender
def test_bad_texture_is_a_source_error(tmp_path):
    from v360.sources import synthetic
    from v360.sources.building import SourceError

    synthetic.generate("box_room", tmp_path)
    pngs = sorted((tmp_path / "box_room" / "matterport_mesh").rglob("*.png"))
    pngs[0].write_bytes(b"not a png")
    params = render_params.RenderParams(height=16, samples=1, threads=1)
    ctx = FakeCtx("matterport3d", "box_room", str(tmp_path), np.array([[0.9, 0.6, 1.6]]), params)
    with pytest.raises(SourceError, match=pngs[0].name):
        render_stage.run(ctx)
    assert ctx.written == {}


def test_subprocess_failure_carries_log_tail(tmp_path):
    params = render_params.RenderParams(height=16, samples=1)
    job = {"source": "test", "building_id": "nope", "data_root": None, "camera_xyz": [[0.0, 0.0, 0.0]],
           "params": params.resolved(), "building_pickle": str(tmp_path / "missing.pkl")}
    with pytest.raises(RuntimeError) as e:
        worker.render_in_subprocess(job)
    msg = str(e.value)
    assert "test/nope" in msg and "FileNotFoundError" in msg and "missing.pkl" in msg and "log tail" in msg
