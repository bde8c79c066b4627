"""Thresholds derived for one log's own noise: estimate its impairments, simulate nominal
drives of the same platoon behind the same leader with them, and take the thresholds that
hold the false-alarm probability per vehicle.

A fixed threshold cannot be right for every recording: the paper's ``J_DS = 0.25 m^2`` is
right for its clean simulation and flags almost every vehicle of a real log (issue 9). Here:

1. :func:`estimate_impairments` reads, from the log itself, each channel's white noise
   (third differences of every vehicle's own samples, median absolute deviation), the
   accelerometer biases (kinematic consistency ``v' = a``), the V2V loss rate and burst
   length (silences after the first message) and the stamp jitter (deviation of the stamps
   from the vehicle's regular period). What the data cannot tell apart from an attack (a
   slowly varying acceleration disturbance, the link latency) is an assumption
   (:class:`SelfCalibrationOptions`), recorded as such.
2. :func:`self_calibrate` simulates ``runs`` nominal drives of the platoon (its size, its
   ``mode_ref`` schedule, its duration and rate) behind the log's own leader drive with
   those impairments, runs the bank on them (isolators started at once, as in
   ``forensic calibrate``), and fits a Gumbel law to the per-vehicle maxima of ``r_c`` and
   ``|psi|``: the thresholds are its quantiles at ``1 - p``, ``p`` the false-alarm
   probability per follower that the target rate per vehicle-hour gives over the log's
   duration (optionally never
   below ``margin`` times the largest maximum seen in the runs).

:func:`needs_calibration` is the ``auto`` policy: a log whose estimated noise is above the
clean limits gets calibrated thresholds; a clean simulation keeps the variant's fixed ones.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import polars as pl

from forensic.clock_fit import equal_steps, line_deviation, sample_numbers
from forensic.control_residual import robust_sigma
from forensic.errors import ConfigError
from forensic.impairments import CLEAN, Impairments, with_fields
from forensic.noise_estimation import _D3_GAIN, _MAD_TO_SIGMA
from forensic.order_stats import median_in_place
from forensic.trace_values import NS_PER_S

#: Threshold policies: ``auto`` (calibrate when the log is noisier than the clean limits),
#: ``fixed`` (the variant's or the user's thresholds), ``calibrated`` (always calibrate).
POLICIES = ("auto", "fixed", "calibrated")
_EULER_GAMMA = 0.5772156649015329


@dataclass(frozen=True)
class SelfCalibrationOptions:
    """Settings of the per-log calibration.

    Attributes:
        policy: one of :data:`POLICIES`.
        runs: nominal drives simulated.
        false_alarms_per_vehicle_hour: target false-alarm rate; a log of duration ``D``
            gets the probability ``1 - exp(-rate D / 1 h)`` per follower (0.005 for a
            one-minute log at the default), kept within [1e-4, 0.2].
        margin: the thresholds are at least the largest maximum of the runs times this
            (0, the default: the Gumbel quantile alone; 1 holds the false alarms further
            down at a large cost in detection, docs/observer-bank.md).
        disturbance_mps2: assumed std of a slowly varying acceleration disturbance (road
            grade, wind), m/s^2: indistinguishable from a slow attack in one log.
        disturbance_tau_s: its correlation time, s.
        v2v_latency_s: assumed V2V and V2I latency, s (a log does not show it).
        clean_gap_m, clean_speed_mps, clean_accel_mps2: the ``auto`` policy calibrates
            when a channel's estimated noise exceeds its limit.
        seed: seed of the simulated drives.
    """

    policy: str = "auto"
    runs: int = 40
    false_alarms_per_vehicle_hour: float = 0.3
    margin: float = 0.0
    disturbance_mps2: float = 0.01
    disturbance_tau_s: float = 20.0
    v2v_latency_s: float = 0.05
    clean_gap_m: float = 0.02
    clean_speed_mps: float = 0.02
    clean_accel_mps2: float = 0.02
    seed: int = 0

    def validate(self) -> None:
        """Raises:
            ConfigError: a setting out of range.
        """
        if self.policy not in POLICIES:
            raise ConfigError(f"threshold policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if not 5 <= self.runs <= 10000:
            raise ConfigError(f"self-calibration runs must be in 5..10000, got {self.runs}")
        rate = self.false_alarms_per_vehicle_hour
        if not (np.isfinite(rate) and rate > 0):
            raise ConfigError(f"false alarms per vehicle-hour must be a number > 0, got {rate}")
        for name in ("margin", "disturbance_mps2", "disturbance_tau_s", "v2v_latency_s", "clean_gap_m",
                     "clean_speed_mps", "clean_accel_mps2"):
            x = getattr(self, name)
            if not (np.isfinite(x) and x >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {x}")

    def pfa_for(self, duration_s: float) -> float:
        """False-alarm probability per follower over a log of ``duration_s``."""
        p = 1.0 - float(np.exp(-self.false_alarms_per_vehicle_hour * duration_s / 3600.0))
        return float(np.clip(p, 1e-4, 0.2))

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _vehicle_rows(trace: Any) -> list[pl.DataFrame]:
    """Each vehicle's rows in time order, of the columns read here only (no copy of the log)."""
    from forensic.trace import vehicle_rows

    frame = trace.frame
    cols = [c for c in ("vehicle", "t_ns", "gap_m", "speed_mps", "accel_mps2", "v2v_u_rx_mps2") if c in frame.columns]
    # A vehicle's rows already in time order (every trace read from a file) stay zero-copy slices.
    return [rows if rows["t_ns"].is_sorted() else rows.sort("t_ns") for _, rows in vehicle_rows(frame.select(cols))]


