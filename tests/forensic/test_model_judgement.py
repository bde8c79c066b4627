"""Followers the model cannot judge (forensic/model_judgement.py): "not evaluated" instead of
a flag when the identified law does not predict the vehicle, or when no test was made; an
attack on a follower the model predicts well keeps its verdict."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from forensic import identification as idf
from forensic import model_judgement as mj
from forensic.attacks import Attack
from forensic.cli.app import app
from forensic.errors import ConfigError
from forensic.identification_run import LogSignals, identify
from forensic.model import PlatoonModel, load_model_file
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import write_trace

runner = CliRunner()


def _findings(flags: dict[int, float | None], noise_thr: float | None = None) -> dict:
    vehicles = [{"index": 0, "monitored": False, "verdict": "nominal", "v2x_detected_s": None,
                 "v2i_isolated_s": None}]
    for i, t in flags.items():
        v = {"index": i, "monitored": True, "verdict": "nominal" if t is None else "v2v",
             "v2x_detected_s": t, "v2i_isolated_s": None, "evaluated_fraction": 1.0}
        if noise_thr is not None:
            v["noise"] = {"filters": [{"modes": {"1": {"threshold_mps2": noise_thr}}}]}
        vehicles.append(v)
    detected = [i for i, t in flags.items() if t is not None]
    return {"vehicles": vehicles, "warnings": [{"code": "no_v2v_recorded"}],
            "summary": {"verdict": "model_departure" if detected else "none", "v2x_detected": detected,
                        "v2i_isolated": [], "v2v_only": detected, "attacked": False,
                        "first_detection_s": min((t for t in flags.values() if t is not None), default=None)}}


def _info(errors: dict[int, float], ratio: float = mj.DEFAULT_MAX_FIT_ERROR_RATIO) -> dict:
    return {"source": "file", "identified": True, "max_fit_error_ratio": ratio,
            "followers": {str(i): {"residual_std": {"accel_mps2": e}} for i, e in errors.items()}}


def test_the_rule_compares_the_fit_error_with_the_smallest_deviation_to_detect() -> None:
    # Follower 1 fits at 1.0 m/s^2 (a human driver), follower 2 at 0.1: against the specified
    # 0.2 m/s^2, follower 1 is not evaluated and its flag is no longer a finding.
    doc = mj.judge(_findings({1: 3.0, 2: None}), _info({1: 1.0, 2: 0.1}))
    one, two = doc["vehicles"][1], doc["vehicles"][2]
    assert one["verdict"] == "not_evaluated" and one["v2x_detected_s"] is None
    rec = one["not_evaluated"]
    assert rec["code"] == mj.MODEL_CODE and rec["detector_flagged_s"] == 3.0
    assert rec["fit_error_mps2"] == 1.0 and rec["smallest_detectable_mps2"] == mj.SPECIFIED_DEVIATION_MPS2
    assert "fit error 1.00 m/s^2 against 0.20 m/s^2" in rec["reason"]
    assert two["verdict"] == "nominal" and "not_evaluated" not in two
    assert doc["summary"]["verdict"] == "none" and doc["summary"]["v2x_detected"] == []
    assert doc["summary"]["not_evaluated"] == [1] and doc["summary"]["first_detection_s"] is None
    assert doc["model"]["judgement"] == {"max_fit_error_ratio": 1.0, "specified_deviation_mps2": 0.2}
    # A noisier log raises the deviation to detect: its noise-derived threshold is used.
    noisy = mj.judge(_findings({1: 3.0}, noise_thr=1.5), _info({1: 1.0}))
    assert noisy["vehicles"][1]["verdict"] == "v2v" and noisy["summary"]["verdict"] == "model_departure"
    # The ratio is the model file's choice.
    loose = mj.judge(_findings({1: 3.0}), _info({1: 1.0}, ratio=6.0))
    assert loose["vehicles"][1]["verdict"] == "v2v"
    # Every follower not judged: the log is not evaluated.
    none = mj.judge(_findings({1: 3.0, 2: 4.0}), _info({1: 1.0, 2: 0.9}))
    assert none["summary"]["verdict"] == "not_evaluated" and none["summary"]["not_evaluated"] == [1, 2]
    # Without an identified model nothing changes.
    same = _findings({1: 3.0})
    assert mj.judge(copy.deepcopy(same), {"source": "default", "identified": False}) == {
        **same, "summary": {**same["summary"], "not_evaluated": []}}


@pytest.mark.parametrize(("block", "message"), [
    ({"max_fit_error_ratio": 0}, "expected a finite number > 0"),
    ({"max_fit_error_ratio": "x"}, "expected a finite number > 0"),
    ({"max_fit_error_ratio": True}, "expected a finite number > 0"),
])
def test_a_bad_ratio_is_named(block: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as err:
        mj.max_fit_error_ratio({"judgement": block}, "m.json")
    assert "m.json: judgement.max_fit_error_ratio" in str(err.value)
    assert mj.max_fit_error_ratio({}, "m.json") == mj.DEFAULT_MAX_FIT_ERROR_RATIO


@pytest.fixture(scope="module")
def platoon(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A CACC platoon (follower 2 a cacc-u law other than the paper's), identified on a
    nominal log; the same platoon with a V2I attack on follower 2 from 150 s."""
    folder = tmp_path_factory.mktemp("judge")
    law, _ = idf.random_follower_law("cacc-u", np.random.default_rng(3))
    model = PlatoonModel(followers={2: law})

    def run(attacks: tuple, seed: int) -> Path:
        sc = Scenario("judge", "", n_vehicles=3, mode=1, duration_s=240.0, rate_hz=10.0,
                      uncertainty=Uncertainty(std=0.02), model=model, attacks=attacks)
        trace = simulate(sc, builtin_profile("urban", 240.0), seed=seed)
        meta = json.loads(json.dumps(trace.meta))
        meta["platoon"]["model"] = None
        out = folder / f"log{seed}.parquet"
        write_trace(type(trace)(trace.frame, meta), out)
        return out

    nominal = run((), 0)
    attacked = run((Attack("v2i", "fdi", (2,), 150.0, mode=2),), 1)
    from forensic.trace import read_trace

    fitted, section = identify([LogSignals("sim", trace_to_inputs(read_trace(nominal), 1.0)[1])], PlatoonModel(),
                               followers=[1, 2], structures=("cacc-u",))
    model_file = folder / "MODEL.json"
    model_file.write_text(json.dumps({**fitted.to_json(), "identification": section}))
    return {"nominal": nominal, "attacked": attacked, "model": model_file}


