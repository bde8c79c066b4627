"""Safe output: no control character from a log reaches the terminal, no CSV cell runs as a
formula, every error is one line with exit 3, and `report` checks a trace before reading it."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from forensic.trace import METADATA_KEY, Trace, read_trace, write_trace
from reports.audit_index import neutralise, summary_csv
from reports.terminal import strip_controls
from tests.app.conftest import Inputs, cli

EVIL = "v\x1b[31m\x1b]0;owned\x07\r\x9b2J"


def test_strip_controls() -> None:
    assert strip_controls(EVIL) == "v\\x1b[31m\\x1b]0;owned\\x07\\x0d\\x9b2J"
    assert strip_controls("plain ü text") == "plain ü text"


@pytest.fixture(scope="module")
def evil_trace(inputs: Inputs, tmp_path_factory: pytest.TempPathFactory) -> Path:
    t = read_trace(inputs.trace)
    frame = t.frame.with_columns(
        pl.when(pl.col("vehicle") == 3).then(pl.lit(EVIL)).otherwise(pl.col("vehicle_id")).alias("vehicle_id"))
    return write_trace(Trace(frame, t.meta), tmp_path_factory.mktemp("evil") / "evil.parquet")


@pytest.mark.parametrize("command", ["inspect", "replay", "report", "audit"])
def test_vehicle_ids_with_escape_sequences_never_reach_the_terminal(command: str, evil_trace: Path,
                                                                   tmp_path: Path) -> None:
    findings = tmp_path / "f.json"
    if command == "inspect":
        args = ["inspect", evil_trace]
    elif command == "replay":
        args = ["replay", evil_trace, "--out", findings]
    elif command == "report":
        assert cli("replay", evil_trace, "--out", findings)[0] == 0
        args = ["report", findings]
    else:
        folder = tmp_path / "in"
        folder.mkdir()
        shutil.copy(evil_trace, folder / "e\x1b[2J.parquet")
        args = ["audit", folder, "--out", tmp_path / "out", "--workers", "1"]
    code, stdout, stderr = cli(*args)
    assert code == 0, stderr
    for ch in ("\x1b", "\x07", "\x9b", "\r"):
        assert ch not in stdout and ch not in stderr
    if command == "inspect":
        assert "\\x1b" in stdout  # shown, not acted on


def test_csv_cells_never_run_as_formulas() -> None:
    hostile = ["=cmd|' /C calc'!A0", "+1+1", "-2+3", "@SUM(A1)", "\tx", "\rx", "ok", "a\x1bb"]
    assert [neutralise(c) for c in hostile] == ["'=cmd|' /C calc'!A0", "'+1+1", "'-2+3", "'@SUM(A1)", "'\tx",
                                                "'\rx", "ok", "a b"]
    row = {"name": "=n", "source": "=HYPERLINK(\"http://x\")", "kind": "log", "format": None, "status": "error",
           "attacked": None, "error": "@evil", "outputs": {"html": "+x"}, "verdict": None}
    text = summary_csv({"logs": [row]})
    cells = list(csv.reader(io.StringIO(text)))[1]
    assert all(not c.startswith(("=", "+", "-", "@", "\t", "\r")) for c in cells)
    assert cells[0] == "'=n" and cells[1].startswith("'=HYPERLINK")


def _one_line_error(code: int, stdout: str, stderr: str) -> str:
    assert code == 3, (stdout, stderr)
    assert stderr.count("\n") == 1 and stderr.startswith("error: "), stderr
    assert "Traceback" not in stdout + stderr
    return stderr


def _parquet_with_metadata(path: Path, raw: bytes) -> Path:
    pq.write_table(pa.table({"t_ns": [1]}).replace_schema_metadata({METADATA_KEY: raw}), path)
    return path


@pytest.mark.parametrize("raw", [b"[1, 2]", b'"text"', b"\xff\xfe", b'{"format": 3}', b"{bad json"])
def test_hostile_trace_metadata_is_one_line(raw: bytes, tmp_path: Path) -> None:
    path = _parquet_with_metadata(tmp_path / "t.parquet", raw)
    for args in (["inspect", path], ["replay", path, "--out", tmp_path / "f.json"]):
        err = _one_line_error(*cli(*args))
        assert "t.parquet" in err


@pytest.mark.parametrize("doc", [[1, 2], {"format": "forensic.findings/1"}, "x",
                                 {"format": "forensic.findings/1", "vehicles": 3, "summary": [], "config": 1,
                                  "trace": "t", "inputs": [1, None, {"role": "trace", "path": 5}]}])
def test_hostile_findings_are_one_line_or_a_warning(doc: object, tmp_path: Path) -> None:
    path = tmp_path / "f.json"
    path.write_text(json.dumps(doc))
    code, stdout, stderr = cli("report", path)
    assert "Traceback" not in stdout + stderr
    assert code == 3 and stderr.count("\n") == 1 and stderr.startswith("error: ")


def test_report_checks_the_trace_before_reading_it(inputs: Inputs, tmp_path: Path) -> None:
    folder = tmp_path / "r"
    folder.mkdir()
    for p in (inputs.findings, inputs.findings.with_name("f.residuals.parquet")):
        shutil.copy(p, folder / p.name)
    doc = json.loads((folder / "f.json").read_text())
    trace_rec = next(i for i in doc["inputs"] if i["role"] == "trace")
    size = trace_rec["size_bytes"]

    def report_with_trace(make: str) -> dict:
        target = tmp_path / f"named-{make}.parquet"
        if make == "changed":  # same size, one byte different
            data = bytearray(inputs.trace.read_bytes())
            data[size // 2] ^= 0xFF
            target.write_bytes(bytes(data))
        elif make in ("sparse", "sparse-claimed"):  # a huge sparse file: never hashed
            with open(target, "wb") as handle:
                handle.truncate(50 * 2**30)
            if make == "sparse-claimed":  # the crafted findings claim its size too
                trace_rec["size_bytes"] = 50 * 2**30
        elif make == "fifo":
            os.mkfifo(target)
        trace_rec["path"] = str(target)
        (folder / "f.json").write_text(json.dumps(doc))
        code, stdout, stderr = cli("report", folder / "f.json", "--json", "-")
        assert code == 0, stderr
        return json.loads(stdout)

    for make, expected in (("changed", "not read"), ("sparse", "not the replayed file"),
                           ("sparse-claimed", "larger than"), ("fifo", "not a regular file")):
        incidents = report_with_trace(make)
        trace_src = next(s for s in incidents["sources"] if s["role"] == "trace")
        assert trace_src["status"] in ("mismatch", "rejected"), (make, trace_src)
        assert any(expected in w["message"] for w in incidents["warnings"]), (make, incidents["warnings"])
        assert "no trace" in " ".join(incidents["notes"])


@pytest.mark.parametrize("command", ["inspect", "replay", "report", "replay-gains", "design", "calibrate"])
def test_a_fifo_named_as_any_input_never_blocks(command: str, inputs: Inputs, tmp_path: Path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    args = {"inspect": ["inspect", fifo], "replay": ["replay", fifo, "--out", tmp_path / "f.json"],
            "report": ["report", fifo], "replay-gains": ["replay", inputs.trace, "--gains", fifo, "--out",
                                                         tmp_path / "f.json"],
            "design": ["design", "--config", fifo], "calibrate": ["calibrate", "--gains", fifo]}[command]
    err = _one_line_error(*cli(*args))
    assert "not a regular file" in err
