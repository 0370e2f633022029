"""Render stage: building mesh + scan positions -> 4-camera equirectangular rig via Blender Cycles.

This is the only module of v360 that imports `bpy`, and it does so only inside functions that run in
a Blender worker process, so `import v360.stages.render` never starts Blender.

Process model
-------------
`run(ctx)` (the stage wrapper) writes a small job JSON into a temporary directory and runs
`python -m v360.stages.render JOB.json OUT.npz` in a fresh subprocess. The subprocess loads the
building once (`v360.sources.load_building`), builds the Blender scene once, renders every camera
of the shard, and writes the arrays to OUT.npz; the wrapper loads them and writes them to the store.
A fresh Blender process per shard is how render workers are recycled: the process exits after its
building, so Blender's memory goes back to the system. A failure of the subprocess raises in the
wrapper with the tail of the subprocess's log; a `SourceError` inside it is re-raised as a
`SourceError`.

What is rendered (see `render_building_views`)
----------------------------------------------
- One mesh object from `Building.mesh` (built with `foreach_set`, flat shaded) and one material
  per (colour material, source label) pair, named `material_name(label, colour material)`, so the
  Cryptomatte *material* matte identifies the source label of every sample.
- Unlit colour: each material is an Emission shader (strength 1) fed by the material's image texture
  through the mesh UVs, by the mesh's colour attribute (`color_source == "vertex_color"`), or by the
  flat Kd colour. All bounces 0, `emission_sampling = 'NONE'` (no light tree over the mesh), world
  black, denoising and adaptive sampling off, fixed seed, persistent data on, Standard view transform.
  Cycles' Combined pass is scene linear; its sRGB encoding gives back the texture values.
- Equirectangular PANO camera at rotation (90 deg, 0, 0): Blender's mapping is the one of
  `v360.conventions.pixel_directions` (up to the sample-0 offset cancelled below).
- Pixel filter: box of width 1 by default (`pixel_filter`, `filter_width`), so colour is the mean
  over the pixel's area and matte coverage the fraction of the pixel's area.
- One multilayer EXR (32-bit float, uncompressed) per render in a temporary directory, read back
  with OpenEXR and deleted.

Outputs per camera (shapes for one camera; H = params.height, W = 2H, K = params.matte_ranks)
- color uint8 (H, W, 3): sRGB encoding of the linear Combined pass (anti-aliased over
  `samples`), optionally raised to 1/gamma (see RenderParams.gamma), 0 where nothing is hit.
- depth float32 (H, W): Cycles' Z pass, which for a panoramic camera is the Euclidean distance
  along the ray and comes from sample 0 only; 0 where the pixel-centre ray hits nothing (Cycles
  writes 1e10 there). Cycles' sample 0 lands ~5e-4 px from the pixel centre (its filter-table
  centre); that offset is measured once per process and cancelled with the camera shift (see
  `_BlenderScene._calibrate_centre_offset`), so the rays of sample 0 are the pixel-centre rays.
- normal float32 (H, W, 3): unit world-frame normal of the surface hit by the pixel-centre ray,
  oriented towards the camera (n . d < 0), 0 where nothing is hit. Cycles' Normal pass is averaged
  over the samples (and not renormalised), so it is taken from a second, 1-sample render of each
  camera (Normal and Depth passes only), where the only sample is the pixel-centre ray. The
  1-sample renders of a shard run after all its full renders, so the sample-count change resets
  Cycles' persistent session once per shard, not once per camera (each 1-sample render then costs
  about 0.1 s at 1M faces, the reset about 0.3 s once).
- matte_label int32 (H, W, K), matte_coverage float32 (H, W, K): Cryptomatte material ranks,
  decoded through the manifest in the EXR header (MurmurHash3 of the material names as fallback),
  mapped to source labels. Ranks of materials with the same source label (same label, different
  colour material) are merged (coverages summed) and the result is sorted by coverage, so rank 0 is
  the majority-vote label. Coverage is the fraction of the pixel's filter-weighted samples; the part
  of a pixel that sees nothing is not listed. Empty ranks: label -1, coverage 0. A surface whose
  source label is UNLABELLED (-1) appears as label -1 with non-zero coverage.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from v360 import conventions
from v360.pipeline.stage import ArraySpec, ConfigError, Params, Stage, param
from v360.sources.building import UNLABELLED, Building, RenderMesh, SourceError

OUTPUT_NAMES = ("color", "depth", "normal", "matte_label", "matte_coverage")
_LAYER = "v360"  # view layer name (prefix of the EXR channel names)
_LOG_TAIL_CHARS = 4000


@dataclass(frozen=True)
class RenderParams(Params):
    """Parameters of the render stage."""

    stage_name: ClassVar[str] = "render"

    height: int = param(conventions.DEFAULT_HEIGHT, ge=8, le=8192,
                        doc="panorama rows H; the width is W = 2H")
    samples: int = param(512, ge=1, le=65536,
                         doc="Cycles samples per pixel for colour and labels (the paper uses 512); "
                             "depth and normals are pixel-centre values whatever this is")
    baseline: float = param(conventions.DEFAULT_BASELINE_M, gt=0.0, le=10.0,
                            doc="rig baseline b in metres (down = t - b z, up = t + b z, right = t + b x)")
    matte_ranks: int = param(6, ge=1, le=16,
                             doc="K: Cryptomatte ranks kept per pixel (Cryptomatte depth)")
    gamma: float | None = param(None,
                                doc="colour gamma: None or 1.0 = off (colour is the texture value as "
                                    "it is: sRGB encoding of the linear render). Otherwise the "
                                    "sRGB-encoded colour c in [0, 1] is written as c ** (1 / gamma) "
                                    "(gamma > 1 brightens)")
    pixel_filter: str = param("BOX", choices=("BOX", "BLACKMAN_HARRIS", "GAUSSIAN"),
                              doc="Cycles pixel filter for colour and labels. BOX (default) with "
                                  "filter_width 1: a pixel's samples cover exactly the pixel, so matte "
                                  "coverage is the fraction of the pixel's area. Note Cycles' support is "
                                  "2 x filter_width for BLACKMAN_HARRIS and 6 x for GAUSSIAN")
    filter_width: float = param(1.0, ge=0.01, le=10.0, doc="Cycles pixel filter width in pixels")
    seed: int = param(0, ge=0, le=2**31 - 1, doc="Cycles sampling seed (fixed: renders are deterministic)")
    threads: int = param(0, ge=0, significant=False,
                         doc="Blender render threads; 0 = $V360_THREADS_PER_WORKER (set by the pipeline's "
                             "local cluster) or else one per core")
    timeout_s: float = param(0.0, ge=0.0, significant=False,
                             doc="kill a render subprocess after this many seconds (0 = no limit)")

    def check(self) -> None:
        if self.gamma is not None and not (0.05 <= self.gamma <= 20.0):
            raise ConfigError(f"render.gamma = {self.gamma!r}: must be null or in [0.05, 20]")

    @property
    def width(self) -> int:
        return 2 * self.height


# --------------------------------------------------------------------------------------------
# Material naming and Cryptomatte ids (pure Python / numpy)
# --------------------------------------------------------------------------------------------

def material_name(label: int, color_material: int) -> str:
    """Blender material name of the (source label, colour material) pair; `color_material` -1 =
    colour from the vertex colours. The label is recovered with `label_from_material_name`."""
    cm = "vc" if color_material < 0 else str(int(color_material))
    return f"v360_L{int(label)}_M{cm}"


def label_from_material_name(name: str) -> int | None:
    """Source label encoded in a `material_name`, or None for any other name."""
    if not name.startswith("v360_L"):
        return None
    body = name[len("v360_L"):]
    lab, sep, _ = body.partition("_M")
    if not sep:
        return None
    try:
        return int(lab)
    except ValueError:
        return None


def murmurhash3_32(data: bytes, seed: int = 0) -> int:
    """MurmurHash3 x86 32-bit of `data` (the hash Cryptomatte uses for names)."""
    m32 = 0xFFFFFFFF
    c1, c2 = 0xCC9E2D51, 0x1B873593
    h = seed & m32
    n = len(data)
    nblocks = n // 4

    def rotl(x: int, r: int) -> int:
        return ((x << r) | (x >> (32 - r))) & m32

    for i in range(nblocks):
        k = int.from_bytes(data[4 * i:4 * i + 4], "little")
        k = rotl((k * c1) & m32, 15)
        h ^= (k * c2) & m32
        h = (rotl(h, 13) * 5 + 0xE6546B64) & m32
    tail = data[4 * nblocks:]
    k = 0
    if len(tail) >= 3:
        k ^= tail[2] << 16
    if len(tail) >= 2:
        k ^= tail[1] << 8
    if len(tail) >= 1:
        k ^= tail[0]
        k = rotl((k * c1) & m32, 15)
        h ^= (k * c2) & m32
    h ^= n
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & m32
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & m32
    h ^= h >> 16
    return h


def cryptomatte_id(name: str) -> int:
    """The uint32 bit pattern of the float32 Cryptomatte id of `name` (MurmurHash3 with the
    Cryptomatte fix that keeps the float finite and normal)."""
    h = murmurhash3_32(name.encode("utf-8"))
    exponent = (h >> 23) & 0xFF
    if exponent in (0, 255):
        h ^= 1 << 23
    return h


def face_material_groups(mesh: RenderMesh) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Group faces by (colour material, source label).

    Returns (group int32 (M,) index per face, groups [(colour material or -1, label)]), groups in
    sorted order. With `color_source == "vertex_color"` the colour material is -1 for every face.
    """
    labels = np.asarray(mesh.face_label, dtype=np.int64)
    if mesh.color_source == "vertex_color":
        mats = np.full(labels.shape, -1, dtype=np.int64)
    else:
        mats = np.asarray(mesh.face_material, dtype=np.int64)
    key = (mats + 1) * (1 << 32) + (labels + (1 << 31))
    uniq, inverse = np.unique(key, return_inverse=True)
    groups = [(int(k >> 32) - 1, int((k & 0xFFFFFFFF) - (1 << 31))) for k in uniq.tolist()]
    return inverse.astype(np.int32).reshape(-1), groups


