"""The report's figures, after the paper's: velocity, position, V2X DS residual r_c and V2I
IS residual |psi| of every vehicle over time, with the thresholds, every excursion (a band
along the top from its start to its end, a dotted line at its start, the first one per
vehicle labelled) and the earliest log evidence per attacked vehicle (dash-dot).

A second set of the same figures is drawn over the attack window (:func:`attack_window`),
one SVG per window, so the report needs no script to zoom.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
from markupsafe import Markup

from forensic.events import residual_units
from forensic.findings import thresholds_of
from forensic.trace_values import NS_PER_S
from reports.sources import Bundle
from reports.svg import Chart, Marker, Series, legend, line_style, render

#: Log axes start this far below the threshold (r_c is exactly 0 most of the time).
LOG_DECADES_BELOW = 3


#: The attack window starts this share of its length (at least ZOOM_MARGIN_S) before the
#: earliest flag or evidence and ends as far after the last flag or excursion end.
ZOOM_MARGIN = 0.15
ZOOM_MARGIN_S = 1.0
#: No zoomed set when the window covers more than this share of the log.
ZOOM_MAX_SHARE = 0.7


@dataclass
class Figure:
    """One chart of the report: its key (the anchor ``fig-KEY``), title, inline SVG, caption."""

    key: str
    title: str
    svg: Markup
    caption: str
    zoom: bool = False


def color(i: int) -> str:
    """The line colour of vehicle ``i`` (unique together with its dash, :func:`line_style`)."""
    return line_style(i)[0]


def attack_window(incidents: dict[str, Any], duration_s: float) -> tuple[float, float] | None:
    """``(start_s, end_s)`` around the start of every flag, excursion (from when it began to
    rise) and log evidence of the attacked vehicles, with a margin; None when nothing was
    flagged or the window would cover most of the log."""
    attacked = set(incidents["summary"]["attacked_vehicles"])
    times: list[float] = []
    for v in incidents["vehicles"]:
        if v["index"] not in attacked:
            continue
        for e in v["events"]:
            if e["category"] in ("detection", "isolation", "corroboration"):
                times.append(float(e["t_s"]))
                if e["category"] != "corroboration":
                    began = (e.get("evidence") or {}).get("excursion_began_s")
                    if began is not None:
                        times.append(float(began))
    if not times or duration_s <= 0:
        return None
    a, b = min(times), max(times)
    margin = max(ZOOM_MARGIN * (b - a), ZOOM_MARGIN_S)
    a, b = max(0.0, a - margin), min(duration_s, b + margin)
    if b - a > ZOOM_MAX_SHARE * duration_s or b <= a:
        return None
    return round(a, 3), round(b, 3)


def _excursion_markers(incidents: dict[str, Any], kinds: tuple[str, str]) -> list[Marker]:
    """A band per excursion (``kinds``: first, later), the first per vehicle labelled."""
    out = []
    for v in incidents["vehicles"]:
        for e in v["events"]:
            if e["kind"] in kinds:
                end = e.get("end_s")
                label = f"{v['index']}: {e['t_s']:.2f} s" if e["kind"] == kinds[0] else ""
                out.append(Marker(float(e["t_s"]), label, color(v["index"]), end=end, style="excursion"))
    return out


def _evidence_markers(incidents: dict[str, Any]) -> list[Marker]:
    """The earliest log evidence (corroboration event) of each attacked vehicle."""
    attacked = set(incidents["summary"]["attacked_vehicles"])
    out = []
    for v in incidents["vehicles"]:
        evid = [e["t_s"] for e in v["events"] if e["category"] == "corroboration"]
        if v["index"] in attacked and evid:
            out.append(Marker(float(min(evid)), f"{v['index']}: log {min(evid):.2f} s", color(v["index"]),
                              style="evidence"))
    return out


def _flag_markers(incidents: dict[str, Any]) -> list[Marker]:
    return [Marker(v["detected_s"], f"{v['index']}: {v['detected_s']:.2f} s", color(v["index"]))
            for v in incidents["vehicles"] if v["detected_s"] is not None]


def _series(frame: pl.DataFrame, value: pl.Expr, t0: int, attacked: set[int],
            ids: list[str], x_range: tuple[float, float] | None = None) -> list[Series]:
    """One line per vehicle; with ``x_range``, only the samples in it (and 2 % around it), so a
    zoomed chart keeps its full resolution."""
    out = []
    data = frame.select("vehicle", ((pl.col("t_ns") - t0) / NS_PER_S).alias("t"), value.alias("y"))
    if x_range is not None:
        pad = 0.02 * (x_range[1] - x_range[0])
        data = data.filter(pl.col("t").is_between(x_range[0] - pad, x_range[1] + pad))
    for part in data.partition_by("vehicle", maintain_order=True):
        i = int(part["vehicle"][0])
        strong = i in attacked
        label = f"{i} {ids[i]}" if i < len(ids) else str(i)
        col, dash = line_style(i)
        out.append(Series(label, part["t"].to_numpy(), part["y"].fill_null(np.nan).to_numpy().astype(float),
                          col, 2.0 if strong else 1.0, 1.0 if strong else 0.7, dash))
    return sorted(out, key=lambda s: (s.width, s.label))


def figures(bundle: Bundle, incidents: dict[str, Any]) -> tuple[list[Figure], Markup]:
    """The four figures (those whose data is available), then the same over the attack
    window (keys ``KEY-zoom``), and the vehicle legend."""
    duration = float(bundle.findings["trace"].get("duration_s") or 1.0)
    out = _figure_set(bundle, incidents, (0.0, duration), False)
    window = attack_window(incidents, duration)
    if window is not None:
        out += _figure_set(bundle, incidents, window, True)
    ids = [str(v) for v in bundle.findings["trace"].get("vehicle_ids") or []]
    attacked = set(incidents["summary"]["attacked_vehicles"])
    items = [(f"{i} {ids[i]}", color(i), i in attacked, line_style(i)[1]) for i in range(len(ids))]
    return out, legend(items)


def _figure_set(bundle: Bundle, incidents: dict[str, Any], x_range: tuple[float, float],
                zoom: bool) -> list[Figure]:
    fnd = bundle.findings
    t0 = int(fnd["trace"]["t0_ns"])
    ids = [str(v) for v in fnd["trace"].get("vehicle_ids") or []]
    attacked = set(incidents["summary"]["attacked_vehicles"])
    j_ds, j_is = thresholds_of(fnd)
    rc_unit, psi_unit = residual_units(fnd)
    rc_axis = f"r_c,{rc_unit}" if rc_unit else "r_c / threshold"
    psi_axis = f"|psi|,{psi_unit}" if psi_unit else "|psi| / threshold"
    suffix = f" ({x_range[0]:.2f} s to {x_range[1]:.2f} s)" if zoom else ""
    key = "-zoom" if zoom else ""
    where = (f" Attack window {x_range[0]:.2f} s to {x_range[1]:.2f} s: from the first to the last start of "
             "a flag, excursion or log evidence on an attacked vehicle, with a margin." if zoom else "")
    evidence = _evidence_markers(incidents)
    flags = _flag_markers(incidents)
    marks = " Dotted: first V2X flag per vehicle; dash-dot: earliest log evidence." if flags or evidence else ""
    out: list[Figure] = []
    if bundle.trace is not None:
        frame = bundle.trace.frame.sort(["vehicle", "t_ns"])
        out.append(Figure("velocity" + key, "Velocity", render(Chart(
            "Velocity of the vehicles" + suffix, "speed_mps, m/s",
            _series(frame, pl.col("speed_mps"), t0, attacked, ids, x_range), markers=flags + evidence,
            x_range=x_range)), "Recorded speed of every vehicle (trace column speed_mps)." + marks + where, zoom))
        out.append(Figure("position" + key, "Position", render(Chart(
            "Position of the vehicles" + suffix, "pos_m, m", _series(frame, pl.col("pos_m"), t0, attacked, ids, x_range),
            markers=flags + evidence, x_range=x_range)),
            "Recorded position of the front bumper along the road (trace column pos_m)." + marks + where, zoom))
    if bundle.residuals is not None:
        res = bundle.residuals.sort(["vehicle", "t_ns"])
        det = _excursion_markers(incidents, ("v2x_detection", "v2x_excursion")) + evidence
        iso = _excursion_markers(incidents, ("v2i_isolation", "v2i_excursion")) + evidence
        out.append(Figure("r_c" + key, "V2X DS residual", render(Chart(
            "V2X DS residual r_c per vehicle (log scale)" + suffix, rc_axis,
            _series(res, pl.col("r_c"), t0, attacked, ids, x_range), hlines=[(j_ds, f"J_DS = {j_ds:g}")],
            markers=det, log_y=True, y_floor=j_ds / 10 ** LOG_DECADES_BELOW, x_range=x_range)),
            f"r_c of every follower; dashed: the threshold J_DS = {j_ds:g}; bands along the top: every "
            "excursion over J_DS, from its start to its end, in the vehicle's colour (dotted line at its "
            "start, the first labelled); dash-dot: earliest log evidence. "
            f"Values below {j_ds / 10 ** LOG_DECADES_BELOW:g} are drawn at the bottom." + where, zoom))
        out.append(Figure("psi" + key, "V2I IS residual", render(Chart(
            "V2I IS residual |psi| per vehicle (log scale)" + suffix, psi_axis,
            _series(res, pl.col("psi_m").abs(), t0, attacked, ids, x_range), hlines=[(j_is, f"J_IS = {j_is:g}")],
            markers=iso, log_y=True, y_floor=j_is / 10 ** LOG_DECADES_BELOW, x_range=x_range)),
            f"|psi| of every follower while its isolator runs (from its V2X flag on); dashed: J_IS = {j_is:g}; "
            "bands along the top: every excursion over J_IS (dotted line at its start, the first labelled); "
            "dash-dot: earliest log evidence." + where, zoom))
    return out
