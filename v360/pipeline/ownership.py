"""Ownership: v360 writes only into a location it created or marked as its own (the store, the report).

A location is v360's own when it holds `_v360/owner.json` (written when v360 creates the store, before
anything else) or, for stores made before that file existed, a `zarr.json` whose attributes carry
`v360_schema`. `claim_location` refuses, before any work and naming the path, every other existing
non-empty location: a zarr v2 store (`.zgroup`/`.zarray`/`.zattrs`), a zarr v3 store without the v360
schema, a plain directory with files, or a file. It never deletes or moves anything it finds there.
"""
from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from v360.errors import OwnershipError  # noqa: F401 - re-exported
from v360.fileio import local_path, open_new_temp, replace_atomically

from .state import OWNER_FILE, STATE_DIR

ZARR_V2_FILES = (".zgroup", ".zarray", ".zattrs", ".zmetadata")
# Files v360 itself may leave in a location while another v360 process is creating the store.
_OWN_TRANSIENT_PREFIXES = (".v360-write-test-",)


def _zarr_json_is_v360(text: str) -> bool:
    try:
        meta = json.loads(text)
    except ValueError:
        return False
    return isinstance(meta, dict) and "v360_schema" in (meta.get("attributes") or {})


def _owner_record() -> dict:
    return {"created_by": "v360", "host": socket.gethostname(), "pid": os.getpid(), "created": time.time()}


def _refusal(location: str, names: list[str], read_zarr_json) -> str | None:
    """Why `location` (whose top-level entries are `names`) is not v360's own, or None if it is."""
    names = [n for n in names if not n.startswith(_OWN_TRANSIENT_PREFIXES)]
    if not names:
        return None  # empty (or only v360's own probe files): free to take
    if STATE_DIR in names and read_zarr_json(OWNER_FILE) is not None:
        return None
    if "zarr.json" in names:
        text = read_zarr_json("zarr.json")
        if text is not None and _zarr_json_is_v360(text):
            return None
        return "is a zarr v3 store but not a v360 store (no v360_schema attribute)"
    v2 = [n for n in ZARR_V2_FILES if n in names]
    if v2:
        return f"is a zarr v2 store, not a v360 store ({', '.join(v2)})"
    if names == [STATE_DIR]:
        return None  # v360 was killed (or is busy) between creating its state folder and the owner file
    shown = ", ".join(sorted(names)[:3]) + (", ..." if len(names) > 3 else "")
    return f"is a directory holding {len(names)} entr{'y' if len(names) == 1 else 'ies'} v360 did not write ({shown})"


def check_location(location: str) -> None:
    """Raise OwnershipError if `location` exists and is not v360's own (reads only)."""
    p = local_path(location)
    if p is None:
        import fsspec

        fs, path = fsspec.core.url_to_fs(location)
        path = path.rstrip("/")
        if not fs.exists(path):
            return
        if fs.isfile(path):
            raise OwnershipError(f"store {location}: is a file, not a v360 store; choose another --out")
        names = [p.rstrip("/").rsplit("/", 1)[-1] for p in fs.ls(path, detail=False)]

        def read(rel):
            try:
                return fs.cat_file(f"{path}/{rel}").decode("utf-8", "replace")
            except (FileNotFoundError, IsADirectoryError):
                return None
    else:
        if not p.exists() and not p.is_symlink():
            return
        if not p.is_dir():
            raise OwnershipError(f"store {p}: is a file, not a v360 store; choose another --out")
        names = sorted(os.listdir(p))

        def read(rel):
            try:
                return (p / rel).read_text(encoding="utf-8", errors="replace")
            except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
                return None
    why = _refusal(location, names, read)
    if why:
        raise OwnershipError(f"store {location}: {why}; v360 writes only into a location it created. "
                             "Choose another --out (nothing was written there)")


