"""Shard objects read whole, checked against the marker that vouches for them, then decoded.

Every read of a shard (a stage's `ctx.read` through Store.read_region, the report, the reader and so
the export) fetches the whole object, checks its bytes against the record its writer's marker keeps
(`check_vouched`: size, then crc32c; apart from decoding, so any decoder may follow: the whole shard,
or only the chunks a sample needs), and only then decodes them.
"""
from __future__ import annotations

from v360.errors import V360Error
from v360.pipeline.io.shards import ShardFormat, content_crc32c
from v360.pipeline.state.marker import ShardRecord, shard_mismatch


class ShardMismatchError(V360Error, ValueError):
    """A shard object's bytes are not the object its task's marker records (size or digest)."""


def check_vouched(data: bytes | None, rel: str, name: str, marker, fmt: ShardFormat | None) -> bytes | None:
    """`data` (the bytes read of shard object `rel` of array `name`, of shard format `fmt`; None: no
    object) if they are the object `marker` records there, else ShardMismatchError saying what differs."""
    rec = marker.shard_record(name, rel)
    if rec is None:
        return data  # the marker records no shard objects of this array (a store older than issue 16)
    if isinstance(rec, str):
        raise ShardMismatchError(rec)
    why = shard_mismatch(data, rec, lambda b: content_crc32c(b, fmt))
    if why:
        raise ShardMismatchError(f"the shard object {why}")
    return data


class LastShards:
    """The reader's checked shard objects: the last one of each array, for the next sample (in store
    order the next view's cameras are in it), keyed by what vouches for it: the marker's record of the
    object (a rewrite records another), else the file's signature (local stores; fsspec: never kept).
    Whole objects, not byte ranges: a file read is cheap beside a decode, and a whole object can be
    checked as one; the caller decodes only the inner chunks it needs (shards.read_selection)."""

    def __init__(self, files):
        self.files = files
        self._formats: dict = {}  # (building, array) -> its ShardFormat (None: read through zarr)
        self._shards: dict = {}  # array -> ((building, shard path, token), the object's checked bytes)

    def checked(self, building: str, name: str, rel: str, array, vouched) -> tuple[ShardFormat, bytes | None] | None:
        """(format, bytes) of shard object `rel` of `array` (bytes None: not stored, all fill value), its
        bytes checked against `vouched` (a marker, or None: unchecked); None for an array of another codec
        chain (zarr decodes it)."""
        if (building, name) not in self._formats:
            self._formats[(building, name)] = ShardFormat.of(array)
        fmt = self._formats[(building, name)]
        if fmt is None:
            return None
        rec = vouched.shard_record(name, rel) if vouched is not None else None
        token = ("record", rec) if isinstance(rec, ShardRecord) else ("file", self.files.signature(rel))
        hit = self._shards.get(name)
        if hit is not None and hit[0] == (building, rel, token) and token[1] is not None:
            return fmt, hit[1]
        data = self.files.read_bytes(rel)
        if vouched is not None:
            check_vouched(data, rel, name, vouched, fmt)
        self._shards[name] = ((building, rel, token), data)
        return fmt, data

    def forget(self, building: str) -> None:
        self._shards = {k: v for k, v in self._shards.items() if v[0][0] != building}