def estimate_impairments(trace: Any, options: SelfCalibrationOptions | None = None) -> tuple[Impairments, dict[str, Any]]:
    """The impairments a log shows, from its own samples.

    Args:
        trace: a :class:`forensic.trace.Trace`.
        options: the assumptions for what a log cannot show (disturbance, latency).

    Returns:
        ``(impairments, report)``: the impairments to simulate, and what was estimated
        from which data (JSON-ready).
    """
    return impairments_from([vehicle_estimate(rows) for rows in _vehicle_rows(trace)], options)


def vehicle_estimate(rows: pl.DataFrame) -> dict[str, Any] | None:
    """One vehicle's contribution to :func:`estimate_impairments`, from its rows in time order
    (columns ``t_ns``, ``gap_m``, ``speed_mps``, ``accel_mps2`` and ``v2v_u_rx_mps2`` if
    recorded): None for fewer than 12 samples. A streamed replay calls it vehicle by vehicle."""
    t_ns = rows["t_ns"].to_numpy()
    if t_ns.size < 12:
        return None
    out: dict[str, Any] = {"sigma": {}}
    dt = np.diff(t_ns) / NS_PER_S
    if equal_steps(t_ns):  # a clock on its line exactly (forensic.clock_fit): no jitter
        out["period"] = float(dt[0])
        out["jitter"] = 0.0
    else:
        period = median_in_place(dt.copy())
        out["period"] = period
        dev = line_deviation(sample_numbers(dt, period), (t_ns - t_ns[0]) / NS_PER_S)  # missing samples skip
        out["jitter"] = float(np.sqrt(3.0) * 1.4826 * median_in_place(np.abs(dev)))  # uniform half-width
    cols = {c: _floats(rows[c]) for c in ("gap_m", "speed_mps", "accel_mps2")}
    for c, x in cols.items():
        if np.isfinite(x).sum() >= 12:
            out["sigma"][c] = _robust_sigma_1d(x)
    v, a = cols["speed_mps"], cols["accel_mps2"]
    ok = np.isfinite(v) & np.isfinite(a)
    if ok.sum() > 20:
        t = (t_ns[ok] - t_ns[ok][0]) / NS_PER_S
        span = t[-1] - t[0]
        if span > 2.0:
            out["bias"] = float((np.trapezoid(a[ok], t) - (v[ok][-1] - v[ok][0])) / span)
    rx = _floats(rows["v2v_u_rx_mps2"]) if "v2v_u_rx_mps2" in rows.columns else np.full(t_ns.size, np.nan)
    present = np.isfinite(rx)
    if present.sum() > 10:
        after = present[int(np.argmax(present)):]
        out["loss"] = float(1.0 - after.mean())
        edges = np.diff(np.concatenate([[0], (~after).astype(np.int8), [0]]))
        lengths = np.nonzero(edges == -1)[0] - np.nonzero(edges == 1)[0]
        if lengths.size:
            out["burst"] = float(lengths.mean()) * out["period"]
    return out


