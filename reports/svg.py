"""Small, deterministic SVG line charts for the HTML report (no JavaScript, no libraries).

Every text that could come from a log is escaped here (the SVG is inserted into the page
as markup). Series are reduced for drawing: a min/max per pixel column keeps every peak,
then Ramer-Douglas-Peucker drops points that move the line by less than a fraction of a
pixel, so a 60 s paper scenario draws in a few tens of kB and a 20 min drive in a few
hundred.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from markupsafe import Markup, escape

#: Line colours: Okabe-Ito's first five and black, then colours chosen greedily for the
#: largest smallest CIELAB distance (L* 25..72, readable on white); every pair differs by
#: at least 33 (CIE76 delta E; about 2.3 is a just noticeable difference).
PALETTE = ("#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#000000", "#0000ff", "#00cc00",
           "#ff00dd", "#552299", "#ff0066", "#555500", "#771122", "#ccaa88", "#99bb33", "#cc88ff",
           "#66bbcc", "#005555", "#aa44ff", "#553366", "#ff0022", "#0077ff", "#bb1188", "#ff8877")
#: Dash patterns, one per round of the palette (vehicle ``i`` gets colour ``i % 24`` and
#: dash ``i // 24``): no two of the first 24 * 4 vehicles share a line style.
DASHES = ("", "7 3", "2 2", "9 3 2 3")


def line_style(i: int) -> tuple[str, str]:
    """``(colour, dash pattern)`` of vehicle ``i``; unique for ``i < 96``."""
    return PALETTE[i % len(PALETTE)], DASHES[(i // len(PALETTE)) % len(DASHES)]


@dataclass
class Series:
    """One line: x and y arrays of the same length (NaN breaks the line).

    Attributes:
        label: legend text (escaped when drawn).
        x: (K,) x values, e.g. time in s.
        y: (K,) y values in the chart's unit.
        color: stroke colour.
        width: stroke width in px.
        opacity: stroke opacity 0..1.
    """

    label: str
    x: np.ndarray
    y: np.ndarray
    color: str
    width: float = 1.2
    opacity: float = 1.0
    dash: str = ""


@dataclass
class Marker:
    """A vertical marker at ``x`` (a flag time), with a short label (empty: no label).

    Attributes:
        end: with ``style`` ``excursion``, where the excursion ended (None: still going at
            the end of the chart); drawn as a band along the top of the plot.
        style: ``flag`` (dotted), ``excursion`` (dotted, with a band to ``end``) or
            ``evidence`` (dash-dot: the earliest log evidence).
    """

    x: float
    label: str
    color: str
    end: float | None = None
    style: str = "flag"


@dataclass
class Dot:
    """A point (an operating point) at ``(x, y)``."""

    x: float
    y: float
    color: str
    label: str = ""


@dataclass
class Bar:
    """A histogram bar from ``x0`` to ``x1``, height ``y`` (from 0)."""

    x0: float
    x1: float
    y: float
    color: str


@dataclass
class Chart:
    """A line chart.

    Attributes:
        title: drawn at the top left.
        y_label: the quantity and unit.
        series: the lines.
        hlines: horizontal reference lines ``(y, label)`` (thresholds), dashed.
        markers: vertical markers (flag times).
        log_y: logarithmic y axis; values below ``y_floor`` are drawn at the floor.
        y_floor: lower end of a log axis (required when ``log_y``).
        x_range: ``(x0, x1)``; default from the data.
        width, height: size in px.
        x_label: the quantity and unit of the x axis.
        y_range: ``(y0, y1)`` of a linear axis; default from the data.
        dots: points drawn over the lines (operating points).
        bars: histogram bars drawn under the lines.
    """

    title: str
    y_label: str
    series: list[Series] = field(default_factory=list)
    hlines: list[tuple[float, str]] = field(default_factory=list)
    markers: list[Marker] = field(default_factory=list)
    log_y: bool = False
    y_floor: float | None = None
    x_range: tuple[float, float] | None = None
    width: int = 960
    height: int = 250
    x_label: str = "time, s"
    y_range: tuple[float, float] | None = None
    dots: list[Dot] = field(default_factory=list)
    bars: list[Bar] = field(default_factory=list)


LEFT, RIGHT, TOP, BOTTOM = 64, 86, 26, 34


def nice_ticks(lo: float, hi: float, target: int = 6) -> list[float]:
    """Round tick values (1, 2, 5 x 10^k steps) covering ``[lo, hi]``."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(target, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    v = first
    while v <= hi + step * 1e-9:
        ticks.append(round(v, 12))
        v += step
    return ticks


