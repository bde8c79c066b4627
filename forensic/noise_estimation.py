"""Each vehicle's noise from its own samples, and what it does to a filtered residual.

- :func:`robust_sigma`, :func:`estimate_noise`: white-noise levels from third differences
  (median absolute deviation), accelerometer and relative speed biases from kinematic
  consistency (``v' = a``, ``h' = v_{i-1} - v_i``).
- :func:`kinematic_disturbance`: a disturbance of the speed dynamics beyond what the noise
  explains; :func:`blend_weights`: the noise-optimal mix of an accelerometer and a speed's
  derivatives.
- :func:`upcrossing_threshold`: the level a sampled Gaussian sequence leaves at a given rate.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.integrate import quad
from scipy.optimize import brentq
from scipy.special import ndtr

from forensic.link_kernel import nan_to_num

#: Robust scale of a Gaussian from the median absolute deviation.
_MAD_TO_SIGMA = 1.4826
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)
#: Third differences of white noise: variance 1 + 9 + 9 + 1 = 20 times the noise variance.
_D3_GAIN = np.sqrt(20.0)


# --------------------------------------------------------------------------------------
# Noise and bias estimation
# --------------------------------------------------------------------------------------

@dataclass
class NoiseEstimate:
    """Each vehicle's measurement noise and biases, estimated from its own samples.

    Attributes:
        gap_m, speed_mps, accel_mps2: (B, n+1) noise standard deviations (column 0, the
            leader, has no gap: 0).
        accel_bias_mps2: (B, n+1) accelerometer bias (mean measured acceleration minus the
            mean rate of change of the measured speed).
        rel_speed_bias_mps: (B, n) bias of ``v_{i-1} - v_i`` (mean measured speed difference
            minus the mean rate of change of the measured gap), for followers 1..n.
    """

    gap_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    accel_bias_mps2: np.ndarray
    rel_speed_bias_mps: np.ndarray


def nanmedian(x: np.ndarray, axis: int, keepdims: bool = False) -> np.ndarray:
    """``np.nanmedian(x, axis, keepdims=keepdims)``, the same values (NaN for an all-NaN
    slice, without a warning, so with no filter of warnings: safe in threads), faster: each
    slice's values other than NaN, its middle order statistics by a compiled selection
    (:func:`forensic.link_kernel.nanmedian_rows`), their mean as ``np.median`` takes it. (A
    median of zeros may differ from numpy's in the sign of the zero, which no caller sees:
    each takes absolute values or squares of differences from it.)"""
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return x.copy() if not np.isnan(x) else np.array(np.nan)
    from forensic.link_kernel import nanmedian_rows

    rows = np.ascontiguousarray(np.moveaxis(x, axis, -1))
    result = nanmedian_rows(rows.reshape(-1, rows.shape[-1])).reshape(rows.shape[:-1])
    return np.expand_dims(result, axis) if keepdims else result


def robust_sigma(x: np.ndarray, axis: int = 1) -> np.ndarray:
    """White-noise standard deviation of ``x`` (NaN where absent) from its third differences.

    Args:
        x: samples with time along ``axis``.

    Returns:
        ``1.4826 MAD(Delta^3 x) / sqrt(20)`` with the time axis removed (0 with fewer than
        8 finite differences). A smooth signal adds little: its third difference is of the
        order of ``dt^3`` times its third derivative.
    """
    d3 = np.diff(x, n=3, axis=axis)
    # Columns without data (the leader's gap): NaN, then 0.
    med = nanmedian(d3, axis=axis, keepdims=True)
    mad = nanmedian(np.abs(d3 - med), axis=axis)
    count = np.isfinite(d3).sum(axis=axis)
    return np.where(count >= 8, np.nan_to_num(mad) * _MAD_TO_SIGMA / _D3_GAIN, 0.0)


def _integral_slope(rate: np.ndarray, level: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Mean of ``rate`` minus the mean slope of ``level`` over each column's finite span.

    Arrays (B, K, m), time along axis 1; uses the trapezoidal integral over samples where
    both are finite and consecutive. Returns (B, m) (0 where under 2 s of data).
    """
    ok = np.isfinite(rate) & np.isfinite(level)
    pair = ok[:, 1:] & ok[:, :-1]
    dt = np.diff(t_s)[None, :, None]
    r = nan_to_num(rate)
    lv = nan_to_num(level)
    span = np.where(pair, dt, 0.0).sum(axis=1)
    integral = np.where(pair, 0.5 * (r[:, 1:] + r[:, :-1]) * dt, 0.0).sum(axis=1)
    change = np.where(pair, lv[:, 1:] - lv[:, :-1], 0.0).sum(axis=1)
    with np.errstate(all="ignore"):
        bias = (integral - change) / span
    return np.where(span >= 2.0, bias, 0.0)


