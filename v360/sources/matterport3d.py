"""Matterport3D adapter: `.house` scan positions, house PLY labels, textured OBJ colour.

Per house `<house>` under a data root, either unzip layout is accepted:

    <root>/<house>/<house>/<filetype>/...      (zips unpacked under <root>/<house>/)
    <root>/<house>/<filetype>/...              (flattened)

Files used:
    house_segmentations/<house>.house   scan positions (panorama P lines, file order, names kept)
    house_segmentations/<house>.ply     labelled mesh (category_id per face)
    matterport_mesh/<hash>/<hash>.obj   textured mesh (+ .mtl, textures); <hash> != house id

The render mesh is the textured OBJ (no rotation: same z-up frame as the .house and the PLY) with
`face_label` transferred from the PLY's category_id (nearest PLY face centroid; beyond
`label_tolerance` metres -> UNLABELLED). Without the textured mesh the PLY itself is rendered with
its vertex colours (color_source "vertex_color") and a warning is recorded.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .building import UNLABELLED, Building, Material, RenderMesh, ScanPositions, SourceError
from .common import (DEFAULT_LABEL_TOLERANCE_M, DEFAULT_SCAN_MARGIN_M, check_root_dir, flag_scans_outside,
                     render_mesh_from_obj, transfer_face_labels)
from .ply import read_house_ply
from .tables import mp3d_categories

SOURCE = "matterport3d"
LABEL_SPACE = "mp3d_category"
HOUSE_HEADER = "ASCII 1.1"
# Order of the counts on the H line, after `H name label`.
H_COUNTS = ("images", "panoramas", "vertices", "surfaces", "segments", "objects", "categories", "regions",
            "portals", "levels")
# Record type -> the H count it should match.
_LINE_COUNTS = {"I": "images", "V": "vertices", "S": "surfaces", "E": "segments", "O": "objects",
                "C": "categories", "R": "regions", "L": "levels"}
_KNOWN_RECORDS = frozenset(_LINE_COUNTS) | {"H", "P"}


@dataclass
class HouseCategory:
    """A C line. mapping_index is the category_mapping.tsv `index`; names have '#' decoded to spaces."""

    category_index: int
    mapping_index: int
    mapping_name: str
    mpcat40_index: int
    mpcat40_name: str


@dataclass
class HouseRegion:
    """An R line. lo, hi: float64 (3,) bounding box; center float64 (3,)."""

    region_index: int
    level_index: int
    label: str
    center: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    height: float


@dataclass
class HouseFile:
    """The parts of a `.house` file the pipeline uses.

    counts: the H line counts keyed by H_COUNTS names. bbox: float64 (2, 3) [lo, hi] or None.
    panorama_names: list[str] (P-line names = panorama uuids, file order); panorama_xyz: float64 (P, 3);
    panorama_region: list[int]. warnings: non-fatal inconsistencies (e.g. line counts vs H line).
    """

    path: str
    name: str
    label: str
    counts: dict[str, int]
    bbox: np.ndarray | None
    panorama_names: list[str]
    panorama_xyz: np.ndarray
    panorama_region: list[int]
    categories: list[HouseCategory] = field(default_factory=list)
    regions: list[HouseRegion] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _label(tok: str) -> str:
    return "" if tok == "-" else tok.replace("#", " ")


def parse_house(path: os.PathLike | str) -> HouseFile:
    """Parse a Matterport3D `.house` file. Raises SourceError naming the file and the problem
    (missing file, first line not `ASCII 1.1`, malformed H line, malformed panorama line,
    fewer/more P lines than the H line's #portals + #panoramas)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace").removeprefix("\ufeff")  # a BOM is no content
    except FileNotFoundError:
        raise SourceError(f"{path}: file not found") from None
    except OSError as e:
        raise SourceError(f"{path}: cannot read: {e.strerror or e}") from None
    lines = [ln for ln in text.replace("\r", "").split("\n")]
    nonempty = [(i, ln.split()) for i, ln in enumerate(lines) if ln.strip()]
    h, counts, bbox = _house_header(path, nonempty)
    p_lines, seen, categories, regions, warnings = _house_records(path, nonempty[2:])
    n_portals, n_panos = counts["portals"], counts["panoramas"]
    if len(p_lines) != n_portals + n_panos:
        raise SourceError(f"{path}: the H line promises {n_portals} portal + {n_panos} panorama P lines, the file "
                          f"has {len(p_lines)} P lines (truncated or inconsistent file)")
    names, xyz, region = _house_panoramas(path, p_lines[n_portals:])
    for t, key in _LINE_COUNTS.items():
        if seen.get(t, 0) != counts[key]:
            warnings.append(f"{path}: the H line says {counts[key]} {key}, the file has {seen.get(t, 0)} {t} lines")
    return HouseFile(path=str(path), name=h[1], label=_label(h[2]), counts=counts, bbox=bbox,
                     panorama_names=names, panorama_xyz=xyz, panorama_region=region, categories=categories,
                     regions=regions, warnings=warnings)


def _house_header(path: Path, nonempty: list) -> tuple[list[str], dict, np.ndarray | None]:
    """The `ASCII 1.1` line and the H line: (H tokens, its counts {H_COUNTS name: n}, bbox (2, 3) or None)."""
    if not nonempty:
        raise SourceError(f"{path}: bad .house header: the file is empty")
    first = " ".join(nonempty[0][1])
    if first != HOUSE_HEADER:
        raise SourceError(f"{path}: bad .house header: first line is {first[:60]!r}, expected {HOUSE_HEADER!r}")
    if len(nonempty) < 2 or nonempty[1][1][0] != "H":
        raise SourceError(f"{path}: bad .house header: the second line must be the H line")
    h_no, h = nonempty[1]
    if len(h) < 3 + len(H_COUNTS):
        raise SourceError(f"{path}: bad .house header: H line (line {h_no + 1}) has {len(h)} tokens, expected at "
                          f"least {3 + len(H_COUNTS)} (H name label {' '.join('#' + c for c in H_COUNTS)})")
    try:
        counts = {k: int(h[3 + j]) for j, k in enumerate(H_COUNTS)}
    except ValueError:
        raise SourceError(f"{path}: bad .house header: H line (line {h_no + 1}) counts are not integers: "
                          f"{' '.join(h[3:3 + len(H_COUNTS)])!r}") from None
    if any(v < 0 for v in counts.values()):
        raise SourceError(f"{path}: bad .house header: negative count on the H line (line {h_no + 1})")
    bbox = None
    if len(h) >= 24:
        try:
            bbox = np.array([float(x) for x in h[18:24]]).reshape(2, 3)
        except ValueError:
            bbox = None
    return h, counts, bbox


def _house_records(path: Path, records: list):
    """The records after the H line: (P lines [(line index, tokens)], count per record type,
    categories, regions, warnings). Unknown types and malformed C / R lines are warnings."""
    p_lines: list[tuple[int, list[str]]] = []
    seen: dict[str, int] = {}
    categories: list[HouseCategory] = []
    regions: list[HouseRegion] = []
    warnings: list[str] = []
    for no, tok in records:
        t = tok[0]
        seen[t] = seen.get(t, 0) + 1
        if t not in _KNOWN_RECORDS and seen[t] == 1:  # once per type: a file may hold thousands
            warnings.append(f"{path}: line {no + 1}: unknown record type {t[:20]!r} ignored "
                            f"(known: {' '.join(sorted(_KNOWN_RECORDS))})")
        if t == "P":
            p_lines.append((no, tok))
        elif t == "C" and len(tok) >= 6:
            try:
                categories.append(HouseCategory(int(tok[1]), int(tok[2]), _label(tok[3]), int(tok[4]),
                                                _label(tok[5])))
            except ValueError:
                warnings.append(f"{path}: line {no + 1}: malformed C line ignored")
        elif t == "R" and len(tok) >= 15:
            try:
                f = [float(x) for x in tok[6:16]] if len(tok) >= 16 else [float(x) for x in tok[6:15]] + [0.0]
                regions.append(HouseRegion(int(tok[1]), int(tok[2]), _label(tok[5]), np.array(f[0:3]),
                                           np.array(f[3:6]), np.array(f[6:9]), f[9]))
            except ValueError:
                warnings.append(f"{path}: line {no + 1}: malformed R line ignored")
    return p_lines, seen, categories, regions, warnings


def _house_panoramas(path: Path, p_lines: list) -> tuple[list[str], np.ndarray, list[int]]:
    """The panorama P lines: (names, positions float (N, 3), region index per panorama); a short,
    non-numeric or non-finite line, or a duplicate name, is a SourceError naming the line."""
    names: list[str] = []
    xyz = np.zeros((len(p_lines), 3))
    region: list[int] = []
    first_line: dict[str, int] = {}
    for j, (no, tok) in enumerate(p_lines):
        if len(tok) < 8:
            raise SourceError(f"{path}: line {no + 1}: panorama P line has {len(tok)} tokens, expected "
                              f"'P name panorama_index region_index 0 px py pz ...'")
        try:
            xyz[j] = [float(tok[5]), float(tok[6]), float(tok[7])]
            region.append(int(tok[3]))
        except ValueError:
            raise SourceError(f"{path}: line {no + 1}: panorama P line has a non-numeric position "
                              f"{' '.join(tok[5:8])!r}") from None
        if not np.isfinite(xyz[j]).all():
            raise SourceError(f"{path}: line {no + 1}: panorama {tok[1]} has a non-finite position")
        if tok[1] in first_line:
            raise SourceError(f"{path}: line {no + 1}: panorama name {tok[1]!r} is a duplicate of line "
                              f"{first_line[tok[1]]}")
        first_line[tok[1]] = no + 1
        names.append(tok[1])
    return names, xyz, region


def check_data_root(data_root: os.PathLike | str) -> None:
    """Raise SourceError naming `data_root` unless it is an existing directory."""
    check_root_dir(data_root, SOURCE)


def find_house_dir(building_id: str, data_root: os.PathLike | str) -> Path:
    """The folder holding `house_segmentations/` for house `building_id`: `<root>/<house>/<house>`
    (nested unzip) or `<root>/<house>` (flattened). Raises SourceError naming the paths tried."""
    root = Path(data_root)
    check_data_root(root)
    base = root / building_id
    if not base.is_dir():
        raise SourceError(f"{base}: house folder not found")
    tried = [base / building_id, base]
    for c in tried:
        if (c / "house_segmentations").is_dir():
            return c
    raise SourceError(f"{base}: no house_segmentations folder (looked for {tried[0] / 'house_segmentations'} and "
                      f"{tried[1] / 'house_segmentations'})")


def find_textured_obj(house_dir: os.PathLike | str) -> tuple[Path | None, str | None]:
    """(`matterport_mesh/<hash>/<hash>.obj`, None), or (None, why it is missing).

    The single subfolder of matterport_mesh/ is used (its name is a hash, not the house id).
    Raises SourceError if several subfolders hold an OBJ (ambiguous)."""
    mm = Path(house_dir) / "matterport_mesh"
    if not mm.is_dir():
        return None, f"{mm}: folder not found"
    found = []
    for d in sorted(p for p in mm.iterdir() if p.is_dir()):
        cand = d / f"{d.name}.obj"
        if cand.is_file():
            found.append(cand)
        else:
            objs = sorted(d.glob("*.obj"))
            if len(objs) == 1:
                found.append(objs[0])
    if not found:
        return None, f"{mm}: no <hash>/<hash>.obj inside"
    if len(found) > 1:
        raise SourceError(f"{mm}: several textured meshes found ({', '.join(str(f) for f in found)}); expected one")
    return found[0], None


def house_paths(building_id: str, data_root: os.PathLike | str) -> dict[str, Path]:
    """{"house_dir", "house", "ply"} paths of a house (existence of the files is not checked)."""
    d = find_house_dir(building_id, data_root)
    hs = d / "house_segmentations"
    return {"house_dir": d, "house": hs / f"{building_id}.house", "ply": hs / f"{building_id}.ply"}


def scan_positions(building_id: str, data_root: os.PathLike | str) -> ScanPositions:
    """Scan positions from the `.house` panorama lines (file order, names = panorama uuids); no mesh parse."""
    house = parse_house(house_paths(building_id, data_root)["house"])
    return ScanPositions(names=list(house.panorama_names), xyz=house.panorama_xyz.copy())


def sanitize_categories(category_id: np.ndarray,
                        ply_path: os.PathLike | str) -> tuple[np.ndarray, dict[int, int], str | None]:
    """Map category ids not in category_mapping.tsv's `index` column (and not -1) to UNLABELLED.

    category_id int (M,). Returns (labels int32 (M,), {unknown id: face count}, warning or None)."""
    known = np.fromiter(mp3d_categories().keys(), dtype=np.int64)
    cat = np.asarray(category_id, dtype=np.int32)
    unknown = (cat != UNLABELLED) & ~np.isin(cat, known)
    if not unknown.any():
        return cat.copy(), {}, None
    ids, n = np.unique(cat[unknown], return_counts=True)
    table = {int(i): int(c) for i, c in zip(ids, n)}
    shown = ", ".join(f"{i}: {c}" for i, c in list(table.items())[:10]) + (" ..." if len(table) > 10 else "")
    msg = (f"{ply_path}: {int(unknown.sum())} faces have category_id values not in the index column of "
           f"mp3d_category_mapping.tsv ({{id: faces}} {shown}); those faces are UNLABELLED")
    out = cat.copy()
    out[unknown] = UNLABELLED
    return out, table, msg


def load_building(building_id: str, data_root: os.PathLike | str, *,
                  label_tolerance: float = DEFAULT_LABEL_TOLERANCE_M,
                  scan_margin: float = DEFAULT_SCAN_MARGIN_M, source: str = SOURCE) -> Building:
    """Load a Matterport3D house into a Building (label_space "mp3d_category").

    label_tolerance: metres; textured faces farther than this from every PLY face centroid get
    UNLABELLED. scan_margin: metres added around the mesh bounding box before a scan position counts
    as outside (recorded as a warning and in attrs["flagged_views"]). `source` is the name recorded
    in the Building (the synthetic adapter passes "synthetic").
    Raises SourceError (file + problem) for missing/truncated/malformed files.
    """
    paths = house_paths(building_id, data_root)
    house = parse_house(paths["house"])
    warnings: list[str] = list(house.warnings)
    ply = read_house_ply(paths["ply"])
    labels, unknown, msg = sanitize_categories(ply.category_id, paths["ply"])
    if msg:
        warnings.append(msg)
    obj_path, why = find_textured_obj(paths["house_dir"])
    files = {"house": str(paths["house"]), "ply": str(paths["ply"])}
    transfer = None
    if obj_path is not None:
        mesh, _ = render_mesh_from_obj(obj_path, "z", warnings)
        mesh.face_label, transfer = transfer_face_labels(ply.vertices, ply.faces, labels, mesh.vertices, mesh.faces,
                                                         label_tolerance)
        if transfer["n_beyond_tolerance"]:
            warnings.append(f"{obj_path}: {transfer['n_beyond_tolerance']} of {len(mesh.faces)} textured faces are "
                            f"farther than {label_tolerance} m from every face of {paths['ply']}; they are UNLABELLED")
        files["obj"] = str(obj_path)
    else:
        warnings.append(f"textured mesh missing ({why}); colour comes from the vertex colours of {paths['ply']}")
        mesh = RenderMesh(vertices=ply.vertices, faces=ply.faces,
                          face_material=np.zeros(len(ply.faces), dtype=np.int32),
                          materials=[Material(name="vertex_color")], face_label=labels,
                          face_uv=None, vertex_colors=ply.colors, color_source="vertex_color")
    scans = ScanPositions(names=list(house.panorama_names), xyz=house.panorama_xyz.copy())
    flagged, scan_msgs = flag_scans_outside(scans.names, scans.xyz, mesh.vertices, scan_margin)
    warnings += [f"{paths['house']}: {m}" for m in scan_msgs]
    attrs = {
        "source": source, "building_id": building_id, "format": "matterport3d", "label_space": LABEL_SPACE,
        "color_source": mesh.color_source, "files": files, "n_vertices": int(len(mesh.vertices)),
        "n_faces": int(len(mesh.faces)), "n_scans": len(scans.names), "flagged_views": flagged,
        "unknown_category_ids": {str(k): v for k, v in unknown.items()}, "warnings": list(warnings),
    }
    if transfer is not None:
        attrs["label_transfer"] = transfer
    return Building(source=source, building_id=building_id, scans=scans, mesh=mesh, label_space=LABEL_SPACE,
                    warnings=warnings, attrs=attrs)