def decode_cryptomatte(ids: np.ndarray, coverage: np.ndarray, id_to_label: dict[int, int],
                       k: int) -> tuple[np.ndarray, np.ndarray]:
    """Cryptomatte ranks -> source-label ranks.

    ids: float32 (H, W, R) rank ids (as rendered), coverage: float32 (H, W, R), R >= k.
    id_to_label: uint32 id bit pattern -> source label.
    Ranks of the same label are merged (coverage summed), sorted by coverage (descending) and cut
    to k. Returns (labels int32 (H, W, k), -1 where empty; coverage float32 (H, W, k)).
    """
    ids = np.ascontiguousarray(ids, dtype=np.float32)
    bits = ids.view(np.uint32)
    cov = np.array(coverage, dtype=np.float32)
    keys = np.array(sorted(id_to_label), dtype=np.uint32)
    vals = np.array([id_to_label[int(x)] for x in keys], dtype=np.int32)
    lab = np.full(bits.shape, UNLABELLED, dtype=np.int32)
    if len(keys):
        pos = np.clip(np.searchsorted(keys, bits), 0, len(keys) - 1)
        found = keys[pos] == bits
        lab[found] = vals[pos[found]]
    else:
        found = np.zeros(bits.shape, dtype=bool)
    # Samples of materials that are not ours (none exist in our scenes) and empty ranks count as none.
    cov[~found] = 0.0
    cov[~(cov > 0)] = 0.0
    r = bits.shape[-1]
    for i in range(1, r):
        for j in range(i):
            same = (lab[..., i] == lab[..., j]) & (cov[..., i] > 0) & (cov[..., j] > 0)
            if same.any():
                cov[..., j][same] += cov[..., i][same]
                cov[..., i][same] = 0.0
    order = np.argsort(-cov, axis=-1, kind="stable")
    cov = np.take_along_axis(cov, order, axis=-1)[..., :k]
    lab = np.take_along_axis(lab, order, axis=-1)[..., :k]
    lab[cov <= 0] = UNLABELLED
    if cov.shape[-1] < k:  # fewer rendered ranks than asked (cannot happen with our depth rule)
        pad = k - cov.shape[-1]
        cov = np.concatenate([cov, np.zeros(cov.shape[:-1] + (pad,), np.float32)], axis=-1)
        lab = np.concatenate([lab, np.full(lab.shape[:-1] + (pad,), UNLABELLED, np.int32)], axis=-1)
    return lab.astype(np.int32), cov.astype(np.float32)


