"""The replay grid: the union of a trace's sample times merged vehicle by vehicle, or the
regular grid of vehicles on jittered clocks of one nominal period (:func:`data_grid`), the
modes recorded at each time, and where each vehicle's samples fall on the grid. Each step is
also a function of one vehicle's times, so that a streamed replay
(:mod:`forensic.replay_stream`) builds the same grid vehicle after vehicle.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl

from forensic.clock_fit import equal_steps, line_deviation, sample_numbers
from forensic.order_stats import median_in_place
from forensic.trace import Trace, vehicle_rows
from forensic.trace_values import NS_PER_S

#: Stamps jittered by up to this fraction of the nominal period are put on a regular grid.
JITTER_TOLERANCE = 0.25


def data_grid(trace: Trace) -> tuple[np.ndarray, dict[str, Any]]:
    """The replay grid: ``(t_ns (K,), choice)``.

    The union of all sample times, unless every vehicle samples at one nominal period ``P``
    with stamps jittered by at most ``JITTER_TOLERANCE * P`` while the union is denser than
    that period (each vehicle on its own jittered clock): then the regular grid
    ``t_first + k P``, which follows the data instead of multiplying its points; each
    message is taken at the grid point nearest its stamp (within ``P / 2``).
    """
    frame = trace.frame
    union = _union_of_times(frame)
    periods = [vehicle_period(np.sort(rows["t_ns"].to_numpy())) for _, rows in vehicle_rows(frame.select("vehicle", "t_ns"))]
    return grid_of(union, periods)


def vehicle_period(tv: np.ndarray) -> tuple[float, float] | None:
    """One vehicle's nominal period ``P`` (ns, the median step) and its stamps' largest
    deviation from the regular clock of that period, in periods; None for fewer than 3
    samples (or no positive period). ``tv`` sorted."""
    if tv.size < 3:
        return None
    if equal_steps(tv):  # on its line exactly (forensic.clock_fit)
        P = float(tv[1] - tv[0])
        return (P, 0.0) if P > 0 else None
    d = np.diff(tv).astype(float)
    P = median_in_place(d.copy())  # np.median's value (forensic.order_stats)
    if P <= 0:
        return None
    dev = line_deviation(sample_numbers(d, P), (tv - tv[0]).astype(float))  # missing samples skip
    return P, float(np.max(np.abs(dev))) / P


def grid_of(union: np.ndarray, vehicle_periods: list[tuple[float, float] | None]) -> tuple[np.ndarray, dict[str, Any]]:
    """:func:`data_grid` from the union of the sample times and each vehicle's
    :func:`vehicle_period`."""
    periods = [p[0] for p in vehicle_periods if p is not None]
    worst = max([0.0, *(p[1] for p in vehicle_periods if p is not None)])
    choice: dict[str, Any] = {"kind": "union", "points": int(union.size)}
    if not periods:
        return union, choice
    P = float(np.median(periods))
    span = float(union[-1] - union[0])
    regular = int(round(span / P)) + 1
    same_rate = max(periods) <= 1.05 * min(periods)
    if union.size > 1.2 * regular and same_rate and worst <= JITTER_TOLERANCE:
        grid = union[0] + np.round(np.arange(regular) * P).astype(np.int64)
        choice = {"kind": "regular", "period_s": round(P / NS_PER_S, 9), "points": regular, "union_points": int(union.size),
                  "largest_stamp_deviation_periods": round(worst, 4), "tolerance_periods": JITTER_TOLERANCE}
        return grid, choice
    choice["largest_stamp_deviation_periods"] = round(worst, 4)
    return union, choice


def _vehicle_blocks(frame: pl.DataFrame, columns: list[str]) -> list[pl.DataFrame] | None:
    """Each vehicle's rows of ``columns`` as zero-copy slices, in frame order, when the frame
    holds each vehicle's rows together with strictly increasing ``t_ns`` (every trace read
    from a file); None otherwise."""
    veh = frame["vehicle"].to_numpy()
    if veh.size == 0 or not bool(np.all(np.diff(veh.astype(np.int64)) >= 0)):
        return None
    blocks = [rows for _, rows in vehicle_rows(frame.select(["vehicle", *columns]))]
    for rows in blocks:
        t = rows["t_ns"].to_numpy()
        if t.size > 1 and not bool(np.all(np.diff(t) > 0)):
            return None
    return blocks


def _merge_first(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Sorted times, each once, with the value of the first part (in order) holding each.

    Args:
        parts: ``(t (m,), value (m,))`` in frame order, each part's times strictly
            increasing.

    The first part is the base; of the others only the times the base lacks are kept, and
    one stable sort orders them (vehicles on one clock, the usual log: no sort at all).
    """
    merge = FirstMerge()
    for t, v in parts:
        merge.add(t, v)
    return merge.result()


