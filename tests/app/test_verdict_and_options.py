"""One verdict drives the headline, the summary row, the exit code and the colour; the audit
takes every replay option and gives, per log, the findings `forensic replay` gives."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pytest
from rich.console import Console

from forensic.app.options import ReplayOptions
from forensic.calibration import THRESHOLDS_FORMAT
from forensic.cli.audit import print_summary
from forensic.kinds import IsolatorStart, LossPolicy, Variant
from forensic.observer import VARIANTS
from forensic.verdict import Verdict, decide, findings_verdict
from tests.app.conftest import Inputs, cli

#: Sections of a findings document that depend only on the trace and the options.
SAME = ("config", "summary", "vehicles", "warnings", "truth", "trace")


def test_vocabularies_match_the_bank() -> None:
    assert {v.value for v in Variant} == set(VARIANTS)
    assert {m.value for m in LossPolicy} == {"hold", "drop", "either"}
    assert {m.value for m in IsolatorStart} == {"detector", "measured"}


@pytest.mark.parametrize(("flagged", "evaluated", "v2v", "expected"), [
    ([3], 5, True, Verdict.ATTACK), ([3], 5, False, Verdict.MODEL_DEPARTURE),
    ([], 5, True, Verdict.NONE), ([], 0, True, Verdict.NOT_EVALUATED), ([], 0, False, Verdict.NOT_EVALUATED),
])
def test_decide(flagged: list[int], evaluated: int, v2v: bool, expected: Verdict) -> None:
    v = decide(flagged, evaluated, v2v)
    assert v is expected
    assert v.attacked == (v is Verdict.ATTACK)
    assert v.exit_code(True) == (1 if v is Verdict.ATTACK else 0) and v.exit_code(False) == 0


def test_old_findings_without_a_verdict_field_are_still_read() -> None:
    old = {"summary": {"v2x_detected": [2]}, "vehicles": [{"monitored": True, "evaluated_fraction": 1.0}],
           "warnings": [{"source": "t", "location": "column v2v_u_rx_mps2", "message": "no V2V"}]}
    assert findings_verdict(old) is Verdict.MODEL_DEPARTURE
    old["warnings"] = []
    assert findings_verdict(old) is Verdict.ATTACK


def _audit_rows(out: Path) -> dict[str, dict]:
    doc = json.loads((out / "summary.json").read_text())
    return {Path(r["source"]).name: r for r in doc["logs"]}


def test_a_log_without_v2v_is_not_an_attack_anywhere(inputs: Inputs, tmp_path: Path) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(inputs.nov2v, folder / "nov2v.parquet")
    out = tmp_path / "out"
    code, stdout, stderr = cli("audit", folder, "--out", out, "--workers", "1", "--fail-on-findings")
    row = _audit_rows(out)["nov2v.parquet"]
    assert row["verdict"] == "model_departure", row
    assert code == 0, stderr
    assert row["attacked"] is False and row["v2x_detected"]
    assert "not evidence of an attack" in row["headline"]
    incidents = json.loads((out / row["outputs"]["incidents"]).read_text())
    assert incidents["summary"]["attacked"] is False and incidents["summary"]["verdict"] == "model_departure"
    findings = json.loads((out / row["outputs"]["findings"]).read_text())
    assert findings["summary"]["verdict"] == "model_departure" and findings["summary"]["attacked"] is False
    doc = json.loads((out / "summary.json").read_text())
    assert doc["counts"]["attacked"] == 0 and doc["counts"]["model_departure"] == 1
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[1].split(",")[5] == "false" and csv[1].endswith(",model_departure")
    console = Console(record=True, force_terminal=True, color_system="truecolor", width=200)
    print_summary(doc, console)
    assert "\x1b[1;33m" in console.export_text(styles=True)  # bold yellow, not red
    # The same log with its V2V messages is an attack, and fails the audit.
    shutil.copy(inputs.trace, folder / "with_v2v.parquet")
    code, _, _ = cli("audit", folder, "--out", tmp_path / "out2", "--workers", "1", "--fail-on-findings")
    rows = _audit_rows(tmp_path / "out2")
    assert rows["with_v2v.parquet"]["verdict"] == "attack" and rows["with_v2v.parquet"]["attacked"] is True
    assert code == 1


def test_report_headline_and_colour_follow_the_verdict(inputs: Inputs, tmp_path: Path) -> None:
    findings = tmp_path / "f.json"
    assert cli("replay", inputs.nov2v, "--out", findings)[0] == 0
    code, stdout, _ = cli("report", findings)
    assert code == 0 and "Departures from the CACC model" in stdout
    code, stdout, _ = cli("report", findings, "--json", "-")
    assert json.loads(stdout)["summary"]["verdict"] == "model_departure"


def test_the_audit_takes_every_replay_option(inputs: Inputs, tmp_path: Path) -> None:
    thresholds = tmp_path / "thr.json"
    thresholds.write_text(json.dumps({"format": THRESHOLDS_FORMAT, "J_DS": 0.4, "J_IS": 0.9}))
    options = ["--variant", "paper", "--gains", str(inputs.gains), "--thresholds", str(thresholds),
               "--gap", "0.5", "--isolator-start", "measured", "--v2v-loss", "drop", "--mode", "highway"]
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(inputs.trace, folder / "t.parquet")
    code, _, stderr = cli("audit", folder, "--out", tmp_path / "out", "--workers", "1", *options)
    assert code == 0, stderr
    row = _audit_rows(tmp_path / "out")["t.parquet"]
    audited = json.loads((tmp_path / "out" / row["outputs"]["findings"]).read_text())
    code, _, stderr = cli("replay", folder / "t.parquet", "--out", tmp_path / "r.json", *options)
    assert code == 0, stderr
    replayed = json.loads((tmp_path / "r.json").read_text())
    for key in SAME:
        assert audited[key] == replayed[key], key
    assert audited["config"]["variant"] == "paper" and audited["config"]["thresholds"] == {"J_DS": 0.4, "J_IS": 0.9}
    assert {i["role"] for i in audited["inputs"]} == {"trace", "gains", "thresholds"}
    doc = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert doc["options"]["v2v_loss"] == "drop" and doc["variant"] == "paper"
    # --j-ds/--j-is override the file, in both commands alike.
    code, _, _ = cli("audit", folder, "--out", tmp_path / "out2", "--workers", "1", *options, "--j-ds", "1e6")
    assert code == 0 and _audit_rows(tmp_path / "out2")["t.parquet"]["v2x_detected"] == []


def test_replay_options_refuse_unknown_values() -> None:
    from forensic.errors import ConfigError

    with pytest.raises(ConfigError, match="known variants: paper"):
        ReplayOptions.parse("nope")
    with pytest.raises(ConfigError, match="known V2V loss policies"):
        ReplayOptions.parse(v2v_loss="sometimes")
    with pytest.raises(ConfigError, match="positive"):
        ReplayOptions.parse(gap_s=0.0)
    assert ReplayOptions.parse("paper", isolator_start="detector").isolator_start is IsolatorStart.DETECTOR


def _options_of(command: str) -> set[str]:
    import typer.main

    from forensic.cli.app import app

    group = typer.main.get_command(app)
    cmd = group.commands[command]  # type: ignore[attr-defined]
    return {opt for p in cmd.params for opt in p.opts if opt.startswith("--")}


def test_the_audit_takes_the_same_replay_options_as_replay() -> None:
    """Every option of ``forensic replay`` but its outputs is an option of ``forensic audit``."""
    replay_only = _options_of("replay") - {"--out", "--json"}
    assert {"--variant", "--gains", "--thresholds", "--j-ds", "--j-is", "--mode", "--gap", "--isolator-start",
            "--v2v-loss", "--threshold-policy", "--false-alarms-per-hour", "--model"} <= replay_only
    assert replay_only - _options_of("audit") == set()


def test_audit_thresholds_equal_replay_thresholds_on_each_log(inputs: Inputs, tmp_path: Path) -> None:
    """An audit with a thresholds file gives, per log (a trace, one without V2V, a recorded log the audit
    ingests), the findings ``forensic replay --thresholds`` gives on that log."""
    thresholds = tmp_path / "thr.json"
    thresholds.write_text(json.dumps({"format": THRESHOLDS_FORMAT, "J_DS": 0.05, "J_IS": 0.5}))
    folder = tmp_path / "in"
    folder.mkdir()
    for src, name in ((inputs.trace, "t.parquet"), (inputs.nov2v, "nov2v.parquet"), (inputs.mcap, "log.mcap")):
        shutil.copy(src, folder / name)
    code, _, stderr = cli("audit", folder, "--out", tmp_path / "out", "--workers", "1", "--thresholds", thresholds)
    assert code == 0, stderr
    rows = _audit_rows(tmp_path / "out")
    assert sorted(rows) == ["log.mcap", "nov2v.parquet", "t.parquet"]
    ingested = tmp_path / "log.parquet"
    assert cli("ingest", folder / "log.mcap", "--out", ingested)[0] == 0
    detected = set()
    for name, trace in (("t.parquet", folder / "t.parquet"), ("nov2v.parquet", folder / "nov2v.parquet"),
                        ("log.mcap", ingested)):
        row = rows[name]
        assert row["status"] == "ok", row
        audited = json.loads((tmp_path / "out" / row["outputs"]["findings"]).read_text())
        code, _, stderr = cli("replay", trace, "--out", tmp_path / f"{name}.json", "--thresholds", thresholds)
        assert code == 0, stderr
        replayed = json.loads((tmp_path / f"{name}.json").read_text())
        for key in SAME:
            assert audited[key] == replayed[key], (name, key)
        assert audited["config"]["thresholds"] == {"J_DS": 0.05, "J_IS": 0.5}, name
        detected |= {name} if audited["summary"]["v2x_detected"] else set()
    assert detected, "the thresholds flag nothing on any log: the comparison would be vacuous"


#: How the headline of each verdict starts (reports/incidents.py).
HEADLINE_START = {Verdict.ATTACK: ("The platoon was attacked: ",),
                  Verdict.MODEL_DEPARTURE: ("Departures from the CACC model on ",),
                  Verdict.NOT_EVALUATED: ("Not evaluated: ",),
                  Verdict.NONE: ("No attack detected ",)}
#: The ANSI code of each verdict's colour in bold.
ANSI = {"red": "\x1b[1;31m", "yellow": "\x1b[1;33m", "green": "\x1b[1;32m"}


def _styled(print_fn: object, doc: dict) -> str:
    console = Console(record=True, force_terminal=True, color_system="standard", width=200, highlight=False,
                      file=io.StringIO())
    print_fn(doc, console)  # type: ignore[operator]
    return console.export_text(styles=True)


def test_headline_summary_exit_code_and_terminal_agree_on_every_sample(inputs: Inputs, tmp_path: Path) -> None:
    """Every committed sample log (4 drives x 3 formats, the damaged ones, the per-vehicle V2X
    folders) and a log without V2V: one verdict per log, and the findings, the incidents, the
    headline, the summary row, the counts, the exit code and both terminals say the same."""
    from reports.terminal import print_report

    samples = Path(__file__).resolve().parents[2] / "samples"
    folder = tmp_path / "in"
    shutil.copytree(samples / "logs", folder / "logs")
    shutil.copytree(samples / "v2x", folder / "v2x")
    shutil.copy(inputs.nov2v, folder / "nov2v.parquet")
    out = tmp_path / "out"
    code, _, stderr = cli("audit", folder, "--out", out, "--workers", "2", "--fail-on-findings")
    doc = json.loads((out / "summary.json").read_text())
    rows = doc["logs"]
    assert len(rows) == 12 + 3 + 4 + 1 and all(r["status"] == "ok" for r in rows), stderr
    verdicts = {}
    for row in rows:
        v = Verdict(row["verdict"])
        verdicts[Path(row["source"]).name] = v
        findings = json.loads((out / row["outputs"]["findings"]).read_text())
        incidents = json.loads((out / row["outputs"]["incidents"]).read_text())
        s = incidents["summary"]
        assert findings_verdict(findings) is v and findings["summary"]["verdict"] == v, row["source"]
        assert s["verdict"] == v and s["attacked"] is v.attacked is row["attacked"], row["source"]
        assert findings["summary"]["attacked"] is v.attacked, row["source"]
        assert s["headline"] == row["headline"] and row["headline"].startswith(HEADLINE_START[v]), row["source"]
        # The report's terminal: the headline in the verdict's colour.
        assert f"{ANSI[v.colour]}{row['headline'][:40]}" in _styled(print_report, incidents), row["source"]
        # The audit's terminal: the row in the verdict's colour when a detector flagged it.
        table = _styled(print_summary, {**doc, "logs": [row]})
        assert (ANSI[v.colour] in table) is v.flagged, row["source"]
    assert verdicts["nov2v.parquet"] is Verdict.MODEL_DEPARTURE
    assert {verdicts[f"{d}.mcap"] for d in ("paper-v2i-fdi", "paper-v2v-replay", "paper-v2x-mixed")} == {Verdict.ATTACK}
    assert verdicts["nominal-highway.bag"] is Verdict.NONE
    assert doc["counts"]["attacked"] == sum(v.attacked for v in verdicts.values())
    assert doc["counts"]["model_departure"] == sum(v is Verdict.MODEL_DEPARTURE for v in verdicts.values())
    assert code == max(v.exit_code(True) for v in verdicts.values()) == 1
    # Without the attacked logs the same audit passes, the departure notwithstanding.
    calm = tmp_path / "calm"
    calm.mkdir()
    shutil.copy(inputs.nov2v, calm / "nov2v.parquet")
    shutil.copy(samples / "logs" / "nominal-highway.mcap", calm / "nominal.mcap")
    code, _, stderr = cli("audit", calm, "--out", tmp_path / "out2", "--workers", "1", "--fail-on-findings")
    assert code == 0, stderr
