"""The export folder and the encoders of the exported files.

The exporter writes only into a folder it owns (`ExportFolder`, a pipeline.ownership.OwnedFolder as
the report folder is): one it created, or an empty one it claimed, marked by `v360-export.json`
(MARKER, which lists the files it wrote there). Every file it writes is first named in a journal
(with its sha256), then written to a new temp file beside it (unpredictable name,
O_EXCL|O_NOFOLLOW: v360/fileio.py) and renamed, so an interrupted export leaves no half-written file
and every file it wrote is its own to the next run. A file that already holds the same bytes is
skipped (resuming); a file it did not write is never overwritten (ExportError naming it).

Parallel export (`v360-export --workers N`): the driver owns the folder (claims it, writes MARKER and
JOURNAL, `v360-export-files.jsonl`, append-only, kept); each export job (a run of shards' views, on a dask
worker or in the driver) writes the files of its own units only (the driver gives every file name
to exactly one unit before any job starts) and journals them in a part journal of its own
(`PartWriter`: `v360-export-parts/<job>-<random>.jsonl`, one writer per file). The driver folds the
part journals into JOURNAL at the end of the run (one fsync for all; a part stays on disk until its
lines are in JOURNAL), and at the start of the next run every part journal a killed run left, so
their names are v360's own either way.

Encoders return the exact bytes of a file, so identical content gives identical bytes (the npz is
written with fixed zip timestamps for that reason). EXRs are written with EXR_COMPRESSION (see
bench/README.md, "bench/export.py", for the measured choice).
"""
from __future__ import annotations

import io
import json
import os
import secrets
import zipfile

import numpy as np

from v360.errors import ExportError  # noqa: F401 - raised here; callers catch files.ExportError
from v360.pipeline.ownership import OwnedFolder

MARKER = "v360-export.json"
JOURNAL = "v360-export-files.jsonl"
PARTS = "v360-export-parts"  # the part journals of export jobs (folded into JOURNAL by the driver)


def opencv():
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must be set before cv2 is imported
    import cv2

    return cv2


class ExportFolder(OwnedFolder):
    """The export folder `out` for format `fmt` (created, or claimed when empty, or reopened when it
    holds an export of that format): an OwnedFolder whose manifest is MARKER. A file that already
    holds the same bytes is skipped (resuming); `finish` keeps the files of earlier runs."""

    MANIFEST, JOURNAL, WHAT, CONTENT = MARKER, JOURNAL, "export folder", "an export"
    KEEP_JOURNAL = True  # v360-export-files.jsonl: every file written, with its sha256 (docs/conventions.md)
    RESERVED = (PARTS,)  # v360-export-parts/: the jobs' part journals, folded into JOURNAL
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

    # ---- the part journals of export jobs (module docstring)
    def fold_side_journals(self) -> None:
        self.fold_parts()  # the jobs' names (at begin: a killed run's) become the main journal's

    def new_part(self, job: str) -> str:
        """A new part journal name for one attempt of the job `job` (never reused)."""
        (self.path / PARTS).mkdir(exist_ok=True)
        return f"{PARTS}/{job}-{secrets.token_hex(8)}.jsonl"

    def fold_parts(self) -> None:
        """Append the lines of every part journal in PARTS to JOURNAL (one fsync for all of them),
        take their names as v360's, then remove them."""
        folder = self.path / PARTS
        if not folder.is_dir() or folder.is_symlink():
            return
        parts = [p for p in sorted(folder.iterdir()) if p.is_file() and not p.is_symlink() and p.suffix == ".jsonl"]
        read = []
        for path in parts:
            try:
                read.append((path, path.read_text(encoding="utf-8")))
            except FileNotFoundError:
                continue
        lines = [ln for _, text in read for ln in text.splitlines() if ln.startswith("{") and ln.endswith("}")]
        if lines:
            self._journal.write("".join(ln + "\n" for ln in lines))
            self._journal.flush()
            os.fsync(self._journal.fileno())  # before the parts go: their names must survive a crash
        for line in lines:
            try:
                rel = json.loads(line).get("path")
            except (ValueError, AttributeError):
                continue  # a line cut short by a kill names no file that was renamed into place
            if isinstance(rel, str):
                self.owned.add(rel)
        for path, _ in read:
            path.unlink(missing_ok=True)

    def absorb(self, written: list[str], skipped: list[str]) -> None:
        """What a job did: its files counted as this run's. Its part journal stays until `finish`
        (or the next run's `begin`) folds every part at once: one fsync, not one a job."""
        self.written |= set(written)
        self.skipped |= set(skipped)
        self.counts["written"] += len(written)
        self.counts["skipped"] += len(skipped)

    def finish(self) -> None:
        self.fold_parts()
        try:
            (self.path / PARTS).rmdir()
        except OSError:
            pass  # absent, or holds something that is not ours: left alone
        super().finish(remove_unwritten=False)

