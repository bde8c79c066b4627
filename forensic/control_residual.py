"""The noise-aware detector: the CACC law's equation error, filtered, against the log's own noise.

Follower ``i`` runs (paper eq. single_aug, Ploeg's CACC law) in mode ``alpha``::

    T u_i' + u_i = k_p e_i + k_d e_i' + k_dd e_i'' + u_{i-1},   u_i = a_i + Sigma a_i'
    e_i = h_i - s - T v_i,   e_i' = v_{i-1} - v_i - T a_i,   e_i'' = a_{i-1} - a_i - T a_i'

Every term is a measured signal of vehicles ``i`` and ``i-1`` or one of its derivatives, so
the law's **equation error** ``rho_i`` (m/s^2), the control vehicle ``i`` applied beyond
what its law predicts from honest inputs, is zero for a vehicle that runs its law and equals
the anomaly otherwise (``u_rx - u_{i-1}`` for a V2V attack, the difference of two laws for a
wrong mode). Derivatives are never taken numerically: each signal passes a third-order
state-variable filter ``F(s) = 1 / (tau s + 1)^3`` whose states are the filtered signal and
its first two derivatives, and ``rho`` is their combination with the mode's coefficients.

- Detector: ``u_{i-1} = a_{i-1} + Sigma a_{i-1}'`` (the control the predecessor applied,
  from its measured acceleration; the leader's ``u_0 = a_0``, as in the paper). An attack
  on another vehicle cannot reach it.
- Isolator: ``u_{i-1}`` = the V2V control actually received (held between messages, or
  dropped, per the loss hypothesis). It explains V2V attacks, not a wrong mode.
- Noise: each vehicle's measurement noise (gap, speed, acceleration) is estimated from its
  own log (third differences, median absolute deviation), accelerometer and relative speed
  biases from kinematic consistency (``v' = a``, ``h' = v_{i-1} - v_i``, which no attack on
  the controller breaks). The residual's standard deviation follows exactly from the
  filter's discrete Lyapunov equation, and the threshold from a false-alarm **rate** (per
  vehicle-hour) through the rate of up-crossings of the sampled Gaussian process. A floor
  (``min_deviation_mps2``) stands for what noise does not explain (model error, unmodelled
  disturbances): below it no departure is called an attack.
- Slow parts (issue 9): a slowly varying acceleration disturbance ``d`` (road grade, wind)
  reaches ``rho`` as ``c d`` (``c = 1 + T k_dd / Sigma``, 11 on the highway), and so does
  the error of the estimated accelerometer bias. The detector tests ``rho`` minus a lagged
  baseline (:mod:`forensic.sequential_test`); the disturbance's level is estimated from the
  platoon's own equation errors (median over the followers) and what the baseline leaves of
  it enters the noise; a **CUSUM** on the same detrended ``rho`` adds up small persistent
  anomalies that never cross a per-sample threshold. Each test gets an equal share of the
  false-alarm rate. With ``scale_to_residuals``, where the residuals are noisier than the
  noise model says (median over the followers), every threshold is raised by that factor.

The statistic written as ``r_c`` is the largest ratio of a test's value to its threshold, and
``psi`` the isolator's residual over its threshold (so ``J_DS = J_IS = 1`` by default; a
user's ``J_DS`` scales the derived thresholds).
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from forensic.control_law import LawCoefficients, NoiseOptions, law_coefficients
from forensic.link_kernel import median_of, nan_to_num, since_last
from forensic.link_tests import LinkResult, link_tests
from forensic.model import PlatoonModel
from forensic.model_uncertainty import model_uncertainty_terms
from forensic.noise_estimation import (
    NoiseEstimate,
    blend_weights,
    estimate_noise,
    json_float,
    kinematic_disturbance,
    noise_report,
    noise_scale,
    robust_sigma,
    upcrossing_threshold,
)
from forensic.sequential_test import (
    correlation_samples,
    cusum_statistic,
    cusum_threshold,
    detrended_disturbance,
    lagged_baseline_and_weights,
    slow_disturbance,
)
from forensic.state_filter import StateVariableFilter, filter_signals

__all__ = ["BatchFlags", "ControlResidualResult", "LawCoefficients", "NoiseEstimate", "NoiseOptions", "StateVariableFilter",
           "batch_flags", "blend_weights", "control_residuals", "estimate_noise", "kinematic_disturbance", "law_coefficients",
           "robust_sigma", "upcrossing_threshold"]

#: The slow disturbance assumed for a log whose followers are too few or too short to show
#: it, std m/s^2 (what :class:`forensic.self_calibration.SelfCalibrationOptions` assumes).
FALLBACK_DISTURBANCE_MPS2 = 0.01


# --------------------------------------------------------------------------------------
# The bank
# --------------------------------------------------------------------------------------

@dataclass
class ControlResidualResult:
    """Everything :func:`run_control_residual` computes, time first.

    Attributes:
        deviation_mps2: (K, B, n) detector equation error ``rho`` (NaN where not evaluated).
        iso_deviation_mps2: (K, B, n) isolator equation error (both loss hypotheses: the
            one closer to 0), NaN where not evaluated.
        evaluated: (K, B, n) residuals evaluated (data present, filter settled).
        present: (K, B, n) own and predecessor data present.
        restart: (K, B, n) the filter (re)starts here.
        statistic: (K, B, n) the detection statistic, in units of its threshold: the largest
            of ``|rho - baseline| / j`` over the filters and the sequential test's ratio.
        sequential: (K, B, n) the CUSUM over its threshold (NaN where not tested), or None
            when the sequential test is off.
        j_det_mps2, j_iso_mps2: (K, B, n) each sample's threshold in m/s^2 (its mode's).
        noise: per run, the estimated noise and the derived thresholds (JSON-ready).
        link: the V2V link tests (:mod:`forensic.link_tests`; their ratios are in
            ``statistic``), or None when both are off.
        tested_mps2: (K, B, n) what the shortest filter's threshold test compares with its
            threshold (``rho`` minus its lagged baseline, rescaled, with the sequential test
            on; NaN where not tested): :mod:`forensic.model_uncertainty` measures a law's
            model error on it.
    """

    deviation_mps2: np.ndarray
    iso_deviation_mps2: np.ndarray
    evaluated: np.ndarray
    present: np.ndarray
    restart: np.ndarray
    statistic: np.ndarray
    sequential: np.ndarray | None
    j_det_mps2: np.ndarray
    j_iso_mps2: np.ndarray
    noise: list[dict[str, Any]]
    link: LinkResult | None = None
    tested_mps2: np.ndarray | None = None


def _tm(x: np.ndarray) -> np.ndarray:
    """(B, K, ...) -> (K, B, ...) view."""
    return np.swapaxes(x, 0, 1)


def _comb(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Combine filter states (K, 3, B, n) with weights (3, n) or (3, B, n) -> (K, B, n)."""
    if w.ndim == 2:
        return np.einsum("kjbn,jn->kbn", X, w)
    return np.einsum("kjbn,jbn->kbn", X, w)