class FirstMerge:
    """:func:`_merge_first` one part at a time (a streamed replay adds vehicle after vehicle):
    it holds the base part and, of the others, the times the base lacks."""

    def __init__(self) -> None:
        self.ts: list[np.ndarray] = []
        self.vs: list[np.ndarray] = []

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        if not t.size:
            return
        if not self.ts:
            self.ts, self.vs = [t], [v]
            return
        base_t = self.ts[0]
        if np.array_equal(t, base_t):
            return
        pos = np.minimum(np.searchsorted(base_t, t), base_t.size - 1)
        new = base_t[pos] != t
        if new.any():
            self.ts.append(t[new])
            self.vs.append(v[new])

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        ts, vs = self.ts, self.vs
        if not ts:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        if len(ts) == 1:
            return ts[0].copy(), vs[0].copy()
        t_all, v_all = np.concatenate(ts), np.concatenate(vs)
        order = np.argsort(t_all, kind="stable")  # ties keep the earlier part first
        t_all, v_all = t_all[order], v_all[order]
        first = np.concatenate([[True], t_all[1:] != t_all[:-1]])
        return t_all[first], v_all[first]


def _union_of_times(frame: pl.DataFrame) -> np.ndarray:
    """All sample times of the frame, sorted, each once: (K,) int64 (vehicle by vehicle
    over a frame grouped by vehicle)."""
    blocks = _vehicle_blocks(frame, ["t_ns"])
    if blocks is None:
        return frame["t_ns"].unique().sort().to_numpy()
    return union_of([rows["t_ns"].to_numpy() for rows in blocks])


def union_of(times: list[np.ndarray]) -> np.ndarray:
    """The sorted union of strictly increasing time arrays, each time once (the times of
    :func:`_merge_first`): vehicles on one clock cost one comparison each, vehicles on
    their own (jittered) clocks one sort of all their times."""
    times = [t for t in times if t.size]
    if not times:
        return np.zeros(0, dtype=np.int64)
    if all(np.array_equal(t, times[0]) for t in times[1:]):
        return times[0].copy()
    t_all = np.sort(np.concatenate(times))
    keep = np.empty(t_all.size, dtype=bool)
    keep[0] = True
    np.not_equal(t_all[1:], t_all[:-1], out=keep[1:])
    return t_all[keep]


def _first_modes(frame: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The times with a recorded ``mode_ref`` (sorted, each once) and, at each, the first
    row's mode in frame order: ``(t_ns (M,), mode (M,) int64)``."""
    parts = mode_parts(frame)
    if parts is None:
        modes = (
            frame.select("t_ns", "mode_ref").filter(pl.col("mode_ref").is_not_null())
            .group_by("t_ns")
            .agg(pl.col("mode_ref").first())
            .sort("t_ns")
        )
        return modes["t_ns"].to_numpy(), modes["mode_ref"].to_numpy().astype(np.int64)
    return _merge_first(parts)


def mode_parts(frame: pl.DataFrame) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """Each vehicle's times with a recorded ``mode_ref`` and those modes, in frame order
    (None: a frame not grouped by vehicle in time order, see :func:`_vehicle_blocks`)."""
    blocks = _vehicle_blocks(frame, ["t_ns", "mode_ref"])
    if blocks is None:
        return None
    parts = []
    for rows in blocks:
        known = rows if rows["mode_ref"].null_count() == 0 else rows.filter(pl.col("mode_ref").is_not_null())
        parts.append((known["t_ns"].to_numpy(), known["mode_ref"].to_numpy().astype(np.int64)))
    return parts


def _sample_at(t_samples: np.ndarray, t_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each grid time, the index of the sample taken there and whether there is one.

    A sample belongs to the grid point nearest its stamp (half the grid step on either
    side); on the union grid that is the sample with exactly that stamp."""
    if t_samples.size == 0 or t_grid.size == 0:
        return np.zeros(t_grid.size, dtype=np.int64), np.zeros(t_grid.size, dtype=bool)
    pos = np.minimum(np.searchsorted(t_samples, t_grid), t_samples.size - 1)
    exact = t_samples[pos] == t_grid
    # Every sample on the grid (stamps strictly increasing: each exact match is a different
    # sample), else the regular grid of a jittered log.
    if t_grid.size > 1 and int(np.count_nonzero(exact)) != t_samples.size:
        # Regular grid: each sample to its nearest grid point.
        near = np.clip(np.round((t_samples - t_grid[0]) / np.median(np.diff(t_grid))).astype(np.int64),
                       0, t_grid.size - 1)
        pos = np.zeros(t_grid.size, dtype=np.int64)
        exact = np.zeros(t_grid.size, dtype=bool)
        pos[near] = np.arange(t_samples.size)  # the later sample wins a shared point
        exact[near] = True
    return pos, exact


def grid_step(t_grid: np.ndarray) -> float:
    """The median step of the grid (the regular grid's period), ns."""
    return float(np.median(np.diff(t_grid)))


def _supported(t_samples: np.ndarray, t_grid: np.ndarray, gap_ns: int) -> np.ndarray:
    """Grid times at a sample, or between two samples at most ``gap_ns`` apart: (K,) bool."""
    if t_samples.size == 0:
        return np.zeros(t_grid.size, dtype=bool)
    pos = np.searchsorted(t_samples, t_grid)
    exact = (pos < t_samples.size) & (t_samples[np.minimum(pos, t_samples.size - 1)] == t_grid)
    lo = np.clip(pos - 1, 0, t_samples.size - 1)
    hi = np.clip(pos, 0, t_samples.size - 1)
    inside = (pos > 0) & (pos < t_samples.size) & ((t_samples[hi] - t_samples[lo]) <= gap_ns)
    return exact | inside
