"""Remove the temp files a killed run left in a local store (called by a run that holds the build lock).

An atomic write goes to a temp file, then is renamed into place. A `kill -9` between the two leaves
the temp file behind. Only two names are v360's or zarr's temps, and only those are removed:

- zarr's LocalStore: `<stem>.<32 hex>.partial` beside the key it was writing (`Path.with_suffix`
  of the key's file name: `zarr.json` -> `zarr.<hex>.partial`, chunk `0` -> `0.<hex>.partial`), anywhere
  in the zarr hierarchy, i.e. not under v360's state folder `_v360/`, where zarr never writes;
- v360's own (`fileio.temp_name`: `store.write_json`, `ownership._create_exclusive`, every file of
  an owned folder): `.<name>.<32 hex>.tmp`.

Only regular files are removed (a symlink or folder with such a name is not one of these temps), and
only in a store that is v360's own, under its build lock, so no other v360 run is writing it (the
one file another run may write before it asks for the lock, a new store's owner file, tolerates its
temp file vanishing: `ownership._create_exclusive`).
fsspec URL stores are not swept. The report and export folders (ownership.OwnedFolder) are swept by
the same code for v360's temps alone (`zarr_store=False`).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from v360.fileio import TEMP_NAME  # fileio.temp_name: f".{name}.{32 hex}.tmp"
from v360.pipeline.io.files import STATE_DIR

ZARR_PARTIAL = re.compile(r".+\.[0-9a-f]{32}\.partial")  # zarr.storage._local._atomic_write (zarr 3.1)


def _temp_files(folder: str, state_dir: str | None):
    """Paths of the temp files under `folder` (recursive, never following symlinks); state_dir: the
    store's `_v360` folder, or None when `folder` is inside it (outside the zarr hierarchy)."""
    try:
        entries = list(os.scandir(folder))
    except OSError:  # vanished or unreadable: nothing of ours to remove there
        return
    for e in entries:
        try:
            if e.is_dir(follow_symlinks=False):
                yield from _temp_files(e.path, None if e.path == state_dir else state_dir)
            elif e.is_file(follow_symlinks=False) and (
                    TEMP_NAME.fullmatch(e.name) or (state_dir is not None and ZARR_PARTIAL.fullmatch(e.name))):
                yield e.path
        except OSError:
            continue


def remove_interrupted_temps(store_root: Path, *, zarr_store: bool = True) -> int:
    """Delete the temp files of interrupted writes under the local store `store_root`; returns how many.
    zarr_store=False: a folder of v360's that is no zarr store (the report, an export): only v360's temps.

    The caller must hold the store's build lock (another run's in-flight temp files would be removed
    otherwise; an owned folder: the one run writing it). A file that cannot be removed is left (it is
    ignored by every reader anyway).
    """
    removed = 0
    state_dir = os.path.join(str(store_root), STATE_DIR) if zarr_store else None
    for path in _temp_files(str(store_root), state_dir):
        try:
            os.unlink(path)
            removed += 1
        except OSError:
            pass
    return removed