def encode_color(linear_rgb: np.ndarray, gamma: float | None = None) -> np.ndarray:
    """Scene-linear float (..., 3) -> sRGB uint8 (..., 3), optionally raised to 1/gamma."""
    enc = conventions.srgb_encode(linear_rgb)
    if gamma is not None and gamma != 1.0:
        enc = np.power(enc, 1.0 / gamma)
    return np.clip(np.rint(enc * 255.0), 0, 255).astype(np.uint8)


def clean_depth(z: np.ndarray) -> np.ndarray:
    """Cycles Z pass float (H, W) -> depth float32 (H, W), 0 where nothing is hit."""
    z = np.asarray(z, dtype=np.float32)
    miss = ~np.isfinite(z) | (z >= conventions.BLENDER_DEPTH_MISS) | (z <= 0)
    return np.where(miss, np.float32(0.0), z).astype(np.float32)


def orient_normals(normal: np.ndarray, hit: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) facing the camera (n . d < 0), 0 where `hit` is False or the
    normal is degenerate."""
    n = np.asarray(normal, dtype=np.float64)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = hit[..., None] & (length > 1e-6)
    n = np.where(ok, n / np.where(length > 0, length, 1.0), 0.0)
    flip = np.sum(n * directions, axis=-1, keepdims=True) > 0
    n = np.where(flip, -n, n)
    return n.astype(np.float32)


def _check_mesh(mesh: RenderMesh) -> None:
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise SourceError(f"render mesh: vertices {v.shape} / faces {f.shape} are not (N,3)/(M,3)")
    if len(f) == 0:
        raise SourceError("render mesh has no faces")
    if not np.isfinite(v).all():
        raise SourceError("render mesh has non-finite vertices")
    if f.min() < 0 or f.max() >= len(v):
        raise SourceError("render mesh: face vertex index out of range")
    m = len(f)
    if np.shape(mesh.face_label) != (m,) or np.shape(mesh.face_material) != (m,):
        raise SourceError("render mesh: face_label / face_material do not have one entry per face")
    if mesh.color_source == "vertex_color":
        if mesh.vertex_colors is None or np.shape(mesh.vertex_colors) != (len(v), 3):
            raise SourceError("render mesh: color_source is vertex_color but vertex_colors is not (N,3)")
    elif mesh.color_source != "texture":
        raise SourceError(f"render mesh: unknown color_source {mesh.color_source!r}")
    else:
        fm = np.asarray(mesh.face_material)
        if fm.min() < 0 or fm.max() >= len(mesh.materials):
            raise SourceError("render mesh: face_material index out of range")
        if mesh.face_uv is not None and np.shape(mesh.face_uv) != (m, 3, 2):
            raise SourceError(f"render mesh: face_uv {np.shape(mesh.face_uv)} is not (M,3,2)")


# --------------------------------------------------------------------------------------------
# Blender (everything below that touches bpy runs only in a Blender worker process)
# --------------------------------------------------------------------------------------------

def _render_threads(p: RenderParams) -> int:
    """Blender render threads: params.threads, else the pipeline's V360_THREADS_PER_WORKER, else 0
    (Blender's automatic choice: one per core)."""
    if p.threads > 0:
        return p.threads
    try:
        return max(0, int(os.environ.get("V360_THREADS_PER_WORKER", "0")))
    except ValueError:
        return 0


class _BlenderScene:
    """The scene of one building in the current Blender process; renders one camera at a time."""

    def __init__(self, mesh: RenderMesh, params: RenderParams, workdir: str, warnings: list[str]):
        import bpy  # noqa: WPS433 (Blender only here)

        self.bpy = bpy
        self.params = params
        self.exr_path = os.path.join(workdir, "render.exr")
        self.crypto_depth = max(2, params.matte_ranks + (params.matte_ranks % 2))
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        self.scene = scene
        self._setup_render(scene, params, self.exr_path)
        groups, self.groups = face_material_groups(mesh)
        self.name_to_label = {}
        obj = self._build_mesh(mesh, groups, warnings)
        scene.collection.objects.link(obj)
        self._build_world(scene)
        self.camera = self._build_camera(scene)
        self.centre_offset_px = self._calibrate_centre_offset(warnings)

    # -- scene setup ---------------------------------------------------------------------------
    def _setup_render(self, scene: Any, p: RenderParams, exr_path: str, persistent: bool = True) -> None:
        r = scene.render
        r.engine = "CYCLES"
        r.resolution_x = p.width
        r.resolution_y = p.height
        r.resolution_percentage = 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.film_transparent = False
        r.use_persistent_data = persistent
        r.use_compositing = False
        r.use_sequencer = False
        r.dither_intensity = 0.0
        threads = _render_threads(p)
        r.threads_mode = "FIXED" if threads > 0 else "AUTO"
        if threads > 0:
            r.threads = threads
        r.use_file_extension = False
        r.filepath = exr_path
        ims = r.image_settings
        ims.media_type = "MULTI_LAYER_IMAGE"
        ims.color_depth = "32"  # Cryptomatte ids need full floats
        ims.exr_codec = "NONE"
        vs = scene.view_settings
        vs.view_transform = "Standard"
        vs.look = "None"
        vs.exposure = 0.0
        vs.gamma = 1.0
        scene.display_settings.display_device = "sRGB"

        c = scene.cycles
        c.device = "CPU"
        c.samples = p.samples
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.max_bounces = 0
        for name in ("diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces",
                     "transparent_max_bounces"):
            setattr(c, name, 0)
        c.caustics_reflective = False
        c.caustics_refractive = False
        c.seed = p.seed
        c.use_animated_seed = False
        c.pixel_filter_type = p.pixel_filter
        c.filter_width = p.filter_width
        c.sample_clamp_direct = 0.0
        c.sample_clamp_indirect = 0.0
        c.film_exposure = 1.0
        c.use_layer_samples = "IGNORE"
        # No lights exist (emission shaders only, black world): skip building a light tree. This
        # saves a fixed cost per render (~5% at 64 spp on 1M faces; nothing measurable at 512 spp).
        c.use_light_tree = False

        vl = scene.view_layers[0]
        vl.name = _LAYER
        vl.use_pass_combined = True
        vl.use_pass_z = True
        vl.use_pass_normal = False           # see set_phase: only in the 1-sample renders
        vl.use_pass_cryptomatte_material = True
        vl.use_pass_cryptomatte_object = False
        vl.use_pass_cryptomatte_asset = False
        vl.pass_cryptomatte_depth = self.crypto_depth

    def _build_world(self, scene: Any) -> None:
        bpy = self.bpy
        world = bpy.data.worlds.new("v360_black")
        world.color = (0.0, 0.0, 0.0)
        if world.node_tree is not None:
            nt = world.node_tree
            nt.nodes.clear()
            bg = nt.nodes.new("ShaderNodeBackground")
            bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            bg.inputs["Strength"].default_value = 0.0
            out = nt.nodes.new("ShaderNodeOutputWorld")
            nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
        world.cycles.sampling_method = "NONE"  # a black world needs no importance map
        scene.world = world

    def _build_camera(self, scene: Any) -> Any:
        bpy = self.bpy
        cd = bpy.data.cameras.new("v360_pano")
        cd.type = "PANO"
        cd.panorama_type = "EQUIRECTANGULAR"
        cd.latitude_min, cd.latitude_max = -math.pi / 2, math.pi / 2
        cd.longitude_min, cd.longitude_max = -math.pi, math.pi
        cd.clip_start = 1e-5
        cd.clip_end = 1e5
        cam = bpy.data.objects.new("v360_pano", cd)
        cam.rotation_mode = "XYZ"
        cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
        scene.collection.objects.link(cam)
        scene.camera = cam
        return cam

    def _build_mesh(self, mesh: RenderMesh, groups: np.ndarray, warnings: list[str]) -> Any:
        bpy = self.bpy
        verts = np.ascontiguousarray(mesh.vertices, dtype=np.float32).reshape(-1)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.int32).reshape(-1)
        n_v, n_f = len(verts) // 3, len(faces) // 3
        me = bpy.data.meshes.new("v360_building")
        me.vertices.add(n_v)
        me.vertices.foreach_set("co", verts)
        me.loops.add(3 * n_f)
        me.loops.foreach_set("vertex_index", faces)
        me.polygons.add(n_f)
        me.polygons.foreach_set("loop_start", np.arange(0, 3 * n_f, 3, dtype=np.int32))
        me.polygons.foreach_set("material_index", groups)

        use_texture = mesh.color_source == "texture"
        has_uv = use_texture and mesh.face_uv is not None
        if has_uv:
            uv = me.uv_layers.new(name="UVMap")
            uv.data.foreach_set("uv", np.ascontiguousarray(mesh.face_uv, dtype=np.float32).reshape(-1))
        if mesh.color_source == "vertex_color":
            ca = me.color_attributes.new("v360_color", "BYTE_COLOR", "POINT")
            rgba = np.ones((n_v, 4), dtype=np.float32)
            rgba[:, :3] = np.asarray(mesh.vertex_colors, dtype=np.float32) / 255.0
            ca.data.foreach_set("color_srgb", rgba.reshape(-1))

        me.update()
        me.shade_flat()

        images: dict[str, Any] = {}
        warned_uv = False
        for cm, label in self.groups:
            name = material_name(label, cm)
            mat = bpy.data.materials.new(name)
            if mat.name != name:  # Blender renamed it (cannot happen with our unique names)
                raise RuntimeError(f"Blender renamed material {name!r} to {mat.name!r}")
            self.name_to_label[name] = label
            mat.cycles.emission_sampling = "NONE"
            nt = mat.node_tree
            nt.nodes.clear()
            emit = nt.nodes.new("ShaderNodeEmission")
            emit.inputs["Strength"].default_value = 1.0
            out = nt.nodes.new("ShaderNodeOutputMaterial")
            out.target = "CYCLES"
            nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
            if cm < 0:
                node = nt.nodes.new("ShaderNodeVertexColor")
                node.layer_name = "v360_color"
                nt.links.new(node.outputs["Color"], emit.inputs["Color"])
            else:
                src = mesh.materials[cm]
                if src.texture and not has_uv:
                    if not warned_uv:
                        warnings.append("render mesh has textures but no UVs: flat material colours used")
                        warned_uv = True
                if src.texture and has_uv:
                    img = images.get(src.texture)
                    if img is None:
                        try:
                            img = bpy.data.images.load(src.texture, check_existing=True)
                        except RuntimeError as e:
                            raise SourceError(f"texture {src.texture}: cannot be read ({e})") from e
                        if img.size[0] == 0 or img.size[1] == 0:
                            raise SourceError(f"texture {src.texture}: cannot be read (empty image)")
                        img.colorspace_settings.name = "sRGB"
                        images[src.texture] = img
                    tex = nt.nodes.new("ShaderNodeTexImage")
                    tex.image = img
                    tex.interpolation = "Linear"
                    tex.extension = "REPEAT"
                    nt.links.new(tex.outputs["Color"], emit.inputs["Color"])
                else:
                    lin = conventions.srgb_decode(np.asarray(src.color, dtype=np.float64))
                    emit.inputs["Color"].default_value = (float(lin[0]), float(lin[1]), float(lin[2]), 1.0)
            me.materials.append(mat)
        obj = bpy.data.objects.new("v360_building", me)
        return obj

    def _calibrate_centre_offset(self, warnings: list[str]) -> tuple[float, float]:
        """Measure where Cycles' sample 0 lands in its pixel and shift the camera to cancel it.

        Cycles sends sample 0 through the filter table's centre, which is not exactly the pixel
        centre: measured +4.9e-4 px in u and -4.9e-4 px in v (row direction) for the box filter
        (5.3e-4 for Blackman-Harris 1.5), independent of resolution, seed and sample count. At
        grazing incidence that is a 3e-4 relative depth error at H = 128. This renders a cube
        around a camera at the origin in a throw-away scene with the same film settings (1 sample,
        Position pass), measures the offset of the sample-0 rays from the pixel-centre directions
        of `conventions.pixel_directions`, and sets the building camera's shift so that sample 0
        is the pixel-centre ray (residual ~1e-6 px). Returns the measured offset (du, dv) in pixels.
        """
        import OpenEXR

        bpy = self.bpy
        p = self.params
        main = self.scene
        cal = bpy.data.scenes.new("v360_calibrate")
        try:
            self._setup_render(cal, p, self.exr_path.replace("render.exr", "calibrate.exr"),
                               persistent=False)
            cal.cycles.samples = 1
            vl = cal.view_layers[0]
            vl.use_pass_cryptomatte_material = False
            vl.use_pass_normal = False
            vl.use_pass_position = True
            cal.world = main.world
            me = bpy.data.meshes.new("v360_calibrate_cube")
            corners = np.array([[x, y, z] for z in (-1.0, 1.3) for y in (-1.1, 1.2) for x in (-1.2, 1.1)])
            quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
            me.from_pydata(corners.tolist(), [], quads)
            me.update()
            cube = bpy.data.objects.new("v360_calibrate_cube", me)
            cal.collection.objects.link(cube)
            cam = bpy.data.objects.new("v360_calibrate_cam", self.camera.data.copy())
            cam.rotation_mode = "XYZ"
            cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
            cam.location = (0.0, 0.0, 0.0)
            cal.collection.objects.link(cam)
            cal.camera = cam
            bpy.ops.render.render(write_still=True, scene=cal.name)
            with OpenEXR.File(cal.render.filepath, separate_channels=True) as f:
                ch = {k: np.array(c.pixels, dtype=np.float64) for part in f.parts for k, c in part.channels.items()}
            os.remove(cal.render.filepath)
            pos = np.stack([ch[f"{_LAYER}.Position.{c}"] for c in "XYZ"], axis=-1)
            h, w = p.height, p.width
            u, v = conventions.direction_to_pixel(pos, h, w)
            du = u - np.arange(w)[None, :]
            du = (du + w / 2) % w - w / 2
            dv = v - np.arange(h)[:, None]
            band = np.abs(np.arange(h) + 0.5 - h / 2) < h / 3
            off_u = float(np.median(du[band]))
            off_v = float(np.median(dv[band]))
        finally:
            for ob in list(cal.collection.objects):
                data = ob.data
                bpy.data.objects.remove(ob)
                if isinstance(data, bpy.types.Mesh):
                    bpy.data.meshes.remove(data)
                elif isinstance(data, bpy.types.Camera):
                    bpy.data.cameras.remove(data)
            bpy.data.scenes.remove(cal)
        if not (abs(off_u) < 0.05 and abs(off_v) < 0.05):
            warnings.append(f"sample-0 offset calibration gave ({off_u:.4g}, {off_v:.4g}) px; not compensated")
            return (off_u, off_v)
        # shift_x moves the rays by shift_x * W pixels in u, shift_y by -shift_y * H in v (measured)
        self.camera.data.shift_x = -off_u / w
        self.camera.data.shift_y = off_v / h
        return (off_u, off_v)

    # -- rendering -----------------------------------------------------------------------------
    def set_phase(self, samples: int, *, normal: bool, matte: bool) -> None:
        """Set the sample count and the passes of the next renders. A persistent Cycles session
        keeps the sample count it was created with (measured, bpy 5.0.1: later changes of
        `cycles.samples` or of the sample subset are ignored), so this toggles persistent data off
        and on, which makes the next render start a new session (one scene sync)."""
        r = self.scene.render
        self.scene.cycles.samples = int(samples)
        vl = self.scene.view_layers[0]
        vl.use_pass_normal = normal
        vl.use_pass_cryptomatte_material = matte
        r.use_persistent_data = False
        r.use_persistent_data = True

    def render(self, xyz: np.ndarray) -> dict[str, Any]:
        """Render from camera centre xyz; returns {channel name: float32 (H, W)} and the header's
        Cryptomatte manifest under key "__manifest__" (dict name -> uint32 id)."""
        import OpenEXR

        self.camera.location = tuple(float(x) for x in xyz)
        self.bpy.ops.render.render(write_still=True)
        channels: dict[str, Any] = {}
        manifest: dict[str, int] | None = None
        with OpenEXR.File(self.exr_path, separate_channels=True) as f:
            for part in f.parts:
                for key, value in part.header.items():
                    if key.startswith("cryptomatte/") and key.endswith("/manifest"):
                        base = key[: -len("manifest")]
                        layer_name = part.header.get(base + "name", "")
                        if str(layer_name).endswith("CryptoMaterial"):
                            manifest = {k: int(v, 16) for k, v in json.loads(value).items()}
                for name, ch in part.channels.items():
                    channels[name] = np.array(ch.pixels, dtype=np.float32, copy=True)
        os.remove(self.exr_path)
        channels["__manifest__"] = manifest
        return channels

    def id_to_label(self, manifest: dict[str, int] | None) -> dict[int, int]:
        """uint32 Cryptomatte id -> source label for our materials (manifest first, hash fallback)."""
        table: dict[int, int] = {}
        for name, label in self.name_to_label.items():
            if manifest is not None and name in manifest:
                table[manifest[name]] = label
            else:
                table[cryptomatte_id(name)] = label
        return table

    def close(self) -> None:
        self.bpy.ops.wm.read_factory_settings(use_empty=True)


