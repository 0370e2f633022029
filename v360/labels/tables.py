"""Label tables: source labels -> structural classes, NYU40 ids and layout classes.

Every table is TSV with a header row in the `v360.manifests` package, read by the one strict reader
`read_tsv` (errors name the file and line). See v360/stages/label_remap.py for the tables' contents.
"""
from __future__ import annotations

import functools
import importlib.resources
import re
from dataclasses import dataclass

import numpy as np

from v360.conventions import LAYOUT_CEILING, LAYOUT_FLOOR, LAYOUT_NONE, LAYOUT_OTHER, LAYOUT_WALL
from v360.errors import LabelTableError

LABEL_SPACES = ("mp3d_category", "s2d3d_class")

# The fixed structural classes (id -> name). The table must list exactly these.
STRUCTURAL_NAMES: tuple[str, ...] = (
    "void", "wall", "floor", "ceiling", "door", "window", "column", "beam", "stairs", "railing",
    "window_covering", "wall_object", "storage", "furniture", "object", "other_structure",
)
STRUCT_VOID = 0
# Stanford2D3D class ids as the source adapter assigns them (face label = class id; -1 unlabelled).
S2D3D_CLASSES: tuple[str, ...] = (
    "<UNK>", "ceiling", "floor", "wall", "beam", "column", "window", "door", "table", "chair",
    "sofa", "bookcase", "board", "clutter",
)
LAYOUT_BY_NAME = {"none": LAYOUT_NONE, "ceiling": LAYOUT_CEILING, "wall": LAYOUT_WALL,
                  "floor": LAYOUT_FLOOR, "other": LAYOUT_OTHER}


# ----------------------------------------------------------------------------- strict TSV reading
@dataclass(frozen=True)
class _Row:
    file: str
    line: int
    values: dict

    def where(self) -> str:
        return f"{self.file}:{self.line}"

    def get(self, column: str) -> str:
        return self.values[column]

    def integer(self, column: str, *, empty_ok: bool = False) -> int | None:
        text = self.values[column].strip()
        if text == "" and empty_ok:
            return None
        if not re.fullmatch(r"-?\d+", text):
            raise LabelTableError(f"{self.where()}: column {column!r} = {text!r} is not an integer")
        return int(text)


def tsv_lines(text: str) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Split TSV text into its header (stripped names) and its non-empty lines as (1-based line
    number, fields); CRLF line ends are accepted. The one tokenizer of every TSV table."""
    lines = text.splitlines()
    header = [h.strip() for h in lines[0].rstrip("\r").split("\t")] if lines and lines[0].strip() else []
    body = [(i, ln.rstrip("\r").split("\t")) for i, ln in enumerate(lines[1:], start=2) if ln.strip()]
    return header, body


def read_tsv(text: str, name: str, required: tuple[str, ...]) -> list[_Row]:
    """Parse a TSV table with a header row. Errors name the file and the 1-based line.

    Tolerates CRLF line ends and empty lines; every other line must have exactly as many
    tab-separated fields as the header, and the header must contain `required`.
    """
    header, body = tsv_lines(text)
    if not header:
        raise LabelTableError(f"{name}:1: missing header row")
    if len(set(header)) != len(header):
        raise LabelTableError(f"{name}:1: duplicate column names in header {header}")
    missing = [c for c in required if c not in header]
    if missing:
        raise LabelTableError(f"{name}:1: header lacks column(s) {missing} (has {header})")
    rows = []
    for i, fields in body:
        if len(fields) != len(header):
            raise LabelTableError(f"{name}:{i}: {len(fields)} fields, header has {len(header)}")
        rows.append(_Row(name, i, dict(zip(header, fields))))
    if not rows:
        raise LabelTableError(f"{name}: no data rows")
    return rows


def _id_table(rows: list[_Row], id_col: str, name_col: str, expect: range | None) -> dict[int, tuple[str, _Row]]:
    """id -> (name, row); duplicate ids are errors; `expect` = ids that must all be present."""
    out: dict[int, tuple[str, _Row]] = {}
    for r in rows:
        i = r.integer(id_col)
        if i in out:
            raise LabelTableError(f"{r.where()}: duplicate {id_col} {i} (first at line {out[i][1].line})")
        out[i] = (r.get(name_col).strip(), r)
    if expect is not None:
        missing = [i for i in expect if i not in out]
        extra = [i for i in out if i not in expect]
        if missing:
            raise LabelTableError(f"{rows[0].file}: missing rows for {id_col} {missing}")
        if extra:
            r = out[extra[0]][1]
            raise LabelTableError(f"{r.where()}: {id_col} {extra[0]} outside {expect.start}..{expect.stop - 1}")
    return out


# ----------------------------------------------------------------------------- the tables
@dataclass(frozen=True)
class LabelTables:
    """Lookup tables for one label space.

    to_structural, to_nyu40: uint8 (N,) indexed by source label + 1 (so -1 -> entry 0).
    known: bool (N,) whether the tables define that source label (-1 is known: void).
    structural_layout: uint8 (16,) layout class per structural id (0 none, 1 ceiling, 2 wall,
      3 floor, 4 other). structural_colors: uint8 (16, 3) sRGB report colours.
    """

    label_space: str
    to_structural: np.ndarray
    to_nyu40: np.ndarray
    known: np.ndarray
    structural_names: tuple[str, ...]
    structural_layout: np.ndarray
    structural_colors: np.ndarray

    def index(self, source_label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Source labels int (...) -> (LUT index int64 (...), unknown mask bool (...))."""
        s = np.asarray(source_label).astype(np.int64)
        idx = s + 1
        in_range = (idx >= 0) & (idx < self.known.size)
        idx = np.where(in_range, idx, 0)
        unknown = ~in_range | ~self.known[idx]
        return np.where(unknown, 0, idx), unknown

    def source_layout(self) -> np.ndarray:
        """uint8 (N,) layout class (0-4) per LUT index (source label + 1); unknown -> 4 (other)."""
        lay = self.structural_layout[self.to_structural].copy()
        lay[~self.known] = LAYOUT_OTHER
        lay[0] = LAYOUT_OTHER  # unlabelled surfaces are "other" (to be filled), not "no surface"
        return lay


