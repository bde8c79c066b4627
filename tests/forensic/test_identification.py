"""Identification of each follower's law: recovery of known parameters on simulations,
structure choice, robustness, the ``identify`` command and ``--model`` everywhere."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from forensic import identification as idf
from forensic.cli.app import app
from forensic.identification_run import LogSignals, follower_data, identify
from forensic.model import URBAN, PlatoonModel, load_model_file
from forensic.profiles import builtin_profile
from forensic.provenance import sha256_file
from forensic.replay import trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import Trace, write_trace

runner = CliRunner()


def _flat(text: str) -> str:
    """Output without whitespace or box drawing (the console wraps long lines)."""
    return "".join(text.replace("│", "").split())
SCALE = np.array([0.05, 0.01, 0.02])


def _simulated(model: PlatoonModel, seed: int, n_vehicles: int = 3, duration_s: float = 300.0,
               std: float = 0.02, attacks: tuple = ()) -> Trace:
    sc = Scenario("id", "", n_vehicles=n_vehicles, mode=1, duration_s=duration_s, rate_hz=10.0,
                  uncertainty=Uncertainty(std=std), model=model, attacks=attacks)
    return simulate(sc, builtin_profile("urban", duration_s), seed=seed)


#: Parameters each structure identifies within its intervals on every draw. The CACC
#: structures' gains and engine lag are weakly identified from a platoon that tracks its
#: predecessor well, and their standstill distance trades against the accelerometer offset
#: (both a constant in the law): often reported not identified (docs/identification.md).
RELIABLE = {"acc": ("kp", "kd", "T", "standstill_m", "engine_time_constant_s"),
            "human": ("kp", "kd", "T", "standstill_m", "engine_time_constant_s"),
            "cacc-a": ("T",), "cacc-u": ("T",)}


@pytest.mark.parametrize("structure", idf.STRUCTURES)
def test_known_parameters_are_recovered_within_their_intervals(structure: str) -> None:
    """Five random laws per structure (follower 2 behind a paper follower, 300 s of the
    urban drive at 10 Hz, light process noise): the reliable parameters are identified and
    lie within 3 se (99.7 %) on every draw, and at least 85 % of all (draw, parameter) pairs
    lie in their reported 95 % intervals."""
    rng = np.random.default_rng(idf.STRUCTURES.index(structure))
    inside, total = 0, 0
    for draw in range(5):
        law, true = idf.random_follower_law(structure, rng)
        trace = _simulated(PlatoonModel(followers={2: law}), seed=draw)
        data = follower_data([LogSignals("sim", trace_to_inputs(trace, 1.0)[1])], 2, PlatoonModel())
        fit = idf.fit_structure(data, structure, SCALE, starts=2)
        for name in fit.params[1]:
            if name not in true:  # the accelerometer offset: zero here
                assert abs(fit.params[1][name]) <= 3 * fit.se[1][name] + 1e-6
                continue
            row = fit.interval(1, name)
            inside += row["ci95"][0] <= true[name] <= row["ci95"][1]
            total += 1
            if name in RELIABLE[structure]:  # within the 99.7 % analogue of the interval
                z = abs(row["estimate"] - true[name]) / max(row["half_width"], 1e-12) * 1.96
                assert row["identified"] and z <= 3.0, (draw, name, row, true[name])
    assert inside / total >= 0.85, inside / total


def test_structure_is_chosen_by_heldout_bic_and_the_model_replays_quietly() -> None:
    """An ACC follower and a human driver behind a paper follower: identify picks their
    structures, and the bank with the identified model flags nobody on the nominal log,
    where the paper's model flags both."""
    rng = np.random.default_rng(7)
    acc, _ = idf.random_follower_law("acc", rng)
    human, _ = idf.random_follower_law("human", rng)
    true = PlatoonModel(followers={2: acc, 3: human})
    trace = _simulated(true, seed=3, n_vehicles=4)
    inputs = trace_to_inputs(trace, 1.0)[1]
    model, section = identify([LogSignals("sim", inputs)], PlatoonModel(), followers=[2, 3])
    assert section["followers"]["2"]["structure"] == "acc"
    assert section["followers"]["3"]["structure"] == "human"
    rep = section["followers"]["2"]
    assert set(rep["candidates"]) == set(idf.STRUCTURES) and rep["segments_used"] and rep["fit"]["whiteness"]["test"]
    assert model.for_follower(2).mode(2) == URBAN  # a mode the log never ran keeps the base model's
    from forensic import observer as ob
    from forensic.gains import check_gains_against_model  # noqa: F401 - the bank validates below

    cfg = ob.BankConfig(model=model)
    assert (ob.run_bank(inputs, cfg).detected_k < 0).all()
    assert (ob.run_bank(inputs, ob.BankConfig()).detected_k[0, 1:] >= 0).all()


