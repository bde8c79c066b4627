"""The impairment model: statistics of each component, where it acts in the simulator,
determinism, the clean grade, and the batched simulator against the single-run path."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from forensic.attacks import Attack
from forensic.batch import simulate_batch
from forensic.errors import ConfigError
from forensic.impairment_draws import draw_impairments, gauss_markov, jitter_shift, jittered_stamps, loss_mask
from forensic.impairments import CLEAN, GRADES, Impairments, one_impairment, resolve
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS, Scenario, Uncertainty
from forensic.simulator import simulate

NO_NOISE = Uncertainty(std=0.0)


def _run(imp: Impairments, name: str = "paper-v2x-mixed", duration_s: float = 30.0, **kw: object):
    sc = BUILTIN_SCENARIOS[name].with_options(duration_s=duration_s, impairments=imp, **kw)
    return sc, simulate(sc, builtin_profile(sc.profile, sc.duration_s))


def _per_vehicle(trace, column: str) -> np.ndarray:
    """(K, n+1) values of a column, vehicle by vehicle."""
    f = trace.frame.sort(["vehicle", "t_ns"])
    n1 = trace.n_vehicles
    return f[column].to_numpy().reshape(n1, -1).T


# ----------------------------------------------------------------------------- statistics


def test_measurement_noise_and_bias_have_the_asked_std_and_mean() -> None:
    imp = replace(CLEAN, noise_gap_m=0.15, noise_speed_mps=0.1, noise_accel_mps2=0.1, noise_pos_m=0.5,
                  bias_accel_mps2=0.02, bias_speed_mps=-0.05)
    d = draw_impairments(imp, seed=3, steps=20001, n=5, dt_s=0.01)
    err = d.meas_err
    for c, (std, bias) in enumerate(((0.15, 0.0), (0.1, -0.05), (0.1, 0.02), (0.5, 0.0))):
        e = err[:, 1:, c] if c == 0 else err[:, :, c]
        # 100k draws: the sample std is within 1.5 % and the mean within 5 standard errors.
        assert abs(e.std() / std - 1) < 0.015, c
        assert abs(e.mean() - bias) < 5 * std / math.sqrt(e.size), c
    assert np.all(err[:, 0, 0] == 0)  # the leader has no gap


def test_recorded_gap_carries_the_noise_and_the_controller_acts_on_it() -> None:
    imp = replace(CLEAN, noise_gap_m=0.15)
    _, clean = _run(CLEAN, "nominal-highway")
    sc, noisy = _run(imp, "nominal-highway")
    pos = _per_vehicle(noisy, "pos_m")  # no position noise: true positions
    gap = _per_vehicle(noisy, "gap_m")[:, 1:]
    true_gap = pos[:, :-1] - pos[:, 1:] - sc.model.vehicle_length_m
    e = gap - true_gap
    assert abs(e.std() / 0.15 - 1) < 0.05
    np.testing.assert_allclose(e, draw_impairments(imp, sc.seed, e.shape[0], 11, 0.1).meas_err[:, 1:, 0],
                               atol=1e-9)
    # The controllers used the noisy gap: the applied control differs from the clean drive's.
    du = np.abs(_per_vehicle(noisy, "truth_u_mps2") - _per_vehicle(clean, "truth_u_mps2"))[:, 1:]
    assert du.max() > 1e-3


def test_gauss_markov_disturbance_std_and_correlation_time() -> None:
    rng = np.random.default_rng(0)
    d = gauss_markov(rng, 0.01, 20.0, 0.1, (40000, 40))
    assert abs(d.std() / 0.01 - 1) < 0.05
    lag1 = np.mean(d[1:] * d[:-1]) / np.mean(d * d)
    assert abs(lag1 - math.exp(-0.1 / 20.0)) < 2e-3
    lag = int(20.0 / 0.1)  # one correlation time: autocorrelation 1/e
    assert abs(np.mean(d[lag:] * d[:-lag]) / np.mean(d * d) - math.exp(-1)) < 0.06


def test_disturbance_enters_the_acceleration_dynamics() -> None:
    imp = replace(CLEAN, disturbance_mps2=0.05)
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], uncertainty=NO_NOISE, duration_s=60.0, impairments=imp)
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    a = _per_vehicle(tr, "accel_mps2")[:, 1:]
    u = _per_vehicle(tr, "truth_u_mps2")[:, 1:]
    d = draw_impairments(imp, sc.seed, a.shape[0], 11, 0.1).disturbance
    # Through the engine lag (Sigma = 0.1 s), a tracks u + d: a - u is d to a lag's error.
    resid = (a - u)[50:] - d[50:]
    assert np.abs(resid).max() < 0.2 * np.abs(d[50:]).max() + 0.05
    assert np.corrcoef((a - u)[50:].ravel(), d[50:].ravel())[0, 1] > 0.9


@pytest.mark.parametrize("rate, burst_s, dt", [(0.08, 0.3, 0.01), (0.16, 0.6, 0.1), (0.04, 0.05, 0.1)])
def test_gilbert_elliott_loss_rate_and_burst_length(rate: float, burst_s: float, dt: float) -> None:
    lost = loss_mask(np.random.default_rng(1), rate, "gilbert-elliott", burst_s, dt, (200000, 8))
    assert abs(lost.mean() - rate) < 0.1 * rate
    # Mean run length of lost messages: max(burst / dt, 1).
    runs = []
    for col in lost.T:
        edges = np.diff(np.concatenate(([0], col.astype(np.int8), [0])))
        runs.append(np.nonzero(edges == -1)[0] - np.nonzero(edges == 1)[0])
    mean_burst = np.concatenate(runs).mean()
    assert abs(mean_burst / max(burst_s / dt, 1.0) - 1) < 0.1


def test_iid_loss_has_no_bursts() -> None:
    lost = loss_mask(np.random.default_rng(2), 0.1, "iid", 0.3, 0.01, (200000, 4))
    assert abs(lost.mean() - 0.1) < 0.005
    p_again = (lost[1:] & lost[:-1]).sum() / lost[:-1].sum()
    assert abs(p_again - 0.1) < 0.01  # memoryless


def test_v2v_loss_in_the_trace_and_the_hold_policy() -> None:
    imp = replace(CLEAN, v2v_loss=0.2, v2v_loss_model="iid")
    _, tr = _run(imp, "nominal-highway")
    rx = _per_vehicle(tr, "v2v_u_rx_mps2")[:, 1:]
    used = _per_vehicle(tr, "truth_v2v_u_used_mps2")[:, 1:]
    u = _per_vehicle(tr, "truth_u_mps2")
    lost = np.isnan(rx)
    assert abs(lost.mean() - 0.2) < 0.03
    # A lost sample: the controller holds the last value received.
    k, i = np.nonzero(lost[1:])
    k = k + 1
    prev = np.array([rx[:kk, ii][~np.isnan(rx[:kk, ii])][-1] if (~np.isnan(rx[:kk, ii])).any() else 0.0
                     for kk, ii in zip(k, i, strict=True)])
    np.testing.assert_array_equal(used[k, i], prev)
    # A received one is the predecessor's control of that sample (no latency).
    kk, ii = np.nonzero(~lost)
    np.testing.assert_array_equal(rx[kk, ii], u[kk, ii])


def test_drop_policy_uses_zero_without_a_message() -> None:
    imp = replace(CLEAN, v2v_loss=0.2, v2v_loss_model="iid", v2v_loss_policy="drop")
    _, tr = _run(imp, "nominal-highway")
    rx = _per_vehicle(tr, "v2v_u_rx_mps2")[:, 1:]
    used = _per_vehicle(tr, "truth_v2v_u_used_mps2")[:, 1:]
    assert np.all(used[np.isnan(rx)] == 0.0)
    assert tr.meta["platoon"]["v2v_loss_policy"] == "drop"


def test_latency_shifts_v2v_and_v2i() -> None:
    imp = replace(CLEAN, v2v_latency_s=0.25, v2i_latency_s=0.15)
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=30.0, mode_schedule=((10.0, 2),), impairments=imp)
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    u = _per_vehicle(tr, "truth_u_mps2")
    rx = _per_vehicle(tr, "v2v_u_rx_mps2")[:, 1:]
    seq = _per_vehicle(tr, "v2v_seq")[:, 1:]
    stamp = _per_vehicle(tr, "v2v_rx_t_ns")[:, 1:]
    lag = 3  # 0.25 s at 10 Hz: the message of k - 3 is the first usable at k
    assert np.all(np.isnan(rx[:lag]))
    np.testing.assert_array_equal(rx[lag:], u[:-lag, :-1])
    np.testing.assert_array_equal(seq[lag:], np.arange(rx.shape[0] - lag)[:, None] + 0 * seq[lag:])
    t = _per_vehicle(tr, "t_ns")[:, 0]
    np.testing.assert_array_equal(stamp[lag:], (t[:-lag] + 250_000_000)[:, None] + 0 * stamp[lag:])
    # V2I: the urban command of 10 s is run from 10.2 s (2 samples later); mode_ref switches at 10 s.
    mode_ref = _per_vehicle(tr, "mode_ref")[:, 1]
    run = _per_vehicle(tr, "truth_mode")[:, 1]
    k_ref = int(np.argmax(mode_ref == 2))
    assert int(np.argmax(run == 2)) == k_ref + 2
    mode_rx = _per_vehicle(tr, "v2i_mode_rx")[:, 1:]
    assert np.all(np.isnan(mode_rx[:2].astype(float)))
    v2i_stamp = _per_vehicle(tr, "v2i_rx_t_ns")[:, 1:]
    np.testing.assert_array_equal(v2i_stamp[2:, 0], t[:-2] + 150_000_000)


def test_jitter_bounds_and_monotonic_stamps() -> None:
    for J, rate in ((0.005, 10.0), (0.008, 100.0)):  # the second is more than half a step
        imp = replace(CLEAN, jitter_s=J, v2v_latency_s=0.05)
        _, tr = _run(imp, "nominal-highway", duration_s=20.0, rate_hz=rate)
        t = _per_vehicle(tr, "t_ns")
        nominal = np.round(np.arange(t.shape[0]) / rate * 1e9).astype(np.int64)
        off = t - nominal[:, None]
        assert np.abs(off).max() <= round(J * 1e9)
        assert off.std() > 0.4 * J * 1e9  # really jittered (uniform: std J / sqrt 3)
        assert np.all(np.diff(t, axis=0) > 0)
        assert t.min() >= 0
        rx = _per_vehicle(tr, "v2v_rx_t_ns")[:, 1:]
        own = t[:, 1:]
        has = rx > 0
        assert np.all(rx[has] <= own[has])  # received before the sample that used it
        assert np.all(rx[1:][has[1:]] > own[:-1][has[1:]])


def test_jitter_shift_is_first_order_resampling() -> None:
    t = np.arange(100) * 0.1
    x = (3.0 * t)[:, None]
    np.testing.assert_allclose(jitter_shift(x, np.full_like(x, 0.004), 0.1), x - 0.012, atol=1e-12)


def test_jittered_stamps_never_go_back() -> None:
    t = np.arange(5, dtype=np.int64) * 10
    got = jittered_stamps(t, np.array([[-3], [9], [-9], [0], [1]]))
    assert got[:, 0].tolist() == [0, 19, 20, 30, 41]


# ----------------------------------------------------------------------------- grades, determinism


def test_clean_grade_is_no_impairment_bit_for_bit() -> None:
    for name in ("paper-v2x-mixed", "paper-v2v-replay"):
        sc = BUILTIN_SCENARIOS[name].with_options(duration_s=30.0)
        prof = builtin_profile(sc.profile, sc.duration_s)
        a = simulate(sc, prof)
        b = simulate(sc.with_options(impairments=GRADES["clean"]), prof)
        assert a.frame.equals(b.frame)
        assert a.meta == b.meta
        assert "impairments" not in a.meta["simulation"]
        assert a.frame.columns == b.frame.columns


def test_same_seed_same_run_and_components_are_independent() -> None:
    _, a = _run(GRADES["mid"])
    _, b = _run(GRADES["mid"])
    assert a.frame.equals(b.frame)
    _, c = _run(GRADES["mid"], seed=7)
    assert not a.frame["gap_m"].equals(c.frame["gap_m"])
    # Switching the loss off does not change the noise draws.
    d1 = draw_impairments(GRADES["mid"], 5, 300, 4, 0.1)
    d2 = draw_impairments(replace(GRADES["mid"], v2v_loss=0.0), 5, 300, 4, 0.1)
    np.testing.assert_array_equal(d1.meas_err, d2.meas_err)
    np.testing.assert_array_equal(d1.jitter_state_ns, d2.jitter_state_ns)


def test_grades_scale_and_metadata_records_the_impairments() -> None:
    low, mid, high = GRADES["low"], GRADES["mid"], GRADES["high"]
    assert (mid.noise_speed_mps, mid.noise_accel_mps2, mid.noise_gap_m) == (0.1, 0.1, 0.15)
    assert (mid.bias_accel_mps2, mid.disturbance_mps2, mid.v2v_loss, mid.v2v_latency_s, mid.jitter_s) == \
        (0.02, 0.01, 0.08, 0.05, 0.005)
    assert low.noise_gap_m == mid.noise_gap_m / 2 and high.noise_gap_m == 2 * mid.noise_gap_m
    assert GRADES["clean"].is_clean and not low.is_clean
    imp = one_impairment(CLEAN, "mid", "noise_gap_m=0.3,v2v_loss_model=iid")
    assert imp.label == "mid+noise_gap_m=0.3,v2v_loss_model=iid"
    _, tr = _run(imp, duration_s=12.0)
    meta = tr.meta["simulation"]["impairments"]
    assert meta["grade"] == "mid" and meta["noise_gap_m"] == 0.3 and meta["label"] == imp.label
    assert tr.meta["provenance"][-1]["options"]["scenario"]["impairments"] == meta


def test_option_parsing_errors_name_the_field() -> None:
    flags = ("--impairments", "--impair")  # as the CLI names the two
    with pytest.raises(ConfigError, match="--impairments: unknown impairment grade 'bad'"):
        resolve("clean,bad", None, *flags)
    with pytest.raises(ConfigError, match="--impair noise_gap: unknown field"):
        resolve("mid", "noise_gap=0.1", *flags)
    with pytest.raises(ConfigError, match="--impair: noise_gap_m='x' is not a number"):
        resolve("mid", "noise_gap_m=x", *flags)
    with pytest.raises(ConfigError, match="--impair v2v_loss: must be at most 0.9"):
        resolve("mid", "v2v_loss=2", *flags)
    with pytest.raises(ConfigError, match="--impair noise_gap_m: expected a finite number >= 0"):
        resolve("mid", "noise_gap_m=-1", *flags)
    # the library alone names the settings in words, never a flag
    with pytest.raises(ConfigError, match="^impairment grade: unknown impairment grade 'bad'"):
        resolve("bad", None)
    with pytest.raises(ConfigError, match="^impairment overrides noise_gap_m: expected a finite number >= 0"):
        resolve("mid", "noise_gap_m=-1")
    with pytest.raises(ConfigError, match="listed twice"):
        resolve("mid,mid", None)
    assert [g.label for g in resolve("clean,mid", "v2v_loss=0")] == ["clean", "mid+v2v_loss=0"]


# ----------------------------------------------------------------------------- batch


def _every_kind(imp: Impairments) -> list[Scenario]:
    base = Scenario("k", "", n_vehicles=7, profile="highway", mode=1, duration_s=30.0, rate_hz=20.0,
                    uncertainty=Uncertainty(measurement_std_mps=0.05), impairments=imp)
    sets = [
        (Attack("v2v", "dos", (2,), 8.0),),
        (Attack("v2v", "dos-cut", (3, 4), 8.0, 20.0),),
        (Attack("v2v", "fdi", (1,), 9.0, value=1.5),),
        (Attack("v2v", "fdi-offset", (5,), 7.5, 25.0, value=-0.4),),
        (Attack("v2v", "replay", (6,), 10.0, window_s=4.0), Attack("v2v", "fdi", (6,), 15.0, 18.0, value=0.0)),
        (Attack("v2i", "fdi", (4,), 6.0, mode=2),),
        (Attack("v2i", "dos", (2,), 6.0),),
        (Attack("v2i", "replay", (3,), 14.0, window_s=6.0), Attack("v2v", "dos", (3, 4), 14.0)),
    ]
    return [replace(base, name=f"k{j}", seed=100 + j, attacks=a, mode_schedule=((11.0, 2),) if j >= 6 else ())
            for j, a in enumerate(sets)]


@pytest.mark.parametrize("policy", ["hold", "drop"])
def test_batch_equals_the_single_run_path_with_impairments(policy: str) -> None:
    imp = replace(GRADES["high"], jitter_s=0.0, v2v_loss_policy=policy)
    scenarios = _every_kind(imp)
    profiles = [builtin_profile(sc.profile, sc.duration_s) for sc in scenarios]
    sim = simulate_batch(scenarios, profiles)
    for b, (sc, prof) in enumerate(zip(scenarios, profiles, strict=True)):
        _, single = trace_to_inputs(simulate(sc, prof), gap_s=1.0)
        for name in ("gap_m", "speed_mps", "accel_mps2", "u_rx_mps2", "mode", "truth_u_mps2"):
            got = getattr(sim.inputs, name)[b:b + 1]
            want = getattr(single, name)
            if want.dtype.kind == "f":
                np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=f"{sc.name} {name}")
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, equal_nan=True, err_msg=f"{sc.name} {name}")


def test_batch_with_jitter_reads_shifted_values() -> None:
    imp = replace(CLEAN, jitter_s=0.004)
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=20.0, impairments=imp)
    prof = builtin_profile(sc.profile, sc.duration_s)
    jit = simulate_batch([sc], [prof]).inputs.speed_mps[0]
    plain = simulate_batch([replace(sc, impairments=replace(imp, jitter_s=0.0, v2v_latency_s=1e-12))], [prof])
    diff = np.abs(jit - plain.inputs.speed_mps[0])
    assert 0 < diff.max() < 0.01
