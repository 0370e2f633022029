"""records -> HTML: the index page and the building pages (pure: no store, no files).

Every string from the data is HTML-escaped; inline CSS and one inline sorting script (the CSP
allows nothing else).
"""
from __future__ import annotations

import json
import math
import time
from collections import Counter, defaultdict

import numpy as np

from v360 import conventions

from . import qa
from .classes import ClassTable, layout_palette
from .collect import BuildingResult, RunInfo
from .params import KIND_TITLES, KINDS, PAPER_R_360V, PAPER_R_LIT, RAW_COLOR, TOP_COLOR, ReportParams
from .qa import esc, fmt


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
    parts = ["<h1>360V dataset QA report</h1>",
             f'<p class="muted">store <code>{esc(run.store)}</code> · generated '
             f"{esc(time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(run.generated)))}</p>"]
    parts += _run_summary(run, blds)
    parts += _failures(run, blds)
    parts += _buildings_table(blds)
    parts.append(_layout_rules(blds, per_building=True))
    parts.append(_layout_kinds(blds, per_building=True))
    parts.append(_dataset_checks(blds, params, classes))
    parts.append(_params_versions(run, params))
    nav = '<nav><a href="#summary">summary</a><a href="#failures">failures</a><a href="#buildings">buildings</a>' \
          '<a href="#checks">dataset checks</a><a href="#params">parameters &amp; versions</a></nav>'
    return qa.page("360V QA report", "\n".join(parts), nonce, nav)


def _run_summary(run: RunInfo, blds: list[BuildingResult]) -> list[str]:
    """The index's run summary: counts, then tasks per stage (done, stale, failed, not run, time)."""
    n_views = sum(b.n_views for b in blds)
    cams = max((b.n_cameras for b in blds), default=4)
    n_pan = sum(b.n_views * b.n_cameras for b in blds)
    parts: list[str] = []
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
    return parts


def _failures(run: RunInfo, blds: list[BuildingResult]) -> list[str]:
    """The index's failures: every failed task (building, stage, shard, error and traceback)."""
    parts: list[str] = []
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
    return parts


def _buildings_table(blds: list[BuildingResult]) -> list[str]:
    """The index's sortable table of buildings (thumbnail, status, validity rates, counts)."""
    parts: list[str] = []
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
    return parts


def _dataset_checks(blds: list[BuildingResult], params: ReportParams, classes: ClassTable) -> str:
    parts = ['<h2 id="checks">Dataset checks</h2>']
    sources = sorted({b.source for b in blds})
    parts += _class_frequency(blds, classes, sources)
    parts += _depth_histograms(blds, params, sources)
    parts += _layout_validity(blds)
    parts += _lighting_bias(blds, params)
    parts += _outlier_views(blds, params)
    return "\n".join(parts)


def _class_frequency(blds: list[BuildingResult], classes: ClassTable, sources: list[str]) -> list[str]:
    """Structural class frequency per source: one bar chart a source."""
    parts = []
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
    return parts


def _depth_histograms(blds: list[BuildingResult], params: ReportParams, sources: list[str]) -> list[str]:
    """Depth histogram of the valid pixels, one a source."""
    parts = []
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
    return parts


def _layout_validity(blds: list[BuildingResult]) -> list[str]:
    """Layout-usable panoramas, overall and per building."""
    parts = []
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
    return parts


def _lighting_bias(blds: list[BuildingResult], params: ReportParams) -> list[str]:
    """Pearson r between CIELAB L* and inverse depth, per building, source and overall."""
    parts = []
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
    return parts


def _outlier_views(blds: list[BuildingResult], params: ReportParams) -> list[str]:
    """The views flagged as too near or too far (up to params.max_listed)."""
    parts = []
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
    return parts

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
    parts = _building_facts(b, params)
    parts += _failures_and_warnings(b, params)
    parts.append(_layout_rules([b], per_building=False))
    parts.append(_layout_kinds([b], per_building=False))
    parts += _view_rows(b, params)
    return "\n".join(parts)


def _building_facts(b: BuildingResult, params: ReportParams) -> list[str]:
    """The building's facts table, its lighting-bias verdict and each stage's task states."""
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
        secs = sum(float(st.marker.seconds or 0) for st in sts if st.has_data)
        rows.append([(esc(s), s), (_state_cell(c), c["done"]), (fmt(secs, 1), secs),
                     (esc("; ".join(why)), "; ".join(why))])
    parts.append("<h2>Stages</h2>" + qa.table(["stage", "tasks", "task time (s)", "stale because"], rows))
    return parts


def _failures_and_warnings(b: BuildingResult, params: ReportParams) -> list[str]:
    """The failed tasks with their errors and tracebacks; the tasks' warnings and the flagged views."""
    parts = []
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
    return parts


def _view_rows(b: BuildingResult, params: ReportParams) -> list[str]:
    """One row a view: validity, matte confidence, near / far, usable and flagged cameras."""
    parts = []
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
    return parts

def _layout_kinds(blds: list, per_building: bool) -> str:
    """Issue 25: per building, the views (cameras) of each layout_kind (what a user keeps by
    filtering on it) and where their valid floor columns come from (seen or reconstructed)."""
    rows = []
    for b in blds:
        for kind, (cams, seen, recon) in sorted(getattr(b, "layout_kinds", {}).items()):
            row = [(esc(b.building_id), b.building_id)] if per_building else []
            rows.append(row + [(esc(kind), kind), (str(cams), cams), (str(seen), seen), (str(recon), recon)])
    head = '<h2 id="layout-kinds">Layout kinds</h2>'
    if not rows:
        return head + '<p>No layout kind recorded.</p>'
    cols = (["building"] if per_building else []) + ["layout kind", "views (cameras)", "floor columns seen",
                                                     "floor columns reconstructed"]
    return head + qa.table(cols, rows)


def _layout_rules(blds: list, per_building: bool) -> str:
    """Issue 15: per building, the views (cameras) each layout rule made unusable and the floor
    columns each column check invalidated, so what was dropped and why shows at a glance."""
    rows = []
    for b in blds:
        for rule, (views, cols) in sorted(b.layout_rules.items()):
            row = [(esc(b.building_id), b.building_id)] if per_building else []
            rows.append(row + [(esc(rule), rule), (str(views), views), (str(cols), cols)])
    head = '<h2 id="layout-rules">Layout rules: what was dropped and why</h2>'
    if not rows:
        return head + '<p class="ok">No view or floor column was invalidated.</p>'
    cols = (["building"] if per_building else []) + ["rule", "views (cameras) not layout-usable", "floor columns invalid"]
    return head + qa.table(cols, rows)


def _reasons(vr) -> str:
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
