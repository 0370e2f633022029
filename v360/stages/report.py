"""report: the dataset QA report, a self-contained static HTML folder beside the store.

Layout of the report folder (default `out/report/`):
    index.html                 run summary, stage table, failures, buildings table, dataset checks,
                               parameters and versions
    b/<slug>.html              one page per building (more pages, <slug>-pN.html, for many views):
                               stage status, failures, warnings, legends, per-view table, view grid
    img/<slug>/*.png           the images (thumbnails, colour with layout cues, depth, normals,
                               semantic classes, layout), plain files next to the pages

No server, no network: inline CSS, one inline sorting script (CSP allows nothing else), PNG files.
Every string from the data is HTML-escaped. Cost: one pass over the store, one shard at a time, so
time grows linearly with the number of views and memory stays that of one shard.

The pure parts (statistics, image encoders, plots, HTML helpers) are in `v360.qa`; the page
builders here take plain records; only `collect_*` and `build_report` touch the store.
"""
from __future__ import annotations

import hashlib
import importlib.resources
import json
import math
import re
import secrets
import shutil
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from v360 import conventions, qa
from v360.pipeline.stage import ConfigError, Params, Stage, param
from v360.pipeline.tasks import task_id
from v360.qa import esc, fmt
from v360.stages.validity import bottom_reason_text

PAPER_R_360V = 0.14  # the paper's L-vs-inverse-depth correlation of 360V (unlit texture colour)
PAPER_R_LIT = 0.64  # ... and of the lit OmniDepth renders
TOP_COLOR = (0, 230, 0)  # filtered top + reconstructed bottom boundary
RAW_COLOR = (255, 0, 255)  # raw bottom scan
KINDS = ("color", "depth", "normal", "semantic", "layout")
KIND_TITLES = {"color": "colour + layout cues", "depth": "depth", "normal": "normals",
               "semantic": "semantic", "layout": "layout (CRF)"}
REPORT_MARK = ".v360-report"


@dataclass(frozen=True)
class ReportParams(Params):
    """Parameters of the QA report."""

    stage_name: ClassVar[str] = "report"

    near_m: float = param(0.5, gt=0, doc="outlier rule: 'near' distance in metres")
    near_frac: float = param(0.05, ge=0, le=1, doc="flag a panorama with more than this fraction of pixels "
                                                   "nearer than near_m")
    far_m: float = param(8.0, gt=0, doc="outlier rule: 'far' distance in metres")
    far_frac: float = param(0.25, ge=0, le=1, doc="flag a panorama with more than this fraction of pixels "
                                                  "farther than far_m")
    thumbnail_width: int = param(256, ge=16, le=4096, doc="width of the index-page thumbnails (centre camera)")
    image_width: int = param(512, ge=16, le=8192, doc="width of the view images on building pages (the "
                                                        "panorama is shrunk by an integer factor to fit)")
    max_views_per_page: int = param(25, ge=1, doc="views per building page; more views make more pages")
    image_cameras: tuple[str, ...] = param(conventions.CAMERAS, doc="rig cameras shown in the view grids "
                                                                    "(numbers cover all cameras)")
    depth_max_m: float = param(10.0, gt=0, doc="top of the depth colour scale, metres")
    hist_max_m: float = param(12.0, gt=0, doc="depth histogram range (0, hist_max_m], plus an overflow bin")
    hist_bins: int = param(48, ge=4, le=1000, doc="depth histogram bins")
    lighting_r_max: float = param(0.3, gt=0, le=1, doc="|Pearson r| of L* vs 1/depth above which the "
                                                        "lighting-bias check fails (paper: 0.14 360V, 0.64 lit)")
    max_listed: int = param(200, ge=1, doc="warnings / flagged views / failures listed per building "
                                           "(the rest are counted)")
    png_level: int = param(6, ge=0, le=9, significant=False, doc="zlib level of the PNG files")

    def check(self) -> None:
        bad = [c for c in self.image_cameras if c not in conventions.CAMERAS]
        if bad:
            raise ConfigError(f"report.image_cameras = {list(self.image_cameras)!r}: unknown camera {bad[0]!r} "
                              f"(cameras: {', '.join(conventions.CAMERAS)})")
        if self.near_m >= self.far_m:
            raise ConfigError(f"report.near_m = {self.near_m}: must be < report.far_m = {self.far_m}")

    @property
    def outlier_rule(self) -> qa.OutlierRule:
        return qa.OutlierRule(self.near_m, self.near_frac, self.far_m, self.far_frac)


# ============================================================================ structural classes


@dataclass(frozen=True)
class ClassTable:
    """Structural class ids -> name, layout class and report colour (tolerant of a missing table)."""

    names: dict
    colors: dict
    note: str = ""

    def palette(self) -> np.ndarray:
        pal = np.full((256, 3), 128, np.uint8)  # unknown ids: grey
        pal[0] = 0
        for i, c in self.colors.items():
            if 0 <= i < 256:
                pal[i] = c
        return pal

    def name(self, i: int) -> str:
        return self.names.get(int(i), f"id {int(i)} (not in the table)")


def parse_class_table(text: str) -> ClassTable:
    """Parse structural_classes.tsv (id, name, layout, color, ...); bad lines are skipped, not fatal."""
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines:
        return ClassTable({}, {}, "structural class table is empty")
    head = [h.strip().lower() for h in lines[0].split("\t")]
    if "id" not in head or "name" not in head:
        return ClassTable({}, {}, "structural class table has no id/name header")
    names, colors, skipped = {}, {}, 0
    for ln in lines[1:]:
        cells = dict(zip(head, (c.strip() for c in ln.split("\t"))))
        try:
            i = int(cells.get("id", ""))
        except ValueError:
            skipped += 1
            continue
        names[i] = cells.get("name") or f"class {i}"
        colors[i] = qa.hex_rgb(cells.get("color", ""), default=_fallback_color(i))
    return ClassTable(names, colors, f"{skipped} malformed line(s) skipped" if skipped else "")