def fmt_tick(v: float) -> str:
    """A tick label: ``0.25``, ``100``, ``1e-3``."""
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 1e5 or a < 1e-2:
        m, e = f"{v:.0e}".split("e")
        return f"{m}e{int(e)}"
    return f"{v:.10g}" if a >= 1 else f"{v:.3g}"


def rdp(x: np.ndarray, y: np.ndarray, eps: float) -> np.ndarray:
    """Indices kept by Ramer-Douglas-Peucker with tolerance ``eps`` (same units as x, y)."""
    n = x.size
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        dx, dy = x[b] - x[a], y[b] - y[a]
        seg = math.hypot(dx, dy)
        xs, ys = x[a + 1:b] - x[a], y[a + 1:b] - y[a]
        d = np.abs(dx * ys - dy * xs) / seg if seg > 0 else np.hypot(xs, ys)
        j = int(np.argmax(d))
        if d[j] > eps:
            m = a + 1 + j
            keep[m] = True
            stack.append((a, m))
            stack.append((m, b))
    return np.nonzero(keep)[0]


def minmax_buckets(px: np.ndarray, py: np.ndarray, buckets: int) -> np.ndarray:
    """Indices of the first, lowest, highest and last point of each x bucket (in order)."""
    if px.size <= 4 * buckets:
        return np.arange(px.size)
    lo, hi = float(px[0]), float(px[-1])
    b = np.minimum(((px - lo) / max(hi - lo, 1e-12) * buckets).astype(np.int64), buckets - 1)
    starts = np.concatenate([[0], np.nonzero(np.diff(b))[0] + 1])
    ends = np.concatenate([starts[1:], [px.size]])
    idx: list[int] = []
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        seg = py[s:e]
        idx.extend(sorted({s, s + int(np.argmin(seg)), s + int(np.argmax(seg)), e - 1}))
    return np.asarray(idx)


def path_data(px: np.ndarray, py: np.ndarray, eps: float = 0.35) -> str:
    """SVG path ``d`` for pixel coordinates; NaN in ``py`` breaks the line."""
    ok = np.isfinite(py) & np.isfinite(px)
    parts = []
    edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    for s, e in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True):
        sx, sy = px[s:e], py[s:e]
        keep = minmax_buckets(sx, sy, 480)
        sx, sy = sx[keep], sy[keep]
        keep = rdp(sx, sy, eps)
        pts = [f"{sx[k]:.1f} {sy[k]:.1f}" for k in keep]
        if len(pts) == 1:
            pts.append(f"{sx[keep[0]] + 0.5:.1f} {sy[keep[0]]:.1f}")
        parts.append("M" + "L".join(pts))
    return "".join(parts)


class _Scale:
    def __init__(self, chart: Chart, x0: float, x1: float, y0: float, y1: float):
        self.c = chart
        self.x0, self.x1, self.y0, self.y1 = x0, x1, y0, y1
        self.pw = chart.width - LEFT - RIGHT
        self.ph = chart.height - TOP - BOTTOM

    def fy(self, y: np.ndarray | float) -> np.ndarray:
        v = np.asarray(y, dtype=float)
        if self.c.log_y:
            v = np.log10(np.maximum(v, self.c.y_floor or 1e-12))
        return TOP + self.ph * (1.0 - (v - self.y0) / (self.y1 - self.y0))

    def fx(self, x: np.ndarray | float) -> np.ndarray:
        return LEFT + self.pw * (np.asarray(x, dtype=float) - self.x0) / (self.x1 - self.x0)


def _ranges(chart: Chart) -> tuple[float, float, float, float]:
    xs = [s.x[np.isfinite(s.y)] for s in chart.series if np.isfinite(s.y).any()]
    ys = [s.y[np.isfinite(s.y)] for s in chart.series if np.isfinite(s.y).any()]
    if chart.x_range is not None:
        x0, x1 = chart.x_range
    elif xs:
        x0, x1 = float(min(x.min() for x in xs)), float(max(x.max() for x in xs))
    else:
        x0, x1 = 0.0, 1.0
    if x1 <= x0:
        x1 = x0 + 1.0
    refs = [h for h, _ in chart.hlines]
    if chart.y_range is not None and not chart.log_y:
        return x0, x1, float(chart.y_range[0]), float(chart.y_range[1])
    if chart.log_y:
        floor = float(chart.y_floor or 1e-3)
        top = max([float(y.max()) for y in ys] + refs + [floor * 10])
        return x0, x1, math.log10(floor), math.log10(top) + 0.15
    lo = min([float(y.min()) for y in ys] + refs) if ys or refs else 0.0
    hi = max([float(y.max()) for y in ys] + refs) if ys or refs else 1.0
    pad = (hi - lo) * 0.05 or 1.0
    return x0, x1, lo - pad, hi + pad


