"""The shipped building lists and splits are consistent and parse through the real list reader."""
import importlib.resources

from v360.pipeline.plan import read_building_list

M = importlib.resources.files("v360.manifests")


def _ids(name):
    return [l.strip() for l in (M / name).read_text().splitlines() if l.strip()]


def test_mp3d_lists_and_splits_agree():
    entries = read_building_list(M / "mp3d_all.txt")
    ids = [e.building_id for e in entries]
    assert len(ids) == 90 == len(set(ids)) and {e.source for e in entries} == {"matterport3d"}
    splits = [set(_ids(f"mp3d_scenes_{s}.txt")) for s in ("train", "val", "test")]
    assert [len(s) for s in splits] == [61, 11, 18]
    assert set().union(*splits) == set(ids) and sum(map(len, splits)) == 90


def test_s2d3d_and_demo_lists_parse():
    areas = [e.building_id for e in read_building_list(M / "s2d3d_areas.txt")]
    assert areas == ["area_1", "area_2", "area_3", "area_4", "area_5a", "area_5b", "area_6"]
    demo = [e.name for e in read_building_list(M / "demo.txt")]
    assert "synthetic/box_room" in demo and all(n.startswith("synthetic/") for n in demo)
