"""The MCAP export: JSON channels Foxglove reads, and a foxglove.Log channel of the incidents."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.reader import make_reader

from reports.incidents import build_incidents
from reports.mcap_export import export_mcap
from reports.sources import load_bundle


def test_export_reads_back(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    bundle = load_bundle(paper_runs["paper-v2i-fdi"])
    doc = build_incidents(bundle)
    out = export_mcap(bundle, doc, tmp_path / "inv.mcap")
    with open(out, "rb") as handle:
        reader = make_reader(handle, validate_crcs=True)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = summary.schemas
        logs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/forensic/incidents"])]
        res = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/forensic/residuals/vehicle_08"])]
        flags = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/forensic/flags/vehicle_08"])]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    log_ch = channels["/forensic/incidents"]
    assert schemas[log_ch.schema_id].name == "foxglove.Log"
    assert schemas[log_ch.schema_id].encoding == "jsonschema" and log_ch.message_encoding == "json"
    assert json.loads(schemas[log_ch.schema_id].data)["type"] == "object"
    assert sum(t.startswith("/forensic/residuals/") for t in channels) == 11
    assert sum(t.startswith("/forensic/flags/") for t in channels) == 11
    n_events = len(doc["platoon"]["events"]) + sum(len(v["events"]) for v in doc["vehicles"])
    assert len(logs) == n_events > 0
    first = logs[0]
    assert set(first) == {"timestamp", "level", "message", "name", "file", "line"}
    assert set(first["timestamp"]) == {"sec", "nsec"} and 0 <= first["level"] <= 5
    mis = [m for m in logs if m["message"].startswith("[mode_rx_mismatch]")]
    assert mis and mis[0]["name"].startswith("vehicle 8") and mis[0]["timestamp"]["sec"] == 20
    assert len(res) == len(flags) == 601
    assert res[0]["J_DS"] == 0.25 and set(res[0]["timestamp"]) == {"sec", "nsec"}
    assert not flags[0]["v2x_detected"] and flags[-1]["v2x_detected"] and flags[-1]["v2i_isolated"]
    assert meta["forensic.incidents"]["attacked"] == "true"