def test_the_report_names_parameters_left_at_a_bound_and_whether_the_law_is_cacc() -> None:
    from forensic.identification_run import LAW_KIND, at_bound

    lo_kp, hi_t = idf.BOUNDS["kp"][0], idf.BOUNDS["T"][1]
    params = {m: {"kp": lo_kp, "kd": 0.7, "T": hi_t if m == 1 else 1.0, "standstill_m": 3.0,
                  "engine_time_constant_s": idf.BOUNDS["engine_time_constant_s"][1]} for m in (1, 2)}
    fit = idf.Fit("acc", params, params, np.zeros((1, 2, 3)), np.ones(3), 5, np.zeros(5))
    assert at_bound(fit) == ["1.kp", "1.T", "engine_time_constant_s", "2.kp"]
    params[1]["T"] = 1.2
    assert "1.T" not in at_bound(fit)
    assert {s for s, text in LAW_KIND.items() if text.startswith("not a CACC law")} == {"acc", "human"}


def test_an_attacked_stretch_is_rejected_or_windowed_out() -> None:
    """A V2I attack on follower 2 from 240 s (it runs the urban law while the log says
    highway): its blocks are rejected (named in the report), and --window before it
    recovers the law. (A V2V FDI is not an outlier: the follower obeys its law on the
    message it received, which the log holds.)"""
    from forensic.attacks import Attack

    rng = np.random.default_rng(11)
    law, _ = idf.random_follower_law("acc", rng)
    trace = _simulated(PlatoonModel(followers={2: law}), seed=1,
                       attacks=(Attack("v2i", "fdi", (2,), 240.0, mode=2),))
    logs = [LogSignals("sim", trace_to_inputs(trace, 1.0)[1])]
    _, section = identify(logs, PlatoonModel(), followers=[2], structures=("acc",))
    rejected = section["followers"]["2"]["segments_rejected"]
    assert rejected and all(r["t1_s"] >= 240.0 for r in rejected)
    _, windowed = identify(logs, PlatoonModel(), followers=[2], window_s=(0.0, 235.0), structures=("acc",))
    est = windowed["followers"]["2"]["modes"]["1"]["T"]
    assert abs(est["estimate"] - law.modes[1].time_headway_s) <= max(3 * est["se"], 1e-3)