def _floats(column: pl.Series) -> np.ndarray:
    """The column as float64 with NaN for nulls (no copy for a float64 column without nulls)."""
    if column.dtype == pl.Float64 and column.null_count() == 0:
        return column.to_numpy()
    return column.cast(pl.Float64).fill_null(np.nan).to_numpy()


def _robust_sigma_1d(x: np.ndarray) -> float:
    """``robust_sigma(x[None, :])[0]``, the same value: without NaN in a long series the
    medians are taken in place of the temporaries (numpy's nanmedian then takes the same
    ``np.median`` of a copy)."""
    d3 = np.diff(x, n=3)
    if d3.size < 600 or bool(np.isnan(d3).any()):  # short or with gaps: nanmedian's own paths
        return float(robust_sigma(x[None, :])[0])
    med = median_in_place(d3)  # np.median's values, one selection each (forensic.order_stats)
    d3 -= med
    mad = median_in_place(np.abs(d3, out=d3))
    return float(mad * _MAD_TO_SIGMA / _D3_GAIN)


def impairments_from(parts: list[dict[str, Any] | None],
                     options: SelfCalibrationOptions | None = None) -> tuple[Impairments, dict[str, Any]]:
    """:func:`estimate_impairments` from the vehicles' :func:`vehicle_estimate` (in vehicle order)."""
    opts = options or SelfCalibrationOptions()
    sig: dict[str, list[float]] = {"gap_m": [], "speed_mps": [], "accel_mps2": []}
    biases, losses, bursts, jitters, periods = [], [], [], [], []
    for part in parts:
        if part is None:
            continue
        periods.append(part["period"])
        jitters.append(part["jitter"])
        for c, x in part["sigma"].items():
            sig[c].append(x)
        for key, into in (("bias", biases), ("loss", losses), ("burst", bursts)):
            if key in part:
                into.append(part[key])

    def med(x: list[float]) -> float:
        return float(np.median(x)) if x else 0.0

    values = {
        "noise_gap_m": med(sig["gap_m"]), "noise_speed_mps": med(sig["speed_mps"]),
        "noise_accel_mps2": med(sig["accel_mps2"]),
        "bias_accel_mps2": float(np.sqrt(np.mean(np.square(biases)))) if biases else 0.0,
        "v2v_loss": min(med(losses), 0.9), "v2v_burst_s": max(med(bursts), med(periods) or 0.1),
        "jitter_s": min(med(jitters), 0.45 * (med(periods) or 0.1)),
        "disturbance_mps2": opts.disturbance_mps2, "disturbance_tau_s": opts.disturbance_tau_s,
        "v2v_latency_s": opts.v2v_latency_s, "v2i_latency_s": opts.v2v_latency_s,
    }
    values = {k: float(f"{v:.4g}") for k, v in values.items()}
    if values["v2v_loss"] <= 0:
        values.pop("v2v_burst_s")
    imp = with_fields(CLEAN, values, "estimated impairments")
    report = {
        "estimated": {k: values[k] for k in ("noise_gap_m", "noise_speed_mps", "noise_accel_mps2",
                                             "bias_accel_mps2", "v2v_loss", "jitter_s") if k in values},
        "assumed": {k: values[k] for k in ("disturbance_mps2", "disturbance_tau_s", "v2v_latency_s",
                                           "v2i_latency_s")},
        "from": "each vehicle's own samples: third differences (noise), v' = a (bias), V2V silences "
                "after the first message (loss), stamps against the median period (jitter)",
    }
    if "v2v_burst_s" in values:
        report["estimated"]["v2v_burst_s"] = values["v2v_burst_s"]
    return imp, report


def needs_calibration(report: dict[str, Any], options: SelfCalibrationOptions) -> bool:
    """The ``auto`` policy: is the log noisier than a clean simulation on any channel?"""
    est = report["estimated"]
    return (est["noise_gap_m"] > options.clean_gap_m or est["noise_speed_mps"] > options.clean_speed_mps
            or est["noise_accel_mps2"] > options.clean_accel_mps2)


