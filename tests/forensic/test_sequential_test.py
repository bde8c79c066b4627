"""The sequential test of the noise-aware detector: baseline, CUSUM, thresholds, disturbance."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from forensic.attacks import Attack
from forensic.control_residual import NoiseOptions, control_residuals
from forensic.link_tests import LinkOptions
from forensic.observer import BankConfig, run_bank
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import Uncertainty, get_scenario
from forensic.sequential_test import (
    SequentialOptions,
    correlation_samples,
    cusum_statistic,
    cusum_threshold,
    detrended_disturbance,
    lagged_baseline,
    slow_disturbance,
)
from forensic.simulator import simulate
from forensic.state_filter import StateVariableFilter


def test_baseline_lags_by_the_guard_and_restarts() -> None:
    """A step in x: the baseline does not move for guard_s, then converges; a restart clears it."""
    opts = SequentialOptions(baseline_s=2.0, guard_s=1.0, warmup_s=0.5)
    K = 200
    x = np.zeros((K, 1))
    x[100:] = 1.0
    ok = np.ones((K, 1), dtype=bool)
    restart = np.zeros((K, 1), dtype=bool)
    restart[0] = True
    b = lagged_baseline(x, ok, restart, 0.1, opts)
    assert np.all(np.isnan(b[:14])) and not np.isnan(b[14, 0])  # guard 10 samples, then 5 of warm-up
    assert np.allclose(b[14:110], 0.0)  # the step at 100 is not in the baseline before 110
    assert b[111, 0] > 0 and b[-1, 0] == pytest.approx(1 - 0.95**90)  # EWMA, alpha = dt / baseline_s
    restart[150] = True
    b2 = lagged_baseline(x, ok, restart, 0.1, opts)
    assert np.all(np.isnan(b2[150:150 + 10 + 4]))  # guard, then warm-up again after the restart
    assert b2[-1, 0] == pytest.approx(1.0)  # only post-restart data (all 1) entered


def test_cusum_accumulates_a_small_shift_and_restarts() -> None:
    K = 400
    z = np.zeros((K, 2))
    z[100:, 0] = 0.8  # a shift above the drift
    z[100:, 1] = -0.8
    ok = np.ones_like(z, dtype=bool)
    restart = np.zeros_like(ok)
    s = cusum_statistic(z, ok, restart, 0.5)
    assert np.allclose(s[:100], 0.0)
    assert s[-1, 0] == pytest.approx(0.3 * 300) and s[-1, 1] == pytest.approx(0.3 * 300)
    restart[300] = True
    s2 = cusum_statistic(z, ok, restart, 0.5)
    assert s2[-1, 0] == pytest.approx(0.3 * 100)
    ok[50] = False
    assert np.isnan(cusum_statistic(z, ok, restart, 0.5)[50, 0])


def test_cusum_threshold_meets_its_false_alarm_rate_on_white_noise() -> None:
    """On white unit noise (variance rate 1) the empirical false-alarm rate of the two-sided
    CUSUM at the derived threshold is near its target (Siegmund's approximation errs on the
    safe side: fewer alarms)."""
    rate_per_h, dt, nu = 360.0, 0.1, 0.5  # one alarm per 10 s: measurable in a short run
    h = cusum_threshold(rate_per_h, dt, nu, 1.0)
    rng = np.random.default_rng(0)
    K, N = 20000, 50
    z = rng.normal(size=(K, N))
    sp = np.zeros(N)
    sm = np.zeros(N)
    alarms = 0
    for k in range(K):
        sp = np.maximum(0.0, sp + z[k] - nu)
        sm = np.maximum(0.0, sm - z[k] - nu)
        hit = np.maximum(sp, sm) > h
        alarms += int(hit.sum())
        sp[hit] = 0.0
        sm[hit] = 0.0
    per_h = alarms / (K * N * dt / 3600.0)
    assert 0.3 * rate_per_h < per_h <= 1.1 * rate_per_h


def test_cusum_threshold_grows_with_noise_and_rarer_alarms() -> None:
    assert cusum_threshold(0.1, 0.1, 0.5, 26.0) > cusum_threshold(0.1, 0.1, 0.5, 1.0)
    assert cusum_threshold(0.01, 0.1, 0.5, 1.0) > cusum_threshold(0.1, 0.1, 0.5, 1.0)


def test_correlation_samples_matches_filtered_white_noise() -> None:
    """Sums of white noise through the third-order filter grow like n_c times the variance."""
    dt, tau = 0.1, 0.5
    n_c = correlation_samples(tau, dt)
    assert n_c == pytest.approx(16 * tau / (3 * dt))
    rng = np.random.default_rng(3)
    x = StateVariableFilter(tau).run_uniform(rng.normal(size=(6000, 100)), dt, True)[200:, 0]
    L = 200
    sums = x[: (x.shape[0] // L) * L].reshape(-1, L, 100).sum(axis=1)
    ratio = sums.var() / (L * x.var())
    assert ratio == pytest.approx(n_c, rel=0.15)


def test_detrended_disturbance_is_smaller_than_the_disturbance() -> None:
    var, rate = detrended_disturbance(0.1, SequentialOptions())
    # baseline 20 s, guard 3 s, tau_d 20 s: 1 + 1/2 - exp(-3/20) of the variance remains.
    assert var == pytest.approx(1 + 0.5 - math.exp(-3 / 20), rel=0.05)
    assert rate > var  # slow: its sums grow faster than white noise of the same variance


def _gauss_markov(rng: np.random.Generator, sigma: float, tau: float, dt: float, shape: tuple[int, ...]) -> np.ndarray:
    phi = math.exp(-dt / tau)
    out = np.empty(shape)
    out[0] = rng.normal(0, sigma, shape[1:])
    for k in range(1, shape[0]):
        out[k] = phi * out[k - 1] + rng.normal(0, sigma * math.sqrt(1 - phi**2), shape[1:])
    return out


def test_slow_disturbance_is_read_through_the_noise() -> None:
    """Gauss-Markov disturbance (0.01, 20 s) plus larger filtered noise, 60 s per vehicle:
    the median over 11 vehicles is near 0.01; without the disturbance well below."""
    rng = np.random.default_rng(5)
    K, B, n, dt = 600, 20, 11, 0.1
    d = _gauss_markov(rng, 0.01, 20.0, dt, (K, B * n)).reshape(K, B, n)
    noise = StateVariableFilter(0.5).run_uniform(rng.normal(0, 0.1, (K, B * n)), dt, True)[:, 0].reshape(K, B, n)
    ok = np.ones((K, B, n), dtype=bool)
    est = slow_disturbance(d + noise + 0.05, ok, dt, 20.0)
    assert 0.006 < np.median(est) < 0.014
    est0 = slow_disturbance(noise + 0.05, ok, dt, 20.0)
    # The noise (std 0.019 per sample, twice the disturbance) is mostly not read as one.
    assert np.median(est0) < 0.007 and np.median(est0) < 0.7 * np.median(est)


def _sim(name: str, seed: int = 1, **changes: object):
    sc = replace(get_scenario(name), **changes)
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=seed)


def test_cusum_catches_a_small_offset_the_threshold_test_misses() -> None:
    """An FDI offset of 0.12 m/s^2 on a clean drive: the sequential test flags it after its
    start; the threshold test alone does not (the V2V link tests, which would see it at
    once in the sender's log, are off here: this is about the equation error's tests)."""
    tr = _sim("nominal-highway", duration_s=60.0, uncertainty=Uncertainty(std=0.0),
              attacks=(Attack("v2v", "fdi-offset", (3,), 30.0, value=0.12),))
    _, inp = trace_to_inputs(tr, 1.0)
    no_link = LinkOptions(content=False, outage=False)
    res = control_residuals(inp, BankConfig(variant="control-residual", noise=NoiseOptions(link=no_link)))
    t = inp.t_s
    assert res.sequential is not None
    seq_flag = np.nan_to_num(res.sequential[:, 0, 2]) > 1
    assert seq_flag.any() and t[np.argmax(seq_flag)] >= 30.0
    off = control_residuals(inp, BankConfig(variant="control-residual",
                                            noise=NoiseOptions(sequential=SequentialOptions(enabled=False),
                                                                  link=no_link)))
    assert off.sequential is None
    assert not (np.nan_to_num(off.statistic[:, 0, 2]) > 1).any()
    out = run_bank(inp, BankConfig(variant="control-residual", noise=NoiseOptions(link=no_link)))
    assert [i + 1 for i, k in enumerate(out.detected_k[0]) if k >= 0] == [3]
    assert out.noise is not None and out.noise[0]["sequential"]["tau_s"] == 0.5
    # With the link tests (the default), the content test sees the offset at once.
    link_on = control_residuals(inp, BankConfig(variant="control-residual"))
    assert link_on.link is not None and link_on.link.content_ratio is not None
    flag = np.nan_to_num(link_on.link.content_ratio[:, 0, 2]) > 1
    assert flag.any() and 30.0 <= t[np.argmax(flag)] < t[np.argmax(seq_flag)]


def test_sequential_options_are_validated_and_recorded() -> None:
    bad = SequentialOptions(baseline_s=0.0, guard_s=-1.0, disturbance_mps2=-0.1).validate()
    assert len(bad) == 3 and any("baseline_s" in m for m in bad)
    assert NoiseOptions(sequential=SequentialOptions(drift_sigma=0)).validate()
    js = NoiseOptions().to_json()["sequential"]
    assert js["baseline_s"] == 20.0 and js["disturbance_mps2"] == "estimated"


def test_noise_scale_is_the_followers_median_and_never_below_one() -> None:
    from forensic.noise_estimation import noise_scale

    rng = np.random.default_rng(7)
    x = rng.normal(0.0, 1.0, (2000, 2, 5))
    x[:, 0] *= 2.0  # run 0: twice as noisy as modelled
    x[:, 0, 4] *= 50.0  # one follower far off (attacked): the median does not follow it
    ok = np.ones_like(x, dtype=bool)
    scale = noise_scale(x, ok)
    assert scale[0] == pytest.approx(2.0, rel=0.08)
    assert scale[1] == pytest.approx(1.0, rel=0.08) and scale[1] >= 1.0
    assert noise_scale(0.5 * x[:, 1:], ok[:, 1:])[0] == 1.0


def test_scale_to_residuals_raises_the_thresholds_of_a_noisier_log() -> None:
    tr = _sim("nominal-highway", duration_s=40.0)
    _, inp = trace_to_inputs(tr, 1.0)
    plain = control_residuals(inp, BankConfig(variant="control-residual"))
    scaled = control_residuals(inp, BankConfig(variant="control-residual", noise=NoiseOptions(scale_to_residuals=True)))
    factor = scaled.noise[0]["noise_scale"]
    assert plain.noise[0]["noise_scale"] == 1.0 and factor >= 1.0
    ok = np.isfinite(plain.j_det_mps2) & (plain.j_det_mps2 > 0.150001)  # above the floor
    assert np.all(scaled.j_det_mps2[ok] >= plain.j_det_mps2[ok] - 1e-12)


def test_the_baseline_reports_its_own_noise() -> None:
    """The squared weights of the lagged baseline: ``1 / n`` while it is the mean of ``n``
    samples, ``alpha / (2 - alpha)`` at steady state; the variance of the baseline of white
    noise follows them (early in a segment the baseline is much noisier)."""
    from forensic.sequential_test import lagged_baseline_and_weights

    opts = SequentialOptions()
    dt, K, N = 0.1, 1200, 4000
    rng = np.random.default_rng(9)
    x = rng.normal(0.0, 1.0, (K, N))
    ok = np.ones((K, N), dtype=bool)
    restart = np.zeros((K, N), dtype=bool)
    restart[0] = True
    base, w2 = lagged_baseline_and_weights(x, ok, restart, dt, opts)
    guard, warm = int(opts.guard_s / dt), int(opts.warmup_s / dt)
    k = guard + warm - 1  # the first sample with a baseline: the mean of `warm` samples
    assert np.isnan(w2[k - 1]).all() and w2[k, 0] == pytest.approx(1.0 / warm)
    assert np.var(base[k]) == pytest.approx(w2[k, 0], rel=0.1)
    alpha = dt / opts.baseline_s
    assert w2[-1, 0] == pytest.approx(alpha / (2 - alpha), rel=1e-3)
    assert np.var(base[-1]) == pytest.approx(w2[-1, 0], rel=0.1)
    assert np.array_equal(base, lagged_baseline(x, ok, restart, dt, opts), equal_nan=True)
