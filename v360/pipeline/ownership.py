"""Store location ownership: v360 writes only into a location it created or marked as its own.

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
import uuid
from pathlib import Path

from v360.errors import OwnershipError  # noqa: F401 - re-exported

from .state import OWNER_FILE, STATE_DIR

ZARR_V2_FILES = (".zgroup", ".zarray", ".zattrs", ".zmetadata")
# Files v360 itself may leave in a location while another v360 process is creating the store.
_OWN_TRANSIENT_PREFIXES = (".v360-write-test-",)


def _is_url(location: str) -> bool:
    return "://" in location and not location.startswith("file://")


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
    if _is_url(location):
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
        p = Path(location.removeprefix("file://"))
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
    if _is_url(location):
        import fsspec

        fs, path = fsspec.core.url_to_fs(location)
        target = f"{path.rstrip('/')}/{OWNER_FILE}"
        if not fs.exists(target):
            fs.makedirs(f"{path.rstrip('/')}/{STATE_DIR}", exist_ok=True)
            fs.pipe_file(target, data)  # object stores have no exclusive create; last writer wins (same content)
        return
    p = Path(location.removeprefix("file://"))
    target = p / OWNER_FILE
    if target.exists():
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".owner.json.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, target)  # exclusive: never replaces an owner file another process wrote
        except FileExistsError:
            pass
    finally:
        tmp.unlink(missing_ok=True)