def gumbel_quantile(maxima: np.ndarray, q: float) -> float:
    """Quantile ``q`` of a Gumbel law fitted to ``maxima`` by the method of moments."""
    m = np.asarray(maxima, dtype=float)
    beta = float(np.std(m)) * np.sqrt(6.0) / np.pi
    mu = float(np.mean(m)) - _EULER_GAMMA * beta
    return mu - beta * np.log(-np.log(q))


def thresholds_from_maxima(r_c: np.ndarray, psi: np.ndarray, pfa: float, margin: float = 0.0) -> tuple[float, float]:
    """``(J_DS, J_IS)`` from per-vehicle maxima of nominal drives: the Gumbel quantile at
    ``1 - pfa``, and at least ``margin`` times the largest maximum (0: no such floor)."""
    q = 1.0 - pfa
    tiny = float(np.nextafter(0.0, 1.0))
    j_ds = max(gumbel_quantile(r_c, q), margin * float(np.max(r_c)), tiny)
    j_is = max(gumbel_quantile(psi, q), margin * float(np.max(psi)), tiny)
    return j_ds, j_is


def _mode_plan(trace: Any) -> tuple[int, tuple[tuple[float, int], ...]]:
    """The first ``mode_ref`` and its later changes ``(time s, mode)`` (leader's rows)."""
    rows = trace.frame.filter(pl.col("mode_ref").is_not_null()).sort("t_ns")
    if rows.height == 0:
        raise ConfigError(f"{trace.path or 'trace'}: no mode_ref: self-calibration needs the infrastructure's mode")
    first = rows.group_by("t_ns", maintain_order=True).agg(pl.col("mode_ref").first())
    t = (first["t_ns"].to_numpy() - trace.t0_ns) / NS_PER_S
    m = first["mode_ref"].to_numpy().astype(int)
    change = np.nonzero(m[1:] != m[:-1])[0] + 1
    return int(m[0]), tuple((round(float(t[k]), 3), int(m[k])) for k in change)


def _calibrated_part(config: Any) -> Any:
    """The configuration whose thresholds are calibrated: for ``combined``, its
    ``recovered-control`` part (the noise-aware part derives its own per log)."""
    from forensic.bank_types import COMBINED_PARTS

    return replace(config, variant=COMBINED_PARTS[0]) if config.variant == "combined" else config