def _channel(ch: dict, name: str) -> np.ndarray:
    key = f"{_LAYER}.{name}"
    if key not in ch:
        raise RuntimeError(f"render EXR lacks channel {key}; has {sorted(k for k in ch if k != '__manifest__')}")
    return ch[key]


def render_building_views(building: Building, camera_xyz: np.ndarray, params: RenderParams, *,
                          warnings: list[str] | None = None,
                          timings: dict | None = None) -> dict[str, np.ndarray]:
    """Render every camera of `camera_xyz` in the current (Blender) process.

    building: the loaded building (only `building.mesh` is used).
    camera_xyz: float (..., 3) camera centres, world frame (e.g. (V, 4, 3) from
      `conventions.rig_positions`). Cameras are not rotated.
    Returns {"color": uint8 (..., H, W, 3), "depth": float32 (..., H, W),
      "normal": float32 (..., H, W, 3), "matte_label": int32 (..., H, W, K),
      "matte_coverage": float32 (..., H, W, K)} with the leading axes of camera_xyz.
    warnings: list that receives human-readable warnings. timings: dict that receives wall
      seconds "scene_s" (scene build), "full_s" and "centre_s" (lists, per camera: the full render
      and the 1-sample normal render), the same as process CPU seconds ("*_cpu_s"), and
      "centre_offset_px" (the cancelled sample-0 offset).
    """
    warnings = [] if warnings is None else warnings
    timings = {} if timings is None else timings
    cams = np.asarray(camera_xyz, dtype=np.float64)
    if cams.shape[-1:] != (3,) or not np.isfinite(cams).all():
        raise ValueError(f"camera_xyz must be finite (..., 3), got shape {cams.shape}")
    lead = cams.shape[:-1]
    flat = cams.reshape(-1, 3)
    n = len(flat)
    h, w, k = params.height, params.width, params.matte_ranks
    _check_mesh(building.mesh)
    out = {
        "color": np.zeros((n, h, w, 3), np.uint8),
        "depth": np.zeros((n, h, w), np.float32),
        "normal": np.zeros((n, h, w, 3), np.float32),
        "matte_label": np.full((n, h, w, k), UNLABELLED, np.int32),
        "matte_coverage": np.zeros((n, h, w, k), np.float32),
    }
    directions = conventions.pixel_directions(h, w)
    for key in ("full_s", "centre_s", "full_cpu_s", "centre_cpu_s"):
        timings.setdefault(key, [])
    workdir = tempfile.mkdtemp(prefix="v360-render-")
    scene = None
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        scene = _BlenderScene(building.mesh, params, workdir, warnings)
        timings["scene_s"] = time.perf_counter() - t0
        timings["scene_cpu_s"] = time.process_time() - c0
        timings["faces"] = int(len(building.mesh.faces))
        timings["materials"] = len(scene.groups)
        timings["centre_offset_px"] = list(scene.centre_offset_px)
        id_table = None
        levels = scene.crypto_depth // 2
        for i, xyz in enumerate(flat):
            t0, c0 = time.perf_counter(), time.process_time()
            ch = scene.render(xyz)
            rgb = np.stack([_channel(ch, f"Combined.{c}") for c in "RGB"], axis=-1)
            depth = clean_depth(_channel(ch, "Depth.Z"))
            if id_table is None:
                id_table = scene.id_to_label(ch["__manifest__"])
                if ch["__manifest__"] is None:
                    warnings.append("render EXR has no Cryptomatte manifest: ids decoded by MurmurHash3")
            ids, cov = [], []
            for lvl in range(levels):
                base = f"CryptoMaterial{lvl:02d}"
                ids += [_channel(ch, f"{base}.r"), _channel(ch, f"{base}.b")]
                cov += [_channel(ch, f"{base}.g"), _channel(ch, f"{base}.a")]
            labels, coverage = decode_cryptomatte(np.stack(ids, -1), np.stack(cov, -1), id_table, k)
            out["color"][i] = encode_color(rgb, params.gamma)
            out["depth"][i] = depth
            out["matte_label"][i] = labels
            out["matte_coverage"][i] = coverage
            timings["full_s"].append(time.perf_counter() - t0)
            timings["full_cpu_s"].append(time.process_time() - c0)
        # Pixel-centre normals: one 1-sample render per camera, after all full renders (one
        # persistent-session reset for the sample-count change, not one per camera).
        scene.set_phase(1, normal=True, matte=False)
        for i, xyz in enumerate(flat):
            t0, c0 = time.perf_counter(), time.process_time()
            ch = scene.render(xyz)
            normal = np.stack([_channel(ch, f"Normal.{c}") for c in "XYZ"], axis=-1)
            centre_depth = clean_depth(_channel(ch, "Depth.Z"))
            hit = out["depth"][i] > 0
            length = np.linalg.norm(normal, axis=-1)
            if hit.any() and np.abs(length[hit] - 1.0).max() > 1e-3:
                raise RuntimeError("the 1-sample Normal pass is not unit (Cycles did not render 1 "
                                   f"sample?): length range {length[hit].min()}..{length[hit].max()}")
            if not np.array_equal(hit, centre_depth > 0):
                warnings.append(f"camera {i}: pixel-centre hits differ between the full and the "
                                f"1-sample render at {int(np.sum(hit != (centre_depth > 0)))} pixels")
            out["normal"][i] = orient_normals(normal, hit, directions)
            timings["centre_s"].append(time.perf_counter() - t0)
            timings["centre_cpu_s"].append(time.process_time() - c0)
    finally:
        if scene is not None:
            scene.close()
        shutil.rmtree(workdir, ignore_errors=True)
    return {name: arr.reshape(lead + arr.shape[1:]) for name, arr in out.items()}


