"""v360.pipeline.io.shards against zarr itself: the objects it writes are zarr's, byte for byte, and
it reads what zarr writes; damaged objects fail with a clear error; the store uses it."""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from v360.errors import DamagedDataError
from v360.pipeline.io.shards import (ShardDecodeError, ShardFormat, decode_chunks, decode_shard, encode_shard,
                                  read_selection)
from v360.pipeline.store.store import Store, chunk_compressors

# (dtype, fill, per-camera tail) like the store's arrays: images, per-column, per-camera scalars
KINDS = [("float32", 0.0, (6, 8)), ("float32", np.nan, (8,)), ("int32", -1, (4, 8, 2)),
         ("uint8", 0, (4, 8, 3)), ("bool", False, ()), ("float64", 0.0, (3,)), ("uint16", 7, (5,))]


def _array(tmp_path, dtype, fill, tail, n_views=10, per=4):
    shape = (n_views, 4) + tail
    return zarr.create_array(str(tmp_path / "a"), shape=shape, dtype=dtype, chunks=(1, 1) + tail,
                             shards=(per, 4) + tail, fill_value=fill, compressors=chunk_compressors(),
                             zarr_format=3)


def _values(rng, dtype, shape, fill):
    """Random values with whole chunks at the fill value and, for floats, -0.0 and NaN elements."""
    if np.dtype(dtype) == bool:
        v = rng.random(shape) < 0.5
    elif np.dtype(dtype).kind == "f":
        v = rng.normal(size=shape).astype(dtype)
        v.flat[::7] = -0.0  # -0.0 is not a +0.0 fill (zarr compares bit patterns)
        v.flat[3::11] = np.nan
    else:
        v = rng.integers(0, 200, size=shape).astype(dtype)
    v[1, 2] = fill  # one chunk all fill: not stored
    v[3] = fill  # one view all fill
    return v


def _object(a, k):
    key = a.metadata.encode_chunk_key((k,) + (0,) * (a.ndim - 1))
    return a.store_path.store, key


def _stored(tmp_path, a, k):
    p = tmp_path / "a" / a.metadata.encode_chunk_key((k,) + (0,) * (a.ndim - 1))
    return p.read_bytes() if p.exists() else None


@pytest.mark.parametrize("dtype,fill,tail", KINDS)
def test_objects_equal_zarrs_both_ways(tmp_path, dtype, fill, tail):
    rng = np.random.default_rng(0)
    a = _array(tmp_path, dtype, fill, tail)
    fmt = ShardFormat.of(a)
    assert fmt is not None and fmt.grid == (4, 4) + (1,) * len(tail)
    values = _values(rng, dtype, a.shape, fill)
    a[:] = values
    for k in range(3):  # the last shard holds 2 of its 4 views
        n = fmt.views_in(k)
        region = values[4 * k:4 * k + n]
        stored = _stored(tmp_path, a, k)
        assert encode_shard(fmt, region) == stored, f"shard {k}: not zarr's bytes"
        assert np.array_equal(decode_shard(fmt, stored, n), region, equal_nan=True)
    # a shard whose every chunk is the fill value: no object, as zarr
    a[4:8] = fill
    assert _stored(tmp_path, a, 1) is None
    assert encode_shard(fmt, np.full((4, 4) + tail, fill, dtype)) is None
    assert np.array_equal(decode_shard(fmt, None, 4), a[4:8], equal_nan=True)