def _replay(trace: Path, model: Path, out: Path, *extra: str) -> dict:
    result = runner.invoke(app, ["replay", str(trace), "--out", str(out), "--model", str(model), *extra])
    assert result.exit_code == 0, result.output
    return json.loads(out.read_text())


def _headline(findings: Path) -> str:
    res = runner.invoke(app, ["report", str(findings), "--json", "-"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)["summary"]["headline"]


def test_an_attack_on_a_well_predicted_cacc_follower_keeps_its_verdict(platoon: dict[str, Path],
                                                                     tmp_path: Path) -> None:
    _, info = load_model_file(platoon["model"])
    assert info["max_fit_error_ratio"] == mj.DEFAULT_MAX_FIT_ERROR_RATIO
    assert all(f["residual_std"]["accel_mps2"] < 0.1 for f in info["followers"].values())
    doc = _replay(platoon["attacked"], platoon["model"], tmp_path / "f.json", "--variant", "recovered-control")
    assert doc["summary"]["not_evaluated"] == [] and 2 in doc["summary"]["v2i_isolated"]
    assert doc["vehicles"][2]["verdict"] == "v2i" and doc["summary"]["verdict"] == "attack"
    assert doc["model"]["judgement"]["max_fit_error_ratio"] == 1.0
    # The same model file with a ratio so small that the fit no longer passes: follower 2 is
    # not evaluated (the detector's flag kept in its record), and the headline says why.
    strict = tmp_path / "strict.json"
    strict.write_text(json.dumps({**json.loads(platoon["model"].read_text()),
                                  "judgement": {"max_fit_error_ratio": 1e-4}}))
    fnd = tmp_path / "g.json"
    doc = _replay(platoon["attacked"], strict, fnd, "--variant", "recovered-control")
    two = doc["vehicles"][2]
    assert two["verdict"] == "not_evaluated" and two["v2i_isolated_s"] is None
    assert two["not_evaluated"]["code"] == mj.MODEL_CODE and two["not_evaluated"]["detector_isolated_s"] > 150.0
    assert doc["summary"]["v2i_isolated"] == [] and doc["summary"]["not_evaluated"] == [1, 2]
    assert doc["summary"]["verdict"] == "not_evaluated"
    text = _headline(fnd)
    assert text.startswith("Not evaluated: none of the 2 monitored vehicles was judged.")
    assert "Vehicles 1, 2 not evaluated: their identified law does not predict them (fit error" in text


def test_a_log_shorter_than_the_first_test_is_not_evaluated(platoon: dict[str, Path], tmp_path: Path) -> None:
    from forensic.trace import Trace, read_trace

    trace = read_trace(platoon["nominal"])
    import polars as pl

    t0 = trace.frame["t_ns"].min()
    short = tmp_path / "short.parquet"
    write_trace(Trace(trace.frame.filter(pl.col("t_ns") <= t0 + 8_000_000_000), trace.meta), short)
    fnd = tmp_path / "s.json"
    doc = _replay(short, platoon["model"], fnd, "--variant", "control-residual")
    for v in doc["vehicles"][1:]:
        assert v["verdict"] == "not_evaluated" and v["not_evaluated"]["code"] == mj.NO_TEST_CODE
    assert doc["summary"]["verdict"] == "not_evaluated"
    assert "Vehicles 1, 2 not evaluated: no test was made." in _headline(fnd)
    # The full log is tested and judged.
    full = _replay(platoon["nominal"], platoon["model"], tmp_path / "n.json", "--variant", "control-residual")
    assert full["summary"]["not_evaluated"] == [] and full["summary"]["verdict"] != "not_evaluated"
    assert all("not_evaluated" not in v for v in full["vehicles"])
