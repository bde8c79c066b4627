"""A platoon log without any V2V message (human drivers, ACC) is not called attacked outright."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from forensic.findings import write_findings
from forensic.observer import BankConfig
from forensic.profiles import builtin_profile
from forensic.replay import replay
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, read_trace, write_trace
from reports.incidents import build_incidents
from reports.sources import load_bundle


def test_flags_without_v2x_are_reported_as_model_departures(tmp_path: Path) -> None:
    sc = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    sim = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    frame = sim.frame.with_columns(pl.lit(None, dtype=pl.Float64).alias("v2v_u_rx_mps2"))
    path = write_trace(Trace(frame, sim.meta), tmp_path / "no-v2v.parquet")
    trace = read_trace(path)
    findings = tmp_path / "f.json"
    doc = write_findings(replay(trace, BankConfig()), trace, path, findings)
    assert any(w["location"] == "column v2v_u_rx_mps2" for w in doc["warnings"])
    incidents = build_incidents(load_bundle(findings))
    assert incidents["summary"]["headline"].startswith("Departures from the CACC model on vehicle")
    assert any("may not run CACC" in w["message"] for w in incidents["warnings"])