# --------------------------------------------------------------------------------------------
# Worker subprocess
# --------------------------------------------------------------------------------------------

def _load_job_building(job: dict) -> Building:
    if job.get("building_pickle"):
        import pickle

        with open(job["building_pickle"], "rb") as fh:
            return pickle.load(fh)
    try:
        from v360.sources import load_building
    except ImportError as e:  # pragma: no cover - until the sources package provides it
        raise RuntimeError("v360.sources.load_building is not available") from e
    return load_building(job["source"], job["building_id"], job.get("data_root"))


def worker_main(argv: list[str]) -> int:
    """Entry point of the render subprocess: `python -m v360.stages.render JOB.json OUT.npz`.

    JOB.json: {"source", "building_id", "data_root", "camera_xyz": (V, 4, 3) nested lists,
    "params": RenderParams.resolved(), optional "building_pickle": path of a pickled Building}.
    Writes OUT.npz with the output arrays and "__meta__" (JSON: warnings, timings); on failure
    writes OUT.npz.error.json ({"type", "message"}) and exits non-zero.
    """
    if len(argv) != 2:
        print("usage: python -m v360.stages.render JOB.json OUT.npz", file=sys.stderr)
        return 2
    job_path, out_path = argv
    try:
        with open(job_path) as fh:
            job = json.load(fh)
        params = RenderParams(**job["params"])
        t0 = time.perf_counter()
        building = _load_job_building(job)
        load_s = time.perf_counter() - t0
        warnings: list[str] = []
        timings: dict = {"load_s": load_s}
        out = render_building_views(building, np.asarray(job["camera_xyz"], dtype=np.float64), params,
                                    warnings=warnings, timings=timings)
        import bpy

        meta = json.dumps({"warnings": warnings, "timings": timings,
                           "blender": bpy.app.version_string, "threads": _render_threads(params),
                           "building_warnings": list(building.warnings),
                           "color_source": building.mesh.color_source,
                           "flagged_views": [int(v) for v in building.attrs.get("flagged_views", [])]},
                          default=str)
        tmp = out_path + ".part"
        with open(tmp, "wb") as fh:
            np.savez(fh, __meta__=np.array(meta), **out)
        os.replace(tmp, out_path)
        return 0
    except BaseException as e:  # report every failure to the parent
        traceback.print_exc()
        info = {"type": "SourceError" if isinstance(e, SourceError) else type(e).__name__,
                "message": str(e)}
        try:
            with open(out_path + ".error.json", "w") as fh:
                json.dump(info, fh)
        except OSError:
            pass
        return 3 if isinstance(e, SourceError) else 1


