"""Pure building blocks of the QA report: statistics, image encoders, SVG plots and HTML helpers.

Everything here is numpy in, numpy/str/bytes out: no store, no paths, no zarr. The report stage
(`v360/report/collect.py`, `pages.py`) reads the store and calls these. Shapes follow the store conventions:
colour uint8 (H, W, 3), depth float32 (H, W) (0 = miss), normal float32 (H, W, 3), label maps
uint8 (H, W), boundaries float32 (W,) as theta (radians from the zenith), NaN = none.
"""
from __future__ import annotations

import html
import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from v360.conventions import srgb_decode, theta_to_row

# ============================================================================ statistics


def lab_lightness(rgb: np.ndarray) -> np.ndarray:
    """CIELAB L* (D65, 0..100) of sRGB uint8 colours (..., 3) -> float64 (...)."""
    rgb = np.asarray(rgb)
    lut = srgb_decode(np.arange(256, dtype=np.float64) / 255.0)  # sRGB code -> linear
    lin = lut[rgb.astype(np.intp)]
    y = lin[..., 0] * 0.2126729 + lin[..., 1] * 0.7151522 + lin[..., 2] * 0.0721750
    eps = (6.0 / 29.0) ** 3
    f = np.where(y > eps, np.cbrt(y), y / (3.0 * (6.0 / 29.0) ** 2) + 4.0 / 29.0)
    return 116.0 * f - 16.0


@dataclass
class Moments:
    """Running first and second moments of (x, y) pairs, mergeable (Chan et al.), for Pearson's r.

    Stable for many chunks: keeps means and centred co-moments, never raw sums of squares.
    """

    n: float = 0.0
    mx: float = 0.0
    my: float = 0.0
    sxx: float = 0.0
    syy: float = 0.0
    sxy: float = 0.0

    @classmethod
    def of(cls, x: np.ndarray, y: np.ndarray) -> "Moments":
        x = np.asarray(x, np.float64).ravel()
        y = np.asarray(y, np.float64).ravel()
        if x.size == 0:
            return cls()
        mx, my = float(x.mean()), float(y.mean())
        dx, dy = x - mx, y - my
        return cls(float(x.size), mx, my, float(dx @ dx), float(dy @ dy), float(dx @ dy))

    def merge(self, o: "Moments") -> "Moments":
        if o.n == 0:
            return Moments(self.n, self.mx, self.my, self.sxx, self.syy, self.sxy)
        if self.n == 0:
            return Moments(o.n, o.mx, o.my, o.sxx, o.syy, o.sxy)
        n = self.n + o.n
        dx, dy = o.mx - self.mx, o.my - self.my
        f = self.n * o.n / n
        return Moments(n, self.mx + dx * o.n / n, self.my + dy * o.n / n, self.sxx + o.sxx + dx * dx * f,
                       self.syy + o.syy + dy * dy * f, self.sxy + o.sxy + dx * dy * f)

    @property
    def r(self) -> float:
        """Pearson correlation; NaN with fewer than 2 pairs or a constant variable."""
        if self.n < 2 or self.sxx <= 0 or self.syy <= 0:
            return float("nan")
        return float(self.sxy / math.sqrt(self.sxx * self.syy))


def lighting_moments(color: np.ndarray, depth: np.ndarray, valid: np.ndarray) -> Moments:
    """Moments of (CIELAB L of the colour, 1 / depth) over `valid` pixels with depth > 0.

    color uint8 (H, W, 3), depth float (H, W) metres, valid bool (H, W).
    """
    m = np.asarray(valid, bool) & (np.asarray(depth) > 0)
    if not m.any():
        return Moments()
    return Moments.of(lab_lightness(color[m]), 1.0 / depth[m].astype(np.float64))


