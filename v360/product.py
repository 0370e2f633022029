"""The composition root: which stages the product has, in dependency order.

The one module that names the product's stages; it sits above everything (the stage framework,
pipeline, render, report, stages) and nothing of the framework imports it: the command line and the
workers load it by name (framework.registry.DEFAULT_REGISTRY).
"""
from __future__ import annotations

from v360.framework.registry import Registry
from v360.render import stage as render
from v360.report import stage as report
from v360.stages import bottom_boundary, crf, edge_scan, label_remap, matte_labels, validity


def default_registry() -> Registry:
    """The product's stage chain: render -> ... -> report."""
    return Registry([render.STAGE, matte_labels.STAGE, label_remap.STAGE, crf.STAGE, edge_scan.STAGE,
                     bottom_boundary.STAGE, validity.STAGE, report.STAGE])
