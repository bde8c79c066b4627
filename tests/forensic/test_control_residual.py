"""The noise-aware detector (variant control-residual): filters, noise, thresholds, verdicts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import norm

from forensic.control_residual import (
    NoiseOptions,
    StateVariableFilter,
    blend_weights,
    control_residuals,
    estimate_noise,
    law_coefficients,
    robust_sigma,
    upcrossing_threshold,
)
from forensic.model import PlatoonModel
from forensic.observer import BankConfig, BankInputs, run_bank
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import Uncertainty, get_scenario
from forensic.simulator import simulate


def _sim(name: str, seed: int = 1, **changes: object):
    sc = replace(get_scenario(name), **changes)
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=seed)


def test_filter_reference_and_compiled_paths_agree() -> None:
    f = StateVariableFilter(0.5)
    rng = np.random.default_rng(0)
    K, N = 400, 5
    t = np.arange(K) * 0.1
    w = np.cumsum(rng.normal(size=(K, N)), axis=0) + 3.0
    restart = np.zeros((K, N), dtype=bool)
    restart[0] = True
    for first_order in (True, False):
        ref = f.run(w, t, restart, first_order)
        fast = f.run_uniform(w, 0.1, first_order)
        assert np.max(np.abs(ref - fast)) <= 1e-9 * np.max(np.abs(ref))


def test_the_uniform_filter_is_scipys_lfilter_bit_for_bit() -> None:
    """The compiled pass of ``run_uniform`` against :func:`scipy.signal.lfilter` of each
    state's transfer function (what it replaced): every value equal, both holds, three
    time constants and steps, one to 57 columns."""
    from scipy import signal as sps

    from forensic.state_filter import _zi_for_constant

    rng = np.random.default_rng(5)
    for tau, dt in ((0.5, 0.1), (1.0, 0.05), (2.0, 0.02)):
        f = StateVariableFilter(tau)
        for first_order in (True, False):
            for N in (1, 7, 57):
                w = np.cumsum(rng.normal(size=(1500, N)), axis=0) * 0.01 + rng.normal(size=(1500, N)) + 20.0
                Phi, g0, g1 = f.step(dt, first_order)
                want = np.empty((1500, 3, N))
                for j in range(3):
                    b, a = sps.ss2tf(Phi, (Phi @ g1 + g0)[:, None], np.eye(3)[j:j + 1], np.array([[g1[j]]]))
                    b = np.atleast_1d(np.squeeze(b))
                    want[:, j, :] = sps.lfilter(b, a, w, axis=0, zi=_zi_for_constant(b, a, w[0]))[0]
                np.testing.assert_array_equal(f.run_uniform(w, dt, first_order), want)


def test_filter_compiled_path_handles_gaps_restarts_and_uneven_steps() -> None:
    """The compiled filter against the step-by-step reference: jittered steps, a long step,
    restarts in some columns, both holds; to 1e-9 of the signal's scale."""
    f = StateVariableFilter(0.5)
    rng = np.random.default_rng(1)
    K, N = 600, 6
    t = np.cumsum(rng.uniform(0.05, 0.15, size=K))
    t[300:] += 2.0  # a data gap
    w = np.cumsum(rng.normal(size=(K, N)), axis=0) + 3.0
    restart = np.zeros((K, N), dtype=bool)
    restart[0] = True
    restart[300] = True
    restart[rng.integers(1, K, size=20), rng.integers(0, N, size=20)] = True
    for first_order in (True, False):
        ref = f.run(w, t, restart, first_order)
        fast = f.run_compiled(w, t, restart, first_order)
        assert np.max(np.abs(ref - fast)) <= 1e-9 * np.max(np.abs(ref))


