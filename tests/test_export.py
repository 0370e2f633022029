"""v360-export: each format read back exactly as its public loader reads it, compared with the store.

The loaders' rules (from the issue; the loaders' code is not used): 3D60 keeps a split-file row
when every path contains the class name and finds each slot by substring of the lower-cased path;
Pano3D derives every file from the `..._emission_center_0.png` name by str.replace on the whole
path; HorizonNet pairs ceiling/floor corner lines and turns corners into 1D boundaries.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import OpenEXR  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402

from helpers import export_store as ES  # noqa: E402
from v360.export.cli import export, main  # noqa: E402
from v360.export import files as F  # noqa: E402
from v360.export.files import JOURNAL, MARKER  # noqa: E402
from v360.layout.corners import WallCorners, corners_to_boundaries  # noqa: E402
from v360.reader import open_dataset, sample_corners  # noqa: E402

H = 256


@pytest.fixture(scope="module")
def store256(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "s.zarr"
    ES.make_store(path, H)
    return path


@pytest.fixture(scope="module")
def store512(tmp_path_factory):
    path = tmp_path_factory.mktemp("store512") / "s.zarr"
    ES.make_store(path, 512, buildings=(ES.BUILDINGS[0], ES.BUILDINGS[3]))
    return path


def _index(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "v360-index.jsonl").read_text().splitlines()]


def _expected_depth(s):
    return np.where(s["depth_valid"], s["depth"], np.float32(np.inf)).astype(np.float32)


# ---------------------------------------------------------------------------- 3D60
def _threed60_rows(split_file: Path, class_name: str) -> list[dict]:
    """The 3D60 loader's row parsing: space-separated, rows kept when every path contains the class
    name, each (placement, type) slot = the first path whose lower-cased text contains both words."""
    rows = [line.split(" ") for line in split_file.read_text().splitlines() if line]
    out = []
    for row in rows:
        if not all(class_name in p for p in row):
            continue
        out.append({(pl, ty): next(p for p in row if pl in p.lower() and ty in p.lower())
                    for pl in ("left_down", "right", "up") for ty in ("color", "depth", "normal")})
    return out


def test_3d60_read_back(store256, tmp_path):
    out = tmp_path / "e3d60"
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(out), "--no-progress", "--workers", "0"]) == 0
    ds = open_dataset(store256)
    index = {r["row"]: r for r in _index(out)}
    n_rows = 0
    cams = {"left_down": "center", "right": "right", "up": "up"}
    for split_file in sorted(out.glob("3d60_*.txt")):
        for cls in ("Matterport3D", "Stanford2D3D"):
            for slots in _threed60_rows(split_file, cls):
                row = " ".join(slots[(pl, ty)] for ty in ("color", "depth", "normal")
                               for pl in ("left_down", "right", "up"))
                rec = index[row]  # each slot got exactly the path written for it, in the loader's order
                assert "TbHJrupSAjP" not in row and rec["building_id"] not in row
                name = f"{rec['source']}/{rec['building_id']}"
                for pl, cam in cams.items():
                    s = ds.sample(name, rec["view"], cam)
                    p = str(out / slots[(pl, "color")])
                    color = cv2.cvtColor(cv2.imread(p, cv2.IMREAD_ANYCOLOR), cv2.COLOR_BGR2RGB)
                    assert color.shape == (H, 2 * H, 3) and np.array_equal(color, s["color"])
                    depth = cv2.imread(str(out / slots[(pl, "depth")]), cv2.IMREAD_ANYDEPTH)
                    channels = OpenEXR.File(str(out / slots[(pl, "depth")])).channels()
                    assert list(channels) == ["Y"] and channels["Y"].pixels.dtype == np.float32
                    assert depth.dtype == np.float32 and depth.shape == (H, 2 * H)
                    assert np.array_equal(depth, _expected_depth(s))
                    assert np.isinf(depth[~s["depth_valid"]]).all()
                    for flags in (cv2.IMREAD_UNCHANGED, cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH):
                        normal = cv2.imread(str(out / slots[(pl, "normal")]), flags)
                        assert normal.dtype == np.float32 and np.array_equal(normal, s["normal"])
                n_rows += 1
    n_views = sum(len(b[3]) for b in ES.BUILDINGS)
    assert n_rows == n_views
    assert (out / "Stanford2D3D").is_dir() and (out / "Matterport3D").is_dir()
    assert json.loads((out / "v360-normals.json").read_text())["invalid"] == [0.0, 0.0, 0.0]


def test_3d60_building_id_with_slot_word_never_in_a_path(store256, tmp_path):
    out = tmp_path / "e"
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(out), "--no-progress", "--workers", "0",
                 "--buildings", "matterport3d/TbHJrupSAjP"]) == 0
    rows = (out / "3d60_val.txt").read_text().split()
    assert len(rows) == 9 and all("TbHJrupSAjP" not in p and ES.MP_UUIDS[0] in p for p in rows)
    assert len(_threed60_rows(out / "3d60_val.txt", "Matterport3D")) == 1


# ---------------------------------------------------------------------------- Pano3D
def test_pano3d_read_back(store256, tmp_path):
    out = tmp_path / "ep3d"
    assert main(["--store", str(store256), "--format", "pano3d", "--out", str(out), "--no-progress", "--workers", "2"]) == 0
    ds = open_dataset(store256)
    recs = {(r["split"], r["building_dir"], r["name"]): r for r in _index(out)}
    seen = 0
    for split_file in sorted(out.glob("pano3d_*.yaml")):
        split = split_file.stem[len("pano3d_"):]
        for bdir, names in yaml.safe_load(split_file.read_text()).items():
            assert "center" not in bdir and "emission" not in bdir
            for name in names:
                rec = recs[(split, bdir, name)]
                filename = os.path.join(str(out), split, bdir, name)
                for pos in ("center", "down", "up", "right"):
                    f = filename.replace("center", pos)  # the loader's position substitution
                    s = ds.sample(f"{rec['source']}/{rec['building_id']}", rec["view"], pos)
                    color = cv2.cvtColor(cv2.imread(f, cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
                    assert np.array_equal(color, s["color"])
                    depth = cv2.imread(f.replace("emission", "depth").replace(".png", ".exr"), cv2.IMREAD_ANYDEPTH)
                    assert np.array_equal(depth, _expected_depth(s))
                    normal = cv2.imread(f.replace("emission", "normal_map").replace(".png", ".exr"),
                                        cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
                    assert np.array_equal(normal, s["normal"])
                    sem = cv2.imread(f.replace("emission", "semantic_map").replace(".png", ".exr"))[:, :, 0]
                    assert sem.dtype == np.uint8 and np.array_equal(sem, s["nyu40"])
                    structure = cv2.imread(f.replace("emission", "layout").replace(".png", ".exr"))
                    assert all(np.array_equal(structure[..., k], s["layout"]) for k in range(3))
                    with np.load(f.replace("emission", "layout").replace(".png", ".npz")) as z:
                        lay = z["arr_0.npy"]
                        assert np.array_equal(lay, z["arr_0"])
                    assert lay.shape == (2, 2 * H)
                    for row, key in ((0, "boundary_top"), (1, "boundary_bottom")):
                        valid = s[f"{key}_valid"]
                        assert valid.any()
                        assert np.abs(lay[row][valid] - s[key][valid] * H / np.pi).max() < 1e-3
                        assert (lay[row][~valid] == 0).all() and (lay[row][valid] > 0).all()
                seen += 1
    assert seen == sum(len(b[3]) for b in ES.BUILDINGS)
    hazard = [r for r in _index(out) if r["building_id"] == "upcenter_emission"]
    assert len(hazard) == 1 and hazard[0]["building_dir"] != "upcenter_emission"


def test_pano3d_refuses_an_out_path_with_a_replace_word(store256, tmp_path, capsys):
    out = tmp_path / "center_export"
    assert main(["--store", str(store256), "--format", "pano3d", "--out", str(out), "--no-progress", "--workers", "0"]) == 2
    assert "'center'" in capsys.readouterr().err and not out.exists()


# ---------------------------------------------------------------------------- HorizonNet
def test_horizonnet_read_back_and_corners(store512, tmp_path):
    out = tmp_path / "ehn"
    assert main(["--store", str(store512), "--format", "horizonnet", "--out", str(out), "--no-progress", "--workers", "0"]) == 0
    ds = open_dataset(store512)
    recs = _index(out)
    assert len(recs) == len(ds.index(layout_valid=True)) > 0
    for rec in recs:
        img, txt = rec["files"]
        s = ds.sample(f"{rec['source']}/{rec['building_id']}", rec["view"], rec["cameras"][0])
        color = cv2.cvtColor(cv2.imread(str(out / img), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
        assert color.shape == (512, 1024, 3) and np.array_equal(color, s["color"])
        assert Path(txt).stem == Path(img).stem and Path(img).parts[-2] == "img" and Path(txt).parts[-2] == "label_cor"
        with open(out / txt) as f:
            cor = np.array([line.strip().split() for line in f if line.strip()], np.float32)
        cor = np.roll(cor[:, :2], -2 * np.argmin(cor[::2, 0]), 0)  # the loader's reordering and checks
        assert (cor[0::2, 0] != cor[1::2, 0]).sum() == 0
        assert (cor[0::2, 1] > cor[1::2, 1]).sum() == 0
        assert np.all(np.diff(cor[0::2, 0]) >= 0)
        n_walls = 4 if rec["building_id"] == "box_room" else 6
        assert len(cor) == 2 * n_walls
        # the loader's 1D boundary in radians, ((y + 0.5) / H - 0.5) * pi, back in v360's theta
        back = WallCorners(x=cor[0::2, 0].astype(np.float64) + 0.5,
                           theta_top=(cor[0::2, 1].astype(np.float64) + 0.5) * np.pi / 512,
                           theta_bottom=(cor[1::2, 1].astype(np.float64) + 0.5) * np.pi / 512,
                           occlusion=np.zeros(len(cor) // 2, bool), axis_deg=0.0)
        top, bottom = corners_to_boundaries(back, 1024)
        tv, bv = s["boundary_top_valid"], s["boundary_bottom_valid"]
        assert np.abs(top - s["boundary_top"])[tv].max() * 512 / np.pi < 1.0
        assert np.abs(bottom - s["boundary_bottom"])[bv].max() * 512 / np.pi < 1.0
        assert len(sample_corners(s)) == n_walls


def test_an_export_refused_after_its_cluster_started_leaves_no_cluster(store256, tmp_path, capsys):
    """--workers 2 starts the local cluster while the export is planned; a refusal found by the
    planning (the wrong height) still closes it: no worker process and no cluster thread is left."""
    import threading

    import psutil

    before = {p.pid for p in psutil.Process().children(recursive=True)}
    out = tmp_path / "h"
    assert main(["--store", str(store256), "--format", "horizonnet", "--out", str(out), "--no-progress", "--workers", "2"]) == 2
    assert "--set render.height=512" in capsys.readouterr().err and not out.exists()
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before and p.is_running()
            and p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(p.cmdline())]
    assert left == []
    assert not [t for t in threading.enumerate() if t.name.startswith("v360-export-cluster")]


def test_horizonnet_refuses_another_height(store256, tmp_path, capsys):
    out = tmp_path / "h"
    assert main(["--store", str(store256), "--format", "horizonnet", "--out", str(out), "--no-progress", "--workers", "0"]) == 2
    assert "--set render.height=512" in capsys.readouterr().err
    assert not out.exists()


# ---------------------------------------------------------------------------- the folder
def test_refuses_a_foreign_non_empty_folder(store256, tmp_path, capsys):
    out = tmp_path / "theirs"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(out), "--no-progress", "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "not created by v360-export" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_resume_skips_identical_files_and_never_overwrites_foreign_ones(store256, tmp_path, capsys):
    out = tmp_path / "r"
    args = ["--store", str(store256), "--format", "3d60", "--out", str(out), "--no-progress", "--workers", "0",
            "--buildings", "synthetic/box_room"]
    assert main(args) == 0
    assert (out / MARKER).is_file() and (out / JOURNAL).is_file()
    assert "3d60_demo.txt" in json.loads((out / MARKER).read_text())["files"]  # the marker lists the files too
    capsys.readouterr()
    assert main(args) == 0
    assert "(0 files written" in capsys.readouterr().out
    # a file of ours that changed is rewritten; a file someone else put where we write is not
    rows = [line.split() for line in (out / "3d60_demo.txt").read_text().splitlines()]
    assert len(rows) == 2
    ours = out / rows[1][1]  # colour Right of one view
    good = ours.read_bytes()
    ours.write_bytes(b"changed")
    row = rows[0]
    foreign = out / row[3]  # depth Left_Down of the other view
    journal = (out / JOURNAL).read_text().splitlines()
    (out / JOURNAL).write_text("\n".join(l for l in journal if row[3] not in l) + "\n")
    marker = json.loads((out / MARKER).read_text())
    marker["files"] = [f for f in marker["files"] if f != row[3]]  # no longer one of ours
    (out / MARKER).write_text(json.dumps(marker))
    foreign.write_bytes(b"someone else's")
    assert main(args) == 1
    captured = capsys.readouterr()
    assert str(foreign) in captured.err and "not written by v360-export" in captured.err
    assert foreign.read_bytes() == b"someone else's" and ours.read_bytes() == good
    # another format into the same folder is refused
    assert main(["--store", str(store256), "--format", "pano3d", "--out", str(out), "--no-progress", "--workers", "0"]) == 2


def test_cli_entry_point_runs_and_summarises(store256, tmp_path):
    import importlib
    import tomllib

    target = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"]["v360-export"]
    module, func = target.split(":")
    assert getattr(importlib.import_module(module), func) is main
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, "-m", "v360.export.cli", "--store", str(store256), "--format", "3d60",
                        "--out", str(out), "--split", "test"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "1 of 1 views exported as 3d60" in r.stdout
    assert (out / "3d60_test.txt").is_file() and not (out / "3d60_demo.txt").exists()


def test_unfinished_views_are_named_and_fail_the_exit_status(tmp_path, capsys):
    store = ES.make_store(tmp_path / "half.zarr", H, buildings=(ES.BUILDINGS[0], ES.BUILDINGS[2]))
    store.delete_marker("validity", "synthetic", "box_room", 0)  # the validity stage never finished
    args = ["--store", str(tmp_path / "half.zarr"), "--format", "3d60", "--no-progress", "--workers", "0"]
    assert main(args + ["--out", str(tmp_path / "o")]) == 1  # the finished building is exported, the run fails
    captured = capsys.readouterr()
    assert "synthetic/box_room view 0" in captured.err and "synthetic/box_room view 1" in captured.err
    assert "1 of 1 views exported" in captured.out
    assert len((tmp_path / "o" / "3d60_test.txt").read_text().splitlines()) == 1
    assert main(args + ["--out", str(tmp_path / "o2"), "--buildings", "synthetic/box_room"]) == 2
    err = capsys.readouterr().err
    assert "nothing to export" in err and "2 views not finished" in err


def test_horizonnet_excludes_views_without_manhattan_corners(tmp_path, capsys):
    store = ES.make_store(tmp_path / "s.zarr", 512, buildings=(ES.BUILDINGS[0],))
    normal = store.read_region("synthetic", "box_room", "normal", range(0, 1)).copy()
    lon = np.linspace(0, 6 * np.pi, 1024)
    wall = np.abs(normal[0, 0, ..., 2]) < 0.5
    normal[0, 0, ..., 0] = np.where(wall, np.cos(lon)[None], normal[0, 0, ..., 0])  # walls turning everywhere
    normal[0, 0, ..., 1] = np.where(wall, np.sin(lon)[None], normal[0, 0, ..., 1])
    store.write_region("synthetic", "box_room", "normal", range(0, 1), normal)
    ES.rewrite_markers(store, "synthetic", "box_room")  # the edit, vouched for (else it is damage)
    out = tmp_path / "h"
    assert main(["--store", str(tmp_path / "s.zarr"), "--format", "horizonnet", "--out", str(out), "--no-progress", "--workers", "0"]) == 0
    captured = capsys.readouterr()
    assert "excluded synthetic/box_room 0 center: no Manhattan wall corners" in captured.err
    assert "7 of 8 panoramas exported" in captured.out
    assert len(list((out / "demo" / "label_cor").glob("*.txt"))) == 7


def test_guided_batches_cut_runs_of_shards_large_first_and_single_shards_last():
    from v360.export.parallel import guided_batches

    # ten shards of 4 views on 2 slots: each run within ceil(remaining / 4) views, at least one shard
    # (40 -> 10: 8 views; 32 -> 8: 8; 24 -> 6, 20 -> 5, ...: one shard each)
    assert guided_batches([4] * 10, 2) == [(0, 2), (2, 4), (4, 5), (5, 6), (6, 7), (7, 8), (8, 9), (9, 10)]
    # the cap: 159 shards of 4 views (the rehearsal store), runs of at most 32 views, every shard once in order
    runs = guided_batches([4] * 159, 2, most=32)
    assert runs[0] == (0, 8) and all(b - a == 1 for a, b in runs[-7:]) and len(runs) == 29  # not 159 tasks
    assert [a for a, _ in runs[1:]] == [b for _, b in runs[:-1]] and runs[0][0] == 0 and runs[-1][1] == 159
    assert max(4 * (b - a) for a, b in runs) == 32
    # a shard larger than the cap is one run of its own; uneven shards still cover everything once
    assert guided_batches([50, 3, 3], 1, most=32) == [(0, 1), (1, 2), (2, 3)]
    assert guided_batches([], 2) == []


def test_workers_default_is_v360_builds():
    from v360.export.cli import _parser, default_workers

    assert _parser().parse_args(["--store", "s", "--format", "3d60", "--out", "o"]).workers is None
    assert default_workers() == max(1, min(os.cpu_count() or 1, 8))  # v360-build's default


def test_negative_workers_and_a_bad_scheduler_are_refused(store256, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(out), "--workers", "-1"]) == 2
    assert "--workers must be >= 0" in capsys.readouterr().err
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(out), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "--scheduler tcp://127.0.0.1:1" in capsys.readouterr().err and not out.exists()


def _tree(root: Path) -> dict:
    """{relative path: bytes} of an export folder, its marker and journal left out (their times differ)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*")
            if p.is_file() and p.name not in (MARKER, JOURNAL)}


