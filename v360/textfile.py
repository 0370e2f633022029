"""Reading a user's text file (building list, config): one place that turns 'missing', 'unreadable'
and 'not UTF-8' into a v360 error naming the file (and, for bad bytes, the line and offset)."""
from __future__ import annotations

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
