"""The V2V link tests: message content against the sender's log, and silences."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from forensic.attacks import Attack
from forensic.control_law import NoiseOptions
from forensic.errors import ConfigError
from forensic.impairments import GRADES
from forensic.link_tests import LinkOptions, link_tests, outage_threshold_messages
from forensic.observer import BankConfig, run_bank
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate

SIGMA = 0.1
DT = 0.1


def _platoon(seed: int = 0, n: int = 3, K: int = 601, noise: float = 0.05, latency_s: float = 0.1):
    """Synthetic senders: smooth accelerations, the control ``u = a + Sigma a'`` each sent,
    received ``latency_s`` later; accelerometers with white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(K) * DT
    a = np.zeros((1, K, n))
    u = np.zeros((1, K, n))
    for i in range(n):
        w = rng.uniform(0.2, 0.6, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        amp = rng.uniform(0.3, 0.8, 3)
        a[0, :, i] = (amp * np.sin(w * t[:, None] + ph)).sum(axis=1)
        u[0, :, i] = a[0, :, i] + SIGMA * (amp * w * np.cos(w * t[:, None] + ph)).sum(axis=1)
    received = np.stack([np.interp(t - latency_s, t, u[0, :, i]) for i in range(n)], axis=-1)[None]
    received[:, t < latency_s] = np.nan
    a_meas = a + rng.normal(0, noise, a.shape)
    return t, received, a_meas, u


def _run(t, received, a_meas, opts=LinkOptions(), present=None, noise=0.05):
    B, K, n = received.shape
    present = np.ones((B, K, n), bool) if present is None else present
    restart = np.zeros((B, K, n), bool)
    restart[:, 0] = True
    lags = np.full(n, SIGMA)
    slope = np.gradient(a_meas, t, axis=1)
    return link_tests(t, received, a_meas, a_meas + lags * slope, lags, np.full((B, n), noise), present, restart,
                      0.5, 3.0, 0.025, 1.25, opts)


def test_honest_links_stay_quiet_and_the_latency_is_estimated() -> None:
    t, rx, a, _ = _platoon()
    res = _run(t, rx, a)
    assert res.content_ratio is not None and res.outage_ratio is not None
    assert np.nanmax(res.content_ratio) < 1.0
    assert np.nanmax(res.outage_ratio) < 1.0
    assert res.report[0]["content"]["latency_s"] == pytest.approx(0.1, abs=0.021)


def test_an_fdi_offset_is_flagged_on_its_link_when_it_arrives() -> None:
    t, rx, a, _ = _platoon(seed=1)
    rx[0, t >= 30.0, 1] += 0.2
    res = _run(t, rx, a)
    flag = np.nan_to_num(res.content_ratio) > 1.0
    assert not flag[:, 0, [0, 2]].any()
    first = t[np.argmax(flag[:, 0, 1])]
    assert flag[:, 0, 1].any() and 30.0 <= first <= 31.5
    dev = res.deviation_mps2[t >= 33.0, 0, 1]
    assert np.nanmedian(dev) == pytest.approx(0.2, abs=0.03)


def test_lost_messages_are_filled_and_do_not_raise_alarms() -> None:
    t, rx, a, _ = _platoon(seed=2)
    rng = np.random.default_rng(7)
    rx[rng.random(rx.shape) < 0.15] = np.nan
    res = _run(t, rx, a)
    assert np.nanmax(res.content_ratio) < 1.0
    assert np.nanmax(res.outage_ratio) < 1.0


def test_a_silence_is_an_outage_after_its_threshold_and_a_data_gap_is_not() -> None:
    t, rx, a, _ = _platoon(seed=3)
    rx[0, t >= 40.0, 0] = np.nan  # link 0 falls silent
    present = np.ones(rx.shape, bool)
    present[0, (t >= 20.0) & (t < 25.0), 2] = False  # no data on link 2: not a silence
    rx[0, (t >= 20.0) & (t < 25.0), 2] = np.nan
    rx[0, :, 1] = np.nan  # link 1 never had a message: not tested
    res = _run(t, rx, a, present=present)
    out = res.outage_ratio
    assert np.isnan(out[:, 0, 1]).all()
    assert np.nanmax(out[:, 0, 2]) < 1.0
    flag = np.nan_to_num(out[:, 0, 0]) >= 1.0
    limit = res.report[0]["outage"]["threshold_s"]
    assert limit == pytest.approx(1.0)  # no loss in the log: the floor min_outage_s
    assert t[np.argmax(flag)] == pytest.approx(40.0 - DT + limit, abs=1e-9)
    # Content is not tested within a long silence.
    assert np.isnan(res.content_ratio[t >= 41.2, 0, 0]).all()


def test_the_outage_threshold_follows_the_logs_loss_process() -> None:
    """Geometric bursts of mean 3 messages, 960 an hour: a silence of m* messages happens
    at the false-alarm rate; bursts observed in a log set the threshold."""
    m = outage_threshold_messages(3.0, 960.0, 0.025)
    assert 960.0 * (2.0 / 3.0) ** (m - 1.0) == pytest.approx(0.025)
    assert outage_threshold_messages(1.0, 960.0, 0.025) == 1.0
    assert outage_threshold_messages(3.0, 0.0, 0.025) == 1.0
    # From a log: bursty loss of about 3 messages on average.
    t, rx, a, _ = _platoon(seed=4, K=3001)
    rng = np.random.default_rng(11)
    lost = np.zeros(rx.shape[1], bool)
    k = 0
    while k < lost.size:
        if rng.random() < 0.03:
            n_lost = int(rng.geometric(1.0 / 3.0))
            lost[k:k + n_lost] = True
            k += n_lost
        k += 1
    rx[0, lost, :] = np.nan
    res = _run(t, rx, a)
    rep = res.report[0]["outage"]
    assert rep["message_period_s"] == pytest.approx(DT)
    assert 2.0 < rep["mean_burst_messages"] < 4.5
    assert rep["threshold_s"] > 1.5
    assert np.nanmax(res.outage_ratio) < 1.0


def test_acceleration_payloads_compare_with_the_raw_reading_and_speed_commands_are_not_tested() -> None:
    """Through the bank: an acceleration payload is the sender's own accelerometer reading
    (no engine lag, its bias included); a speed command has no state to compare with."""
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=40.0, impairments=GRADES["low"])
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=3)
    _, inp = trace_to_inputs(tr, 1.0)
    acc = replace(inp, u_rx_mps2=np.where(np.isfinite(inp.u_rx_mps2), np.roll(inp.accel_mps2, 1, axis=2), np.nan),
                  payload_kind="acceleration")
    out = run_bank(acc, BankConfig(variant="control-residual"))
    assert out.noise is not None
    assert out.noise[0]["link"]["content"]["latency_s"] <= 0.11
    cmd = replace(inp, payload_kind="speed_command")
    out = run_bank(cmd, BankConfig(variant="control-residual"))
    assert out.noise is not None and "content" not in out.noise[0]["link"]
    assert out.noise[0]["link"]["outage"]["message_period_s"] == pytest.approx(0.1, rel=1e-3)