@dataclass(frozen=True)
class BatchFlags:
    """What :func:`control_residuals` decides from the whole batch, not per run: given to
    each block of a batch cut by runs (:mod:`forensic.control_segments`), every block's
    values are then those of one pass over the whole batch, bit for bit.

    Attributes:
        valid: every vehicle's kinematics are valid at every grid time.
        senders: the same for every sender (the leader and followers 1..n-1).
        present: every follower's and its predecessor's data are present everywhere.
        missing: some follower misses a V2V message somewhere.
    """

    valid: bool
    senders: bool
    present: bool
    missing: bool


def batch_flags(inputs: Any) -> BatchFlags:
    """The :class:`BatchFlags` of ``inputs`` (:class:`forensic.observer.BankInputs`)."""
    valid = inputs.valid & np.isfinite(inputs.speed_mps) & np.isfinite(inputs.accel_mps2)
    present = valid[:, :, 1:] & valid[:, :, :-1] & np.isfinite(inputs.gap_m[:, :, 1:])
    return BatchFlags(bool(valid.all()), bool(valid[:, :, :-1].all()), bool(present.all()),
                      bool(np.isnan(inputs.u_rx_mps2[:, :, 1:]).any()))


def _whole_log(t: np.ndarray, all_present: bool, missing: bool) -> Any:
    """The decisions of :func:`forensic.observer.recovered_control` for a batch's flags
    (None on a grid too short to have a step)."""
    from forensic.observer import WholeLog

    if t.size < 2:
        return None
    steps = np.diff(t)
    uniform = bool(np.max(np.abs(steps - steps[0])) <= 1e-9 * steps[0])
    return WholeLog(uniform, float(steps[0]), all_present, missing)