def _fallback_color(i: int) -> tuple[int, int, int]:
    h = hashlib.sha1(str(i).encode()).digest()
    return 64 + h[0] % 192, 64 + h[1] % 192, 64 + h[2] % 192


def load_class_table() -> ClassTable:
    try:
        text = (importlib.resources.files("v360.manifests") / "structural_classes.tsv").read_text(encoding="utf-8")
    except (FileNotFoundError, OSError, ModuleNotFoundError) as e:
        return ClassTable({0: "void"}, {0: (0, 0, 0)}, f"structural_classes.tsv not available ({e})")
    return parse_class_table(text)


def layout_palette(classes: ClassTable | None = None) -> np.ndarray:
    """Layout class colours (own, strongly distinct: the structural wall and ceiling colours are too
    alike for a 3-class map): 0 none black, 1 ceiling, 2 wall, 3 floor, 4 other (unfilled)."""
    pal = np.zeros((256, 3), np.uint8)
    pal[:] = (255, 0, 255)
    pal[0] = (0, 0, 0)
    pal[1] = (242, 193, 78)
    pal[2] = (91, 143, 209)
    pal[3] = (106, 168, 79)
    pal[4] = (255, 140, 0)
    return pal


# ============================================================================ run state (markers)


@dataclass
class ShardState:
    state: str  # done | stale | failed | missing
    reason: str = ""
    marker: dict | None = None
    failure: dict | None = None

    @property
    def has_data(self) -> bool:
        return self.state in ("done", "stale")


def shard_states(store, registry, all_params: dict, source: str, building_id: str,
                 n_shards: int) -> dict[str, list[ShardState]]:
    """State of every shard-scope stage's task for one building, from the markers alone.

    done: marker present, code version and significant params are the current ones, and the
    upstream outputs it consumed are the current ones (transitively). stale: a marker that fails
    one of these. failed: no marker, a failure record. missing: neither.
    """
    out: dict[str, list[ShardState]] = {}
    for stage in registry.stages:
        if stage.scope != "shard":
            continue
        cur = all_params.get(stage.name)
        sig = cur.significant() if cur is not None else None
        states = []
        for k in range(n_shards):
            m = store.read_marker(stage.name, source, building_id, k)
            if m is None:
                f = store.read_failure(stage.name, source, building_id, k)
                states.append(ShardState("failed", "failed", None, f) if f else ShardState("missing", "not run"))
                continue
            reason = ""
            if m.get("version") != stage.version:
                reason = f"code version {m.get('version')} -> {stage.version}"
            elif sig is not None and m.get("significant") is not None and m.get("significant") != sig:
                changed = sorted(k2 for k2 in set(sig) | set(m["significant"]) if sig.get(k2) != m["significant"].get(k2))
                reason = f"param {stage.name}.{changed[0]} changed" if changed else "params changed"
            else:
                inputs = m.get("inputs") or {}
                for up in stage.upstream:
                    us = out.get(up)
                    if us is None:
                        continue
                    u = us[k]
                    if not u.has_data:
                        reason = f"upstream {up} is {u.state}"
                        break
                    if u.state == "stale":
                        reason = f"upstream {up} is stale"
                        break
                    rec = inputs.get(task_id(up, source, building_id, k), {})
                    if rec.get("output_id") != u.marker.get("output_id"):
                        reason = f"upstream {up} was recomputed"
                        break
            states.append(ShardState("stale" if reason else "done", reason or "done", m, None))
        out[stage.name] = states
    return out


