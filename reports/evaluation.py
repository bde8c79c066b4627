"""The evaluation as one self-contained HTML page: metrics table, ROC curves and the
detection-delay histogram (the paper's Fig. "stat"), as inline SVG.

jinja2 with autoescape on; no script, no external resource; a Content-Security-Policy of
``default-src 'none'`` (inline styles only) so that nothing in the page can load anything.
Geometry is computed here from numbers; every string reaches the page through the
autoescaping template.
"""

from __future__ import annotations

from typing import Any

import jinja2
import numpy as np

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")

_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; style-src 'unsafe-inline'">
<title>forensic evaluation: {{ doc.runs.total }} runs</title>
<style>
body { font-family: sans-serif; margin: 2em; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
svg { background: #fff; border: 1px solid #ddd; margin: 0.5em 1em 0.5em 0; }
.axis { stroke: #444; stroke-width: 1; }
.grid { stroke: #eee; stroke-width: 1; }
text { font-size: 11px; fill: #222; }
.small { color: #555; font-size: 0.9em; }
</style>
</head>
<body>
<h1>Attack campaign: {{ doc.runs.total }} runs ({{ doc.runs.attacked }} attacked, {{ doc.runs.nominal }} nominal)</h1>
<p class="small">forensic {{ doc.tool_version }}; {{ doc.setup.n_vehicles }}-vehicle platoons,
{{ doc.setup.duration_s }} s at {{ doc.setup.rate_hz }} Hz, seed {{ doc.setup.seed }};
thresholds: {{ doc.thresholds_source }}.
The paper reports {{ (doc.paper.detection_probability * 100) | round(0) | int }} % detection probability
at J_DS = {{ doc.paper.J_DS }} over {{ doc.paper.runs }} runs and detection within
{{ doc.paper.mean_delay_s_at_most }} s on average.</p>
<table>
<tr><th>detector</th><th>threshold</th><th>P detection</th><th>P false alarm (runs)</th>
<th>P false alarm (vehicles)</th><th>false flags, unattacked</th><th>isolation accuracy</th>
<th>delay mean s</th><th>median s</th><th>p90 s</th><th>AUC</th><th>P_D at P_FA 5 %</th></tr>
{% for row in rows %}
<tr><td><span style="color: {{ row.color }}">&#9632;</span> {{ row.name }}</td><td>{{ row.threshold }}</td>
<td>{{ row.pd }}</td><td>{{ row.pfa_runs }}</td><td>{{ row.pfa_veh }}</td><td>{{ row.ff }}</td>
<td>{{ row.iso }}</td><td>{{ row.mean }}</td><td>{{ row.median }}</td><td>{{ row.p90 }}</td>
<td>{{ row.auc }}</td><td>{{ row.pd5 }}</td></tr>
{% endfor %}
</table>
{% for plot in plots %}
<svg width="{{ plot.w }}" height="{{ plot.h }}" viewBox="0 0 {{ plot.w }} {{ plot.h }}" role="img">
<title>{{ plot.title }}</title>
<text x="{{ plot.w / 2 }}" y="16" text-anchor="middle">{{ plot.title }}</text>
{% for t in plot.xticks %}<line class="grid" x1="{{ t.p }}" y1="{{ plot.top }}" x2="{{ t.p }}" y2="{{ plot.bottom }}"/>
<text x="{{ t.p }}" y="{{ plot.bottom + 14 }}" text-anchor="middle">{{ t.label }}</text>{% endfor %}
{% for t in plot.yticks %}<line class="grid" x1="{{ plot.left }}" y1="{{ t.p }}" x2="{{ plot.right }}" y2="{{ t.p }}"/>
<text x="{{ plot.left - 4 }}" y="{{ t.p + 4 }}" text-anchor="end">{{ t.label }}</text>{% endfor %}
<line class="axis" x1="{{ plot.left }}" y1="{{ plot.bottom }}" x2="{{ plot.right }}" y2="{{ plot.bottom }}"/>
<line class="axis" x1="{{ plot.left }}" y1="{{ plot.top }}" x2="{{ plot.left }}" y2="{{ plot.bottom }}"/>
<text x="{{ (plot.left + plot.right) / 2 }}" y="{{ plot.h - 6 }}" text-anchor="middle">{{ plot.xlabel }}</text>
<text x="12" y="{{ (plot.top + plot.bottom) / 2 }}" text-anchor="middle" transform="rotate(-90 12 {{ (plot.top + plot.bottom) / 2 }})">{{ plot.ylabel }}</text>
{% for s in plot.series %}
{% if s.points %}<polyline fill="none" stroke="{{ s.color }}" stroke-width="1.8"{% if s.dash %} stroke-dasharray="{{ s.dash }}"{% endif %} points="{{ s.points }}"/>{% endif %}
{% for b in s.bars %}<rect x="{{ b.x }}" y="{{ b.y }}" width="{{ b.w }}" height="{{ b.h }}" fill="{{ s.color }}" fill-opacity="0.75"/>{% endfor %}
{% if s.marker %}<circle cx="{{ s.marker.x }}" cy="{{ s.marker.y }}" r="4" fill="{{ s.color }}"/>{% endif %}
{% endfor %}
{% if plot.legend %}{% for s in plot.series %}<rect x="{{ plot.right - 150 }}" y="{{ plot.top + 6 + 14 * loop.index0 }}" width="10" height="10" fill="{{ s.color }}"/>
<text x="{{ plot.right - 136 }}" y="{{ plot.top + 15 + 14 * loop.index0 }}">{{ s.name }}</text>{% endfor %}{% endif %}
</svg>
{% endfor %}
<h2>By attack class</h2>
<table>
<tr><th>class</th><th>runs</th>{% for d in names %}<th>{{ d }}: P_D</th><th>mean delay s</th><th>isolation acc.</th>{% endfor %}</tr>
{% for c in classes %}
<tr><td>{{ c.label }}</td><td>{{ c.runs }}</td>{% for cell in c.cells %}<td>{{ cell.pd }}</td><td>{{ cell.delay }}</td><td>{{ cell.iso }}</td>{% endfor %}</tr>
{% endfor %}
</table>
<p class="small">Definitions: {% for k, v in doc.definitions | dictsort %}<b>{{ k }}</b>: {{ v }}. {% endfor %}</p>
</body>
</html>
"""


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _rate(r: dict[str, Any] | None) -> str:
    if not r or r.get("p") is None:
        return "-"
    lo, hi = r["ci95"]
    return f"{r['p']:.3f} [{lo:.3f}, {hi:.3f}]"


class _Axes:
    """A linear (or log-x) plot box: data -> pixel coordinates."""

    def __init__(self, title: str, xlabel: str, ylabel: str, xlim: tuple[float, float],
                 ylim: tuple[float, float], w: int = 520, h: int = 380) -> None:
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.xlim, self.ylim = xlim, ylim
        self.w, self.h = w, h
        self.left, self.right, self.top, self.bottom = 56, w - 14, 28, h - 40

    def x(self, v: float) -> float:
        a, b = self.xlim
        return round(self.left + (v - a) / (b - a) * (self.right - self.left), 2)

    def y(self, v: float) -> float:
        a, b = self.ylim
        return round(self.bottom - (v - a) / (b - a) * (self.bottom - self.top), 2)

    def ticks(self, xs: list[float], ys: list[float], xfmt: str = "{:g}", yfmt: str = "{:g}") -> dict[str, Any]:
        return {"xticks": [{"p": self.x(v), "label": xfmt.format(v)} for v in xs],
                "yticks": [{"p": self.y(v), "label": yfmt.format(v)} for v in ys]}

    def frame(self) -> dict[str, Any]:
        return {"title": self.title, "xlabel": self.xlabel, "ylabel": self.ylabel, "w": self.w, "h": self.h,
                "left": self.left, "right": self.right, "top": self.top, "bottom": self.bottom}


def _roc_plot(doc: dict[str, Any], names: list[str]) -> dict[str, Any]:
    ax = _Axes("ROC: detection (sweep of the threshold)", "false-alarm probability (nominal runs)",
               "detection probability", (0.0, 1.0), (0.0, 1.0))
    series = []
    for j, name in enumerate(names):
        d = doc["detectors"][name]
        roc = d["roc"]
        pts = sorted({(p, q) for p, q in zip(roc["pfa"], roc["pd"], strict=True) if p is not None and q is not None})
        pts = [(0.0, 0.0), *pts, (1.0, 1.0)]
        op = (d["false_alarm_probability_runs"]["p"], d["detection_probability"]["p"])
        marker = {"x": ax.x(op[0]), "y": ax.y(op[1])} if None not in op else None
        series.append({"name": name, "color": PALETTE[j % len(PALETTE)], "bars": [], "marker": marker, "dash": "",
                       "points": " ".join(f"{ax.x(p)},{ax.y(q)}" for p, q in pts)})
    ticks = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    return {**ax.frame(), **ax.ticks(ticks, ticks), "series": series, "legend": True}


def _iso_plot(doc: dict[str, Any], names: list[str]) -> dict[str, Any]:
    ax = _Axes("ROC: V2I isolation (sweep of J_IS)", "false isolation rate (detected, not V2I-attacked)",
               "isolation rate (detected, V2I-attacked)", (0.0, 1.0), (0.0, 1.0))
    series = []
    for j, name in enumerate(names):
        roc = doc["detectors"][name].get("roc_isolation")
        if not roc:
            continue
        pts = sorted({(p, q) for p, q in zip(roc["fpr"], roc["tpr"], strict=True) if p is not None and q is not None})
        pts = [(0.0, 0.0), *pts, (1.0, 1.0)]
        series.append({"name": name, "color": PALETTE[j % len(PALETTE)], "bars": [], "marker": None, "dash": "",
                       "points": " ".join(f"{ax.x(p)},{ax.y(q)}" for p, q in pts)})
    ticks = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    return {**ax.frame(), **ax.ticks(ticks, ticks), "series": series, "legend": True}


def _sweep_plot(doc: dict[str, Any], names: list[str]) -> dict[str, Any]:
    """P_D (solid) and P_FA (dashed) against log10 J_DS, for the observer variants."""
    ax = _Axes("Sweep of J_DS: P_D (solid), P_FA nominal runs (dashed)", "log10 J_DS (m^2)",
               "probability", (-3.0, 3.0), (0.0, 1.0))
    series = []
    for j, name in enumerate(names):
        d = doc["detectors"][name]
        if d.get("kind") != "observer":
            continue
        roc = d["roc"]
        color = PALETTE[j % len(PALETTE)]
        for key, dash in (("pd", ""), ("pfa", "5,4")):
            pts = [(np.log10(t), p) for t, p in zip(roc["thresholds"], roc[key], strict=True) if p is not None]
            series.append({"name": f"{name} {key}", "color": color, "bars": [], "marker": None, "dash": dash,
                           "points": " ".join(f"{ax.x(a)},{ax.y(b)}" for a, b in pts)})
        op = d["operating_threshold"]
        if op:
            x = ax.x(float(np.log10(op)))
            series.append({"name": f"{name} J_DS", "color": color, "bars": [], "marker": None, "dash": "1,3",
                           "points": f"{x},{ax.y(0.0)} {x},{ax.y(1.0)}"})
    series = [s for s in series if not s["name"].endswith("J_DS")] + [s for s in series if s["name"].endswith("J_DS")]
    return {**ax.frame(), **ax.ticks([-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0], [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]),
            "series": series, "legend": False}


def _delay_plot(doc: dict[str, Any], names: list[str]) -> dict[str, Any]:
    hists = [doc["detectors"][n]["delay_histogram"] for n in names]
    edges = np.asarray(hists[0]["edges_s"], dtype=float)
    # Trim the empty tail (keep at least 10 bins).
    last = max([int(np.max(np.nonzero(h["counts"])[0])) if any(h["counts"]) else 0 for h in hists] + [9])
    edges = edges[: last + 2]
    hists = [{"counts": h["counts"][: last + 1]} for h in hists]
    top = max([max(h["counts"]) for h in hists] + [1])
    ymax = float(np.ceil(top / 10.0) * 10)
    ax = _Axes("Detection delay at the operating threshold", "delay from attack start, s",
               "attacked runs", (float(edges[0]), float(edges[-1])), (0.0, ymax), w=560)
    series = []
    k = len(names)
    for j, (name, h) in enumerate(zip(names, hists, strict=True)):
        bars = []
        for e0, e1, c in zip(edges[:-1], edges[1:], h["counts"], strict=True):
            if c == 0:
                continue
            x0 = ax.x(e0 + (e1 - e0) * j / k)
            x1 = ax.x(e0 + (e1 - e0) * (j + 1) / k)
            bars.append({"x": x0, "y": ax.y(c), "w": round(max(x1 - x0, 0.5), 2), "h": round(ax.y(0) - ax.y(c), 2)})
        series.append({"name": name, "color": PALETTE[j % len(PALETTE)], "bars": bars, "marker": None, "points": "", "dash": ""})
    step = max(1.0, float(np.ceil((edges[-1] - edges[0]) / 10.0)))
    xt = list(np.arange(edges[0], edges[-1] + 1e-9, step))
    yt = list(np.linspace(0.0, ymax, 6))
    return {**ax.frame(), **ax.ticks(xt, yt, "{:g}", "{:.0f}"), "series": series, "legend": True}


def render_html(doc: dict[str, Any]) -> str:
    """The HTML page of an evaluation document (:func:`forensic.evaluation.evaluate`)."""
    # Observer variants first, baselines last, each by name (a fixed order for the colours).
    names = sorted(doc["detectors"], key=lambda k: (doc["detectors"][k].get("kind") == "baseline", k))
    rows = []
    for j, name in enumerate(names):
        d = doc["detectors"][name]
        dl = d["delay"]
        rows.append({
            "name": name, "color": PALETTE[j % len(PALETTE)],
            "threshold": _fmt(d["operating_threshold"], 4),
            "pd": _rate(d["detection_probability"]), "pfa_runs": _rate(d["false_alarm_probability_runs"]),
            "pfa_veh": _rate(d["false_alarm_probability_vehicles"]),
            "ff": _rate(d["false_flags_unattacked_vehicles"]),
            "iso": _rate(d.get("isolation_accuracy_vehicles")),
            "mean": _fmt(dl["mean_s"], 2), "median": _fmt(dl["median_s"], 2), "p90": _fmt(dl["p90_s"], 2),
            "auc": _fmt(d["auc"]), "pd5": _fmt((d["pd_at_pfa"].get("0.05") or {}).get("pd")),
        })
    labels = sorted(next(iter(doc["detectors"].values()))["by_class"])
    classes = []
    for lab in labels:
        cells = []
        for name in names:
            c = doc["detectors"][name]["by_class"][lab]
            cells.append({"pd": _fmt(c["detection_probability"]), "delay": _fmt(c["mean_delay_s"], 2),
                          "iso": _fmt(c.get("isolation_accuracy_vehicles"))})
        classes.append({"label": lab, "runs": doc["runs"]["by_class"].get(lab, 0), "cells": cells})
    plots = [_roc_plot(doc, names), _sweep_plot(doc, names), _iso_plot(doc, names), _delay_plot(doc, names)]
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    return env.from_string(_TEMPLATE).render(doc=doc, rows=rows, plots=plots, names=names, classes=classes)
