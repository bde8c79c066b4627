"""A follower judged at a stated sensitivity (forensic/model_uncertainty.py,
forensic/model_judgement.py): the identified law's equation error on its fit data enters the
noise-aware detector's thresholds as model uncertainty, the findings state the smallest
detectable deviation it leaves, and a follower whose test is too insensitive is not judged."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from forensic import identification as idf
from forensic import model_judgement as mj
from forensic import model_uncertainty as mu
from forensic.attacks import Attack
from forensic.bank_types import BankConfig
from forensic.cli.app import app
from forensic.control_residual import control_residuals
from forensic.errors import ConfigError
from forensic.model import FollowerModel, PlatoonModel, load_model_file
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import read_trace, write_trace

runner = CliRunner()


def _law() -> FollowerModel:
    return idf.random_follower_law("acc", np.random.default_rng(3))[0]


# ------------------------------------------------------------------ the model file

def test_a_stated_model_error_round_trips_and_an_unstated_one_writes_the_old_json() -> None:
    law = _law()
    plain = PlatoonModel(followers={1: law})
    assert "model_error" not in json.dumps(plain.to_json())  # older files keep their bytes
    stated = PlatoonModel(followers={1: replace(law, model_error_mps2=0.4, model_error_lag1=0.9)})
    doc = stated.to_json()
    assert doc["followers"]["1"]["model_error"] == {"std_mps2": 0.4, "lag1": 0.9}
    again = PlatoonModel.from_json(doc)
    assert again == stated and again.model_error(1) == (0.4, 0.9) and again.model_error(2) == (0.0, 0.0)
    # A zero is a statement too (the noise explains the whole error), not an absence.
    zero = PlatoonModel.from_json(PlatoonModel(followers={1: replace(law, model_error_mps2=0.0)}).to_json())
    assert zero.followers[1].model_error_mps2 == 0.0
    # The bank's laws do not change: the model error is not part of the law.
    assert stated.for_follower(1) == plain.for_follower(1)


@pytest.mark.parametrize(("field", "message"), [
    ({"std_mps2": -1.0}, "model_error.std_mps2 must be >= 0"),
    ({"std_mps2": 0.3, "lag1": 1.0}, r"model_error.lag1 must be in \[0, 1\)"),
    ({"std_mps2": "big"}, "invalid or missing field"),
])
def test_a_bad_model_error_is_named_with_the_file_and_the_follower(tmp_path: Path, field: dict, message: str) -> None:
    doc = PlatoonModel(followers={2: _law()}).to_json()
    doc["followers"]["2"]["model_error"] = field
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=message) as err:
        load_model_file(bad)
    assert str(bad) in str(err.value) and "followers.2" in str(err.value)


def test_the_detector_adds_the_model_uncertainty_to_its_noise() -> None:
    var, cov, rate = mu.model_uncertainty_terms(PlatoonModel(), 2, 0.1, 20.0)
    assert not var.any() and not cov.any() and not rate.any()
    law = _law()
    model = PlatoonModel(followers={2: replace(law, model_error_mps2=0.5, model_error_lag1=0.9)})
    var, cov, rate = mu.model_uncertainty_terms(model, 2, 0.1, 20.0)
    assert var.tolist() == [0.0, 0.25] and cov[1] == pytest.approx(0.225)
    assert rate[1] == pytest.approx(0.25 * 19.0)  # (1 + c) / (1 - c) samples of correlation
    slow = PlatoonModel(followers={2: replace(law, model_error_mps2=0.5, model_error_lag1=0.999)})
    assert mu.model_uncertainty_terms(slow, 2, 0.1, 20.0)[2][1] == pytest.approx(0.25 * 100.0)  # half the baseline


def test_the_upper_bound_grows_as_the_fit_data_hold_fewer_independent_samples() -> None:
    assert mu.upper_factor(1000.0) == pytest.approx(1.0, abs=0.06)
    assert 1.5 < mu.upper_factor(10.0) < 1.7
    assert mu.upper_factor(1.0) > 10.0  # one independent sample establishes nothing


# ------------------------------------------------------------------ simulated platoons

def _run(folder: Path, model: PlatoonModel, seed: int, attacks: tuple = (), std: float = 0.02,
         hold_s: float = 0.1, n_vehicles: int = 3, duration_s: float = 240.0) -> Path:
    sc = Scenario("mu", "", n_vehicles=n_vehicles, mode=1, duration_s=duration_s, rate_hz=10.0,
                  uncertainty=Uncertainty(std=std, hold_s=hold_s, cap_fraction=0.5), model=model, attacks=attacks)
    trace = simulate(sc, builtin_profile("urban", duration_s), seed=seed)
    meta = json.loads(json.dumps(trace.meta))
    meta["platoon"]["model"] = None
    out = folder / f"log{seed}.parquet"
    write_trace(type(trace)(trace.frame, meta), out)
    return out


def test_the_measured_error_is_small_for_the_true_law_and_large_for_a_wrong_one(tmp_path: Path) -> None:
    law = _law()
    true = PlatoonModel(followers={1: law, 2: law})
    inputs = trace_to_inputs(read_trace(_run(tmp_path, true, 0)), 1.0)[1]
    right = mu.measure([("log", inputs)], true)
    # The paper's CACC law for followers that run an ACC: a large error, stated.
    wrong = mu.measure([("log", inputs)], PlatoonModel(followers={1: PlatoonModel().followers.get(1) or FollowerModel(
        PlatoonModel().modes, 0.1, 5.0), 2: FollowerModel(PlatoonModel().modes, 0.1, 5.0)}))
    for i in (1, 2):
        assert right[i]["estimate_mps2"] < 0.05 and right[i]["samples"] > 1000
        assert wrong[i]["estimate_mps2"] > 5 * right[i]["estimate_mps2"] + 0.05
        assert wrong[i]["std_mps2"] >= wrong[i]["estimate_mps2"] and 0 <= wrong[i]["lag1"] < 1
    # A window and the rejected blocks are left out, as identify left them out.
    part = mu.measure([("log", inputs)], true, followers=[2], window_s=(0.0, 120.0),
                      rejected={2: [{"log": "log", "t0_s": 60.0, "t1_s": 120.0}]})
    assert set(part) == {2} and part[2]["samples"] < 0.3 * right[2]["samples"]
    # A stated error changes nothing but the thresholds: no model error is the old result.
    cfg = BankConfig(variant="control-residual", model=true)
    base = control_residuals(inputs, cfg)
    stated = mu.with_model_error(true, {2: {"std_mps2": 0.3, "lag1": 0.95}})
    bigger = control_residuals(inputs, replace(cfg, model=stated))
    np.testing.assert_array_equal(base.deviation_mps2[..., 0], bigger.deviation_mps2[..., 0])
    np.testing.assert_array_equal(base.j_det_mps2[..., 0], bigger.j_det_mps2[..., 0])
    ok = np.isfinite(base.j_det_mps2[..., 1])
    assert (bigger.j_det_mps2[..., 1][ok] > base.j_det_mps2[..., 1][ok] + 0.3).all()


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One ACC follower behind the leader, disturbed like a driver (0.5 m/s^2, held 2 s; held
    1 s, the law driven by the logged signals states a model uncertainty whose X is 1.09 m/s^2,
    just above the default bound, and the follower is not judged):
    identified on one log; a second nominal log (disjoint); the same with a V2I attack from
    150 s (the follower runs its urban law)."""
    folder = tmp_path_factory.mktemp("driver")
    model = PlatoonModel(followers={1: _law()})
    kw = {"std": 0.5, "hold_s": 2.0, "n_vehicles": 2}
    logs = {"fit": _run(folder, model, 0, **kw), "nominal": _run(folder, model, 1, **kw),
            "attacked": _run(folder, model, 2, (Attack("v2i", "fdi", (1,), 150.0, mode=2),), **kw)}
    for flag in ("--model-uncertainty", "--no-model-uncertainty"):
        out = folder / f"model{flag}.json"
        res = runner.invoke(app, ["identify", str(logs["fit"]), "--out", str(out), flag])
        assert res.exit_code == 0, res.output
        logs[flag] = out
    return logs