@pytest.mark.parametrize("attack, expect", [
    (None, []),
    (Attack("v2v", "fdi-offset", (4,), 30.0, value=0.2), [4]),
    (Attack("v2v", "dos", (6,), 30.0), [6]),
])
def test_at_the_mid_grade_small_v2v_attacks_are_caught_and_nominal_drives_are_not(attack, expect) -> None:
    """The default noise-aware detector at the ``mid`` grade (noise 0.15 / 0.1 / 0.1, bias,
    disturbance, 8 % bursty loss, 50 ms latency): an FDI offset of 0.2 m/s^2 and a DoS are
    flagged on their vehicle after their start, through the link tests, and not isolated."""
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=60.0, impairments=GRADES["mid"],
                 attacks=() if attack is None else (attack,))
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=5)
    _, inp = trace_to_inputs(tr, 1.0)
    out = run_bank(inp, BankConfig(variant="control-residual"))
    det = [i + 1 for i, k in enumerate(out.detected_k[0]) if k >= 0]
    assert det == expect
    assert (out.isolated_k < 0).all()
    for i in expect:
        assert 30.0 <= inp.t_s[out.detected_k[0][i - 1]] <= 35.0
    link = out.noise[0]["link"]
    assert link["content"]["latency_s"] == pytest.approx(0.1, abs=0.05)
    assert 1.0 <= link["outage"]["threshold_s"] < 6.0


def test_link_options_are_checked_and_recorded() -> None:
    with pytest.raises(ConfigError, match="link max_latency_s"):
        BankConfig(variant="control-residual", noise=NoiseOptions(link=LinkOptions(max_latency_s=-1.0))).validate()
    with pytest.raises(ConfigError, match="link latency_step_s"):
        BankConfig(variant="control-residual", noise=NoiseOptions(link=LinkOptions(latency_step_s=0.0))).validate()
    j = NoiseOptions().to_json()["link"]
    assert j["content"] and j["outage"] and j["min_deviation_mps2"] == 0.1
    assert math.isclose(LinkOptions().max_latency_s, 0.3)


