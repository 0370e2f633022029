"""Structural classes for the report: names, colours and the layout palette."""
from __future__ import annotations

import hashlib
import importlib.resources
from dataclasses import dataclass

import numpy as np

from v360.labels.tables import tsv_lines

from . import qa


# ============================================================================ structural classes


@dataclass(frozen=True)
class ClassTable:
    """Structural class ids -> name, layout class and report colour (tolerant of a missing table)."""

    names: dict
    colors: dict
    note: str = ""

    def palette(self) -> np.ndarray:
        pal = np.full((256, 3), 128, np.uint8)  # unknown ids: grey
        pal[0] = 0
        for i, c in self.colors.items():
            if 0 <= i < 256:
                pal[i] = c
        return pal

    def name(self, i: int) -> str:
        return self.names.get(int(i), f"id {int(i)} (not in the table)")


def parse_class_table(text: str) -> ClassTable:
    """Parse structural_classes.tsv (id, name, layout, color, ...) for display: the report must render
    whatever the table holds, so bad lines are skipped and counted, not fatal (the label_remap stage
    reads the same table strictly). Tokenized by v360.labels.tsv_lines, like every table."""
    header, body = tsv_lines("\n".join(ln for ln in text.splitlines() if not ln.startswith("#")))
    if not header:
        return ClassTable({}, {}, "structural class table is empty")
    head = [h.lower() for h in header]
    if "id" not in head or "name" not in head:
        return ClassTable({}, {}, "structural class table has no id/name header")
    names, colors, skipped = {}, {}, 0
    for _line, fields in body:
        cells = dict(zip(head, (c.strip() for c in fields)))
        try:
            i = int(cells.get("id", ""))
        except ValueError:
            skipped += 1
            continue
        names[i] = cells.get("name") or f"class {i}"
        colors[i] = qa.hex_rgb(cells.get("color", ""), default=_fallback_color(i))
    return ClassTable(names, colors, f"{skipped} malformed line(s) skipped" if skipped else "")


def _fallback_color(i: int) -> tuple[int, int, int]:
    h = hashlib.sha1(str(i).encode()).digest()
    return 64 + h[0] % 192, 64 + h[1] % 192, 64 + h[2] % 192


def load_class_table() -> ClassTable:
    try:
        text = (importlib.resources.files("v360.manifests") / "structural_classes.tsv").read_text(encoding="utf-8")
    except (FileNotFoundError, OSError, ModuleNotFoundError) as e:
        return ClassTable({0: "void"}, {0: (0, 0, 0)}, f"structural_classes.tsv not available ({e})")
    return parse_class_table(text)


def layout_palette(classes: ClassTable | None = None) -> np.ndarray:
    """Layout class colours (own, strongly distinct: the structural wall and ceiling colours are too
    alike for a 3-class map): 0 none black, 1 ceiling, 2 wall, 3 floor, 4 other (unfilled)."""
    pal = np.zeros((256, 3), np.uint8)
    pal[:] = (255, 0, 255)
    pal[0] = (0, 0, 0)
    pal[1] = (242, 193, 78)
    pal[2] = (91, 143, 209)
    pal[3] = (106, 168, 79)
    pal[4] = (255, 140, 0)
    return pal
