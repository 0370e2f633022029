"""Every error v360 raises on purpose: one root, `V360Error`, and one class per kind of problem.

Each class also subclasses the stdlib error that fits, so callers may catch either. The CLI catches
the root and prints the message (which names the file, key or location and what is wrong); the
exit status is the class's `exit_code`. Across a process boundary (the Blender worker) an error
travels as data, `to_record` / `from_record`, never as a pickled object or a bare type name.
"""
from __future__ import annotations


class V360Error(Exception):
    """Root of every v360 error."""

    exit_code = 1  # the CLI's exit status when this error stops a run


class ConfigError(V360Error, ValueError):
    """A configuration value or command-line option is invalid; the message names the key (e.g. `crf.sxy`)."""

    exit_code = 2


class BuildingListError(V360Error, ValueError):
    """The building list is unreadable or malformed; the message names the file and line."""

    exit_code = 2


class StoreError(V360Error, OSError):
    """The output store cannot be used (missing, foreign, other schema, not writable); names the location."""

    exit_code = 2


class OwnershipError(StoreError):
    """A location exists and is not v360's own (a foreign zarr store, a directory or report folder
    with files v360 did not write, a file); the message names it and what was found there."""

    exit_code = 2


class StoreLockedError(StoreError):
    """Another v360 run holds the store's build lock; the message names the holder (host, pid, start)."""

    exit_code = 2


class ReaderError(V360Error, LookupError):
    """The store cannot be read as a v360 store, or a requested item does not exist."""


class DamagedDataError(ReaderError):
    """Stored data is damaged: a chunk fails its checksum or cannot be decoded, or a shard or
    zarr.json that a done task wrote is missing or changed; the message names the array, the
    building, the view and the shard file. `v360-build --verify` finds these; a build repairs them."""


class StoreLinkError(DamagedDataError):
    """A folder or file inside a local store (a building, array or `_v360` folder, a shard, a marker)
    is a symbolic link: damage, which v360 never reads, writes or deletes through; the message names
    the link and its target. The user moves the data into the store in its place and runs again."""

    exit_code = 2


class SourceError(V360Error, ValueError):
    """A building's input files are missing or malformed; the message names the file and the problem."""


class LabelTableError(V360Error, ValueError):
    """A label table is malformed; the message names the file and line."""


class RenderError(V360Error, RuntimeError):
    """The Blender render subprocess failed or timed out (the message holds its log tail)."""


class TaskError(V360Error, RuntimeError):
    """A task cannot run (e.g. its upstream task is not done with the expected key)."""


class ExportError(V360Error):
    """The export cannot go on (bad store, refused folder, unsupported store); the message names the path."""


class CornerError(V360Error, ValueError):
    """The view's walls cannot be turned into corners (not Manhattan, or too little valid boundary)."""


_BY_NAME = {c.__name__: c for c in (V360Error, ConfigError, BuildingListError, StoreError, OwnershipError,
                                    StoreLockedError, ReaderError, DamagedDataError, StoreLinkError, SourceError,
                                    LabelTableError, RenderError, TaskError)}


def to_record(e: BaseException) -> dict:
    """A JSON-able record of an error: {"kind": v360 class name or None, "type": its type, "message"}."""
    kind = next((c.__name__ for c in type(e).__mro__ if c.__name__ in _BY_NAME and c in _BY_NAME.values()), None)
    return {"kind": kind, "type": type(e).__name__, "message": str(e)}


def from_record(record: dict, default: type[V360Error] = V360Error) -> V360Error:
    """The error a record describes: its v360 class where it was one, else `default` naming the type."""
    cls = _BY_NAME.get(record.get("kind") or "")
    if cls is not None:
        return cls(record.get("message", ""))
    t = record.get("type")
    return default(f"{t}: {record.get('message', '')}" if t else record.get("message", ""))
