"""File IO in one place: whether a location is a local path or an fsspec URL (`local_path`);
reading a user's text file (building list, config), turning 'missing', 'unreadable' and 'not UTF-8'
into a v360 error naming the file (and, for bad bytes, the line and offset); and replacing a file of
v360's atomically, leaving no temp file when the write fails."""
from __future__ import annotations

import os
import re
import secrets
from pathlib import Path

from .errors import V360Error


def local_path(location: str | os.PathLike) -> Path | None:
    """The local path a location names (a plain path, or a file:// URL), or None for an fsspec URL
    of any other scheme (an object store: no local file, lock or sweep applies there)."""
    loc = os.fspath(location)
    if "://" in loc and not loc.startswith("file://"):
        return None
    return Path(loc.removeprefix("file://"))


def read_user_text(path: str | Path, what: str, error: type[V360Error], hint: str) -> str:
    """The UTF-8 text of `path`. `what` names the file in messages ("building list", "config file");
    `error` is the class raised; `hint` ends the not-UTF-8 message (what the user should do)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise error(f"{what} {p}: not found") from None
    except OSError as e:
        raise error(f"{what} {p}: cannot be read ({e.strerror or e})") from None
    try:
        return data.decode("utf-8").removeprefix("\ufeff")  # a UTF-8 BOM (some editors write one) is no content
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise error(f"{what} {p}, line {line}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset "
                    f"{e.start}); {hint}") from None


TEMP_SUFFIX = ".tmp"  # temp names: f".{target name}.{32 hex}.tmp"
TEMP_NAME = re.compile(r"\..+\.[0-9a-f]{32}\.tmp")  # what temp_name gives (pipeline/io/sweep.py removes them)


def temp_name(target: Path) -> Path:
    """An unpredictable temp name beside `target` (in its own folder, so the rename is atomic)."""
    return target.with_name(f".{target.name}.{secrets.token_hex(16)}{TEMP_SUFFIX}")


def replace_atomically(target: Path, data: bytes, *, sync: bool) -> None:
    """Write `data` to a new temp file beside `target` (fsync'ed when `sync`), then rename it over
    `target`. The temp file gets an unpredictable name and is created with O_CREAT|O_EXCL|O_NOFOLLOW,
    so nothing planted at a temp name (a symlink, a file) is ever followed or written through; the
    rename replaces a link at `target` itself, never what it points to. On an OSError (e.g. disk
    full) the temp file is removed and the error names `target`."""
    target = Path(target)
    tmp, f = open_new_temp(target)
    try:
        with f:
            f.write(data)
            if sync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, f"{e.strerror or e} (writing {target})") from None


def open_new_temp(target: Path):
    """(temp path, binary file open for writing): a new file under an unpredictable name beside
    `target`, created with O_CREAT|O_EXCL|O_NOFOLLOW (mode 0644 less the umask). The caller renames
    or removes it. OSError names `target`."""
    target = Path(target)
    tmp = temp_name(target)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(tmp, flags, 0o644)
    except OSError as e:
        raise OSError(e.errno, f"{e.strerror or e} (writing {target})") from None
    return tmp, os.fdopen(fd, "wb")
