"""Calibration: exact intervals against closed forms, thresholds that hold on fresh seeds,
the thresholds file and its validation, the CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from forensic.calibration import (
    THRESHOLDS_FORMAT,
    CalibrationSetup,
    calibrate,
    clopper_pearson,
    exceedance,
    load_cusum,
    load_thresholds,
    nominal_maxima,
    quantile_ci,
    threshold_for,
    unit_maxima,
)
from forensic.cli import app
from forensic.errors import ConfigError
from forensic.observer import BankConfig

SMALL = CalibrationSetup(runs=40, duration_s=20.0, rate_hz=10.0, pfa=0.1, chunk_runs=40, is_null="nominal")


def test_clopper_pearson_closed_forms_and_beta_quantiles() -> None:
    # k = 0: the upper bound solves (1 - p)^n = a/2; k = n mirrors it.
    lo, hi = clopper_pearson(0, 10)
    assert lo == 0.0
    assert hi == pytest.approx(1 - 0.025 ** (1 / 10), abs=1e-12)
    lo, hi = clopper_pearson(10, 10)
    assert (lo, hi) == (pytest.approx(0.025 ** (1 / 10), abs=1e-12), 1.0)
    # The textbook value for 5 of 10 at 95 %: [0.187086, 0.812914].
    lo, hi = clopper_pearson(5, 10)
    assert (lo, hi) == (pytest.approx(0.187086, abs=1e-6), pytest.approx(0.812914, abs=1e-6))
    lo, hi = clopper_pearson(3, 720, 0.9)
    assert lo == pytest.approx(stats.beta.ppf(0.05, 3, 718), rel=1e-12)
    assert hi == pytest.approx(stats.beta.ppf(0.95, 4, 717), rel=1e-12)
    with pytest.raises(ConfigError):
        clopper_pearson(3, 2)


def test_threshold_order_statistic_and_its_interval() -> None:
    m = np.arange(1.0, 101.0)  # 1..100
    assert threshold_for(m, 0.05) == 95.0  # five values exceed it
    assert int(np.sum(m > threshold_for(m, 0.05))) == 5
    assert threshold_for(m, 0.001) == 100.0
    # Coverage of the order-statistic interval of the 0.9 quantile of U(0, 1).
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(400):
        lo, hi = quantile_ci(rng.uniform(size=200), 0.9, 0.95)
        hits += lo <= 0.9 <= hi
    assert 0.93 <= hits / 400 <= 0.99
    lo, hi = quantile_ci(np.arange(10.0), 0.99)
    assert hi is None  # ten values cannot bound the 99 % quantile from above


def test_thresholds_hold_on_fresh_seeds_within_the_interval() -> None:
    config = BankConfig()
    doc = calibrate(SMALL, config)
    assert doc["format"] == THRESHOLDS_FORMAT
    assert doc["ci"]["J_DS"]["achieved"]["alarms"] <= int(SMALL.pfa * SMALL.runs)
    fresh = nominal_maxima(replace(SMALL, seed=12345), config)
    for name, key in (("J_DS", "r_c"), ("J_IS", "psi")):
        row = exceedance(unit_maxima(fresh[key], "run"), doc[name], 0.95)
        lo, hi = row["pfa_ci"]
        assert lo <= SMALL.pfa <= hi, (name, row)
    # The paper's thresholds are reported on the same runs.
    assert set(doc["paper_thresholds"]["false_alarms"]) >= {"J_DS", "J_IS"}
    # Every isolator was started in the nominal runs (J_DS at the smallest positive float).
    assert doc["isolator_activation"]["activated_fraction"] == 1.0
    # Deterministic.
    assert calibrate(SMALL, config) == doc


def test_isolation_threshold_under_v2v_attacks() -> None:
    """With V2V-only attacked runs in the null set, J_IS bounds their isolator residuals too."""
    setup = replace(SMALL, is_null="v2v")
    doc = calibrate(setup, BankConfig())
    assert doc["J_DS"] == calibrate(SMALL, BankConfig())["J_DS"]
    achieved = doc["ci"]["J_IS"]["achieved"]
    assert achieved["units"] == 2 * setup.runs
    assert achieved["alarms"] <= int(setup.pfa * 2 * setup.runs)
    assert doc["ci"]["J_IS"]["null"] == "nominal runs and V2V-only attacked runs"
    with pytest.raises(ConfigError, match="^is_null must be one of"):
        replace(SMALL, is_null="v2i").validate()


def test_per_vehicle_unit_uses_every_follower() -> None:
    m = np.array([[0.1, 0.5], [0.2, 0.3]])
    np.testing.assert_array_equal(unit_maxima(m, "run"), [0.5, 0.3])
    assert unit_maxima(m, "vehicle").size == 4


def _write(tmp_path, doc) -> str:
    p = tmp_path / "t.json"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return p


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ("{not json", "not valid JSON"),
        ([1, 2], "expected a JSON object"),
        ({"J_DS": 0.2, "J_IS": 0.5}, "field 'format'"),
        ({"format": "forensic.thresholds/2", "J_DS": 0.2, "J_IS": 0.5}, "field 'format'"),
        ({"format": THRESHOLDS_FORMAT, "J_IS": 0.5}, "field 'J_DS': required"),
        ({"format": THRESHOLDS_FORMAT, "J_DS": -1.0, "J_IS": 0.5}, "field 'J_DS'"),
        ({"format": THRESHOLDS_FORMAT, "J_DS": 0.2, "J_IS": "0.5"}, "field 'J_IS'"),
        ({"format": THRESHOLDS_FORMAT, "J_DS": True, "J_IS": 0.5}, "field 'J_DS'"),
        ({"format": THRESHOLDS_FORMAT, "J_DS": 0.2, "J_IS": 0.0}, "field 'J_IS'"),
    ],
)
def test_load_thresholds_names_the_bad_field(tmp_path, doc, match) -> None:
    with pytest.raises(ConfigError, match=match):
        load_thresholds(_write(tmp_path, doc))


def test_load_thresholds_reads_what_calibrate_writes(tmp_path) -> None:
    with pytest.raises(ConfigError, match="no such thresholds file"):
        load_thresholds(tmp_path / "missing.json")
    out = tmp_path / "th.json"
    result = CliRunner().invoke(app, ["calibrate", "--runs", "12", "--duration", "20", "--rate", "10",
                                      "--pfa", "0.1", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert load_thresholds(out) == {"J_DS": doc["J_DS"], "J_IS": doc["J_IS"]}
    cusum = load_cusum(out)
    assert cusum is not None and cusum.h_m_s == doc["baselines"]["cusum"]["h_m_s"]
    bad = dict(doc, baselines={"cusum": {"drift_m": 0.25, "h_m_s": -1}})
    with pytest.raises(ConfigError, match="h_m_s"):
        load_cusum(_write(tmp_path, bad))


def test_calibrate_cli_rejects_bad_options() -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["calibrate", "--runs", "4", "--pfa", "1.5"])
    assert result.exit_code == 2  # an option value out of range is a usage error (README)
    assert "--pfa" in result.output
    result = runner.invoke(app, ["calibrate", "--runs", "4", "--profiles", "moon"])
    assert result.exit_code == 2  # not a built-in profile nor a path: usage
    assert "moon" in result.output
    result = runner.invoke(app, ["calibrate", "--runs", "4", "--variant", "nope"])
    assert result.exit_code == 2 and "known variants" in result.output  # a usage error, as in replay and audit
