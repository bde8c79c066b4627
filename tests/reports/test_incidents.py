"""Incident timelines of the paper's scenarios: simulate -> replay -> incidents."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from forensic.events import KINDS
from forensic.provenance import dumps_deterministic
from forensic.trace import read_trace
from reports.incidents import INCIDENTS_FORMAT, build_incidents
from reports.sources import findings_digest, load_bundle
from tests.reports.conftest import write_modified

EVENT_KEYS = {"kind", "title", "category", "level", "vehicle", "t_s", "t_ns", "end_s", "message", "source",
              "evidence"}


def incidents(findings: Path, **kw: object) -> dict:
    return build_incidents(load_bundle(findings, **kw), generated_at="2026-01-01T00:00:00Z")


def events_of(doc: dict, vehicle: int, kind: str | None = None) -> list[dict]:
    v = doc["vehicles"][vehicle]
    assert v["index"] == vehicle
    return [e for e in v["events"] if kind is None or e["kind"] == kind]


def corroborated(doc: dict, kind: str) -> list[int]:
    return [v["index"] for v in doc["vehicles"] if any(e["kind"] == kind for e in v["events"])]


def test_replay_attack_repeats_an_earlier_window(paper_runs: dict[str, Path]) -> None:
    doc = incidents(paper_runs["paper-v2v-replay"])
    assert doc["summary"]["attacked_vehicles"] == [3] and doc["summary"]["v2v"] == [3]
    (rep,) = events_of(doc, 3, "v2v_repeat")
    assert rep["t_s"] == 25.0 and rep["title"] == "V2V messages repeat an earlier window"
    assert rep["evidence"]["lag_s"] == 7.0 and rep["evidence"]["earlier_start_s"] == 18.0
    assert rep["source"]["columns"] == ["v2v_u_rx_mps2"] and rep["source"]["role"] == "trace"
    backs = events_of(doc, 3, "v2v_seq_back")
    assert backs[0]["t_s"] == 25.0 and backs[0]["evidence"]["first_received_s"] == 18.0
    assert "repeats an earlier window" in backs[0]["message"]
    assert corroborated(doc, "v2v_repeat") == [3]
    assert doc["summary"]["corroborated"] == [3]
    assert doc["summary"]["evidence_without_detection"] == []


def test_detection_event_carries_residual_value_threshold_and_onset(paper_runs: dict[str, Path]) -> None:
    doc = incidents(paper_runs["paper-v2v-replay"])
    (det,) = events_of(doc, 3, "v2x_detection")
    v3 = doc["vehicles"][3]
    ev = det["evidence"]
    assert det["t_s"] == v3["detected_s"]
    assert ev["threshold"] == 0.25 and ev["value"] > 0.25 and ev["residual"] == "r_c"
    assert 25.0 <= ev["excursion_began_s"] <= det["t_s"]
    assert ev["since_excursion_began_s"] == pytest.approx(det["t_s"] - ev["excursion_began_s"], abs=1e-6)
    assert det["source"]["role"] == "residuals" and det["source"]["row"] is not None
    # Later excursions are listed too, in time order.
    assert len(events_of(doc, 3, "v2x_excursion")) >= 1
    times = [e["t_ns"] for e in events_of(doc, 3)]
    assert times == sorted(times)


def test_v2i_fdi_mode_received_differs_from_mode_ref(paper_runs: dict[str, Path]) -> None:
    doc = incidents(paper_runs["paper-v2i-fdi"])
    (mis,) = events_of(doc, 8, "mode_rx_mismatch")
    assert mis["t_s"] == 20.0 and mis["end_s"] is None
    assert mis["title"] == "mode received differs from mode_ref"
    assert mis["evidence"]["received_mode"] == 2 and mis["evidence"]["mode_ref"] == 1
    assert mis["source"]["columns"] == ["v2i_mode_rx", "mode_ref"]
    assert corroborated(doc, "mode_rx_mismatch") == [8]
    (iso,) = events_of(doc, 8, "v2i_isolation")
    assert iso["evidence"]["threshold"] == 0.75 and iso["evidence"]["value"] > 0.75
    assert iso["evidence"]["isolator_active_s"] <= iso["t_s"]
    assert doc["summary"]["v2i"] == [8]


def test_dos_messages_stopped(paper_runs: dict[str, Path]) -> None:
    doc = incidents(paper_runs["paper-v2x-mixed"])
    assert corroborated(doc, "v2v_stopped") == [5, 6, 7]
    for i in (5, 6, 7):
        (stop,) = events_of(doc, i, "v2v_stopped")
        assert stop["t_s"] == 25.0 and stop["end_s"] is None and stop["evidence"]["ongoing"]
        assert "V2V messages stopped" in stop["message"]
    assert corroborated(doc, "mode_rx_mismatch") == [6]
    assert doc["summary"]["earliest_evidence_s"] == 25.0


def test_nominal_drive_has_no_corroboration(nominal_run: Path) -> None:
    doc = incidents(nominal_run)
    assert not doc["summary"]["attacked"]
    assert all(v["corroboration"] == [] for v in doc["vehicles"])
    assert doc["summary"]["headline"].startswith("No attack detected")


def test_schema_and_determinism(paper_runs: dict[str, Path]) -> None:
    for findings in paper_runs.values():
        doc = incidents(findings)
        assert doc["format"] == INCIDENTS_FORMAT
        assert [s["status"] for s in doc["sources"]] == ["digest", "verified", "verified"]
        for v in doc["vehicles"]:
            for e in v["events"]:
                assert set(e) == EVENT_KEYS and e["kind"] in KINDS and e["vehicle"] == v["index"]
                assert set(e["source"]) == {"role", "file", "columns", "row", "topic"} and e["source"]["columns"]
        json.loads(dumps_deterministic(doc))
        assert dumps_deterministic(doc) == dumps_deterministic(incidents(findings))


def test_findings_digest_ignores_generated_at(paper_runs: dict[str, Path]) -> None:
    doc = json.loads(paper_runs["paper-v2i-fdi"].read_text())
    other = dict(doc, generated_at="1999-01-01T00:00:00Z")
    assert findings_digest(doc) == findings_digest(other)
    assert findings_digest(doc) != findings_digest(dict(doc, tool_version="9"))


def test_changed_trace_is_a_warning(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    src = paper_runs["paper-v2i-fdi"]
    for p in (src, src.with_name(src.stem + ".residuals.parquet")):
        shutil.copy(p, tmp_path / p.name)
    findings = tmp_path / src.name
    rec = json.loads(findings.read_text())["inputs"][0]
    trace = read_trace(rec["path"])
    changed = write_modified(trace, tmp_path / "changed.parquet",
                             lambda t: type(t)(t.frame, dict(t.meta, warnings=[{"message": "edited"}]), None))
    doc = incidents(findings, trace_override=changed)
    (w,) = doc["warnings"]
    assert w["source"] == "trace" and "differs" in w["message"]
    assert doc["sources"][2]["status"] == "mismatch"
    assert events_of(doc, 8, "mode_rx_mismatch")  # used anyway


def test_missing_trace_and_residuals_degrade(paper_runs: dict[str, Path], tmp_path: Path) -> None:
    findings = tmp_path / "f.json"
    doc = json.loads(paper_runs["paper-v2i-fdi"].read_text())
    doc["inputs"][0]["path"] = str(tmp_path / "gone.parquet")
    findings.write_text(json.dumps(doc))
    out = incidents(findings)
    assert {w["source"] for w in out["warnings"]} == {"trace", "residuals"}
    assert any("no trace" in n for n in out["notes"])
    (det,) = events_of(out, 8, "v2x_detection")
    assert det["evidence"]["value"] is None and det["t_s"] == out["vehicles"][8]["detected_s"]
