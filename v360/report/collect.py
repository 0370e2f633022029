"""store -> records: one pass over the store, shard by shard, into plain records (and the PNGs).

Task state comes from v360.pipeline.state.state (the same judgement as the plan and --status).
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from v360 import conventions
from v360.pipeline.state import state
from v360.render.devices import device_words
from v360.splits import split_of
from v360.stages.validity import bottom_reason_text

from . import qa
from .classes import ClassTable, layout_palette
from .params import RAW_COLOR, TOP_COLOR, ReportParams


# ============================================================================ per-building scan


def count_layout_rules(counts: dict, bottom_reason: int, column_status: np.ndarray | None) -> None:
    """Add one camera's view rule (validity.bottom_reason, 0 = none) and its invalid floor columns
    per reason (bottom_boundary.column_status (W,), None = not stored) to counts {rule name:
    [views, columns]} (issue 15: what each rule dropped)."""
    from v360.stages.floor_checks import COLUMN_OK, COLUMN_REASONS
    from v360.stages.validity import REASON_NAMES

    if bottom_reason:
        counts.setdefault(f"view: {REASON_NAMES.get(bottom_reason, bottom_reason)}", [0, 0])[0] += 1
    if column_status is not None:
        st = np.asarray(column_status).ravel()
        for k, n in zip(*np.unique(st[st != COLUMN_OK], return_counts=True)):
            counts.setdefault(f"column: {COLUMN_REASONS.get(int(k), int(k))}", [0, 0])[1] += int(n)


def count_layout_kinds(counts: dict, layout_kind: int, bottom_source: np.ndarray | None) -> None:
    """Add one camera to counts {layout kind name: [cameras, floor columns seen, floor columns
    reconstructed]} (validity.layout_kind, bottom_boundary.bottom_source (W,) or None; issue 25:
    which rooms a user keeps by filtering on the kind, and where their floor lines come from)."""
    from v360.stages.floor_checks import SOURCE_RECONSTRUCTED, SOURCE_SEEN, SOURCE_SEEN_BEHIND
    from v360.stages.validity import LAYOUT_KINDS

    row = counts.setdefault(LAYOUT_KINDS.get(int(layout_kind), str(int(layout_kind))), [0, 0, 0])
    row[0] += 1
    if bottom_source is not None:
        src = np.asarray(bottom_source)
        row[1] += int(np.isin(src, (SOURCE_SEEN, SOURCE_SEEN_BEHIND)).sum())
        row[2] += int((src == SOURCE_RECONSTRUCTED).sum())


@dataclass
class CamRecord:
    camera: str
    depth_valid_pct: float = math.nan
    top_pct: float = math.nan
    bottom_pct: float = math.nan
    matte_conf: float = math.nan
    near_pct: float = math.nan
    far_pct: float = math.nan
    usable: bool | None = None
    bottom_reason: str = ""  # why the floor boundary is invalid (validity.bottom_reason_text), "" = valid
    flags: list = field(default_factory=list)
    images: dict = field(default_factory=dict)  # kind -> path relative to the report folder, or None


@dataclass
class ViewRecord:
    view: int
    scan_name: str
    cams: list


@dataclass
class BuildingResult:
    source: str
    building_id: str
    slug: str
    split: str
    attrs: dict
    present: bool
    n_views: int = 0
    n_cameras: int = 4
    states: dict = field(default_factory=dict)
    views: list = field(default_factory=list)
    class_counts: np.ndarray = field(default_factory=lambda: np.zeros(256, np.int64))
    depth_hist: np.ndarray | None = None
    moments: qa.Moments = field(default_factory=qa.Moments)
    flagged: list = field(default_factory=list)  # (view, camera, reasons)
    warnings: list = field(default_factory=list)  # (stage, view, camera, message)
    facts: dict = field(default_factory=dict)  # "stage.key" -> Counter of values
    # issue 15: layout validity rules -> [views (per camera) they made unusable, columns they invalidated]
    layout_rules: dict = field(default_factory=dict)
    layout_kinds: dict = field(default_factory=dict)  # count_layout_kinds
    thumbnail: str | None = None
    error: str | None = None

    @property
    def name(self) -> str:
        return f"{self.source}/{self.building_id}"

    def failures(self) -> list[tuple[str, int, dict]]:
        return [(s, k, st.failure) for s, sts in self.states.items() for k, st in enumerate(sts) if st.state == "failed"]

    def counts(self) -> dict[str, Counter]:
        return {s: Counter(st.state for st in sts) for s, sts in self.states.items()}

    def status(self) -> str:
        if not self.present:
            return "no data"
        c = Counter(st.state for sts in self.states.values() for st in sts)
        if c["failed"]:
            return "failed"
        if c["stale"]:
            return "stale"
        if c["missing"]:
            return "incomplete"
        return "complete"

    def cam_values(self, attr: str) -> list[float]:
        return [getattr(c, attr) for v in self.views for c in v.cams if math.isfinite(getattr(c, attr))]

    def mean_of(self, attr: str) -> float:
        vals = self.cam_values(attr)
        return float(np.mean(vals)) if vals else math.nan

    def usable_rate(self) -> tuple[int, int]:
        vals = [c.usable for v in self.views for c in v.cams if c.usable is not None]
        return sum(1 for u in vals if u), len(vals)


def slug_for(source: str, building_id: str) -> str:
    """A file-name-safe, collision-free name for a building's pages and image folder."""
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{source}-{building_id}").strip("._-")[:48] or "building"
    return f"{base}-{hashlib.sha1(f'{source}/{building_id}'.encode()).hexdigest()[:8]}"


