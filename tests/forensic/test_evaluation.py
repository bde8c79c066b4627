"""Evaluation: the campaign recipe, metrics on a hand-made case, a small seeded campaign
(bounded, deterministic), the CUSUM baseline in closed form, the CLI and the HTML page."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from forensic.baselines import CusumConfig, cusum_statistic
from forensic.cli import app
from forensic.errors import ConfigError
from forensic.evaluation import (
    EvaluationSetup,
    attack_campaign,
    detector_metrics,
    evaluate,
    stat_summary,
)
from forensic.observer import BankConfig
from forensic.provenance import dumps_deterministic
from reports.evaluation import render_html

SMALL = EvaluationSetup(runs=24, duration_s=20.0, rate_hz=10.0, chunk_runs=24)


def test_cusum_closed_form() -> None:
    t = np.arange(11) * 0.1
    r = np.ones((1, 11, 2))
    r[0, :, 1] = 0.1  # below the drift: stays at 0
    g = cusum_statistic(r, t, drift_m=0.25)
    np.testing.assert_allclose(g[0, :, 0], 0.075 * np.arange(11), atol=1e-12)
    np.testing.assert_array_equal(g[0, :, 1], 0.0)
    r[0, 5, 0] = np.nan  # a gap restarts the sum
    g = cusum_statistic(r, t, drift_m=0.25)
    assert np.isnan(g[0, 5, 0]) and g[0, 6, 0] == pytest.approx(0.075)
    with pytest.raises(ConfigError, match="drift_m"):
        CusumConfig(drift_m=0.0).validate()


def test_campaign_recipe() -> None:
    runs = attack_campaign(replace(SMALL, runs=120), np.random.default_rng(5))
    labels = [r.label for r in runs]
    assert labels.count("nominal") == 20
    assert {"mixed"} <= set(labels) and any(lab.startswith("v2i/") for lab in labels)
    for r in runs:
        sc = r.scenario
        assert (r.label == "nominal") == (not sc.attacks)
        for a in sc.attacks:
            assert 0.15 * sc.duration_s - 1e-9 <= a.start_s <= 0.6 * sc.duration_s + 1e-9
            if a.window_s is not None:
                assert a.window_s <= a.start_s
            if a.channel == "v2i" and a.kind in ("dos", "replay"):
                assert sc.mode_schedule, "a V2I DoS/replay needs a mode switch to have an effect"
    again = attack_campaign(replace(SMALL, runs=120), np.random.default_rng(5))
    assert [r.scenario for r in again] == [r.scenario for r in runs]


def test_metrics_on_a_hand_made_case() -> None:
    # Three runs of K = 10 samples and 2 followers: run 0 attacked on follower 1 from k = 4,
    # crossing at k = 6; run 1 attacked on follower 2 from k = 2, never crossing, with a
    # false flag on follower 1; run 2 nominal with a flag on follower 2.
    stat = np.zeros((3, 10, 2))
    stat[0, 6:, 0] = 1.0
    stat[1, 3, 0] = 2.0
    stat[2, 8, 1] = 0.7
    onset = np.array([4, 2, -1])
    grid = np.array([0.5, 1.5])
    s = stat_summary(stat, onset, grid, op=0.5)
    np.testing.assert_array_equal(s["first_post_k"], [[6, -1], [3, -1], [-1, -1]])
    np.testing.assert_array_equal(s["cross_k"][0, 0], [6, -1])
    v2v = np.array([[True, False], [False, True], [False, False]])
    v2i = np.zeros_like(v2v)
    m = detector_metrics(s, onset, v2v, v2i, ["v2v/dos", "v2v/fdi", "nominal"], grid, 0.1, 1.0, 0.5,
                         isolation=False)
    assert m["detection_probability"]["k"] == 1 and m["detection_probability"]["n"] == 2
    assert m["delay"]["mean_s"] == pytest.approx(0.2)
    assert m["false_alarm_probability_runs"]["p"] == 1.0
    assert m["false_alarm_probability_vehicles"]["p"] == 0.5
    assert m["false_flags_unattacked_vehicles"]["k"] == 1
    assert m["roc"]["pd"] == [0.5, 0.0] and m["roc"]["pfa"] == [1.0, 0.0]
    assert m["by_class"]["v2v/fdi"]["detection_probability"] == 0.0


def _check_bounded(doc: dict) -> None:
    for d in doc["detectors"].values():
        for key in ("detection_probability", "false_alarm_probability_runs", "false_alarm_probability_vehicles",
                    "false_flags_unattacked_vehicles", "isolation_accuracy_vehicles", "isolation_accuracy_runs"):
            if key in d and d[key]["p"] is not None:
                assert 0.0 <= d[key]["ci95"][0] <= d[key]["p"] <= d[key]["ci95"][1] <= 1.0, key
        for p in d["roc"]["pd"] + d["roc"]["pfa"]:
            assert p is None or 0.0 <= p <= 1.0
        assert d["auc"] is None or 0.0 <= d["auc"] <= 1.0


def test_small_campaign_is_bounded_and_deterministic() -> None:
    doc = evaluate(SMALL, BankConfig())
    assert doc["runs"] == {**doc["runs"], "total": 24, "nominal": 4, "attacked": 20}
    assert set(doc["detectors"]) == {"paper", "recovered-control", "measured-inputs", "cusum"}
    for name in ("paper", "recovered-control", "measured-inputs", "cusum"):
        d = doc["detectors"][name]
        assert d["detection_probability"]["n"] == 20 and d["false_alarm_probability_runs"]["n"] == 4, name
        assert d["detection_probability"]["p"] == d["detection_probability"]["k"] / 20
    _check_bounded(doc)
    assert dumps_deterministic(evaluate(SMALL, BankConfig())) == dumps_deterministic(doc)
    with pytest.raises(ConfigError):
        evaluate(SMALL, BankConfig(), variants=())


def test_evaluate_cli_writes_json_and_a_safe_html_page(tmp_path) -> None:
    out, html = tmp_path / "r.json", tmp_path / "r.html"
    args = ["evaluate", "--runs", "24", "--duration", "20", "--rate", "10", "--variants", "recovered-control",
            "--out", str(out), "--html", str(html), "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert json.loads(out.read_text()) == doc
    assert set(doc["detectors"]) == {"recovered-control", "cusum"}
    page = html.read_text()
    assert "default-src 'none'" in page and "<svg" in page and "<script" not in page
    assert "http://" not in page.replace("http://www.w3.org", "") and "https://" not in page
    bad = CliRunner().invoke(app, ["evaluate", "--runs", "24", "--variants", "bogus"])
    assert bad.exit_code == 2 and "bogus" in bad.output  # an unknown variant is a usage error


def test_html_escapes_strings() -> None:
    doc = evaluate(replace(SMALL, runs=12), BankConfig(), variants=("recovered-control",),
                   thresholds_source="<script>alert(1)</script>")
    page = render_html(doc)
    assert "<script>alert(1)" not in page and "&lt;script&gt;" in page