@dataclass(frozen=True)
class OutlierRule:
    """A panorama is flagged when more than near_frac of its pixels are nearer than near_m, or more
    than far_frac of them farther than far_m (fractions of all H*W pixels; valid depth only)."""

    near_m: float = 0.5
    near_frac: float = 0.05
    far_m: float = 8.0
    far_frac: float = 0.25

    def fractions(self, depth: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
        depth = np.asarray(depth)
        valid = np.asarray(valid, bool) & (depth > 0)
        n = depth.size or 1
        return float((valid & (depth < self.near_m)).sum() / n), float((valid & (depth > self.far_m)).sum() / n)

    def reasons(self, near: float, far: float) -> list[str]:
        out = []
        if near > self.near_frac:
            out.append(f"{100 * near:.1f}% nearer than {self.near_m:g} m")
        if far > self.far_frac:
            out.append(f"{100 * far:.1f}% farther than {self.far_m:g} m")
        return out


def masked_mean(values: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of `values` where `mask` (all if None); NaN if nothing selected."""
    v = np.asarray(values, np.float64)
    if mask is not None:
        v = v[np.asarray(mask, bool)]
    return float(v.mean()) if v.size else float("nan")


def histogram(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Counts int64 (len(edges),) of values in [edges[i], edges[i+1]); the last bin is overflow (>= edges[-1])."""
    v = np.asarray(values, np.float64).ravel()
    idx = np.searchsorted(edges, v, side="right") - 1
    idx = idx[idx >= 0]
    return np.bincount(np.minimum(idx, len(edges) - 1), minlength=len(edges)).astype(np.int64)


# ============================================================================ images


def png_encode(img: np.ndarray, level: int = 6) -> bytes:
    """PNG bytes of a uint8 image: (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA (own encoder, zlib)."""
    a = np.ascontiguousarray(img, dtype=np.uint8)
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    ctype = {1: 0, 3: 2, 4: 6}[c]
    raw = np.empty((h, 1 + w * c), np.uint8)
    raw[:, 0] = 0  # filter: none
    raw[:, 1:] = a.reshape(h, w * c)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + chunk(b"IEND", b""))


def downscale_factor(width: int, target: int) -> int:
    """Integer stride so that width // f <= target (>= 1)."""
    return max(1, -(-int(width) // max(1, int(target))))


def downscale(img: np.ndarray, f: int, mode: str = "mean") -> np.ndarray:
    """Shrink (H, W[, C]) by an integer factor: box mean (images) or nearest (label maps)."""
    if f <= 1:
        return img
    h, w = (img.shape[0] // f) * f, (img.shape[1] // f) * f  # the result is exactly (H // f, W // f)
    if mode == "nearest":
        return img[:h, :w][f // 2::f, f // 2::f]
    a = img[:h, :w].astype(np.float32)
    a = a.reshape(h // f, f, w // f, f, *img.shape[2:]).mean(axis=(1, 3))
    return np.clip(np.rint(a), 0, 255).astype(np.uint8) if img.dtype == np.uint8 else a.astype(img.dtype)


# Depth colour map: near = warm, far = cool; piecewise linear through these anchors (own choice).
_DEPTH_ANCHORS = np.array([
    [255, 245, 160], [250, 190, 60], [235, 110, 40], [190, 40, 80], [120, 30, 130], [50, 40, 150], [15, 25, 80],
], np.float64)


def depth_lut(n: int = 256) -> np.ndarray:
    """The depth colour map as uint8 (n, 3), index 0 = 0 m, n-1 = the scale maximum."""
    t = np.linspace(0.0, 1.0, n)
    xs = np.linspace(0.0, 1.0, len(_DEPTH_ANCHORS))
    return np.stack([np.interp(t, xs, _DEPTH_ANCHORS[:, c]) for c in range(3)], -1).round().astype(np.uint8)


def depth_css_gradient() -> str:
    """The same colour map as a CSS linear-gradient (for HTML colour bars)."""
    stops = ", ".join(f"rgb({r},{g},{b}) {100 * i / (len(_DEPTH_ANCHORS) - 1):.0f}%"
                      for i, (r, g, b) in enumerate(_DEPTH_ANCHORS.astype(int)))
    return f"linear-gradient(to right, {stops})"


def colorize_depth(depth: np.ndarray, max_m: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Depth (H, W) -> RGB uint8 (H, W, 3) on [0, max_m] (clipped); misses / invalid are black."""
    d = np.asarray(depth, np.float64)
    lut = depth_lut()
    idx = np.clip(np.rint(d / max_m * 255.0), 0, 255).astype(np.intp)
    out = lut[idx]
    bad = ~(d > 0) if valid is None else ~(np.asarray(valid, bool) & (d > 0))
    out[bad] = 0
    return out


def depth_colorbar(width: int, max_m: float, ticks: int | None = None, bar_h: int = 8, text_h: int = 14) -> np.ndarray:
    """A strip RGB uint8 (bar_h + text_h, width, 3): the depth colour map with metre labels burnt in
    (ticks: number of labels, default as many as fit, 2..5)."""
    import cv2

    if ticks is None:
        ticks = int(min(5, max(2, width // 64)))
    lut = depth_lut()
    cols = lut[np.clip(np.rint(np.linspace(0, 255, width)), 0, 255).astype(np.intp)]
    strip = np.full((bar_h + text_h, width, 3), 255, np.uint8)
    strip[:bar_h] = cols[None]
    for i in range(ticks):
        v = max_m * i / (ticks - 1)
        x = int(round((width - 1) * i / (ticks - 1)))
        strip[bar_h:bar_h + 3, max(0, x - 0):x + 1] = 0
        label = f"{v:g} m" if i == ticks - 1 else f"{v:g}"
        (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.33, 1)
        tx = min(max(0, x - tw // 2), width - tw)
        cv2.putText(strip, label, (tx, bar_h + text_h - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def normals_rgb(normal: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) -> RGB uint8 ((n + 1) / 2); pixels without a normal are black."""
    n = np.asarray(normal, np.float64)
    out = np.clip(np.rint((n + 1.0) * 127.5), 0, 255).astype(np.uint8)
    out[~np.any(n != 0, axis=-1)] = 0
    return out


def palette_image(labels: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """Label map (H, W) of small ints -> RGB via palette uint8 (N, 3); ids >= N use the last entry."""
    lab = np.asarray(labels).astype(np.intp)
    return palette[np.clip(lab, 0, len(palette) - 1)]


def draw_boundaries(img: np.ndarray, height: int, curves: list[tuple[np.ndarray, tuple[int, int, int]]],
                    thickness: int = 1) -> np.ndarray:
    """Draw per-column boundary curves on a (possibly downscaled) equirectangular image.

    img uint8 (h, w, 3) whose full-resolution height is `height` (h = height // f); each curve is
    (theta float (W,), rgb) at full resolution W = w * f: NaN columns are left undrawn (visibly
    absent). Later curves are drawn over earlier ones. Returns a new image.
    """
    out = np.array(img, copy=True)
    h, w = out.shape[:2]
    for theta, rgb in curves:
        theta = np.asarray(theta, np.float64)
        f = max(1, theta.shape[0] // w)
        t = theta[f // 2::f][:w]
        cols = np.nonzero(np.isfinite(t))[0]
        if cols.size == 0:
            continue
        rows = np.floor(theta_to_row(t[cols], height) * h / height).astype(np.intp)
        for k in range(thickness):
            r = np.clip(rows + k - thickness // 2, 0, h - 1)
            out[r, cols] = rgb
    return out


def masked_theta(theta: np.ndarray | None, valid: np.ndarray | None) -> np.ndarray | None:
    """theta with NaN where `valid` is False (valid None: keep finite values)."""
    if theta is None:
        return None
    t = np.asarray(theta, np.float64).copy()
    if valid is not None:
        t[~np.asarray(valid, bool)] = np.nan
    return t


def hex_rgb(text: str, default=(128, 128, 128)) -> tuple[int, int, int]:
    """'#rrggbb' -> (r, g, b); `default` if malformed."""
    s = str(text).strip().lstrip("#")
    if len(s) == 6:
        try:
            return int(s[0:2], 16), int(s[2:4], 16), int(s[4:6], 16)
        except ValueError:
            pass
    return default


def rgb_hex(rgb) -> str:
    r, g, b = (int(x) for x in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


# ============================================================================ HTML


def esc(value) -> str:
    """HTML-escape any value for text or attribute context (quotes included)."""
    return html.escape("" if value is None else str(value), quote=True)


def fmt(v, digits: int = 1, suffix: str = "") -> str:
    """A number for tables; '–' for None/NaN."""
    if v is None:
        return "–"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return esc(v)
    if not math.isfinite(f):
        return "–"
    return f"{f:.{digits}f}{suffix}"


def sort_key(v) -> str:
    """data-v attribute value used by the sortable tables (numbers sort numerically; missing last)."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return "" if not math.isfinite(float(v)) else repr(float(v))
    return esc(v)


def table(headers: list[str] | None, rows: list[list[tuple]], sortable: bool = True, cls: str = "") -> str:
    """An HTML table. Each cell is (html, sort_value); headers are plain text (escaped); None = no header."""
    head = "".join(f"<th>{esc(h)}</th>" for h in headers or ())
    body = []
    for row in rows:
        cells = "".join(f'<td data-v="{sort_key(sv)}">{content}</td>' for content, sv in row)
        body.append(f"<tr>{cells}</tr>")
    classes = " ".join(c for c in ("sortable" if sortable else "", cls) if c)
    thead = f"<thead><tr>{head}</tr></thead>" if headers else ""
    return (f'<table class="{classes}">{thead}<tbody>' + "\n".join(body)
            + "</tbody></table>")


CSS = """
body{font:14px/1.4 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1500px;padding:1em 2em;color:#222}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0}th,td{border:1px solid #ddd;padding:2px 6px;text-align:left;vertical-align:top}
th{background:#f2f2f2}table.sortable th{cursor:pointer;user-select:none}table.sortable th:after{content:" \\2195";color:#aaa}
td.num,td[data-v]{font-variant-numeric:tabular-nums}
.bad{color:#b00020;font-weight:600}.ok{color:#1b7f3b}.warn{color:#a66300}.muted{color:#777}
.grid{display:flex;flex-wrap:wrap;gap:4px;align-items:flex-start}.cell{display:flex;flex-direction:column;align-items:flex-start;font-size:11px}
.cell img{max-width:384px;height:auto}img{display:block}.cell img,.ph{border:1px solid #ccc}.ph{background:#eee;color:#888;display:flex;align-items:center;justify-content:center}
.view{margin:.8em 0;padding:.3em;border-top:1px solid #eee}.view h3{font-size:1em;margin:.2em 0}
.legend span.sw{display:inline-block;width:12px;height:12px;border:1px solid #999;margin:0 4px -2px 10px}
.cbar{height:12px;width:320px;border:1px solid #999}.cbarl{display:flex;justify-content:space-between;width:322px;font-size:11px}
pre{white-space:pre-wrap;background:#f8f8f8;padding:.5em;max-height:20em;overflow:auto;font-size:12px}
nav a{margin-right:1em}code{background:#f4f4f4;padding:0 3px}
"""

SORT_JS = """
document.querySelectorAll('table.sortable').forEach(function(t){
  t.querySelectorAll('th').forEach(function(th,i){th.addEventListener('click',function(){
    var b=t.tBodies[0],rows=Array.prototype.slice.call(b.rows),asc=th.dataset.asc!=='1';
    t.querySelectorAll('th').forEach(function(h){delete h.dataset.asc});th.dataset.asc=asc?'1':'0';
    rows.sort(function(a,c){var x=a.cells[i].dataset.v,y=c.cells[i].dataset.v;
      if(x===''&&y!=='')return 1;if(y===''&&x!=='')return -1;
      var p=parseFloat(x),q=parseFloat(y),r=(!isNaN(p)&&!isNaN(q))?p-q:(x<y?-1:x>y?1:0);return asc?r:-r;});
    rows.forEach(function(r){b.appendChild(r)});});});});
"""


def page(title: str, body: str, nonce: str, nav: str = "") -> str:
    """A complete static HTML page: inline CSS and the sort script only; CSP forbids anything remote."""
    csp = (f"default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; "
           f"script-src 'nonce-{nonce}'")
    return (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta http-equiv="Content-Security-Policy" content="{csp}">'
            f'<meta name="viewport" content="width=device-width,initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>\n{nav}\n{body}\n"
            f'<script nonce="{nonce}">{SORT_JS}</script>\n</body></html>\n')


# ============================================================================ SVG plots


def _svg(width: int, height: int, inner: str, label: str) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" role="img" aria-label="{esc(label)}" '
            f'style="font:11px sans-serif">{inner}</svg>')


def hbar_chart(rows: list[tuple[str, float, str, str]], vmax: float, *, title: str, label_w: int = 170,
               bar_w: int = 360, row_h: int = 16, ref_lines: tuple = (), vmin: float = 0.0) -> str:
    """Horizontal bars: rows of (label, value, css colour, value text). NaN values draw no bar.

    ref_lines: (value, text, css colour) vertical reference lines (e.g. the paper's numbers).
    vmin < 0 puts the zero axis inside the plot (for correlations).
    """
    span = (vmax - vmin) or 1.0
    x0 = label_w + (0 - vmin) / span * bar_w
    top = 18
    h = top + row_h * max(1, len(rows)) + 18
    parts = [f'<text x="0" y="12" font-weight="bold">{esc(title)}</text>']
    for i, (label, value, color, text) in enumerate(rows):
        y = top + i * row_h
        parts.append(f'<text x="{label_w - 4}" y="{y + row_h - 4}" text-anchor="end">{esc(label[:40])}</text>')
        if value is not None and math.isfinite(value):
            v = min(max(value, vmin), vmax)
            xv = label_w + (v - vmin) / span * bar_w
            xa, xb = sorted((x0, xv))
            parts.append(f'<rect x="{xa:.1f}" y="{y + 2}" width="{max(xb - xa, 0.5):.1f}" height="{row_h - 4}" '
                         f'fill="{esc(color)}" stroke="#555" stroke-width="0.3"/>')
        parts.append(f'<text x="{label_w + bar_w + 4}" y="{y + row_h - 4}">{esc(text)}</text>')
    yb = top + row_h * max(1, len(rows))
    parts.append(f'<line x1="{x0:.1f}" y1="{top}" x2="{x0:.1f}" y2="{yb}" stroke="#333"/>')
    for value, text, color in ref_lines:
        xr = label_w + (value - vmin) / span * bar_w
        parts.append(f'<line x1="{xr:.1f}" y1="{top}" x2="{xr:.1f}" y2="{yb}" stroke="{esc(color)}" '
                     f'stroke-dasharray="4 3"/>')
        parts.append(f'<text x="{xr:.1f}" y="{yb + 13}" text-anchor="middle" fill="{esc(color)}">{esc(text)}</text>')
    return _svg(label_w + bar_w + 90, h + 4, "".join(parts), title)


def histogram_svg(counts: np.ndarray, edges: np.ndarray, *, title: str, unit: str = "m", width: int = 560,
                  height: int = 180, marks: tuple = (), color: str = "#4a78b0") -> str:
    """Vertical-bar histogram (counts from `histogram`, last bin = overflow) as fractions; marks are
    (value, text, css colour) vertical lines."""
    counts = np.asarray(counts, np.float64)
    total = counts.sum() or 1.0
    frac = counts / total
    n = len(counts)
    left, bottom, top = 40, 28, 20
    pw, ph = width - left - 10, height - bottom - top
    fmax = float(frac.max()) or 1.0
    bw = pw / n
    parts = [f'<text x="0" y="12" font-weight="bold">{esc(title)}</text>']
    for i, f in enumerate(frac):
        bh = f / fmax * ph
        parts.append(f'<rect x="{left + i * bw:.1f}" y="{top + ph - bh:.1f}" width="{max(bw - 1, 0.5):.1f}" '
                     f'height="{bh:.1f}" fill="{color if i < n - 1 else "#999"}"><title>'
                     f'{esc(_bin_label(edges, i, unit))}: {100 * f:.2f}%</title></rect>')
    parts.append(f'<line x1="{left}" y1="{top + ph}" x2="{left + pw}" y2="{top + ph}" stroke="#333"/>')
    span = edges[-1] - edges[0] or 1.0
    for k in range(6):
        v = edges[0] + span * k / 5
        x = left + (v - edges[0]) / span * (pw - bw)
        parts.append(f'<text x="{x:.1f}" y="{top + ph + 12}" text-anchor="middle">{v:g}</text>')
    parts.append(f'<text x="{left + pw - bw / 2:.1f}" y="{top + ph + 12}" text-anchor="middle">&gt;</text>')
    parts.append(f'<text x="{left + pw / 2:.1f}" y="{height - 2}" text-anchor="middle">{esc(unit)}</text>')
    parts.append(f'<text x="{left - 4}" y="{top + 8}" text-anchor="end">{100 * fmax:.1f}%</text>')
    for value, text, c in marks:
        x = left + (value - edges[0]) / span * (pw - bw)
        parts.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + ph}" stroke="{esc(c)}" '
                     f'stroke-dasharray="4 3"/><text x="{x + 3:.1f}" y="{top + 10}" fill="{esc(c)}">{esc(text)}</text>')
    return _svg(width, height, "".join(parts), title)


def _bin_label(edges: np.ndarray, i: int, unit: str) -> str:
    if i == len(edges) - 1:
        return f">= {edges[-1]:g} {unit}"
    return f"{edges[i]:g}-{edges[i + 1]:g} {unit}"
