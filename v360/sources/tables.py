"""Label tables read from the installed `v360.manifests` package (never from ../shared)."""
from __future__ import annotations

import functools
from importlib import resources

from v360.labels.tables import read_tsv


def _read_tsv(name: str) -> list[dict[str, str]]:
    """The rows of a manifest table, read strictly (v360.labels.read_tsv: errors name file and line)."""
    text = (resources.files("v360.manifests") / name).read_text(encoding="utf-8")
    return [r.values for r in read_tsv(text, name, ())]


@functools.lru_cache(maxsize=None)
def mp3d_categories() -> dict[int, dict[str, str]]:
    """Matterport3D category_mapping.tsv rows keyed by the 1-based `index` column (not row position)."""
    return {int(r["index"]): r for r in _read_tsv("mp3d_category_mapping.tsv")}


@functools.lru_cache(maxsize=None)
def mp3d_category_index_by_raw() -> dict[str, int]:
    """raw_category name -> `index` (first occurrence)."""
    out: dict[str, int] = {}
    for idx, r in sorted(mp3d_categories().items()):
        out.setdefault(r["raw_category"], idx)
    return out


@functools.lru_cache(maxsize=None)
def s2d3d_classes() -> dict[str, int]:
    """Stanford2D3D class name -> id, from manifests/s2d3d_classes.tsv (0 = <UNK>, 1..13 the classes)."""
    return {r["name"]: int(r["id"]) for r in _read_tsv("s2d3d_classes.tsv")}
