"""The evaluation as one self-contained HTML page: metrics table, ROC curves and the
detection-delay histogram (the paper's Fig. "stat"), as inline SVG.

jinja2 with autoescape on; no script, no external resource; a Content-Security-Policy of
``default-src 'none'`` (inline styles only) so that nothing in the page can load anything.
The plots are drawn by :mod:`reports.svg`, the same code as the incident report's; every
string reaches the page escaped (the template autoescapes, the SVG code escapes its text).
"""

from __future__ import annotations

from typing import Any

import jinja2
import numpy as np

from reports.svg import PALETTE, Bar, Chart, Dot, Marker, Series, legend, render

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
figure { margin: 0.5em 0; }
svg { background: #fff; max-width: 100%; height: auto; }
.small { color: #555; font-size: 0.9em; }
</style>
</head>
<body>
<h1>Attack campaign: {{ doc.runs.total }} runs ({{ doc.runs.attacked }} attacked, {{ doc.runs.nominal }} nominal)</h1>
<p class="small">forensic {{ doc.tool_version }}; {{ doc.setup.n_vehicles }}-vehicle platoons,
{{ doc.setup.duration_s }} s at {{ doc.setup.rate_hz }} Hz, seed {{ doc.setup.seed }};
thresholds: {{ doc.thresholds_source }}.{% if impairments %} Recording impairments: {{ impairments }}.{% endif %}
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
{% for plot in plots %}<figure>{{ plot }}</figure>
{% endfor %}
<h2>By attack class</h2>
<table>
<tr><th>class</th><th>runs</th>{% for d in names %}<th>{{ d }}: P_D</th><th>mean delay s</th><th>isolation acc.</th>{% endfor %}</tr>
{% for c in classes %}
<tr><td>{{ c.label }}</td><td>{{ c.runs }}</td>{% for cell in c.cells %}<td>{{ cell.pd }}</td><td>{{ cell.delay }}</td><td>{{ cell.iso }}</td>{% endfor %}</tr>
{% endfor %}
</table>
{% if grades %}
<h2>By impairment grade</h2>
<p class="small">The same seeded runs under each grade of recording impairments (docs/trace-format.md, "Impairments").</p>
<table>
<tr><th>grade</th><th>detector</th><th>P detection</th><th>P false alarm (runs)</th><th>P false alarm (vehicles)</th>
<th>false flags, unattacked</th><th>isolation accuracy</th><th>delay mean s</th><th>AUC</th></tr>
{% for g in grades %}
<tr><td>{{ g.label }}</td><td>{{ g.name }}</td><td>{{ g.pd }}</td><td>{{ g.pfa_runs }}</td><td>{{ g.pfa_veh }}</td>
<td>{{ g.ff }}</td><td>{{ g.iso }}</td><td>{{ g.mean }}</td><td>{{ g.auc }}</td></tr>
{% endfor %}
</table>
{% endif %}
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


def _color(j: int) -> str:
    return PALETTE[j % len(PALETTE)]


def _curve(label: str, pts: list[tuple[float, float]], color: str, dash: str = "") -> Series:
    xy = np.asarray(pts, dtype=float).reshape(-1, 2)
    return Series(label, xy[:, 0], xy[:, 1], color, width=1.8, dash=dash)


def _roc_chart(doc: dict[str, Any], names: list[str]) -> Chart:
    chart = Chart("ROC: detection (sweep of the threshold)", "detection probability", x_range=(0.0, 1.0),
                  y_range=(0.0, 1.0), width=560, height=380, x_label="false-alarm probability (nominal runs)")
    for j, name in enumerate(names):
        d = doc["detectors"][name]
        roc = d["roc"]
        pts = sorted({(p, q) for p, q in zip(roc["pfa"], roc["pd"], strict=True) if p is not None and q is not None})
        chart.series.append(_curve(name, [(0.0, 0.0), *pts, (1.0, 1.0)], _color(j)))
        op = (d["false_alarm_probability_runs"]["p"], d["detection_probability"]["p"])
        if None not in op:
            chart.dots.append(Dot(float(op[0]), float(op[1]), _color(j), f"{name}: operating threshold"))
    return chart


def _iso_chart(doc: dict[str, Any], names: list[str]) -> Chart:
    chart = Chart("ROC: V2I isolation (sweep of J_IS)", "isolation rate (detected, V2I-attacked)",
                  x_range=(0.0, 1.0), y_range=(0.0, 1.0), width=560, height=380,
                  x_label="false isolation rate (detected, not V2I-attacked)")
    for j, name in enumerate(names):
        roc = doc["detectors"][name].get("roc_isolation")
        if roc:
            pts = sorted({(p, q) for p, q in zip(roc["fpr"], roc["tpr"], strict=True)
                          if p is not None and q is not None})
            chart.series.append(_curve(name, [(0.0, 0.0), *pts, (1.0, 1.0)], _color(j)))
    return chart


def _sweep_chart(doc: dict[str, Any], names: list[str]) -> Chart:
    """P_D (solid) and P_FA (dashed) against log10 J_DS, for the observer variants."""
    chart = Chart("Sweep of J_DS: P_D (solid), P_FA nominal runs (dashed)", "probability", x_range=(-3.0, 3.0),
                  y_range=(0.0, 1.0), width=560, height=380, x_label="log10 J_DS (m^2)")
    for j, name in enumerate(names):
        d = doc["detectors"][name]
        if d.get("kind") != "observer":
            continue
        roc = d["roc"]
        for key, dash in (("pd", ""), ("pfa", "5 4")):
            pts = [(float(np.log10(t)), p) for t, p in zip(roc["thresholds"], roc[key], strict=True) if p is not None]
            chart.series.append(_curve(f"{name} {key}", pts, _color(j), dash))
        if d["operating_threshold"]:
            chart.markers.append(Marker(float(np.log10(d["operating_threshold"])), f"{name} J_DS", _color(j)))
    return chart


def _delay_chart(doc: dict[str, Any], names: list[str]) -> Chart:
    hists = [doc["detectors"][n]["delay_histogram"] for n in names]
    edges = np.asarray(hists[0]["edges_s"], dtype=float)
    # Trim the empty tail (keep at least 10 bins).
    last = max([int(np.max(np.nonzero(h["counts"])[0])) if any(h["counts"]) else 0 for h in hists] + [9])
    edges = edges[: last + 2]
    counts = [h["counts"][: last + 1] for h in hists]
    top = max([max(c) for c in counts] + [1])
    chart = Chart("Detection delay at the operating threshold", "attacked runs",
                  x_range=(float(edges[0]), float(edges[-1])), y_range=(0.0, float(np.ceil(top / 10.0) * 10)),
                  width=560, height=380, x_label="delay from attack start, s")
    k = len(names)
    for j, c in enumerate(counts):
        for e0, e1, n in zip(edges[:-1], edges[1:], c, strict=True):
            if n:
                chart.bars.append(Bar(float(e0 + (e1 - e0) * j / k), float(e0 + (e1 - e0) * (j + 1) / k), float(n),
                                      _color(j)))
    return chart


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
    plots = [render(c) for c in (_roc_chart(doc, names), _sweep_chart(doc, names), _iso_chart(doc, names),
                                 _delay_chart(doc, names))]
    plots.append(legend([(name, _color(j), False) for j, name in enumerate(names)], width=560))
    grades = []
    for g in doc.get("impairment_grades", []):
        for name in names:
            d = g["detectors"][name]
            grades.append({
                "label": g["label"], "name": name, "pd": _rate(d["detection_probability"]),
                "pfa_runs": _rate(d["false_alarm_probability_runs"]),
                "pfa_veh": _rate(d["false_alarm_probability_vehicles"]),
                "ff": _rate(d["false_flags_unattacked_vehicles"]), "iso": _rate(d.get("isolation_accuracy_vehicles")),
                "mean": _fmt(d["delay"]["mean_s"], 2), "auc": _fmt(d["auc"]),
            })
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    return env.from_string(_TEMPLATE).render(doc=doc, rows=rows, plots=plots, names=names, classes=classes,
                                             grades=grades,
                                             impairments=(doc["setup"].get("impairments") or {}).get("label"))
