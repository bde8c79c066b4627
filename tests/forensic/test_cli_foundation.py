"""The foundation commands: --version, scenarios, simulate, inspect, and error handling."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from forensic import __version__
from forensic.cli.app import EXIT_INPUT, app
from forensic.scenarios import BUILTIN_SCENARIOS

CONTRACT_DTYPES = {
    "t_ns": pl.Int64,
    "vehicle": pl.Int16,
    "vehicle_id": pl.String,
    "pos_m": pl.Float64,
    "speed_mps": pl.Float64,
    "accel_mps2": pl.Float64,
    "gap_m": pl.Float64,
    "v2v_u_rx_mps2": pl.Float64,
    "v2i_mode_rx": pl.Int8,
    "mode_ref": pl.Int8,
}


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture(scope="module")
def v2i_trace(tmp_path_factory: pytest.TempPathFactory, runner: CliRunner) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("cli") / "t.parquet"
    result = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(out)])
    return out, result


def _one_line_error(result, *parts: str, code: int = EXIT_INPUT) -> None:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith("error: ")
    for part in parts:
        assert part in lines[0], lines[0]


def test_version(runner: CliRunner) -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output == f"forensic {__version__}\n"


def test_scenarios_lists_the_five_builtins(runner: CliRunner) -> None:
    result = runner.invoke(app, ["scenarios"], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    for name in ("nominal-highway", "nominal-urban", "paper-v2v-replay", "paper-v2i-fdi", "paper-v2x-mixed"):
        assert name in result.output
    assert "v2v/replay on 3 from 25 s" in result.output
    as_json = runner.invoke(app, ["scenarios", "--json"])
    assert as_json.exit_code == 0
    listed = json.loads(as_json.stdout)
    assert [s["name"] for s in listed] == list(BUILTIN_SCENARIOS)
    assert len(listed) == 5


def test_simulate_writes_a_plain_parquet_trace(v2i_trace) -> None:
    out, result = v2i_trace
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output
    df = pl.read_parquet(out)  # plain polars, no project code
    for name, dtype in CONTRACT_DTYPES.items():
        assert df.schema[name] == dtype, name
    assert df["vehicle"].n_unique() == 12
    assert sorted(df["vehicle_id"].unique().to_list()) == [f"cav-{i:02d}" for i in range(12)]
    assert df.height == 12 * 601
    t_s = (df["t_ns"] - df["t_ns"].min()) / 1e9
    df = df.with_columns(t_s=t_s)
    attacked = (pl.col("vehicle") == 8) & (pl.col("t_s") >= 20.0)
    assert df.filter(pl.col("truth_v2i"))["t_ns"].min() - df["t_ns"].min() == 20_000_000_000
    assert df.select((pl.col("truth_v2i") == attacked).all()).item()
    assert not df["truth_v2v"].any()
    v8 = df.filter(pl.col("vehicle") == 8)
    assert v8.filter(pl.col("t_s") >= 20.0)["truth_mode"].unique().to_list() == [2]
    assert v8.filter(pl.col("t_s") < 20.0)["truth_mode"].unique().to_list() == [1]
    assert v8.filter(pl.col("t_s") >= 20.0)["v2i_mode_rx"].unique().to_list() == [2]
    assert df["mode_ref"].unique().to_list() == [1]
    assert df.filter(pl.col("vehicle") == 0)["gap_m"].null_count() == 601


def test_inspect_json(v2i_trace, runner: CliRunner) -> None:
    out, _ = v2i_trace
    result = runner.invoke(app, ["inspect", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["n_vehicles"] == 12 and summary["rows"] == 12 * 601
    assert summary["duration_s"] == 60.0 and summary["sample_rate_hz"] == pytest.approx(10.0)
    assert summary["truth_attack_onsets"] == [{"vehicle": 8, "channel": "v2i", "from_s": 20.0}]
    assert summary["attacks"][0]["kind"] == "fdi" and summary["attacks"][0]["mode"] == 2
    plain = runner.invoke(app, ["inspect", str(out)], env={"COLUMNS": "200"})
    assert plain.exit_code == 0
    assert "12 vehicles" in plain.output and "vehicle 8: v2i attack from 20.00 s" in plain.output


def test_simulate_options_and_profile_from_a_trace(v2i_trace, runner: CliRunner, tmp_path: Path) -> None:
    src, _ = v2i_trace
    out = tmp_path / "again.parquet"
    result = runner.invoke(app, ["simulate", "nominal-highway", "--out", str(out), "--profile", str(src),
                                 "--duration", "5", "--rate", "20", "--seed", "7", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert (summary["duration_s"], summary["rate_hz"], summary["seed"]) == (5.0, 20.0, 7)
    df = pl.read_parquet(out)
    assert df.height == 12 * 101
    lead = df.filter(pl.col("vehicle") == 0)
    src_lead = pl.read_parquet(src).filter(pl.col("vehicle") == 0)
    common = lead.join(src_lead, on="t_ns", suffix="_src")
    assert common.height == 51  # the 10 Hz samples of the first 5 s
    assert (common["speed_mps"] - common["speed_mps_src"]).abs().max() < 1e-9
    inspect = json.loads(runner.invoke(app, ["inspect", str(out), "--json"]).stdout)
    assert inspect["provenance"][0]["path"] == str(src) and len(inspect["provenance"][0]["sha256"]) == 64


def test_unknown_scenario_is_one_line_exit_3(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "x.parquet"
    result = runner.invoke(app, ["simulate", "paper-v2x", "--out", str(out)])
    _one_line_error(result, "unknown scenario 'paper-v2x'", "paper-v2i-fdi")
    assert not out.exists()


def test_input_errors_are_one_line_exit_3(runner: CliRunner, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[attacks]]\nchannel = "v2v"\nkind = "replay"\nvehicles = [3]\nstart_s = 5\n')
    _one_line_error(runner.invoke(app, ["simulate", str(bad), "--out", str(tmp_path / "y.parquet")]),
                    str(bad), "attacks[0].window_s: required")
    _one_line_error(runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(tmp_path / "z.parquet"),
                                        "--duration", "0"]), "--duration must be > 0", code=2)  # usage
    _one_line_error(runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(tmp_path)]), "is a folder")
    text = tmp_path / "notes.parquet"
    text.write_text("hello")
    _one_line_error(runner.invoke(app, ["inspect", str(text)]), str(text), "not a Parquet trace")
    _one_line_error(runner.invoke(app, ["inspect", str(tmp_path / "absent.parquet")]), "no such trace file")


def test_usage_errors_exit_2(runner: CliRunner) -> None:
    result = runner.invoke(app, ["simulate", "paper-v2i-fdi"])  # no --out
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    assert runner.invoke(app, ["frobnicate"]).exit_code == 2


@pytest.mark.skipif(shutil.which("forensic") is None, reason="console script not installed")
def test_console_script(tmp_path: Path) -> None:
    version = subprocess.run(["forensic", "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout == f"forensic {__version__}\n"
    bad = subprocess.run(["forensic", "simulate", "nope", "--out", str(tmp_path / "x.parquet")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 3 and bad.stdout == ""
    assert bad.stderr.startswith("error: unknown scenario 'nope'") and len(bad.stderr.strip().splitlines()) == 1
