"""Test-only v360 stores for the export tests, written analytically (no Blender).

Each view of a building is rendered by tests/helpers/analytic.py (exact ray casting) and run through the
product's layout stages (run_layout_stages), so boundaries, labels and validity are what the
pipeline computes; colour is a deterministic pattern of the labels and geometry. The arrays are
written with the product stages' array specs through Store, with completion markers, so
v360.reader reads them as a built store.
"""
from __future__ import annotations

import numpy as np

from helpers import analytic as A
from v360 import conventions
from v360.product import default_registry
from v360.pipeline.store.store import Store

# (source, building_id, scene name, scan positions, scan names)
MP_UUIDS = ("0f3a9c1e5b7d4e2a8c6b1d3f5a7e9c0b", "a1b2c3d4e5f60718293a4b5c6d7e8f90")
BUILDINGS = (
    ("synthetic", "box_room", "box", ((1.9, 2.35, 1.55), (3.1, 1.5, 1.4)), ("scan00", "scan01")),
    ("matterport3d", "TbHJrupSAjP", "l", ((1.8, 2.2, 1.45),), MP_UUIDS[:1]),  # "up" in the id
    ("stanford2d3d", "area_5a", "box", ((2.6, 1.9, 1.5),), ("camera_x_office_1",)),
    ("synthetic", "upcenter_emission", "l", ((1.8, 2.0, 1.5),), ("scan00",)),  # Pano3D replace hazards
)


def scene(kind: str):
    if kind == "box":
        return A.box_room()[0]
    if kind == "l_column":  # the L with its free-standing column (issue 15: corner round trip)
        return A.l_room()[0]
    return A.Scene(rooms=A.l_room()[0].rooms)  # the L of two boxes, walls only


def _color(view: dict) -> np.ndarray:
    """uint8 (H, W, 3): a pattern of label, depth and normal (every channel varies)."""
    lab = view["label"].astype(np.int64)
    d = view["depth"]
    n = view["normal"]
    r = (lab * 53 + 40) % 256
    g = np.floor(d * 97.0) % 256
    b = np.round((n[..., 0] + 2 * n[..., 1] + 3 * n[..., 2]) * 30 + 128) % 256
    return np.stack([r, g, b], -1).astype(np.uint8)


def make_store(path, height: int = 256, buildings=BUILDINGS) -> Store:
    store = Store(str(path))
    stages = [s for s in default_registry().stages if s.scope == "shard"]
    for source, bid, kind, scans, names in buildings:
        xyz = np.asarray(scans, np.float64)
        n = len(xyz)
        label_space = "s2d3d_class" if source == "stanford2d3d" else "mp3d_category"
        store.ensure_building(source, bid, {
            "source": source, "building_id": bid, "scan_names": list(names), "scan_xyz": xyz.tolist(),
            "n_views": n, "cameras": list(conventions.CAMERAS), "baseline_m": 0.26,
            "rig_offsets": conventions.rig_offsets(0.26).tolist(), "height": height, "width": 2 * height,
            "views_per_shard": n, "label_space": label_space})
        per_view = []
        for p in xyz:
            arr = A.render_rig(scene(kind), p, height=height, ss=2, ranks=4)
            A.run_layout_stages(arr, label_space="mp3d_category")
            arr["color"] = np.stack([_color({k: arr[k][0, c] for k in ("label", "depth", "normal")})
                                     for c in range(4)])[None]
            per_view.append(arr)
        dims = {"H": height, "W": 2 * height, "K": 4}
        for st in stages:
            for spec in st.outputs:
                store.ensure_array(source, bid, spec, n, dims, n)
                store.write_region(source, bid, spec.name, range(n),
                                   np.concatenate([pv[spec.name] for pv in per_view]))
            store.write_marker(st.name, source, bid, 0, stage_marker(store, st, source, bid, n))
    return store


def stage_marker(store: Store, st, source: str, bid: str, n: int):
    """A completion marker of one stage's task for a building of n views written in one shard: its
    own identity, and the shard objects as written (what the reader checks each read against)."""
    import uuid

    from v360.pipeline.state import state
    from v360.pipeline.store.store import is_checksummed

    outputs = {spec.name: state.OutputRecord(tuple(store.shard_records(source, bid, spec.name, range(n))),
                                             is_checksummed(store.array(source, bid, spec.name)))
               for spec in st.outputs}
    return state.Marker(key=f"test-{st.name}-{source}-{bid}", task=state.task_id(st.name, source, bid, 0),
                        stage=st.name, version=st.version, params={}, significant={},
                        identity={"source": source, "building_id": bid, "shard": 0, "views": [0, n]},
                        inputs={}, outputs=outputs, output_id=uuid.uuid4().hex, warnings=(), facts={},
                        started=0.0, finished=0.0, seconds=0.0, host="test", pid=0, versions={})


def copy_building(path, source: str, bid: str, new_bid: str) -> None:
    """A second building of a store: a copy of one building's arrays, with markers of its own (a copied
    marker is another task's: damage). Rendering a building costs seconds; copying it does not."""
    import shutil
    from pathlib import Path

    shutil.copytree(Path(path) / source / bid, Path(path) / source / new_bid)
    store = Store(str(path), create=False)
    n = int(store.building_group(source, new_bid).attrs["n_views"])
    store.ensure_building(source, new_bid, {"building_id": new_bid})
    for st in (s for s in default_registry().stages if s.scope == "shard"):
        store.write_marker(st.name, source, new_bid, 0, stage_marker(store, st, source, new_bid, n))


def rewrite_markers(store: Store, source: str, bid: str) -> None:
    """After a test edits a building's arrays in place: markers that record what is there now (each
    read is checked against its marker, so an edit behind the markers' back would be damage)."""
    n = int(store.building_group(source, bid).attrs["n_views"])
    for st in (s for s in default_registry().stages if s.scope == "shard"):
        store.write_marker(st.name, source, bid, 0, stage_marker(store, st, source, bid, n))