def self_calibrate(trace: Any, config: Any, options: SelfCalibrationOptions | None = None,
                   default_mode: int | None = None,
                   estimate: tuple[Impairments, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Thresholds for this log: nominal drives of its platoon with its impairments.

    Args:
        trace: the log (a :class:`forensic.trace.Trace`).
        config: the :class:`forensic.observer.BankConfig` (variant, gains, model); its
            thresholds are ignored.
        options: the calibration settings.
        default_mode: the mode to simulate when the trace has no ``mode_ref``.
        estimate: :func:`estimate_impairments` of this trace and options, if already made.

    Returns:
        ``{"J_DS", "J_IS", "runs", "pfa_per_vehicle", "impairments", "maxima": {...}}``
        (JSON-ready), deterministic for a trace, configuration and options.

    Raises:
        ConfigError: invalid options, or a trace that cannot drive a simulation.
    """
    from forensic.batch import simulate_batch
    from forensic.observer import run_bank
    from forensic.profiles import profile_from_trace
    from forensic.scenarios import Scenario
    from forensic.trace import summarize

    opts = options or SelfCalibrationOptions()
    opts.validate()
    config = _calibrated_part(config)
    imp, report = estimate if estimate is not None else estimate_impairments(trace, opts)
    leader = profile_from_trace(trace)
    summary = summarize(trace)
    rate = float(summary["sample_rate_hz"] or 10.0)
    rate = float(np.clip(round(rate, 3), 0.5, 1000.0))
    duration = float(leader.t_s[-1])
    if duration <= 2.0 / rate:
        raise ConfigError(f"{trace.path or 'trace'}: {duration:g} s is too short to calibrate on")
    try:
        mode, schedule = _mode_plan(trace)
    except ConfigError:
        if default_mode is None:
            raise
        mode, schedule = int(default_mode), ()
    rng = np.random.default_rng(opts.seed)
    scenarios = [Scenario(f"self-calibration-{k}", "", n_vehicles=trace.n_vehicles, profile="highway",
                          mode=mode, mode_schedule=schedule, duration_s=duration, rate_hz=rate,
                          seed=int(rng.integers(0, 2**31 - 1)), model=config.model, impairments=imp)
                 for k in range(opts.runs)]
    cfg_open = replace(config, J_DS=float(np.nextafter(0.0, 1.0)), J_IS=float(np.finfo(float).max))
    peaks_rc, peaks_psi = [], []
    chunk = max(1, min(opts.runs, int(2e7 // max(1, duration * rate * trace.n_vehicles * 8 * 14))))
    for a in range(0, opts.runs, chunk):
        sim = simulate_batch(scenarios[a:a + chunk], [leader] * len(scenarios[a:a + chunk]))
        out = run_bank(sim.inputs, cfg_open, series=False)
        peaks_rc.append(out.peak_r_c)
        peaks_psi.append(out.peak_psi)
    rc = np.concatenate(peaks_rc).ravel()
    psi = np.concatenate(peaks_psi).ravel()
    pfa = opts.pfa_for(duration)
    j_ds, j_is = thresholds_from_maxima(rc, psi, pfa, opts.margin)
    return {
        "J_DS": float(f"{j_ds:.6g}"), "J_IS": float(f"{j_is:.6g}"), "runs": opts.runs,
        "vehicle_maxima": int(rc.size), "pfa_per_vehicle": float(f"{pfa:.6g}"),
        "false_alarms_per_vehicle_hour": opts.false_alarms_per_vehicle_hour,
        "method": "Gumbel fit of the per-vehicle maxima of nominal drives of this platoon behind this log's "
                  "leader with this log's impairments (isolators started at once)",
        "maxima": {"r_c": {"median": float(f"{np.median(rc):.6g}"), "max": float(f"{rc.max():.6g}")},
                   "psi": {"median": float(f"{np.median(psi):.6g}"), "max": float(f"{psi.max():.6g}")}},
        "impairments": report, "options": opts.to_json(),
    }


def thresholds_for_impairments(config: Any, impairments: Impairments, *, n_vehicles: int = 12,
                               duration_s: float = 60.0, rate_hz: float = 10.0, runs: int = 40, seed: int = 0,
                               pfa: float = 0.005, profiles: tuple[str, ...] = ("highway", "urban"),
                               noise_std: float = 0.1) -> dict[str, float]:
    """``{"J_DS", "J_IS"}`` for a campaign whose logs all carry ``impairments``: what the
    per-log calibration derives for such a log, on the nominal drives of ``forensic
    calibrate`` (built-in leader windows, some with a mode switch; other seeds).

    Raises:
        ConfigError: invalid settings.
    """
    from forensic.batch import simulate_batch
    from forensic.calibration import CalibrationSetup, nominal_runs
    from forensic.observer import run_bank

    if runs < 5:
        raise ConfigError(f"calibration runs must be >= 5, got {runs}")
    config = _calibrated_part(config)
    # The nominal runs of `forensic calibrate` (built-in leader windows, a third of them with
    # an infrastructure mode switch), on another seed than the campaign's.
    setup = CalibrationSetup(runs=runs, profiles=profiles, duration_s=duration_s, rate_hz=rate_hz,
                             seed=seed + 7919, noise_std=noise_std, n_vehicles=n_vehicles, impairments=impairments,
                             is_null="nominal")
    scenarios, leaders = nominal_runs(setup, np.random.default_rng(setup.seed))
    opened = replace(config, J_DS=float(np.nextafter(0.0, 1.0)), J_IS=float(np.finfo(float).max))
    rc, psi = [], []
    for a in range(0, runs, 20):
        sim = simulate_batch(scenarios[a:a + 20], leaders[a:a + 20])
        out = run_bank(sim.inputs, opened, series=False)
        rc.append(out.peak_r_c.ravel())
        psi.append(out.peak_psi.ravel())
    j_ds, j_is = thresholds_from_maxima(np.concatenate(rc), np.concatenate(psi), pfa)
    return {"J_DS": float(f"{j_ds:.6g}"), "J_IS": float(f"{j_is:.6g}")}
