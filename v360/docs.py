"""Docs derived from the stage registry: the array table of docs/conventions.md and the stage
table (reads / writes) of docs/labels-and-layout.md.

    python -m v360.docs          # rewrite both tables between their markers, and manifests/arrays.json

The array table lists every array a shard stage writes (name, dtype and per-view shape,
`ArraySpec.doc`, the stage), in registry order; tests/test_architecture.py checks both files.
"""
from __future__ import annotations

import sys
from pathlib import Path

BEGIN = "<!-- array table: generated from the stage registry by `python -m v360.docs`; do not edit -->"
END = "<!-- end of array table -->"
STAGES_BEGIN = "<!-- stage table: generated from the stage registry by `python -m v360.docs`; do not edit -->"
STAGES_END = "<!-- end of stage table -->"
# where each generated table lives: (file, begin marker, end marker, table function name)
TABLES = (("docs/conventions.md", BEGIN, END, "array_table"),
          ("docs/labels-and-layout.md", STAGES_BEGIN, STAGES_END, "stage_table"))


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


def stage_table(registry, stages=("matte_labels", "label_remap", "crf", "edge_scan", "bottom_boundary",
                                    "validity")) -> str:
    """The markdown table of what the label/layout stages read (grouped by writing stage) and write."""
    lines = ["| stage | reads | writes |", "|---|---|---|"]
    for name in stages:
        stage = registry.get(name)
        by_owner: dict[str, list[str]] = {}
        for a in stage.inputs:
            by_owner.setdefault(registry.array_owner[a], []).append(a)
        reads = "; ".join(f"{owner}: {', '.join(arrays)}" for owner, arrays in by_owner.items())
        writes = ", ".join(f"{a.name} {a.dtype} {_shape(a.tail)}" for a in stage.outputs)
        lines.append(f"| {name} | {reads} | {writes} |")
    return "\n".join(lines)


DECLARATIONS = "manifests/arrays.json"  # what the reader checks each array's zarr.json against


def array_declarations(registry) -> str:
    """manifests/arrays.json: every shard-stage output array's declaration (store.shipped_declarations)."""
    import json

    arrays = [{"name": a.name, "stage": stage.name, "dtype": a.dtype, "tail": list(a.tail), "fill": a.fill,
               "doc": a.doc, "per_camera": a.per_camera}
              for stage in registry.stages if stage.scope == "shard" for a in stage.outputs]
    note = "generated from the stage registry by `python -m v360.docs`; do not edit"
    return json.dumps({"note": note, "arrays": arrays}, indent=1, default=float) + "\n"


def table_in(text: str, begin: str = BEGIN, end: str = END) -> str:
    """The generated table as it stands in a document (between the markers)."""
    if begin not in text or end not in text:
        raise ValueError("no generated table (markers missing)")
    return text.split(begin, 1)[1].split(end, 1)[0].strip()


def rewrite(path: str | Path, table: str, begin: str = BEGIN, end: str = END) -> bool:
    """Replace the table between the markers in `path`; True if the file changed."""
    p = Path(path)
    text = p.read_text(encoding="utf-8")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    new = f"{head}{begin}\n{table}\n{end}{tail}"
    if new != text:
        p.write_text(new, encoding="utf-8")
    return new != text


def main(argv: list[str] | None = None) -> int:
    from v360.product import default_registry

    root = Path(argv[0]) if argv else Path(".")
    registry = default_registry()
    for rel, begin, end, func in TABLES:
        changed = rewrite(root / rel, globals()[func](registry), begin, end)
        print(f"{rel}: {'rewritten' if changed else 'up to date'}")
    path, text = root / DECLARATIONS, array_declarations(registry)
    changed = not path.exists() or path.read_text(encoding="utf-8") != text
    if changed:
        path.write_text(text, encoding="utf-8")
    print(f"{DECLARATIONS}: {'rewritten' if changed else 'up to date'}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
