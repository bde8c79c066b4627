"""`forensic replay`: the FINDINGS.json contract, the residual series, determinism, errors."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from forensic.cli.app import app
from forensic.findings import FINDINGS_FORMAT, residuals_path_for
from forensic.profiles import builtin_profile
from forensic.provenance import sha256_file
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, write_trace

runner = CliRunner()


@pytest.fixture(scope="module")
def traces(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("traces")
    out = {}
    for name in ("paper-v2v-replay", "paper-v2i-fdi", "paper-v2x-mixed", "nominal-highway"):
        sc = BUILTIN_SCENARIOS[name].with_options(duration_s=60.0)
        out[name] = write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), root / f"{name}.parquet")
    return out


def _replay(trace: Path, out: Path, *extra: str) -> dict:
    result = runner.invoke(app, ["replay", str(trace), "--out", str(out), "--json", *extra])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


EXPECTED = {
    "paper-v2v-replay": {3: "v2v"},
    "paper-v2i-fdi": {8: "v2i"},
    "paper-v2x-mixed": {5: "v2v", 6: "v2i", 7: "v2v"},
    "nominal-highway": {},
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_findings_contract_and_verdicts(traces: dict[str, Path], tmp_path: Path, name: str) -> None:
    out = tmp_path / "findings.json"
    doc = _replay(traces[name], out)
    assert json.loads(out.read_text()) == doc
    assert doc["format"] == FINDINGS_FORMAT == "forensic.findings/1"
    for key in ("tool_version", "inputs", "config", "vehicles"):
        assert key in doc
    assert doc["inputs"][0]["sha256"] == sha256_file(traces[name])
    for key in ("C", "gains", "thresholds", "variant"):
        assert key in doc["config"]
    # The default variant (control-residual): thresholds in units of each vehicle's derived one.
    assert doc["config"]["variant"] == "control-residual"
    assert doc["config"]["thresholds"] == {"J_DS": 1.0, "J_IS": 1.0}
    vehicles = doc["vehicles"]
    assert [v["index"] for v in vehicles] == list(range(12))
    verdicts = {v["index"]: v["verdict"] for v in vehicles if v["verdict"] != "nominal"}
    assert verdicts == EXPECTED[name]
    for v in vehicles:
        assert set(v) >= {"index", "id", "v2x_detected_s", "v2i_isolated_s", "verdict", "events"}
        assert v["verdict"] in ("nominal", "v2v", "v2i")
        if v["verdict"] == "nominal":
            assert v["v2x_detected_s"] is None and v["v2i_isolated_s"] is None
        if v["verdict"] == "v2i":
            assert v["v2i_isolated_s"] >= v["v2x_detected_s"]
            kinds = {e["type"] for e in v["events"]}
            assert {"v2x_excursion", "v2i_excursion"} <= kinds
        for e in v["events"]:
            assert {"type", "start_s", "end_s"} <= set(e)
            if e["type"].endswith("excursion"):
                assert e["peak"] > e["threshold"]
    # The residual series beside the findings.
    res = residuals_path_for(out)
    assert doc["residuals"]["path"] == res.name and doc["residuals"]["sha256"] == sha256_file(res)
    frame = pl.read_parquet(res)
    assert set(frame.columns) >= {"t_ns", "t_s", "vehicle", "r_m", "r_c", "psi_m", "v2x_flag", "v2i_flag"}
    assert frame["vehicle"].n_unique() == 11


def test_findings_are_deterministic_but_generated_at(traces: dict[str, Path], tmp_path: Path) -> None:
    a = _replay(traces["paper-v2x-mixed"], tmp_path / "a.json")
    b = _replay(traces["paper-v2x-mixed"], tmp_path / "b.json")
    for doc in (a, b):
        doc.pop("generated_at")
        doc["residuals"].pop("path")
    assert a == b
    assert (residuals_path_for(tmp_path / "a.json").read_bytes()
            == residuals_path_for(tmp_path / "b.json").read_bytes())


def test_truth_is_reported_for_simulated_traces(traces: dict[str, Path], tmp_path: Path) -> None:
    doc = _replay(traces["paper-v2i-fdi"], tmp_path / "f.json")
    assert doc["truth"] == [{"channel": "v2i", "from_s": 20.0, "vehicle": 8}]


def test_variant_option(traces: dict[str, Path], tmp_path: Path) -> None:
    doc = _replay(traces["paper-v2x-mixed"], tmp_path / "f.json", "--variant", "paper")
    assert doc["config"]["variant"] == "paper"
    bad = runner.invoke(app, ["replay", str(traces["paper-v2x-mixed"]), "--out", str(tmp_path / "x.json"),
                              "--variant", "nope"])
    assert bad.exit_code == 2 and "known variants" in bad.output and "Traceback" not in bad.output  # usage, as audit


def test_threshold_options(traces: dict[str, Path], tmp_path: Path) -> None:
    doc = _replay(traces["paper-v2v-replay"], tmp_path / "f.json", "--j-ds", "1e6")
    assert all(v["verdict"] == "nominal" for v in doc["vehicles"])


def test_trace_without_mode_ref_needs_mode(traces: dict[str, Path], tmp_path: Path) -> None:
    from forensic.trace import read_trace

    trace = read_trace(traces["nominal-highway"])
    frame = trace.frame.with_columns(pl.lit(None, dtype=pl.Int8).alias("mode_ref"))
    path = write_trace(Trace(frame, trace.meta), tmp_path / "nomode.parquet")
    bad = runner.invoke(app, ["replay", str(path), "--out", str(tmp_path / "x.json")])
    assert bad.exit_code == 3 and "--mode" in bad.output
    doc = _replay(path, tmp_path / "y.json", "--mode", "highway")
    assert all(v["verdict"] == "nominal" for v in doc["vehicles"])


def test_not_a_trace_is_one_clear_line(tmp_path: Path) -> None:
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    result = runner.invoke(app, ["replay", str(junk), "--out", str(tmp_path / "f.json")])
    assert result.exit_code == 3
    assert "junk.parquet" in result.output and "Traceback" not in result.output


def test_gains_file_from_design(traces: dict[str, Path], tmp_path: Path) -> None:
    gains = tmp_path / "gains.json"
    made = runner.invoke(app, ["design", "--out", str(gains)])
    assert made.exit_code == 0, made.output
    doc = _replay(traces["paper-v2i-fdi"], tmp_path / "f.json", "--gains", str(gains))
    assert doc["config"]["gains"]["1"]["L"] != [[3.0, 3.0], [0.2, -0.2], [5.0, -0.5], [0.9, 0.8]]
    assert {v["index"] for v in doc["vehicles"] if v["verdict"] != "nominal"} >= {8}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_combined_variant_verdicts_and_deterministic_findings(traces: dict[str, Path], tmp_path: Path,
                                                              name: str) -> None:
    """--variant combined: the case studies' verdicts, the noise report, the same bytes twice."""
    first = _replay(traces[name], tmp_path / "a.json", "--variant", "combined")
    again = _replay(traces[name], tmp_path / "b.json", "--variant", "combined")
    assert first["config"]["variant"] == "combined"
    got = {v["index"]: v["verdict"] for v in first["vehicles"] if v["verdict"] not in ("nominal", "leader")}
    assert got == EXPECTED[name]
    assert first["residuals"]["sha256"] == again["residuals"]["sha256"]
    strip = lambda d: {k: v for k, v in d.items() if k not in ("generated_at", "residuals")}  # noqa: E731
    assert strip(first) == strip(again)