def test_replay_of_a_high_grade_log_says_the_noise_limits_detection(tmp_path) -> None:
    """The default command on a nominal drive with the ``high`` grade's sensors: the
    thresholds are the variant's own, derived for the log (no self-calibration), and the
    findings warn that the log's noise limits what can be detected, naming what the V2V
    link tests still see."""
    import json

    from typer.testing import CliRunner

    from forensic.cli.app import app
    from forensic.trace import write_trace

    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=60.0, impairments=GRADES["high"])
    path = write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=2), tmp_path / "high.parquet")
    result = CliRunner().invoke(app, ["replay", str(path), "--out", str(tmp_path / "f.json"), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["config"]["variant"] == "control-residual"
    assert doc["config"]["thresholds_source"]["applied"] == "derived"
    flagged = [v["index"] for v in doc["vehicles"] if v["verdict"] != "nominal"]
    assert len(flagged) <= 1
    limits = [w for w in doc["warnings"] if w["code"] == "noise_limits_detection"]
    assert limits and "V2V messages that differ from the sender's own log" in limits[0]["message"]


def test_a_link_slower_than_the_grid_keeps_its_sensitivity() -> None:
    """Messages at 10 Hz on a 100 Hz grid: between two of them the last one holds (not the
    sender's control), so an FDI offset keeps its full size in the residual."""
    rng = np.random.default_rng(2)
    ta = np.arange(6001) * 0.01  # 60 s on a 100 Hz grid
    acc = np.zeros((1, 6001, 3))
    ctl = np.zeros((1, 6001, 3))
    for i in range(3):
        w, ph = 0.3 + 0.1 * i, 0.5 * i
        acc[0, :, i] = 0.6 * np.sin(w * ta + ph)
        ctl[0, :, i] = acc[0, :, i] + SIGMA * 0.6 * w * np.cos(w * ta + ph)
    rx = np.full(ctl.shape, np.nan)
    rx[:, ::10] = ctl[:, ::10]
    rx[0, ta >= 30.0, 1] += 0.2
    meas = acc + rng.normal(0, 0.02, acc.shape)
    res = _run(ta, rx, meas)
    assert res.report[0]["outage"]["message_period_s"] == pytest.approx(0.1)
    flag = np.nan_to_num(res.content_ratio) > 1.0
    assert not flag[:, 0, [0, 2]].any()
    assert flag[:, 0, 1].any() and 30.0 <= ta[np.argmax(flag[:, 0, 1])] <= 31.5
    assert np.nanmedian(res.deviation_mps2[ta >= 33.0, 0, 1]) == pytest.approx(0.2, abs=0.03)


def test_the_fast_nanmedian_gives_numpys_values() -> None:
    """Long and short slices, odd and even counts of finite values, all-NaN slices, ties and
    infinities, along each axis, with and without keepdims."""
    from forensic.noise_estimation import nanmedian

    rng = np.random.default_rng(7)
    for shape in ((1500, 1, 11), (601, 3), (599, 4), (2000,), (40, 700)):
        x = rng.normal(size=shape)
        x[rng.random(shape) < 0.1] = np.nan
        x = np.where(rng.random(shape) < 0.05, np.round(x), x)  # ties
        flat = x.reshape(shape[0], -1)
        flat[:, 0] = np.nan  # an all-NaN slice
        if flat.shape[1] > 2:
            flat[::2, 1] = np.nan  # an even count of finite values
            flat[5, 2] = np.inf
        for axis in range(x.ndim):
            for keepdims in (False, True):
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    want = np.nanmedian(x, axis=axis, keepdims=keepdims)
                np.testing.assert_array_equal(nanmedian(x, axis=axis, keepdims=keepdims), want)


@pytest.mark.parametrize("stride", [1, 3])
def test_the_compiled_latency_search_gives_the_numpy_codes_values(stride) -> None:
    """:func:`forensic.link_kernel.latency_spreads` against its numpy oracle bit for bit: a
    jittered grid, gaps in what is tested, ties, an infinity, long slices (bracketed
    selections) and short ones, two runs; ``spreads_of`` against the oracle's last shift."""
    from forensic.link_kernel import latency_spreads, spreads_of, spreads_reference

    rng = np.random.default_rng(3)
    for K in (50, 900, 7000):
        t = np.cumsum(rng.uniform(0.09, 0.11, K))
        f_u = np.cumsum(rng.normal(size=(K, 2, 3)), axis=0) * 0.05
        f_rx = np.roll(f_u, 2, axis=0) + rng.normal(0, 0.02, (K, 2, 3))
        f_rx[:, 1, 2] = np.round(f_rx[:, 1, 2], 1)  # ties
        tested = rng.random((K, 2, 3)) > 0.05
        tested[: K // 3, 0, 1] = False
        tested[:, 1, 0] = False  # never tested: NaN
        f_rx[K // 2, 0, 2] = np.inf
        lags = np.arange(0.0, 0.3 + 1e-12, 0.01)
        want = spreads_reference(t, f_rx, f_u, tested, lags, 20, stride)
        got = latency_spreads(t, f_rx, f_u, tested, lags, 20, stride)
        assert got.shape == (31, 2, 3)
        np.testing.assert_array_equal(got, want)
        assert np.isnan(got[:, 1, 0]).all() and np.isfinite(got[:, 0, 0]).all()
        from forensic.link_tests import _shifted

        ell = np.where(tested, f_rx - _shifted(f_u, t, -0.3), np.nan)
        np.testing.assert_array_equal(spreads_of(ell, 20, stride), want[-1])


def test_the_compiled_spread_is_exact_when_its_sample_misleads_its_brackets() -> None:
    """Differences whose evenly spaced sample is all outliers (both brackets miss: the
    fallback selects among all), whose middle is one repeated value (ties), or mostly NaN:
    numpy's robust spread, bit for bit."""
    from forensic.link_kernel import _SAMPLE, spreads_of
    from forensic.link_tests import _robust_scale

    rng = np.random.default_rng(11)
    lag_k, K = 20, 8000
    k0, n_d = lag_k, K - lag_k
    sampled = k0 + (np.arange(_SAMPLE) * n_d) // _SAMPLE
    cases = []
    d = rng.normal(size=K)
    d[sampled] = 1e3 + rng.normal(size=_SAMPLE)  # the sample: all far above the median
    cases.append(d)
    d = np.round(rng.normal(size=K), 0)  # three values hold nearly all
    cases.append(d)
    cases.append(rng.normal(size=K))
    ell = np.zeros((K, len(cases)))
    for c, d in enumerate(cases):
        for k in range(lag_k, K):
            ell[k, c] = ell[k - lag_k, c] + d[k]
    ell[rng.random(K) < 0.3, 2] = np.nan  # about half the differences
    diffs = np.full_like(ell, np.nan)
    diffs[lag_k:] = ell[lag_k:] - ell[:-lag_k]
    np.testing.assert_array_equal(spreads_of(ell, lag_k, 1), _robust_scale(diffs) / math.sqrt(2.0))


def test_the_compiled_time_since_the_last_event_is_numpys() -> None:
    """:func:`forensic.link_kernel.since_last` against the running maximum of numpy: events
    at the first sample, never, everywhere, on a jittered grid, (K, B, n) and (K, B, 1)."""
    from forensic.link_kernel import since_last

    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.05, 0.15, 500))
    for shape in ((500, 2, 4), (500, 3, 1)):
        event = rng.random(shape) < 0.02
        event[0, 0] = True
        event[:, -1, -1] = False
        event[:, 1, 0] = True
        last = np.where(event, t.reshape(-1, *([1] * (len(shape) - 1))), -np.inf)
        np.maximum.accumulate(last, axis=0, out=last)
        want = t.reshape(-1, *([1] * (len(shape) - 1))) - last
        got = since_last(t, np.swapaxes(np.swapaxes(event, 0, 1).copy(), 0, 1))  # a strided view
        np.testing.assert_array_equal(got, want)
        assert np.isinf(got[:, -1, -1]).all() and (got[:, 1, 0] == 0).all()


def test_the_compiled_nan_to_num_is_numpys() -> None:
    """NaN and both infinities, 1 to 3 dimensions, strided views, another value for NaN."""
    from forensic.link_kernel import nan_to_num

    rng = np.random.default_rng(9)
    x = rng.normal(size=(2, 300, 5))
    x[rng.random(x.shape) < 0.1] = np.nan
    x[0, 5, 3], x[1, 6, 2] = np.inf, -np.inf
    for v in (x, np.swapaxes(x, 0, 1), x[:, :, 1:], x[0], x[0, :, 2]):
        for nan in (0.0, -np.inf):
            got = nan_to_num(v, nan=nan)
            assert got.flags.c_contiguous and got.shape == v.shape
            np.testing.assert_array_equal(got, np.nan_to_num(v, nan=nan))


def test_the_noise_scale_by_compiled_medians_is_numpys() -> None:
    """:func:`forensic.noise_estimation.noise_scale` against the same with ``np.median``:
    followers with too few samples, NaN, ties, two runs."""
    from forensic.noise_estimation import _MAD_TO_SIGMA, noise_scale

    rng = np.random.default_rng(13)
    K, B, n = 3000, 2, 5
    x = rng.normal(0, 1.7, (K, B, n))
    x[:, 0, 1] = np.round(x[:, 0, 1])
    x[rng.random(x.shape) < 0.05] = np.nan
    ok = rng.random(x.shape) < 0.9
    ok[:, 1, 3] = False
    want = np.ones(B)
    use = ok & np.isfinite(x)
    for b in range(B):
        sds = [_MAD_TO_SIGMA * float(np.median(np.abs(v - np.median(v))))
               for v in (x[use[:, b, i], b, i] for i in range(n)) if v.size >= 100]
        want[b] = max(1.0, float(np.median(sds)))
    np.testing.assert_array_equal(noise_scale(x, ok), want)
    assert (want > 1.0).all()
