"""Building lists and building inspection (scan positions, label space, input identity; no mesh)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from v360.errors import BuildingListError, ConfigError, SourceError
from v360.fileio import read_user_text
from v360.pipeline.state import state
from v360.pipeline.state.inputs import InputHashes, input_identity


@dataclass(frozen=True)
class BuildingEntry:
    source: str
    building_id: str
    line: int
    error: str | None = None  # a bad list line kept (--keep-going) to be reported as a failed building

    @property
    def name(self) -> str:
        if self.error is not None:
            return f"{self.source}{'/' if self.building_id else ''}{self.building_id} (line {self.line})"
        return f"{self.source}/{self.building_id}"


def known_sources(sources=None) -> tuple[str, ...]:
    """Source names: those of `sources` (a registry's source object) if it lists them, else v360.sources'."""
    names = getattr(sources, "SOURCES", None)
    if names is None:
        from v360.sources import SOURCES as names
    return tuple(names)


def read_building_list(path: str | Path, sources=None, keep_going: bool = False) -> list[BuildingEntry]:
    """Parse a building list: one `<source>/<building_id>` per line; blank lines and # comments ignored.
    sources: whose source names are allowed (see known_sources).

    Every building id is checked here (see building_id_problem). A bad line raises BuildingListError
    naming the file and line; with keep_going it becomes an entry whose `error` says so instead, and
    the run reports it as a failed building while the good ones build.
    """
    KNOWN_SOURCES = known_sources(sources)
    p = Path(path)
    text = read_user_text(p, "building list", BuildingListError, "save the list as UTF-8")
    entries: list[BuildingEntry] = []
    seen: dict[str, int] = {}
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        source, slash, bid = line.partition("/")
        problem = None
        if not slash or not bid or any(c.isspace() for c in line):
            problem = f"{line!r} is not <source>/<building_id>"
        elif source not in KNOWN_SOURCES:
            problem = f"unknown source {source!r} (known: {', '.join(KNOWN_SOURCES)})"
        elif (why := building_id_problem(bid)) is not None:
            problem = f"building id {bid!r} {why}"
        elif line in seen:
            problem = f"{line} is a duplicate of line {seen[line]}"
        if problem is not None:
            msg = f"building list {p}, line {no}: {problem}"
            if not keep_going:
                raise BuildingListError(msg)
            entries.append(BuildingEntry(source, bid, no, error=msg))
            continue
        seen[line] = no
        entries.append(BuildingEntry(source, bid, no))
    if not any(e.error is None for e in entries):
        if entries:  # every line is bad: nothing to build
            raise BuildingListError("; ".join(e.error for e in entries[:5]) +
                                    (f" (+{len(entries) - 5} more)" if len(entries) > 5 else ""))
        raise BuildingListError(f"building list {p}: lists no buildings")
    return entries


# Names a building id segment may not take: zarr's own metadata files and v360's state folder.
RESERVED_NAMES = frozenset({"zarr.json", ".zgroup", ".zarray", ".zattrs", ".zmetadata", state.STATE_DIR})
_SAFE_FIRST = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")
_SAFE = _SAFE_FIRST | {"."}


def building_id_problem(building_id: str) -> str | None:
    """Why `building_id` cannot name a zarr group path, or None. Segments (split at "/") must be
    non-empty, not `.`/`..`, not reserved (RESERVED_NAMES, or starting with `__`, which zarr reserves),
    and use only ASCII letters, digits, `_`, `-` and `.` (not first)."""
    if building_id.endswith("/"):
        return "ends with '/'"
    for seg in building_id.split("/"):
        if seg in (".", ".."):
            return f"has a {seg!r} path segment"
        if seg == "":
            return "has an empty path segment ('//' or a leading '/')"
        if seg in RESERVED_NAMES or seg.startswith("__"):
            return f"uses the reserved name {seg!r}"
        if seg[0] == ".":
            return f"has a segment {seg!r} that starts with '.'"
        bad = sorted({c for c in seg if c not in _SAFE})
        if bad:
            return (f"has characters that are not safe in zarr paths ({' '.join(repr(c) for c in bad)}); "
                    "use ASCII letters, digits, '_', '-' and '.' (not first)")
    return None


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
    fingerprint: dict | None = None  # input files' content hashes (enters the keys of source stages)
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
                      sources=None, hashes: InputHashes | None = None) -> list[BuildingInfo]:
    """Read each building's scan positions (cheap; no mesh), fingerprint its input files
    (inputs.input_identity; hashes: the store's hash cache) and cut its views into shards.

    sources: object with scan_positions, label_space and (optional) input_paths / input_fingerprint;
    default v360.sources.
    """
    if sources is None:
        from v360 import sources
    scan_positions, label_space = sources.scan_positions, sources.label_space
    colour = getattr(sources, "color_source", None)
    out = []
    for e in entries:
        info = BuildingInfo(entry=e, data_root=data_roots.get(e.source))
        if e.error is not None:  # a bad list line (kept by --keep-going): fails as a building
            info.error = e.error
            out.append(info)
            continue
        try:
            scans = scan_positions(e.source, e.building_id, info.data_root)
            info.scan_names = list(scans.names)
            info.scan_xyz = np.asarray(scans.xyz, dtype=np.float64).reshape(-1, 3)
            if len(info.scan_names) == 0:
                raise ValueError("has no scan positions")
            info.label_space = label_space(e.source, e.building_id)
            info.fingerprint = input_identity(sources, e.source, e.building_id, info.data_root, hashes)
            info.color_source = colour(e.source, e.building_id, info.data_root) if colour else None
        except Exception as ex:  # noqa: BLE001 - reported per building, the run decides what to do
            msg = str(ex).removeprefix(f"{e.name}: ")
            info.error = msg if isinstance(ex, (OSError, ValueError, SourceError)) else f"{type(ex).__name__}: {msg}"
            out.append(info)
            continue
        n = len(info.scan_names)
        info.shards = state.shard_views(n, views_per_shard)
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
        if source in roots:
            raise ConfigError(f"--data-root given twice for {source}: {source}={roots[source]} and {item}; "
                              "give one")
        roots[source] = path
    return roots
