"""The export folder and the encoders of the exported files.

The exporter writes only into a folder it owns: one it created, or an empty one it claimed, marked
by `v360-export.json` (MARKER). Every file it writes is first recorded in `v360-export-files.jsonl`
(JOURNAL, append-only: path and sha256), then written to a new temp file beside it (unpredictable name, O_EXCL|O_NOFOLLOW: v360/fileio.py) and renamed, so
an interrupted export leaves no half-written file and every file it wrote is in the journal. A file
that already holds the same bytes is skipped (resuming); a file it did not write is never
overwritten (ExportError naming it).

Encoders return the exact bytes of a file, so identical content gives identical bytes (the npz is
written with fixed zip timestamps for that reason).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import time
import zipfile
from pathlib import Path

import numpy as np

from v360.errors import ExportError  # noqa: F401 - raised here; callers catch files.ExportError
from v360.fileio import replace_atomically

MARKER = "v360-export.json"
JOURNAL = "v360-export-files.jsonl"


def _cv2():
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must be set before cv2 is imported
    import cv2

    return cv2


class OwnedFolder:
    """The export folder `out` for format `fmt` (created, or claimed when empty, or reopened when ours)."""

    def __init__(self, out, fmt: str, store: str):
        try:
            self._open(out, fmt, store)
        except OSError as e:  # read-only file system, a file on the path, no permission: named
            where = e.filename or out
            raise ExportError(f"{where}: cannot write the export folder {out} ({e.strerror or e})") from None

    def _open(self, out, fmt: str, store: str) -> None:
        self.root = Path(out)
        marker = self.root / MARKER
        if self.root.exists() and not self.root.is_dir():
            raise ExportError(f"{self.root}: exists and is not a folder")
        if marker.is_file():
            try:
                info = json.loads(marker.read_text(encoding="utf-8"))
            except (OSError, ValueError) as e:
                raise ExportError(f"{marker}: unreadable export marker ({e}); not writing into {self.root}") from None
            if info.get("tool") != "v360-export":
                raise ExportError(f"{marker}: not a v360-export marker; not writing into {self.root}")
            if info.get("format") != fmt:
                raise ExportError(f"{self.root}: holds a {info.get('format')!r} export (see {marker}); "
                                  f"export {fmt!r} into another --out folder")
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise ExportError(f"{self.root}: exists, is not empty and was not created by v360-export "
                                  f"(no {MARKER}); refusing to write into it")
            self.root.mkdir(parents=True, exist_ok=True)
            info = {"tool": "v360-export", "format": fmt, "store": str(store), "created": time.time()}
            replace_atomically(marker, (json.dumps(info, indent=1) + "\n").encode("utf-8"), sync=False)
        self.written: dict[str, str] = {}
        journal = self.root / JOURNAL
        if journal.is_file():
            for line in journal.read_text(encoding="utf-8").splitlines():
                try:
                    rec = json.loads(line)
                    self.written[rec["path"]] = rec["sha256"]
                except (ValueError, KeyError, TypeError):
                    continue  # a line cut short by an interrupted run: the file it names was not renamed yet
        self._journal = open(journal, "a", encoding="utf-8")
        self.counts = {"written": 0, "skipped": 0}

    def close(self) -> None:
        self._journal.close()

    def write(self, rel: str, data: bytes) -> str:
        """Write `data` to `<root>/<rel>` unless it already holds exactly that. -> "written" / "skipped"."""
        path = self.root / rel
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise ExportError(f"{path}: exists and is not a regular file; not overwriting it")
        if path.is_file():
            if path.stat().st_size == len(data) and path.read_bytes() == data:
                self.counts["skipped"] += 1
                return "skipped"
            if rel not in self.written:
                raise ExportError(f"{path}: exists and was not written by v360-export; not overwriting it")
        path.parent.mkdir(parents=True, exist_ok=True)
        sha = hashlib.sha256(data).hexdigest()
        self._journal.write(json.dumps({"path": rel, "sha256": sha}) + "\n")
        self._journal.flush()
        self.written[rel] = sha
        replace_atomically(path, data, sync=False)  # exclusive temp under an unpredictable name
        self.counts["written"] += 1
        return "written"


# ---------------------------------------------------------------------------- encoders
def png_rgb(color: np.ndarray) -> bytes:
    """uint8 (H, W, 3) RGB -> 8-bit PNG bytes (OpenCV stores BGR; loaders convert back)."""
    cv2 = _cv2()
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.asarray(color, np.uint8)[..., ::-1]))
    if not ok:
        raise ExportError("OpenCV could not encode a PNG")
    return buf.tobytes()


def exr(array: np.ndarray) -> bytes:
    """float32 (H, W) -> 1-channel EXR (channel `Y`), or (H, W, 3) -> 3-channel EXR whose channels
    OpenCV reads back in the array's order (stored as B, G, R). Full float32, ZIP compression."""
    cv2 = _cv2()
    a = np.ascontiguousarray(np.asarray(array, np.float32))
    ok, buf = cv2.imencode(".exr", a, [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT])
    if not ok:
        raise ExportError("OpenCV could not encode an EXR (is OPENCV_IO_ENABLE_OPENEXR=1 set before cv2 is imported?)")
    return buf.tobytes()


def class_exr(ids: np.ndarray) -> bytes:
    """uint8 class ids (H, W) -> 3-channel float32 EXR with the id in every channel."""
    ids = np.asarray(ids)
    if ids.size and int(ids.max()) > 255:
        raise ExportError(f"class id {int(ids.max())} > 255 cannot be read back as uint8")
    return exr(np.repeat(ids.astype(np.float32)[..., None], 3, axis=-1))


def npz(**arrays: np.ndarray) -> bytes:
    """An uncompressed .npz (keys as given) with fixed zip timestamps: same arrays, same bytes."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            z.writestr(info, buf.getvalue())
    return out.getvalue()


def text(s: str) -> bytes:
    return s.encode("utf-8")
