"""Ownership: v360 writes only into a location it created or marked as its own (the store, the report).

A location is v360's own when it holds `_v360/owner.json` (written when v360 creates the store, before
anything else) or, for stores made before that file existed, a `zarr.json` whose attributes carry
`v360_schema`. `claim_location` refuses, before any work and naming the path, every other existing
non-empty location: a zarr v2 store (`.zgroup`/`.zarray`/`.zattrs`), a zarr v3 store without the v360
schema, a plain directory with files, or a file. It never deletes or moves anything it finds there.
"""
from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from pathlib import Path

from v360.errors import OwnershipError, V360Error  # noqa: F401 - OwnershipError re-exported
from v360.fileio import local_path, open_new_temp, replace_atomically
from v360.pipeline.io.files import Files
from v360.pipeline.io.sweep import remove_interrupted_temps
from v360.pipeline.state.state import OWNER_FILE, STATE_DIR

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
    Files(str(p)).refuse_link(OWNER_FILE)  # the state folder a link: nothing is written through it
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
            # Our temp file was removed by the run holding the store's lock (pipeline/io/sweep.py), which
            # created the target before it locked: the target exists, as with FileExistsError.
            if target.exists():
                return False
            raise
        return True
    finally:
        tmp.unlink(missing_ok=True)


# ============================================================================ owned folders


