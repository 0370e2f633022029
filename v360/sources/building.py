"""In-memory building representation shared by every source adapter and the render stage.

Adapters (matterport3d, stanford2d3d, synthetic) turn files into these objects; nothing here
imports Blender. All geometry is in the building's world frame: metres, z up.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from v360.errors import SourceError  # noqa: F401 - re-exported: the sources raise it

# Source label used for faces that carry no label (Matterport3D category -1, Stanford2D3D <UNK>).
UNLABELLED = -1


@dataclass
class Material:
    """A colour material of the render mesh.

    name: the source material name (from the .mtl), kept for reporting.
    texture: absolute path of the diffuse texture image, or None.
    color: sRGB-encoded diffuse colour in [0, 1] (the .mtl Kd) used where there is no texture.
    """

    name: str
    texture: str | None = None
    color: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass
class RenderMesh:
    """Triangle mesh to render, with per-face source labels.

    vertices: float64 (N, 3) world frame, metres, z up.
    faces: int64 (M, 3) vertex indices.
    face_uv: float32 (M, 3, 2) texture coordinates per face corner, or None.
    face_material: int32 (M,) index into `materials`.
    materials: colour materials.
    vertex_colors: uint8 (N, 3) sRGB vertex colours, or None. Used for colour when
        `color_source == "vertex_color"` (Matterport3D without the textured mesh).
    face_label: int32 (M,) source label per face: Matterport3D category_mapping `index`
        (1-based), Stanford2D3D class id (manifests/s2d3d_classes.tsv); UNLABELLED (-1) = none.
    color_source: "texture" or "vertex_color".
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    materials: list[Material]
    face_label: np.ndarray
    face_uv: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    color_source: str = "texture"


@dataclass
class ScanPositions:
    """Scan positions of a building in the source's order. names: list[str]; xyz: float64 (V, 3)."""

    names: list[str]
    xyz: np.ndarray


@dataclass
class Building:
    """A loaded building: scan positions, its render mesh and everything worth reporting.

    label_space: "mp3d_category" or "s2d3d_class" — which table `face_label` indexes.
    warnings: human-readable warnings recorded while loading (shown in attrs and the QA report).
    attrs: JSON-serialisable facts for the store's building attrs (e.g. color_source, file names).
    """

    source: str
    building_id: str
    scans: ScanPositions
    mesh: RenderMesh
    label_space: str
    warnings: list[str] = field(default_factory=list)
    attrs: dict = field(default_factory=dict)