def _resource(name: str) -> str:
    return (importlib.resources.files("v360.manifests") / name).read_text(encoding="utf-8")


def parse_structural(text: str, name: str = "structural_classes.tsv"):
    """-> (names tuple (16,), layout uint8 (16,), colours uint8 (16, 3))."""
    rows = read_tsv(text, name, ("id", "name", "layout", "color"))
    table = _id_table(rows, "id", "name", range(len(STRUCTURAL_NAMES)))
    layout = np.zeros(len(STRUCTURAL_NAMES), np.uint8)
    colors = np.zeros((len(STRUCTURAL_NAMES), 3), np.uint8)
    for i, (nm, r) in table.items():
        if nm != STRUCTURAL_NAMES[i]:
            raise LabelTableError(f"{r.where()}: structural id {i} must be {STRUCTURAL_NAMES[i]!r}, not {nm!r}")
        lay = r.get("layout").strip()
        if lay not in LAYOUT_BY_NAME:
            raise LabelTableError(f"{r.where()}: unknown layout class {lay!r} (one of {sorted(LAYOUT_BY_NAME)})")
        if (i == STRUCT_VOID) != (lay == "none"):
            raise LabelTableError(f"{r.where()}: only void has layout 'none'")
        layout[i] = LAYOUT_BY_NAME[lay]
        col = r.get("color").strip()
        if not re.fullmatch(r"#[0-9a-fA-F]{6}", col):
            raise LabelTableError(f"{r.where()}: colour {col!r} is not #rrggbb")
        colors[i] = [int(col[k:k + 2], 16) for k in (1, 3, 5)]
    return STRUCTURAL_NAMES, layout, colors


def _structural_id(r: _Row, column: str) -> int:
    nm = r.get(column).strip()
    if nm not in STRUCTURAL_NAMES:
        raise LabelTableError(f"{r.where()}: unknown structural class {nm!r}")
    return STRUCTURAL_NAMES.index(nm)


def _names(text: str, name: str, id_col: str, name_col: str, expect: range) -> dict[int, str]:
    return {i: nm for i, (nm, _) in _id_table(read_tsv(text, name, (id_col, name_col)), id_col, name_col, expect).items()}


def _mpcat40_structural(texts: dict[str, str], mpcat: dict) -> dict:
    """{mpcat40 index: structural class id} from mpcat40_structural.tsv, its names checked against mp3d_mpcat40.tsv."""
    ms_rows = read_tsv(texts["mpcat40_structural.tsv"], "mpcat40_structural.tsv", ("mpcat40index", "mpcat40", "structural"))
    ms = _id_table(ms_rows, "mpcat40index", "mpcat40", range(42))
    mp_to_struct = {}
    for i, (nm, r) in ms.items():
        if nm != mpcat[i]:
            raise LabelTableError(f"{r.where()}: mpcat40 {i} is {mpcat[i]!r} in mp3d_mpcat40.tsv, not {nm!r}")
        mp_to_struct[i] = _structural_id(r, "structural")
    return mp_to_struct


