"""Impairments in scenario TOML, in `forensic simulate --record` (arrival order, ingest of the
log) and on the campaign commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from forensic.cli import app
from forensic.errors import ConfigError
from forensic.evaluation import EvaluationSetup, evaluate, evaluate_grades
from forensic.impairments import GRADES
from forensic.observer import BankConfig
from forensic.profiles import builtin_profile
from forensic.scenarios import BUILTIN_SCENARIOS, load_scenario_toml
from forensic.simulator import simulate
from forensic.trace import read_trace
from ingest.record import record_trace
from ingest.registry import ingest_sources

BASE = 'name = "imp"\nvehicles = 5\nduration_s = 10\n'


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(BASE + text, encoding="utf-8")
    return path


def test_impairments_table_loads_a_grade_with_overrides(tmp_path: Path) -> None:
    sc = load_scenario_toml(_write(tmp_path, '[impairments]\ngrade = "mid"\nnoise_gap_m = 0.2\n'
                                             'v2v_loss_model = "iid"\nbias_speed_mps = -0.01\n'))
    imp = sc.impairments
    assert imp.grade == "mid" and imp.noise_gap_m == 0.2 and imp.v2v_loss_model == "iid"
    assert imp.noise_accel_mps2 == GRADES["mid"].noise_accel_mps2 and imp.bias_speed_mps == -0.01
    assert sc.to_json()["impairments"]["label"] == "mid+noise_gap_m=0.2,bias_speed_mps=-0.01,v2v_loss_model=iid"
    assert load_scenario_toml(_write(tmp_path, "")).impairments == GRADES["clean"]
    assert "impairments" not in load_scenario_toml(_write(tmp_path, "")).to_json()


BAD = [
    ("unknown grade", '[impairments]\ngrade = "extreme"\n', "impairments.grade: unknown impairment grade 'extreme'"),
    ("grade not text", "[impairments]\ngrade = 2\n", "impairments.grade: expected a grade name"),
    ("unknown field", "[impairments]\nnoise_gap = 0.1\n", "impairments.noise_gap: unknown field"),
    ("text value", '[impairments]\nnoise_gap_m = "0.1 m"\n', "impairments.noise_gap_m: expected a number"),
    ("negative noise", "[impairments]\nnoise_accel_mps2 = -0.1\n", "impairments.noise_accel_mps2: expected a finite number >= 0"),
    ("loss above 0.9", "[impairments]\nv2v_loss = 1.5\n", "impairments.v2v_loss: must be at most 0.9"),
    ("zero tau", "[impairments]\ndisturbance_tau_s = 0\n", "impairments.disturbance_tau_s: must be > 0"),
    ("loss model", '[impairments]\nv2v_loss_model = "bursty"\n', "impairments.v2v_loss_model: expected one of"),
    ("loss policy", '[impairments]\nv2v_loss_policy = "guess"\n', "impairments.v2v_loss_policy: expected one of"),
    ("not a table", "impairments = 3\n", "impairments: expected a table"),
    ("huge latency", "[impairments]\nv2i_latency_s = 60\n", "impairments.v2i_latency_s: at most 10 s"),
]


@pytest.mark.parametrize(("text", "field"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_invalid_impairments_name_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario_toml(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and field in msg and "\n" not in msg, msg


def _mid_trace(duration_s: float = 20.0, rate_hz: float = 10.0):
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=duration_s, rate_hz=rate_hz,
                                                           impairments=GRADES["mid"])
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s))


@pytest.mark.parametrize("name", ["log.mcap", "log.bag", "log.ros2"])
def test_recording_is_in_arrival_order_and_ingests_back(tmp_path: Path, name: str) -> None:
    tr = _mid_trace()
    record_trace(tr, tmp_path / name)
    got = ingest_sources([tmp_path / name])
    rows = got.meta["provenance"][0]["rows"]
    assert rows["rejected"] == {} and rows["read"] == rows["kept"]
    assert got.meta["warnings"] == []
    want = tr.frame.sort(["vehicle", "t_ns"])
    have = got.frame.sort(["vehicle", "t_ns"])
    for col in ("t_ns", "vehicle", "pos_m", "speed_mps", "accel_mps2", "gap_m", "v2v_u_rx_mps2", "v2v_seq",
                "v2v_sender", "v2i_mode_rx", "mode_ref"):
        assert want[col].equals(have[col]), col


def test_mcap_messages_are_written_in_arrival_order(tmp_path: Path) -> None:
    tr = _mid_trace()
    record_trace(tr, tmp_path / "log.mcap")
    stamps, topics = [], []
    with open(tmp_path / "log.mcap", "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            stamps.append(message.log_time)
            topics.append(channel.topic)
    assert stamps == sorted(stamps)
    # Latency: a V2V reception is logged 50 ms after its sender's sample, between samples.
    rx = tr.frame["v2v_rx_t_ns"].drop_nulls().to_numpy()
    states = np.sort(tr.frame["t_ns"].to_numpy())
    assert np.mean(~np.isin(rx, states)) > 0.9  # arrival stamps are not sample stamps
    assert topics.count("/platoon/v2v_rx") == rx.size


def test_cli_simulate_record_then_ingest(tmp_path: Path) -> None:
    runner = CliRunner()
    out, log = tmp_path / "t.parquet", tmp_path / "t.mcap"
    res = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--duration", "15", "--out", str(out),
                              "--impairments", "mid", "--impair", "noise_gap_m=0.3", "--record", str(log), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["impairments"]["label"] == "mid+noise_gap_m=0.3"
    assert read_trace(out).meta["simulation"]["impairments"]["noise_gap_m"] == 0.3
    res = runner.invoke(app, ["ingest", str(log), "--out", str(tmp_path / "i.parquet")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(tmp_path / "x.parquet"), "--impairments", "mid,high"])
    assert res.exit_code == 2 and "one grade here" in res.output  # usage
    res = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(tmp_path / "x.parquet"), "--impair", "gap=1"])
    assert res.exit_code == 3 and "--impair gap: unknown field" in res.output


def test_evaluate_per_grade_reports_the_same_metrics_and_clean_is_unchanged() -> None:
    setup = EvaluationSetup(runs=12, duration_s=20.0, rate_hz=10.0, chunk_runs=12)
    plain = evaluate(setup, BankConfig(), ("recovered-control",))
    doc = evaluate_grades(setup, BankConfig(), [GRADES["clean"], GRADES["mid"]], ("recovered-control",))
    assert [g["label"] for g in doc["impairment_grades"]] == ["clean", "mid"]
    clean, mid = doc["impairment_grades"]
    assert clean["detectors"] == plain["detectors"]
    assert set(mid["detectors"]) == set(plain["detectors"])
    assert set(mid["detectors"]["recovered-control"]) == set(plain["detectors"]["recovered-control"])
    assert mid["impairments"]["grade"] == "mid" and "impairments" not in plain["setup"]
    assert mid["runs"] == clean["runs"]  # the same seeded runs under each grade


def test_cli_evaluate_and_calibrate_take_grades(tmp_path: Path) -> None:
    runner = CliRunner()
    html = tmp_path / "e.html"
    res = runner.invoke(app, ["evaluate", "--runs", "12", "--duration", "20", "--rate", "10", "--workers", "1",
                              "--variants", "recovered-control", "--impairments", "clean,low",
                              "--impair", "v2v_loss=0", "--json", "--html", str(html)])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [g["label"] for g in doc["impairment_grades"]] == ["clean", "low+v2v_loss=0"]
    page = html.read_text(encoding="utf-8")
    assert "By impairment grade" in page and "low+v2v_loss=0" in page
    res = runner.invoke(app, ["calibrate", "--runs", "6", "--duration", "12", "--rate", "10", "--workers", "1",
                              "--impairments", "mid", "--json"])
    assert res.exit_code == 0, res.output
    cal = json.loads(res.stdout)
    assert cal["config"]["setup"]["impairments"]["grade"] == "mid"
    res = runner.invoke(app, ["calibrate", "--runs", "6", "--impairments", "ultra"])
    assert res.exit_code == 3 and "unknown impairment grade 'ultra'" in res.output
