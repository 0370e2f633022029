"""The Blender scene of one building: the only module of v360 that imports `bpy`.

It does so only inside functions that run in a Blender worker process (v360.render.worker), so
importing it never starts Blender.

Process model
-------------
Blender runs only in render subprocesses (v360.render.worker), started and recycled by
v360.render.server: one persistent process per pipeline worker, which keeps the scene of the
building it last rendered (`build_scene`) and renders shard after shard of it (`render_views`
into memory-mapped output buffers), and is replaced after `render.process_shards` shards or when
its memory grows by `render.process_max_growth_mb`. `render_building_views` (build, render,
close) is the one-shot form (the fresh-process route of `worker.run_job`); both live in
v360.render.shard. A failure in the
subprocess raises in the parent with the tail of the subprocess's log; a `SourceError` inside it
is re-raised as a `SourceError`.

What is rendered (see `shard.render_views`)
----------------------------------------------
- One mesh object from `Building.mesh` (built with `foreach_set`, flat shaded) and one material
  per (colour material, source label) pair, named `material_name(label, colour material)`, so the
  Cryptomatte *material* matte identifies the source label of every sample.
- Unlit colour: each material is an Emission shader (strength 1) fed by the material's image texture
  through the mesh UVs, by the mesh's colour attribute (`color_source == "vertex_color"`), or by the
  flat Kd colour. A texture's alpha is ignored (`alpha_mode = 'NONE'`). All bounces 0, `emission_sampling = 'NONE'` (no light tree over the mesh), world
  black, denoising off, adaptive sampling off unless `sampling = "adaptive"` (`apply_sampling`),
  fixed seed, persistent data on, Standard view transform.
  Cycles' Combined pass is scene linear; its sRGB encoding gives back the texture values.
- Device: the CPU, or the GPUs of one Cycles backend that `render.device` / `render.gpu_ids`
  resolve to in this process (v360.render.devices; never GPU and CPU together), set through the
  Cycles preferences after `read_factory_settings` (`_use_device`).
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
  `BlenderScene._calibrate_centre_offset`), so the rays of sample 0 are the pixel-centre rays.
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
  source label is UNLABELLED (-1) appears as label -1 with non-zero coverage."""
from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from v360 import conventions
from v360.errors import SourceError
from v360.sources.building import RenderMesh

from .cryptomatte import material_name, cryptomatte_id, face_material_groups
from .params import GPU_BACKENDS, RenderParams, render_threads

LAYER = "v360"  # view layer name (prefix of the EXR channel names)


def apply_sampling(cycles: Any, p: RenderParams) -> None:
    """Set the sample count and sampling route of `scene.cycles` for the colour + label renders.

    'adaptive': Cycles stops sampling a pixel once its colour noise estimate is below
    adaptive_threshold, checked after adaptive_min_samples and then in steps. Cryptomatte coverage
    and the colour are normalised by each pixel's own sample count, so both stay means over the
    pixel's samples. Depth comes from sample 0, the same ray in both routes."""
    cycles.samples = p.samples
    cycles.use_adaptive_sampling = p.sampling == "adaptive"
    if p.sampling == "adaptive":
        cycles.adaptive_threshold = p.adaptive_threshold
        cycles.adaptive_min_samples = p.adaptive_min_samples


def _cycles_preferences() -> Any:
    import bpy  # noqa: WPS433 (Blender only here)

    return bpy.context.preferences.addons["cycles"].preferences


def probe_devices() -> dict:
    """What this Blender reports (the probe of v360.render.devices): its version, the GPU backends
    built in, and per backend (and "cpu") the names of the devices it finds, in Blender's order.
    Asks the Cycles preferences (`refresh_devices`, `get_devices_for_type`); may take seconds the
    first time a GPU driver initialises."""
    import bpy  # noqa: WPS433 (Blender only here)

    prefs = _cycles_preferences()
    built_in = {item[0] for item in prefs.get_device_types(bpy.context)}
    prefs.refresh_devices()
    devices: dict[str, list[str]] = {"cpu": [d.name for d in prefs.devices if d.type == "CPU"]}
    compiled = []
    for backend, cycles_name in GPU_BACKENDS.items():
        if cycles_name not in built_in:
            continue
        compiled.append(backend)
        devices[backend] = [d.name for d in prefs.get_devices_for_type(cycles_name) if d.type == cycles_name]
    return {"blender": bpy.app.version_string, "compiled": compiled, "devices": devices}


def _use_device(choice: Any) -> str:
    """Point Cycles' preferences at the chosen device(s) (a devices.DeviceChoice); returns the
    value of `scene.cycles.device` ("CPU" or "GPU"). Preferences are per process, and
    `read_factory_settings` resets them, so this runs after it, once per scene build. Only the
    chosen GPUs are used (never the CPU beside them: a hybrid render is neither route)."""
    if choice is None or not choice.on_gpu:
        return "CPU"
    prefs = _cycles_preferences()
    cycles_name = GPU_BACKENDS[choice.backend]
    prefs.compute_device_type = cycles_name
    gpus = [d for d in prefs.get_devices_for_type(cycles_name) if d.type == cycles_name]
    if len(gpus) <= max(choice.ids):  # resolved in this process a moment ago: cannot happen
        raise RuntimeError(f"Blender lists {len(gpus)} {cycles_name} device(s); render.gpu_ids wants {choice.ids}")
    for d in prefs.devices:
        d.use = False
    for i in choice.ids:
        gpus[i].use = True
    return "GPU"


class BlenderScene:
    """The scene of one building in the current Blender process; renders one camera at a time.
    device: the devices.DeviceChoice to render with (None = the CPU)."""

    def __init__(self, mesh: RenderMesh, params: RenderParams, workdir: str, warnings: list[str],
                 device: Any = None):
        import bpy  # noqa: WPS433 (Blender only here)

        self.bpy = bpy
        self.params = params
        self.exr_path = os.path.join(workdir, "render.exr")
        self.crypto_depth = max(2, params.matte_ranks + (params.matte_ranks % 2))
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.device = device
        self.cycles_device = _use_device(device)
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
        self.rendered = False  # render_views ran on this scene (it then resets the phase first)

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
        threads = render_threads(p)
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
        c.device = self.cycles_device
        apply_sampling(c, p)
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
        vl.name = LAYER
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
                        # Alpha is ignored (the source warns): with alpha, Cycles' Color output is
                        # premultiplied and an RGBA texel with alpha < 1 would come out darker.
                        img.alpha_mode = "NONE"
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
            cal.cycles.use_adaptive_sampling = False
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
            pos = np.stack([ch[f"{LAYER}.Position.{c}"] for c in "XYZ"], axis=-1)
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
        if samples == 1:  # the pixel-centre renders: exactly one sample per pixel, whatever the route
            self.scene.cycles.use_adaptive_sampling = False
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
