"""Render parameters and the render's output arrays (shared by the stage, the worker and the scene)."""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import ClassVar

from v360 import conventions
from v360.errors import ConfigError
from v360.framework.stage import Params, param

OUTPUT_NAMES = ("color", "depth", "normal", "matte_label", "matte_coverage")
SAMPLING_ROUTES = ("fixed", "adaptive")  # render.sampling choices (see RenderParams.sampling)
# Cycles GPU backends, in the order `render.device = "auto"` tries them (v360 name -> Cycles name)
GPU_BACKENDS = {"optix": "OPTIX", "cuda": "CUDA", "hip": "HIP", "oneapi": "ONEAPI", "metal": "METAL"}
DEVICES = ("cpu", "auto") + tuple(GPU_BACKENDS)  # render.device choices
GPU_RESOURCE = "GPU"  # the dask worker resource a render task asks for when render.device is not "cpu"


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
    sampling: str = param("fixed", choices=SAMPLING_ROUTES,
                          doc="sampling route of colour and labels: 'fixed' = every pixel gets `samples` "
                              "(the paper's route, the reference); 'adaptive' = Cycles adaptive sampling: "
                              "every pixel gets adaptive_min_samples, then sampling stops per pixel once "
                              "its colour noise estimate is below adaptive_threshold, at most `samples`")
    adaptive_threshold: float = param(0.0003, ge=0.0, le=1.0,
                                      doc="adaptive route: Cycles noise threshold (smaller = more samples; "
                                          "0 = Cycles' automatic choice from the sample count)")
    adaptive_min_samples: int = param(16, ge=0, le=65536,
                                      doc="adaptive route: samples every pixel gets before the noise test "
                                          "(0 = Cycles' automatic choice); at most `samples`")
    threads: int = param(0, ge=0, significant=False,
                         doc="Blender render threads; 0 = $V360_THREADS_PER_WORKER (set by the pipeline's "
                             "local cluster) or else one per core")
    timeout_s: float = param(0.0, ge=0.0, significant=False,
                             doc="kill a render subprocess after this many seconds (0 = no limit)")
    process_shards: int = param(16, ge=1, le=100000, significant=False,
                                doc="shards one Blender process renders before it is replaced by a fresh "
                                    "one (1 = a fresh process per shard); it keeps the scene of its last "
                                    "building, so shards of one building after the first skip the "
                                    "process start, the building load and the scene build")
    process_max_growth_mb: int = param(2048, ge=0, significant=False,
                                       doc="replace a Blender process after a shard once its resident "
                                           "memory has grown by more than this since its first shard "
                                           "(MiB; 0 = no limit)")

    device: str = param("cpu", choices=DEVICES, significant=False,
                        doc="Cycles render device: 'cpu' (default), 'auto' (the first GPU backend with a "
                            "device, in the order optix, cuda, hip, oneapi, metal, else the CPU), or one "
                            "backend; a backend without a device is an error at start-up. Not in the task "
                            "key (docs/conventions.md, 'Render device'): the marker records the device used")
    gpu_ids: tuple[int, ...] = param((), significant=False,
                                     doc="GPUs of the chosen backend to render on, as indices into the list "
                                         "Blender reports for it (after CUDA_VISIBLE_DEVICES and the like); "
                                         "empty = all of them")

    def check(self) -> None:
        if self.gpu_ids:
            if any(i < 0 for i in self.gpu_ids) or len(set(self.gpu_ids)) != len(self.gpu_ids):
                raise ConfigError(f"render.gpu_ids = {list(self.gpu_ids)}: must be distinct indices >= 0")
            if self.device == "cpu":
                raise ConfigError(f"render.gpu_ids = {list(self.gpu_ids)}: only for a GPU render.device "
                                  "(render.device = 'cpu')")
        if self.gamma is not None and not (0.05 <= self.gamma <= 20.0):
            raise ConfigError(f"render.gamma = {self.gamma!r}: must be null or in [0.05, 20]")
        if self.sampling == "adaptive" and self.adaptive_min_samples > self.samples:
            raise ConfigError(f"render.adaptive_min_samples = {self.adaptive_min_samples}: must not exceed "
                              f"render.samples = {self.samples}")

    def significant(self) -> dict:
        """The task-key values, with the settings that cannot change the output normalised: on the
        fixed route the adaptive_* values are unused and count as their defaults, and gamma 1.0
        is no gamma (None). Normalised to the defaults rather than dropped, so the keys of stores
        written with the defaults do not change."""
        sig = super().significant()
        if self.sampling != "adaptive":
            for f in dataclasses.fields(self):
                if f.name.startswith("adaptive_"):
                    sig[f.name] = f.default
        if sig.get("gamma") == 1.0:
            sig["gamma"] = None
        return sig

    @property
    def width(self) -> int:
        return 2 * self.height


def render_dims(p: RenderParams) -> dict:
    """Panorama size, matte ranks and rig baseline (the sizes every stage's arrays are made of)."""
    return {"H": p.height, "W": 2 * p.height, "K": p.matte_ranks, "baseline": p.baseline}


def render_threads(p: RenderParams) -> int:
    """Blender render threads: params.threads, else the pipeline's V360_THREADS_PER_WORKER, else 0
    (Blender's automatic choice: one per core)."""
    if p.threads > 0:
        return p.threads
    try:
        return max(0, int(os.environ.get("V360_THREADS_PER_WORKER", "0")))
    except ValueError:
        return 0
