"""``forensic ingest`` through the CLI: summaries, JSON, listing, errors, and a simulated
platoon driven by an ingested leader."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from forensic.cli.app import EXIT_INPUT, EXIT_USAGE, app
from forensic.trace import read_trace
from tests.ingest._paths import EPA_BROKEN, EPA_URBAN, NGSIM_BROKEN, NGSIM_CSV, shared


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    return CliRunner()


def _one_line_error(result, *parts: str) -> None:
    assert result.exit_code == EXIT_INPUT, result.output
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for part in parts:
        assert part in lines[0], lines[0]


def test_epa_json_summary(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "u.parquet"
    result = runner.invoke(app, ["ingest", str(EPA_URBAN), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["format"] == "epa" and summary["rows"] == 481 and summary["vehicle_ids"] == ["SYNURB"]
    assert summary["inputs"][0]["rows"] == {"read": 481, "kept": 481, "rejected": {}}
    assert summary["duration_s"] == 480.0
    assert f"wrote {out}" in result.stderr
    assert read_trace(out).frame.height == 481


def test_ngsim_platoon_and_stderr_summary(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "p.parquet"
    result = runner.invoke(app, ["ingest", str(NGSIM_BROKEN), "--out", str(out), "--platoon", "201"])
    assert result.exit_code == 0, result.output
    assert result.stdout == ""
    assert "read 243 rows, kept 156" in result.stderr
    assert "bad_cell 5" in result.stderr and "outside_platoon_frames 77" in result.stderr
    assert "warning: line 18: bad cell: v_Vel = 'abc'" in result.stderr
    trace = read_trace(out)
    assert trace.n_vehicles == 3 and trace.frame.height == 156


def test_strict_flag(runner: CliRunner, tmp_path: Path) -> None:
    result = runner.invoke(app, ["ingest", str(EPA_BROKEN), "--out", str(tmp_path / "b.parquet"), "--strict"])
    _one_line_error(result, str(EPA_BROKEN), "line 8 (byte offset 117)", "--strict")
    assert not (tmp_path / "b.parquet").exists()


def test_list_platoons(runner: CliRunner) -> None:
    result = runner.invoke(app, ["ingest", str(NGSIM_CSV), "--list-platoons", "--json"])
    assert result.exit_code == 0, result.output
    listing = json.loads(result.stdout)
    assert listing[0]["path"] == str(NGSIM_CSV)
    assert [c["leader"] for c in listing[0]["chains"]] == ["i-80:101@1113433136100", "i-80:102@1113433136100"]
    assert listing[0]["chains"][0]["vehicle_ids"] == [101, 104, 107, 110, 113, 116, 120]
    table = runner.invoke(app, ["ingest", str(NGSIM_CSV), "--list-platoons"])
    assert table.exit_code == 0 and "i-80:101@1113433136100" in table.stdout
    other = runner.invoke(app, ["ingest", str(EPA_URBAN), "--list-platoons"])
    _one_line_error(other, "--list-platoons reads NGSIM")


def test_errors(runner: CliRunner, tmp_path: Path) -> None:
    _one_line_error(runner.invoke(app, ["ingest", str(NGSIM_CSV), "--out", str(tmp_path / "x.parquet")]),
                    "choose --vehicle ID", "--platoon i-80:101@1113433136100")
    _one_line_error(runner.invoke(app, ["ingest", str(tmp_path / "none.csv"), "--out", str(tmp_path / "x.parquet")]),
                    "no such file")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00\x01garbage")
    _one_line_error(runner.invoke(app, ["ingest", str(junk), "--out", str(tmp_path / "x.parquet")]),
                    "unknown input format (tried:", "epa", "ngsim")
    _one_line_error(runner.invoke(app, ["ingest", str(EPA_URBAN), "--out", str(EPA_URBAN)]),
                    "is an input; inputs are never written to")
    _one_line_error(runner.invoke(app, ["ingest", str(EPA_URBAN), "--out", str(tmp_path)]), "is a folder")
    usage = runner.invoke(app, ["ingest", str(EPA_URBAN)])
    assert usage.exit_code == EXIT_USAGE and "--out" in usage.output


def test_options_reach_the_ingesters(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "v.parquet"
    result = runner.invoke(app, ["ingest", str(NGSIM_CSV), "--format", "ngsim", "--vehicle", "130",
                                 "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    options = read_trace(out).meta["provenance"][0]["options"]
    assert options["vehicle"] == "130" and options["strict"] is False
    assert json.loads(result.stdout)["vehicle_ids"] == ["130"]


@pytest.mark.parametrize("leader_src", ["epa-sample", "ngsim-vehicle", "udds-real", "ngsim-platoon"])
def test_simulate_with_ingested_leaders(runner: CliRunner, tmp_path: Path, leader_src: str) -> None:
    src, extra = {
        "epa-sample": (EPA_URBAN, []),
        "ngsim-vehicle": (NGSIM_CSV, ["--vehicle", "130"]),
        "ngsim-platoon": (NGSIM_CSV, ["--platoon", "101"]),  # its vehicle 0 is the leader drive
        "udds-real": (None, []),
    }[leader_src]
    src = src or shared("udds/uddscol.txt")
    leader = tmp_path / "leader.parquet"
    assert runner.invoke(app, ["ingest", str(src), "--out", str(leader), *extra]).exit_code == 0
    sim = tmp_path / "sim.parquet"
    result = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--profile", str(leader), "--duration", "5",
                                 "--out", str(sim), "--json"])
    assert result.exit_code == 0, result.output
    trace = read_trace(sim)
    lead = read_trace(leader).frame
    sim0 = trace.frame.filter(trace.frame["vehicle"] == 0)
    assert sim0["speed_mps"][0] == pytest.approx(lead["speed_mps"][0])
    assert sim0["t_ns"][0] == lead["t_ns"][0]  # absolute NGSIM time carried over, EPA from 0
    assert trace.meta["provenance"][0]["producer"] == "forensic.profile"
