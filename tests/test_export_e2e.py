"""v360-export on a store the real pipeline rendered (Blender, 1 sample per pixel, the box room)."""
from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402

from v360.export.cli import main  # noqa: E402
from v360.reader import open_dataset, sample_corners  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.blender]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export_e2e")
    (tmp / "list.txt").write_text("synthetic/box_room\n")
    code = "import sys; from v360.pipeline.cli.build import build_main; sys.exit(build_main())"
    r = subprocess.run([sys.executable, "-c", code, "--buildings", "list.txt", "--out", "out/360v.zarr",
                        "--set", "render.samples=1", "--workers", "1", "--data-root", f"synthetic={tmp / 'src'}"],
                       cwd=tmp, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / "out/360v.zarr"


def test_rendered_store_exports_to_pano3d_and_reads_back(rendered, tmp_path):
    out = tmp_path / "p"
    assert main(["--store", str(rendered), "--format", "pano3d", "--out", str(out), "--no-progress"]) == 0
    ds = open_dataset(rendered)
    names = yaml.safe_load((out / "pano3d_demo.yaml").read_text())
    assert list(names) == ["box_room"] and len(names["box_room"]) == ds.views["synthetic/box_room"]
    for name in names["box_room"]:
        view = int(name.split("_", 1)[0])
        for pos in ("center", "down", "up", "right"):
            f = str(out / "demo" / "box_room" / name).replace("center", pos)
            s = ds.sample("synthetic/box_room", view, pos)
            assert np.array_equal(cv2.cvtColor(cv2.imread(f), cv2.COLOR_BGR2RGB), s["color"])
            depth = cv2.imread(f.replace("emission", "depth").replace(".png", ".exr"), cv2.IMREAD_ANYDEPTH)
            assert np.array_equal(depth, np.where(s["depth_valid"], s["depth"], np.float32(np.inf)))
            sem = cv2.imread(f.replace("emission", "semantic_map").replace(".png", ".exr"))[:, :, 0]
            assert np.array_equal(sem, s["nyu40"])
            # the real render's walls give the box room's 4 corners in every camera
            assert len(sample_corners(s)) == 4


def test_rendered_store_at_256_is_refused_for_horizonnet(rendered, tmp_path, capsys):
    assert main(["--store", str(rendered), "--format", "horizonnet", "--out", str(tmp_path / "h")]) == 2
    assert "--set render.height=512" in capsys.readouterr().err