class OwnedFolder:
    """A local folder v360 writes files into (the report, an export), and the only files in it that
    v360 may replace or delete.

    Owned = holds the subclass's MANIFEST ({"created_by": "v360", ...its identity, "files": [...]},
    created exclusively when v360 claims a new or empty folder); `refusal` says when a manifest found
    there is for another use. A run (`begin`, `write`, `finish`) replaces only files v360 wrote
    (listed in the manifest or the JOURNAL), creates new ones only where nothing exists, and writes
    each through fileio.replace_atomically (one temp-name convention: fileio.temp_name). A name is
    appended to the JOURNAL ({"path", "sha256"} lines) before its file is created, so after a crash
    the next run knows it as its own. `finish` (remove_unwritten: delete the listed files not written
    again, and the folders that became empty) and `close` after an error both remove the temp files
    an interrupted write left (pipeline/io/sweep.py, never through a link); `finish` lists the files in
    the manifest and drops the journal (unless KEEP_JOURNAL).
    A user's file anywhere in the folder is never touched. Relative names are validated.
    """

    MANIFEST = ""
    JOURNAL = ""
    RESERVED: tuple[str, ...] = ()  # top-level names a subtype keeps for its own bookkeeping: never files
    WHAT = "folder"  # how messages name it
    OPTION = "--out"  # the option that chooses it
    CONTENT = "files"  # what it holds ("a report")
    KEEP_JOURNAL = False  # keep the journal after finish (the export's documented list of files and sha256)
    error: type[V360Error] = OwnershipError

    def __init__(self, path, identity: dict):
        self.path = Path(path)
        self.identity = dict(identity)
        self.owned: set[str] = set()
        self.written: set[str] = set()
        self.skipped: set[str] = set()  # files that already held what write_bytes(skip_same=True) had
        self._journal = None

    # ---- what the subclass decides
    def is_v360_manifest(self, m: dict) -> bool:
        return m.get("created_by") == "v360"

    def refusal(self, m: dict) -> str | None:
        """Why a v360 manifest found here is not this folder's (None: it is)."""
        return None

    def foreign_why(self, names: list[str]) -> str:
        """Why a non-empty folder without a manifest of v360's is refused."""
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        return (f"holds {len(names)} entr{'y' if len(names) == 1 else 'ies'} v360 did not write ({shown}); "
                f"v360 writes {self.CONTENT} only into a new or empty folder, or its own {self.WHAT}")

    def not_ours(self, rel: str) -> str:
        """The refusal to replace the file `rel`, which v360 did not write."""
        return f"{self.WHAT} {self.path}: {rel} exists and was not written by v360; v360 never replaces it: move it away"

    # ---- ownership
    def manifest(self) -> dict | None:
        try:
            m = json.loads((self.path / self.MANIFEST).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return m if isinstance(m, dict) and self.is_v360_manifest(m) else None

    def check(self) -> None:
        """Raise self.error, naming the folder, unless it is absent, empty or this folder of v360's
        (reads only)."""
        p = self.path
        if not p.exists() and not p.is_symlink():
            return
        if not p.is_dir():
            raise self.error(f"{self.WHAT} {p}: is a file, not a folder; choose another {self.OPTION}")
        m = self.manifest()
        if m is not None:
            why = self.refusal(m)
            if why:
                raise self.error(f"{self.WHAT} {p}: {why}")
            return
        names = sorted(os.listdir(p))
        if names:
            raise self.error(f"{self.WHAT} {p}: {self.foreign_why(names)}. Choose another {self.OPTION}, or move "
                             "it away (nothing was written there)")

    def claim(self) -> None:
        """check, then create the folder and its manifest if absent (safe against a concurrent claim)."""
        self.check()
        target = self.path / self.MANIFEST
        if target.exists():
            return
        self.path.mkdir(parents=True, exist_ok=True)
        record = {"created_by": "v360", **self.identity, "created": time.time(), "files": []}
        data = json.dumps(record, indent=1).encode("utf-8")
        if not _create_exclusive(target, data):
            self.check()  # another run claimed it first: fine if for the same use

    def begin(self) -> None:
        """Start writing: claim, and take as v360's own the manifest's and the journal's names."""
        self.claim()
        self.owned = set(_file_names((self.manifest() or {}).get("files")))
        journal = self.path / self.JOURNAL
        text = journal.read_text(encoding="utf-8") if journal.exists() else ""
        self.owned |= set(_journal_names(text))
        self.written, self.skipped = set(), set()
        self._journal = open(journal, "a", encoding="utf-8")
        if text and not text.endswith("\n"):  # a line cut short by a kill: the next name starts a line
            self._journal.write("\n")
        self.fold_side_journals()

    def fold_side_journals(self) -> None:
        """Called with the journal open, at the end of `begin` and before `close` closes it: a subtype
        takes into the journal the names its own writers recorded beside it (the export's part
        journals, RESERVED). Nothing by default."""

    # ---- writing
    def target(self, rel: str) -> Path:
        """The path of the file `rel` ("/"-separated, inside the folder); ValueError for anything else."""
        parts = rel.split("/")
        if rel.startswith("/") or any(x in ("", ".", "..") for x in parts) or rel in (self.MANIFEST, self.JOURNAL) \
                or parts[0] in self.RESERVED:
            raise ValueError(f"{self.WHAT} {self.path}: {rel!r} is not a file name inside it")
        return self.path.joinpath(*parts)

    def write(self, rel: str, data: bytes, *, skip_same: bool = False) -> str:
        """Write the file `rel` atomically -> "written"; refuse (self.error, naming it) to replace a
        file v360 did not write, or anything but a regular file. skip_same: a file that already holds
        exactly `data` is left as it is -> "skipped" (resuming)."""
        path = self.target(rel)
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise self.error(f"{path}: exists and is not a regular file; not overwriting it")
        if skip_same and path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
            self.skipped.add(rel)
            return "skipped"
        if rel not in self.owned and path.exists():
            raise self.error(self.not_ours(rel))
        self._journal.write(json.dumps({"path": rel, "sha256": hashlib.sha256(data).hexdigest()}) + "\n")
        self._journal.flush()  # before the file exists: after a crash the next run knows it as its own
        self.owned.add(rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        replace_atomically(path, data, sync=False)  # an unpredictable, exclusive temp name
        self.written.add(rel)
        return "written"

    def write_bytes(self, rel: str, data: bytes) -> Path:
        self.write(rel, data)
        return self.target(rel)

    def write_text(self, rel: str, text: str) -> Path:
        return self.write_bytes(rel, text.encode("utf-8"))

    def finish(self, *, remove_unwritten: bool) -> None:
        """End a run: with remove_unwritten, delete v360's files of earlier runs not written again;
        then list the files that are v360's in the manifest and drop the journal."""
        kept = self.written | (self.skipped & self.owned)  # a skipped file v360 did not write never becomes its own
        if remove_unwritten:
            for rel in sorted(self.owned - kept):
                self._remove(rel)
        else:
            kept |= self.owned
        remove_interrupted_temps(self.path, zarr_store=False)
        record = {**(self.manifest() or {}), "created_by": "v360", **self.identity, "files": sorted(kept)}
        replace_atomically(self.path / self.MANIFEST, json.dumps(record, indent=0).encode("utf-8"), sync=False)
        self._close_journal()
        if not self.KEEP_JOURNAL:
            (self.path / self.JOURNAL).unlink(missing_ok=True)

    def _remove(self, rel: str) -> None:
        path = self.target(rel)
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            return  # e.g. replaced by a folder: not v360's any more, left alone
        d = path.parent
        while d != self.path:  # folders v360 emptied (img/<building>/), never one with files
            try:
                d.rmdir()
            except OSError:
                break
            d = d.parent

    def close(self) -> None:
        """After finish a no-op; after an error, close the journal (it keeps the names written) and
        remove the temp files an interrupted write left."""
        if self._journal is not None:
            self.fold_side_journals()
            self._close_journal()
            if self.path.is_dir():
                remove_interrupted_temps(self.path, zarr_store=False)

    def _close_journal(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None


def _file_names(files) -> list[str]:
    """The names a manifest lists (a list of names; older export markers list none)."""
    return [f for f in files if isinstance(f, str)] if isinstance(files, list) else []


def _journal_names(text: str) -> list[str]:
    """The names in a journal: JSON lines {"path", "sha256"}, or plain names (report journals of older
    versions). A line cut short by a crash names no file that was renamed into place yet, and is skipped."""
    out = []
    for line in text.splitlines():
        if line.startswith("{"):
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("path"), str):
                out.append(rec["path"])
        elif line:
            out.append(line)
    return out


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


class ReportFolder(OwnedFolder):
    """The QA report folder of one store (an OwnedFolder whose manifest names the store). A report run
    (`begin`, `write_*`, `finish`) deletes at the end the files of earlier reports it did not write
    again; a user's file in the folder, in `img/` or in `b/` is never touched."""

    MANIFEST, JOURNAL, WHAT, OPTION, CONTENT = REPORT_MANIFEST, REPORT_JOURNAL, "report folder", "--report", "a report"

    def __init__(self, path, store_location: str):
        self.store = store_identity(store_location)
        super().__init__(path, {"store": self.store})

    def refusal(self, m: dict) -> str | None:
        if m.get("store") != self.store:
            return (f"holds the report of another store ({m.get('store')}); a report folder belongs to one "
                    "store. Choose another --report (nothing was written there)")
        return None

    def foreign_why(self, names: list[str]) -> str:
        if LEGACY_REPORT_MARK in names:
            return (f"holds a report of an older v360 ({LEGACY_REPORT_MARK} without a list of its files), so "
                    "v360 cannot tell its files from yours")
        return super().foreign_why(names)

    def finish(self) -> None:
        super().finish(remove_unwritten=True)