@pytest.mark.parametrize("dtype,fill,tail", KINDS)
def test_selections_equal_zarrs_reads(tmp_path, dtype, fill, tail):
    """read_selection of one view (one camera or all) from a shard object zarr wrote: zarr's own
    array[view, camera], value for value and in dtype; decode_chunks: each chunk as zarr stores it."""
    a = _array(tmp_path, dtype, fill, tail)
    fmt = ShardFormat.of(a)
    a[:] = _values(np.random.default_rng(4), dtype, a.shape, fill)
    for view in range(a.shape[0]):
        data = _stored(tmp_path, a, view // 4)
        for camera in (0, 1, 2, 3, -1, slice(None)):
            got, want = read_selection(fmt, data, view % 4, camera), a[view, camera]
            assert got.dtype == want.dtype and got.shape == want.shape, (view, camera)
            assert np.array_equal(got, want, equal_nan=True), (view, camera)
            assert got.flags.writeable
        chunks = decode_chunks(fmt, data, [(view % 4, c) + (0,) * len(tail) for c in range(4)])
        for (v, c, *_), values in chunks.items():
            assert values.shape == fmt.chunk_shape
            assert np.array_equal(values[0, 0], a[view, c], equal_nan=True)
    with pytest.raises(ValueError, match="not in a shard's chunk grid"):
        decode_chunks(fmt, _stored(tmp_path, a, 0), [(4, 0) + (0,) * len(tail)])


def test_per_view_arrays_select_like_zarr(tmp_path):
    """An array without a camera axis (one chunk a view): the second index picks within the chunk."""
    a = zarr.create_array(str(tmp_path / "a"), shape=(6, 5), dtype="float32", chunks=(1, 5), shards=(4, 5),
                          fill_value=0.0, compressors=chunk_compressors(), zarr_format=3)
    a[:] = np.random.default_rng(5).random((6, 5)).astype("float32")
    fmt = ShardFormat.of(a)
    for view in range(6):
        data = _stored(tmp_path, a, view // 4)
        for camera in (0, 3, slice(None)):
            assert np.array_equal(read_selection(fmt, data, view % 4, camera), a[view, camera])


def test_only_the_wanted_chunks_are_decoded(tmp_path):
    """A damaged chunk fails the reads that need it and no other (they never decode it); a damaged
    index fails every read; a shard with no object reads as the fill value."""
    a = _array(tmp_path, "uint16", 7, (5,))
    fmt = ShardFormat.of(a)
    a[:] = _values(np.random.default_rng(6), "uint16", a.shape, 7)
    blob = bytearray(_stored(tmp_path, a, 0))
    index = np.frombuffer(bytes(blob[-(16 * 16 + 4):-4]), "<u8").reshape(4, 4, 1, 2)
    start = int(index[2, 1, 0, 0])
    blob[start + 1] ^= 0xFF  # view 2, camera 1
    for view in range(4):
        for camera in range(4):
            if (view, camera) == (2, 1):
                with pytest.raises(ShardDecodeError, match=r"chunk \(2, 1, 0\)"):
                    read_selection(fmt, bytes(blob), view, camera)
            else:
                assert np.array_equal(read_selection(fmt, bytes(blob), view, camera), a[view, camera])
    with pytest.raises(ShardDecodeError):
        read_selection(fmt, bytes(blob), 2, slice(None))
    with pytest.raises(ShardDecodeError):
        decode_shard(fmt, bytes(blob), 4)
    blob[-9] ^= 0x01
    with pytest.raises(ShardDecodeError, match="index checksum"):
        read_selection(fmt, bytes(blob), 0, 0)
    assert np.array_equal(read_selection(fmt, None, 1, 2), np.full((5,), 7, "uint16"))


def test_zarr_reads_what_it_writes(tmp_path):
    """Objects from encode_shard, put where zarr keeps them, read back through zarr."""
    rng = np.random.default_rng(1)
    a = _array(tmp_path, "float32", np.nan, (5, 6))
    fmt = ShardFormat.of(a)
    values = _values(rng, "float32", a.shape, np.nan)
    for k in range(3):
        blob = encode_shard(fmt, values[4 * k:4 * k + fmt.views_in(k)])
        path = tmp_path / "a" / a.metadata.encode_chunk_key((k, 0, 0, 0))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(blob)
    assert np.array_equal(zarr.open_array(str(tmp_path / "a"))[:], values, equal_nan=True)


def test_other_formats_go_through_zarr(tmp_path):
    plain = zarr.create_array(str(tmp_path / "p"), shape=(8, 4), dtype="uint8", chunks=(1, 1), zarr_format=3)
    assert ShardFormat.of(plain) is None  # not sharded
    no_crc = zarr.create_array(str(tmp_path / "n"), shape=(8, 4), dtype="uint8", chunks=(1, 1), shards=(4, 4),
                               zarr_format=3)
    assert ShardFormat.of(no_crc) is None  # zarr's default chain (no crc32c): older stores


@pytest.mark.parametrize("damage", ["truncate", "flip_chunk", "flip_index", "empty", "garbage"])
def test_damaged_objects_fail(tmp_path, damage):
    rng = np.random.default_rng(2)
    a = _array(tmp_path, "int32", -1, (4, 8, 2))
    fmt = ShardFormat.of(a)
    blob = bytearray(encode_shard(fmt, _values(rng, "int32", (4, 4, 4, 8, 2), -1)))
    if damage == "truncate":
        blob = blob[:-10]
    elif damage == "flip_chunk":
        blob[5] ^= 0x10
    elif damage == "flip_index":
        blob[-9] ^= 0x01
    elif damage == "empty":
        blob = bytearray()
    else:
        blob = bytearray(rng.integers(0, 256, len(blob), dtype=np.uint8).tobytes())
    with pytest.raises(ShardDecodeError):
        decode_shard(fmt, bytes(blob), 4)


def test_store_regions_use_whole_shards(tmp_path):
    """Store.write_region / read_region: whole shards through shards.py, byte-identical to zarr's
    writes; a region that is not whole shards goes through zarr; damage names the shard file."""
    from v360.framework.stage import ArraySpec

    st = Store(str(tmp_path / "s.zarr"))
    st.ensure_building("synthetic", "b", {"n_views": 10})
    spec = ArraySpec("depth", "float32", ("H", "W"), fill=0.0, doc="test")
    st.ensure_array("synthetic", "b", spec, 10, {"H": 4, "W": 8}, 4)
    a = st.array("synthetic", "b", "depth")
    values = np.random.default_rng(3).random((10, 4, 4, 8)).astype("float32")
    st.write_region("synthetic", "b", "depth", range(0, 8), values[:8])
    st.write_region("synthetic", "b", "depth", range(8, 10), values[8:])
    assert np.array_equal(a[:], values)
    assert np.array_equal(st.read_region("synthetic", "b", "depth", range(4, 10)), values[4:])
    ref = zarr.create_array(str(tmp_path / "ref"), shape=a.shape, dtype="float32", chunks=a.chunks,
                            shards=a.shards, fill_value=0.0, compressors=chunk_compressors(), zarr_format=3)
    ref[:] = values
    for k in range(3):
        key = a.metadata.encode_chunk_key((k, 0, 0, 0))
        assert (tmp_path / "s.zarr/synthetic/b/depth" / key).read_bytes() == (tmp_path / "ref" / key).read_bytes()
    st.write_region("synthetic", "b", "depth", range(4, 8), np.zeros((4, 4, 4, 8), "float32"))
    assert not (tmp_path / "s.zarr/synthetic/b/depth" / a.metadata.encode_chunk_key((1, 0, 0, 0))).exists()
    st.write_region("synthetic", "b", "depth", range(5, 6), values[5:6])  # part of a shard: zarr's path
    assert np.array_equal(st.read_region("synthetic", "b", "depth", range(4, 8))[1], values[5])
    shard = tmp_path / "s.zarr/synthetic/b/depth" / a.metadata.encode_chunk_key((2, 0, 0, 0))
    shard.write_bytes(shard.read_bytes()[:-3])
    with pytest.raises(DamagedDataError, match=r"array depth .*views 8-9.*c/2/0/0/0"):
        st.read_region("synthetic", "b", "depth", range(8, 10))


def test_the_content_digest_sees_what_a_whole_object_crc32c_cannot(tmp_path):
    """Two shards of equal chunk sizes and other content: their whole-object crc32c agree (a CRC over a
    piece followed by its own CRC is a constant, and every zarr chunk and index carries one), so the
    marker's digest (content_crc32c) leaves those CRCs out, and tells them apart."""
    import google_crc32c

    from v360.pipeline.io.shards import content_crc32c

    a = _array(tmp_path, "float32", 0.0, (8, 16), n_views=2, per=2)
    fmt = ShardFormat.of(a)
    one = encode_shard(fmt, np.full((2, 4, 8, 16), 1.0, np.float32))
    two = encode_shard(fmt, np.full((2, 4, 8, 16), 2.0, np.float32))
    assert len(one) == len(two) and one != two
    assert google_crc32c.value(one) == google_crc32c.value(two)  # blind to the content
    assert content_crc32c(one, fmt) != content_crc32c(two, fmt)
    assert content_crc32c(one, fmt) == content_crc32c(bytes(one), fmt)
    assert content_crc32c(one[:10], fmt) is None  # no index: not a shard object
    assert content_crc32c(one, None) == google_crc32c.value(one)  # another codec chain: the whole object
