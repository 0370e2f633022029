"""Procedural buildings written in the real Matterport3D / Stanford2D3D file formats.

The generator meshes simple Manhattan rooms (walls, floor, ceiling as subdivided, triangulated
quads with UVs and flat-colour PNG textures), furniture boxes and wall decals, then WRITES them:

Matterport3D format (`<out_dir>/<name>/...`, flattened layout, or `<out_dir>/<name>/<name>/...`):
    house_segmentations/<name>.house    H, L, R, S, V, P (panoramas), I, C, O, E lines, as real houses:
                                        no portal lines, a C line for each of the 1659 categories
                                        (category index = table index - 1, raw_category names with
                                        '#' for spaces), I lines naming the bare panorama uuid
    house_segmentations/<name>.ply      binary PLY, category_id = category_mapping.tsv `index`
    matterport_mesh/<hash>/<hash>.obj   + .mtl + <hash>_NNN.png; same triangulation as the PLY (scan_like:
                                        another grid) but faces grouped by material and vertices in
                                        reverse order
Stanford2D3D format (`<out_dir>/<name>/...`):
    3d/rgb.obj + rgb.mtl + rgb_textures/  y-up, `f v/vt/vn` faces grouped by colour material
    3d/semantic.obj + semantic.mtl        y-up, quads with negative indices, one material per
                                          instance `class_instance_roomType_roomNum_areaNum`
    pano/pose/camera_<uuid>_<room>_frame_equirectangular_domain_pose.json   camera_location (z-up)

Buildings: box_room, cluttered_room, l_room, two_rooms (Matterport3D format), s2d3d_office and
s2d3d_box_room (the box_room geometry, markers and scans in the Stanford2D3D format, for the
golden tests through that adapter), large_room (~1M faces, `generate_large`), scan_like (the
defects of real scans: rotated, tripod holes, reversed windings, unlabelled wall and ceiling
patch, furniture bottoms in the floor plane, a view above a table; see scan_like.py), and the rooms of issue 15 (real_rooms.py: sloped_x_room,
sloped_y_room, vaulted_room, soffit_room, beam_room, platform_room, sunken_room), and the furnished
`bedroom` (furnished.py), and the room kinds of issue 25 (room_kinds.py: ceiling_holes_room,
corridor_room, pentagon_room, kitchen_room). Fused versions of any of them (a simulated scanner's TSDF reconstruction,
issue 25) come from scanner.py.

Modules: geometry (truth records, mesher), scenes (the scenes and `build_scene`), scan_like, real_rooms,
furnished, room_kinds, writers, scanner (fused rooms).

`generate(name, out_dir) -> Truth` writes a building and returns its analytic truth; `truth(name)`
returns the truth without writing. The adapters in this package read the files back, so tests
and the demo use the same code path as real data. Nothing here imports Blender.

Conventions of the geometry: metres, z up; every face's normal (right-hand rule on its vertex
order) points to the side it is seen from (except scan_like's reversed third): room surfaces inward, box faces outward. Decals sit
DECAL_OFFSET_M in front of their wall. In `box_room` the two markers are *insets*: separate faces
in the wall plane (the wall is meshed around them), labelled wall, so depth stays the analytic
ray-box distance everywhere.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from v360.errors import SourceError

from .geometry import (BUILDINGS, DECAL_OFFSET_M, DEFAULT_CELL_M, DEMO_BUILDINGS, FORMATS, GENERATOR_VERSION,
                       MP3D_RAW, TEXTURE_SIZE, Box, Surface, Truth)
from .scenes import SCENES, build_scene, Scene, truth
from .writers import write_scene

__all__ = ["BUILDINGS", "DECAL_OFFSET_M", "DEFAULT_CELL_M", "DEMO_BUILDINGS", "FORMATS", "GENERATOR_VERSION",
           "MP3D_RAW", "TEXTURE_SIZE", "Box", "Surface", "Truth", "truth", "generate", "generate_large",
           "default_cache_dir", "ensure_generated"]


def generate(name: str, out_dir: os.PathLike | str, *, layout: str = "flat") -> Truth:
    """Write synthetic building `name` under `out_dir` (a data root) and return its Truth.

    Matterport3D-format buildings go to `<out_dir>/<name>/...` (layout "flat") or
    `<out_dir>/<name>/<name>/...` (layout "nested", the zips unpacked under a house folder);
    Stanford2D3D-format buildings (`s2d3d_*`) go to `<out_dir>/<name>/{3d,pano}`. `large_room` = generate_large.
    """
    if name == "large_room":
        return generate_large(out_dir, layout=layout)
    sc, tr = build_scene(name)
    return write_scene(sc, tr, out_dir, layout)


def _area(sc: Scene) -> float:
    return float(sum(np.linalg.norm(np.cross(s.u, s.v)) for s in sc.mesher.surfaces))


def generate_large(out_dir: os.PathLike | str, n_faces: int = 1_000_000, *, name: str = "large_room",
                   layout: str = "flat") -> Truth:
    """Write the cluttered room finely subdivided to about `n_faces` triangles (render benchmark) as
    Matterport3D building `name` under `out_dir`. Returns its Truth."""
    cell = math.sqrt(2.0 * _area(SCENES["large_room"](DEFAULT_CELL_M)) / max(int(n_faces), 100))
    sc, tr = build_scene("large_room", cell=cell)
    sc.name, tr.name, tr.building_id = name, name, name
    return write_scene(sc, tr, out_dir, layout)


# --------------------------------------------------------------------------------------------
# Cache used by the `synthetic` source adapter
# --------------------------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME` (or `~/.cache`) + `/v360/synthetic-<GENERATOR_VERSION>`."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "v360" / f"synthetic-{GENERATOR_VERSION}"


def ensure_generated(name: str, root: os.PathLike | str | None = None) -> Path:
    """Make sure `<root>/<name>` holds building `name`, generating it if absent. Generation writes into a
    temporary folder inside root and renames it into place, so readers never see a partial building and
    concurrent workers are safe. Returns the data root."""
    if name not in BUILDINGS:
        raise SourceError(f"unknown synthetic building {name!r}; known: {', '.join(BUILDINGS)}")
    root = Path(root) if root is not None else default_cache_dir()
    final = root / name
    stamp = final / "v360_synthetic.json"
    if final.exists() or final.is_symlink():
        try:
            generator = json.loads(stamp.read_text()).get("generator")
        except (OSError, ValueError, AttributeError):
            generator = None
        if generator == GENERATOR_VERSION:
            return root
        if generator is None:  # not written by this generator (the stamp is renamed in with the folder)
            raise SourceError(f"synthetic building folder {final}: exists but was not written by v360's synthetic "
                             f"generator (no valid {stamp.name}); v360 never deletes it: move it away or "
                             "choose another --data-root synthetic=DIR")
        # written by another generator version: move it aside, then regenerate
        old = root / f".{name}.old-{os.getpid()}-{time.time_ns()}"
        try:
            os.rename(final, old)
        except OSError:
            pass
        shutil.rmtree(old, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=root))
    try:
        generate(name, tmp)
        (tmp / name / "v360_synthetic.json").write_text(json.dumps({"name": name, "generator": GENERATOR_VERSION}))
        try:
            os.rename(tmp / name, final)
        except OSError:
            if not final.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root
