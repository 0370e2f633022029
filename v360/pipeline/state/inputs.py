"""The input fingerprint of a source task: the sha256 of every file a building is made from
(`input_identity`), with its per-file hash cache `InputHashes` (the store's `_v360/input-hashes.json`).

One replaceable piece: the keys of source tasks (pipeline/state/state.py `expected_tasks`) take what it gives.
"""
from __future__ import annotations

import hashlib
import os
import stat as stat_mode
import time

from v360.pipeline.state.state import INPUT_HASHES


def input_identity(sources, source: str, building_id: str, data_root: str | None,
                   hashes: "InputHashes | None" = None) -> dict | None:
    """Identity of a building's input files; enters the keys of source stages (no upstream).

    {file name relative to the building folder: "sha256:<hex>" of its bytes, or None if absent}, for
    every file `sources.input_paths` names, so any edit of any input (even one that keeps the size)
    makes that building's source tasks stale, and the reason names the file. hashes: the store's
    cache (an unchanged file is not read again); None hashes every file. Sources without
    input_paths but with input_fingerprint (test doubles naming no real files) give that instead;
    neither -> None.
    """
    paths_of = getattr(sources, "input_paths", None)
    if paths_of is None:
        fingerprint = getattr(sources, "input_fingerprint", None)
        return fingerprint(source, building_id, data_root) if fingerprint else None
    hashes = hashes if hashes is not None else InputHashes(None)
    return {name: hashes.digest(path) for name, path in sorted(paths_of(source, building_id, data_root).items())}


def sha256_file(path) -> str:
    """"sha256:<hex>" of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return "sha256:" + h.hexdigest()


class InputHashes:
    """sha256 of input files, cached per file (absolute path) by (size, mtime_ns, inode).

    The cache is `_v360/input-hashes.json` of the store (`files`: store.Files-like, or None for no
    cache); `save` writes it atomically (temp + rename) when an entry changed. Only a run holding the
    build lock saves; --status and --dry-run use it read-only. An entry is trusted only if its file
    was last modified more than RACY_NS before it was hashed: a file rewritten within the file
    system's timestamp granularity of being hashed could keep its (size, mtime_ns, inode), so such an
    entry is hashed again next time (as git does for "racily clean" files). What the cache cannot
    see: an edit that restores size, mtime and inode (e.g. `touch -r` afterwards); `--rerun` then.
    """

    RACY_NS = 2_000_000_000

    def __init__(self, files=None):
        self.files = files
        saved = files.read_json(INPUT_HASHES) if files is not None else None
        ok = isinstance(saved, dict) and saved.get("version") == 1 and isinstance(saved.get("files"), dict)
        self.entries: dict[str, dict] = dict(saved["files"]) if ok else {}
        self.changed = False

    def digest(self, path) -> str | None:
        """"sha256:<hex>" of the file at `path`, or None if it is not a regular file."""
        key = os.path.abspath(path)
        try:
            before = os.stat(key)
        except (FileNotFoundError, NotADirectoryError):
            return None
        if not stat_mode.S_ISREG(before.st_mode):
            return None
        sig = [before.st_size, before.st_mtime_ns, before.st_ino]
        e = self.entries.get(key)
        if e is not None and e.get("stat") == sig and e.get("hashed_ns", 0) - before.st_mtime_ns > self.RACY_NS:
            return e["sha256"]
        hashed_ns = time.time_ns()
        digest = sha256_file(key)
        after = os.stat(key)
        if [after.st_size, after.st_mtime_ns, after.st_ino] == sig:  # not changed while being read
            self.entries[key] = {"stat": sig, "sha256": digest, "hashed_ns": hashed_ns}
            self.changed = True
        return digest

    def save(self) -> None:
        """Write the cache if an entry changed, dropping entries of files that no longer exist."""
        if self.changed and self.files is not None:
            self.entries = {k: e for k, e in self.entries.items() if os.path.exists(k)}
            self.files.write_json(INPUT_HASHES, {"version": 1, "files": self.entries})
            self.changed = False
