"""Whole shards of v360's arrays encoded and decoded in one call, without zarr's per-chunk pipeline.

Why: every v360 array is chunked per (view, camera), so a 4-view shard is 16 chunks (4 for a
per-view array). zarr encodes each chunk through its asyncio pipeline with a thread hop per codec,
which costs 1-2 ms a chunk whatever its size; at the rehearsal's 16x32 panoramas that was most of
every post-render task. A task always reads and writes whole shards (one task owns a shard), so the
store encodes and decodes them here, in numpy, in the exact format zarr writes and reads:

- the sharding codec (`sharding_indexed`), index at the end: per inner chunk, C order over the
  shard's chunk grid, (offset, nbytes) as little-endian uint64, then the index's crc32c;
  (2**64-1, 2**64-1) marks a chunk that is not stored (all fill value);
- each stored chunk: its elements in C order, little endian (`bytes`), then `zstd`, then `crc32c`
  (4 bytes, little endian, of the compressed bytes); chunks are laid out in zarr's Morton order;
- a chunk equal to the fill value is not stored (zarr's write_empty_chunks=False, with its
  comparison: NaN equals NaN, a 0.0 fill compares bit patterns), and a shard with no stored chunk
  is no object at all.

Reads need not decode a whole shard: `decode_chunks` / `read_selection` decode only the inner chunks
asked for (the reader's one camera of one view: 1 of a 4-view shard's 16 chunks), from the whole
object's bytes (fetched whole: a read is cheap, decoding is not, and the whole object can be checked).

`ShardFormat.of(array)` accepts only that codec chain (what `Store.ensure_array` creates); any other
array (a store made by an older v360, a foreign codec) returns None and goes through zarr. Tests
check both directions against zarr itself (tests/test_shards.py). No paths or IO here.
"""
from __future__ import annotations

import itertools
import struct
from dataclasses import dataclass
from functools import lru_cache

import google_crc32c
import numpy as np
from numcodecs.zstd import Zstd

from v360.errors import V360Error

EMPTY = 2**64 - 1  # the shard index's offset and length of a chunk that is not stored


class ShardDecodeError(V360Error, ValueError):
    """A shard object that does not decode: checksum, index, zstd or length."""