def _nyu40_fill(texts: dict[str, str], fill_name: str, cm: dict, cm_name: str, nyu: dict) -> dict:
    """{category index: nyu40 id} of the fill table, for categories the mapping leaves without one."""
    fill = {}
    for r in read_tsv(texts[fill_name], fill_name, ("index", "raw_category", "nyu40id", "nyu40class")):
        i = r.integer("index")
        if i in fill:
            raise LabelTableError(f"{r.where()}: duplicate index {i}")
        if i not in cm:
            raise LabelTableError(f"{r.where()}: index {i} is not in {cm_name}")
        raw, crow = cm[i]
        if r.get("raw_category").strip() != raw:
            raise LabelTableError(f"{r.where()}: index {i} is {raw!r} in {cm_name}, not {r.get('raw_category')!r}")
        if crow.get("nyu40id").strip():
            raise LabelTableError(f"{r.where()}: index {i} already has nyu40id in {cm_name} (line {crow.line})")
        n = r.integer("nyu40id")
        if n not in nyu or nyu[n] != r.get("nyu40class").strip():
            raise LabelTableError(f"{r.where()}: nyu40 {n} {r.get('nyu40class')!r} does not match nyu40_classes.tsv")
        fill[i] = n
    return fill


def build_mp3d_tables(texts: dict[str, str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matterport3D LUTs from table texts keyed by file name.

    Returns to_structural uint8 (N,), to_nyu40 uint8 (N,), known bool (N,), indexed by
    category index + 1 (N = max index + 2). Entry 0 is source label -1 (void).
    """
    nyu = _names(texts["nyu40_classes.tsv"], "nyu40_classes.tsv", "nyu40id", "nyu40class", range(41))
    nyu_names = set(nyu.values())
    mpcat = _names(texts["mp3d_mpcat40.tsv"], "mp3d_mpcat40.tsv", "mpcat40index", "mpcat40", range(42))
    mp_to_struct = _mpcat40_structural(texts, mpcat)

    cm_name = "mp3d_category_mapping.tsv"
    cm_rows = read_tsv(texts[cm_name], cm_name, ("index", "raw_category", "nyu40id", "nyu40class", "mpcat40index", "mpcat40"))
    cm = _id_table(cm_rows, "index", "raw_category", None)
    n_max = max(cm)
    missing = [i for i in range(1, n_max + 1) if i not in cm]
    if missing or min(cm) < 1:
        raise LabelTableError(f"{cm_name}: index values must be 1..{n_max}; missing {missing[:10]}"
                              + (f", found {min(cm)}" if min(cm) < 1 else ""))

    fill_name = "mp3d_nyu40_fill.tsv"
    fill = _nyu40_fill(texts, fill_name, cm, cm_name, nyu)

    size = n_max + 2
    to_s = np.zeros(size, np.uint8)
    to_n = np.zeros(size, np.uint8)
    known = np.zeros(size, bool)
    known[0] = True  # -1 unlabelled -> void
    for i, (_, r) in cm.items():
        mi = r.integer("mpcat40index")
        if mi not in mpcat:
            raise LabelTableError(f"{r.where()}: unknown mpcat40index {mi}")
        if r.get("mpcat40").strip() != mpcat[mi]:
            raise LabelTableError(f"{r.where()}: mpcat40 {mi} is {mpcat[mi]!r}, not {r.get('mpcat40')!r}")
        n = r.integer("nyu40id", empty_ok=True)
        if n is None:
            if i not in fill:
                raise LabelTableError(f"{r.where()}: empty nyu40id and no row in {fill_name}")
            n = fill[i]
        elif n not in nyu:
            raise LabelTableError(f"{r.where()}: unknown nyu40id {n}")
        cls = r.get("nyu40class").strip()
        if cls and cls not in nyu_names:
            raise LabelTableError(f"{r.where()}: unknown nyu40class {cls!r}")
        to_s[i + 1] = mp_to_struct[mi]
        to_n[i + 1] = n
        known[i + 1] = True
    return to_s, to_n, known


def build_s2d3d_tables(texts: dict[str, str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stanford2D3D LUTs (see build_mp3d_tables), indexed by class id + 1."""
    nyu = _names(texts["nyu40_classes.tsv"], "nyu40_classes.tsv", "nyu40id", "nyu40class", range(41))
    ids = _names(texts["s2d3d_classes.tsv"], "s2d3d_classes.tsv", "id", "name", range(len(S2D3D_CLASSES)))
    for i, nm in ids.items():  # the source adapter's ids (s2d3d_classes.tsv) must be ours
        if nm != S2D3D_CLASSES[i]:
            raise LabelTableError(f"s2d3d_classes.tsv: class {i} is {nm!r}, the remap expects {S2D3D_CLASSES[i]!r}")
    name = "s2d3d_classes_map.tsv"
    rows = read_tsv(texts[name], name, ("id", "class", "structural", "nyu40id", "nyu40class"))
    table = _id_table(rows, "id", "class", range(len(S2D3D_CLASSES)))
    size = len(S2D3D_CLASSES) + 1
    to_s = np.zeros(size, np.uint8)
    to_n = np.zeros(size, np.uint8)
    known = np.ones(size, bool)
    for i, (cls, r) in table.items():
        if cls != S2D3D_CLASSES[i]:
            raise LabelTableError(f"{r.where()}: Stanford2D3D class {i} is {S2D3D_CLASSES[i]!r}, not {cls!r}")
        n = r.integer("nyu40id")
        if n not in nyu or nyu[n] != r.get("nyu40class").strip():
            raise LabelTableError(f"{r.where()}: nyu40 {n} {r.get('nyu40class')!r} does not match nyu40_classes.tsv")
        to_s[i + 1] = _structural_id(r, "structural")
        to_n[i + 1] = n
    return to_s, to_n, known


TABLE_FILES = {
    "mp3d_category": ("structural_classes.tsv", "nyu40_classes.tsv", "mp3d_mpcat40.tsv", "mpcat40_structural.tsv",
                      "mp3d_category_mapping.tsv", "mp3d_nyu40_fill.tsv"),
    "s2d3d_class": ("structural_classes.tsv", "nyu40_classes.tsv", "s2d3d_classes.tsv", "s2d3d_classes_map.tsv"),
}


def build_label_tables(label_space: str, texts: dict[str, str]) -> LabelTables:
    """LabelTables from table texts keyed by file name (tests feed altered copies)."""
    if label_space not in LABEL_SPACES:
        raise LabelTableError(f"unknown label space {label_space!r} (one of {LABEL_SPACES})")
    names, layout, colors = parse_structural(texts["structural_classes.tsv"])
    builder = build_mp3d_tables if label_space == "mp3d_category" else build_s2d3d_tables
    to_s, to_n, known = builder(texts)
    return LabelTables(label_space, to_s, to_n, known, names, layout, colors)


@functools.lru_cache(maxsize=None)
def load_label_tables(label_space: str) -> LabelTables:
    """The packaged tables for "mp3d_category" or "s2d3d_class" (cached)."""
    if label_space not in TABLE_FILES:
        raise LabelTableError(f"unknown label space {label_space!r} (one of {LABEL_SPACES})")
    return build_label_tables(label_space, {f: _resource(f) for f in TABLE_FILES[label_space]})


def tables_for(ctx) -> LabelTables:
    """The label tables of a task's building: `ctx.building_attrs()["label_space"]`, else the
    loaded building's `label_space`."""
    space = ctx.building_attrs().get("label_space")
    if space is None:
        space = getattr(ctx.load_building(), "label_space", None)
    if space is None:
        raise LabelTableError(f"building {ctx.building_id!r}: no label_space in its attrs")
    return load_label_tables(space)


# ----------------------------------------------------------------------------- pure functions
def remap_labels(source_label: np.ndarray, tables: LabelTables) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source labels int32 (...) -> semantic uint8 (...), nyu40 uint8 (...), unknown bool (...).

    -1 -> 0 in both outputs; labels the tables do not know -> 0 and flagged in `unknown`.
    """
    idx, unknown = tables.index(source_label)
    return tables.to_structural[idx], tables.to_nyu40[idx], unknown


def semantic_to_layout(semantic: np.ndarray, tables: LabelTables, surface: np.ndarray | None = None) -> np.ndarray:
    """Structural ids uint8 (...) -> 4-class layout uint8 (...): 1 ceiling, 2 wall, 3 floor, 4 other.

    Void (0) on a surface is "other" (to be filled); where `surface` (bool, same shape) is False
    the result is 0 (no surface). Ids above 15 are treated as other.
    """
    sem = np.asarray(semantic).astype(np.int64)
    lut = tables.structural_layout.copy()
    lut[STRUCT_VOID] = LAYOUT_OTHER
    out = np.where(sem < lut.size, lut[np.clip(sem, 0, lut.size - 1)], LAYOUT_OTHER).astype(np.uint8)
    if surface is not None:
        out[~np.asarray(surface, bool)] = LAYOUT_NONE
    return out