def claim_location(location: str) -> None:
    """Refuse a foreign location (see check_location), else make sure it exists and holds the owner file.

    Safe against a second v360 claiming the same new location at the same time: the owner file is
    linked into place exclusively, and whoever loses finds it already there.
    """
    check_location(location)
    data = json.dumps(_owner_record(), indent=1).encode("utf-8")
    p = local_path(location)
    if p is None:
        import fsspec

        fs, path = fsspec.core.url_to_fs(location)
        target = f"{path.rstrip('/')}/{OWNER_FILE}"
        if not fs.exists(target):
            fs.makedirs(f"{path.rstrip('/')}/{STATE_DIR}", exist_ok=True)
            fs.pipe_file(target, data)  # object stores have no exclusive create; last writer wins (same content)
        return
    target = p / OWNER_FILE
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        _create_exclusive(target, data)


def _create_exclusive(target: Path, data: bytes) -> bool:
    """Write `target` with `data` unless it exists (never replacing it); False if it existed."""
    tmp, f = open_new_temp(target)
    try:
        with f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, target)  # exclusive: never replaces a file another process wrote
        except FileExistsError:
            return False
        except FileNotFoundError:
            # Our temp file was removed by the run holding the store's lock (pipeline/sweep.py), which
            # created the target before it locked: the target exists, as with FileExistsError.
            if target.exists():
                return False
            raise
        return True
    finally:
        tmp.unlink(missing_ok=True)


# ============================================================================ the report folder

REPORT_MANIFEST = ".v360-report.json"  # whose report this is, and every file v360 wrote here
REPORT_JOURNAL = ".v360-report.journal"  # names a running report is about to create (crash safety)
LEGACY_REPORT_MARK = ".v360-report"  # older v360 versions: a mark without a file list


def store_identity(location: str) -> str:
    """How a report folder names its store: the absolute local path, or the URL."""
    p = local_path(location)
    return location.rstrip("/") if p is None else str(p.resolve())


def default_report_dir(store_location: str) -> Path:
    """The report folder of a store when --report is not given: `<store>.report` beside a local store
    (`out/360v.zarr` -> `out/360v.zarr.report`), `./<last URL segment>.report` for a URL store. One
    per store name, so two stores in one folder never share a report."""
    if local_path(store_location) is None:
        return Path(store_location.rstrip("/").rsplit("/", 1)[-1] + ".report").resolve()
    p = Path(store_identity(store_location))
    return p.with_name(p.name + ".report")


