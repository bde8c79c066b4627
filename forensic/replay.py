"""The replayer: a trace -> bank inputs on a common grid -> the observer bank -> findings.

The grid is the union of all sample times of the trace (or, for vehicles on jittered clocks
of one nominal period, the regular grid of that period: :func:`data_grid`). A vehicle's kinematics are taken
at its own samples and interpolated linearly between them when they are at most
``config.gap_s`` apart; farther apart, or outside its first/last sample, the vehicle has no
data (a data gap, or it left the platoon). V2V messages are never interpolated: a message
counts at its own sample; between messages the controller holds the last one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import polars as pl

from forensic.errors import ConfigError, TraceFormatError
from forensic.model import PlatoonModel
from forensic.observer import BankConfig, BankInputs, BankOutputs, run_bank
from forensic.self_calibration import (
    SelfCalibrationOptions,
    estimate_impairments,
    needs_calibration,
    self_calibrate,
)
from forensic.trace import PAYLOAD_COLUMNS, SPEED_COMMAND_TIME_S, Trace, payload_of, vehicle_rows
from forensic.trace_values import NS_PER_S


@dataclass
class ReplayResult:
    """What one replay produced.

    Attributes:
        t_ns: (K,) the grid.
        inputs: the bank inputs (B = 1).
        outputs: the bank outputs (B = 1).
        config: the bank configuration used.
        vehicle_ids: ids by platoon index.
        thresholds_source: where the thresholds came from: ``{"policy", "applied"}`` with
            ``applied`` ``fixed`` or ``calibrated`` (then ``calibration``, the per-log
            self-calibration of :mod:`forensic.self_calibration`).
        mode_assumed: where ``mode_ref`` is null at the start of the trace (samples before
            the infrastructure's first broadcast), the mode the bank ran with there:
            ``{"until_ns", "samples", "mode", "source"}`` (source ``"first broadcast"`` or
            ``"--mode"``); None when every grid time has a recorded mode before it.
    """

    t_ns: np.ndarray
    inputs: BankInputs
    outputs: BankOutputs
    config: BankConfig
    vehicle_ids: list[str]
    thresholds_source: dict[str, Any] | None = None
    mode_assumed: dict[str, Any] | None = None


def model_of(trace: Trace) -> PlatoonModel:
    """The platoon model recorded in the trace metadata, else the paper's defaults.

    Raises:
        TraceFormatError: the recorded model is invalid.
    """
    return model_from_meta(trace.meta, trace.path)


def model_from_meta(meta: dict[str, Any], path: Any = None) -> PlatoonModel:
    """:func:`model_of` from a trace's metadata document (read from ``path``).

    Raises:
        TraceFormatError: the recorded model is invalid.
    """
    data = (meta.get("platoon") or {}).get("model")
    if not data:
        return PlatoonModel()
    try:
        return PlatoonModel.from_json(data)
    except ConfigError as err:
        raise TraceFormatError(f"{path or 'trace'}: platoon.model in metadata: {err}") from None


def trace_to_inputs(trace: Trace, gap_s: float, default_mode: int | None = None,
                    grid: np.ndarray | None = None, truth: bool = True) -> tuple[np.ndarray, BankInputs]:
    """Put the trace on a common grid.

    Args:
        trace: a validated trace.
        gap_s: the longest step between samples that is interpolated over, s.
        default_mode: mode index to use where ``mode_ref`` is null (None: the first
            broadcast's mode before it, :func:`mode_assumed`; a trace with no ``mode_ref``
            at all is then an error).
        grid: (K,) the grid in ns (default: :func:`data_grid`).
        truth: also put the true control (``truth_u_mps2``, when the trace has it) on the
            grid; only the ``paper-truth`` variant reads it.

    Returns:
        ``(t_ns, inputs)`` with inputs of batch size 1.

    Raises:
        ConfigError: no ``mode_ref`` anywhere and no default mode.
    """
    frame = trace.frame
    kind = payload_of(trace.meta)["kind"]
    n1 = trace.n_vehicles
    t_ns = data_grid(trace)[0] if grid is None else grid
    K = t_ns.size
    t_s = (t_ns - t_ns[0]) / NS_PER_S
    shape = (1, K, n1)
    gap = np.full(shape, np.nan)
    speed = np.full(shape, np.nan)
    accel = np.full(shape, np.nan)
    u_rx = np.full(shape, np.nan)
    truth_u = np.full(shape, np.nan) if truth and "truth_u_mps2" in frame.columns else None
    valid = np.zeros(shape, dtype=bool)
    gap_ns = int(gap_s * NS_PER_S)
    wanted = ["t_ns", "vehicle", "gap_m", "speed_mps", "accel_mps2", *(["truth_u_mps2"] if truth else []),
              *PAYLOAD_COLUMNS.values(),
              "v2v_speed_rx_mps"]
    cols = frame.select([c for c in wanted if c in frame.columns])  # a vehicle's rows: only what is read
    grid_f: dict[str, np.ndarray] = {}
    for i, rows in vehicle_rows(cols):
        vehicle_on_grid(rows, t_ns, gap_ns, kind, {"gap_m": gap[0, :, i], "speed_mps": speed[0, :, i],
                                                   "accel_mps2": accel[0, :, i], "valid": valid[0, :, i],
                                                   "u_rx": u_rx[0, :, i],
                                                   **({"truth_u": truth_u[0, :, i]} if truth_u is not None else {})},
                        grid_f)
    mode = _mode_on_grid(frame, t_ns, default_mode, trace)
    # `valid` is about a vehicle's kinematics (it feeds its follower); a follower whose own
    # headway is missing (NaN in `gap`) is not evaluated there (observer's `present`).
    inputs = BankInputs(t_s, gap, speed, accel, u_rx, mode[None, :], valid, truth_u, payload_kind=kind)
    return t_ns, inputs


def vehicle_on_grid(rows: pl.DataFrame, t_ns: np.ndarray, gap_ns: int, kind: str, out: dict[str, np.ndarray],
                    grid_f: dict[str, np.ndarray]) -> None:
    """Put one vehicle's rows (time order) on the grid ``t_ns`` (K,): fills ``out``'s (K,)
    arrays ``gap_m``, ``speed_mps``, ``accel_mps2``, ``u_rx`` (NaN where none), ``valid``
    (False) and, if present, ``truth_u``. ``grid_f`` caches the grid as floats."""
    K = t_ns.size
    tv = rows["t_ns"].to_numpy()
    # A vehicle sampled at every grid point (the usual simulated or resampled log): its
    # values are the samples themselves (interpolation at a node returns the node), its
    # k-th sample is at the k-th grid point.
    every_point = tv.size == K and bool(np.array_equal(tv, t_ns))
    pos, exact = (None, None) if every_point else _sample_at(tv, t_ns)
    out["valid"][:] = True if every_point else _supported(tv, t_ns, gap_ns)
    for name in ("gap_m", "speed_mps", "accel_mps2"):
        target = out[name]
        col = rows[name].to_numpy().astype(float)
        good = ~np.isnan(col)
        if every_point and good.all():
            target[:] = col
            continue
        if not good.any():
            continue
        if "t" not in grid_f:
            grid_f["t"] = t_ns.astype(float)
        # Each column is interpolated only between its own present values, so a
        # stretch of nulls (e.g. a headway sensor dropout) is a gap, not a bridge.
        tg = tv[good]
        vals = np.interp(grid_f["t"], tg.astype(float), col[good])
        target[:] = np.where(_supported(tg, t_ns, gap_ns), vals, np.nan)
    rx = feedforward_mps2(rows, kind)
    if pos is None or exact is None:
        out["u_rx"][:] = rx
    else:
        out["u_rx"][exact] = rx[pos[exact]]
    if "truth_u" in out:
        tu = rows["truth_u_mps2"].to_numpy().astype(float)
        if pos is None or exact is None:
            out["truth_u"][:] = tu
        else:
            out["truth_u"][exact] = tu[pos[exact]]


def feedforward_mps2(rows: pl.DataFrame, kind: str) -> np.ndarray:
    """The feed-forward input ``u_{i-1}`` of each row from the V2V payload the trace holds, m/s^2.

    ``control``: the received control as is; ``acceleration``: the predecessor's measured
    acceleration in its place; ``speed_command``: ``(CMDSPEED - SPEED) / SPEED_COMMAND_TIME_S``
    from the same message. NaN where no message (or an unavailable value) was received.

    Returns:
        (rows,) float array.
    """
    def col(name: str) -> np.ndarray:
        if name not in rows.columns:
            return np.full(rows.height, np.nan)
        return rows[name].cast(pl.Float64).to_numpy().astype(float)

    if kind == "acceleration":
        return col(PAYLOAD_COLUMNS["acceleration"])
    if kind == "speed_command":
        return (col(PAYLOAD_COLUMNS["speed_command"]) - col("v2v_speed_rx_mps")) / SPEED_COMMAND_TIME_S
    return col(PAYLOAD_COLUMNS["control"])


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
    d = np.diff(tv).astype(float)
    P = float(np.median(d))
    if P <= 0:
        return None
    k = np.concatenate([[0.0], np.cumsum(np.maximum(np.round(d / P), 1.0))])  # missing samples skip
    fit = np.polyfit(k, tv - tv[0], 1)
    return P, float(np.max(np.abs((tv - tv[0]) - np.polyval(fit, k)))) / P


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
    parts = [(t, t) for t in (rows["t_ns"].to_numpy() for rows in blocks)]
    return _merge_first(parts)[0]


def _first_modes(frame: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The times with a recorded ``mode_ref`` (sorted, each once) and, at each, the first
    row's mode in frame order: ``(t_ns (M,), mode (M,) int64)``."""
    blocks = _vehicle_blocks(frame, ["t_ns", "mode_ref"])
    if blocks is None:
        modes = (
            frame.select("t_ns", "mode_ref").filter(pl.col("mode_ref").is_not_null())
            .group_by("t_ns")
            .agg(pl.col("mode_ref").first())
            .sort("t_ns")
        )
        return modes["t_ns"].to_numpy(), modes["mode_ref"].to_numpy().astype(np.int64)
    parts = []
    for rows in blocks:
        known = rows.filter(pl.col("mode_ref").is_not_null())
        parts.append((known["t_ns"].to_numpy(), known["mode_ref"].to_numpy().astype(np.int64)))
    return _merge_first(parts)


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


def mode_assumed(trace: Trace, default_mode: int | None = None) -> dict[str, Any] | None:
    """What the replay assumes where ``mode_ref`` is null before the first broadcast.

    A log's ``mode_ref`` is null until the infrastructure's first mode broadcast
    (docs/v2x-log-convention.md); the observers need a mode at every step. Those samples
    are evaluated with ``default_mode`` when given (``--mode``), else with the first
    broadcast's mode. This says so, explicitly, for the findings and the report.

    Returns:
        ``{"until_ns", "samples", "mode", "source"}``: grid times before the first
        broadcast (``samples`` of them, up to ``until_ns`` exclusive) and the mode used; None
        when there is no such stretch (or no broadcast at all and no default: the replay
        refuses that trace).
    """
    frame = trace.frame.select("t_ns", "mode_ref")  # a filtered copy of these columns only
    known = frame.filter(pl.col("mode_ref").is_not_null())
    if known.height == 0:
        if default_mode is None:
            return None
        return {"until_ns": None, "samples": int(frame["t_ns"].n_unique()), "mode": int(default_mode),
                "source": "--mode"}
    first_t = int(known["t_ns"].to_numpy().min())
    before = int(frame.filter(pl.col("t_ns") < first_t)["t_ns"].n_unique())
    if before == 0:
        return None
    first_mode = int(known.sort("t_ns")["mode_ref"].to_list()[0])
    return {"until_ns": first_t, "samples": before,
            "mode": int(default_mode) if default_mode is not None else first_mode,
            "source": "--mode" if default_mode is not None else "first broadcast"}


def _mode_on_grid(frame: pl.DataFrame, t_ns: np.ndarray, default_mode: int | None, trace: Trace) -> np.ndarray:
    """The mode per grid time: the latest ``mode_ref`` at or before it; before the first
    broadcast ``default_mode`` or, without it, the first broadcast's mode (see
    :func:`mode_assumed`, which reports that stretch)."""
    mt, mv = _first_modes(frame)
    return modes_at(mt, mv, t_ns, default_mode, trace.path)


def modes_at(mt: np.ndarray, mv: np.ndarray, t_ns: np.ndarray, default_mode: int | None, path: Any) -> np.ndarray:
    """:func:`_mode_on_grid` from the recorded modes ``(mt, mv)`` of :func:`_first_modes`."""
    if mt.size == 0:
        if default_mode is None:
            raise ConfigError(
                f"{path or 'trace'}: no mode_ref in the trace (no infrastructure mode recorded); "
                "pass --mode to say which mode the platoon ran"
            )
        return np.full(t_ns.size, default_mode, dtype=np.int64)
    idx = np.searchsorted(mt, t_ns, side="right") - 1
    first = mv[0] if default_mode is None else default_mode
    return np.where(idx >= 0, mv[np.maximum(idx, 0)], first)


def replay(trace: Trace, config: BankConfig, default_mode: int | None = None,
           calibration: SelfCalibrationOptions | None = None) -> ReplayResult:
    """Run the observer bank over a trace.

    Args:
        trace: the trace.
        config: the bank configuration; thresholds left None may be derived for the log.
        default_mode: the mode where ``mode_ref`` is null.
        calibration: the threshold policy and its settings (None: ``fixed``, the variant's
            thresholds). Thresholds the configuration sets are always kept.

    Raises:
        ConfigError, ModelError: invalid configuration.
    """
    config.validate()
    source: dict[str, Any] = {"policy": calibration.policy if calibration else "fixed", "applied": "fixed"}
    if calibration is not None and calibration.policy != "fixed" and trace.n_vehicles >= 2:
        calibration.validate()
        user_set = config.J_DS is not None and config.J_IS is not None
        if user_set:
            source["note"] = "thresholds given by the user are kept"
        else:
            estimate = estimate_impairments(trace, calibration)
            source["impairments"] = estimate[1]
            if calibration.policy == "calibrated" or needs_calibration(estimate[1], calibration):
                cal = self_calibrate(trace, config, calibration, default_mode, estimate)
                config = replace(config, J_DS=config.J_DS if config.J_DS is not None else cal["J_DS"],
                                 J_IS=config.J_IS if config.J_IS is not None else cal["J_IS"])
                source.update(applied="calibrated", calibration=cal)
            else:
                source["note"] = "the log is as clean as a simulation: the variant's fixed thresholds"
    where = trace.path or "trace"
    if trace.n_vehicles < 2:
        raise ConfigError(
            f"{where}: the trace holds only the leader (vehicle 0): there is no follower to monitor; "
            "a leader-only trace is a drive profile for `forensic simulate --profile`"
        )
    grid, grid_choice = data_grid(trace)
    source["grid"] = grid_choice
    t_ns, inputs = trace_to_inputs(trace, config.gap_s, default_mode, grid, truth=config.variant == "paper-truth")
    unknown = sorted(set(np.unique(inputs.mode).tolist()) - set(config.model.modes))
    if unknown:
        raise ConfigError(f"{where}: column 'mode_ref' holds modes {unknown} that are not in the mode "
                          f"table {sorted(config.model.modes)} of the platoon model")
    outputs = run_bank(inputs, config)
    return ReplayResult(t_ns, inputs, outputs, config, trace.vehicle_ids, source,
                        mode_assumed(trace, default_mode))


def excursions(t_s: np.ndarray, values: np.ndarray, threshold: float) -> list[dict[str, Any]]:
    """Maximal runs of ``values > threshold`` (NaN counts as not over).

    Returns:
        ``[{start_s, end_s, peak, peak_s}]``; ``end_s`` is the first sample back under the
        threshold, or None if still over at the end.
    """
    over = np.nan_to_num(values, nan=-np.inf) > threshold
    if not over.any():
        return []
    edges = np.diff(np.concatenate([[0], over.astype(np.int8), [0]]))
    starts = np.nonzero(edges == 1)[0]
    ends = np.nonzero(edges == -1)[0]
    out = []
    for s, e in zip(starts, ends, strict=True):
        seg = values[s:e]
        j = int(np.nanargmax(seg))
        out.append({
            "start_s": float(t_s[s]),
            "end_s": float(t_s[e]) if e < t_s.size else None,
            "peak": float(seg[j]),
            "peak_s": float(t_s[s + j]),
        })
    return out
