"""``forensic report``: terminal summary and timelines, --json, --html, --mcap, --trace."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from typer.testing import CliRunner

from forensic.cli.app import EXIT_INPUT, app
from forensic.trace import read_trace
from tests.reports.conftest import write_modified

runner = CliRunner()


def test_report_prints_summary_and_timelines(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    findings = paper_runs["paper-v2x-mixed"]
    res = runner.invoke(app, ["report", str(findings), "--html", str(tmp_path / "r.html"),
                              "--json", str(tmp_path / "i.json"), "--mcap", str(tmp_path / "r.mcap")])
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert "The platoon was attacked" in out and "verdicts" in out
    for col in ("vehicle", "verdict", "channel", "detected at", "isolated at"):
        assert col in out
    assert "vehicle 6 (cav-06): v2i" in out and "V2V messages stopped" in out
    assert "wrote" in res.stderr
    doc = json.loads((tmp_path / "i.json").read_text())
    assert doc["format"] == "forensic.incidents/1"
    assert (tmp_path / "r.html").stat().st_size > 10_000 and (tmp_path / "r.mcap").stat().st_size > 1_000


def test_json_to_stdout_is_clean(paper_runs: dict[str, Path]) -> None:
    res = runner.invoke(app, ["report", str(paper_runs["paper-v2i-fdi"]), "--json", "-"])
    assert res.exit_code == 0
    doc = json.loads(res.stdout)
    assert doc["summary"]["v2i"] == [8]


def test_trace_override_and_changed_trace_warning(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    src = paper_runs["paper-v2i-fdi"]
    trace = read_trace(src.with_suffix(".parquet"))
    other = write_modified(trace, tmp_path / "t.parquet",
                           lambda t: type(t)(t.frame, dict(t.meta, warnings=[{"message": "x"}]), None))
    res = runner.invoke(app, ["report", str(src), "--trace", str(other)])
    assert res.exit_code == 0
    assert "warning" in res.stderr and "differs" in res.stderr
    res = runner.invoke(app, ["report", str(src), "--trace", str(tmp_path / "none.parquet")])
    assert res.exit_code == EXIT_INPUT and "no such trace file" in res.stderr


def test_residuals_found_beside_findings_after_a_move(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    src = paper_runs["paper-v2v-replay"]
    for p in (src, src.with_name(src.stem + ".residuals.parquet"), src.with_suffix(".parquet")):
        shutil.copy(p, tmp_path / p.name)
    doc = json.loads((tmp_path / src.name).read_text())
    doc["inputs"][0]["path"] = "elsewhere/" + src.with_suffix(".parquet").name  # found beside the findings
    (tmp_path / src.name).write_text(json.dumps(doc))
    res = runner.invoke(app, ["report", str(tmp_path / src.name), "--json", "-"])
    assert res.exit_code == 0 and res.stderr == ""
    assert [s["status"] for s in json.loads(res.stdout)["sources"]] == ["digest", "verified", "verified"]


def test_bad_findings_are_input_errors(tmp_path: Path) -> None:
    res = runner.invoke(app, ["report", str(tmp_path / "none.json")])
    assert res.exit_code == EXIT_INPUT and "no such findings file" in res.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "other"}')
    res = runner.invoke(app, ["report", str(bad)])
    assert res.exit_code == EXIT_INPUT and "expected 'forensic.findings/1'" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
