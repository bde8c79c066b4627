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

from forensic.bank_types import NOISE_AWARE_VARIANTS
from forensic.errors import ConfigError, TraceFormatError
from forensic.grid_kernel import modes_on_grid, on_grid
from forensic.model import PlatoonModel
from forensic.observer import BankConfig, BankInputs, BankOutputs, run_bank
from forensic.replay_grid import (  # noqa: F401 - re-exported: the grid's public functions
    JITTER_TOLERANCE,
    FirstMerge,
    _first_modes,
    _sample_at,
    _supported,
    _union_of_times,
    data_grid,
    grid_of,
    grid_step,
    mode_parts,
    vehicle_period,
)
from forensic.self_calibration import (
    SelfCalibrationOptions,
    estimate_impairments,
    needs_calibration,
    self_calibrate,
)
from forensic.trace import PAYLOAD_COLUMNS, SPEED_COMMAND_TIME_S, Trace, payload_of, vehicle_rows
from forensic.trace_values import NS_PER_S

#: The thresholds' source under the ``auto`` policy for a noise-aware variant.
DERIVED_NOTE = "the noise-aware variant's thresholds, derived from this log's own noise for its false-alarm rate"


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
            ``applied`` ``fixed``, ``calibrated`` (then ``calibration``, the per-log
            self-calibration of :mod:`forensic.self_calibration`) or ``derived`` (a
            noise-aware variant under the ``auto`` policy: its own per-log thresholds).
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
    names = ("gap_m", "speed_mps", "accel_mps2")
    # On a grid of the vehicle's own stamps the columns are only read (no copy of a float
    # column); the compiled placement takes writable float arrays.
    cols = {name: rows[name].to_numpy().astype(float, copy=not every_point) for name in names}
    good = {name: ~np.isnan(col) for name, col in cols.items()}
    complete = {name: bool(g.all()) for name, g in good.items()}
    pos: np.ndarray | None = None
    exact: np.ndarray | None = None
    on: dict[str, np.ndarray] = {}
    if every_point:
        out["valid"][:] = True
    elif tv.size:
        if "t" not in grid_f:
            grid_f["t"] = t_ns.astype(float)
        if "step" not in grid_f and K > 1:
            grid_f["step"] = np.array(grid_step(t_ns))
        # One compiled pass: the samples' places, the vehicle's support and the
        # interpolation of its columns without nulls (their support is the vehicle's).
        whole = [name for name in names if complete[name]]
        pos, exact, supported, vals = on_grid(tv, t_ns, grid_f["t"], gap_ns, [cols[name] for name in whole],
                                              float(grid_f["step"]) if K > 1 else None)
        out["valid"][:] = supported
        for name, row in zip(whole, vals, strict=True):
            row[~supported] = np.nan
            on[name] = row
    else:
        pos, exact = _sample_at(tv, t_ns)
        out["valid"][:] = _supported(tv, t_ns, gap_ns)
    for name in names:
        target = out[name]
        col = cols[name]
        if every_point and complete[name]:
            target[:] = col
            continue
        if name in on:
            target[:] = on[name]
            continue
        if not good[name].any():
            continue
        if "t" not in grid_f:
            grid_f["t"] = t_ns.astype(float)
        # Each column is interpolated only between its own present values, so a
        # stretch of nulls (e.g. a headway sensor dropout) is a gap, not a bridge.
        tg = tv[good[name]]
        vals_g = np.interp(grid_f["t"], tg.astype(float), col[good[name]])
        target[:] = np.where(_supported(tg, t_ns, gap_ns), vals_g, np.nan)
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
        (rows,) float array (a read-only view of the column's memory when it holds
        float64 without nulls).
    """
    def col(name: str) -> np.ndarray:
        if name not in rows.columns:
            return np.full(rows.height, np.nan)
        return rows[name].cast(pl.Float64).to_numpy().astype(float, copy=False)  # may be read-only: only read

    if kind == "acceleration":
        return col(PAYLOAD_COLUMNS["acceleration"])
    if kind == "speed_command":
        return (col(PAYLOAD_COLUMNS["speed_command"]) - col("v2v_speed_rx_mps")) / SPEED_COMMAND_TIME_S
    return col(PAYLOAD_COLUMNS["control"])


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
        return assumed_mode(None, int(frame["t_ns"].n_unique()), 0, default_mode)
    first_t = int(known["t_ns"].to_numpy().min())
    before = int(frame.filter(pl.col("t_ns") < first_t)["t_ns"].n_unique())
    if before == 0:
        return None
    # The first broadcast: the first row (in frame order) at the earliest time, no sort.
    first_mode = int(known["mode_ref"][int(np.argmin(known["t_ns"].to_numpy()))])
    return assumed_mode(first_t, before, first_mode, default_mode)


def assumed_mode(first_t: int | None, before: int, first_mode: int, default_mode: int | None) -> dict[str, Any] | None:
    """:func:`mode_assumed` from the first broadcast's time (None: no broadcast), the number
    of distinct sample times before it (all of them without a broadcast) and its mode."""
    if first_t is None:
        if default_mode is None:
            return None
        return {"until_ns": None, "samples": before, "mode": int(default_mode), "source": "--mode"}
    return {"until_ns": first_t, "samples": before,
            "mode": int(default_mode) if default_mode is not None else first_mode,
            "source": "--mode" if default_mode is not None else "first broadcast"}


def require_followers(n_vehicles: int, where: Any) -> None:
    """Refuse a trace with no follower to monitor.

    Raises:
        ConfigError: fewer than 2 vehicles.
    """
    if n_vehicles < 2:
        raise ConfigError(
            f"{where}: the trace holds only the leader (vehicle 0): there is no follower to monitor; "
            "a leader-only trace is a drive profile for `simulate.profile`"
        )


def _mode_on_grid(frame: pl.DataFrame, t_ns: np.ndarray, default_mode: int | None, trace: Trace) -> np.ndarray:
    """The mode per grid time: the latest ``mode_ref`` at or before it; before the first
    broadcast ``default_mode`` or, without it, the first broadcast's mode (see
    :func:`mode_assumed`, which reports that stretch)."""
    parts = mode_parts(frame)
    if parts is None or not any(t.size for t, _ in parts):
        mt, mv = _first_modes(frame)
        return modes_at(mt, mv, t_ns, default_mode, trace.path)
    # modes_at of the merged modes, from each vehicle's own (one compiled pass, no merge).
    mode, has, first = modes_on_grid(parts, t_ns)
    fill = default_mode if default_mode is not None else first  # first: there are records
    return np.where(has, mode, int(fill or 0))


def modes_at(mt: np.ndarray, mv: np.ndarray, t_ns: np.ndarray, default_mode: int | None, path: Any) -> np.ndarray:
    """:func:`_mode_on_grid` from the recorded modes ``(mt, mv)`` of :func:`_first_modes`."""
    if mt.size == 0:
        if default_mode is None:
            raise ConfigError(
                f"{path or 'trace'}: no mode_ref in the trace (no infrastructure mode recorded); "
                "pass `mode` to say which mode the platoon ran"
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
        elif calibration.policy == "auto" and config.variant in NOISE_AWARE_VARIANTS:
            # The noise-aware detector derives its thresholds from this log's own noise and
            # a false-alarm rate: calibrating them again on simulated drives costs seconds
            # per log and measured no better (docs/observer-bank.md).
            source.update(applied="derived", note=DERIVED_NOTE)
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
    require_followers(trace.n_vehicles, where)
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
