"""Tiny file API over a local directory or an fsspec URL: what the store, its markers and the reader
read and write besides zarr's own objects."""
from __future__ import annotations

import json
import os
import shutil
import stat as stat_mode
from typing import Any

import numpy as np

from v360.errors import StoreLinkError
from v360.fileio import local_path, replace_atomically

STATE_DIR = "_v360"  # v360's own folder in a store, beside zarr's hierarchy (its layout: state/state.py)


class Unparsable:
    """A state file that is there but is no JSON (torn, truncated, foreign bytes): read_state_json's
    answer for it, so a caller can call it damage instead of mistaking it for an absent file."""

    __slots__ = ("problem",)

    def __init__(self, problem: str):
        self.problem = problem

    def __eq__(self, other) -> bool:
        return isinstance(other, Unparsable) and other.problem == self.problem

    def __repr__(self) -> str:
        return f"Unparsable({self.problem!r})"


def parse_state_json(data: bytes | str):
    """The JSON value of a state file's bytes, or Unparsable saying why it is none."""
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
    except UnicodeDecodeError as e:
        return Unparsable(f"is not UTF-8 text ({e.reason} at byte {e.start})")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        what = "is empty" if not text.strip() else f"is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})"
        return Unparsable(what)


class Files:
    """Tiny file API over a local directory or an fsspec URL (for markers and the reader); file:// URLs
    are local paths. Locally, no path is read, written, deleted or listed through a symbolic link
    below the root (StoreLinkError, naming it: `refuse_link`)."""

    def __init__(self, root: str):
        self.root = root
        base = local_path(root)
        self.local = base is not None
        if base is not None:
            self.base = base
        else:
            import fsspec

            self.fs, self.base_path = fsspec.core.url_to_fs(root)

    def _p(self, rel: str):
        if self.local:
            self.refuse_link(rel)
            return self.base / rel
        return f"{self.base_path.rstrip('/')}/{rel}"

    def link_below(self, rel: str) -> tuple[str, str] | None:
        """(path relative to the root, its target) of the first folder or file on the path `rel`
        (`rel` itself included) that is a symbolic link; None when none is (object stores have none).
        One lstat per path component, never following one."""
        if not self.local:
            return None
        path, parts = str(self.base), [p for p in rel.split("/") if p]
        for i, part in enumerate(parts):
            path = os.path.join(path, part)
            try:
                st = os.lstat(path)
            except OSError:  # absent from here on: nothing below it can be a link
                return None
            if stat_mode.S_ISLNK(st.st_mode):
                try:
                    target = os.readlink(path)
                except OSError:
                    target = "?"
                return "/".join(parts[:i + 1]), target
            if not stat_mode.S_ISDIR(st.st_mode):
                return None
        return None

    def refuse_link(self, rel: str) -> None:
        """Raise StoreLinkError, naming the link and its target, when the path `rel` goes through one."""
        link = self.link_below(rel)
        if link is not None:
            raise StoreLinkError(link_message(self.root, *link))

    def read_json(self, rel: str) -> dict | None:
        try:
            if self.local:
                text = self._p(rel).read_text(encoding="utf-8")
            else:
                text = self.fs.cat_file(self._p(rel)).decode("utf-8")
        except (FileNotFoundError, NotADirectoryError):
            return None
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return None  # a torn or foreign file never counts as a marker

    def read_state_json(self, rel: str):
        """A state file's JSON value (any type), None if there is no file, Unparsable if it is no JSON."""
        data = self.read_bytes(rel)
        return None if data is None else parse_state_json(data)

    def read_bytes(self, rel: str) -> bytes | None:
        """The bytes of the file `rel`, None if there is none."""
        try:
            if self.local:
                return self._p(rel).read_bytes()
            return self.fs.cat_file(self._p(rel))
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            return None

    def size(self, rel: str) -> int | None:
        """Size in bytes of the file `rel`, None if there is none (or it is not a regular file)."""
        try:
            if self.local:
                st = os.stat(self._p(rel))
                return st.st_size if stat_mode.S_ISREG(st.st_mode) else None
            info = self.fs.info(self._p(rel))
            return int(info["size"]) if info.get("type", "file") == "file" else None
        except (FileNotFoundError, NotADirectoryError):
            return None

    def signature(self, rel: str):
        """(inode, mtime_ns, size) of a local file, None if absent or on fsspec stores: a file
        replaced by a rename gets a new one."""
        if not self.local:
            return None
        try:
            st = os.stat(self._p(rel))
        except OSError:
            return None
        return st.st_ino, st.st_mtime_ns, st.st_size

    def list_dirs(self, rel: str) -> list[str]:
        """Names of the folders directly under `rel`, and locally of the links there (never followed)."""
        try:
            if self.local:
                with os.scandir(self._p(rel)) as it:  # a link is listed: using it names it (refuse_link)
                    return sorted(e.name for e in it if e.is_dir(follow_symlinks=False) or e.is_symlink())
            return sorted(p["name"].rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(self._p(rel), detail=True)
                          if p.get("type") == "directory")
        except (FileNotFoundError, NotADirectoryError):
            return []

    def exists(self, rel: str) -> bool:
        return self.size(rel) is not None

    def write_json(self, rel: str, obj: Any) -> bytes:
        """Write `obj` as JSON (write_bytes); returns the bytes written."""
        data = json.dumps(obj, indent=1, sort_keys=True, default=json_default).encode("utf-8")
        self.write_bytes(rel, data)
        return data

    def write_bytes(self, rel: str, data: bytes, sync: bool = True) -> None:
        """Replace the file `rel` whole: a temp file renamed over it locally, one PUT on object stores."""
        if self.local:
            path = self._p(rel)
            path.parent.mkdir(parents=True, exist_ok=True)
            replace_atomically(path, data, sync=sync)
        else:
            self.fs.pipe_file(self._p(rel), data)

    def delete(self, rel: str) -> None:
        try:
            if self.local:
                self._p(rel).unlink()
            else:
                self.fs.rm_file(self._p(rel))
        except FileNotFoundError:
            pass

    def delete_tree(self, rel: str) -> None:
        if self.local:
            shutil.rmtree(self._p(rel), ignore_errors=True)
        else:
            try:
                self.fs.rm(self._p(rel), recursive=True)
            except FileNotFoundError:
                pass

    def list_json(self, rel: str) -> list[str]:
        """Names of the *.json files directly under `rel` (no temp files)."""
        try:
            if self.local:
                names = os.listdir(self._p(rel))
            else:
                names = [p.rsplit("/", 1)[-1] for p in self.fs.ls(self._p(rel), detail=False)]
        except (FileNotFoundError, NotADirectoryError):
            return []
        return sorted(n for n in names if is_state_json(n))

    def list_tree_json(self, rel: str) -> list[str]:
        """Paths (relative to the root) of every *.json file anywhere under `rel`, temp files left out:
        one directory walk locally, one (paged) listing on an object store."""
        out = []
        if self.local:
            top = self._p(rel)
            for d, dirs, names in os.walk(top):  # never into a link: a linked folder is named
                sub = os.path.relpath(d, self.base).replace(os.sep, "/")
                for name in dirs:
                    if os.path.islink(os.path.join(d, name)):
                        self.refuse_link(f"{sub}/{name}")
                out += [f"{sub}/{n}" for n in names if is_state_json(n)]
            return sorted(out)
        base = self.base_path.rstrip("/") + "/"
        try:
            found = self.fs.find(self._p(rel))
        except (FileNotFoundError, NotADirectoryError):
            return []
        under = base + rel.strip("/") + "/"
        for path in found:
            name = path.rsplit("/", 1)[-1]
            if path.startswith(under) and is_state_json(name):
                out.append(path[len(base):])
        return sorted(out)

    def read_many_json(self, rels: list[str], threads: int = 16) -> dict:
        """{rel: its JSON value, None where the file is gone, Unparsable where it is no JSON} of many
        small state files, read concurrently (an object store's latency is paid once per batch, not
        once per file)."""
        if not rels:
            return {}
        if self.local:
            from concurrent.futures import ThreadPoolExecutor

            def read_part(part: list[str]) -> list[tuple[str, object]]:
                return [(rel, self.read_state_json(rel)) for rel in part]

            out_local: dict[str, dict | None] = {}
            with ThreadPoolExecutor(max_workers=threads) as pool:  # one job per thread, not per file
                for part in pool.map(read_part, [rels[i::threads] for i in range(threads)]):
                    out_local.update(part)
            return {rel: out_local[rel] for rel in rels}
        out: dict = dict.fromkeys(rels)
        for rel, data in self.read_many_bytes(rels).items():
            out[rel] = parse_state_json(data)
        return out

    def read_many_bytes(self, rels: list[str]) -> dict[str, bytes]:
        """{rel: bytes} of those of `rels` that could be read, fetched concurrently (object stores)."""
        paths = {self._p(r): r for r in rels}
        blobs = self.fs.cat(list(paths), on_error="omit") if rels else {}
        found = {paths.get(path) or paths.get(path.split("://", 1)[-1]): data for path, data in blobs.items()}
        return {rel: data for rel, data in found.items() if rel is not None and isinstance(data, bytes)}


def link_message(root: str, rel: str, target: str) -> str:
    """What is said of a link inside a store, by the build, --status, --verify and the reader."""
    return (f"store {root}: {rel} is a symbolic link (to {target}): damaged. v360 never reads, writes or "
            f"deletes through a link inside its store; move what it points to into the store in its place "
            f"(remove the link, move {target} to {root.rstrip('/')}/{rel}), then run v360-build again")


def link_problems(files, rels) -> list[str]:
    """The links (link_message, each once) on the paths `rels` of a Files-like object (object stores:
    none)."""
    below = getattr(files, "link_below", None)
    found = dict.fromkeys(link for link in map(below, rels) if link is not None) if below else {}
    return [link_message(files.root, *link) for link in found]


def is_state_json(name: str) -> bool:
    """Whether a file name is a state file to read (a marker, a failure record): *.json, not a temp
    or hidden file (fileio.TEMP_NAME and every dot file are left out)."""
    return name.endswith(".json") and not name.startswith(".")


def json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    return str(o)