def estimate_noise(t_s: np.ndarray, gap_m: np.ndarray, speed_mps: np.ndarray,
                   accel_mps2: np.ndarray) -> NoiseEstimate:
    """Estimate every vehicle's noise levels and biases from its own samples.

    Args:
        t_s: (K,) sample times, s.
        gap_m, speed_mps, accel_mps2: (B, K, n+1) measurements (NaN where absent).

    Returns:
        The estimate; biases from kinematic consistency, which an attack on a controller
        does not break (it changes what the vehicle does, not how its sensors relate).
    """
    gap = np.asarray(gap_m, dtype=float).copy()
    gap[:, :, 0] = np.nan
    accel_bias = _integral_slope(accel_mps2, speed_mps, t_s)
    rel = speed_mps[:, :, :-1] - speed_mps[:, :, 1:]
    rel_bias = _integral_slope(rel, gap[:, :, 1:], t_s)
    return NoiseEstimate(robust_sigma(gap), robust_sigma(speed_mps), robust_sigma(accel_mps2),
                         accel_bias, rel_bias)


# --------------------------------------------------------------------------------------
# Thresholds from a false-alarm rate
# --------------------------------------------------------------------------------------

def upcrossing_threshold(rate_per_h: float, dt_s: float, lag1_corr: float) -> float:
    """The level ``gamma`` (in standard deviations) that a stationary Gaussian sequence
    sampled every ``dt_s`` leaves ``|z| <= gamma`` at ``rate_per_h`` times an hour.

    Per sample, ``P(|z_k| > gamma, |z_{k-1}| <= gamma) = 2 (Q(gamma) - P(z_k > gamma,
    z_{k-1} > gamma))`` for lag-one correlation ``lag1_corr`` (the two tails are disjoint
    for the levels of interest). Solved on [1, 12] (Brent).
    """
    return _upcrossing_threshold(float(rate_per_h), float(dt_s), float(np.floor(lag1_corr * 1000.0) / 1000.0))


@functools.lru_cache(maxsize=4096)
def _upcrossing_threshold(rate_per_h: float, dt_s: float, c: float) -> float:
    """:func:`upcrossing_threshold` with the correlation rounded down to 1e-3 (conservative:
    less correlation, more crossings)."""
    per_sample = rate_per_h * dt_s / 3600.0
    c = min(max(c, -0.999), 0.999999)
    s = np.sqrt(1.0 - c * c)

    def entries(g: float) -> float:
        # P(z_{k-1} <= g < z_k) = int_{-inf}^{g} phi(x) Q((g - c x) / s) dx, integrated
        # directly (the difference of two tail probabilities cancels badly when c -> 1).
        val, _ = quad(lambda x: np.exp(-0.5 * x * x) * _INV_SQRT_2PI * ndtr((c * x - g) / s), g - 40.0, g,
                      limit=200, points=[g - s])
        return 2.0 * val

    if entries(1.0) <= per_sample:
        return 1.0
    return float(brentq(lambda g: np.log(entries(g)) - np.log(per_sample), 1.0, 12.0, xtol=1e-6))


