"""Sent-versus-received evidence on the attacked samples, the payload in replay, version-1 traces."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from forensic.findings import build_findings
from forensic.observer import BankConfig
from forensic.replay import feedforward_mps2, model_of, replay, trace_to_inputs
from forensic.sent_received import sent_received_events
from forensic.trace import Trace, payload_of, read_trace, write_trace
from ingest.registry import IngestOptions, ingest_sources
from tests.ingest._v2x_real import V2X, gen


@lru_cache(maxsize=8)
def sample(name: str) -> Trace:
    return ingest_sources([V2X / name], "auto", IngestOptions())


def _rules(name: str) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for vehicle, events in sent_received_events(sample(name)).items():
        for ev in events:
            out.setdefault(ev["rule"], []).append({**ev, "vehicle": vehicle})
    return out


@pytest.mark.parametrize(("name", "expected"), [
    ("carma-ros1-accel-fdi", {"v2v_content_differs", "v2v_claim_contradicts"}),
    ("carma-ros2-cmdspeed-fdi", {"v2v_content_differs"}),
    ("etsi-cam-replay", {"v2v_replayed", "v2v_claim_contradicts"}),
    ("j2735-json-inject", {"v2v_not_sent", "v2v_claim_contradicts"}),
])
def test_evidence_names_the_manipulated_messages(name: str, expected: set[str]) -> None:
    rules = _rules(name)
    assert set(rules) == expected
    for events in rules.values():
        assert [e["vehicle"] for e in events] == [2]  # only the attacked link, nothing on the nominal one
        ev = events[0]
        start = (ev["t_ns"] - sample(name).t0_ns) / 1e9
        assert 9.9 <= start <= 10.1 and ev["count"] >= 99
        folder = str(V2X / name)
        assert ev["received"].startswith(folder) and "log time" in ev["received"]
    first = rules[sorted(expected)[0]][0]
    if first["rule"] in ("v2v_content_differs", "v2v_replayed"):
        assert first["sent"] is not None and first["sent"].startswith(str(V2X / name))
        assert first["sent"] in first["message"] and first["received"] in first["message"]


def test_content_difference_is_the_injected_offset() -> None:
    ev = _rules("carma-ros1-accel-fdi")["v2v_content_differs"][0]["evidence"]
    assert ev["received_value"] - ev["sent_value"] == pytest.approx(1.5, abs=0.011)
    cmd = _rules("carma-ros2-cmdspeed-fdi")["v2v_content_differs"][0]["evidence"]
    assert cmd["received_value"] - cmd["sent_value"] == pytest.approx(2.0, abs=1e-3)


def test_replay_age_is_the_window() -> None:
    ev = _rules("etsi-cam-replay")["v2v_replayed"][0]["evidence"]
    assert ev["age_s"] == pytest.approx(5.0, abs=0.05)


def test_single_log_traces_have_no_sent_copies(tmp_path: Path) -> None:
    one = ingest_sources([V2X / "carma-ros1-accel-fdi" / "USDOT-49096.bag"], "carma", IngestOptions())
    assert one.n_vehicles == 1 and sent_received_events(one) == {}


@pytest.mark.parametrize("name", sorted(gen.DRIVES))
def test_replay_flags_the_attacked_vehicle_only(name: str, tmp_path: Path) -> None:
    trace = read_trace(write_trace(sample(name), tmp_path / "t.parquet"))
    result = replay(trace, BankConfig(model=model_of(trace)))
    doc = build_findings(result, trace, trace.path, None)
    assert doc["summary"]["v2x_detected"] == [2]
    assert doc["summary"]["v2i_isolated"] == []
    assert doc["summary"]["first_detection_s"] > 10.0
    kind = gen.DRIVES[name][0]
    notes = [w for w in doc["warnings"] if w.get("code") == "v2v_payload"]
    assert len(notes) == 1 and kind in notes[0]["message"] and "feed-forward" in notes[0]["message"]


def test_feedforward_of_each_payload() -> None:
    rows = pl.DataFrame({"v2v_u_rx_mps2": [0.5, None], "v2v_accel_rx_mps2": [1.0, None],
                         "v2v_cmd_speed_rx_mps": [21.0, 20.0], "v2v_speed_rx_mps": [20.0, None]})
    assert feedforward_mps2(rows, "control")[0] == 0.5
    assert feedforward_mps2(rows, "acceleration")[0] == 1.0 and np.isnan(feedforward_mps2(rows, "acceleration")[1])
    ff = feedforward_mps2(rows, "speed_command")
    assert ff[0] == pytest.approx(1.0) and np.isnan(ff[1])


def test_speed_command_payload_feeds_the_bank() -> None:
    trace = sample("carma-ros2-cmdspeed-fdi")
    t_ns, inputs = trace_to_inputs(trace, 0.5)
    d = gen.drive("carma-ros2-cmdspeed-fdi")
    # each row's message at the grid point nearest its stamp (a regular grid: the clocks are aligned to < 1 ms)
    got = inputs.u_rx_mps2[0, :, 1]
    assert t_ns.size == 201 and np.isfinite(got).sum() == 201
    assert np.abs(got - d.rx_value[:, 0]).max() < 1e-4


def test_version_1_trace_is_read_as_control_payload(tmp_path: Path) -> None:
    """A version-1 trace (no v2v_payload) is readable and its V2V column is the control."""
    from forensic.profiles import builtin_profile
    from forensic.scenarios import get_scenario
    from forensic.simulator import simulate

    sc = get_scenario("paper-v2v-replay").with_options(duration_s=30.0)
    sim = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    meta = dict(sim.meta, version=1)
    meta.pop("v2v_payload", None)
    path = tmp_path / "v1.parquet"
    sim.frame.write_parquet(path, metadata={"forensic.trace": json.dumps(meta)})
    back = read_trace(path)
    assert back.meta["version"] == 1 and payload_of(back.meta)["kind"] == "control"
    result = replay(back, BankConfig(model=model_of(back)))
    assert build_findings(result, back, path, None)["summary"]["v2x_detected"] == [3]
    assert json.loads(pq.read_metadata(path).metadata[b"forensic.trace"])["version"] == 1