def _arrays_in(group) -> dict:
    """{name: zarr.Array} of a building group (each array's metadata read once)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return dict(group.arrays())


def collect_building(store, registry, params: ReportParams, all_params: dict, source: str, building_id: str,
                     folder, classes: ClassTable, states: dict | None = None) -> BuildingResult:
    """One pass over one building, shard by shard: numbers per view and camera, images, aggregates.
    folder: the pipeline.ownership.ReportFolder the images are written to (img/<slug>/*.png)."""
    slug = slug_for(source, building_id)
    present = store.has_building(source, building_id)
    attrs = dict(store.building_group(source, building_id).attrs) if present else {}
    res = BuildingResult(source, building_id, slug, split_of(source, building_id), attrs, present)
    res.depth_hist = np.zeros(params.hist_bins + 1, np.int64)
    group = store.building_group(source, building_id) if present else None
    names = _arrays_in(group) if present else {}
    n_views = int(attrs.get("n_views") or 0)
    if not n_views and names:
        n_views = int(next(iter(names.values())).shape[0])
    vps = max(1, int(attrs.get("views_per_shard") or max(1, n_views)))
    shards = state.shard_views(n_views, vps)
    n_shards = len(shards)
    if not present:  # no group (never prepared): its markers / failure records may still exist
        n_shards = _shards_on_disk(store, registry, source, building_id)
    res.n_views = n_views
    cameras = list(attrs.get("cameras") or conventions.CAMERAS)
    res.n_cameras = len(cameras)
    res.states = state.building_states(store, registry, all_params, source, building_id, n_shards, states)
    _collect_marker_notes(res)
    if not present:
        res.error = "no building group in the store (the building could not be prepared)"
        return res

    scan_names = list(attrs.get("scan_names") or [f"view {i}" for i in range(n_views)])
    H = int(attrs.get("height") or 0)
    img_dir = f"img/{slug}"
    rule = params.outlier_rule
    edges = np.linspace(0.0, params.hist_max_m, params.hist_bins + 1)
    pal_sem, pal_lay = classes.palette(), layout_palette(classes)
    show_cams = [cameras.index(c) for c in params.image_cameras if c in cameras]
    colorbar = None
    for k, views in enumerate(shards):
        v0, v1 = views.start, views.stop
        arr = _shard_arrays(store, source, building_id, names, registry, res.states, k, views)
        for i, v in enumerate(range(v0, v1)):
            rec = ViewRecord(v, str(scan_names[v]) if v < len(scan_names) else f"view {v}", [])
            for c, cam in enumerate(cameras):
                get = (lambda nm: arr[nm][i, c] if nm in arr else None)
                cr = CamRecord(cam)
                depth, color = get("depth"), get("color")
                if H == 0 and depth is not None:
                    H = depth.shape[0]
                _camera_numbers(get, cr, res, rule, edges, v)
                if c in show_cams:
                    if colorbar is None and depth is not None:
                        f = qa.downscale_factor(depth.shape[1], params.image_width)
                        colorbar = qa.depth_colorbar(depth.shape[1] // f, params.depth_max_m)
                    cr.images = _view_images(get, H, params, folder, img_dir, f"v{v:05d}-{cam}", pal_sem,
                                             pal_lay, colorbar)
                if res.thumbnail is None and c == 0 and color is not None:
                    res.thumbnail = _write_image(folder, f"{img_dir}/thumb.png",
                                                 _color_with_cues(get, H, params.thumbnail_width), params.png_level)
                rec.cams.append(cr)
            res.views.append(rec)
    return res


_SHARD_ARRAYS = ("color", "depth", "normal", "matte_confidence", "semantic", "layout", "boundary_top",
                 "boundary_bottom", "boundary_bottom_raw", "boundary_top_valid", "boundary_bottom_valid",
                 "depth_valid", "valid_top_fraction", "valid_bottom_fraction", "layout_usable", "bottom_reason",
                 "plane_fit", "level_fit", "column_status", "layout_kind", "bottom_source")  # what the report reads


def _shard_arrays(store, source: str, building_id: str, names: dict, registry, states: dict, k: int,
                  views: range) -> dict:
    """{name: array of the views of shard k} of the arrays the report reads that hold data there:
    present, and their stage's task for the shard has outputs in the store (or no known stage)."""
    def vouched(name: str):
        """(readable, the marker its shards are checked against): present, and its task's outputs are
        in the store and not damaged (the page names damaged tasks; their data is not shown)."""
        if name not in names:
            return False, None
        owner = registry.array_owner.get(name)
        if owner is None or owner not in states:
            return True, None
        st = states[owner][k]
        return st.has_data and not st.damaged, st.marker

    out = {}
    for nm in _SHARD_ARRAYS:
        ok, marker = vouched(nm)
        if ok:
            out[nm] = store.read_region(source, building_id, nm, views, array=names[nm], vouched=marker)
    return out


def _camera_numbers(get, cr: CamRecord, res: BuildingResult, rule, edges: np.ndarray, v: int) -> None:
    """The numbers of one camera of view v (into cr) and what it adds to the building's aggregates
    (res: flagged views, depth histogram, lighting moments, class counts, layout rules).
    get(name): the camera's array, or None."""
    depth, dvalid, color = get("depth"), get("depth_valid"), get("color")
    if dvalid is not None:
        cr.depth_valid_pct = 100.0 * float(np.mean(dvalid))
    if get("valid_top_fraction") is not None:
        cr.top_pct = 100.0 * float(get("valid_top_fraction"))
        cr.bottom_pct = 100.0 * float(get("valid_bottom_fraction")) \
            if get("valid_bottom_fraction") is not None else math.nan
    if get("layout_usable") is not None:
        cr.usable = bool(get("layout_usable"))
    if get("bottom_reason") is not None:
        cr.bottom_reason = bottom_reason_text(int(get("bottom_reason")), get("plane_fit"), get("level_fit"),
                                              get("column_status"))
        count_layout_rules(res.layout_rules, int(get("bottom_reason")), get("column_status"))
    if get("layout_kind") is not None:
        count_layout_kinds(res.layout_kinds, int(get("layout_kind")), get("bottom_source"))
    if get("matte_confidence") is not None:
        cr.matte_conf = qa.masked_mean(get("matte_confidence"), depth > 0 if depth is not None else None)
    if depth is not None:
        mask = dvalid if dvalid is not None else depth > 0
        near, far = rule.fractions(depth, mask)
        cr.near_pct, cr.far_pct = 100 * near, 100 * far
        cr.flags = rule.reasons(near, far)
        if cr.flags:
            res.flagged.append((v, cr.camera, cr.flags))
        res.depth_hist += qa.histogram(depth[mask & (depth > 0)], edges)
        if color is not None:
            res.moments = res.moments.merge(qa.lighting_moments(color, depth, mask))
    if get("semantic") is not None:
        res.class_counts += np.bincount(get("semantic").ravel(), minlength=256)[:256]


def _shards_on_disk(store, registry, source: str, building_id: str) -> int:
    shards = set()
    for stage in registry.stages:
        if stage.scope == "shard":
            shards |= state.shards_with_marker(store.files, stage.name, source, building_id, failures=True)
    return max(shards) + 1 if shards else 0


def _collect_marker_notes(res: BuildingResult) -> None:
    for stage, sts in res.states.items():
        for st in sts:
            if not st.has_data:
                continue
            m = st.marker
            for w in m.warnings:
                if isinstance(w, dict):
                    res.warnings.append((stage, w.get("view"), w.get("camera"), str(w.get("message", ""))))
                else:
                    res.warnings.append((stage, None, None, str(w)))
            for key, value in m.facts.items():
                text = value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)
                res.facts.setdefault(f"{stage}.{key}", Counter())[text] += 1


def _color_with_cues(get, H: int, width: int) -> np.ndarray:
    color = get("color")
    f = qa.downscale_factor(color.shape[1], width)
    small = qa.downscale(color, f)
    top = qa.masked_theta(get("boundary_top"), get("boundary_top_valid"))
    bottom = qa.masked_theta(get("boundary_bottom"), get("boundary_bottom_valid"))
    raw = get("boundary_bottom_raw")
    curves = [(raw, RAW_COLOR)] if raw is not None else []
    curves += [(t, TOP_COLOR) for t in (top, bottom) if t is not None]
    return qa.draw_boundaries(small, H or color.shape[0], curves, thickness=2 if small.shape[0] >= 96 else 1)


def _view_images(get, H, params: ReportParams, folder, img_dir: str, stem: str, pal_sem, pal_lay,
                 colorbar) -> dict:
    out = {}
    lvl = params.png_level
    color, depth, normal = get("color"), get("depth"), get("normal")
    sem, lay = get("semantic"), get("layout")
    ref = next((a for a in (color, depth, normal, sem, lay) if a is not None), None)
    f = qa.downscale_factor(ref.shape[1], params.image_width) if ref is not None else 1
    imgs = {
        "color": (lambda: _color_with_cues(get, H, params.image_width)) if color is not None else None,
        "depth": (lambda: np.concatenate([qa.colorize_depth(qa.downscale(depth, f, "nearest"), params.depth_max_m,
                                                            None if get("depth_valid") is None else
                                                            qa.downscale(get("depth_valid"), f, "nearest")),
                                          colorbar], axis=0)) if depth is not None else None,
        "normal": (lambda: qa.normals_rgb(qa.downscale(normal, f, "nearest"))) if normal is not None else None,
        "semantic": (lambda: qa.palette_image(qa.downscale(sem, f, "nearest"), pal_sem)) if sem is not None else None,
        "layout": (lambda: qa.palette_image(qa.downscale(lay, f, "nearest"), pal_lay)) if lay is not None else None,
    }
    for kind, make in imgs.items():
        out[kind] = None if make is None else _write_image(folder, f"{img_dir}/{stem}-{kind}.png", make(), lvl)
    return out


def _write_image(folder, rel: str, img: np.ndarray, level: int) -> str:
    """Write a PNG into the report folder; returns its name relative to the folder (for the pages)."""
    folder.write_bytes(rel, qa.png_encode(img, level))
    return rel


# ============================================================================ dataset records


@dataclass
class RunInfo:
    """What the index needs besides the buildings: stage list, params, versions, failures elsewhere."""

    stages: list  # shard-scope stage names in registry order
    dataset_stages: list
    current_params: dict  # stage -> resolved params
    recorded_params: dict  # stage -> Counter(canonical json)
    versions: dict  # name -> Counter(value)
    dataset_failures: list  # (stage, error, traceback)
    store: str
    generated: float
    span: tuple | None  # (first start, last finish) over all markers
    seconds: dict  # stage -> summed task seconds
    views_done: dict  # stage -> views covered by done/stale markers


def collect_run_info(store, registry, all_params: dict, buildings: list[BuildingResult]) -> RunInfo:
    recorded: dict = defaultdict(Counter)
    versions: dict = defaultdict(Counter)
    seconds: dict = defaultdict(float)
    views_done: dict = defaultdict(int)
    starts, ends = [], []
    for b in buildings:
        for stage, sts in b.states.items():
            for st in sts:
                if not st.has_data:
                    continue
                m = st.marker
                recorded[stage][json.dumps(m.params, sort_keys=True, default=str)] += 1
                for name, value in m.versions.items():
                    versions[name][str(value)] += 1
                for key, value in m.facts.items():
                    if "blender" in key.lower() and "version" in key.lower():
                        versions["blender"][str(value)] += 1
                    if key == "render_device" and isinstance(value, dict):  # the Cycles device used
                        versions["render device"][device_words(value)] += 1
                seconds[stage] += float(m.seconds)  # Marker.from_json checked the types
                views_done[stage] += len(m.views)
                if m.started:
                    starts.append(float(m.started))
                if m.finished:
                    ends.append(float(m.finished))
    ds_fail = []
    dataset_stages = [s.name for s in registry.stages if s.scope != "shard"]
    for name in dataset_stages:
        f = store.read_failure(name, None, None, None)
        if f and name != "report":
            ds_fail.append((name, str(f.get("error", "?")), str(f.get("traceback", ""))))
    return RunInfo(
        stages=[s.name for s in registry.stages if s.scope == "shard"], dataset_stages=dataset_stages,
        current_params={k: v.resolved() for k, v in all_params.items()}, recorded_params=dict(recorded),
        versions=dict(versions), dataset_failures=ds_fail, store=str(store.location), generated=time.time(),
        span=(min(starts), max(ends)) if starts and ends else None, seconds=dict(seconds),
        views_done=dict(views_done))