def render(chart: Chart) -> Markup:
    """The chart as an inline ``<svg>`` element (escaped, deterministic)."""
    x0, x1, y0, y1 = _ranges(chart)
    sc = _Scale(chart, x0, x1, y0, y1)
    w, h = chart.width, chart.height
    out = [f'<svg viewBox="0 0 {w} {h}" width="{w}" height="{h}" '
           f'role="img" aria-label="{escape(chart.title)}" class="chart">',
           f"<title>{escape(chart.title)}</title>",
           f'<rect x="{LEFT}" y="{TOP}" width="{sc.pw}" height="{sc.ph}" fill="#ffffff" stroke="#999999"/>']
    out += _grid(chart, sc)
    out.append(f'<clipPath id="{_clip_id(chart)}"><rect x="{LEFT}" y="{TOP}" width="{sc.pw}" '
               f'height="{sc.ph}"/></clipPath>')
    out.append(f'<g clip-path="url(#{_clip_id(chart)})">')
    for b in chart.bars:
        bx0, bx1 = float(sc.fx(b.x0)), float(sc.fx(b.x1))
        by, base = float(sc.fy(b.y)), float(sc.fy(0.0))
        out.append(f'<rect x="{bx0:.1f}" y="{by:.1f}" width="{max(bx1 - bx0, 0.5):.1f}" '
                   f'height="{max(base - by, 0.0):.1f}" fill="{escape(b.color)}" fill-opacity="0.75"/>')
    for s in chart.series:
        d = path_data(sc.fx(s.x), sc.fy(s.y))
        if d:
            op = "" if s.opacity >= 1 else f' stroke-opacity="{s.opacity:.2f}"'
            dash = f' stroke-dasharray="{escape(s.dash)}"' if s.dash else ""
            out.append(f'<path d="{d}" fill="none" stroke="{escape(s.color)}" stroke-width="{s.width:.1f}"'
                       f'{op}{dash} stroke-linejoin="round"><title>{escape(s.label)}</title></path>')
    for dot in chart.dots:
        out.append(f'<circle cx="{float(sc.fx(dot.x)):.1f}" cy="{float(sc.fy(dot.y)):.1f}" r="4" '
                   f'fill="{escape(dot.color)}"><title>{escape(dot.label)}</title></circle>')
    for yv, _label in chart.hlines:
        py = float(sc.fy(yv))
        out.append(f'<line x1="{LEFT}" x2="{LEFT + sc.pw}" y1="{py:.1f}" y2="{py:.1f}" stroke="#c00000" '
                   f'stroke-width="1.2" stroke-dasharray="6 4"/>')
    out += _markers(chart, sc)
    out.append("</g>")
    for yv, label in chart.hlines:
        py = float(sc.fy(yv))
        out.append(f'<text x="{LEFT + sc.pw + 4}" y="{py + 3.5:.1f}" font-size="11" fill="#c00000">'
                   f"{escape(label)}</text>")
    out.append(f'<text x="{LEFT}" y="{TOP - 8}" font-size="13" font-weight="bold" fill="#222222">'
               f"{escape(chart.title)}</text>")
    out.append(f'<text x="{LEFT + sc.pw / 2:.1f}" y="{h - 4}" font-size="11" text-anchor="middle" '
               f'fill="#444444">{escape(chart.x_label)}</text>')
    out.append(f'<text transform="translate(13 {TOP + sc.ph / 2:.1f}) rotate(-90)" font-size="11" '
               f'text-anchor="middle" fill="#444444">{escape(chart.y_label)}</text>')
    out.append("</svg>")
    return Markup("".join(out))


#: Stroke dash of each marker style.
_MARKER_DASH = {"flag": "2 3", "excursion": "2 3", "evidence": "8 3 2 3"}


