"""CLI conventions (issue 14): exit codes as the README documents them for every command
(2 usage, 3 input), flags without a metavar, required options marked, shell completion,
progress on stderr only on a terminal and never under --json, damaged logs amber in the
audit index."""

from __future__ import annotations

import importlib
import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from forensic.cli.app import EXIT_INPUT, EXIT_USAGE, app

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "samples" / "logs"
runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small simulated trace and its findings; a file that is not a trace."""
    root = tmp_path_factory.mktemp("conv")
    trace = root / "t.parquet"
    assert runner.invoke(app, ["simulate", "paper-v2i-fdi", "--out", str(trace), "--duration", "30"]).exit_code == 0
    findings = root / "f.json"
    assert runner.invoke(app, ["replay", str(trace), "--out", str(findings)]).exit_code == 0
    junk = root / "junk.parquet"
    junk.write_text("not parquet")
    return {"trace": trace, "findings": findings, "junk": junk, "root": root}


#: One usage error per command (a bad option value or a missing required option): exit 2.
USAGE = {
    "ingest": lambda f: ["ingest", str(SAMPLES / "paper-v2i-fdi.mcap"), "--out", str(f["root"] / "i.parquet"),
                         "--format", "nope"],
    "ingest-no-out": lambda f: ["ingest", str(SAMPLES / "paper-v2i-fdi.mcap")],
    "simulate": lambda f: ["simulate", "paper-v2i-fdi", "--out", str(f["root"] / "s.parquet"), "--rate", "0"],
    "scenarios": lambda f: ["scenarios", "--nope"],
    "inspect": lambda f: ["inspect"],
    "replay-variant": lambda f: ["replay", str(f["trace"]), "--out", str(f["root"] / "r.json"), "--variant", "nope"],
    "replay-j-ds": lambda f: ["replay", str(f["trace"]), "--out", str(f["root"] / "r.json"), "--j-ds", "-1"],
    "report": lambda f: ["report", str(f["findings"]), "--nope"],
    "audit": lambda f: ["audit", str(f["trace"]), "--out", str(f["root"] / "a"), "--variant", "nope"],
    "design": lambda f: ["design", "--mu", "2"],
    "calibrate": lambda f: ["calibrate", "--pfa", "2"],
    "evaluate": lambda f: ["evaluate", "--runs", "0"],
}

#: One input error per command (a file that is missing or not what it should be): exit 3.
INPUT = {
    "ingest": lambda f: ["ingest", str(f["root"] / "absent.mcap"), "--out", str(f["root"] / "i.parquet")],
    "simulate": lambda f: ["simulate", "no-such-scenario", "--out", str(f["root"] / "s.parquet")],
    "inspect": lambda f: ["inspect", str(f["junk"])],
    "inspect-folder": lambda f: ["inspect", str(f["root"])],
    "replay": lambda f: ["replay", str(f["junk"]), "--out", str(f["root"] / "r.json")],
    "report": lambda f: ["report", str(f["root"] / "absent.json")],
    "audit": lambda f: ["audit", str(f["root"] / "absent"), "--out", str(f["root"] / "a3")],
    "design": lambda f: ["design", "--config", str(f["root"] / "absent.toml")],
    "calibrate": lambda f: ["calibrate", "--gains", str(f["root"] / "absent.json"), "--runs", "5"],
    "evaluate": lambda f: ["evaluate", "--gains", str(f["root"] / "absent.json"), "--runs", "6"],
}


@pytest.mark.parametrize("case", sorted(USAGE))
def test_usage_errors_exit_2(case: str, files: dict[str, Path]) -> None:
    res = runner.invoke(app, USAGE[case](files))
    assert res.exit_code == EXIT_USAGE == 2, (case, res.output)
    assert "Traceback" not in res.output


@pytest.mark.parametrize("case", sorted(INPUT))
def test_input_errors_exit_3(case: str, files: dict[str, Path]) -> None:
    res = runner.invoke(app, INPUT[case](files))
    assert res.exit_code == EXIT_INPUT == 3, (case, res.output)
    assert "Traceback" not in res.output
    assert [ln for ln in res.stderr.splitlines() if ln.startswith("error: ")], res.output


def test_a_folder_given_as_a_trace_is_named_as_a_folder(files: dict[str, Path]) -> None:
    res = runner.invoke(app, ["inspect", str(files["root"])])
    assert res.exit_code == 3 and "is a folder, expected a trace file" in res.stderr


COMMANDS = ("ingest", "simulate", "scenarios", "inspect", "replay", "report", "audit", "design", "calibrate",
            "evaluate")


@pytest.mark.parametrize("command", COMMANDS)
def test_help_has_no_bool_metavar_and_marks_required(command: str) -> None:
    res = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert "<bool>" not in res.output
    if command in ("replay", "simulate", "audit"):
        out_line = next(ln for ln in res.output.splitlines() if "--out " in ln)
        assert "*" in out_line.split("--out")[0]  # typer's required marker
    if command == "ingest":
        out_line = next(ln for ln in res.output.splitlines() if "--out " in ln)
        assert "[required]" in out_line and "--list-platoons" in out_line


def test_root_help_offers_shell_completion() -> None:
    res = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert "--install-completion" in res.output and "--show-completion" in res.output
    assert "<bool>" not in res.output


@pytest.fixture
def terminal(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """stderr behaves as a terminal for the CLI's console."""
    console = importlib.import_module("forensic.cli.app").console_err
    monkeypatch.setattr(console, "_force_terminal", True)
    monkeypatch.setattr(console, "is_interactive", True)
    yield


