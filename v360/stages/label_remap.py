"""label_remap: source labels -> structural classes (`semantic`) and NYU40 ids (`nyu40`).

Label tables (all TSV with a header row, in the `v360.manifests` package, loaded strictly):

- `structural_classes.tsv`  id, name, layout, color, description: the 16 structural classes
  (ids fixed, 0 = void) and the layout class each one feeds (none/ceiling/wall/floor/other).
- `mp3d_category_mapping.tsv` (the public Matterport3D table): raw category `index` (1-based,
  the house PLY's `category_id`) -> `mpcat40index` and `nyu40id`. Looked up by the `index`
  value, never by row position.
- `mp3d_mpcat40.tsv`: mpcat40 ids 0-41 and names (to check the names used elsewhere).
- `mpcat40_structural.tsv` (ours): every mpcat40 class -> a structural class name.
- `mp3d_nyu40_fill.tsv` (ours): NYU40 ids for the category rows that have none. The public
  table leaves row 1240 `storage` without an nyu40id; we give it 40 `otherprop`, the NYU40 class
  of most rows of its mpcat40 class (39 objects). Any other empty nyu40id is an error.
- `nyu40_classes.tsv`: NYU40 ids 0-40 and names.
- `s2d3d_classes_map.tsv` (ours): Stanford2D3D class id (0 <UNK>, 1 ceiling ... 13 clutter, the
  source adapter's ids, checked against its `s2d3d_classes.tsv`) -> structural class and NYU40 id.

Source label -1 (unlabelled faces, `v360.sources.building.UNLABELLED`) is void (0) in both
outputs. A source label the tables do not know also becomes 0 and is counted (the wrapper warns).

Known quirk of the public Matterport table, kept as is: rows 79 rug, 231 carpet, 1062 floor
carpet have nyu40id 40 but nyu40class "floor mat" (id 20). We use the id (what NYU40 users
compare against) and only check that the class name is a known NYU40 name.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from v360.labels.tables import remap_labels, tables_for
from v360.framework.stage import ArraySpec, Params, Stage, TaskContext, param

# ----------------------------------------------------------------------------- stage
@dataclass(frozen=True)
class LabelRemapParams(Params):
    stage_name: ClassVar[str] = "label_remap"
    warn_unknown_fraction: float = param(0.0, ge=0.0, le=1.0, significant=False,
                                         doc="warn when more than this fraction of a view's pixels carry "
                                             "source labels the tables do not know (0 = any)")


def run(ctx: TaskContext) -> None:
    """Reads matte_labels.source_label (V, 4, H, W); writes semantic, nyu40 uint8 (V, 4, H, W)."""
    tables = tables_for(ctx)
    space = tables.label_space
    src = ctx.read("source_label")
    sem = np.zeros(src.shape, np.uint8)
    nyu = np.zeros(src.shape, np.uint8)
    for i in range(src.shape[0]):
        for c in range(src.shape[1]):
            s, n, unknown = remap_labels(src[i, c], tables)
            sem[i, c], nyu[i, c] = s, n
            count = int(unknown.sum())
            if count and count > ctx.params.warn_unknown_fraction * unknown.size:
                values = np.unique(src[i, c][unknown])
                ctx.warn(f"label_remap: {count} pixels carry source labels unknown to the {space} tables "
                         f"(set to void): {values[:10].tolist()}{' ...' if values.size > 10 else ''}",
                         view=ctx.views[i], camera=c)
    ctx.write("semantic", sem)
    ctx.write("nyu40", nyu)


STAGE = Stage(
    name="label_remap",
    inputs=("source_label",),
    outputs=(
        ArraySpec("semantic", "uint8", ("H", "W"), fill=0, doc="structural class id (`manifests/structural_classes.tsv`); 0 = void/unlabelled"),
        ArraySpec("nyu40", "uint8", ("H", "W"), fill=0, doc="NYU40 id; 0 = void"),
    ),
    params=LabelRemapParams,
    version="1",
    run=run,
    doc="source labels -> structural classes and NYU40 through the manifests/ tables",
)
