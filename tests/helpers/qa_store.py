"""Test-only v360 stores for the report and reader tests, written directly (no Blender, no stages).

A box room rendered analytically per camera (depth, normals, labels, layout, boundaries), written
through `Store.ensure_building` / `ensure_array` / `write_region` with the product stages' array
specs, plus completion markers and failure records shaped like the framework's. `qa_registry()` is
the product registry whose shard stages never run (the report is the real one) and whose buildings
come from DEMO, so the CLI can run `v360-stage report` on these stores (hidden --registry
helpers.qa_store:qa_registry, with --set RENDER_SETS).
"""
from __future__ import annotations

import dataclasses
import time
import uuid

import numpy as np

from v360 import conventions
from v360.conventions import pixel_directions, pixel_lon_lat
from v360.framework.registry import Registry
from v360.framework.stage import Params
from v360.pipeline.store.store import Store
from v360.pipeline.run.tasks import software_versions, task_id
from v360.sources.building import ScanPositions

H = 32
K = 2
VPS = 2  # views per shard in these stores
EVIL = "evil<script>alert(1)</script>"[:-9] + "&\"'"  # '<script>' and quotes, no '/' (a group path)

# (source, building_id, n_views, what goes wrong)
DEMO = (
    ("synthetic", "box_room", 5, None),
    ("matterport3d", "17DRP5sb8fy", 3, None),
    ("stanford2d3d", "area_5a", 2, None),
    ("synthetic", EVIL, 2, None),
    ("synthetic", "broken", 2, "render_fails"),
    ("synthetic", "half_done", 4, "validity_missing_shard1"),
)
N_VIEWS = {(s, b): n for s, b, n, _ in DEMO}

ROOM_LO = np.array([0.0, 0.0, 0.0])
ROOM_HI = np.array([5.0, 4.0, 2.6])
PICTURE = (np.array([4.99, 1.5, 1.2]), np.array([5.0, 2.5, 1.8]))  # on the x = 5 wall
# structural ids: wall 1, floor 2, ceiling 3, wall_object 11; mp3d-like source labels
SRC = {"wall": 1, "floor": 4, "ceiling": 3, "picture": 5}
SEM = {"wall": 1, "floor": 2, "ceiling": 3, "picture": 11}
NYU = {"wall": 1, "floor": 2, "ceiling": 22, "picture": 11}
BASE_RGB = {"wall": (200, 190, 170), "floor": (120, 90, 60), "ceiling": (235, 235, 235), "picture": (40, 80, 160)}


def scan_xyz(n: int) -> np.ndarray:
    """n scan positions in the room; view 1 (if any) stands 0.2 m from a wall (an outlier: too near)."""
    xs = np.linspace(1.2, 3.8, max(n, 1))
    xyz = np.stack([xs, np.full(n, 2.0) + 0.3 * np.sin(np.arange(n)), np.full(n, 1.4)], axis=1)
    if n > 1:
        xyz[1] = (0.2, 2.0, 1.4)
    return xyz