def _replay(trace: Path, model: Path, out: Path, *extra: str) -> dict:
    res = runner.invoke(app, ["replay", str(trace), "--out", str(out), "--model", str(model), *extra])
    assert res.exit_code == 0, res.output
    return json.loads(out.read_text())


def _headline(findings: Path) -> str:
    res = runner.invoke(app, ["report", str(findings), "--json", "-"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)["summary"]["headline"]


def test_identify_states_each_laws_model_uncertainty(driver: dict[str, Path]) -> None:
    doc = json.loads(driver["--model-uncertainty"].read_text())
    err = doc["followers"]["1"]["model_error"]
    measured = doc["identification"]["followers"]["1"]["fit"]["equation_error"]
    assert err == {"std_mps2": measured["std_mps2"], "lag1": measured["lag1"]} and err["std_mps2"] > 0
    assert measured["std_mps2"] >= measured["estimate_mps2"] and measured["confidence"] == mu.CONFIDENCE
    assert doc["judgement"] == {"max_fit_error_ratio": 1.0, "max_smallest_detectable_mps2": 1.0}
    plain = json.loads(driver["--no-model-uncertainty"].read_text())
    assert "model_error" not in plain["followers"]["1"] and plain["judgement"] == {"max_fit_error_ratio": 1.0}
    _, info = load_model_file(driver["--model-uncertainty"])
    assert info["followers"]["1"]["model_error"] == err and info["max_smallest_detectable_mps2"] == 1.0


def test_a_badly_predicted_follower_is_judged_at_its_stated_sensitivity(driver: dict[str, Path],
                                                                       tmp_path: Path) -> None:
    # Without the model uncertainty, the driver's own deviation from its law is flagged on a
    # nominal log it was not fitted on.
    plain = _replay(driver["nominal"], driver["--no-model-uncertainty"], tmp_path / "p.json")
    assert plain["summary"]["v2x_detected"] == [1] and "sensitivity" not in plain["vehicles"][1]
    # With it, the nominal log is quiet, and the follower is judged at a stated sensitivity.
    fnd = tmp_path / "n.json"
    doc = _replay(driver["nominal"], driver["--model-uncertainty"], fnd)
    one = doc["vehicles"][1]
    sens = one["sensitivity"]
    assert one["verdict"] == "nominal" and doc["summary"]["verdict"] == "none"
    x = one["noise"]["filters"][0]["modes"]["1"]["threshold_mps2"]
    assert sens["smallest_detectable_mps2"] == pytest.approx(x) and 0.2 < x < 1.0
    assert sens["statement"].startswith(f"judged with smallest detectable deviation {x:.2f} m/s^2 because the "
                                        "model's fit error is")
    assert doc["model"]["judgement"]["max_smallest_detectable_mps2"] == 1.0
    assert "Vehicle 1 judged at a stated sensitivity: smallest detectable deviation" in _headline(fnd)
    # An attack larger than that is still detected and isolated, after its onset.
    att = _replay(driver["attacked"], driver["--model-uncertainty"], tmp_path / "a.json")
    assert att["summary"]["v2i_isolated"] == [1] and att["vehicles"][1]["v2x_detected_s"] >= 150.0
    assert att["summary"]["verdict"] == "attack"


def test_a_test_too_insensitive_to_mean_anything_is_not_judged(driver: dict[str, Path], tmp_path: Path) -> None:
    strict = tmp_path / "strict.json"
    doc = json.loads(driver["--model-uncertainty"].read_text())
    strict.write_text(json.dumps({**doc, "judgement": {**doc["judgement"], "max_smallest_detectable_mps2": 0.05}}))
    fnd = tmp_path / "s.json"
    out = _replay(driver["attacked"], strict, fnd)
    one = out["vehicles"][1]
    rec = one["not_evaluated"]
    assert one["verdict"] == "not_evaluated" and rec["code"] == mj.SENSITIVITY_CODE
    assert rec["smallest_detectable_mps2"] > 0.05 and rec["max_smallest_detectable_mps2"] == 0.05
    assert rec["detector_isolated_s"] >= 150.0 and out["summary"]["verdict"] == "not_evaluated"
    assert "Vehicle 1 not evaluated: with the identified law's model uncertainty the smallest detectable deviation" \
        in _headline(fnd)


def test_the_observers_keep_the_fit_error_rule(driver: dict[str, Path], tmp_path: Path) -> None:
    """recovered-control has one threshold for the platoon: the model uncertainty cannot enter
    it, so the model file's stated error changes nothing there; combined's observer part is
    judged against the specified 0.2 m/s^2."""
    a = _replay(driver["nominal"], driver["--model-uncertainty"], tmp_path / "a.json", "--variant", "recovered-control")
    b = _replay(driver["nominal"], driver["--no-model-uncertainty"], tmp_path / "b.json", "--variant", "recovered-control")
    assert a["summary"]["v2x_detected"] == b["summary"]["v2x_detected"]
    assert "sensitivity" not in a["vehicles"][1]


def _findings(noise_thr: float, variant: str = "control-residual", flagged: float | None = None) -> dict:
    v = {"index": 1, "monitored": True, "verdict": "nominal" if flagged is None else "v2i", "v2x_detected_s": flagged,
         "v2i_isolated_s": flagged, "evaluated_fraction": 1.0,
         "noise": {"filters": [{"modes": {"1": {"threshold_mps2": noise_thr}}}]}}
    return {"config": {"variant": variant}, "warnings": [],
            "vehicles": [{"index": 0, "monitored": False, "verdict": "nominal", "v2x_detected_s": None,
                          "v2i_isolated_s": None}, v],
            "summary": {"verdict": "none", "v2x_detected": [], "v2i_isolated": [], "v2v_only": [], "attacked": False,
                        "first_detection_s": None}}


def _info(fit: float, std: float | None, bound: float = 1.0) -> dict:
    rec: dict = {"residual_std": {"accel_mps2": fit}}
    if std is not None:
        rec["model_error"] = {"std_mps2": std, "lag1": 0.9}
    return {"source": "file", "identified": True, "max_fit_error_ratio": 1.0, "max_smallest_detectable_mps2": bound,
            "followers": {"1": rec}}


def test_the_judgement_with_a_stated_model_error() -> None:
    # Judged at X = 0.6: its fit error 0.5 is below it; the flag stands.
    doc = mj.judge(_findings(0.6, flagged=20.0), _info(0.5, 0.4))
    one = doc["vehicles"][1]
    assert one["verdict"] == "v2i" and one["sensitivity"]["smallest_detectable_mps2"] == 0.6
    assert one["sensitivity"]["model_error_mps2"] == 0.4 and doc["summary"]["v2i_isolated"] == [1]
    # Above the bound: not judged, whatever the detector said.
    weak = mj.judge(_findings(1.5, flagged=20.0), _info(0.5, 1.2))
    assert weak["vehicles"][1]["not_evaluated"]["code"] == mj.SENSITIVITY_CODE
    assert weak["vehicles"][1]["not_evaluated"]["detector_flagged_s"] == 20.0
    assert mj.judge(_findings(1.5), _info(0.5, 1.2, bound=2.0))["vehicles"][1]["verdict"] == "nominal"
    # combined: its observer part has no model uncertainty; judged against 0.2 m/s^2.
    comb = mj.judge(_findings(0.6, "combined", 20.0), _info(0.5, 0.4))
    assert comb["vehicles"][1]["not_evaluated"]["code"] == mj.MODEL_CODE
    assert comb["vehicles"][1]["not_evaluated"]["smallest_detectable_mps2"] == mj.SPECIFIED_DEVIATION_MPS2
    # No stated error: the rule as before, and no new field in the findings.
    old = mj.judge(_findings(0.6), _info(0.5, None))
    assert "sensitivity" not in old["vehicles"][1]
    assert "max_smallest_detectable_mps2" not in old["model"]["judgement"]
    assert mj.judge(copy.deepcopy(_findings(0.6)), {"identified": False})["vehicles"][1]["verdict"] == "nominal"


@pytest.mark.parametrize(("block", "message"), [
    ({"max_smallest_detectable_mps2": 0}, "expected a finite number > 0"),
    ({"max_smallest_detectable_mps2": "x"}, "expected a finite number > 0"),
])
def test_a_bad_bound_is_named(block: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as err:
        mj.max_smallest_detectable({"judgement": block}, "m.json")
    assert "m.json: judgement.max_smallest_detectable_mps2" in str(err.value)
    assert mj.max_smallest_detectable({}, "m.json") == mj.DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2


def test_identify_rejects_a_bad_bound(driver: dict[str, Path], tmp_path: Path) -> None:
    res = runner.invoke(app, ["identify", str(driver["fit"]), "--out", str(tmp_path / "m.json"),
                              "--max-smallest-detectable", "0"])
    assert res.exit_code == 2 and "--max-smallest-detectable" in res.output