def control_residuals(inputs: Any, config: Any, flags: BatchFlags | None = None,
                      link_pool: Executor | None = None) -> ControlResidualResult:
    """Equation errors of every follower of every run, with their thresholds.

    One residual per filter time constant (``NoiseOptions.filter_tau_s``), each against its
    own threshold at an equal share of the false-alarm rate; the statistic is the largest
    ratio of a residual to its threshold.

    Args:
        inputs: :class:`forensic.observer.BankInputs` ((B, K, n+1) arrays on one grid).
        config: :class:`forensic.observer.BankConfig` (model, gap, loss policy, noise options).
        flags: what the whole batch decides, when ``inputs`` are a block of its runs
            (default: ``inputs``'s own, :func:`batch_flags`).
        link_pool: runs the link tests beside the detector (they need none of its
            results; the same values), else they run after it.

    Returns:
        The residuals and thresholds (see :class:`ControlResidualResult`); the
        ``deviation`` series and thresholds are those of the filter with the largest ratio.
    """
    from forensic.observer import hold_last, recovered_control

    opts: NoiseOptions = config.noise
    model: PlatoonModel = config.model
    B, K, n = inputs.shape
    t = np.asarray(inputs.t_s, dtype=float)
    valid = inputs.valid & np.isfinite(inputs.speed_mps) & np.isfinite(inputs.accel_mps2)
    gap = np.where(valid, inputs.gap_m, np.nan)
    speed = np.where(valid, inputs.speed_mps, np.nan)
    accel = np.where(valid, inputs.accel_mps2, np.nan)
    est = estimate_noise(t, gap, speed, accel)
    # Biases are removed from the estimates of the true accelerations only: the controller
    # acted on the biased readings, so the measured terms keep them (noise_in_loop).
    accel_true = accel - est.accel_bias_mps2[:, None, :] if opts.bias_correction else accel
    rel_bias = est.rel_speed_bias_mps if opts.bias_correction else np.zeros((B, n))
    if not opts.noise_in_loop:
        accel = accel_true
    present = valid[:, :, 1:] & valid[:, :, :-1] & np.isfinite(gap[:, :, 1:])
    if flags is None:
        flags = BatchFlags(bool(valid.all()), bool(valid[:, :, :-1].all()), bool(present.all()),
                           bool(np.isnan(inputs.u_rx_mps2[:, :, 1:]).any()))
    long_step = np.concatenate([[False], np.diff(t) > config.gap_s]) if K else np.zeros(0, bool)
    restart = present.copy()
    restart[:, 1:] &= ~present[:, :-1] | long_step[None, 1:, None]

    # The control received (isolators), held or dropped while messages are missing; before
    # the first message, the control recovered from the predecessor's acceleration.
    sig = model.engine_time_constant_s
    u_rec = recovered_control(nan_to_num(accel), t, sig, valid, axis=1,
                              whole=_whole_log(t, flags.valid, flags.missing))[:, :, :-1]
    u_rec[:, :, 0] = np.nan_to_num(accel[:, :, 0])  # the leader's u_0 = a_0 (paper)
    rx = inputs.u_rx_mps2[:, :, 1:]
    missing = np.isnan(rx)
    held = hold_last(rx, axis=1)
    before_first = np.isnan(held)
    held = np.where(before_first, u_rec, held)
    dropped = np.where(before_first, u_rec, np.where(missing, 0.0, rx))
    received = {"hold": [held], "drop": [dropped], "either": [held, dropped]}[config.v2v_loss_resolved]
    if not flags.missing:
        received = [held]
    pred_speed = speed[:, :, :-1] if opts.noise_in_loop else speed[:, :, :-1] - rel_bias[:, None, :]
    own = [gap[:, :, 1:], speed[:, :, 1:], pred_speed]
    steps = np.diff(t)
    uniform = K > 1 and bool(np.max(np.abs(steps - steps[0])) <= 1e-6 * steps[0])  # to the ns
    simple = uniform and flags.present
    dt_med = median_of(steps) if K > 1 else 0.1
    modes = np.asarray(inputs.mode)  # (B, K)
    change = np.zeros((B, K), dtype=bool)
    change[:, 1:] = modes[:, 1:] != modes[:, :-1]
    event = _tm(restart) | _tm(change)[:, :, None]
    since_event = since_last(t, event)
    since_change = since_last(t, _tm(change)[:, :, None])  # (K, B, 1)
    s_gap, s_v, s_a = est.gap_m[:, 1:], est.speed_mps, est.accel_mps2
    seq_on = opts.sequential.enabled
    rate = opts.false_alarm_rate_per_h / (len(opts.taus) + int(seq_on) + opts.link.tests)
    tau_seq = min(opts.taus)
    seq_in: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    fixed_d = opts.sequential.disturbance_mps2
    scales: list[np.ndarray] = []
    sigma_d: np.ndarray | None = None if fixed_d is None else np.full(B, float(fixed_d))

    m_var, m_cov, m_rate = model_uncertainty_terms(model, n, dt_med, opts.sequential.baseline_s)
    best_ratio = np.full((K, B, n), -np.inf)
    rho = np.full((K, B, n), np.nan)
    rho_iso_best = np.full((K, B, n), np.nan)
    j_det = np.full((K, B, n), np.nan)
    j_iso = np.full((K, B, n), np.nan)
    evaluated = np.zeros((K, B, n), dtype=bool)
    per_tau: list[dict[str, Any]] = []
    tested_stat: np.ndarray | None = None
    kin_report: list[np.ndarray] = []

    def run_link() -> LinkResult | None:
        """The V2V link tests: what each follower received against its sender's own log (the
        control it applied, or its acceleration for an acceleration payload; a speed
        command is not a state of the sender: its content is not tested)."""
        payload = getattr(inputs, "payload_kind", "control")
        link_opts = opts.link if payload != "speed_command" else replace(opts.link, content=False)
        if not (link_opts.tests and K > 1):
            return None
        lags = np.zeros(n)
        if payload == "control":
            lags[1:] = [model.for_follower(i).engine_time_constant_s for i in range(1, n)]
        a_send = nan_to_num((accel_true if payload == "control" else accel)[:, :, :-1])  # a message carries the raw reading
        slope = recovered_control(a_send, t, 1.0, valid[:, :, :-1], axis=1,
                                  whole=_whole_log(t, flags.senders, flags.missing)) - a_send  # da/dt
        return link_tests(t, inputs.u_rx_mps2[:, :, 1:], a_send, a_send + lags * slope, lags, s_a[:, :-1], present,
                          restart, tau_seq, opts.settle_for(tau_seq), rate, opts.threshold_margin, link_opts,
                          all_present=flags.present)

    link_job = link_pool.submit(run_link) if link_pool is not None else None
    for tau in opts.taus:
        svf = StateVariableFilter(tau)
        # The leader's acceleration is its control u_0 (paper), an input that follower 1's
        # controller holds between samples like a message: zero-order hold, in column 0.
        X = filter_signals(svf, own, [accel, accel_true], received, [accel[:, :, 0], accel_true[:, :, 0]], t, restart,
                      simple)
        P, L1 = svf.stationary(dt_med, first_order=True)
        P_hold, L_hold = svf.hold_mismatch(dt_med)
        settled = (_tm(present) & (since_event >= opts.settle_for(tau) - 1e-9)
                   & (since_change >= opts.settle_after_mode_change(tau) - 1e-9))
        # The kinematic disturbance of every vehicle (leader included), from its own filtered
        # speed and acceleration: the followers' columns and the leader's (predecessor of 1).
        q_f = kinematic_disturbance(X.speed, X.accel, settled, P, s_v[:, 1:], s_a[:, 1:])
        q_0 = kinematic_disturbance(X.pred_speed[:, :, :, :1], X.pred_accel[:, :, :, :1], settled[:, :, :1], P,
                                    s_v[:, :1], s_a[:, :1])
        # Never trust a speed's derivative beyond ``min_kinematic_disturbance_mps2``.
        q_kin = np.maximum(np.concatenate([q_0, q_f], axis=1), opts.min_kinematic_disturbance_mps2**2)  # (B, n+1)
        kin_report.append(q_kin)
        r_t = np.full((K, B, n), np.nan)
        ri_t = np.full((K, B, n), np.nan)
        jd_t = np.full((K, B, n), np.nan)
        ji_t = np.full((K, B, n), np.nan)
        gd_t = np.full((K, B, n), np.nan)
        hs_t = np.full((K, B, n), np.nan)
        c_t = np.full((K, B, n), np.nan)
        thresholds: dict[str, dict[str, np.ndarray]] = {}
        pending: list[tuple[int, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        for m in sorted(model.modes):
            sel = _tm(modes == m)[:, :, None] & settled  # (K, B, n)
            coef = [law_coefficients(model, m, leader_predecessor=(i == 0), follower=i + 1,
                                     predecessor_engine_s=model.for_follower(i).engine_time_constant_s if i else None)
                    for i in range(n)]

            def vec(name: str, coef: list[LawCoefficients] = coef) -> np.ndarray:
                return np.stack([getattr(c, name) for c in coef], axis=-1)  # (3, n)

            # What the engine did (true accelerations): the accelerometer blended with the
            # speed's derivatives; what the controller measured: the recorded values.
            wa, wv, wq = np.empty((3, B, n)), np.empty((3, B, n)), np.empty((3, B, n))
            pa, pv, pq = np.empty((3, B, n)), np.empty((3, B, n)), np.empty((3, B, n))
            eo, ep = vec("engine_own"), vec("engine_pred")
            for i in range(n):
                wa[:, :, i], wv[:, :, i], wq[:, :, i] = blend_weights(
                    eo[:, i], P, s_a[:, i + 1], s_v[:, i + 1], q_kin[:, i + 1])
                if i == 0:  # the leader's control is its recorded acceleration (u_0 = a_0, paper)
                    pa[:, :, 0], pv[:, :, 0], pq[:, :, 0] = ep[:, :1], 0.0, 0.0
                    continue
                pa[:, :, i], pv[:, :, i], pq[:, :, i] = blend_weights(
                    ep[:, i], P, s_a[:, i], s_v[:, i], q_kin[:, i])
            # The residuals of a mode are kept where it is on and settled only: a mode the
            # segment never tests (the usual second mode of a drive) has its thresholds, not them.
            tested = bool(sel.any())
            if tested:
                meas = (_comb(X.accel, vec("measured_own_accel")) + _comb(X.speed, vec("own_speed"))
                        + _comb(X.gap, vec("gap")) + _comb(X.pred_speed, vec("pred_speed"))
                        + _comb(X.pred_accel, vec("measured_pred_accel")) + coef[0].constant)
                own_engine = _comb(X.true_accel, wa) + _comb(X.speed, wv)
                pred_engine = _comb(X.true_pred_accel, pa) + _comb(X.pred_speed, pv)
            for label in ("det", "iso"):
                if tested and label == "det":
                    r_t[sel] = (own_engine + meas + pred_engine)[sel]
                elif tested:
                    ff_u = np.array([cf.ff_u for cf in coef])  # (n,): 0 for an ACC
                    cands = [own_engine + meas - ff_u * Xr[:, 0] for Xr in X.received]
                    r = cands[0]
                    for c in cands[1:]:
                        r = np.where(np.abs(c) < np.abs(r), c, r)
                    ri_t[sel] = r[sel]
                # Variance of the residual under the estimated white noise, and its lag-one
                # correlation, channel by channel (B, n). In the loop (the controller acted on
                # the recorded values) the measured terms cancel against what the controller
                # did; only the estimates of the true accelerations carry noise.
                chans = [(s_a[:, 1:], wa), (s_v[:, 1:], wv), (np.sqrt(q_kin[:, 1:]), wq)]
                if label == "det":
                    chans += [(s_a[:, :-1], pa), (s_v[:, :-1], pv), (np.sqrt(q_kin[:, :-1]), pq)]
                    # The leader's recorded acceleration stands for the control follower 1
                    # received: its noise was not in the loop.
                if not opts.noise_in_loop:
                    def meas_w(name: str) -> np.ndarray:
                        return np.broadcast_to(vec(name)[:, None, :], (3, B, n))

                    chans = [(s_a[:, 1:], wa + meas_w("measured_own_accel")), (s_v[:, 1:], wv + meas_w("own_speed")),
                             (np.sqrt(q_kin[:, 1:]), wq), (s_gap, meas_w("gap")),
                             (s_v[:, :-1], (pv if label == "det" else 0.0) + meas_w("pred_speed")),
                             (s_a[:, :-1], (pa if label == "det" else 0.0) + meas_w("measured_pred_accel"))]
                    if label == "det":
                        chans.append((np.sqrt(q_kin[:, :-1]), pq))
                v0 = sum(sd**2 * np.einsum("jbn,jk,kbn->bn", w, P, w) for sd, w in chans)
                v1 = sum(sd**2 * np.einsum("jbn,jk,kbn->bn", w, L1, w) for sd, w in chans)
                if opts.noise_in_loop:
                    # The controller held each noisy reading over its step; the filter
                    # interpolates the recording: the difference stays in the residual.
                    held = [(s_a[:, 1:], "measured_own_accel"), (s_v[:, 1:], "own_speed"), (s_gap, "gap"),
                            (s_v[:, :-1], "pred_speed"), (s_a[:, :-1], "measured_pred_accel")]
                    for sd, name in held:
                        w_m = vec(name)
                        v0 = v0 + sd**2 * np.einsum("jn,jk,kn->n", w_m, P_hold, w_m)[None, :]
                        v1 = v1 + sd**2 * np.einsum("jn,jk,kn->n", w_m, L_hold, w_m)[None, :]
                c_law = np.array([float(cf.engine_own[0]) for cf in coef])  # c, signed (< 0 with k_dd < 0)
                pending.append((m, label, sel, np.abs(c_law), v0, v1))
                if label == "det":
                    c_t[sel] = np.broadcast_to(c_law[None, None, :], (K, B, n))[sel]
            if tested:  # the mode's residual terms: kept in r_t and ri_t
                del meas, own_engine, pred_engine, cands, r
        if sigma_d is None:
            # The slow disturbance, from the platoon's own equation errors (in units of d).
            est_d = slow_disturbance(r_t / c_t, settled, dt_med, opts.sequential.disturbance_tau_s)
            sigma_d = np.where(np.isfinite(est_d), est_d, FALLBACK_DISTURBANCE_MPS2)
        if seq_on:
            # Against the lagged baseline: the slow part (the bias estimate's error and the
            # disturbance, both weighted by c) is not an attack. The baseline is kept in units
            # of the disturbance (rho / |c|), so it carries over a change of mode_ref (whose c
            # differs) instead of restarting blind; it restarts after a data gap, and nothing
            # is tested before it has ``warmup_s`` of data.
            base, w2 = lagged_baseline_and_weights(r_t / c_t, settled, _tm(restart), dt_med, opts.sequential)
            base = base * c_t
            # The baseline's own noise: early in a segment it is the mean of a few seconds
            # (its variance n_c w2 of the residual's, at most 1); r_test is scaled back to
            # the residual's stationary noise so the thresholds below hold from the start.
            r_test = (r_t - base) / np.sqrt(1.0 + np.minimum(1.0, correlation_samples(tau, dt_med) * w2))
        else:
            r_test = r_t

        def modelled(label: str, c_abs: np.ndarray, v0: np.ndarray, v1: np.ndarray,
                     sigma_d: np.ndarray = sigma_d) -> tuple[np.ndarray, ...]:
            """(variance, lag-one covariance, disturbance variance, its CUSUM rate), (B, n) each."""
            # The slow disturbance ``c d``: what the baseline leaves of it (the detector's
            # tests with the sequential test on), all of it otherwise.
            f_var, f_rate = detrended_disturbance(dt_med, opts.sequential) if seq_on and label == "det" else (1.0, 0.0)
            z2 = (c_abs[None, :] * sigma_d[:, None]) ** 2  # (B, n)
            # The identified law's stated model uncertainty (forensic.model_uncertainty): its
            # equation error beyond the noise, with its correlation, enters like noise.
            return (v0 + z2 * f_var + m_var[None, :], v1 + z2 * f_var + m_cov[None, :],
                    z2 * f_rate + m_rate[None, :])

        # What the noise model misses (the engine's response within a step to a controller
        # acting on noisy readings, model error): the detector's residual against its modelled
        # standard deviation, robustly per follower, the median over the followers; never < 1.
        sd_t = np.full((K, B, n), np.nan)
        for _m, label, sel, c_abs, v0, v1 in pending:
            if label == "det":
                sd_t[sel] = np.broadcast_to(np.sqrt(modelled(label, c_abs, v0, v1)[0])[None], (K, B, n))[sel]
        long_log = opts.scale_from_s is not None and K > 1 and float(t[-1] - t[0]) >= opts.scale_from_s
        scale = (noise_scale(r_test / sd_t, settled, min_samples=int(10.0 / dt_med))
                 if opts.scale_to_residuals or long_log
                 else np.ones(B))
        for m, label, sel, c_abs, v0, v1 in pending:
            out = thresholds.setdefault(str(m), {})
            var, cov1, rate_d = modelled(label, c_abs, v0, v1)
            sd_r = np.sqrt(var) * scale[:, None]
            corr = np.where(var > 0, cov1 / np.where(var > 0, var, 1.0), 0.0)
            gamma = np.vectorize(lambda c: upcrossing_threshold(rate, dt_med, c))(corr)
            j = np.maximum(opts.threshold_margin * gamma * sd_r, opts.min_deviation_mps2)
            out[f"sigma_{label}"], out[f"gamma_{label}"], out[f"j_{label}"] = sd_r, gamma, j
            if seq_on and label == "det":
                # The CUSUM's threshold: sums of the normalised error z = rho gamma / j grow
                # with variance rate n_c (the filtered noise, at least the floor's) plus
                # what the baseline leaves of the disturbance.
                n_c = correlation_samples(tau_seq, dt_med)
                s2 = (opts.threshold_margin * gamma / j) ** 2 * (v0 * n_c + rate_d) * scale[:, None] ** 2
                h = np.vectorize(lambda v: cusum_threshold(rate, dt_med, opts.sequential.drift_sigma,
                                                           float(f"{v:.3g}")))(np.maximum(s2, n_c))
                out["cusum_h"] = h
                hs_t[sel] = np.broadcast_to(h[None], (K, B, n))[sel]
            (jd_t if label == "det" else ji_t)[sel] = np.broadcast_to(j[None], (K, B, n))[sel]
            if label == "det":
                gd_t[sel] = np.broadcast_to(gamma[None], (K, B, n))[sel]
        scales.append(scale)
        ratio = np.abs(r_test) / jd_t
        finite_ratio = nan_to_num(ratio, nan=-np.inf)
        take = finite_ratio > best_ratio
        best_ratio = np.where(take, finite_ratio, best_ratio)
        # The isolator's statistic: the smallest ratio over filters that are settled (a V2I
        # flag needs every filter to miss the received control).
        iso_ratio = np.abs(ri_t) / ji_t
        if not per_tau:
            rho_iso_best = ri_t.copy()
            iso_best = iso_ratio
            j_iso = ji_t.copy()
        else:
            better = np.isfinite(iso_ratio) & ~(np.nan_to_num(iso_best, nan=np.inf) <= iso_ratio)
            rho_iso_best = np.where(better, ri_t, rho_iso_best)
            j_iso = np.where(better, ji_t, j_iso)
            iso_best = np.where(better, iso_ratio, iso_best)
        rho = np.where(take, r_t, rho)
        j_det = np.where(take, jd_t, j_det)
        evaluated |= settled
        per_tau.append({"tau_s": tau, "thresholds": thresholds})
        if tau == tau_seq:
            tested_stat = np.where(settled, r_test, np.nan)
        if seq_on and tau == tau_seq:
            # The sequential test's noise scale is the threshold test's (margin and floor
            # included): sigma = j / gamma.
            seq_in = (r_test * gd_t / jd_t, settled & np.isfinite(base), hs_t)
        # This filter's states and series, once taken: not kept under the link tests' peak
        # (which may run beside the detector, on ``link_pool``).
        del X, r_t, ri_t, jd_t, ji_t, gd_t, hs_t, c_t, sd_t, ratio, finite_ratio, take, iso_ratio, r_test, settled
        del pending
        if seq_on:
            del base, w2
    del own, received, dropped, u_rec, held, since_event, since_change

    statistic = np.where(np.isfinite(best_ratio), best_ratio, np.nan)
    sequential = None
    seq_report: dict[str, Any] | None = None
    if seq_in is not None:
        stat = cusum_statistic(seq_in[0], seq_in[1], event, opts.sequential.drift_sigma)
        sequential = stat / seq_in[2]
        statistic = np.fmax(statistic, sequential)
        seq_report = {"tau_s": tau_seq, "correlation_samples": json_float(correlation_samples(tau_seq, dt_med)),
                      "drift_sigma": opts.sequential.drift_sigma, "false_alarm_rate_per_h": json_float(rate)}

    link = link_job.result() if link_job is not None else run_link()
    if link is not None:
        for extra in (link.content_ratio, link.outage_ratio):
            if extra is not None:
                statistic = np.fmax(statistic, extra)
                evaluated |= np.isfinite(extra)

    noise = noise_report(est, rel_bias, np.max(kin_report, axis=0), per_tau, dt_med, B, n)
    for b, run in enumerate(noise):
        run["noise_scale"] = json_float(max(sc[b] for sc in scales))
        run["disturbance_mps2"] = json_float(sigma_d[b]) if sigma_d is not None else None
        run["disturbance_source"] = "estimated" if fixed_d is None else "given"
        if seq_report is not None:
            run["sequential"] = seq_report
        if link is not None:
            run["link"] = link.report[b]
    return ControlResidualResult(rho, rho_iso_best, evaluated, _tm(present), _tm(restart), statistic, sequential,
                                 j_det, j_iso, noise, link, tested_stat)