def _journal_set(root: Path) -> set:
    return {line for line in (root / JOURNAL).read_text().splitlines() if line}


def test_parallel_export_equals_one_process(store256, tmp_path):
    """--workers 2 (jobs on a local cluster, each writing its own units and part journal) gives the
    bytes, marker list and journal of --workers 0."""
    outs = {}
    for workers in ("0", "2"):
        out = outs[workers] = tmp_path / f"w{workers}"
        assert main(["--store", str(store256), "--format", "pano3d", "--out", str(out), "--no-progress",
                     "--workers", workers]) == 0
        assert not (out / F.PARTS).exists()  # every part journal folded into the journal
    assert _tree(outs["0"]) == _tree(outs["2"])
    assert json.loads((outs["0"] / MARKER).read_text())["files"] == json.loads((outs["2"] / MARKER).read_text())["files"]
    assert _journal_set(outs["0"]) == _journal_set(outs["2"])
    files = json.loads((outs["2"] / MARKER).read_text())["files"]
    splits = sorted(p.name for p in outs["2"].glob("pano3d_*.yaml"))
    assert splits == ["pano3d_demo.yaml", "pano3d_test.yaml", "pano3d_val.yaml"]
    assert len(files) == 5 * 4 * 6 + len(splits) + 2  # 5 views x 4 cameras x 6 files, split files, index, sidecar
    import hashlib

    sha = {json.loads(line)["path"]: json.loads(line)["sha256"] for line in _journal_set(outs["2"])}
    for rel in files:  # every file listed, with the sha256 of its bytes
        assert sha[rel] == hashlib.sha256((outs["2"] / rel).read_bytes()).hexdigest()


