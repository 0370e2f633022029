"""The dataset QA report: a self-contained static HTML folder beside the store (see `stage`)."""
from .classes import ClassTable, layout_palette, load_class_table, parse_class_table
from .collect import BuildingResult, collect_building, slug_for
from .params import KINDS, ReportParams
from .stage import STAGE, ReportResult, build_report, run

__all__ = ["STAGE", "ReportParams", "ReportResult", "build_report", "run", "slug_for",
           "ClassTable", "parse_class_table", "load_class_table", "layout_palette", "collect_building",
           "BuildingResult", "KINDS"]
