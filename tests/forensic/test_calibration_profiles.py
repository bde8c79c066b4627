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
    # 6 runs at pfa 0.01 allow floor(0.06) = 0 false alarms: each threshold is the largest
    # nominal maximum (not the clamp at the smallest positive float), and none exceeds it.
    for name in ("J_DS", "J_IS"):
        ci = doc["ci"][name]
        assert doc[name] == ci["maxima_quantiles"]["1"] > 1e-6, name
        assert ci["achieved"]["alarms"] == 0 and ci["achieved"]["threshold"] == doc[name]
        assert ci["threshold_ci"][0] <= doc[name]
    # The drive matters: the built-in urban profile gives other thresholds.
    builtin = runner.invoke(app, ["calibrate", "--runs", "6", "--profiles", "urban", "--duration", "20",
                                  "--rate", "10", "--json"])
    assert builtin.exit_code == 0, builtin.output
    assert json.loads(builtin.stdout)["J_DS"] != doc["J_DS"]
    assert doc["inputs"] == [{"path": str(drive), "role": "leader profile", "sha256": sha256_file(drive),
                              "size_bytes": drive.stat().st_size}]


def test_calibrate_refuses_a_missing_or_too_short_drive(tmp_path: Path) -> None:
    missing = runner.invoke(app, ["calibrate", "--runs", "4", "--profiles", str(tmp_path / "nope.parquet")])
    assert missing.exit_code == 3 and "unknown profile" in missing.output
    sc = BUILTIN_SCENARIOS["nominal-urban"].with_options(duration_s=30.0)
    short = write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), tmp_path / "short.parquet")
    result = runner.invoke(app, ["calibrate", "--runs", "4", "--profiles", str(short), "--duration", "20"])
    assert result.exit_code == 2 and "half the drive" in result.output  # --duration out of range: usage and "Traceback" not in result.output