@pytest.mark.slow
def test_export_on_a_dask_scheduler_equals_one_process(store256, tmp_path):
    """--scheduler: the jobs run in the workers of a separate `dask scheduler` + 2 `dask worker`
    processes, and the folder equals a --workers 0 export's."""
    from distributed import Client

    from helpers import cluster

    ref = tmp_path / "ref"
    args = ["--store", str(store256), "--format", "3d60", "--no-progress"]
    assert main(args + ["--out", str(ref), "--workers", "0"]) == 0
    (tmp_path / "c").mkdir()
    with cluster.dask_cluster(tmp_path / "c", [[], []]) as address:
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
            pids = set(c.run(os.getpid).values())
        out = tmp_path / "dist"
        assert main(args + ["--out", str(out), "--scheduler", address]) == 0
    assert os.getpid() not in pids and len(pids) == 2
    assert _tree(out) == _tree(ref) and _journal_set(out) == _journal_set(ref)


_KILL_AT_WRITE = """
import os, signal, sys
import v360.pipeline.ownership as O
from v360.export.cli import main
real, n, at = O.replace_atomically, [0], int(sys.argv[1])
def dying(target, data, *, sync):
    n[0] += 1
    if n[0] == at:  # a kill -9 in the middle of this file's write: its temp file is left
        tmp, f = O.open_new_temp(target)
        f.write(data[: len(data) // 2]); f.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return real(target, data, sync=sync)
O.replace_atomically = dying
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("workers", ["0", "2"])
def test_killed_export_resumes_writing_only_what_is_missing(store256, tmp_path, workers):
    """A kill -9 in the middle of an export (workers 0: inside a file's write, deterministically;
    workers 2: the whole process group, driver and workers, once some files exist), then the same
    command again: it writes only the files that are not there, keeps the ones that are (same inode),
    and the folder ends equal to an uninterrupted export's."""
    import signal
    import time

    ref = tmp_path / "ref"
    args = ["--store", str(store256), "--format", "pano3d", "--no-progress", "--workers", workers]
    assert main(args + ["--out", str(ref)]) == 0
    total = len(json.loads((ref / MARKER).read_text())["files"])
    out = tmp_path / "killed"
    if workers == "0":
        r = subprocess.run([sys.executable, "-c", _KILL_AT_WRITE, "40"] + args + ["--out", str(out)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    else:
        p = subprocess.Popen([sys.executable, "-m", "v360.export.cli"] + args + ["--out", str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None and \
                len([f for f in out.rglob("*.exr") if not f.name.startswith(".")]) < 6:
            time.sleep(0.02)
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        time.sleep(0.5)  # the workers of the killed group are gone
    present = {str(f.relative_to(out)): f.stat().st_ino for f in out.rglob("*")
               if f.is_file() and not f.name.startswith(".") and f.name not in (MARKER, JOURNAL)
               and F.PARTS not in f.parts}
    assert 0 < len(present) < total, "the kill came before any file or after the last one"
    assert list((out / F.PARTS).glob("*.jsonl")) or _journal_set(out), "the killed run journalled nothing"
    r = subprocess.run([sys.executable, "-m", "v360.export.cli"] + args + ["--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"({total - len(present)} files written, {len(present)} unchanged)" in r.stdout, r.stdout
    for rel, ino in present.items():
        assert (out / rel).stat().st_ino == ino, f"{rel} was written again"
    assert _tree(out) == _tree(ref)
    assert json.loads((out / MARKER).read_text())["files"] == json.loads((ref / MARKER).read_text())["files"]
    assert _journal_set(out) >= _journal_set(ref)  # every file with its sha256 (a name cut by the kill: again)
    assert not (out / F.PARTS).exists()
    assert not [f for f in out.rglob(".*.tmp")], "the interrupted write's temp file is left"


def test_a_job_whose_worker_died_runs_again_and_the_folder_ends_complete(store256, tmp_path, monkeypatch):
    """A worker dies after its job wrote every file and its part journal, before the result came
    back (tests/helpers/export_worker_death.py): the job is submitted again, finds the dead
    attempt's files holding the same bytes (skipped), and the folder ends equal to a --workers 0
    export's, the dead attempt's files listed in the marker (its part journal folded at the end)."""
    import contextlib

    import dask
    from distributed import Client, LocalCluster

    from v360.pipeline.run import runner

    @contextlib.contextmanager
    def dying_cluster(workers, scheduler, quiet=False, resources=None):  # noqa: ARG001 - dask_client's signature
        # runner.dask_client's settings; without the MALLOC one, dask's nanny writes
        # MALLOC_TRIM_THRESHOLD_ into this process's os.environ, and every later cluster's workers inherit it
        with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                              "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0", preload=["helpers.export_worker_death"])
        client = Client(cluster)  # not `with`: ClusterStart enters this in its thread, closes it in the caller's
        try:
            yield client
        finally:
            client.close()
            cluster.close()

    ref, out = tmp_path / "ref", tmp_path / "out"
    export(str(store256), "pano3d", ref, workers=0, progress=False)
    monkeypatch.setenv("V360_TEST_DEATH_DIR", str(tmp_path))
    monkeypatch.setattr(runner, "dask_client", dying_cluster)
    summary = export(str(store256), "pano3d", out, workers=2, progress=False)
    assert (tmp_path / "died").exists(), "no worker died: the test tested nothing"
    assert summary["failed"] == [] and summary["exported"] == summary["selected"]
    assert summary["counts"]["skipped"] > 0  # the second attempt found the dead one's files
    assert _tree(out) == _tree(ref)
    assert json.loads((out / MARKER).read_text())["files"] == json.loads((ref / MARKER).read_text())["files"]
    assert _journal_set(out) == _journal_set(ref) and not (out / F.PARTS).exists()


def test_names_and_collisions(tmp_path, capsys):
    from v360.export.formats import safe_name, scan_uuid

    evil = 'evil<script>alert(1)&"\''
    assert safe_name(evil) == safe_name(evil) and len(safe_name(evil)) == 16 and safe_name(evil) != evil
    assert safe_name("17DRP5sb8fy", ("center",)) == "17DRP5sb8fy"
    assert safe_name("upcenter_emission", ("center", "emission")) != "upcenter_emission"
    assert scan_uuid("matterport3d", "x", ES.MP_UUIDS[0]) == ES.MP_UUIDS[0]
    assert scan_uuid("synthetic", "a", "scan00") != scan_uuid("synthetic", "b", "scan00")
    # one panorama uuid used by two buildings: the second view is a failure, the first file is kept
    same = (("matterport3d", "aaa", "box", ((1.9, 2.35, 1.55),), ES.MP_UUIDS[:1]),
            ("matterport3d", "bbb", "box", ((3.1, 1.5, 1.4),), ES.MP_UUIDS[:1]))
    ES.make_store(tmp_path / "s.zarr", H, buildings=same)
    out = tmp_path / "o"
    assert main(["--store", str(tmp_path / "s.zarr"), "--format", "3d60", "--out", str(out), "--no-progress", "--workers", "0"]) == 1
    assert "also the name of matterport3d/aaa 0" in capsys.readouterr().err


def test_3d60_absolute_paths(store256, tmp_path, capsys):
    from v360.export.formats import ThreeD60

    if any(w in str(tmp_path).lower() for w in ThreeD60.SLOT_WORDS):
        pytest.skip(f"the temporary folder {tmp_path} itself holds a 3D60 slot word")
    out = tmp_path / "abs"
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(out), "--no-progress", "--workers", "0",
                 "--absolute-paths", "--split", "test"]) == 0
    (slots,) = _threed60_rows(out / "3d60_test.txt", "Stanford2D3D")
    assert not _threed60_rows(out / "3d60_test.txt", "Matterport3D")
    color = cv2.imread(slots[("up", "color")], cv2.IMREAD_ANYCOLOR)
    s = open_dataset(store256).sample("stanford2d3d/area_5a", 0, "up")
    assert np.array_equal(cv2.cvtColor(color, cv2.COLOR_BGR2RGB), s["color"])
    bad = tmp_path / "backup"  # "up" in the folder path would be misread as the Up slot
    assert main(["--store", str(store256), "--format", "3d60", "--out", str(bad), "--no-progress", "--workers", "0",
                 "--absolute-paths"]) == 2
    assert "'up'" in capsys.readouterr().err and not bad.exists()


def test_horizonnet_labels_round_trip_or_are_left_out_with_reason(tmp_path):
    """Issue 15: an exported label_cor, rebuilt into 1D boundaries the way HorizonNet's loader
    does (straight walls between consecutive corners), reproduces every valid stored column to
    1 px; views facing a free-standing column that the corners cannot represent are left out,
    counted, with their reason."""
    store = ES.make_store(tmp_path / "col.zarr", 512,
                          buildings=(("synthetic", "l_column", "l_column", ((1.8, 2.2, 1.45),), ("scan00",)),))
    out = tmp_path / "hn"
    summary = export(store, "horizonnet", out, progress=False)
    ds = open_dataset(store)
    recs = _index(out)
    assert len(recs) + len(summary["excluded"]) == len(ds.index(layout_valid=True)) == 4
    assert summary["excluded"], "the column's views cannot round-trip: they must be left out, not exported"
    for _, reason in summary["excluded"]:
        assert "do not reproduce the stored" in reason
    for rec in recs:
        s = ds.sample(f"{rec['source']}/{rec['building_id']}", rec["view"], rec["cameras"][0])
        with open(out / rec["files"][1]) as f:
            cor = np.array([line.split() for line in f if line.strip()], np.float64)
        back = WallCorners(x=cor[0::2, 0] + 0.5, theta_top=(cor[0::2, 1] + 0.5) * np.pi / 512,
                           theta_bottom=(cor[1::2, 1] + 0.5) * np.pi / 512,
                           occlusion=np.zeros(len(cor) // 2, bool), axis_deg=0.0)
        top, bottom = corners_to_boundaries(back, 1024)
        for rebuilt, name in ((top, "top"), (bottom, "bottom")):
            valid = s[f"boundary_{name}_valid"]
            assert np.abs(rebuilt - s[f"boundary_{name}"])[valid].max() * 512 / np.pi <= 1.0, (rec, name)


@pytest.mark.parametrize("compression", ["none", "rle", "zips", "zip"])
def test_exr_writer_is_read_back_bit_for_bit_by_opencv_and_openexr(compression, tmp_path):
    """v360's in-memory EXR writer (export/exr.py): every compression it writes decodes, in OpenCV and
    in OpenEXR, to exactly the array written (inf, NaN, -0.0, denormals, incompressible noise, sizes
    that leave a short last ZIP block, one line); class EXRs give the ids in every channel."""
    from v360.export import exr as X

    rng = np.random.default_rng(7)
    depth = rng.uniform(0.5, 9.0, (37, 21)).astype(np.float32)
    depth[3, :5] = [np.inf, -np.inf, np.nan, -0.0, np.float32(1e-42)]
    flat = np.zeros((256, 512, 3), np.float32)
    flat[100:] = (0.0, 0.0, 1.0)
    cases = {"depth": depth, "noise": rng.normal(size=(19, 8, 3)).astype(np.float32), "flat": flat,
             "line": rng.normal(size=(1, 5)).astype(np.float32)}
    for name, a in cases.items():
        data = X.encode(a, compression)
        path = tmp_path / f"{name}.exr"
        path.write_bytes(data)
        back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert back.dtype == np.float32 and back.shape == a.shape, name
        assert np.array_equal(back.view(np.uint32), a.view(np.uint32)), name  # bit for bit (NaN included)
        channels = OpenEXR.File(str(path)).channels()
        if a.ndim == 2:
            assert list(channels) == ["Y"] and np.array_equal(channels["Y"].pixels.view(np.uint32), a.view(np.uint32))
        else:
            (key,) = channels
            px = channels[key].pixels
            assert key == "RGB" and np.array_equal(px[..., ::-1].view(np.uint32), a.view(np.uint32)), name
    ids = (np.arange(37 * 21).reshape(37, 21) % 41).astype(np.uint8)
    (tmp_path / "c.exr").write_bytes(F.class_exr(ids, compression))
    assert np.array_equal(cv2.imread(str(tmp_path / "c.exr"))[..., 0], ids)  # the Pano3D loader's read
    back = cv2.imread(str(tmp_path / "c.exr"), cv2.IMREAD_UNCHANGED)
    assert all(np.array_equal(back[..., k], ids.astype(np.float32)) for k in range(3))
    if compression == "zip":
        assert len(X.encode(flat, "zip")) < flat.nbytes / 50  # it compresses


def test_local_workers_start_without_dasks_malloc_trim_threshold():
    """dask's nanny sets MALLOC_TRIM_THRESHOLD_ for its workers, which turns off glibc's adaptive mmap
    threshold (every large numpy temporary a fresh mmap: ~1.7x the CPU of an export job, bench/README.md);
    v360's local clusters (export and build alike) start theirs without it, keeping dask's other settings."""
    from v360.pipeline.run.runner import dask_client

    with dask_client(1, None, quiet=True) as client:
        env = next(iter(client.run(lambda: {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_",
                                                                          "OMP_NUM_THREADS")}).values()))
    assert env["MALLOC_TRIM_THRESHOLD_"] is None
    assert env["OMP_NUM_THREADS"] is not None  # only the one variable is dropped
