"""A sequential test on the equation error: CUSUM against a disturbance-tracking baseline.

The threshold test of :mod:`forensic.control_residual` compares each sample of the filtered
equation error ``rho`` with a level; a small persistent anomaly (an FDI offset of 0.2 m/s^2
on the V2V link shifts ``rho`` by 0.2 m/s^2 on a noise of 0.1-0.2 m/s^2) never crosses it.
A cumulative sum does: it adds up the evidence sample after sample. Two things in a real log
shift ``rho`` slowly without any attack and would make a plain CUSUM fire: the error of the
estimated accelerometer bias (weighted by the law's ``c = 1 + T k_dd / Sigma``, 11 on the
highway) and a slowly varying acceleration disturbance (road grade, wind; it reaches ``rho``
as ``c d``). So the CUSUM runs on the deviation from a **baseline**: an exponential average
of ``rho`` with time constant ``baseline_s`` that lags the test by ``guard_s`` (an anomaly
that starts now is not in the baseline for the first ``guard_s``, and is absorbed over
``baseline_s``: slower drifts are the disturbance's).

Statistic, per follower (``z`` = the deviation over its noise standard deviation)::

    b_k   = EWMA_{baseline_s}(rho_{k - G}) / sigma_k,   G = guard_s / dt
    z_k   = rho_k / sigma_k - b_k
    S+_k  = max(0, S+_{k-1} + z_k - nu),   S-_k = max(0, S-_{k-1} - z_k - nu)
    stat  = max(S+, S-) / h

restarted after a data gap or a change of ``mode_ref`` (the baseline too; the test waits
``warmup_s`` of baseline). The threshold ``h`` follows from the false-alarm rate: ``z`` is
the sampled filtered noise, whose sums grow like a Brownian motion of variance rate
``n_c`` per sample (``n_c = 16 tau / (3 dt)``, the integral time of a third-order
state-variable filter's output, :func:`correlation_samples`; derivative states add nothing
to long sums); the average run length of a two-sided CUSUM on it (Siegmund's formula) is
set to one false alarm per ``1 / rate`` hours (:func:`cusum_threshold`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import brentq

from forensic.link_kernel import nan_to_num

__all__ = ["SequentialOptions", "correlation_samples", "cusum_statistic", "cusum_threshold", "detrended_disturbance",
           "lagged_baseline", "lagged_baseline_and_weights", "slow_disturbance"]


@dataclass(frozen=True)
class SequentialOptions:
    """Settings of the CUSUM on the equation error.

    Attributes:
        enabled: run the sequential test (its share of the false-alarm rate is then
            taken from the threshold tests' budget).
        baseline_s: time constant of the baseline (the disturbance's and the bias
            error's slow part), s.
        guard_s: lag of the baseline behind the test, s.
        drift_sigma: CUSUM reference value ``nu``, in standard deviations of the
            filtered equation error per sample (half the smallest shift it is tuned for).
        warmup_s: baseline data needed after a start, a gap or a mode change before the
            test runs, s.
        disturbance_mps2: the slowly varying acceleration disturbance (road grade, wind),
            std m/s^2; None (default): estimated from the log, the median over the
            followers of the slow part of their equation errors (:func:`slow_disturbance`).
            It reaches the equation error as ``c d``; what the baseline leaves of it is added
            to the noise of both tests (all of it to the isolator's).
        disturbance_tau_s: its correlation time, s (assumed).
    """

    enabled: bool = True
    baseline_s: float = 20.0
    guard_s: float = 3.0
    drift_sigma: float = 0.5
    warmup_s: float = 5.0
    disturbance_mps2: float | None = None
    disturbance_tau_s: float = 20.0

    def validate(self) -> list[str]:
        """Problems with the settings, as messages (empty when valid)."""
        bad = []
        for name in ("baseline_s", "drift_sigma", "warmup_s", "disturbance_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad.append(f"sequential {name} must be > 0, got {v!r}")
        if not (isinstance(self.guard_s, (int, float)) and math.isfinite(self.guard_s) and self.guard_s >= 0):
            bad.append(f"sequential guard_s must be >= 0, got {self.guard_s!r}")
        d = self.disturbance_mps2
        if d is not None and not (isinstance(d, (int, float)) and math.isfinite(d) and d >= 0):
            bad.append(f"sequential disturbance_mps2 must be >= 0, got {d!r}")
        return bad

    def to_json(self) -> dict[str, Any]:
        return {"enabled": self.enabled, "test": "two-sided CUSUM on rho minus a lagged EWMA baseline",
                "baseline_s": self.baseline_s, "guard_s": self.guard_s, "drift_sigma": self.drift_sigma,
                "warmup_s": self.warmup_s,
                "disturbance_mps2": "estimated" if self.disturbance_mps2 is None else self.disturbance_mps2,
                "assumed_disturbance_tau_s": self.disturbance_tau_s}


def correlation_samples(tau_s: float, dt_s: float) -> float:
    """Integral correlation time, in samples, of white noise through ``1 / (tau s + 1)^3``.

    ``(int h)^2 / int h^2`` with ``h(t) = t^2 exp(-t / tau) / (2 tau^3)``: ``16 tau / 3``
    seconds; never below one sample.
    """
    return max(1.0, 16.0 * tau_s / (3.0 * dt_s))


@functools.lru_cache(maxsize=256)
def cusum_threshold(rate_per_h: float, dt_s: float, drift: float, variance_rate: float) -> float:
    """Threshold ``h`` of a two-sided CUSUM with one false alarm per ``1 / rate_per_h`` hours.

    The increments are modelled as a Brownian motion with drift ``-drift`` and variance
    ``variance_rate`` per sample; Siegmund's average run length of one side,
    ``ARL = (exp(2 nu h / s2) - 1 - 2 nu h / s2) / (2 nu^2 / s2)`` samples, halves for two.

    Args:
        rate_per_h: target false alarms per hour (> 0).
        dt_s: sample period, s.
        drift: the reference value ``nu`` (> 0), per sample.
        variance_rate: ``s2``, variance of the sum per sample (> 0).
    """
    arl_target = 2.0 * 3600.0 / (rate_per_h * dt_s)  # samples, one side

    def arl(h: float) -> float:
        x = 2.0 * drift * h / variance_rate
        return (math.expm1(x) - x) / (2.0 * drift**2 / variance_rate) - arl_target

    hi = 1.0
    while arl(hi) < 0:
        hi *= 2.0
    return float(brentq(arl, 0.0, hi, xtol=1e-9 * hi))


def _detrend_response(dt_s: float, opts: SequentialOptions) -> np.ndarray:
    """Impulse response of ``x - lagged_baseline(x)`` at steady state (length ~ guard + 8 baselines)."""
    guard = int(round(opts.guard_s / dt_s))
    alpha = min(1.0, dt_s / opts.baseline_s)
    n = guard + int(math.ceil(8.0 * opts.baseline_s / dt_s)) + 1
    h = np.zeros(n)
    h[0] = 1.0
    lags = np.arange(guard, n)
    h[lags] -= alpha * (1.0 - alpha) ** (lags - guard)
    return h


@functools.lru_cache(maxsize=64)
def detrended_disturbance(dt_s: float, opts: SequentialOptions) -> tuple[float, float]:
    """What the baseline leaves of a unit slow disturbance in the equation error.

    A first-order Gauss-Markov process (std 1, correlation time ``disturbance_tau_s``)
    passes ``1 - lagged EWMA``; multiply by ``(c sigma_d)^2``.

    Returns:
        ``(variance, variance_rate)``: the per-sample variance of what remains, and the
        largest variance per sample of its sums over a quarter and a half of the baseline
        time constant (what the CUSUM accumulates).
    """
    sz2 = 1.0
    phi = math.exp(-dt_s / opts.disturbance_tau_s)

    def var_of(g: np.ndarray) -> float:
        a = np.correlate(g, g, mode="full")
        m = np.abs(np.arange(-(len(g) - 1), len(g)))
        return float(sz2 * np.sum(a * phi**m))

    h = _detrend_response(dt_s, opts)
    rates = []
    for frac in (0.25, 0.5):
        L = max(1, int(round(frac * opts.baseline_s / dt_s)))
        rates.append(var_of(np.convolve(h, np.ones(L))) / L)
    return var_of(h), max(rates)


def _baseline_kernel(x: np.ndarray, ok: np.ndarray, restart: np.ndarray, guard: int, alpha: float,
                     warm: int, out: np.ndarray, weight2: np.ndarray) -> None:
    """Lagged EWMA of ``x`` (K, N) into ``out`` (NaN before ``warm`` samples of it), and the
    sum of its squared weights into ``weight2`` (its variance over a white sample's)."""
    K, N = x.shape
    for j in range(N):
        base = 0.0
        v = 0.0
        nb = 0
        seg = 0  # first sample of the current segment
        for k in range(K):
            if restart[k, j]:
                base = 0.0
                v = 0.0
                nb = 0
                seg = k
            kb = k - guard
            if kb >= seg and ok[kb, j]:
                nb += 1
                w = 1.0 / nb
                if w < alpha:
                    w = alpha
                base += w * (x[kb, j] - base)
                v = (1.0 - w) * (1.0 - w) * v + w * w
            out[k, j] = base if nb >= warm else np.nan
            weight2[k, j] = v if nb >= warm else np.nan


def _cusum_kernel(z: np.ndarray, ok: np.ndarray, restart: np.ndarray, nu: float, out: np.ndarray) -> None:
    """Two-sided CUSUM ``max(S+, S-)`` of ``z`` (K, N) into ``out`` (NaN where not ``ok``)."""
    K, N = z.shape
    for j in range(N):
        sp = 0.0
        sm = 0.0
        for k in range(K):
            if restart[k, j]:
                sp = 0.0
                sm = 0.0
            if not ok[k, j]:
                out[k, j] = np.nan
                continue
            sp = max(0.0, sp + z[k, j] - nu)
            sm = max(0.0, sm - z[k, j] - nu)
            out[k, j] = max(sp, sm)


_COMPILED: dict[str, Any] = {}


def _compiled(name: str) -> Any:
    """The kernel ``name``, compiled with numba (cached on disk) on first use."""
    if name not in _COMPILED:
        fn: Any = {"baseline": _baseline_kernel, "cusum": _cusum_kernel}[name]
        try:
            import numba

            _COMPILED[name] = numba.njit(cache=True, nogil=True)(fn)
        except ImportError:  # pragma: no cover - numba is a dependency
            _COMPILED[name] = fn
    return _COMPILED[name]


def _flat(a: np.ndarray, dtype: type) -> np.ndarray:
    return np.ascontiguousarray(a.reshape(a.shape[0], -1), dtype=dtype)


def lagged_baseline(x: np.ndarray, ok: np.ndarray, restart: np.ndarray, dt_s: float,
                    opts: SequentialOptions) -> np.ndarray:
    """The baseline of ``x``: its EWMA (``baseline_s``) ``guard_s`` ago, within a segment.

    Args:
        x: (K, ...) samples, time first.
        ok: (K, ...) samples the baseline may use.
        restart: (K, ...) a new segment starts here (gap, mode change): the average restarts.
        dt_s: the sample period, s.
        opts: the settings.

    Returns:
        (K, ...) the baseline, NaN until ``warmup_s`` of samples entered it.
    """
    return lagged_baseline_and_weights(x, ok, restart, dt_s, opts)[0]


def lagged_baseline_and_weights(x: np.ndarray, ok: np.ndarray, restart: np.ndarray, dt_s: float,
                                opts: SequentialOptions) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lagged_baseline` and the sum of its squared weights (K, ...): the baseline's
    variance over one white sample's. Early in a segment the baseline is the mean of few
    samples and far noisier than at steady state (``alpha / (2 - alpha)``); for filtered
    noise of integral time ``n_c`` samples its variance is about ``min(1, n_c w2)`` times
    the signal's."""
    shape = x.shape
    X = _flat(nan_to_num(x), float)
    out = np.empty_like(X)
    w2 = np.empty_like(X)
    guard = int(round(opts.guard_s / dt_s))
    alpha = min(1.0, dt_s / opts.baseline_s)
    warm = max(1, int(round(opts.warmup_s / dt_s)))
    _compiled("baseline")(X, _flat(ok & np.isfinite(x), bool), _flat(restart, bool), guard, alpha, warm, out, w2)
    return out.reshape(shape), w2.reshape(shape)


def cusum_statistic(z: np.ndarray, ok: np.ndarray, restart: np.ndarray, drift: float) -> np.ndarray:
    """Two-sided CUSUM of ``z`` (time first), restarted at ``restart``.

    Returns:
        ``max(S+, S-)`` in units of ``z``, NaN where ``z`` is not ``ok`` or not finite.
    """
    shape = z.shape
    out = np.empty(_flat(z, float).shape)
    _compiled("cusum")(_flat(nan_to_num(z), float), _flat(ok & np.isfinite(z), bool), _flat(restart, bool),
                       float(drift), out)
    return out.reshape(shape)


def slow_disturbance(x: np.ndarray, ok: np.ndarray, dt_s: float, tau_d_s: float, window_s: float = 4.0,
                     min_coverage_s: float = 20.0) -> np.ndarray:
    """Std of the slow disturbance from the equation errors of a platoon's followers.

    The means ``m_k`` of ``x`` (the equation error over ``|c|``, in m/s^2 of disturbance)
    over windows of ``L = window_s`` hold the disturbance ``D`` and the filtered noise ``N``.
    About each vehicle's mean (its bias error), ``Var m = N + D s`` where ``s`` is what a
    record of ``T`` seconds shows of a Gauss-Markov variance, and ``Var(m_{k+L} - m_k) / 2
    = N + D (1 - rho_L)``, ``rho_L = exp(-window_s / tau_d_s)``: the noise cancels in the
    difference of the two, whatever its level and correlation. The median over the followers
    keeps a minority of attacked vehicles from raising it.

    Args:
        x: (K, B, n) equation error over ``|c|`` (NaN where absent).
        ok: (K, B, n) samples to use.
        dt_s: sample period, s.
        tau_d_s: the disturbance's correlation time, s (assumed).
        window_s: averaging window, s.
        min_coverage_s: a follower counts with at least this much time in complete windows.

    Returns:
        (B,) the std, m/s^2 (NaN for a run where no follower has enough data).
    """
    K, B, n = x.shape
    L = max(2, int(round(window_s / dt_s)))
    out = np.full(B, np.nan)
    if K <= 2 * L:
        return out
    use = ok & np.isfinite(x)
    zero = np.zeros((1, B, n))
    c_x = np.concatenate([zero, np.cumsum(np.where(use, x, 0.0), axis=0)])
    c_n = np.concatenate([zero, np.cumsum(use, axis=0)])
    full = (c_n[L:] - c_n[:-L]) == L
    means = (c_x[L:] - c_x[:-L]) / L
    both = full[L:] & full[:-L]
    cnt = full.sum(axis=0)
    T = cnt * dt_s + window_s
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = np.where(full, means, 0.0).sum(axis=0) / np.maximum(cnt, 1)
        v_m = np.where(full, (means - mu) ** 2, 0.0).sum(axis=0) / np.maximum(cnt, 1)
        v_d = np.where(both, (means[L:] - means[:-L]) ** 2, 0.0).sum(axis=0) / np.maximum(both.sum(axis=0), 1) / 2
    r = tau_d_s / np.maximum(T, window_s)
    shown = 1.0 - 2.0 * r * (1.0 - r * (1.0 - np.exp(-1.0 / r)))
    gain = np.maximum(shown - (1.0 - np.exp(-window_s / tau_d_s)), 0.05)
    est = np.where((min_coverage_s <= T) & (both.sum(axis=0) > 0), np.maximum(v_m - v_d, 0.0) / gain, np.nan)
    for b in range(B):
        v = est[b][np.isfinite(est[b])]
        if v.size:
            out[b] = float(np.sqrt(np.median(v)))
    return out
