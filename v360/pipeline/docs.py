"""Docs derived from the stage registry: the array table of docs/conventions.md.

    python -m v360.pipeline.docs docs/conventions.md     # rewrite the table between the markers

The table lists every array a shard stage writes (name, dtype and per-view shape, `ArraySpec.doc`,
the stage), in registry order; tests/test_architecture.py checks the file against the registry.
"""
from __future__ import annotations

import sys
from pathlib import Path

BEGIN = "<!-- array table: generated from the stage registry by `python -m v360.pipeline.docs`; do not edit -->"
END = "<!-- end of array table -->"


def _shape(tail: tuple) -> str:
    if not tail:
        return "()"
    if len(tail) == 1:
        return f"({tail[0]},)"
    return "(" + ", ".join(str(t) for t in tail) + ")"


def array_table(registry) -> str:
    """The markdown table of every shard-stage output array (one line per array)."""
    lines = ["| name | dtype, per-view shape | meaning | stage |", "|---|---|---|---|"]
    for stage in registry.stages:
        for a in stage.outputs:
            lines.append(f"| {a.name} | {a.dtype} {_shape(a.tail)} | {a.doc} | {stage.name} |")
    return "\n".join(lines)


def table_in(text: str) -> str:
    """The generated table as it stands in a document (between the markers)."""
    if BEGIN not in text or END not in text:
        raise ValueError("no generated array table (markers missing)")
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip()


def rewrite(path: str | Path, registry) -> bool:
    """Replace the table between the markers in `path`; True if the file changed."""
    p = Path(path)
    text = p.read_text(encoding="utf-8")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{BEGIN}\n{array_table(registry)}\n{END}{tail}"
    if new != text:
        p.write_text(new, encoding="utf-8")
    return new != text


def main(argv: list[str] | None = None) -> int:
    from .registry import default_registry

    args = sys.argv[1:] if argv is None else argv
    for path in args or ["docs/conventions.md"]:
        print(f"{path}: {'rewritten' if rewrite(path, default_registry()) else 'up to date'}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
