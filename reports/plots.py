"""The report's figures, after the paper's: velocity, position, V2X DS residual r_c and V2I
IS residual |psi| of every vehicle over time, with the thresholds and flag times.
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
from reports.svg import PALETTE, Chart, Marker, Series, legend, render

#: Log axes start this far below the threshold (r_c is exactly 0 most of the time).
LOG_DECADES_BELOW = 3


@dataclass
class Figure:
    """One chart of the report: its title, the inline SVG and a caption."""

    key: str
    title: str
    svg: Markup
    caption: str


def color(i: int) -> str:
    """The line colour of vehicle ``i``."""
    return PALETTE[i % len(PALETTE)]


def _series(frame: pl.DataFrame, value: pl.Expr, t0: int, attacked: set[int],
            ids: list[str]) -> list[Series]:
    out = []
    data = frame.select("vehicle", ((pl.col("t_ns") - t0) / NS_PER_S).alias("t"), value.alias("y"))
    for part in data.partition_by("vehicle", maintain_order=True):
        i = int(part["vehicle"][0])
        strong = i in attacked
        label = f"{i} {ids[i]}" if i < len(ids) else str(i)
        out.append(Series(label, part["t"].to_numpy(), part["y"].fill_null(np.nan).to_numpy().astype(float),
                          color(i), 2.0 if strong else 1.0, 1.0 if strong else 0.7))
    return sorted(out, key=lambda s: (s.width, s.label))


def figures(bundle: Bundle, incidents: dict[str, Any]) -> tuple[list[Figure], Markup]:
    """The four figures (those whose data is available) and the vehicle legend."""
    fnd = bundle.findings
    t0 = int(fnd["trace"]["t0_ns"])
    ids = [str(v) for v in fnd["trace"].get("vehicle_ids") or []]
    summary = incidents["summary"]
    attacked = set(summary["attacked_vehicles"])
    x_range = (0.0, float(fnd["trace"].get("duration_s") or 1.0))
    j_ds, j_is = thresholds_of(fnd)
    rc_unit, psi_unit = residual_units(fnd)
    rc_axis = f"r_c,{rc_unit}" if rc_unit else "r_c / threshold"
    psi_axis = f"|psi|,{psi_unit}" if psi_unit else "|psi| / threshold"
    out: list[Figure] = []
    if bundle.trace is not None:
        frame = bundle.trace.frame.sort(["vehicle", "t_ns"])
        out.append(Figure("velocity", "Velocity", render(Chart(
            "Velocity of the vehicles", "speed_mps, m/s", _series(frame, pl.col("speed_mps"), t0, attacked, ids),
            x_range=x_range)), "Recorded speed of every vehicle (trace column speed_mps)."))
        out.append(Figure("position", "Position", render(Chart(
            "Position of the vehicles", "pos_m, m", _series(frame, pl.col("pos_m"), t0, attacked, ids),
            x_range=x_range)), "Recorded position of the front bumper along the road (trace column pos_m)."))
    if bundle.residuals is not None:
        res = bundle.residuals.sort(["vehicle", "t_ns"])
        det = [Marker(v["detected_s"], f"{v['index']}: {v['detected_s']:.2f} s", color(v["index"]))
               for v in incidents["vehicles"] if v["detected_s"] is not None]
        iso = [Marker(v["isolated_s"], f"{v['index']}: {v['isolated_s']:.2f} s", color(v["index"]))
               for v in incidents["vehicles"] if v["isolated_s"] is not None]
        out.append(Figure("r_c", "V2X DS residual", render(Chart(
            "V2X DS residual r_c per vehicle (log scale)", rc_axis,
            _series(res, pl.col("r_c"), t0, attacked, ids), hlines=[(j_ds, f"J_DS = {j_ds:g}")],
            markers=det, log_y=True, y_floor=j_ds / 10 ** LOG_DECADES_BELOW, x_range=x_range)),
            f"r_c of every follower; dashed: the threshold J_DS = {j_ds:g}; dotted: V2X flag times. "
            f"Values below {j_ds / 10 ** LOG_DECADES_BELOW:g} are drawn at the bottom."))
        out.append(Figure("psi", "V2I IS residual", render(Chart(
            "V2I IS residual |psi| per vehicle (log scale)", psi_axis,
            _series(res, pl.col("psi_m").abs(), t0, attacked, ids), hlines=[(j_is, f"J_IS = {j_is:g}")],
            markers=iso, log_y=True, y_floor=j_is / 10 ** LOG_DECADES_BELOW, x_range=x_range)),
            f"|psi| of every follower while its isolator runs (from its V2X flag on); dashed: J_IS = {j_is:g}; "
            "dotted: V2I flag times."))
    items = [(f"{i} {ids[i]}" if i < len(ids) else str(i), color(i), i in attacked) for i in range(len(ids))]
    return out, legend(items)
