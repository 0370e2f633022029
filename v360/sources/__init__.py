"""Building sources: an explicit registry of adapters that turn files into `Building`s.

    SOURCES = ("matterport3d", "stanford2d3d", "synthetic")
    scan_positions(source, building_id, data_root) -> ScanPositions   cheap (no mesh parse), for planning
    load_building(source, building_id, data_root, **options) -> Building
    check_data_root(source, data_root) -> None                        raises SourceError naming the path
    label_space(source, building_id) -> str                           "mp3d_category" or "s2d3d_class"
    input_paths(source, building_id, data_root) -> dict[str, Path]   every input file (their bytes: task keys)
    color_source(source, building_id, data_root) -> str               "texture" or "vertex_color"

`data_root` is the folder given by `--data-root SOURCE=DIR`. For "synthetic" it is a cache folder
(None -> `synthetic.default_cache_dir()`, i.e. `$XDG_CACHE_HOME or ~/.cache` + `/v360/synthetic-<version>`);
a missing building is generated there (atomically) in the real file formats and then read back
through the matterport3d adapter (the stanford2d3d one for `s2d3d_office`).

load_building options (all adapters): label_tolerance (m, default 0.05), scan_margin (m, default 0.25).
Nothing here imports Blender.
"""
from __future__ import annotations

import os
from pathlib import Path

from . import matterport3d, stanford2d3d, synthetic
from .building import UNLABELLED, Building, Material, RenderMesh, ScanPositions, SourceError

SOURCES: tuple[str, ...] = ("matterport3d", "stanford2d3d", "synthetic")

__all__ = ["SOURCES", "scan_positions", "load_building", "check_data_root", "label_space", "Building", "RenderMesh", "Material",
           "ScanPositions", "SourceError", "UNLABELLED"]

_FILE_ADAPTERS = {"matterport3d": matterport3d, "stanford2d3d": stanford2d3d}


def _check_source(source: str) -> None:
    if source not in SOURCES:
        raise SourceError(f"unknown source {source!r}; known sources: {', '.join(SOURCES)}")


def _synthetic_root(data_root: os.PathLike | str | None) -> Path:
    return Path(data_root) if data_root is not None else synthetic.default_cache_dir()


def _synthetic_adapter(building_id: str):
    if building_id not in synthetic.BUILDINGS:
        raise SourceError(f"synthetic/{building_id}: unknown synthetic building; known: "
                          f"{', '.join(synthetic.BUILDINGS)}")
    return _FILE_ADAPTERS[synthetic.FORMATS[building_id]]


def _ensure_synthetic(building_id: str, data_root: os.PathLike | str | None) -> Path:
    _synthetic_adapter(building_id)  # validates the name first
    root = _synthetic_root(data_root)
    try:
        synthetic.ensure_generated(building_id, root)
    except OSError as e:
        raise SourceError(f"{root}: cannot generate synthetic building {building_id}: {e}") from None
    return root


def label_space(source: str, building_id: str) -> str:
    """Which label table `face_label` of this building indexes: "mp3d_category" (Matterport3D
    category_mapping `index`) or "s2d3d_class" (manifests/s2d3d_classes.tsv). Reads no files."""
    _check_source(source)
    if source == "synthetic":
        return _synthetic_adapter(building_id).LABEL_SPACE
    return _FILE_ADAPTERS[source].LABEL_SPACE


def check_data_root(source: str, data_root: os.PathLike | str | None) -> None:
    """Raise SourceError naming `data_root` if it cannot serve `source` (missing / not a directory;
    for synthetic: cannot be created or written)."""
    _check_source(source)
    if source == "synthetic":
        root = _synthetic_root(data_root)
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SourceError(f"{root}: synthetic cache folder cannot be created: {e.strerror or e}") from None
        if not root.is_dir() or not os.access(root, os.W_OK):
            raise SourceError(f"{root}: synthetic cache folder is not a writable directory")
        return
    if data_root is None:
        raise SourceError(f"no data root given for source {source!r} (use --data-root {source}=DIR)")
    _FILE_ADAPTERS[source].check_data_root(data_root)