# ---------------------------------------------------------------------------- analytic views
def render_view(cam: np.ndarray, h: int = H) -> dict:
    """Every per-view array of one camera of the box room (numpy, closed form)."""
    w = 2 * h
    d = pixel_directions(h, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (ROOM_HI - cam) / d
        t_lo = (ROOM_LO - cam) / d
    t_axis = np.where(d > 0, t_hi, t_lo)
    t_axis[~np.isfinite(t_axis)] = np.inf
    axis = np.argmin(t_axis, axis=-1)
    depth = np.take_along_axis(t_axis, axis[..., None], -1)[..., 0]
    hit = cam + d * depth[..., None]
    sign = np.take_along_axis(np.sign(d), axis[..., None], -1)[..., 0]
    normal = np.zeros((h, w, 3))
    np.put_along_axis(normal, axis[..., None], -sign[..., None], -1)
    kind = np.full((h, w), "wall", dtype=object)
    kind[(axis == 2) & (sign < 0)] = "floor"
    kind[(axis == 2) & (sign > 0)] = "ceiling"
    lo, hi = PICTURE
    pic = (axis == 0) & (sign > 0) & np.all((hit[..., 1:] >= lo[1:]) & (hit[..., 1:] <= hi[1:]), axis=-1)
    kind[pic] = "picture"
    # unlit texture: base colour x a checker on the surface (independent of distance)
    check = (np.floor(hit[..., 0] * 2) + np.floor(hit[..., 1] * 2) + np.floor(hit[..., 2] * 2)) % 2
    color = np.zeros((h, w, 3), np.uint8)
    for k, rgb in BASE_RGB.items():
        m = kind == k
        color[m] = (np.array(rgb)[None] * (0.85 + 0.15 * check[m][:, None])).astype(np.uint8)
    src = np.vectorize(SRC.get)(kind).astype(np.int32)
    sem = np.vectorize(SEM.get)(kind).astype(np.uint8)
    layout = np.where(sem == 3, 1, np.where(sem == 2, 3, 2)).astype(np.uint8)
    layout_unfilled = np.where(sem == 11, 4, layout).astype(np.uint8)
    edge = np.zeros((h, w), bool)
    edge[:, :-1] |= sem[:, 1:] != sem[:, :-1]
    edge[:-1] |= sem[1:] != sem[:-1]
    conf = np.where(edge, 0.6, 1.0).astype(np.float32)
    # boundaries: 2D cast in the floor plan along each column's longitude
    lon, _ = pixel_lon_lat(h, w)
    hd = np.stack([np.sin(lon), np.cos(lon)], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(hd[:, 0] > 0, (ROOM_HI[0] - cam[0]) / hd[:, 0], (ROOM_LO[0] - cam[0]) / hd[:, 0])
        ty = np.where(hd[:, 1] > 0, (ROOM_HI[1] - cam[1]) / hd[:, 1], (ROOM_LO[1] - cam[1]) / hd[:, 1])
    r = np.fmin(np.where(np.isfinite(tx), tx, np.inf), np.where(np.isfinite(ty), ty, np.inf))
    top = np.arctan2(r, ROOM_HI[2] - cam[2]).astype(np.float32)
    bottom = (np.pi - np.arctan2(r, cam[2] - ROOM_LO[2])).astype(np.float32)
    top_valid = np.ones(w, bool)
    top_valid[: w // 8] = False  # a rejected stretch (e.g. a door)
    bottom_valid = top_valid.copy()
    bottom_valid[w // 2: w // 2 + w // 16] = False
    top_f = np.where(top_valid, top, np.nan).astype(np.float32)
    bottom_f = np.where(bottom_valid, bottom, np.nan).astype(np.float32)
    ml = np.full((h, w, K), -1, np.int32)
    ml[..., 0] = src
    mc = np.zeros((h, w, K), np.float32)
    mc[..., 0] = conf
    valid_top, valid_bottom = top_valid.mean(), bottom_valid.mean()
    return {
        "color": color, "depth": depth.astype(np.float32), "normal": normal.astype(np.float32),
        "matte_label": ml, "matte_coverage": mc, "source_label": src, "matte_confidence": conf,
        "semantic": sem, "nyu40": np.vectorize(NYU.get)(kind).astype(np.uint8), "layout": layout,
        "layout_unfilled": layout_unfilled, "boundary_top": top_f, "boundary_top_raw": top + 0.003,
        "boundary_bottom_raw": (bottom - 0.04).astype(np.float32), "boundary_bottom": bottom_f,
        "boundary_top_status": np.where(top_valid, 0, 2).astype(np.uint8),
        "depth_valid": (depth > 0) & (depth < 100), "boundary_top_valid": top_valid,
        "boundary_bottom_valid": bottom_valid, "valid_top_fraction": np.float32(valid_top),
        "valid_bottom_fraction": np.float32(valid_bottom),
        "layout_usable": np.bool_(min(valid_top, valid_bottom) >= 0.5),
        "plane_fit": np.array([ROOM_HI[2] - cam[2], cam[2] - ROOM_LO[2], 0.6, 0.5, 0.0, 0.0], np.float32),
        "plane_status": np.uint8(0), "bottom_reason": np.uint8(0),
        "column_status": np.where(bottom_valid, 0, 4).astype(np.uint8),
        "level_fit": np.array([ROOM_HI[2] - ROOM_LO[2]] * 2 + [np.nan, 0.0, np.nan, 0.0, 1.0], np.float32),
        "bottom_source": np.where(bottom_valid, 1, 0).astype(np.uint8), "layout_kind": np.uint8(1),
    }


# ---------------------------------------------------------------------------- registry
def _not_run(ctx):
    raise RuntimeError("qa_store stages never run; the test writes their arrays directly")


def _product_stages():
    """The product's stages (their real params and array specs), with runs that never render."""
    from v360.product import default_registry

    return [s if s.scope != "shard" else dataclasses.replace(s, run=_not_run) for s in default_registry().stages]


_STAGES = {s.name: s for s in _product_stages()}
SPECS = {name: list(s.outputs) for name, s in _STAGES.items() if s.scope == "shard"}
UPSTREAM = {name: s.upstream for name, s in _STAGES.items()}
# Render params of these stores (the CLI needs the same: --set render.height=32 --set render.matte_ranks=2).
RENDER_SETS = (f"render.height={H}", f"render.matte_ranks={K}")


def stage_params(name: str) -> Params:
    cls = _STAGES[name].params
    return cls(height=H, matte_ranks=K) if name == "render" else cls()


class QASources:
    @staticmethod
    def scan_positions(source, building_id, data_root):
        n = N_VIEWS.get((source, building_id))
        if n is None:
            raise ValueError(f"{source}/{building_id}: not a qa_store building")
        return ScanPositions(names=[f"scan{i:02d}" for i in range(n)], xyz=scan_xyz(n))

    @staticmethod
    def label_space(source, building_id):
        return "s2d3d_class" if source == "stanford2d3d" else "mp3d_category"


def qa_registry() -> Registry:
    return Registry(_product_stages(), sources=QASources(), default_config="")


def all_params(**report_overrides) -> dict:
    """{stage: Params} as these stores were 'built' with (the report's all_params)."""
    out = {name: stage_params(name) for name in _STAGES}
    if report_overrides:
        out["report"] = _STAGES["report"].params(**report_overrides)
    return out


# ---------------------------------------------------------------------------- writing a store
def _marker(stage: str, source: str, bid: str, k: int, views: range, ups: dict, warnings=(), facts=None) -> dict:
    p = stage_params(stage)
    now = time.time()
    return {
        "key": uuid.uuid4().hex, "task": task_id(stage, source, bid, k), "stage": stage,
        "version": _STAGES[stage].version,
        "params": p.resolved(), "significant": p.significant(),
        "identity": {"source": source, "building_id": bid, "shard": k, "views": [views.start, views.stop]},
        "inputs": {task_id(u, source, bid, k): {"key": ups[u][0], "output_id": ups[u][1]} for u in UPSTREAM[stage]},
        "output_id": uuid.uuid4().hex, "warnings": list(warnings), "facts": facts or {},
        "started": now - 2.0, "finished": now, "seconds": 0.5 + 0.1 * k, "host": "test", "pid": 1,
        "versions": software_versions(),
    }


def write_building(store: Store, source: str, bid: str, n_views: int, problem: str | None = None) -> None:
    xyz = scan_xyz(n_views)
    attrs = {"source": source, "building_id": bid, "scan_names": [f"scan{i:02d}" for i in range(n_views)],
             "scan_xyz": xyz.tolist(), "n_views": n_views, "cameras": list(conventions.CAMERAS),
             "baseline_m": 0.26, "rig_offsets": conventions.rig_offsets(0.26).tolist(), "height": H,
             "width": 2 * H, "views_per_shard": VPS, "label_space": QASources.label_space(source, bid)}
    store.ensure_building(source, bid, attrs)
    dims = {"H": H, "W": 2 * H, "K": K}
    for stage, specs in SPECS.items():
        for spec in specs:
            store.ensure_array(source, bid, spec, n_views, dims, VPS, stage=stage)
    cams = conventions.rig_positions(xyz, 0.26)
    for k, a in enumerate(range(0, n_views, VPS)):
        views = range(a, min(n_views, a + VPS))
        if problem == "render_fails":
            store.write_failure("render", source, bid, k, {
                "key": "k", "task": task_id("render", source, bid, k),
                "error": "RuntimeError: Blender exited with <b>boom</b> & \"quotes\"",
                "traceback": "Traceback (most recent call last):\n  File \"render.py\"\nRuntimeError: <b>boom</b>",
                "time": time.time(), "host": "test"})
            continue
        per_view = [[render_view(cams[v, c]) for c in range(4)] for v in views]
        if bid == "box_room" and 1 in views:  # view 1: too little floor for the floor height
            for rec in per_view[list(views).index(1)]:
                rec["plane_fit"][[1, 3]] = (np.nan, 0.03)
                rec["plane_status"], rec["bottom_reason"] = np.uint8(1), np.uint8(1)
        ups: dict = {}
        for stage, specs in SPECS.items():
            if problem == "validity_missing_shard1" and stage == "validity" and k == 1:
                continue
            for spec in specs:
                data = np.stack([np.stack([pv[c][spec.name] for c in range(4)]) for pv in per_view])
                store.write_region(source, bid, spec.name, views, data)
            warnings, facts = [], {}
            if stage == "render":
                facts = {"blender_version": "5.0.1",
                         "color_source": "vertex_color" if source == "matterport3d" else "texture"}
                if source == "matterport3d":
                    warnings.append({"message": "render: no textured mesh; using vertex colours <fallback>",
                                     "view": None, "camera": None})
            if stage == "label_remap" and k == 0:
                warnings.append({"message": "label_remap: 12 pixels carry unknown source labels <id 9999>",
                                 "view": views.start, "camera": 2})
            m = _marker(stage, source, bid, k, views, ups, warnings, facts)
            store.write_marker(stage, source, bid, k, m)
            ups[stage] = (m["key"], m["output_id"])


def make_store(path, buildings=DEMO) -> Store:
    store = Store(str(path))
    for source, bid, n, problem in buildings:
        write_building(store, source, bid, n, problem)
    return store


def building_list() -> list[tuple[str, str]]:
    return [(s, b) for s, b, _, _ in DEMO]
