"""The scanner simulator (v360/sources/synthetic/scanner.py, issue 25) at a coarse, fast setting:
its fused rooms are read back by the Matterport3D adapter, lie on the clean room's surfaces,
take labels and colours from the nearest clean surface, are deterministic and cached, and bad
parameters are refused. (tests/test_fused_golden.py renders the full-size fused rooms.)"""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from v360.errors import SourceError
from v360.sources import load_building
from v360.sources.synthetic import scanner

FAST = scanner.ScannerParams(width=96, height=72, focal_px=75.0, voxel_m=0.04, trunc_voxels=2.0, cluster_m=0.0,
                             survey_per_room=1, label_sample_m=0.02)


def _rect_distance(p, s):
    """Distance of points p (N, 3) to a clean rectangle; inf over its holes (an inset's surface is
    there instead)."""
    q = p - s.origin
    a0, b0 = q @ s.u / (s.u @ s.u), q @ s.v / (s.v @ s.v)
    a, b = np.clip(a0, 0, 1), np.clip(b0, 0, 1)
    d = np.linalg.norm(q - a[:, None] * s.u - b[:, None] * s.v, axis=1)
    for h0, h1, k0, k1 in s.holes:
        d[(a0 > h0) & (a0 < h1) & (b0 > k0) & (b0 < k1)] = np.inf
    return d


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("fused")
    fr = scanner.ensure_fused("box_room", root, FAST)
    return fr, load_building("matterport3d", fr.building_id, fr.data_root)


def test_fused_room_reads_back_on_the_clean_surfaces(fused):
    fr, b = fused
    m, truth = b.mesh, fr.truth
    assert b.warnings == [] and len(m.faces) == fr.stats["faces"] and b.scans.names == truth.scan_names
    np.testing.assert_allclose(b.scans.xyz, truth.scan_xyz, atol=1e-6)
    # a reconstruction, not the clean triangles: many more faces, none exactly on a clean vertex grid
    assert len(m.faces) > 20 * truth.n_faces
    centroid = m.vertices[m.faces].mean(axis=1)
    dist = np.stack([_rect_distance(centroid, s) for s in truth.surfaces], 1)
    nearest = dist.argmin(1)
    assert np.quantile(dist.min(1), 0.95) < 0.02  # within the noise and the fillets
    # labels and colours: those of the nearest clean surface (the transfer samples the surfaces
    # every label_sample_m, so faces at a corner may go either way)
    want = np.array([s.label_id for s in truth.surfaces])[nearest]
    assert (m.face_label == want).mean() > 0.97
    colour = {i: tuple(int(c) for c in cv2.imread(mat.texture)[0, 0, ::-1]) for i, mat in enumerate(m.materials)}
    got = np.array([colour[int(k)] for k in m.face_material])
    assert (got == np.array([s.color for s in truth.surfaces])[nearest]).all(1).mean() > 0.97
    st = fr.stats
    assert st["returns"] + st["grazing"] + st["dropped"] + st["out_of_range"] <= st["rays"]
    assert 0.02 < st["dropped"] / st["returns"] < 0.04  # 3 % dropouts
    assert st["positions"] == len(truth.scan_xyz) + FAST.survey_per_room  # (grazing: test_fused_golden)


def test_deterministic_and_cached(fused, tmp_path, monkeypatch):
    fr, _ = fused
    again = scanner.write_fused("box_room", tmp_path, FAST)
    ply = "house_segmentations/fused_box_room.ply"
    assert (tmp_path / again.building_id / ply).read_bytes() == (fr.data_root / fr.building_id / ply).read_bytes()

    def refuse(*a, **k):
        raise AssertionError("fused again")
    monkeypatch.setattr(scanner, "fuse_scene", refuse)
    hit = scanner.ensure_fused("box_room", fr.data_root.parent, FAST)
    assert hit.data_root == fr.data_root and hit.stats == fr.stats
    other = dataclasses.replace(FAST, seed=1)
    assert other.key() != FAST.key()
    with pytest.raises(AssertionError, match="fused again"):
        scanner.ensure_fused("box_room", fr.data_root.parent, other)


def test_a_room_fused_from_other_geometry_is_refused(fused, monkeypatch):
    """The stamp records the clean room's digest: when the room's geometry changes (no generator
    version bump), the cached fused room is refused with its folder named, not served stale."""
    fr, _ = fused
    stamp = json.loads((fr.data_root / fr.building_id / scanner.STAMP).read_text())
    assert stamp["scene_digest"] == scanner.scene_digest(scanner.build_scene("box_room")[0])
    monkeypatch.setattr(scanner, "scene_digest", lambda sc: "0" * 16)
    with pytest.raises(SourceError, match="fused_box_room: fused from another version of room 'box_room'"):
        scanner.ensure_fused("box_room", fr.data_root.parent, FAST)


def test_bad_parameters_and_rooms_are_refused(tmp_path):
    with pytest.raises(ValueError, match="voxel_m"):
        scanner.ScannerParams(voxel_m=0.5)
    with pytest.raises(ValueError, match="range_m"):
        scanner.ScannerParams(range_m=(6.0, 0.3))
    with pytest.raises(SourceError, match="unknown synthetic room 'nope'"):
        scanner.ensure_fused("nope", tmp_path, FAST)
    (tmp_path / FAST.key() / "fused_box_room").mkdir(parents=True)
    with pytest.raises(SourceError, match="not written by v360's scanner"):
        scanner.ensure_fused("box_room", tmp_path, FAST)


def test_bedroom_is_written_as_its_truth(tmp_path):
    """The furnished bedroom (the clean twin of a fused room) reads back through the Matterport3D
    adapter face by face on its truth surfaces, with their labels (bed, wardrobe, table, sofa, ...)."""
    from v360.sources import synthetic

    truth = synthetic.generate("bedroom", tmp_path)
    b = load_building("matterport3d", "bedroom", tmp_path)
    assert b.warnings == [] and np.array_equal(b.mesh.face_label, truth.face_label)
    assert {"bed", "wardrobe", "table", "sofa", "nightstand", "picture"} <= set(truth.category_index)
    centroid = b.mesh.vertices[b.mesh.faces].mean(axis=1)
    S = truth.surfaces
    k = truth.face_surface
    origin, normal = np.array([s.origin for s in S])[k], np.array([s.normal for s in S])[k]
    assert np.abs(np.sum((centroid - origin) * normal, axis=1)).max() < 1e-5