def blend_weights(coef: np.ndarray, P: np.ndarray, sigma_accel: np.ndarray, sigma_speed: np.ndarray,
                  kinematic_q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights on a vehicle's filtered acceleration and speed states that estimate
    ``coef . [a, a', a'']`` with the least noise.

    ``a`` and ``a'`` are measured twice, as the filtered acceleration and as the derivatives
    of the filtered speed (``a = v'``); the mix ``lambda_j a^(j) + (1 - lambda_j) v^(j+1)``
    (``j`` = 0, 1; ``a''`` from the acceleration only) minimises the variance from the
    accelerometer's noise, the speed's noise and the kinematic inconsistency ``v' - a``
    (a disturbance of the speed dynamics, of white-noise variance ``kinematic_q`` per sample).

    Args:
        coef: (3,) coefficients on ``[a, a', a'']``.
        P: (3, 3) filter-state covariance for unit white input.
        sigma_accel, sigma_speed, kinematic_q: (M,) noise levels (m/s^2, m/s, (m/s^2)^2)
            of M vehicles.

    Returns:
        ``(w_accel, w_speed, w_kinematic)``: (3, M) weights on the acceleration states, on
        the speed states ``[v, v', v'']``, and the weights through which the kinematic
        disturbance enters (for the variance).
    """
    c0, c1, c2 = (float(x) for x in coef)
    a0, b0, q0 = np.array([0.0, 0.0, c2]), np.array([0.0, c0, c1]), np.array([c0, c1, 0.0])
    Da = np.array([[c0, 0.0], [0.0, c1], [0.0, 0.0]])
    Dv = np.array([[0.0, 0.0], [-c0, 0.0], [0.0, -c1]])
    Dq = np.array([[-c0, 0.0], [0.0, -c1], [0.0, 0.0]])
    sa2 = np.maximum(np.asarray(sigma_accel, dtype=float), 1e-6) ** 2
    sv2 = np.maximum(np.asarray(sigma_speed, dtype=float), 1e-6) ** 2
    q = np.maximum(np.asarray(kinematic_q, dtype=float), 0.0)
    M = sa2.size
    wa, wv, wq = np.empty((3, M)), np.empty((3, M)), np.empty((3, M))
    for m in range(M):
        Hm = sa2[m] * Da.T @ P @ Da + sv2[m] * Dv.T @ P @ Dv + q[m] * Dq.T @ P @ Dq
        g = sa2[m] * Da.T @ P @ a0 + sv2[m] * Dv.T @ P @ b0 + q[m] * Dq.T @ P @ q0
        lam = np.clip(np.linalg.lstsq(Hm, -g, rcond=None)[0], 0.0, 1.0)
        wa[:, m], wv[:, m], wq[:, m] = a0 + Da @ lam, b0 + Dv @ lam, q0 + Dq @ lam
    return wa, wv, wq


def kinematic_disturbance(speed_states: np.ndarray, accel_states: np.ndarray, ok: np.ndarray, P: np.ndarray,
                          sigma_speed: np.ndarray, sigma_accel: np.ndarray) -> np.ndarray:
    """White-noise variance per sample of a disturbance of the speed dynamics (``v' = a + w``),
    from the filtered ``v' - a`` beyond what the measurement noise explains.

    Args:
        speed_states, accel_states: (K, 3, B, m) filtered speed and acceleration.
        ok: (K, B, m) samples to use.
        P: (3, 3) filter-state covariance for unit white input.
        sigma_speed, sigma_accel: (B, m) measurement noise.

    Returns:
        (B, m) variance (0 when the measurement noise explains it all).
    """
    k = np.where(ok, speed_states[:, 1] - accel_states[:, 0], np.nan)
    med = nanmedian(k, axis=0)
    # The root mean square about the median, not a robust scale: the disturbance of a
    # real drive is intermittent (large while the vehicle accelerates hard), and its tails
    # are what a residual leaning on the speed's derivative must allow for. No attack on a
    # controller breaks v' = a, so nothing here needs to be robust to one. (``np.nanmean``
    # as numpy computes it, without its warning for an empty column: NaN.)
    sq = (k - med) ** 2
    gone = np.isnan(sq)
    with np.errstate(invalid="ignore", divide="ignore"):
        sd = np.sqrt(np.sum(np.where(gone, 0.0, sq), axis=0) / np.sum(~gone, axis=0))
    predicted = sigma_speed**2 * P[1, 1] + sigma_accel**2 * P[0, 0]
    return np.nan_to_num(np.maximum(sd**2 - predicted, 0.0) / P[0, 0])




def noise_scale(x: np.ndarray, ok: np.ndarray, min_samples: int = 100) -> np.ndarray:
    """How much noisier than modelled a platoon's residuals are: (B,), never below 1.

    Args:
        x: (K, B, n) residuals over their modelled standard deviation.
        ok: (K, B, n) samples to use.
        min_samples: a follower counts with at least this many samples.

    Returns:
        Per run, the median over the followers of each one's robust standard deviation of
        ``x`` (median absolute deviation), or 1 where it is below 1 or no follower counts.
        A minority of attacked followers does not move it.
    """
    from forensic.link_kernel import nanmedian_rows  # np.median's values (no NaN here), compiled

    K, B, n = x.shape
    out = np.ones(B)
    use = ok & np.isfinite(x)
    for b in range(B):
        sds = []
        for i in range(n):
            v = x[use[:, b, i], b, i]
            if v.size >= min_samples:
                med = nanmedian_rows(v[None])[0]
                sds.append(_MAD_TO_SIGMA * float(nanmedian_rows(np.abs(v - med)[None])[0]))
        if sds:
            out[b] = max(1.0, float(np.median(sds)))
    return out


def noise_report(est: NoiseEstimate, rel_bias: np.ndarray, q_kin: np.ndarray, per_tau: list[dict[str, Any]],
                  dt_s: float,
                  B: int, n: int) -> list[dict[str, Any]]:
    """Per run, the estimated noise of every vehicle and its derived thresholds (JSON-ready).

    Args:
        est: the noise estimate; rel_bias: (B, n) relative speed biases; q_kin: (B, n+1)
        kinematic disturbance variances; per_tau: each filter's time constant and its
        thresholds per mode ((B, n) arrays); dt_s: the sample period, s.
    """
    out = []
    for b in range(B):
        vehicles = []
        for i in range(n):
            filters = []
            for pt in per_tau:
                filters.append({"tau_s": pt["tau_s"], "modes": {
                    m: {"sigma_rho_mps2": json_float(o["sigma_det"][b, i]), "gamma": json_float(o["gamma_det"][b, i]),
                        "threshold_mps2": json_float(o["j_det"][b, i]), "sigma_rho_iso_mps2": json_float(o["sigma_iso"][b, i]),
                        "threshold_iso_mps2": json_float(o["j_iso"][b, i]),
                        **({"cusum_threshold": json_float(o["cusum_h"][b, i])} if "cusum_h" in o else {})}
                    for m, o in pt["thresholds"].items()}})
            vehicles.append({
                "index": i + 1, "sigma_gap_m": json_float(est.gap_m[b, i + 1]), "sigma_speed_mps": json_float(est.speed_mps[b, i + 1]),
                "sigma_accel_mps2": json_float(est.accel_mps2[b, i + 1]), "accel_bias_mps2": json_float(est.accel_bias_mps2[b, i + 1]),
                "rel_speed_bias_mps": json_float(rel_bias[b, i]),
                "kinematic_disturbance_mps2": json_float(np.sqrt(q_kin[b, i + 1])), "filters": filters})
        out.append({"leader": {"sigma_speed_mps": json_float(est.speed_mps[b, 0]), "sigma_accel_mps2": json_float(est.accel_mps2[b, 0]),
                               "accel_bias_mps2": json_float(est.accel_bias_mps2[b, 0]),
                               "kinematic_disturbance_mps2": json_float(np.sqrt(q_kin[b, 0]))},
                    "vehicles": vehicles, "sample_period_s": json_float(dt_s)})
    return out


def json_float(x: float) -> float:
    """A JSON-stable float (6 significant digits)."""
    return float(f"{float(x):.6g}")
