"""Dataset splits of the buildings (the reader's `split_of`; the report shows them)."""
from __future__ import annotations

import functools
import importlib.resources
import re

SPLITS = ("train", "val", "test", "demo", "unknown")
# Stanford2D3D fold 1 (the standard one): areas 1, 2, 3, 4, 6 train; area 5 (5a + 5b) test.
S2D3D_FOLD1_TRAIN = ("1", "2", "3", "4", "6")
S2D3D_FOLD1_TEST = ("5", "5a", "5b")


@functools.lru_cache(maxsize=1)
def _mp3d_splits() -> dict[str, str]:
    out = {}
    for split in ("train", "val", "test"):
        try:
            text = (importlib.resources.files("v360.manifests") / f"mp3d_scenes_{split}.txt").read_text(encoding="utf-8")
        except (FileNotFoundError, OSError):
            continue
        for line in text.splitlines():
            name = line.split("#", 1)[0].strip()
            if name:
                out[name] = split
    return out


def split_of(source: str, building_id: str) -> str:
    """The split of a building: Matterport3D official scene splits (train / val / test),
    Stanford2D3D fold 1 (areas 1-4, 6 train; 5a, 5b test), synthetic -> "demo"; else "unknown"."""
    if source == "synthetic":
        return "demo"
    if source == "matterport3d":
        return _mp3d_splits().get(building_id, "unknown")
    if source == "stanford2d3d":
        m = re.fullmatch(r"area_?(\d[ab]?)", building_id.strip().lower())
        if m:
            if m.group(1) in S2D3D_FOLD1_TRAIN:
                return "train"
            if m.group(1) in S2D3D_FOLD1_TEST:
                return "test"
    return "unknown"