def scan_positions(source: str, building_id: str, data_root: os.PathLike | str | None) -> ScanPositions:
    """Scan positions of a building (names kept, source order), float64 (V, 3) in the building frame.
    Reads only the .house / pose files (synthetic: generates the building first if absent)."""
    _check_source(source)
    if source == "synthetic":
        root = _ensure_synthetic(building_id, data_root)
        return _synthetic_adapter(building_id).scan_positions(building_id, root)
    if data_root is None:
        raise SourceError(f"no data root given for source {source!r} (use --data-root {source}=DIR)")
    return _FILE_ADAPTERS[source].scan_positions(building_id, data_root)


def load_building(source: str, building_id: str, data_root: os.PathLike | str | None, **options) -> Building:
    """Load a building. options: label_tolerance, scan_margin (see the adapters). Raises SourceError."""
    _check_source(source)
    if source == "synthetic":
        root = _ensure_synthetic(building_id, data_root)
        b = _synthetic_adapter(building_id).load_building(building_id, root, source="synthetic", **options)
        b.attrs["synthetic_generator_version"] = synthetic.GENERATOR_VERSION
        b.attrs["synthetic_format"] = synthetic.FORMATS[building_id]
        return b
    if data_root is None:
        raise SourceError(f"no data root given for source {source!r} (use --data-root {source}=DIR)")
    return _FILE_ADAPTERS[source].load_building(building_id, data_root, **options)


def input_paths(source: str, building_id: str, data_root: os.PathLike | str | None) -> dict[str, Path]:
    """Every file a building is made from, {name relative to the building folder: path} (the path
    may be absent: the fingerprint says so). The pipeline hashes their bytes into the keys of the
    tasks that read them (pipeline/state/inputs.py input_identity). Lists folders, reads no file contents.

    matterport3d: the .house, the house PLY, every file under matterport_mesh/ (OBJ, MTL, textures).
    stanford2d3d: the pose JSONs, rgb/semantic OBJ and MTL, every file under 3d/rgb_textures/.
    synthetic: those of its generated files (its format's layout, in the synthetic cache folder).
    """
    _check_source(source)
    if source == "synthetic":
        source, data_root = synthetic.FORMATS[building_id], _ensure_synthetic(building_id, data_root)
    if source == "matterport3d":
        d = matterport3d.find_house_dir(building_id, data_root)
        files = [d / "house_segmentations" / f"{building_id}.house", d / "house_segmentations" / f"{building_id}.ply"]
        files += _files_under(d / "matterport_mesh")
    else:
        d = stanford2d3d.area_dir(building_id, data_root)
        pose = d / "pano" / "pose"
        files = sorted(p for p in pose.iterdir() if p.name.endswith("_pose.json")) if pose.is_dir() else []
        files += [d / "3d" / "rgb.obj", d / "3d" / "semantic.obj", d / "3d" / "rgb.mtl", d / "3d" / "semantic.mtl"]
        files += _files_under(d / "3d" / "rgb_textures")
    return {p.relative_to(d).as_posix(): p for p in files}


def _files_under(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else []


def color_source(source: str, building_id: str, data_root: os.PathLike | str | None) -> str:
    """Where the building's colour will come from, decided from the files present (cheap):
    "texture", or "vertex_color" for a Matterport3D house without its textured mesh."""
    _check_source(source)
    if source == "synthetic":
        if _synthetic_adapter(building_id) is not matterport3d:
            return "texture"
        source, data_root = "matterport3d", _ensure_synthetic(building_id, data_root)
    if source == "stanford2d3d":
        return "texture"
    obj, _why = matterport3d.find_textured_obj(matterport3d.find_house_dir(building_id, data_root))
    return "texture" if obj is not None else "vertex_color"