# ============================================================================ per-building scan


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
                     out_dir: Path, classes: ClassTable) -> BuildingResult:
    """One pass over one building, shard by shard: numbers per view and camera, images, aggregates."""
    from v360.reader import split_of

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
    n_shards = -(-n_views // vps) if n_views else 0
    if not present:  # no group (never prepared): its markers / failure records may still exist
        n_shards = _shards_on_disk(store, registry, source, building_id)
    res.n_views = n_views
    cameras = list(attrs.get("cameras") or conventions.CAMERAS)
    res.n_cameras = len(cameras)
    res.states = shard_states(store, registry, all_params, source, building_id, n_shards)
    _collect_marker_notes(res)
    if not present:
        res.error = "no building group in the store (the building could not be prepared)"
        return res

    scan_names = list(attrs.get("scan_names") or [f"view {i}" for i in range(n_views)])
    H = int(attrs.get("height") or 0)
    img_dir = out_dir / "img" / slug
    img_dir.mkdir(parents=True, exist_ok=True)
    rule = params.outlier_rule
    edges = np.linspace(0.0, params.hist_max_m, params.hist_bins + 1)
    pal_sem, pal_lay = classes.palette(), layout_palette(classes)
    show_cams = [cameras.index(c) for c in params.image_cameras if c in cameras]
    colorbar = None

    def available(name: str, k: int) -> bool:
        if name not in names:
            return False
        owner = registry.array_owner.get(name)
        if owner is None or owner not in res.states:
            return True
        return res.states[owner][k].has_data

    for k in range(n_shards):
        v0, v1 = k * vps, min(n_views, (k + 1) * vps)
        arr = {nm: np.asarray(names[nm][v0:v1]) for nm in (
            "color", "depth", "normal", "matte_confidence", "semantic", "layout", "boundary_top",
            "boundary_bottom", "boundary_bottom_raw", "boundary_top_valid", "boundary_bottom_valid",
            "depth_valid", "valid_top_fraction", "valid_bottom_fraction", "layout_usable", "bottom_reason",
            "plane_fit") if available(nm, k)}
        for i, v in enumerate(range(v0, v1)):
            rec = ViewRecord(v, str(scan_names[v]) if v < len(scan_names) else f"view {v}", [])
            for c, cam in enumerate(cameras):
                get = (lambda nm: arr[nm][i, c] if nm in arr else None)
                cr = CamRecord(cam)
                depth, dvalid, color = get("depth"), get("depth_valid"), get("color")
                if H == 0 and depth is not None:
                    H = depth.shape[0]
                if dvalid is not None:
                    cr.depth_valid_pct = 100.0 * float(np.mean(dvalid))
                if get("valid_top_fraction") is not None:
                    cr.top_pct = 100.0 * float(get("valid_top_fraction"))
                    cr.bottom_pct = 100.0 * float(get("valid_bottom_fraction")) \
                        if get("valid_bottom_fraction") is not None else math.nan
                if get("layout_usable") is not None:
                    cr.usable = bool(get("layout_usable"))
                if get("bottom_reason") is not None:
                    cr.bottom_reason = bottom_reason_text(int(get("bottom_reason")), get("plane_fit"))
                if get("matte_confidence") is not None:
                    cr.matte_conf = qa.masked_mean(get("matte_confidence"), depth > 0 if depth is not None else None)
                if depth is not None:
                    mask = dvalid if dvalid is not None else depth > 0
                    near, far = rule.fractions(depth, mask)
                    cr.near_pct, cr.far_pct = 100 * near, 100 * far
                    cr.flags = rule.reasons(near, far)
                    if cr.flags:
                        res.flagged.append((v, cam, cr.flags))
                    res.depth_hist += qa.histogram(depth[mask & (depth > 0)], edges)
                    if color is not None:
                        res.moments = res.moments.merge(qa.lighting_moments(color, depth, mask))
                if get("semantic") is not None:
                    res.class_counts += np.bincount(get("semantic").ravel(), minlength=256)[:256]
                if c in show_cams:
                    if colorbar is None and depth is not None:
                        f = qa.downscale_factor(depth.shape[1], params.image_width)
                        colorbar = qa.depth_colorbar(depth.shape[1] // f, params.depth_max_m)
                    cr.images = _view_images(get, H, params, img_dir, f"v{v:05d}-{cam}", pal_sem, pal_lay,
                                             colorbar, slug)
                if res.thumbnail is None and c == 0 and color is not None:
                    res.thumbnail = _write_image(img_dir / "thumb.png", _color_with_cues(get, H, params.thumbnail_width),
                                                 params.png_level, slug)
                rec.cams.append(cr)
            res.views.append(rec)
    return res


def _shards_on_disk(store, registry, source: str, building_id: str) -> int:
    top = -1
    for stage in registry.stages:
        for name in store.files.list_json(f"_v360/markers/{source}/{building_id}/{stage.name}"):
            m = re.match(r"shard-(\d+)", name)
            if m:
                top = max(top, int(m.group(1)))
    return top + 1


def _collect_marker_notes(res: BuildingResult) -> None:
    for stage, sts in res.states.items():
        for st in sts:
            if not st.has_data:
                continue
            m = st.marker
            for w in m.get("warnings") or []:
                if isinstance(w, dict):
                    res.warnings.append((stage, w.get("view"), w.get("camera"), str(w.get("message", ""))))
                else:
                    res.warnings.append((stage, None, None, str(w)))
            for key, value in (m.get("facts") or {}).items():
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


def _view_images(get, H, params: ReportParams, img_dir: Path, stem: str, pal_sem, pal_lay, colorbar,
                 slug: str) -> dict:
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
        out[kind] = None if make is None else _write_image(img_dir / f"{stem}-{kind}.png", make(), lvl, slug)
    return out


def _write_image(path: Path, img: np.ndarray, level: int, slug: str) -> str:
    path.write_bytes(qa.png_encode(img, level))
    return f"img/{slug}/{path.name}"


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
                recorded[stage][json.dumps(m.get("params") or {}, sort_keys=True, default=str)] += 1
                for name, value in (m.get("versions") or {}).items():
                    versions[name][str(value)] += 1
                for key, value in (m.get("facts") or {}).items():
                    if "blender" in key.lower() and "version" in key.lower():
                        versions["blender"][str(value)] += 1
                try:
                    seconds[stage] += float(m.get("seconds") or 0.0)
                    vs = (m.get("identity") or {}).get("views") or [0, 0]
                    views_done[stage] += int(vs[1]) - int(vs[0])
                    if m.get("started"):
                        starts.append(float(m["started"]))
                    if m.get("finished"):
                        ends.append(float(m["finished"]))
                except (TypeError, ValueError, IndexError):
                    pass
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


# ============================================================================ HTML builders (pure)


def _state_cell(counts: Counter) -> str:
    parts = []
    for k, cls in (("done", "ok"), ("stale", "warn"), ("failed", "bad"), ("missing", "muted")):
        if counts.get(k):
            parts.append(f'<span class="{cls}">{"not run" if k == "missing" else k} {counts[k]}</span>')
    return ", ".join(parts) or "–"


def _img(path: str | None, prefix: str, alt: str, width: int | None = None) -> str:
    if path is None:
        w = f"width:{width}px;height:{max(16, (width or 64) // 2)}px" if width else "width:128px;height:64px"
        return f'<div class="ph" style="{w}">not computed</div>'
    wattr = f' width="{width}"' if width else ""
    return f'<img src="{esc(prefix + path)}" alt="{esc(alt)}" loading="lazy" decoding="async"{wattr}>'


def _verdict_r(r: float, limit: float) -> str:
    if not math.isfinite(r):
        return '<span class="muted">no valid pixels yet</span>'
    if abs(r) <= limit:
        return (f'<span class="ok">low (|r| ≤ {limit:g})</span>: colour carries little lighting cue about depth, '
                f"as intended for unlit texture colour")
    return (f'<span class="bad">HIGH (|r| &gt; {limit:g})</span>: colour correlates with inverse depth like '
            f"a lit render; check the render is unlit")


def _bias_text(r: float, limit: float) -> str:
    return (f"Overall Pearson r(L*, 1/depth) = <b>{fmt(r, 3)}</b> — {_verdict_r(r, limit)}. "
            f"The paper reports {PAPER_R_360V} for 360V and {PAPER_R_LIT} for the lit OmniDepth renders; "
            f"ours should be low.")


def build_index(run: RunInfo, blds: list[BuildingResult], params: ReportParams, classes: ClassTable,
                nonce: str) -> str:
    """The index page (HTML string) from plain records."""
    n_views = sum(b.n_views for b in blds)
    cams = max((b.n_cameras for b in blds), default=4)
    n_pan = sum(b.n_views * b.n_cameras for b in blds)
    parts = ["<h1>360V dataset QA report</h1>",
             f'<p class="muted">store <code>{esc(run.store)}</code> · generated '
             f"{esc(time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(run.generated)))}</p>"]
    # ---- run summary
    by_stage = {s: Counter() for s in run.stages}
    for b in blds:
        for s, c in b.counts().items():
            by_stage.setdefault(s, Counter()).update(c)
    span = ""
    if run.span:
        span = f" · tasks ran between {esc(time.strftime('%Y-%m-%d %H:%M', time.localtime(run.span[0])))} and " \
               f"{esc(time.strftime('%Y-%m-%d %H:%M', time.localtime(run.span[1])))}"
    parts.append('<h2 id="summary">Run summary</h2>')
    parts.append(f"<p><b>{len(blds)}</b> buildings · <b>{n_views}</b> views · <b>{cams}</b> cameras per view · "
                 f"<b>{n_pan}</b> panoramas{span}</p>")
    rows = []
    for s in run.stages:
        c = by_stage.get(s, Counter())
        secs = run.seconds.get(s, 0.0)
        vd = run.views_done.get(s, 0)
        vpm = vd / (secs / 60.0) if secs > 0 else math.nan
        rows.append([(esc(s), s), (str(c["done"]), c["done"]), (str(c["stale"]), c["stale"]),
                     (str(c["failed"]), c["failed"]), (str(c["missing"]), c["missing"]),
                     (fmt(secs, 1), secs), (str(vd), vd), (fmt(vpm, 1), vpm)])
    parts.append(qa.table(["stage", "done", "stale", "failed", "not run", "task time (s, summed)", "views done",
                           "views / minute"], rows))
    parts.append('<p class="muted">Counts are tasks (one shard of one building each). Task time is summed '
                 "over tasks (parallel workers overlap).</p>")
    # ---- failures
    fails = [(b, s, k, f) for b in blds for s, k, f in b.failures()]
    parts.append(f'<h2 id="failures">Failures ({len(fails) + len(run.dataset_failures)})</h2>')
    if fails or run.dataset_failures:
        frows = []
        for b, s, k, f in fails:
            f = f or {}
            frows.append([(f'<a href="b/{esc(b.slug)}.html">{esc(b.name)}</a>', b.name), (esc(s), s), (str(k), k),
                          (f'<span class="bad">{esc(f.get("error", "?"))}</span>'
                           + (f'<details><summary>traceback</summary><pre>{esc(f.get("traceback", ""))}</pre>'
                              f"</details>" if f.get("traceback") else ""), str(f.get("error", "")))])
        for s, err, tb in run.dataset_failures:
            frows.append([("(dataset)", ""), (esc(s), s), ("–", None),
                          (f'<span class="bad">{esc(err)}</span><details><summary>traceback</summary>'
                           f"<pre>{esc(tb)}</pre></details>", err)])
        parts.append(qa.table(["building", "stage", "shard", "error"], frows))
    else:
        parts.append('<p class="ok">No failures.</p>')
    # ---- buildings
    parts.append(f'<h2 id="buildings">Buildings ({len(blds)})</h2>')
    brows = []
    for b in blds:
        u, n = b.usable_rate()
        usable = 100.0 * u / n if n else math.nan
        st = b.status()
        cls = {"complete": "ok", "failed": "bad", "no data": "bad", "stale": "warn"}.get(st, "muted")
        color_src = ", ".join(sorted(b.facts.get("render.color_source", {}))) or str(b.attrs.get("color_source", "–"))
        thumb = _img(b.thumbnail, "", f"{b.name} centre camera") if b.thumbnail else \
            '<div class="ph" style="width:96px;height:48px">no image</div>'
        brows.append([
            (f'<a href="b/{esc(b.slug)}.html">{thumb}</a>', None),
            (f'<a href="b/{esc(b.slug)}.html">{esc(b.building_id)}</a>', b.building_id),
            (esc(b.source), b.source), (esc(b.split), b.split), (str(b.n_views), b.n_views),
            (f'<span class="{cls}">{esc(st)}</span>', st),
            (fmt(usable, 1, "%"), usable), (fmt(b.mean_of("depth_valid_pct"), 1, "%"), b.mean_of("depth_valid_pct")),
            (fmt(b.mean_of("top_pct"), 1, "%"), b.mean_of("top_pct")),
            (fmt(b.mean_of("bottom_pct"), 1, "%"), b.mean_of("bottom_pct")),
            (fmt(b.moments.r, 3), b.moments.r), (str(len(b.flagged)), len(b.flagged)),
            (str(len(b.failures())), len(b.failures())), (str(len(b.warnings)), len(b.warnings)),
            (esc(color_src), color_src)])
    parts.append(qa.table(["thumbnail", "building", "source", "split", "views", "status", "layout usable",
                           "valid depth", "valid top cols", "valid bottom cols", "r(L*, 1/d)", "flagged",
                           "failures", "warnings", "colour source"], brows))
    parts.append('<p class="muted">Click a column header to sort. Thumbnails: centre camera of the first view; '
                 f'<span style="color:{qa.rgb_hex(TOP_COLOR)}">■</span> filtered top and reconstructed bottom '
                 f'boundary, <span style="color:{qa.rgb_hex(RAW_COLOR)}">■</span> raw bottom scan.</p>')
    parts.append(_dataset_checks(blds, params, classes))
    parts.append(_params_versions(run, params))
    nav = '<nav><a href="#summary">summary</a><a href="#failures">failures</a><a href="#buildings">buildings</a>' \
          '<a href="#checks">dataset checks</a><a href="#params">parameters &amp; versions</a></nav>'
    return qa.page("360V QA report", "\n".join(parts), nonce, nav)


def _dataset_checks(blds: list[BuildingResult], params: ReportParams, classes: ClassTable) -> str:
    parts = ['<h2 id="checks">Dataset checks</h2>']
    sources = sorted({b.source for b in blds})
    # class frequency per source
    parts.append("<h3>Structural class frequency per source</h3>")
    if classes.note:
        parts.append(f'<p class="warn">{esc(classes.note)}</p>')
    charts = []
    for src in sources:
        counts = sum((b.class_counts for b in blds if b.source == src), np.zeros(256, np.int64))
        total = counts.sum()
        if not total:
            charts.append(f'<p class="muted">{esc(src)}: no semantic labels yet</p>')
            continue
        ids = sorted(set(classes.names) | set(np.nonzero(counts)[0].tolist()))
        rows = [(classes.name(i), 100.0 * counts[i] / total, qa.rgb_hex(classes.palette()[i]),
                 f"{100.0 * counts[i] / total:.2f}%") for i in ids]
        charts.append(qa.hbar_chart(rows, max(r[1] for r in rows) or 1.0, title=f"{src}: % of pixels",
                                    label_w=150, bar_w=260))
    parts.append('<div class="grid">' + "".join(charts) + "</div>")
    # depth histogram
    parts.append("<h3>Depth histogram (valid pixels)</h3>")
    edges = np.linspace(0.0, params.hist_max_m, params.hist_bins + 1)
    marks = ((params.near_m, f"{params.near_m:g} m", "#b00020"), (params.far_m, f"{params.far_m:g} m", "#b00020"))
    hs = []
    for src in sources:
        h = sum((b.depth_hist for b in blds if b.source == src and b.depth_hist is not None),
                np.zeros(params.hist_bins + 1, np.int64))
        if h.sum():
            hs.append(qa.histogram_svg(h, edges, title=f"{src} ({int(h.sum())} pixels)", marks=marks))
        else:
            hs.append(f'<p class="muted">{esc(src)}: no valid depth yet</p>')
    parts.append('<div class="grid">' + "".join(hs) + "</div>")
    # layout validity
    parts.append("<h3>Layout validity rate</h3>")
    tot_u = sum(b.usable_rate()[0] for b in blds)
    tot_n = sum(b.usable_rate()[1] for b in blds)
    parts.append(f"<p>{tot_u} of {tot_n} panoramas are layout-usable "
                 f"(<b>{fmt(100.0 * tot_u / tot_n if tot_n else math.nan, 1, '%')}</b>).</p>")
    rows = []
    for b in blds:
        u, n = b.usable_rate()
        val = 100.0 * u / n if n else math.nan
        rows.append((b.name, val, "#4a78b0", f"{fmt(val, 1, '%')} ({u}/{n})"))
    parts.append(qa.hbar_chart(rows, 100.0, title="layout-usable panoramas per building (%)"))
    # lighting bias
    parts.append("<h3>Lighting-bias check: Pearson r between CIELAB L* and inverse depth</h3>")
    overall = qa.Moments()
    for b in blds:
        overall = overall.merge(b.moments)
    parts.append(f"<p>{_bias_text(overall.r, params.lighting_r_max)}</p>")
    rows = [(b.name, b.moments.r, "#b07a4a" if abs(b.moments.r) > params.lighting_r_max else "#4aa070",
             fmt(b.moments.r, 3)) for b in blds]
    by_src = defaultdict(qa.Moments)
    for b in blds:
        by_src[b.source] = by_src[b.source].merge(b.moments)
    rows += [(f"all {s}", m.r, "#777", fmt(m.r, 3)) for s, m in sorted(by_src.items())]
    rows.append(("overall", overall.r, "#333", fmt(overall.r, 3)))
    parts.append(qa.hbar_chart(rows, 1.0, vmin=-1.0, title="r(L*, 1/depth) per building",
                               ref_lines=((PAPER_R_360V, f"paper 360V {PAPER_R_360V}", "#1b7f3b"),
                                          (PAPER_R_LIT, f"lit renders {PAPER_R_LIT}", "#b00020"))))
    # outliers
    n_flag = sum(len(b.flagged) for b in blds)
    parts.append("<h3>Outlier views</h3>")
    parts.append(f"<p>Rule: more than {100 * params.near_frac:g}% of the pixels nearer than {params.near_m:g} m, "
                 f"or more than {100 * params.far_frac:g}% farther than {params.far_m:g} m. "
                 f"<b>{n_flag}</b> panorama(s) flagged.</p>")
    if n_flag:
        rows, listed = [], 0
        for b in blds:
            for v, cam, reasons in b.flagged:
                if listed >= params.max_listed:
                    break
                page_no = v // params.max_views_per_page
                href = f"b/{esc(b.slug)}{'' if page_no == 0 else f'-p{page_no + 1}'}.html#v{v}"
                rows.append([(f'<a href="{href}">{esc(b.name)}</a>', b.name), (str(v), v), (esc(cam), cam),
                             (esc("; ".join(reasons)), "; ".join(reasons))])
                listed += 1
        parts.append(qa.table(["building", "view", "camera", "why"], rows))
        if n_flag > listed:
            parts.append(f'<p class="muted">… and {n_flag - listed} more (see the building pages).</p>')
    return "\n".join(parts)


def _params_versions(run: RunInfo, params: ReportParams) -> str:
    parts = ['<h2 id="params">Parameters and versions</h2>', "<h3>Software versions the data were built with</h3>"]
    if run.versions:
        rows = [[(esc(name), name), (", ".join(f"{esc(v)} ({n} task{'s' if n != 1 else ''})"
                                               for v, n in sorted(vals.items())), None)]
                for name, vals in sorted(run.versions.items())]
        if "blender" not in run.versions:
            rows.append([("blender", "blender"), ('<span class="muted">not recorded by the render stage</span>', None)])
        parts.append(qa.table(["software", "versions (tasks)"], rows, sortable=False))
    else:
        parts.append('<p class="muted">No completed tasks yet.</p>')
    parts.append("<h3>Stage parameters</h3>")
    for stage, cur in run.current_params.items():
        rec = run.recorded_params.get(stage, Counter())
        cur_json = json.dumps(cur, sort_keys=True, default=str)
        if not rec:
            note = '<span class="muted">(no completed task; current configuration shown)</span>'
            variants = [(cur_json, 0)]
        else:
            variants = sorted(rec.items(), key=lambda kv: -kv[1])
            note = '<span class="ok">(matches the current configuration)</span>' if set(rec) == {cur_json} else \
                '<span class="warn">(differs from the current configuration)</span>'
        parts.append(f"<h4>{esc(stage)} {note}</h4>")
        for text, n in variants:
            try:
                vals = json.loads(text)
            except ValueError:
                vals = {}
            rows = [[(esc(k), k), (f"<code>{esc(json.dumps(v, default=str))}</code>", None)] for k, v in vals.items()]
            if n:
                parts.append(f'<p class="muted">{n} task(s):</p>')
            parts.append(qa.table(["param", "value"], rows, sortable=False) if rows else
                         '<p class="muted">no parameters</p>')
    return "\n".join(parts)


def build_building_pages(b: BuildingResult, params: ReportParams, classes: ClassTable, nonce: str) -> list:
    """[(file name, html)] of one building: page 1 has the summary and the per-view table."""
    per = params.max_views_per_page
    n_pages = max(1, -(-len(b.views) // per))
    fname = lambda p: f"{b.slug}.html" if p == 0 else f"{b.slug}-p{p + 1}.html"  # noqa: E731
    pages = []
    for p in range(n_pages):
        nav = ['<nav><a href="../index.html">← index</a>']
        if n_pages > 1:
            nav += [f'<a href="{fname(q)}">{"<b>" if q == p else ""}views {q * per}–{min(len(b.views), (q + 1) * per) - 1}'
                    f'{"</b>" if q == p else ""}</a>' for q in range(n_pages)]
        nav.append("</nav>")
        parts = [f"<h1>{esc(b.name)}</h1>"]
        if p == 0:
            parts.append(_building_summary(b, params, classes))
        parts.append(_legends(b, classes, params))
        parts.append(_view_grid(b, b.views[p * per:(p + 1) * per], params))
        pages.append((fname(p), qa.page(f"{b.name} · 360V QA", "\n".join(parts), nonce, "".join(nav))))
    return pages


def _building_summary(b: BuildingResult, params: ReportParams, classes: ClassTable) -> str:
    parts = []
    a = b.attrs
    u, n = b.usable_rate()
    info = [("source", b.source), ("split", b.split), ("status", b.status()), ("views", b.n_views),
            ("cameras", ", ".join(map(str, a.get("cameras") or conventions.CAMERAS))),
            ("panorama size", f"{a.get('width', '?')} × {a.get('height', '?')}"),
            ("baseline", f"{a.get('baseline_m', '?')} m"), ("label space", a.get("label_space", "?")),
            ("layout usable", f"{u}/{n}"), ("r(L*, 1/depth)", fmt(b.moments.r, 3))]
    info += [(k, ", ".join(f"{v} ({c})" if len(vals) > 1 else v for v, c in sorted(vals.items())))
             for k, vals in sorted(b.facts.items())]
    if b.error:
        parts.append(f'<p class="bad">{esc(b.error)}</p>')
    parts.append(qa.table(None, [[(f"<b>{esc(k)}</b>", None), (esc(v), None)] for k, v in info], sortable=False))
    parts.append(f"<p>Lighting bias: {_verdict_r(b.moments.r, params.lighting_r_max)}.</p>")
    # stage status
    rows = []
    for s, sts in b.states.items():
        c = Counter(st.state for st in sts)
        why = sorted({st.reason for st in sts if st.state == "stale"})
        secs = sum(float(st.marker.get("seconds") or 0) for st in sts if st.has_data)
        rows.append([(esc(s), s), (_state_cell(c), c["done"]), (fmt(secs, 1), secs),
                     (esc("; ".join(why)), "; ".join(why))])
    parts.append("<h2>Stages</h2>" + qa.table(["stage", "tasks", "task time (s)", "stale because"], rows))
    # failures
    fails = b.failures()
    parts.append(f"<h2>Failures ({len(fails)})</h2>")
    if fails:
        rows = []
        for s, k, f in fails[:params.max_listed]:
            f = f or {}
            rows.append([(esc(s), s), (str(k), k), (f'<span class="bad">{esc(f.get("error", "?"))}</span>'
                                                    f'<details><summary>traceback</summary><pre>'
                                                    f'{esc(f.get("traceback", ""))}</pre></details>', None)])
        parts.append(qa.table(["stage", "shard", "error"], rows))
    else:
        parts.append('<p class="ok">No failures.</p>')
    # warnings (markers + flagged views)
    warn_rows = [(s, v, c, m) for s, v, c, m in b.warnings]
    warn_rows += [("report", v, cam, "flagged: " + "; ".join(r)) for v, cam, r in b.flagged]
    parts.append(f"<h2>Warnings ({len(warn_rows)})</h2>")
    if warn_rows:
        cams = list(b.attrs.get("cameras") or conventions.CAMERAS)
        rows = []
        for s, v, c, m in warn_rows[:params.max_listed]:
            cam = cams[c] if isinstance(c, int) and 0 <= c < len(cams) else c
            rows.append([(esc(s), s), ("–" if v is None else esc(v), v if isinstance(v, int) else None),
                         ("–" if cam is None else esc(cam), cam), (esc(m), m)])
        parts.append(qa.table(["stage", "view", "camera", "message"], rows))
        if len(warn_rows) > params.max_listed:
            parts.append(f'<p class="muted">… and {len(warn_rows) - params.max_listed} more.</p>')
    else:
        parts.append('<p class="ok">No warnings.</p>')
    # per-view table
    parts.append(f"<h2>Views ({len(b.views)})</h2>")
    per = params.max_views_per_page
    rows = []
    for vr in b.views:
        page_no = vr.view // per
        href = f"{b.slug}{'' if page_no == 0 else f'-p{page_no + 1}'}.html#v{vr.view}"
        mean = lambda a: _finite_mean(getattr(c, a) for c in vr.cams)  # noqa: E731
        us = [c.usable for c in vr.cams if c.usable is not None]
        flagged = [c.camera for c in vr.cams if c.flags]
        conf = [c.matte_conf for c in vr.cams if math.isfinite(c.matte_conf)]
        rows.append([(f'<a href="{esc(href)}">{vr.view}</a>', vr.view), (esc(vr.scan_name), vr.scan_name),
                     (fmt(mean("depth_valid_pct"), 1, "%"), mean("depth_valid_pct")),
                     (fmt(mean("top_pct"), 1, "%"), mean("top_pct")),
                     (fmt(mean("bottom_pct"), 1, "%") + _reasons(vr), mean("bottom_pct")),
                     (fmt(min(conf) if conf else math.nan, 3), min(conf) if conf else math.nan),
                     (fmt(mean("near_pct"), 1, "%"), mean("near_pct")), (fmt(mean("far_pct"), 1, "%"), mean("far_pct")),
                     (f"{sum(us)}/{len(us)}" if us else "–", sum(us) if us else None),
                     (f'<span class="bad">{esc(", ".join(flagged))}</span>' if flagged else "", len(flagged))])
    parts.append(qa.table(["view", "scan", "valid depth", "valid top cols", "valid bottom cols",
                           "matte conf (min cam)", "near", "far", "usable cams", "flagged cams"], rows))
    parts.append('<p class="muted">Means over the four cameras; matte confidence is the mean winner coverage '
                 "over surface pixels, minimum over cameras.</p>")
    return "\n".join(parts)


def _reasons(vr: ViewRecord) -> str:
    """' (why)' for a view whose floor boundary is invalid (the reason is per view), else ''."""
    why = sorted({c.bottom_reason for c in vr.cams if c.bottom_reason})
    return f' <span class="warn">({esc("; ".join(why))})</span>' if why else ""


def _finite_mean(values) -> float:
    vals = [float(v) for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else math.nan


def _legends(b: BuildingResult, classes: ClassTable, params: ReportParams) -> str:
    present = [int(i) for i in np.nonzero(b.class_counts)[0]]
    pal = classes.palette()
    sem = "".join(f'<span class="sw" style="background:{qa.rgb_hex(pal[i])}"></span>{esc(classes.name(i))}'
                  for i in present) or '<span class="muted"> (no semantic labels yet)</span>'
    lpal = layout_palette(classes)
    lay = "".join(f'<span class="sw" style="background:{qa.rgb_hex(lpal[i])}"></span>{esc(n)}'
                  for i, n in ((1, "ceiling"), (2, "wall"), (3, "floor"), (0, "no surface")))
    ticks = "".join(f"<span>{params.depth_max_m * i / 4:g}{' m' if i == 4 else ''}</span>" for i in range(5))
    return (f'<div class="legend"><p><b>colour</b>: <span class="sw" style="background:{qa.rgb_hex(TOP_COLOR)}">'
            f'</span>filtered top + reconstructed bottom boundary<span class="sw" style="background:'
            f'{qa.rgb_hex(RAW_COLOR)}"></span>raw bottom scan; columns without a line are invalid.</p>'
            f'<p><b>semantic</b>:{sem}</p><p><b>layout</b>:{lay}</p>'
            f'<div><b>depth</b> (metres; black = no valid depth):<div class="cbar" style="background:'
            f'{qa.depth_css_gradient()}"></div><div class="cbarl">{ticks}</div></div></div>')


def _view_grid(b: BuildingResult, views: list, params: ReportParams) -> str:
    parts = []
    for vr in views:
        cams_html = []
        for c in vr.cams:
            if not c.images:
                continue
            cells = "".join(f'<div class="cell">{_img(c.images.get(k), "../", f"{k} view {vr.view} {c.camera}")}'
                            f"<span>{esc(KIND_TITLES[k])}</span></div>" for k in KINDS)
            nums = (f"{esc(c.camera)}: valid depth {fmt(c.depth_valid_pct, 1, '%')} · top cols "
                    f"{fmt(c.top_pct, 1, '%')} · bottom cols {fmt(c.bottom_pct, 1, '%')}"
                    f"{' (' + esc(c.bottom_reason) + ')' if c.bottom_reason else ''} · matte conf "
                    f"{fmt(c.matte_conf, 3)} · near {fmt(c.near_pct, 1, '%')} · far {fmt(c.far_pct, 1, '%')} · "
                    f"usable {'–' if c.usable is None else ('yes' if c.usable else 'no')}")
            if c.flags:
                nums += f' · <span class="bad">flagged: {esc("; ".join(c.flags))}</span>'
            cams_html.append(f'<p class="muted">{nums}</p><div class="grid">{cells}</div>')
        if not cams_html:
            cams_html.append('<p class="muted">no images for this view</p>')
        parts.append(f'<div class="view" id="v{vr.view}"><h3>view {vr.view} · {esc(vr.scan_name)}</h3>'
                     + "".join(cams_html) + "</div>")
    return "<h2>View grid</h2>" + "\n".join(parts) if parts else "<h2>View grid</h2><p class='muted'>no views</p>"


# ============================================================================ the store wrapper


@dataclass
class ReportResult:
    index: Path
    pages: list
    images: int
    overall_r: float
    flagged: int
    failures: int


def build_report(store, registry, all_params: dict, buildings: list[tuple[str, str]], report_dir: str | Path,
                 params: ReportParams | None = None, unreadable: list | tuple = ()) -> ReportResult:
    """Write the whole report folder for `buildings` of `store` into `report_dir`.

    unreadable: (building name, error) of listed buildings whose files could not even be inspected
    (they have no group in the store); they are listed among the failures."""
    params = params or all_params.get("report") or ReportParams()
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / REPORT_MARK).exists():  # only ever delete what a previous report wrote
        for sub in ("b", "img"):
            shutil.rmtree(out / sub, ignore_errors=True)
    (out / REPORT_MARK).write_text("written by the v360 report stage; b/ and img/ are rewritten on every run\n")
    (out / "b").mkdir(exist_ok=True)
    (out / "img").mkdir(exist_ok=True)
    classes = load_class_table()
    nonce = secrets.token_hex(12)
    blds = [collect_building(store, registry, params, all_params, s, b, out, classes) for s, b in buildings]
    run = collect_run_info(store, registry, all_params, blds)
    run.dataset_failures.extend((f"inspect {name}", str(err), "") for name, err in unreadable)
    pages = []
    for b in blds:
        for name, text in build_building_pages(b, params, classes, nonce):
            (out / "b" / name).write_text(text, encoding="utf-8")
            pages.append(out / "b" / name)
    index = out / "index.html"
    tmp = out / f".index.{secrets.token_hex(4)}.tmp"
    tmp.write_text(build_index(run, blds, params, classes, nonce), encoding="utf-8")
    tmp.replace(index)
    overall = qa.Moments()
    for b in blds:
        overall = overall.merge(b.moments)
    n_img = sum(1 for _ in (out / "img").rglob("*.png"))
    return ReportResult(index, pages, n_img, overall.r, sum(len(b.flagged) for b in blds),
                        sum(len(b.failures()) for b in blds))


def run(ctx) -> None:
    """Stage wrapper (dataset scope): the report of every building of this build."""
    if not ctx.report_dir:
        raise ValueError("report: no report folder was given (--report DIR)")
    res = build_report(ctx.store, ctx.registry, ctx.all_params, list(ctx.buildings), ctx.report_dir, ctx.params,
                       unreadable=getattr(ctx, "unreadable", ()))
    ctx.record("index", str(res.index))
    ctx.record("images", res.images)
    ctx.record("lighting_r", None if not math.isfinite(res.overall_r) else round(res.overall_r, 4))
    ctx.record("flagged_panoramas", res.flagged)
    ctx.record("failed_tasks", res.failures)
    if math.isfinite(res.overall_r) and abs(res.overall_r) > ctx.params.lighting_r_max:
        ctx.warn(f"report: lighting-bias check failed: r(L*, 1/depth) = {res.overall_r:.3f} "
                 f"> {ctx.params.lighting_r_max:g}")


STAGE = Stage(
    name="report",
    upstream=("validity",),
    outputs=(),
    params=ReportParams,
    version="1",
    run=run,
    scope="dataset",
    doc="static HTML QA report beside the store: run summary, per-building view grids, dataset checks",
)