def test_control_residuals_with_gaps_equal_the_reference_filter(monkeypatch) -> None:
    """A log with a data gap and jittered steps (the path that does not use lfilter): the
    compiled filter gives the residuals of the step-by-step reference."""
    import polars as pl

    from forensic.trace import Trace

    trace = _sim("paper-v2x-mixed", duration_s=40.0)
    rng = np.random.default_rng(4)
    times = trace.frame.filter(pl.col("vehicle") == 0)["t_ns"].to_numpy()
    keep = times[(rng.random(times.size) > 0.1) | (np.arange(times.size) == 0)]
    keep = keep[(keep < times[150]) | (keep > times[180])]  # a 3 s gap
    _, inputs = trace_to_inputs(Trace(trace.frame.filter(pl.col("t_ns").is_in(keep.tolist())), trace.meta), 1.0)
    config = BankConfig(variant="control-residual")
    fast = control_residuals(inputs, config)
    assert fast.restart[1:].any()
    monkeypatch.setattr(StateVariableFilter, "run_compiled", StateVariableFilter.run)
    ref = control_residuals(inputs, config)
    for name in ("deviation_mps2", "iso_deviation_mps2", "j_det_mps2", "j_iso_mps2"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(fast.evaluated, ref.evaluated)


def test_filter_states_are_the_signal_and_its_derivatives() -> None:
    """A ramp of slope 1 after the transient: filtered value lags by 3 tau, slope 1, curvature 0."""
    f = StateVariableFilter(0.5)
    t = np.arange(600) * 0.1
    out = f.run(t[:, None], t, np.eye(600, 1, dtype=bool), True)
    assert out[-1, 0, 0] == pytest.approx(t[-1] - 1.5, abs=1e-9)
    assert out[-1, 1, 0] == pytest.approx(1.0, abs=1e-9)
    assert abs(out[-1, 2, 0]) < 1e-9
    const = f.run_uniform(np.full((50, 2), 4.0), 0.1, True)
    assert np.allclose(const[:, 0], 4.0) and np.allclose(const[:, 1:], 0.0)


def test_stationary_covariance_matches_white_noise_through_the_filter() -> None:
    f = StateVariableFilter(0.5)
    P, lag1 = f.stationary(0.1, True)
    rng = np.random.default_rng(1)
    K, N = 4000, 200
    w = rng.normal(size=(K, N))
    x = f.run_uniform(w, 0.1, True)[200:]
    emp = np.einsum("kin,kjn->ij", x, x) / (x.shape[0] * N)
    assert np.allclose(emp, P, rtol=0.05, atol=1e-3 * np.max(np.abs(P)))
    emp1 = np.einsum("kin,kjn->ij", x[1:], x[:-1]) / ((x.shape[0] - 1) * N)
    assert np.allclose(emp1, lag1, rtol=0.05, atol=1e-3 * np.max(np.abs(P)))


def test_upcrossing_threshold() -> None:
    # Uncorrelated samples: two tails per sample, exactly.
    assert upcrossing_threshold(0.1, 0.1, 0.0) == pytest.approx(norm.isf(0.1 * 0.1 / 3600 / 2), rel=1e-4)
    # Correlated samples cross less often: a lower level gives the same rate.
    assert upcrossing_threshold(0.1, 0.1, 0.99) < upcrossing_threshold(0.1, 0.1, 0.5)
    # More samples per hour need a higher level.
    assert upcrossing_threshold(0.1, 0.01, 0.0) > upcrossing_threshold(0.1, 0.1, 0.0)


def test_robust_sigma_and_biases_from_kinematics() -> None:
    rng = np.random.default_rng(2)
    K = 3000
    t = np.arange(K) * 0.1
    speed = 20 + 2 * np.sin(t / 10)
    accel = 0.2 * np.cos(t / 10)
    x = speed + rng.normal(0, 0.1, K)
    assert robust_sigma(x[None, :])[0] == pytest.approx(0.1, rel=0.06)
    B1 = np.ones((1, K, 2))
    est = estimate_noise(t, np.full((1, K, 2), 15.0), speed[None, :, None] * B1,
                         (accel[None, :, None] + np.array([0.0, 0.03])) * B1)
    assert est.accel_bias_mps2[0] == pytest.approx([0.0, 0.03], abs=2e-3)


def test_blend_prefers_the_less_noisy_measurement() -> None:
    P, _ = StateVariableFilter(2.0).stationary(0.1, True)
    coef = np.array([11.0, 1.6, 0.05])
    wa, wv, _ = blend_weights(coef, P, np.array([1.0]), np.array([1e-4]), np.array([0.0]))
    assert abs(wa[0, 0]) < 0.01 * 11.0  # the acceleration comes (almost all) from the speed's derivative
    wa, wv, _ = blend_weights(coef, P, np.array([1e-4]), np.array([1.0]), np.array([0.0]))
    assert wa[0, 0] == pytest.approx(11.0, rel=1e-3)


def test_equation_error_is_the_law_with_the_model_matrices() -> None:
    """The coefficients are row u of eq. single_aug: the controller's form, and c = 1 + T kdd / Sigma."""
    model = PlatoonModel()
    for mode in (1, 2):
        m = model.mode(mode)
        kp, kd, kdd = m.gains
        T, sig = m.time_headway_s, model.engine_time_constant_s
        c = law_coefficients(model, mode)
        assert c.engine_own[0] == pytest.approx(1 + T * kdd / sig)
        assert c.own_accel[0] == pytest.approx(1 + kd * T + kdd)
        assert c.own_accel[1] == pytest.approx(T + sig + kdd * T)
        assert c.gap[0] == -kp and c.constant == pytest.approx(kp * model.standstill_m)


def test_equation_error_equals_an_fdi_offset() -> None:
    """An FDI offset of 0.5 m/s^2 on vehicle 3's V2V link: its equation error is the offset;
    every other follower's stays small."""
    from forensic.attacks import Attack

    tr = _sim("nominal-highway", duration_s=60.0, uncertainty=Uncertainty(std=0.0),
              attacks=(Attack("v2v", "fdi-offset", (3,), 30.0, value=0.5),))
    _, inp = trace_to_inputs(tr, 1.0)
    res = control_residuals(inp, BankConfig(variant="control-residual", noise=NoiseOptions(filter_tau_s=0.5)))
    rho = res.deviation_mps2[:, 0, :]
    t = inp.t_s
    late = t > 35.0
    assert np.nanmedian(rho[late, 2]) == pytest.approx(0.5, abs=0.03)
    others = np.delete(rho[(t > 5.0)], 2, axis=1)
    assert np.nanmax(np.abs(others)) < 0.15


@pytest.mark.parametrize("name, detected, isolated", [
    ("paper-v2v-replay", [3], []),
    ("paper-v2i-fdi", [8], [8]),
    ("paper-v2x-mixed", [5, 6, 7], [6]),
])
def test_paper_case_studies_exact_verdicts_within_claimed_times(name: str, detected: list[int],
                                                               isolated: list[int]) -> None:
    tr = _sim(name)
    _, inp = trace_to_inputs(tr, 1.0)
    out = run_bank(inp, BankConfig(variant="control-residual"))
    det = [i + 1 for i, k in enumerate(out.detected_k[0]) if k >= 0]
    iso = [i + 1 for i, k in enumerate(out.isolated_k[0]) if k >= 0]
    assert (det, iso) == (detected, isolated)
    start = {"paper-v2v-replay": 25.0, "paper-v2i-fdi": 20.0, "paper-v2x-mixed": 25.0}[name]
    first = min(inp.t_s[out.detected_k[0][i - 1]] for i in detected)
    assert start <= first <= start + {"paper-v2v-replay": 5.0, "paper-v2i-fdi": 2.0, "paper-v2x-mixed": 4.0}[name]
    for i in isolated:
        assert inp.t_s[out.isolated_k[0][i - 1]] - inp.t_s[out.detected_k[0][i - 1]] <= 2.0
    assert out.noise is not None and len(out.noise[0]["vehicles"]) == 11


def test_thresholds_follow_the_logs_noise() -> None:
    """Noise added to a recording raises each vehicle's derived threshold; the statistic
    is a ratio to it (J_DS = 1 by default)."""
    tr = _sim("nominal-urban", duration_s=60.0)
    _, inp = trace_to_inputs(tr, 1.0)
    cfg = BankConfig(variant="control-residual", noise=NoiseOptions(noise_in_loop=False))
    assert cfg.j_ds == 1.0 and cfg.j_is == 1.0
    clean = run_bank(inp, cfg)
    rng = np.random.default_rng(3)
    noisy = BankInputs(inp.t_s, inp.gap_m + rng.normal(0, 0.15, inp.gap_m.shape),
                       inp.speed_mps + rng.normal(0, 0.1, inp.speed_mps.shape),
                       inp.accel_mps2 + rng.normal(0, 0.1, inp.accel_mps2.shape), inp.u_rx_mps2, inp.mode,
                       inp.valid)
    out = run_bank(noisy, cfg)

    def threshold(o: object) -> float:
        return o.noise[0]["vehicles"][4]["filters"][0]["modes"]["2"]["threshold_mps2"]  # type: ignore[attr-defined]

    assert threshold(clean) == pytest.approx(0.15)  # the floor
    assert threshold(out) > 2 * threshold(clean)
    assert (out.detected_k < 0).all()
    v = out.noise[0]["vehicles"][4]
    assert v["sigma_gap_m"] == pytest.approx(0.15, rel=0.15)
    assert v["sigma_accel_mps2"] == pytest.approx(0.1, rel=0.2)


def test_invalid_noise_options_are_refused() -> None:
    from forensic.errors import ConfigError

    for bad in (NoiseOptions(filter_tau_s=0.0), NoiseOptions(false_alarm_rate_per_h=-1.0),
                NoiseOptions(min_deviation_mps2=float("nan")), NoiseOptions(threshold_margin=0.0)):
        with pytest.raises(ConfigError, match="noise-aware detector"):
            BankConfig(variant="control-residual", noise=bad).validate()


def test_each_follower_is_judged_by_its_own_law() -> None:
    """A nominal heterogeneous platoon (other gains and engine lag, an ACC, a CACC feeding
    forward the acceleration): with each follower's own law the noise-aware detector flags
    no one; with the paper's law it flags followers whose law differs."""
    from tests.forensic.test_bank_heterogeneous import _het_scenario, heterogeneous_model

    sc = replace(_het_scenario(), attacks=(), mode_schedule=(), uncertainty=Uncertainty(std=0.0))
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=0)
    _, inp = trace_to_inputs(tr, 1.0)
    own = run_bank(inp, BankConfig(variant="control-residual", model=heterogeneous_model()))
    paper = run_bank(inp, BankConfig(variant="control-residual"))
    assert (own.detected_k < 0).all()
    assert set(np.flatnonzero(paper.detected_k[0] >= 0) + 1) & {2, 4, 5}


