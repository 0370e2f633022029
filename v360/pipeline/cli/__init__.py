"""The command line: v360-build and v360-stage (build), and what --status / --dry-run print (status)."""
from v360.pipeline.cli.build import build_main, stage_main

__all__ = ["build_main", "stage_main"]
