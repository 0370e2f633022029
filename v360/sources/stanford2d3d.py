"""Stanford2D3D adapter: rgb.obj colour, semantic.obj labels, pano pose scan positions.

Per area (`area_1` ... `area_6`, or any folder name) under a data root:

    <root>/<area>/3d/rgb.obj (+ rgb.mtl, rgb_textures/)   colour
    <root>/<area>/3d/semantic.obj (+ semantic.mtl)        labels: material name per face
    <root>/<area>/pano/pose/*_pose.json                   scan positions (`camera_location`)

Both OBJs are y-up; they are mapped to the z-up area frame by (x, y, z) -> (x, -z, y), the frame
of the poses. A semantic material name is `class_instance_roomType_roomNum_areaNum` (Blender's
`.001` suffix stripped); `class` is looked up in manifests/s2d3d_classes.tsv (0 <UNK>, 1 ceiling,
2 floor, 3 wall, 4 beam, 5 column, 6 window, 7 door, 8 table, 9 chair, 10 sofa, 11 bookcase,
12 board, 13 clutter). `face_label` holds that id, except <UNK> (and unknown classes) which
become UNLABELLED (-1). Labels move to the rgb mesh faces by nearest face centroid.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .building import UNLABELLED, Building, ScanPositions, SourceError
from .obj import read_obj, strip_blender_suffix
from .tables import s2d3d_classes
from .common import (DEFAULT_LABEL_TOLERANCE_M, DEFAULT_SCAN_MARGIN_M, check_root_dir, flag_scans_outside,
                     render_mesh_from_obj, transfer_face_labels)

SOURCE = "stanford2d3d"
LABEL_SPACE = "s2d3d_class"
UNKNOWN_CLASS = "<UNK>"
POSE_SUFFIXES = ("_frame_equirectangular_domain_pose.json", "_pose.json")


def check_data_root(data_root: os.PathLike | str) -> None:
    """Raise SourceError naming `data_root` unless it is an existing directory."""
    check_root_dir(data_root, SOURCE)


def area_dir(building_id: str, data_root: os.PathLike | str) -> Path:
    """`<root>/<area>`; raises SourceError naming it if missing."""
    check_data_root(data_root)
    d = Path(data_root) / building_id
    if not d.is_dir():
        raise SourceError(f"{d}: area folder not found")
    return d


def pose_name(file_name: str) -> str:
    """`camera_<uuid>_<room>_frame_equirectangular_domain_pose.json` -> `camera_<uuid>_<room>`."""
    for s in POSE_SUFFIXES:
        if file_name.endswith(s):
            return file_name[: -len(s)]
    return Path(file_name).stem


def scan_positions(building_id: str, data_root: os.PathLike | str) -> ScanPositions:
    """Scan positions from `<area>/pano/pose/*_pose.json` `camera_location` (z-up area frame, metres),
    sorted by file name; names are the `camera_<uuid>_<room>` stems. No mesh parse."""
    pose_dir = area_dir(building_id, data_root) / "pano" / "pose"
    if not pose_dir.is_dir():
        raise SourceError(f"{pose_dir}: pose folder not found")
    files = sorted(p for p in pose_dir.iterdir() if p.name.endswith("_pose.json") and p.is_file())
    if not files:
        raise SourceError(f"{pose_dir}: no *_pose.json files")
    names, xyz = [], np.zeros((len(files), 3))
    for i, f in enumerate(files):
        try:
            data = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise SourceError(f"{f}: cannot read pose JSON: {e}") from None
        loc = data.get("camera_location") if isinstance(data, dict) else None
        try:
            arr = np.asarray(loc, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise SourceError(f"{f}: 'camera_location' missing or not 3 numbers (got {loc!r})") from None
        if not np.isfinite(arr).all():
            raise SourceError(f"{f}: 'camera_location' is not finite: {loc!r}")
        xyz[i] = arr
        names.append(pose_name(f.name))
    return ScanPositions(names=names, xyz=xyz)


def semantic_class(material_name: str) -> str:
    """The class field of a semantic material name (`class_instance_roomType_roomNum_areaNum`)."""
    return strip_blender_suffix(material_name).split("_", 1)[0]


def load_building(building_id: str, data_root: os.PathLike | str, *,
                  label_tolerance: float = DEFAULT_LABEL_TOLERANCE_M,
                  scan_margin: float = DEFAULT_SCAN_MARGIN_M, source: str = SOURCE) -> Building:
    """Load a Stanford2D3D area into a Building (label_space "s2d3d_class"). See the module docstring.

    Raises SourceError (file + problem) for missing/malformed files; unknown class names are a warning.
    """
    d = area_dir(building_id, data_root)
    scans = scan_positions(building_id, data_root)
    rgb_path, sem_path = d / "3d" / "rgb.obj", d / "3d" / "semantic.obj"
    for p in (rgb_path, sem_path):
        if not p.is_file():
            raise SourceError(f"{p}: file not found")
    warnings: list[str] = []
    mesh, _ = render_mesh_from_obj(rgb_path, "y", warnings)
    sem = read_obj(sem_path, up="y")
    classes = s2d3d_classes()
    mat_label = np.full(len(sem.material_names) + 1, UNLABELLED, dtype=np.int32)  # last = no usemtl
    unknown: dict[str, int] = {}
    for i, name in enumerate(sem.material_names):
        cls = semantic_class(name)
        if cls == UNKNOWN_CLASS:
            continue
        if cls in classes:
            mat_label[i] = classes[cls]
        else:
            unknown[cls] = unknown.get(cls, 0) + int((sem.face_material == i).sum())
    if unknown:
        warnings.append(f"{sem_path}: material classes not in s2d3d_classes.tsv ({{class: faces}} {unknown}); "
                        f"those faces are UNLABELLED")
    sem_labels = mat_label[np.where(sem.face_material >= 0, sem.face_material, len(sem.material_names))]
    mesh.face_label, transfer = transfer_face_labels(sem.vertices, sem.faces, sem_labels, mesh.vertices,
                                                     mesh.faces, label_tolerance)
    if transfer["n_beyond_tolerance"]:
        warnings.append(f"{rgb_path}: {transfer['n_beyond_tolerance']} of {len(mesh.faces)} faces are farther than "
                        f"{label_tolerance} m from every face of {sem_path}; they are UNLABELLED")
    flagged, scan_msgs = flag_scans_outside(scans.names, scans.xyz, mesh.vertices, scan_margin)
    warnings += [f"{d / 'pano' / 'pose'}: {m}" for m in scan_msgs]
    attrs = {
        "source": source, "building_id": building_id, "format": "stanford2d3d", "label_space": LABEL_SPACE,
        "color_source": mesh.color_source, "files": {"rgb": str(rgb_path), "semantic": str(sem_path)},
        "n_vertices": int(len(mesh.vertices)), "n_faces": int(len(mesh.faces)), "n_scans": len(scans.names),
        "flagged_views": flagged, "unknown_classes": unknown, "label_transfer": transfer,
        "warnings": list(warnings),
    }
    return Building(source=source, building_id=building_id, scans=scans, mesh=mesh, label_space=LABEL_SPACE,
                    warnings=warnings, attrs=attrs)