def test_law_coefficients_of_an_acc_and_a_law_time_constant() -> None:
    from forensic.model import HIGHWAY, FollowerModel

    acc = FollowerModel({1: replace(HIGHWAY, ff_u=0.0, ff_a=0.5, law_time_constant_s=0.8)}, 0.3, 4.0)
    model = PlatoonModel(modes={1: HIGHWAY}, followers={2: acc})
    c2 = law_coefficients(model, 1, follower=2, predecessor_engine_s=0.1)
    kp, kd, kdd = HIGHWAY.gains
    T, sig = HIGHWAY.time_headway_s, 0.3
    c = 1 + T * kdd / sig
    assert c2.engine_own == pytest.approx([c, 0.8 + c * sig, 0.8 * sig])
    assert c2.engine_pred == pytest.approx([0.0, 0.0, 0.0]) and c2.ff_u == 0.0
    assert c2.measured_pred_accel[0] == pytest.approx(-(kdd + 0.5))
    assert c2.constant == pytest.approx(kp * 4.0)
    one, plat = law_coefficients(model, 1, follower=1), law_coefficients(model, 1)  # follower 1: the platoon's law
    for name in ("engine_own", "measured_own_accel", "gap", "own_speed", "pred_speed", "engine_pred",
                 "measured_pred_accel"):
        assert np.array_equal(getattr(one, name), getattr(plat, name)), name