class ReportFolder:
    """A folder v360 writes a report into, and the only files in it that v360 may replace or delete.

    Owned = holds REPORT_MANIFEST naming this store (written when v360 claims a new or empty folder).
    The manifest lists every file v360 wrote there. A report run (`begin`, `write_*`, `finish`)
    replaces only listed files, creates new ones only where nothing exists, and at the end deletes
    the listed files it did not write again (and folders that became empty). Everything else stays:
    a user's file in the folder, in `img/` or in `b/` is never touched. A name is appended to
    REPORT_JOURNAL before its file is created, so after a crash the next run knows it as its own.
    """

    def __init__(self, path, store_location: str):
        self.path = Path(path)
        self.store = store_identity(store_location)
        self.owned: set[str] = set()
        self.written: set[str] = set()
        self._journal = None

    def _manifest(self) -> dict | None:
        try:
            m = json.loads((self.path / REPORT_MANIFEST).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return m if isinstance(m, dict) and m.get("created_by") == "v360" else None

    def check(self) -> None:
        """Raise OwnershipError, naming the folder, unless it is absent, empty or this store's report
        folder (reads only)."""
        p = self.path
        if not p.exists() and not p.is_symlink():
            return
        if not p.is_dir():
            raise OwnershipError(f"report folder {p}: is a file, not a folder; choose another --report")
        m = self._manifest()
        if m is not None:
            if m.get("store") != self.store:
                raise OwnershipError(f"report folder {p}: holds the report of another store ({m.get('store')}); "
                                     "a report folder belongs to one store. Choose another --report "
                                     "(nothing was written there)")
            return
        names = sorted(os.listdir(p))
        if not names:
            return
        if LEGACY_REPORT_MARK in names:
            why = (f"holds a report of an older v360 ({LEGACY_REPORT_MARK} without a list of its files), so "
                   "v360 cannot tell its files from yours")
        else:
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            why = (f"holds {len(names)} entr{'y' if len(names) == 1 else 'ies'} v360 did not write ({shown}); "
                   "v360 writes a report only into a new or empty folder, or its own report folder")
        raise OwnershipError(f"report folder {p}: {why}. Choose another --report, or move it away "
                             "(nothing was written there)")

    def claim(self) -> None:
        """check, then create the folder and its manifest if absent (safe against a concurrent claim)."""
        self.check()
        target = self.path / REPORT_MANIFEST
        if target.exists():
            return
        self.path.mkdir(parents=True, exist_ok=True)
        data = json.dumps({"created_by": "v360", "store": self.store, "files": []}, indent=1).encode("utf-8")
        if not _create_exclusive(target, data):
            self.check()  # another run claimed it first: fine if for the same store

    def begin(self) -> None:
        """Start writing a report: claim, and take as v360's own the manifest's and the journal's names."""
        self.claim()
        self.owned = set((self._manifest() or {}).get("files") or [])
        journal = self.path / REPORT_JOURNAL
        if journal.exists():
            self.owned |= {ln for ln in journal.read_text(encoding="utf-8").splitlines() if ln}
        self.written = set()
        self._journal = open(journal, "a", encoding="utf-8")

    def _target(self, rel: str) -> Path:
        parts = rel.split("/")
        if rel.startswith("/") or any(x in ("", ".", "..") for x in parts) or \
                rel in (REPORT_MANIFEST, REPORT_JOURNAL):
            raise ValueError(f"report folder {self.path}: {rel!r} is not a file name inside the report")
        return self.path.joinpath(*parts)

    def write_bytes(self, rel: str, data: bytes) -> Path:
        """Write the report file `rel` (a "/"-separated relative name) atomically; refuse, naming it,
        to replace a file v360 did not write."""
        path = self._target(rel)
        new = [r for r in (rel,) if r not in self.owned]
        for r in new:
            q = self._target(r)
            if q.exists() or q.is_symlink():
                raise OwnershipError(f"report folder {self.path}: {r} exists and was not written by v360; v360 "
                                     "never replaces it: move it away")
        if new:
            self._journal.write("".join(r + "\n" for r in new))
            self._journal.flush()
            self.owned.update(new)
        path.parent.mkdir(parents=True, exist_ok=True)
        replace_atomically(path, data, sync=False)  # an unpredictable, exclusive temp name
        self.written.add(rel)
        return path

    def write_text(self, rel: str, text: str) -> Path:
        return self.write_bytes(rel, text.encode("utf-8"))

    def finish(self) -> None:
        """End a report run: delete v360's files of earlier runs not written again, then list the
        files written now as the folder's own."""
        for rel in sorted(self.owned - self.written):
            path = self._target(rel)
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError:
                continue  # e.g. replaced by a folder: not v360's any more, left alone
            d = path.parent
            while d != self.path:  # folders v360 emptied (img/<building>/), never one with files
                try:
                    d.rmdir()
                except OSError:
                    break
                d = d.parent
        self._remove_interrupted_temps()
        record = {"created_by": "v360", "store": self.store, "files": sorted(self.written)}
        target = self.path / REPORT_MANIFEST
        replace_atomically(target, json.dumps(record, indent=0).encode("utf-8"), sync=False)
        self.close()
        (self.path / REPORT_JOURNAL).unlink(missing_ok=True)

    def _remove_interrupted_temps(self) -> None:
        """Temp files (fileio's unpredictable names) a killed report run left here: regular files
        only, never through a link (the report runs under the store's build lock: none is in flight)."""
        from .sweep import V360_TEMP

        for folder, dirs, files in os.walk(self.path):  # os.walk does not follow links by default
            for name in files:
                path = Path(folder) / name
                if V360_TEMP.fullmatch(name) and path.is_file() and not path.is_symlink():
                    path.unlink(missing_ok=True)

    def close(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None