def _log_tail(path: str, n: int = _LOG_TAIL_CHARS) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - n))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def render_in_subprocess(job: dict, timeout_s: float | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Run one render job in a fresh Blender subprocess; returns (arrays, meta).

    Raises SourceError when the building's inputs are bad, RuntimeError (with the tail of the
    subprocess log) on any other failure or on timeout.
    """
    what = f"{job.get('source')}/{job.get('building_id')}"
    with tempfile.TemporaryDirectory(prefix="v360-render-job-") as tmp:
        job_path = os.path.join(tmp, "job.json")
        out_path = os.path.join(tmp, "out.npz")
        log_path = os.path.join(tmp, "render.log")
        with open(job_path, "w") as fh:
            json.dump(job, fh)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        cmd = [sys.executable, "-m", "v360.stages.render", job_path, out_path]
        with open(log_path, "wb") as log:
            try:
                proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                      timeout=timeout_s or None, check=False)
            except subprocess.TimeoutExpired as e:
                raise RuntimeError(f"render of {what} timed out after {timeout_s} s; log tail:\n"
                                   f"{_log_tail(log_path)}") from e
        if proc.returncode != 0 or not os.path.exists(out_path):
            info = {}
            if os.path.exists(out_path + ".error.json"):
                with open(out_path + ".error.json") as fh:
                    info = json.load(fh)
            msg = info.get("message", "")
            if info.get("type") == "SourceError":
                raise SourceError(msg)
            raise RuntimeError(f"render subprocess for {what} failed (exit {proc.returncode})"
                               f"{': ' + info.get('type', '') + ': ' + msg if info else ''}\n"
                               f"--- log tail ---\n{_log_tail(log_path)}")
        with np.load(out_path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in OUTPUT_NAMES}
            meta = json.loads(str(z["__meta__"]))
    return arrays, meta


def run(ctx: Any) -> None:
    """Stage wrapper: render this shard's views (all 4 rig cameras each) in a Blender subprocess
    and write color, depth, normal, matte_label and matte_coverage, shaped (len(views), 4, ...)."""
    params: RenderParams = ctx.params
    views = list(ctx.views)
    scan = np.asarray(ctx.scan_xyz, dtype=np.float64).reshape(-1, 3)[views]
    cams = conventions.rig_positions(scan, params.baseline)  # (n, 4, 3)
    data_root = getattr(ctx, "data_root", None)
    job = {"source": ctx.source, "building_id": ctx.building_id,
           "data_root": None if data_root is None else str(data_root),
           "camera_xyz": cams.tolist(), "params": params.resolved()}
    arrays, meta = render_in_subprocess(job, params.timeout_s or None)
    for name in OUTPUT_NAMES:
        ctx.write(name, arrays[name])
    for message in meta.get("warnings", []):
        ctx.warn(f"render: {message}")
    if views and views[0] == 0:  # building-level facts: reported once, by the shard holding view 0
        for message in meta.get("building_warnings", []):
            ctx.warn(f"source: {message}")
    names = list(getattr(ctx, "scan_names", []) or [])
    for v in meta.get("flagged_views", []):
        if v in views:
            ctx.warn(f"view {v} ({names[v] if v < len(names) else '?'}) is flagged: its scan position lies "
                     "outside the mesh", view=v)
    record = getattr(ctx, "record", None)
    if callable(record):
        record("color_source", meta.get("color_source"))
        record("blender_version", meta.get("blender"))
        tm = meta.get("timings", {})
        record("render", {"blender": meta.get("blender"), "threads": meta.get("threads"),
                          "scene_s": tm.get("scene_s"), "load_s": tm.get("load_s"),
                          "camera_s": [round(a + b, 3) for a, b in zip(tm.get("full_s", []), tm.get("centre_s", []))],
                          "centre_offset_px": tm.get("centre_offset_px")})


def render_dims(p: RenderParams) -> dict:
    """Panorama size, matte ranks and rig baseline (the sizes every stage's arrays are made of)."""
    return {"H": p.height, "W": 2 * p.height, "K": p.matte_ranks, "baseline": p.baseline}


STAGE = Stage(
    name="render",
    inputs=(),
    outputs=(
        ArraySpec("color", "uint8", ("H", "W", 3), fill=0,
                  doc="sRGB texture colour, unlit; 0 where nothing is hit"),
        ArraySpec("depth", "float32", ("H", "W"), fill=0.0,
                  doc="Euclidean distance from the camera centre along d, metres; 0 = no surface"),
        ArraySpec("normal", "float32", ("H", "W", 3), fill=0.0,
                  doc="unit world-frame normal, oriented towards the camera (n·d < 0); 0 = none"),
        ArraySpec("matte_label", "int32", ("H", "W", "K"), fill=UNLABELLED,
                  doc="source label of each matte rank, rank 0 = largest coverage; −1 = empty rank (coverage 0) or an unlabelled face (coverage > 0)"),
        ArraySpec("matte_coverage", "float32", ("H", "W", "K"), fill=0.0,
                  doc="coverage fraction of each rank over the pixel's samples"),
    ),
    params=RenderParams,
    version="1",
    run=run,
    dims=render_dims,
    doc="Blender Cycles unlit render of the 4-camera equirectangular rig: colour, pixel-centre "
        "depth and normals, Cryptomatte material ranks mapped to source labels",
)


if __name__ == "__main__":
    sys.exit(worker_main(sys.argv[1:]))