class PartWriter(ExportFolder):
    """The writer of one export job (module docstring): writes into the export folder `out` that a
    driver has claimed for `fmt`, replacing only the files in `owned` (the driver's list of the
    job's names that are v360's), journalling each file in its own part journal `part`."""

    def __init__(self, out, fmt: str, owned, part: str):  # noqa: D107 - no claim: the driver owns the folder
        from pathlib import Path

        self.path = self.root = Path(out)
        self.fmt, self.identity = fmt, {"tool": "v360-export", "format": fmt}
        self.owned, self.written, self.skipped = set(owned), set(), set()
        self.counts = {"written": 0, "skipped": 0}
        self._journal = None
        m = self.manifest()
        if m is None or self.refusal(m):
            raise ExportError(f"export folder {self.path}: no {self.fmt} export marker ({MARKER}) seen from this "
                              "process; with --scheduler, --out must be on a file system every worker shares, "
                              "at the same path")
        self._journal = open(self.path / part, "x", encoding="utf-8")  # one writer: a new name per attempt

    def close(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None

    def begin(self) -> None:  # pragma: no cover - the driver's job
        raise NotImplementedError

    def finish(self) -> None:  # pragma: no cover - the driver's job
        raise NotImplementedError


# ---------------------------------------------------------------------------- encoders
# EXRs: the compression of every EXR written, by v360's own writer (exr.py: NONE, RLE, ZIPS, ZIP, in
# memory) or, "opencv-<name>", by OpenCV's imencode (every compression OpenCV writes; earlier versions
# wrote "opencv-zip"). bench/export.py measures them all; the choice, ZIP at zlib level 1 (exr.ZIP_LEVEL),
# is the fastest lossless one whose files stay within 1.5x the size of earlier versions' (bench/README.md).
EXR_COMPRESSION = "zip"
OPENCV_EXR = {"none": "NO", "rle": "RLE", "zips": "ZIPS", "zip": "ZIP", "piz": "PIZ", "pxr24": "PXR24",
              "b44": "B44", "b44a": "B44A", "dwaa": "DWAA", "dwab": "DWAB"}
EXR_COMPRESSIONS = ("none", "rle", "zips", "zip") + tuple(f"opencv-{k}" for k in OPENCV_EXR)
_CLASS_RGB = np.repeat(np.arange(256, dtype=np.float32)[:, None], 3, axis=1)  # id -> (id, id, id), one gather


def png_rgb(color: np.ndarray) -> bytes:
    """uint8 (H, W, 3) RGB -> 8-bit PNG bytes (OpenCV stores BGR; loaders convert back)."""
    cv2 = opencv()
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.asarray(color, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ExportError("OpenCV could not encode a PNG")
    return buf.tobytes()


def exr(array: np.ndarray, compression: str | None = None) -> bytes:
    """float32 (H, W) -> 1-channel EXR (channel `Y`), or (H, W, 3) -> 3-channel EXR whose channels
    OpenCV reads back in the array's order (stored as B, G, R). Full float32; `compression` one of
    EXR_COMPRESSIONS (default EXR_COMPRESSION)."""
    from v360.export import exr as own

    name = compression or EXR_COMPRESSION
    if name not in EXR_COMPRESSIONS:
        raise ValueError(f"unknown EXR compression {name!r} (one of {', '.join(EXR_COMPRESSIONS)})")
    a = np.ascontiguousarray(np.asarray(array, np.float32))
    if not name.startswith("opencv-"):
        return own.encode(a, name)
    cv2 = opencv()
    code = getattr(cv2, "IMWRITE_EXR_COMPRESSION_" + OPENCV_EXR[name.removeprefix("opencv-")])
    ok, buf = cv2.imencode(".exr", a, [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT, cv2.IMWRITE_EXR_COMPRESSION, code])
    if not ok:
        raise ExportError("OpenCV could not encode an EXR (is OPENCV_IO_ENABLE_OPENEXR=1 set before cv2 is imported?)")
    return buf.tobytes()


def class_exr(ids: np.ndarray, compression: str | None = None) -> bytes:
    """uint8 class ids (H, W) -> 3-channel float32 EXR with the id in every channel."""
    from v360.export import exr as own

    ids = np.asarray(ids)
    if ids.size and (int(ids.max()) > 255 or int(ids.min()) < 0):
        raise ExportError(f"class id {int(ids.max()) if int(ids.max()) > 255 else int(ids.min())} outside 0..255 "
                          "cannot be read back as uint8")
    name = compression or EXR_COMPRESSION
    if name.startswith("opencv-"):
        return exr(_CLASS_RGB[ids.astype(np.intp, copy=False)], name)
    return own.encode_class(ids.astype(np.uint8, copy=False), name)


def encode(kind: str, payload, exr_compression: str | None = None) -> bytes:
    """The bytes of one exported file: kind "png_rgb", "exr", "class_exr", "npz" (a dict) or "text"."""
    if kind == "png_rgb":
        return png_rgb(payload)
    if kind == "exr":
        return exr(payload, exr_compression)
    if kind == "class_exr":
        return class_exr(payload, exr_compression)
    if kind == "npz":
        return npz(**payload)
    if kind == "text":
        return text(payload)
    raise ValueError(f"unknown file kind {kind!r}")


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