CALIBRATE = ["calibrate", "--runs", "12", "--duration", "5", "--rate", "20", "--workers", "1", "--chunk", "4",
             "--is-null", "nominal"]


def test_progress_on_a_terminal(terminal: None) -> None:
    res = runner.invoke(app, CALIBRATE)
    assert res.exit_code == 0, res.output
    assert "calibrating on 12 nominal runs" in res.stderr and "12/12" in res.stderr
    assert "calibrating on" not in res.stdout


def test_no_progress_under_json(terminal: None) -> None:
    res = runner.invoke(app, [*CALIBRATE, "--json"])
    assert res.exit_code == 0, res.output
    assert "calibrating" not in res.stderr and "\x1b[" not in res.stderr
    json.loads(res.stdout)


def test_no_progress_when_not_a_terminal() -> None:
    res = runner.invoke(app, CALIBRATE)
    assert res.exit_code == 0 and "calibrating" not in res.stderr


def test_replay_and_ingest_show_their_step(terminal: None, files: dict[str, Path]) -> None:
    res = runner.invoke(app, ["replay", str(files["trace"]), "--out", str(files["root"] / "p.json")])
    assert res.exit_code == 0 and "replaying t.parquet" in res.stderr
    res = runner.invoke(app, ["ingest", str(SAMPLES / "broken" / "corrupt-chunk.mcap"), "--out",
                              str(files["root"] / "cc.parquet")])
    assert res.exit_code == 0 and "ingesting 1 input(s)" in res.stderr


def test_damaged_logs_are_amber_in_the_index(tmp_path: Path) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("corrupt-chunk.mcap", "truncated.mcap"):
        (folder / name).write_bytes((SAMPLES / "broken" / name).read_bytes())
    (folder / "nominal.mcap").write_bytes((SAMPLES / "nominal-highway.mcap").read_bytes())
    out = tmp_path / "out"
    res = runner.invoke(app, ["audit", str(folder), "--out", str(out), "--workers", "1"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "summary.json").read_text())
    rows = {Path(r["source"]).name: r for r in doc["logs"]}
    assert doc["counts"]["damaged"] == 2
    assert (rows["corrupt-chunk.mcap"]["integrity"], rows["corrupt-chunk.mcap"]["readable_percent"],
            rows["corrupt-chunk.mcap"]["messages_lost"]) == ("damaged", 93.9, 15)
    assert rows["truncated.mcap"]["integrity"] == "damaged" and rows["truncated.mcap"]["unread_bytes"] == 47
    assert rows["nominal.mcap"]["integrity"] == "intact"
    index = (out / "index.html").read_text()
    amber = re.findall(r'<tr class="amber">(.*?)</tr>', index)
    assert len(amber) == 2 and all('<span class="amber-status">damaged</span>' in a for a in amber)
    assert "93.9 % read</span>; 2 warning(s), 15 message(s) lost" in index
    assert "2 damaged log(s) were read only in part (amber)" in index
    header = (out / "summary.csv").read_text().splitlines()[0].split(",")
    for col in ("integrity", "readable_percent", "messages_lost", "rows_damaged", "unread_bytes"):
        assert col in header
    # the report of a damaged log opens with its warnings
    report = (out / rows["corrupt-chunk.mcap"]["outputs"]["html"]).read_text()
    assert '<section id="integrity" class="banner">' in report and "15 messages lost" in report
    assert "damaged: 93.9 %" in res.stdout
