"""Building lists and building inspection (scan positions, label space, input identity; no mesh)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from v360.errors import BuildingListError, ConfigError, SourceError

from . import state


@dataclass(frozen=True)
class BuildingEntry:
    source: str
    building_id: str
    line: int

    @property
    def name(self) -> str:
        return f"{self.source}/{self.building_id}"


def known_sources(sources=None) -> tuple[str, ...]:
    """Source names: those of `sources` (a registry's source object) if it lists them, else v360.sources'."""
    names = getattr(sources, "SOURCES", None)
    if names is None:
        from v360.sources import SOURCES as names
    return tuple(names)


def read_building_list(path: str | Path, sources=None) -> list[BuildingEntry]:
    """Parse a building list: one `<source>/<building_id>` per line; blank lines and # comments ignored.
    sources: whose source names are allowed (see known_sources)."""
    KNOWN_SOURCES = known_sources(sources)
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BuildingListError(f"building list {p}: not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BuildingListError(f"building list {p}: cannot be read ({e})") from None
    entries: list[BuildingEntry] = []
    seen: dict[str, int] = {}
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        source, slash, bid = line.partition("/")
        if not slash or not bid or any(c.isspace() for c in line) or bid.startswith("/") or ".." in bid.split("/"):
            raise BuildingListError(f"building list {p}, line {no}: {line!r} is not <source>/<building_id>")
        if source not in KNOWN_SOURCES:
            raise BuildingListError(f"building list {p}, line {no}: unknown source {source!r} "
                                    f"(known: {', '.join(KNOWN_SOURCES)})")
        if line in seen:
            raise BuildingListError(f"building list {p}, line {no}: {line} is a duplicate of line {seen[line]}")
        seen[line] = no
        entries.append(BuildingEntry(source, bid, no))
    if not entries:
        raise BuildingListError(f"building list {p}: lists no buildings")
    return entries


@dataclass
class BuildingInfo:
    """A building as planned: its scan positions and shards, or the error that stops it."""

    entry: BuildingEntry
    data_root: str | None
    scan_names: list[str] = field(default_factory=list)
    scan_xyz: np.ndarray | None = None
    label_space: str | None = None
    error: str | None = None
    shards: list[range] = field(default_factory=list)
    fingerprint: dict | None = None  # input files' names and sizes (enters the keys of source stages)
    color_source: str | None = None  # "texture" or "vertex_color" (Matterport3D without textured mesh)

    @property
    def source(self) -> str:
        return self.entry.source

    @property
    def building_id(self) -> str:
        return self.entry.building_id

    @property
    def name(self) -> str:
        return self.entry.name


def inspect_buildings(entries: list[BuildingEntry], data_roots: dict[str, str], views_per_shard: int,
                      sources=None) -> list[BuildingInfo]:
    """Read each building's scan positions (cheap; no mesh) and cut its views into shards.

    sources: object with scan_positions, label_space and (optional) input_fingerprint; default v360.sources.
    """
    if sources is None:
        from v360 import sources
    scan_positions, label_space = sources.scan_positions, sources.label_space
    colour = getattr(sources, "color_source", None)
    out = []
    for e in entries:
        info = BuildingInfo(entry=e, data_root=data_roots.get(e.source))
        try:
            scans = scan_positions(e.source, e.building_id, info.data_root)
            info.scan_names = list(scans.names)
            info.scan_xyz = np.asarray(scans.xyz, dtype=np.float64).reshape(-1, 3)
            if len(info.scan_names) == 0:
                raise ValueError("has no scan positions")
            info.label_space = label_space(e.source, e.building_id)
            info.fingerprint = state.input_identity(sources, e.source, e.building_id, info.data_root)
            info.color_source = colour(e.source, e.building_id, info.data_root) if colour else None
        except Exception as ex:  # noqa: BLE001 - reported per building, the run decides what to do
            msg = str(ex).removeprefix(f"{e.name}: ")
            info.error = msg if isinstance(ex, (OSError, ValueError, SourceError)) else f"{type(ex).__name__}: {msg}"
            out.append(info)
            continue
        n = len(info.scan_names)
        info.shards = [range(a, min(a + views_per_shard, n)) for a in range(0, n, views_per_shard)]
        out.append(info)
    return out


def parse_data_roots(items: list[str], sources=None) -> dict[str, str]:
    """['matterport3d=/data/mp3d', ...] -> {source: dir}; errors name the offending item."""
    KNOWN_SOURCES = known_sources(sources)
    roots: dict[str, str] = {}
    for item in items:
        source, eq, path = item.partition("=")
        if not eq or not path:
            raise ConfigError(f"--data-root {item!r}: expected SOURCE=DIR")
        if source not in KNOWN_SOURCES:
            raise ConfigError(f"--data-root {item!r}: unknown source {source!r} (known: {', '.join(KNOWN_SOURCES)})")
        roots[source] = path
    return roots