@pytest.fixture(scope="module")
def traces(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A nominal heterogeneous platoon (model recorded) and the same log without a model."""
    folder = tmp_path_factory.mktemp("identify")
    law, _ = idf.random_follower_law("acc", np.random.default_rng(2))
    trace = _simulated(PlatoonModel(followers={2: law}), seed=0, duration_s=240.0)
    recorded = folder / "recorded.parquet"
    write_trace(trace, recorded)
    meta = json.loads(json.dumps(trace.meta))
    meta["platoon"]["model"] = None
    bare = folder / "bare.parquet"
    write_trace(Trace(trace.frame, meta), bare)
    return {"recorded": recorded, "bare": bare}


def test_identify_command_contract(traces: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "MODEL.json"
    result = runner.invoke(app, ["identify", str(traces["bare"]), "--out", str(out), "--vehicles", "2",
                                 "--window", "0:240", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc == json.loads(out.read_text())
    section = doc["identification"]
    assert section["format"] == "forensic.identification/1" and set(section["followers"]) == {"2"}
    assert section["window_s"] == [0.0, 240.0]
    model, info = load_model_file(out)
    assert info["identified"] and info["structures"] == {"2": section["followers"]["2"]["structure"]}
    assert model.followers[2].modes[1].time_headway_s == pytest.approx(
        section["followers"]["2"]["modes"]["1"]["T"]["estimate"], abs=1e-8)
    # Deterministic output.
    again = tmp_path / "again.json"
    assert runner.invoke(app, ["identify", str(traces["bare"]), "--out", str(again), "--vehicles", "2",
                               "--window", "0:240"]).exit_code == 0
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize(("args", "message"), [
    (["--window", "5"], "expected T0:T1"),
    (["--window", "9:3"], "T0 must be below T1"),
    (["--vehicles", "0"], "followers are 1..2"),
    (["--vehicles", "nobody"], "not a follower index nor a vehicle id"),
])
def test_identify_usage_errors(traces: dict[str, Path], tmp_path: Path, args: list[str], message: str) -> None:
    result = runner.invoke(app, ["identify", str(traces["bare"]), "--out", str(tmp_path / "m.json"), *args])
    assert result.exit_code == 2 and _flat(message) in _flat(result.output)


def test_replay_with_model_hashes_it_and_the_headline_says_when_there_is_none(traces: dict[str, Path],
                                                                            tmp_path: Path) -> None:
    model_file = tmp_path / "MODEL.json"
    assert runner.invoke(app, ["identify", str(traces["bare"]), "--out", str(model_file), "--vehicles", "2"]).exit_code == 0
    fnd = tmp_path / "f.json"
    result = runner.invoke(app, ["replay", str(traces["bare"]), "--out", str(fnd), "--model", str(model_file), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    entry = [i for i in doc["inputs"] if i["role"] == "model"]
    assert entry and entry[0]["sha256"] == sha256_file(model_file)
    assert doc["model"]["source"] == "file" and doc["model"]["identified"] and doc["summary"]["v2x_detected"] == []

    def headline(findings: Path) -> str:
        res = runner.invoke(app, ["report", str(findings), "--json", "-"])
        assert res.exit_code == 0, res.output
        return json.loads(res.stdout)["summary"]["headline"]

    # The report states the identified model and its fit, and whether each law is a CACC law.
    rep = json.loads(model_file.read_text())["identification"]["followers"]["2"]
    stated = doc["model"]["followers"]["2"]
    assert stated["structure"] == rep["structure"] and stated["residual_std"] == rep["fit"]["residual_std"]
    assert stated["cacc_law"] == (rep["structure"] in ("cacc-u", "cacc-a")) and stated["law"] == rep["law"]
    text = headline(fnd)
    assert "Model: identified" in text and "the paper's default" not in text
    assert (f"follower 2 ({rep['structure']}) has no V2V term, not a CACC law" in text) == (not stated["cacc_law"])
    assert f"fit error in acceleration {rep['fit']['residual_std']['accel_mps2']:.2f} m/s^2" in text
    bare = tmp_path / "bare.json"
    assert runner.invoke(app, ["replay", str(traces["bare"]), "--out", str(bare)]).exit_code == 0
    assert "Model: the paper's default, not identified." in headline(bare)
    assert json.loads(bare.read_text())["model"] == {"source": "default", "identified": False,
                                                     "note": "the paper's default, not identified"}
    recorded = tmp_path / "recorded.json"
    assert runner.invoke(app, ["replay", str(traces["recorded"]), "--out", str(recorded)]).exit_code == 0
    assert json.loads(recorded.read_text())["model"]["source"] == "trace"
    assert "Model:" not in headline(recorded)


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(("content", "message"), [
    (None, "cannot read the model file"),
    ("{\n  \"modes\": [,\n}", "not a JSON model file (line 2, column"),
    ("[1, 2]", "a model file holds a JSON object"),
    ('{"modes": [{"index": 1, "name": "h", "gains": [1, 2], "time_headway_s": 0.5}], '
     '"engine_time_constant_s": 0.1, "standstill_m": 5}', "invalid or missing field"),
    (json.dumps({**PlatoonModel().to_json(), "followers": {"2": {"modes": [], "engine_time_constant_s": 0.1,
                                                                 "standstill_m": 5}}}),
     "follower model: the mode table is empty"),
    (json.dumps({**PlatoonModel().to_json(), "followers": {"2": {"modes": PlatoonModel().to_json()["modes"],
                                                                 "standstill_m": 5}}}),
     "followers.2: invalid or missing field"),
])
def test_bad_model_files_are_named_with_the_place(traces: dict[str, Path], tmp_path: Path,
                                                   content: str | None, message: str) -> None:
    path = tmp_path / "MODEL.json"
    if content is not None:
        _write(path, content.replace("\\n", "\n"))
    for command in (["replay", str(traces["bare"]), "--out", str(tmp_path / "f.json")],
                    ["design"], ["calibrate", "--runs", "2", "--duration", "10", "--rate", "10"]):
        result = runner.invoke(app, [*command, "--model", str(path)])
        assert result.exit_code == 3, (command, result.output)
        assert _flat(str(path)) in _flat(result.output) and _flat(message) in _flat(result.output), result.output


def test_design_and_calibrate_take_the_model_and_hash_it(tmp_path: Path) -> None:
    """design --model: one certified gain per mode for every follower law; calibrate
    --model: nominal runs of the identified platoon; both record the file's sha256."""
    law, _ = idf.random_follower_law("acc", np.random.default_rng(4))
    model_file = _write(tmp_path / "MODEL.json", json.dumps(PlatoonModel(followers={2: law}).to_json()))
    gains = tmp_path / "gains.json"
    result = runner.invoke(app, ["design", "--model", str(model_file), "--out", str(gains)])
    assert result.exit_code == 0, result.output
    doc = json.loads(gains.read_text())
    assert doc["model_source"]["sha256"] == sha256_file(model_file)
    assert doc["model"]["followers"]["2"] == law.to_json()
    thresholds = tmp_path / "thr.json"
    result = runner.invoke(app, ["calibrate", "--model", str(model_file), "--runs", "4", "--duration", "10",
                                 "--rate", "10", "--out", str(thresholds), "--workers", "1"])
    assert result.exit_code == 0, result.output
    tdoc = json.loads(thresholds.read_text())
    assert [i["sha256"] for i in tdoc["inputs"] if i["role"] == "model"] == [sha256_file(model_file)]


def test_followers_not_identified_keep_the_recorded_law(traces: dict[str, Path], tmp_path: Path) -> None:
    """The recorded trace's model has its own law for follower 2: identifying follower 1
    only keeps it (and the platoon's own law as the base)."""
    from forensic.replay import model_of
    from forensic.trace import read_trace

    recorded = model_of(read_trace(traces["recorded"]))
    out = tmp_path / "MODEL.json"
    assert runner.invoke(app, ["identify", str(traces["recorded"]), "--out", str(out), "--vehicles", "1"]).exit_code == 0
    model, _ = load_model_file(out)
    assert model.followers[2] == recorded.followers[2]
    assert set(model.followers) == {1, 2} and model.modes == recorded.modes


def test_the_held_payload_is_the_last_message_received_within_the_hold() -> None:
    from forensic.identification_run import held_payload

    t = np.arange(8) * 0.5
    rx = np.array([np.nan, 1.0, np.nan, np.nan, 2.0, np.nan, np.nan, np.nan])
    out = held_payload(rx, t, 1.0)
    assert np.isnan(out[0]) and list(out[1:4]) == [1.0, 1.0, 1.0]
    assert list(out[4:7]) == [2.0, 2.0, 2.0] and np.isnan(out[7])  # 1.5 s after the last message


def test_a_windows_start_is_a_local_quadratic_fit() -> None:
    """Exact on a quadratic (value and slope), and it averages white noise down; a log
    with white acceleration noise is smoothed, a clean one is not (raw sample, central slope)."""
    from forensic.identification_run import local_start, start_half_width

    t = np.arange(0.0, 10.0, 0.1)
    h, v = 20.0 + 0.5 * t, 10.0 - 0.2 * t
    a = 0.3 + 0.1 * t - 0.02 * t**2
    idx = np.arange(t.size)
    start = local_start(t, (h, v, a), idx, 40, idf.SMOOTH_S)
    assert start == pytest.approx([h[40], v[40], a[40], 0.1 - 0.04 * t[40]], abs=1e-9)
    rng = np.random.default_rng(0)
    errs = [local_start(t, (h, v, a + rng.normal(0.0, 0.1, t.size)), idx, 40, idf.SMOOTH_S)[2] - a[40]
            for _ in range(200)]
    assert np.std(errs) < 0.06  # a raw sample: 0.1
    assert start_half_width(a + rng.normal(0.0, 0.1, t.size)) == idf.SMOOTH_S and start_half_width(a) == 0.0
    raw = local_start(t, (h, v, a), idx, 40, 0.0)
    assert raw[2] == pytest.approx(a[40]) and raw[3] == pytest.approx((a[41] - a[39]) / 0.2)


def test_an_interval_says_when_a_parameter_is_not_identified() -> None:
    params = {1: {"kp": 0.3, "kd": 0.8, "T": 6.0, "standstill_m": 3.0, "engine_time_constant_s": 0.2,
                  "accel_bias_mps2": 0.0}}
    se = {1: {"kp": 0.01, "kd": 15.0, "T": 0.001, "standstill_m": 0.1, "engine_time_constant_s": 0.01,
              "accel_bias_mps2": 0.005}}
    fit = idf.Fit("acc", params, se, np.zeros((1, 2, 3)), np.ones(3), 6, np.zeros(6), clusters=10)
    q = 2.262  # Student's t, 9 degrees of freedom
    kp = fit.interval(1, "kp")
    half = float(np.hypot(q * 0.01, idf.SYSTEMATIC_REL * 0.3))  # statistical and systematic, in quadrature
    assert kp["identified"] and kp["ci95"] == pytest.approx([0.3 - half, 0.3 + half], abs=1e-3)
    kd = fit.interval(1, "kd")
    assert not kd["identified"] and kd["ci95"] == [idf.BOUNDS["kd"][0], idf.BOUNDS["kd"][1]]  # clipped
    assert not fit.interval(1, "T")["identified"]  # at its bound
    assert fit.interval(1, "accel_bias_mps2")["identified"]  # near zero, narrow against its range


def _impaired(model: PlatoonModel, seed: int, grade: str, duration_s: float, attacks: tuple = ()) -> Trace:
    from forensic.impairments import GRADES

    sc = Scenario("id", "", n_vehicles=3, mode=1, duration_s=duration_s, rate_hz=10.0,
                  uncertainty=Uncertainty(std=0.02), model=model, impairments=GRADES[grade], attacks=attacks)
    return simulate(sc, builtin_profile("urban", duration_s), seed=seed)


@pytest.mark.parametrize("structure", ["acc", "human"])
def test_sensor_noise_leaves_the_identified_parameters_within_their_intervals(structure: str) -> None:
    """At the mid grade (sensor noise and offsets, V2V loss, jitter), two draws, 200 s: the
    time headway and the standstill distance hold their true values in their 95 %
    intervals (unmodelled, the accelerometers' 0.02 m/s^2 offset pushed the standstill
    distance out, z 2-5), the offset is recovered to 0.01 m/s^2, and the engine lag is not shrunk towards
    zero (a raw window start gave 0.117 s for 0.384: errors in variables). The engine lag
    and the gains still fall outside on some draws (docs/identification.md)."""
    rng = np.random.default_rng(30 + idf.STRUCTURES.index(structure))
    for draw in range(2):
        law, true = idf.random_follower_law(structure, rng)
        data = follower_data([LogSignals("sim", trace_to_inputs(_impaired(PlatoonModel(followers={2: law}), draw, "mid",
                                                                          200.0), 1.0)[1])], 2, PlatoonModel())
        fit = idf.fit_structure(data, structure, idf.channel_scales(data), huber=1.345, starts=2)
        for name in ("T", "standstill_m"):
            row = fit.interval(1, name)
            assert row["identified"] and row["ci95"][0] <= true[name] <= row["ci95"][1], (draw, name, row, true[name])
        bias = fit.interval(1, "accel_bias_mps2")
        assert bias["identified"] and abs(bias["estimate"] - 0.02) <= 0.01, bias
        sigma = fit.interval(1, "engine_time_constant_s")
        assert sigma["identified"] and sigma["estimate"] >= 0.6 * true["engine_time_constant_s"], sigma


def test_replay_with_the_identified_model_gives_the_true_models_verdicts() -> None:
    """An ACC follower at the mid grade: identified on its nominal log; the nominal log and
    one where it runs its urban law from 100 s (a V2I attack) replayed (recovered-control,
    the CLI's defaults) with the identified model and with the true one: the same flagged
    and isolated followers, and the attack flagged and isolated."""
    from forensic.app.options import ReplayOptions
    from forensic.attacks import Attack
    from forensic.replay import replay

    law, _ = idf.random_follower_law("acc", np.random.default_rng(41))
    true = PlatoonModel(followers={2: law})
    nominal = _impaired(true, 0, "mid", 160.0)
    model, _ = identify([LogSignals("sim", trace_to_inputs(nominal, 1.0)[1])], PlatoonModel(), followers=[2],
                        structures=("acc", "cacc-u"))
    attacked = _impaired(true, 0, "mid", 160.0, (Attack("v2i", "fdi", (2,), 100.0, mode=2),))
    opts = ReplayOptions.parse(variant="recovered-control")

    def verdict(trace: Trace, m: PlatoonModel) -> tuple[list[int], list[int]]:
        out = replay(trace, opts.bank_config(m), None, calibration=opts.calibration()).outputs
        return (np.flatnonzero(out.detected_k[0] >= 0).tolist(), np.flatnonzero(out.isolated_k[0] >= 0).tolist())

    for trace in (nominal, attacked):
        assert verdict(trace, model) == verdict(trace, true)
    flagged, isolated = verdict(attacked, model)
    assert 1 in flagged and 1 in isolated  # follower 2 (column 1)
