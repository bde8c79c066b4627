"""Sent-versus-received events reach the terminal, JSON and HTML reports, citing both logs."""

from __future__ import annotations

import io
import json
from pathlib import Path

from rich.console import Console

from forensic.findings import write_findings
from forensic.observer import BankConfig
from forensic.provenance import dumps_deterministic
from forensic.replay import model_of, replay
from forensic.trace import read_trace, write_trace
from ingest.registry import IngestOptions, ingest_sources
from reports.html import render_report
from reports.incidents import build_incidents
from reports.sources import load_bundle
from reports.terminal import print_report
from tests.ingest._v2x_real import V2X


def test_events_in_terminal_json_and_html(tmp_path: Path) -> None:
    trace = read_trace(write_trace(ingest_sources([V2X / "carma-ros1-accel-fdi"], "carma", IngestOptions()),
                                   tmp_path / "t.parquet"))
    result = replay(trace, BankConfig(model=model_of(trace)))
    write_findings(result, trace, trace.path, tmp_path / "f.json")
    bundle = load_bundle(tmp_path / "f.json")
    doc = build_incidents(bundle, generated_at="2026-01-01T00:00:00Z")
    events = [e for v in doc["vehicles"] for e in v["events"] if e["kind"] == "v2v_content_differs"]
    assert len(events) == 1 and events[0]["vehicle"] == 2
    ev = events[0]
    assert ev["evidence"]["received_at"].startswith(str(V2X / "carma-ros1-accel-fdi" / "USDOT-49107.bag"))
    assert ev["evidence"]["sent_at"].startswith(str(V2X / "carma-ros1-accel-fdi" / "USDOT-49101.bag"))
    assert "v2v_content_differs" in next(v for v in doc["vehicles"] if v["index"] == 2)["corroboration"]
    text = json.loads(dumps_deterministic(doc))
    assert any(e["kind"] == "v2v_content_differs" for v in text["vehicles"] for e in v["events"])
    out = io.StringIO()
    print_report(doc, Console(file=out, width=400))
    assert "V2V message received with other content than sent" in out.getvalue()
    assert "USDOT-49101.bag" in out.getvalue() and "USDOT-49107.bag" in out.getvalue()
    html = render_report(bundle, doc)
    assert "V2V message received with other content than sent" in html and "USDOT-49101.bag" in html
