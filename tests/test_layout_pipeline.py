"""The six label/layout stages through the real pipeline (CLI, zarr store, markers), fed by an
analytic render stage (tests/helpers/layout_stages.py)."""
from __future__ import annotations

import numpy as np
import zarr

from helpers.analytic import analytic_boundaries, rig_cameras
from helpers.layout_stages import scene_of
from v360.conventions import theta_to_row
from v360.pipeline.cli import build as cli

REG = "helpers.layout_stages:layout_registry"


def test_layout_stages_in_the_pipeline(tmp_path):
    lst = tmp_path / "buildings.txt"
    lst.write_text("synthetic/box_room\nsynthetic/furniture_room\n")
    out = tmp_path / "store.zarr"
    args = ["--buildings", str(lst), "--out", str(out), "--workers", "0", "--quiet", "--registry", REG,
            "--set", "render.height=64"]
    assert cli.build_main(args) == 0
    for bid in ("box_room", "furniture_room"):
        g = zarr.open_group(str(out), mode="r")[f"synthetic/{bid}"]
        a = {name: np.asarray(arr[:]) for name, arr in g.arrays()}
        n = 2
        assert a["source_label"].shape == (n, 4, 64, 128) and a["source_label"].dtype == np.int32
        assert a["semantic"].dtype == np.uint8 and a["layout"].dtype == np.uint8
        assert a["boundary_top"].shape == (n, 4, 128) and a["boundary_top"].dtype == np.float32
        assert a["layout_usable"].shape == (n, 4) and a["layout_usable"].dtype == bool
        assert a["valid_top_fraction"].dtype == np.float32
        assert set(np.unique(a["layout"])) <= {1, 2, 3}
        assert a["layout_usable"].all() and a["depth_valid"].all()
        scene, scans = scene_of(bid)
        for v in range(n):
            for c, cam in enumerate(rig_cameras(scans[v])):
                tt, tb = analytic_boundaries(scene, cam, 128)
                top = theta_to_row(a["boundary_top"][v, c], 64) - theta_to_row(tt, 64)
                bot = theta_to_row(a["boundary_bottom"][v, c], 64) - theta_to_row(tb, 64)
                assert np.sqrt(np.nanmean(top ** 2)) < 0.35 and np.sqrt(np.nanmean(bot ** 2)) < 0.5
                assert np.isfinite(bot).mean() > 0.95
    # everything is done: a second build does nothing and still succeeds
    assert cli.build_main(args) == 0
