"""Evidence is never overwritten; missing headway is a gap, not a bridge; unwatched
stretches are reported; every file a replay read is hashed into its findings."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from forensic.cli.app import app
from forensic.findings import build_findings
from forensic.observer import BankConfig
from forensic.profiles import builtin_profile
from forensic.provenance import sha256_file
from forensic.replay import replay
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, write_trace

runner = CliRunner()


@pytest.fixture(scope="module")
def trace_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sc = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    return write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s)),
                       tmp_path_factory.mktemp("t") / "t.parquet")


def test_replay_refuses_to_overwrite_its_trace(trace_file: Path, tmp_path: Path) -> None:
    copy = tmp_path / "z.parquet"
    copy.write_bytes(trace_file.read_bytes())
    before = sha256_file(copy)
    result = runner.invoke(app, ["replay", str(copy), "--out", str(copy)])
    assert result.exit_code == 3 and "is an input" in result.output
    assert sha256_file(copy) == before
    folder = tmp_path / "adir"
    folder.mkdir()
    result = runner.invoke(app, ["replay", str(trace_file), "--out", str(folder)])
    assert result.exit_code == 3 and "is a folder" in result.output
    assert not (tmp_path / "adir.residuals.parquet").exists()


def test_report_refuses_to_overwrite_findings_or_trace(trace_file: Path, tmp_path: Path) -> None:
    findings = tmp_path / "f.json"
    assert runner.invoke(app, ["replay", str(trace_file), "--out", str(findings)]).exit_code == 0
    before = findings.read_bytes()
    for target in (findings, trace_file):
        result = runner.invoke(app, ["report", str(findings), "--html", str(target)])
        assert result.exit_code == 3 and "is an input" in result.output
    assert findings.read_bytes() == before


def test_gains_file_is_hashed_into_the_findings(trace_file: Path, tmp_path: Path) -> None:
    gains = tmp_path / "g.json"
    assert runner.invoke(app, ["design", "--out", str(gains)]).exit_code == 0
    result = runner.invoke(app, ["replay", str(trace_file), "--out", str(tmp_path / "f.json"),
                                 "--gains", str(gains), "--json"])
    inputs = json.loads(result.stdout)["inputs"]
    assert [(i["role"], i["sha256"]) for i in inputs] == [("trace", sha256_file(trace_file)),
                                                          ("gains", sha256_file(gains))]


def test_a_headway_dropout_is_a_data_gap_not_interpolated() -> None:
    sc = BUILTIN_SCENARIOS["paper-v2v-replay"]
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    dropout = (pl.col("vehicle") == 3) & (pl.col("t_ns") >= 20_000_000_000) & (pl.col("t_ns") < 50_000_000_000)
    frame = trace.frame.with_columns(pl.when(dropout).then(None).otherwise(pl.col("gap_m")).alias("gap_m"))
    result = replay(Trace(frame, trace.meta), BankConfig())
    out = result.outputs
    assert not out.valid[0, 200:500, 2].any()  # vehicle 3 not evaluated over the dropout
    assert out.valid[0, 200:500, 3].all()  # its follower still is (its kinematics are there)
    assert result.inputs.t_s[out.gap_starts[0, :, 2]].tolist() == [50.0]
    assert out.isolated_k[0, 2] < 0  # still a V2V verdict, not a spurious V2I one


def test_unwatched_stretches_are_reported() -> None:
    sc = BUILTIN_SCENARIOS["nominal-highway"].with_options(duration_s=60.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    frame = trace.frame.filter(~((pl.col("vehicle") == 5) & (pl.col("t_ns") >= 30_000_000_000)))
    frame = frame.with_columns(pl.when(pl.col("vehicle") == 3).then(None).otherwise(pl.col("gap_m")).alias("gap_m"))
    t = Trace(frame, trace.meta)
    doc = build_findings(replay(t, BankConfig()), t, None)
    v = {x["index"]: x for x in doc["vehicles"]}
    assert v[3]["evaluated_fraction"] == 0.0
    assert [(e["type"], e["reason"]) for e in v[3]["events"]] == [("not_evaluated", "no headway measurement")]
    assert [e["type"] for e in v[5]["events"]] == ["left_platoon"]
    (event,) = v[6]["events"]
    assert event["type"] == "not_evaluated" and event["start_s"] == 30.0 and event["end_s"] is None
    assert "predecessor (vehicle 5)" in event["reason"]
    assert v[4]["evaluated_fraction"] == 1.0 and v[4]["events"] == []


def test_a_shuffled_trace_is_read_in_order(trace_file: Path, tmp_path: Path) -> None:
    """Files written by other tools need not be sorted (e.g. DuckDB interleaves vehicles)."""
    import pyarrow.parquet as pq

    from forensic.trace import read_trace

    table = pq.read_table(trace_file)
    meta = {b"forensic.trace": pq.read_metadata(trace_file).metadata[b"forensic.trace"]}
    shuffled = table.take(list(reversed(range(table.num_rows)))).replace_schema_metadata(meta)
    pq.write_table(shuffled, tmp_path / "shuffled.parquet")
    back = read_trace(tmp_path / "shuffled.parquet")
    assert back.frame.equals(read_trace(trace_file).frame)


def test_leader_only_trace_is_a_clear_error(tmp_path: Path) -> None:
    sc = BUILTIN_SCENARIOS["nominal-highway"].with_options(duration_s=5.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    path = write_trace(Trace(trace.frame.filter(pl.col("vehicle") == 0), trace.meta), tmp_path / "leader.parquet")
    result = runner.invoke(app, ["replay", str(path), "--out", str(tmp_path / "f.json")])
    assert result.exit_code == 3 and "only the leader" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("meta_patch", [{"platoon": []}, {"provenance": "x"}, {"warnings": 3}])
def test_malformed_metadata_is_a_clear_error(trace_file: Path, tmp_path: Path, meta_patch: dict) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(trace_file)
    meta = json.loads(pq.read_metadata(trace_file).metadata[b"forensic.trace"])
    meta.update(meta_patch)
    bad = table.replace_schema_metadata({b"forensic.trace": json.dumps(meta).encode()})
    pq.write_table(bad, tmp_path / "bad.parquet")
    result = runner.invoke(app, ["inspect", str(tmp_path / "bad.parquet")])
    assert result.exit_code == 3 and "metadata field" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("args", [["--seed", "-1"], ["--duration", "inf"], ["--rate", "1e9"]])
def test_simulation_bounds(tmp_path: Path, args: list[str]) -> None:
    result = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(tmp_path / "s.parquet"), *args])
    assert result.exit_code == 2 and "Traceback" not in result.output  # out of range: a usage error
    assert not (tmp_path / "s.parquet").exists()
