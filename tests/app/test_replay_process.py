"""``forensic replay`` as a process: it ends without the interpreter's teardown
(forensic/cli/__init__.py ``_exit_now``) once its outputs are complete, with the exit code and
every byte of its output (stdout JSON, findings, residual file)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import polars as pl

from forensic.profiles import builtin_profile
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import write_trace

MAIN = "from forensic.cli import main; main()"


def _trace(tmp_path: Path) -> Path:
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=30.0, rate_hz=10.0)
    return write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=4), tmp_path / "t.parquet")


def test_replay_process_writes_everything_and_exits_zero(tmp_path: Path) -> None:
    trace = _trace(tmp_path)
    out = tmp_path / "out" / "findings.json"
    run = subprocess.run([sys.executable, "-c", MAIN, "replay", str(trace), "--out", str(out), "--json",
                          "--variant", "recovered-control"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    printed = json.loads(run.stdout)  # the whole document reached the pipe
    written = json.loads(out.read_text())
    assert printed == written
    assert "wrote" in run.stderr and str(out) in run.stderr
    residuals = pl.read_parquet(out.parent / written["residuals"]["path"])
    assert residuals.height == (len(written["vehicles"]) - 1) * round(written["trace"]["duration_s"] * 10 + 1)
    assert not list(out.parent.glob(".forensic-replay-*"))  # the spool's folder removed


def test_a_failing_replay_keeps_its_exit_code(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-c", MAIN, "replay", str(tmp_path / "none.parquet"), "--out",
                          str(tmp_path / "f.json")], capture_output=True, text=True)
    assert run.returncode == 3
    assert "none.parquet" in run.stderr
