"""Thresholds derived for each log: impairment estimates, the auto policy, verdicts on noisy logs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import polars as pl
import pytest

from forensic.attacks import Attack
from forensic.errors import ConfigError
from forensic.findings import build_findings
from forensic.impairments import GRADES
from forensic.observer import BankConfig
from forensic.profiles import builtin_profile
from forensic.replay import data_grid, replay
from forensic.scenarios import get_scenario
from forensic.self_calibration import (
    SelfCalibrationOptions,
    estimate_impairments,
    gumbel_quantile,
    needs_calibration,
)
from forensic.simulator import simulate

FAST = SelfCalibrationOptions(runs=12)


def _trace(name: str = "nominal-highway", grade: str = "mid", seed: int = 3, **changes: object):
    sc = replace(get_scenario(name), duration_s=60.0, impairments=GRADES[grade], **changes)
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=seed)


@pytest.fixture(scope="module")
def mid_trace():
    return _trace()


def test_impairments_estimated_from_the_log(mid_trace) -> None:
    imp, report = estimate_impairments(mid_trace)
    est = report["estimated"]
    mid = GRADES["mid"]
    assert est["noise_gap_m"] == pytest.approx(mid.noise_gap_m, rel=0.15)
    assert est["noise_speed_mps"] == pytest.approx(mid.noise_speed_mps, rel=0.15)
    assert est["noise_accel_mps2"] == pytest.approx(mid.noise_accel_mps2, rel=0.25)
    assert est["bias_accel_mps2"] == pytest.approx(mid.bias_accel_mps2, abs=0.01)
    assert est["v2v_loss"] == pytest.approx(mid.v2v_loss, abs=0.03)
    assert 0 < est["jitter_s"] < 3 * mid.jitter_s
    assert report["assumed"]["disturbance_mps2"] == 0.01  # not identifiable: an assumption, said so
    assert imp.noise_gap_m == est["noise_gap_m"]
    assert needs_calibration(report, FAST)


def test_clean_log_keeps_the_fixed_thresholds_and_the_paper_verdicts() -> None:
    tr = simulate(get_scenario("paper-v2i-fdi"), builtin_profile("highway", 60.0), seed=1)
    res = replay(tr, BankConfig(), calibration=FAST)
    assert res.thresholds_source["applied"] == "fixed"
    assert (res.config.j_ds, res.config.j_is) == (0.25, 0.75)
    assert [i + 1 for i, k in enumerate(res.outputs.detected_k[0]) if k >= 0] == [8]


def test_noisy_nominal_log_calibrated_no_false_alarm(mid_trace) -> None:
    fixed = replay(mid_trace, BankConfig(), calibration=SelfCalibrationOptions(policy="fixed"))
    assert (fixed.outputs.detected_k >= 0).mean() > 0.5  # the paper's thresholds: most followers flagged
    res = replay(mid_trace, BankConfig(), calibration=FAST)
    src = res.thresholds_source
    assert src["applied"] == "calibrated" and src["grid"]["kind"] == "regular"
    assert res.config.j_ds > 1.0
    assert (res.outputs.detected_k < 0).all()
    doc = build_findings(res, mid_trace, None)
    assert doc["config"]["thresholds_source"]["calibration"]["runs"] == FAST.runs
    assert any("noise limits what can be detected" in w["message"] for w in doc["warnings"])


def test_noisy_attacked_log_still_detected_and_isolated() -> None:
    tr = _trace("paper-v2i-fdi", "low", seed=5)
    res = replay(tr, BankConfig(), calibration=FAST)
    assert res.thresholds_source["applied"] == "calibrated"
    det = [i + 1 for i, k in enumerate(res.outputs.detected_k[0]) if k >= 0]
    iso = [i + 1 for i, k in enumerate(res.outputs.isolated_k[0]) if k >= 0]
    assert det == [8] and iso == [8]
    assert res.inputs.t_s[res.outputs.detected_k[0][7]] >= 20.0


def test_user_thresholds_are_kept(mid_trace) -> None:
    res = replay(mid_trace, BankConfig(J_DS=3.0, J_IS=2.0), calibration=SelfCalibrationOptions(policy="calibrated"))
    assert res.thresholds_source["applied"] == "fixed"
    assert (res.config.j_ds, res.config.j_is) == (3.0, 2.0)


def test_calibration_is_deterministic(mid_trace) -> None:
    a = replay(mid_trace, BankConfig(), calibration=FAST).thresholds_source
    b = replay(mid_trace, BankConfig(), calibration=FAST).thresholds_source
    assert a == b


def test_gumbel_quantile_of_gaussian_maxima() -> None:
    rng = np.random.default_rng(0)
    m = rng.normal(size=(20000, 100)).max(axis=1)
    # Maxima of Gaussian samples have a lighter tail than Gumbel's: the fit errs high, a little.
    ratio = gumbel_quantile(m, 0.99) / np.quantile(m, 0.99)
    assert 1.0 <= ratio <= 1.06


def test_options_validated() -> None:
    for bad in (SelfCalibrationOptions(policy="sometimes"), SelfCalibrationOptions(runs=1),
                SelfCalibrationOptions(false_alarms_per_vehicle_hour=0.0)):
        with pytest.raises(ConfigError):
            bad.validate()
    assert SelfCalibrationOptions().pfa_for(60.0) == pytest.approx(0.005, rel=0.01)


def test_jittered_stamps_make_a_regular_grid_with_the_same_verdicts() -> None:
    sc = replace(get_scenario("paper-v2i-fdi"), impairments=replace(GRADES["clean"], jitter_s=0.005))
    tr = simulate(sc, builtin_profile("highway", 60.0), seed=2)
    grid, choice = data_grid(tr)
    assert choice["kind"] == "regular" and grid.size == 601
    res = replay(tr, BankConfig(), calibration=SelfCalibrationOptions(policy="fixed"))
    assert [i + 1 for i, k in enumerate(res.outputs.detected_k[0]) if k >= 0] == [8]
    assert [i + 1 for i, k in enumerate(res.outputs.isolated_k[0]) if k >= 0] == [8]
    plain = simulate(get_scenario("paper-v2i-fdi"), builtin_profile("highway", 60.0), seed=2)
    assert data_grid(plain)[1]["kind"] == "union"


def test_attacks_are_not_in_the_calibration_runs(mid_trace) -> None:
    """The calibration simulates nominal drives only, whatever the log holds."""
    tr = _trace("nominal-highway", "mid", seed=3, attacks=(Attack("v2v", "fdi", (4,), 30.0, value=2.0),))
    a = replay(mid_trace, BankConfig(), calibration=FAST).thresholds_source["calibration"]
    b = replay(tr, BankConfig(), calibration=FAST).thresholds_source["calibration"]
    assert b["J_DS"] == pytest.approx(a["J_DS"], rel=0.5)


def test_evaluate_per_grade_with_calibrated_thresholds() -> None:
    from forensic.evaluation import EvaluationSetup, evaluate_grades

    setup = EvaluationSetup(runs=12, duration_s=30.0, rate_hz=10.0, workers=1)
    doc = evaluate_grades(setup, BankConfig(), [GRADES["clean"], GRADES["mid"]], ("recovered-control",),
                          calibrate_per_grade=True, calibration_runs=10)
    clean, mid = doc["impairment_grades"]
    j_clean = clean["thresholds"]["recovered-control"]["J_DS"]
    j_mid = mid["thresholds"]["recovered-control"]["J_DS"]
    assert j_mid > 10 * j_clean  # the mid grade's noise raises the threshold
    d = mid["detectors"]["recovered-control"]
    assert d["operating_threshold"] == pytest.approx(j_mid)
    fixed = evaluate_grades(setup, BankConfig(), [GRADES["mid"]], ("recovered-control",))
    p_fixed = fixed["impairment_grades"][0]["detectors"]["recovered-control"]["false_alarm_probability_vehicles"]["p"]
    assert p_fixed > 0.5  # the paper's thresholds on mid-grade logs
    assert d["false_alarm_probability_vehicles"]["p"] < 0.2  # small campaign: a loose bound


def test_evaluate_cli_threshold_policy(tmp_path) -> None:
    import json

    from typer.testing import CliRunner

    from forensic.cli import app

    out = tmp_path / "e.json"
    res = CliRunner().invoke(app, ["evaluate", "--runs", "12", "--rate", "10", "--duration", "30", "--variants",
                                   "recovered-control", "--impairments", "mid", "--threshold-policy", "calibrated",
                                   "--workers", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    grade = json.loads(out.read_text())["impairment_grades"][0]
    assert grade["thresholds"]["recovered-control"]["J_DS"] > 1.0
    bad = CliRunner().invoke(app, ["evaluate", "--threshold-policy", "sometimes"])
    assert bad.exit_code == 2


def test_one_series_noise_is_robust_sigmas_bit_for_bit() -> None:
    from forensic.noise_estimation import robust_sigma
    from forensic.self_calibration import _floats, _robust_sigma_1d

    rng = np.random.default_rng(4)
    for size in (40, 599, 603, 5000, 50_001):
        x = np.cumsum(rng.normal(size=size)) * 0.01 + rng.normal(size=size) * 0.003
        assert _robust_sigma_1d(x) == float(robust_sigma(x[None, :])[0])
        x[size // 3] = np.nan
        assert _robust_sigma_1d(x) == float(robust_sigma(x[None, :])[0])
    col = pl.Series("a", [1.0, None, 3.0])
    np.testing.assert_array_equal(_floats(col), [1.0, np.nan, 3.0])
    np.testing.assert_array_equal(_floats(pl.Series("b", [1, 2], dtype=pl.Int32)), [1.0, 2.0])
    np.testing.assert_array_equal(_floats(pl.Series("c", [0.5, 2.0])), [0.5, 2.0])