@dataclass(frozen=True)
class ShardFormat:
    """How one array's shards are laid out and encoded (from its zarr metadata)."""

    dtype: np.dtype  # little endian
    fill: object
    shape: tuple  # the array's shape
    shard_shape: tuple
    chunk_shape: tuple
    zstd_level: int
    zstd_checksum: bool

    @staticmethod
    def of(array) -> "ShardFormat | None":
        """The format of a zarr array if it is exactly the chain this module writes, else None."""
        from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec
        from zarr.codecs.sharding import ShardingCodecIndexLocation

        meta = array.metadata
        codecs = tuple(getattr(meta, "codecs", ()))
        if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec):
            return None
        sc = codecs[0]
        inner, index = tuple(sc.codecs), tuple(sc.index_codecs)
        dtype = np.dtype(array.dtype)
        if (len(inner) != 3 or not isinstance(inner[0], BytesCodec) or not isinstance(inner[1], ZstdCodec)
                or not isinstance(inner[2], Crc32cCodec) or len(index) != 2
                or not isinstance(index[0], BytesCodec) or not isinstance(index[1], Crc32cCodec)
                or sc.index_location != ShardingCodecIndexLocation.end
                or dtype.kind not in "biuf"):
            return None
        for bc in (inner[0], index[0]):
            if bc.endian is not None and bc.endian.value != "little":
                return None
        shard_shape, chunk_shape = tuple(array.shards), tuple(sc.chunk_shape)
        if (len(shard_shape) != len(chunk_shape) or any(s % c for s, c in zip(shard_shape, chunk_shape))
                or tuple(array.shape[1:]) != shard_shape[1:]):
            return None  # the store shards along views only
        return ShardFormat(dtype.newbyteorder("<"), array.fill_value, tuple(array.shape), shard_shape,
                           chunk_shape, int(inner[1].level), bool(inner[1].checksum))

    @property
    def grid(self) -> tuple:
        """Chunks per shard, per axis."""
        return tuple(s // c for s, c in zip(self.shard_shape, self.chunk_shape))

    def views_in(self, shard: int) -> int:
        """How many views of the array the shard `shard` holds (the last one may hold fewer)."""
        per = self.shard_shape[0]
        return max(0, min(per, self.shape[0] - shard * per))


@lru_cache(maxsize=64)
def _morton(grid: tuple) -> tuple:
    """The order zarr lays chunks out in a shard (zarr.core.indexing.morton_order_iter); any order
    decodes (the index gives every offset), this one makes the objects byte-identical to zarr's."""
    try:
        from zarr.core.indexing import morton_order_iter

        return tuple(morton_order_iter(grid))
    except ImportError:  # pragma: no cover - a zarr without it: C order, still valid
        return tuple(itertools.product(*(range(n) for n in grid)))


@lru_cache(maxsize=8)
def _zstd(level: int, checksum: bool) -> Zstd:
    return Zstd(level=level, checksum=checksum)


def _crc(data) -> bytes:
    return struct.pack("<I", google_crc32c.value(data))


def _is_fill(chunk: np.ndarray, fill) -> bool:
    """zarr's test for a chunk it does not store (NDBuffer.all_equal)."""
    if chunk.dtype.kind == "f" and fill == 0.0:  # +0.0 only: bit patterns
        void = f"V{chunk.dtype.itemsize}"
        return bool(np.array_equal(chunk.view(void), np.zeros_like(chunk).view(void)))
    return bool(np.array_equal(chunk, np.full_like(chunk, fill), equal_nan=chunk.dtype.kind == "f"))


def encode_shard(fmt: ShardFormat, region: np.ndarray) -> bytes | None:
    """The object of one shard holding `region` (its views: fmt.shard_shape, or fewer views for the
    last shard), None when every chunk is the fill value (zarr then stores no object)."""
    region = np.ascontiguousarray(region, dtype=fmt.dtype)
    if region.shape[1:] != fmt.shard_shape[1:] or not 0 < region.shape[0] <= fmt.shard_shape[0]:
        raise ValueError(f"shard region of shape {region.shape} does not fit shards of {fmt.shard_shape}")
    grid, zstd = fmt.grid, _zstd(fmt.zstd_level, fmt.zstd_checksum)
    index = np.full(grid + (2,), EMPTY, dtype="<u8")
    parts, offset = [], 0
    for coords in _morton(grid):
        lo = [g * c for g, c in zip(coords, fmt.chunk_shape)]
        if lo[0] >= region.shape[0]:
            continue  # beyond the array's last view: never stored
        chunk = region[tuple(slice(a, a + c) for a, c in zip(lo, fmt.chunk_shape))]
        if _is_fill(chunk, fmt.fill):
            continue
        body = zstd.encode(np.ascontiguousarray(chunk))
        body = bytes(body) + _crc(body)
        index[coords] = (offset, len(body))
        parts.append(body)
        offset += len(body)
    if not parts:
        return None
    raw = index.tobytes()
    return b"".join(parts) + raw + _crc(raw)


def _index(fmt: ShardFormat, data: bytes) -> np.ndarray:
    """The shard index of an object, its crc32c checked: (offset, nbytes) per chunk, shape grid + (2,)."""
    n_index = int(np.prod(fmt.grid)) * 16 + 4
    if len(data) < n_index:
        raise ShardDecodeError(f"shard object of {len(data)} bytes is shorter than its index ({n_index} bytes)")
    raw, crc = data[-n_index:-4], data[-4:]
    if _crc(raw) != crc:
        raise ShardDecodeError("shard index checksum does not match")
    return np.frombuffer(raw, dtype="<u8").reshape(fmt.grid + (2,))


def _chunk(fmt: ShardFormat, data: bytes, index: np.ndarray, coords: tuple) -> np.ndarray | None:
    """The values of one inner chunk (shape fmt.chunk_shape), None when it is not stored (fill value).
    Checks the index entry's range, the chunk's crc32c, zstd and the decoded length."""
    start, length = (int(x) for x in index[coords])
    if start == EMPTY and length == EMPTY:
        return None
    limit = len(data) - (index.size * 8 + 4)
    if length < 4 or start + length > limit:
        raise ShardDecodeError(f"shard index entry of chunk {coords} ({start}, {length}) is out of range")
    body, crc = data[start:start + length - 4], data[start + length - 4:start + length]
    if _crc(body) != crc:
        raise ShardDecodeError(f"chunk {coords}: stored and computed checksum do not match")
    try:
        values = _zstd(fmt.zstd_level, fmt.zstd_checksum).decode(body)
    except Exception as e:  # noqa: BLE001 - numcodecs raises RuntimeError for bad frames
        raise ShardDecodeError(f"chunk {coords}: zstd: {e}") from None
    if len(values) != int(np.prod(fmt.chunk_shape)) * fmt.dtype.itemsize:
        raise ShardDecodeError(f"chunk {coords}: decoded {len(values)} bytes, expected "
                               f"{int(np.prod(fmt.chunk_shape)) * fmt.dtype.itemsize}")
    return np.frombuffer(values, dtype=fmt.dtype).reshape(fmt.chunk_shape)


def decode_shard(fmt: ShardFormat, data: bytes | None, n_views: int) -> np.ndarray:
    """The first n_views views of a shard from its object (None: no object, all fill value).
    Raises ShardDecodeError when the object is damaged (a checksum, the index, zstd or a length)."""
    out = np.full((n_views,) + fmt.shard_shape[1:], fmt.fill, dtype=fmt.dtype)
    if data is None:
        return out
    index = _index(fmt, data)
    for coords in itertools.product(*(range(n) for n in fmt.grid)):
        lo = [g * c for g, c in zip(coords, fmt.chunk_shape)]
        if lo[0] >= n_views:
            _chunk_entry_in_range(fmt, data, index, coords)
            continue
        values = _chunk(fmt, data, index, coords)
        if values is not None:
            out[tuple(slice(a, a + c) for a, c in zip(lo, fmt.chunk_shape))] = values
    return out


def content_crc32c(data: bytes, fmt: "ShardFormat | None") -> int | None:
    """The digest a completion marker records of a shard object (and its readers check): crc32c over
    what the object holds, i.e. each stored chunk's compressed bytes (in index order) and then the
    index, leaving out the crc32c that each of them carries. Why not a crc32c of the whole object: a
    CRC over a piece followed by that piece's own CRC is a constant, so over zarr's self-checksummed
    chunks it would depend on their lengths alone, and two shards of equal chunk sizes but other
    content (a swap) would agree. fmt None (an array of another codec chain): crc32c of the whole
    object. None when the object's index does not parse (it is then not the object recorded)."""
    if fmt is None:
        return google_crc32c.value(data)
    n_index = int(np.prod(fmt.grid)) * 16 + 4
    if len(data) < n_index:
        return None
    raw = data[-n_index:-4]
    limit, view, crc = len(data) - n_index, memoryview(data), 0
    for start, length in np.frombuffer(raw, dtype="<u8").reshape(-1, 2).tolist():
        if start == EMPTY and length == EMPTY:
            continue
        if length < 4 or start + length > limit:
            return None
        crc = google_crc32c.extend(crc, view[start:start + length - 4])
    return google_crc32c.extend(crc, raw)


def _chunk_entry_in_range(fmt: ShardFormat, data: bytes, index: np.ndarray, coords: tuple) -> None:
    start, length = (int(x) for x in index[coords])
    if (start, length) != (EMPTY, EMPTY) and (length < 4 or start + length > len(data) - (index.size * 8 + 4)):
        raise ShardDecodeError(f"shard index entry of chunk {coords} ({start}, {length}) is out of range")


def decode_chunks(fmt: ShardFormat, data: bytes | None, wanted) -> dict[tuple, np.ndarray]:
    """{coords: values} of the inner chunks `wanted` (coordinates in the shard's chunk grid) of a
    shard object, decoding only those (None: no object, all fill value). A chunk that is not
    stored is the fill value. The index's crc32c and each wanted chunk's are checked (the others
    are not read): a damaged one raises ShardDecodeError."""
    wanted = [tuple(int(i) for i in c) for c in wanted]
    for coords in wanted:
        if len(coords) != len(fmt.grid) or not all(0 <= i < n for i, n in zip(coords, fmt.grid)):
            raise ValueError(f"chunk {coords} is not in a shard's chunk grid {fmt.grid}")
    index = None if data is None else _index(fmt, data)
    out = {}
    for coords in wanted:
        values = None if index is None else _chunk(fmt, data, index, coords)
        out[coords] = np.full(fmt.chunk_shape, fmt.fill, dtype=fmt.dtype) if values is None else values
    return out


def read_selection(fmt: ShardFormat, data: bytes | None, view: int, camera=slice(None)) -> np.ndarray:
    """What zarr's `array[v, camera]` returns, for the view `view` of this shard (0-based within
    it; camera an index or slice(None), on the array's second axis), decoding only the inner
    chunks that hold it: one per-view-and-camera chunk for one camera of a v360 array."""
    if not 0 <= view < fmt.shard_shape[0]:
        raise ValueError(f"view {view} is not in a shard of {fmt.shard_shape[0]} views")
    axes = [[view // fmt.chunk_shape[0]]]  # chunk coordinates per axis
    if len(fmt.grid) > 1:
        n1 = fmt.shard_shape[1]
        if isinstance(camera, slice):
            if camera != slice(None):
                raise ValueError("camera: an index or slice(None)")
        elif not -n1 <= int(camera) < n1:
            raise IndexError(f"camera {camera} out of range for axis of size {n1}")
        else:
            camera = int(camera) % n1
        axes.append(list(range(fmt.grid[1])) if isinstance(camera, slice) else [camera // fmt.chunk_shape[1]])
        axes += [list(range(n)) for n in fmt.grid[2:]]
    chunks = decode_chunks(fmt, data, itertools.product(*axes))
    lo = [a[0] * c for a, c in zip(axes, fmt.chunk_shape)]
    region = np.empty(tuple(len(a) * c for a, c in zip(axes, fmt.chunk_shape)), dtype=fmt.dtype)
    for coords, values in chunks.items():
        region[tuple(slice(i * c - l, (i + 1) * c - l) for i, c, l in zip(coords, fmt.chunk_shape, lo))] = values
    pick = (view - lo[0],) + (() if len(fmt.grid) == 1 else (slice(None) if isinstance(camera, slice)
                                                             else camera - lo[1],))
    return region[pick + (Ellipsis,)]  # Ellipsis: a 0-d array, not a scalar, where nothing is left
