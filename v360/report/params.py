"""Parameters of the QA report and the constants its parts share."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from v360 import conventions
from v360.errors import ConfigError
from v360.framework.stage import Params, param

from . import qa

PAPER_R_360V = 0.14  # the paper's L-vs-inverse-depth correlation of 360V (unlit texture colour)
PAPER_R_LIT = 0.64  # ... and of the lit OmniDepth renders
TOP_COLOR = (0, 230, 0)  # filtered top + reconstructed bottom boundary
RAW_COLOR = (255, 0, 255)  # raw bottom scan
KINDS = ("color", "depth", "normal", "semantic", "layout")
KIND_TITLES = {"color": "colour + layout cues", "depth": "depth", "normal": "normals",
               "semantic": "semantic", "layout": "layout (CRF)"}


@dataclass(frozen=True)
class ReportParams(Params):
    """Parameters of the QA report."""

    stage_name: ClassVar[str] = "report"

    near_m: float = param(0.5, gt=0, doc="outlier rule: 'near' distance in metres")
    near_frac: float = param(0.05, ge=0, le=1, doc="flag a panorama with more than this fraction of pixels "
                                                   "nearer than near_m")
    far_m: float = param(8.0, gt=0, doc="outlier rule: 'far' distance in metres")
    far_frac: float = param(0.25, ge=0, le=1, doc="flag a panorama with more than this fraction of pixels "
                                                  "farther than far_m")
    thumbnail_width: int = param(256, ge=16, le=4096, doc="width of the index-page thumbnails (centre camera)")
    image_width: int = param(512, ge=16, le=8192, doc="width of the view images on building pages (the "
                                                        "panorama is shrunk by an integer factor to fit)")
    max_views_per_page: int = param(25, ge=1, doc="views per building page; more views make more pages")
    image_cameras: tuple[str, ...] = param(conventions.CAMERAS, doc="rig cameras shown in the view grids "
                                                                    "(numbers cover all cameras)")
    depth_max_m: float = param(10.0, gt=0, doc="top of the depth colour scale, metres")
    hist_max_m: float = param(12.0, gt=0, doc="depth histogram range (0, hist_max_m], plus an overflow bin")
    hist_bins: int = param(48, ge=4, le=1000, doc="depth histogram bins")
    lighting_r_max: float = param(0.3, gt=0, le=1, doc="|Pearson r| of L* vs 1/depth above which the "
                                                        "lighting-bias check fails (paper: 0.14 360V, 0.64 lit)")
    max_listed: int = param(200, ge=1, doc="warnings / flagged views / failures listed per building "
                                           "(the rest are counted)")
    png_level: int = param(6, ge=0, le=9, significant=False, doc="zlib level of the PNG files")

    def check(self) -> None:
        bad = [c for c in self.image_cameras if c not in conventions.CAMERAS]
        if bad:
            raise ConfigError(f"report.image_cameras = {list(self.image_cameras)!r}: unknown camera {bad[0]!r} "
                              f"(cameras: {', '.join(conventions.CAMERAS)})")
        if self.near_m >= self.far_m:
            raise ConfigError(f"report.near_m = {self.near_m}: must be < report.far_m = {self.far_m}")

    @property
    def outlier_rule(self) -> qa.OutlierRule:
        return qa.OutlierRule(self.near_m, self.near_frac, self.far_m, self.far_frac)

