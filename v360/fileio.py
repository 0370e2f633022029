"""File IO in one place: reading a user's text file (building list, config), turning 'missing',
'unreadable' and 'not UTF-8' into a v360 error naming the file (and, for bad bytes, the line and
offset); and replacing a file of v360's atomically, leaving no temp file when the write fails."""
from __future__ import annotations

import os
from pathlib import Path

from .errors import V360Error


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
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise error(f"{what} {p}, line {line}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset "
                    f"{e.start}); {hint}") from None


def replace_atomically(target: Path, tmp: Path, data: bytes, *, sync: bool) -> None:
    """Write `data` to `tmp` (fsync'ed when `sync`), then rename it over `target`. On an OSError
    (e.g. disk full) `tmp` is removed and the error names `target`."""
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if sync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, f"{e.strerror or e} (writing {target})") from None
