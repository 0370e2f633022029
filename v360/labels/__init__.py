"""Label tables (v360.labels.tables) with one strict TSV reader."""
from .tables import (LABEL_SPACES, STRUCTURAL_NAMES, LabelTables, load_label_tables, read_tsv, remap_labels,
                     semantic_to_layout, tables_for, tsv_lines)

__all__ = ["LABEL_SPACES", "STRUCTURAL_NAMES", "LabelTables", "load_label_tables", "read_tsv", "remap_labels",
           "semantic_to_layout", "tables_for", "tsv_lines"]
