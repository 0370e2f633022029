"""OpenEXR files written in numpy and zlib, into memory: single-part scanline images of float32
channels, compression NONE, RLE, ZIPS or ZIP (the lossless ones any OpenEXR reader and OpenCV read).

OpenCV's `imencode(".exr")` cannot encode into memory: it writes a temp file, reads it back and
removes it, for every image, and compresses at a fixed zlib level. Here the file is built in
memory in the layout of the OpenEXR file format (magic and version, header attributes, the offset
table, then blocks `(first line, data size, data)`), and ZIP's data is compressed at
`ZIP_LEVEL`. The format's rules used (from its specification, "OpenEXR File Layout"):
- channels are stored in alphabetical order of their names, each line of a block as one run of
  each channel's values (little-endian float32);
- ZIPS packs one line per block, ZIP 16; before deflating, the bytes are split into the even-
  then the odd-indexed ones and replaced by their differences (+128, modulo 256) to the byte before;
  a block that does not get smaller is stored as it is (the reader sees size == expected size);
- RLE, one line per block, the same byte split and differences, then runs: a count byte c >= 0
  followed by one byte repeated c + 1 times, or c < 0 followed by -c literal bytes.
tests/test_export.py decodes every compression with OpenCV and OpenEXR and compares bit for bit.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

COMPRESSION_CODE = {"none": 0, "rle": 1, "zips": 2, "zip": 3}
LINES_PER_BLOCK = {"none": 1, "rle": 1, "zips": 1, "zip": 16}
ZIP_LEVEL = 1  # zlib's fastest level (bench/export.py measures it against OpenCV's ZIP)
FLOAT = 2  # the channel pixel type FLOAT (0 UINT, 1 HALF)


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _header(names: list[str], width: int, height: int, compression: str) -> bytes:
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", FLOAT, 0, 1, 1) for n in sorted(names)) + b"\0"
    box = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    return (struct.pack("<ii", 20000630, 2)  # magic, version 2: single-part scanline
            + _attr("channels", "chlist", chlist)
            + _attr("compression", "compression", bytes([COMPRESSION_CODE[compression]]))
            + _attr("dataWindow", "box2i", box) + _attr("displayWindow", "box2i", box)
            + _attr("lineOrder", "lineOrder", b"\0")  # INCREASING_Y
            + _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
            + _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
            + _attr("screenWindowWidth", "float", struct.pack("<f", 1.0))
            + b"\0")


def _predict(blocks: np.ndarray) -> np.ndarray:
    """Each row of `blocks` (uint8, one block a row): its even bytes then its odd bytes, each replaced
    by its difference + 128 to the one before, modulo 256 (uint8 arithmetic wraps)."""
    t = np.concatenate([blocks[:, 0::2], blocks[:, 1::2]], axis=1)
    out = np.empty_like(t)
    out[:, :1] = t[:, :1]
    np.subtract(t[:, 1:], t[:, :-1], out=out[:, 1:])
    out[:, 1:] += np.uint8(128)
    return out


def _rle(data: np.ndarray) -> bytes:
    """OpenEXR's run-length code of `data` (uint8): runs of >= 3 equal bytes (at most 128) as
    (count - 1, byte); the bytes between as (-n, n literal bytes), n at most 127."""
    n = len(data)
    if n == 0:
        return b""
    starts = np.flatnonzero(np.concatenate([[True], data[1:] != data[:-1]]))
    lengths = np.diff(np.concatenate([starts, [n]]))
    out = bytearray()
    lit_from = 0  # start of the pending literal bytes
    raw = data.tobytes()

    def literals(a: int, b: int) -> None:
        while a < b:
            k = min(127, b - a)
            out.append((-k) & 0xFF)
            out.extend(raw[a:a + k])
            a += k

    for s, length in zip(starts.tolist(), lengths.tolist()):
        if length < 3:
            continue
        literals(lit_from, s)
        while length >= 3:
            k = min(128, length)
            out.append(k - 1)
            out.append(raw[s])
            s += k
            length -= k
        lit_from = s  # a tail of 1-2 bytes joins the next literals
    literals(lit_from, n)
    return bytes(out)


def encode(array: np.ndarray, compression: str = "zip", names: list[str] | None = None) -> bytes:
    """float32 (H, W) -> an EXR with one channel `Y`; (H, W, 3) -> channels B, G, R holding
    array[..., 0], [..., 1], [..., 2] (what OpenCV writes and reads back in the array's order)."""
    a = np.asarray(array, np.float32)
    if a.ndim == 2:
        a = a[..., None]
        names = names or ["Y"]
    names = names or ["B", "G", "R"][: a.shape[2]]
    if a.ndim != 3 or len(names) != a.shape[2]:
        raise ValueError(f"an EXR of shape {array.shape} with channels {names}")
    order = sorted(range(len(names)), key=lambda i: names[i])
    # (H, C, W): each line holds each channel's run of values, channels in name order
    planar = np.ascontiguousarray(np.moveaxis(a, 2, 1)[:, order] if order != list(range(len(order)))
                                  else np.moveaxis(a, 2, 1))
    return encode_planar(planar, sorted(names), compression)


def encode_class(ids: np.ndarray, compression: str = "zip") -> bytes:
    """uint8 (H, W) class ids -> an EXR with channels B, G, R each holding the id as float32, built
    line by line from the ids once (no (H, W, 3) copy to reorder)."""
    f = np.asarray(ids, np.uint8).astype(np.float32)
    return encode_planar(np.repeat(f[:, None, :], 3, axis=1), ["B", "G", "R"], compression)


def encode_planar(planar: np.ndarray, names: list[str], compression: str) -> bytes:
    """planar float32 (H, C, W), channel c named names[c], names sorted -> the EXR's bytes."""
    if compression not in COMPRESSION_CODE:
        raise ValueError(f"EXR compression {compression!r} is not written here (one of {', '.join(COMPRESSION_CODE)})")
    planar = np.ascontiguousarray(planar, "<f4")
    height, width = planar.shape[0], planar.shape[2]
    line_bytes = planar.shape[1] * width * 4
    flat = planar.reshape(-1).view(np.uint8)
    step = LINES_PER_BLOCK[compression]
    full = height // step * step
    segments = ([(0, height // step, step)] if full else []) + ([(full, 1, height - full)] if height > full else [])
    blocks = []
    for y0, n, lines in segments:  # whole blocks of `step` lines at once, then a shorter last block
        part = flat[y0 * line_bytes:(y0 + n * lines) * line_bytes].reshape(n, lines * line_bytes)
        pred = _predict(part) if compression != "none" else None
        for i in range(n):
            raw = part[i]
            if compression == "none":
                data = raw.tobytes()
            else:
                data = zlib.compress(pred[i].tobytes(), ZIP_LEVEL) if compression != "rle" else _rle(pred[i])
                if len(data) >= len(raw):
                    data = raw.tobytes()  # incompressible: stored as it is
            blocks.append(struct.pack("<ii", y0 + i * lines, len(data)) + data)
    head = _header(names, width, height, compression)
    offsets, at = [], len(head) + 8 * len(blocks)
    for b in blocks:
        offsets.append(at)
        at += len(b)
    return head + struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(blocks)
