"""`forensic calibrate --profiles TRACE[:MODE]`: a user's own leader drive, hashed into the output."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from forensic.cli import app
from forensic.profiles import builtin_profile
from forensic.provenance import sha256_file
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import write_trace

runner = CliRunner()


def test_calibrate_on_a_trace_leader(tmp_path: Path) -> None:
    sc = BUILTIN_SCENARIOS["nominal-urban"].with_options(duration_s=120.0)
    drive = write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), tmp_path / "drive.parquet")
    result = runner.invoke(app, ["calibrate", "--runs", "6", "--profiles", f"{drive}:urban", "--duration", "20",
                                 "--rate", "10", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["J_DS"] > 0 and doc["J_IS"] > 0
    assert doc["inputs"] == [{"path": str(drive), "role": "leader profile", "sha256": sha256_file(drive),
                              "size_bytes": drive.stat().st_size}]


def test_calibrate_refuses_a_missing_or_too_short_drive(tmp_path: Path) -> None:
    missing = runner.invoke(app, ["calibrate", "--runs", "4", "--profiles", str(tmp_path / "nope.parquet")])
    assert missing.exit_code == 3 and "unknown profile" in missing.output
    sc = BUILTIN_SCENARIOS["nominal-urban"].with_options(duration_s=30.0)
    short = write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), tmp_path / "short.parquet")
    result = runner.invoke(app, ["calibrate", "--runs", "4", "--profiles", str(short), "--duration", "20"])
    assert result.exit_code == 3 and "half the drive" in result.output and "Traceback" not in result.output
