"""Render parameters and the render's output arrays (shared by the stage, the worker and the scene)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from v360 import conventions
from v360.errors import ConfigError
from v360.pipeline.stage import Params, param

OUTPUT_NAMES = ("color", "depth", "normal", "matte_label", "matte_coverage")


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


def render_dims(p: RenderParams) -> dict:
    """Panorama size, matte ranks and rig baseline (the sizes every stage's arrays are made of)."""
    return {"H": p.height, "W": 2 * p.height, "K": p.matte_ranks, "baseline": p.baseline}

