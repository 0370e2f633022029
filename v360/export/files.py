"""The export folder and the encoders of the exported files.

The exporter writes only into a folder it owns (`ExportFolder`, a pipeline.ownership.OwnedFolder as
the report folder is): one it created, or an empty one it claimed, marked by `v360-export.json`
(MARKER, which lists the files it wrote there). Every file it writes is first named in
`v360-export-files.jsonl` (JOURNAL, append-only, with its sha256; kept), then written to
a new temp file beside it (unpredictable name, O_EXCL|O_NOFOLLOW: v360/fileio.py) and renamed, so an
interrupted export leaves no half-written file and every file it wrote is its own to the next run. A
file that already holds the same bytes is skipped (resuming); a file it did not write is never
overwritten (ExportError naming it).

Encoders return the exact bytes of a file, so identical content gives identical bytes (the npz is
written with fixed zip timestamps for that reason).
"""
from __future__ import annotations

import io
import os
import zipfile

import numpy as np

from v360.errors import ExportError  # noqa: F401 - raised here; callers catch files.ExportError
from v360.pipeline.ownership import OwnedFolder

MARKER = "v360-export.json"
JOURNAL = "v360-export-files.jsonl"


def _cv2():
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must be set before cv2 is imported
    import cv2

    return cv2


class ExportFolder(OwnedFolder):
    """The export folder `out` for format `fmt` (created, or claimed when empty, or reopened when it
    holds an export of that format): an OwnedFolder whose manifest is MARKER. A file that already
    holds the same bytes is skipped (resuming); `finish` keeps the files of earlier runs."""

    MANIFEST, JOURNAL, WHAT, CONTENT = MARKER, JOURNAL, "export folder", "an export"
    KEEP_JOURNAL = True  # v360-export-files.jsonl: every file written, with its sha256 (docs/conventions.md)
    error = ExportError

    def __init__(self, out, fmt: str, store: str):
        super().__init__(out, {"tool": "v360-export", "format": fmt, "store": str(store)})
        self.root, self.fmt = self.path, fmt
        self.counts = {"written": 0, "skipped": 0}
        try:
            self.begin()
        except OSError as e:  # read-only file system, a file on the path, no permission: named
            where = e.filename or out
            raise ExportError(f"{where}: cannot write the export folder {out} ({e.strerror or e})") from None

    def is_v360_manifest(self, m: dict) -> bool:
        return m.get("tool") == "v360-export"  # older markers have no created_by

    def refusal(self, m: dict) -> str | None:
        if m.get("format") != self.fmt:
            return (f"holds a {m.get('format')!r} export (see {self.path / MARKER}); export {self.fmt!r} into "
                    "another --out folder")
        return None

    def foreign_why(self, names: list[str]) -> str:
        what = f"its {MARKER} is not a v360-export marker" if MARKER in names else f"no {MARKER}"
        return f"exists, is not empty and was not created by v360-export ({what})"

    def not_ours(self, rel: str) -> str:
        return f"{self.target(rel)}: exists and was not written by v360-export; not overwriting it"

    def write(self, rel: str, data: bytes, *, skip_same: bool = True) -> str:
        """Write `data` to `<root>/<rel>` unless it already holds exactly that. -> "written" / "skipped"."""
        done = super().write(rel, data, skip_same=skip_same)
        self.counts[done] += 1
        return done

    def finish(self) -> None:
        super().finish(remove_unwritten=False)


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