def _markers(chart: Chart, sc: _Scale) -> list[str]:
    """Vertical markers, excursion bands along the top, and the labels (8 rows, staggered)."""
    out = []
    k = 0
    for m in sorted(chart.markers, key=lambda m: (m.x, m.style, m.label, m.color)):
        last = (m.end if m.end is not None else math.inf) if m.style == "excursion" else m.x
        if m.x > sc.x1 or last < sc.x0:
            continue  # outside the chart's window
        px = float(sc.fx(min(max(m.x, sc.x0), sc.x1)))
        col = escape(m.color)
        if m.style == "excursion":
            ex = float(sc.fx(min(m.end if m.end is not None else sc.x1, sc.x1)))
            out.append(f'<rect x="{px:.1f}" y="{TOP}" width="{max(ex - px, 1.0):.1f}" height="5" fill="{col}" '
                       f'fill-opacity="0.55"><title>{escape(m.label or "excursion")}</title></rect>')
        if sc.x0 <= m.x <= sc.x1:
            width = "1.4" if m.style == "evidence" else "1"
            out.append(f'<line x1="{px:.1f}" x2="{px:.1f}" y1="{TOP}" y2="{TOP + sc.ph}" stroke="{col}" '
                       f'stroke-width="{width}" stroke-dasharray="{_MARKER_DASH.get(m.style, "2 3")}"/>')
        if m.label:
            out.append(f'<text x="{px + 2:.1f}" y="{TOP + 16 + 11 * (k % 8)}" font-size="10" '
                       f'fill="{col}">{escape(m.label)}</text>')
            k += 1
    return out


def _clip_id(chart: Chart) -> str:
    return "clip-" + "".join(ch if ch.isalnum() else "-" for ch in chart.title.lower())[:40]


def _grid(chart: Chart, sc: _Scale) -> list[str]:
    out = []
    for xt in nice_ticks(sc.x0, sc.x1, 10):
        px = float(sc.fx(xt))
        out.append(f'<line x1="{px:.1f}" x2="{px:.1f}" y1="{TOP}" y2="{TOP + sc.ph}" stroke="#e6e6e6"/>')
        out.append(f'<text x="{px:.1f}" y="{TOP + sc.ph + 14}" font-size="10" text-anchor="middle" '
                   f'fill="#444444">{fmt_tick(xt)}</text>')
    if chart.log_y:
        yts = [10.0 ** e for e in range(math.ceil(sc.y0 - 1e-9), math.floor(sc.y1 + 1e-9) + 1)]
    else:
        yts = nice_ticks(sc.y0, sc.y1, 5)
    for yt in yts:
        py = float(sc.fy(yt))
        if not TOP - 0.5 <= py <= TOP + sc.ph + 0.5:
            continue
        out.append(f'<line x1="{LEFT}" x2="{LEFT + sc.pw}" y1="{py:.1f}" y2="{py:.1f}" stroke="#e6e6e6"/>')
        out.append(f'<text x="{LEFT - 4}" y="{py + 3.5:.1f}" font-size="10" text-anchor="end" '
                   f'fill="#444444">{fmt_tick(yt)}</text>')
    return out


def legend(items: list[tuple[str, str, bool]] | list[tuple[str, str, bool, str]], width: int = 960) -> Markup:
    """A legend strip: ``(label, colour, emphasised[, dash])`` per entry, wrapped in rows."""
    col_w, row_h = 150, 18
    per_row = max(1, (width - LEFT) // col_w)
    rows = max(1, math.ceil(len(items) / per_row))
    h = rows * row_h + 6
    out = [f'<svg viewBox="0 0 {width} {h}" width="{width}" height="{h}" '
           f'role="img" aria-label="legend" class="legend">']
    for k, item in enumerate(items):
        label, color, strong = str(item[0]), str(item[1]), bool(item[2])
        dash = f' stroke-dasharray="{escape(str(item[3]))}"' if len(item) > 3 and item[3] else ""
        x = LEFT + (k % per_row) * col_w
        y = 4 + (k // per_row) * row_h
        sw = 3 if strong else 1.5
        text = label if len(label) <= 20 else label[:19] + "\u2026"
        out.append(f'<line x1="{x}" x2="{x + 22}" y1="{y + 8}" y2="{y + 8}" stroke="{escape(color)}" '
                   f'stroke-width="{sw}"{dash}/>')
        weight = ' font-weight="bold"' if strong else ""
        out.append(f'<text x="{x + 27}" y="{y + 12}" font-size="11"{weight} fill="#222222">'
                   f"{escape(text)}<title>{escape(label)}</title></text>")
    out.append("</svg>")
    return Markup("".join(out))
