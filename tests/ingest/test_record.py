"""Recording (ingest.record, forensic simulate --record) and simulate -> record -> ingest."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability
from typer.testing import CliRunner

from forensic.errors import ConfigError
from forensic.trace import read_trace
from ingest.record import RECORD_FORMATS, record_format_for, record_trace
from ingest.registry import IngestOptions, detect_format, ingest_sources
from tests.ingest._v2x import assert_contract_equal, message_count, paper_trace, tiny_trace, tree

SUFFIX = {"mcap": "log.mcap", "mcap-cdr": "log.mcap", "ros1": "log.bag", "ros2": "log.ros2",
          "ros2-mcap": "log_ros2"}
SNIFFED = {"mcap": "mcap", "mcap-cdr": "mcap", "ros1": "ros1bag", "ros2": "ros2bag", "ros2-mcap": "ros2bag"}
PAPER = ("paper-v2v-replay", "paper-v2i-fdi", "paper-v2x-mixed")


@pytest.mark.parametrize("scenario", PAPER)
@pytest.mark.parametrize("fmt", RECORD_FORMATS)
def test_simulate_record_ingest_gives_the_contract_columns(tmp_path: Path, fmt: str, scenario: str) -> None:
    sim = paper_trace(scenario)
    log = tmp_path / "in" / SUFFIX[fmt]
    summary = record_trace(sim, log, fmt)
    assert sum(summary.messages.values()) == message_count(sim)
    before = tree(log.parent)
    assert detect_format(log) == SNIFFED[fmt]
    got = ingest_sources([log])
    assert_contract_equal(got, sim)
    assert tree(log.parent) == before  # nothing modified, nothing written beside
    assert got.meta["warnings"] == []
    assert got.meta["attacks"] is None
    assert got.meta["platoon"]["vehicle_ids"] == sim.meta["platoon"]["vehicle_ids"]
    assert got.meta["platoon"]["model"] == sim.meta["platoon"]["model"]
    (prov,) = got.meta["provenance"]
    assert prov["rows"] == {"read": message_count(sim), "kept": message_count(sim), "rejected": {}}
    assert prov["producer"] == f"ingest.{SNIFFED[fmt]}" and len(prov["sha256"]) == 64
    assert not got.has_truth()


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_compact_recordings_hold_the_same_messages(tmp_path: Path, fmt: str) -> None:
    sim = paper_trace("paper-v2x-mixed")
    log = tmp_path / SUFFIX[fmt]
    record_trace(sim, log, fmt, compact=True)
    got = ingest_sources([log])
    assert_contract_equal(got, sim)
    assert got.meta["warnings"] == []


def test_compact_mcap_has_no_message_index_but_ingests(tmp_path: Path) -> None:
    full, compact = tmp_path / "full.mcap", tmp_path / "compact.mcap"
    record_trace(tiny_trace(), full)
    record_trace(tiny_trace(), compact, compact=True)
    assert compact.stat().st_size < full.stat().st_size
    integrity = ingest_sources([compact]).meta["provenance"][0]["integrity"]
    assert any("chunk CRCs verified" in line for line in integrity)


def test_the_log_holds_no_truth_and_no_attack_schedule(tmp_path: Path) -> None:
    sim = paper_trace("paper-v2v-replay")
    log = tmp_path / "log.mcap"
    record_trace(sim, log)
    with open(log, "rb") as handle:
        reader = make_reader(handle)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        keys: set[str] = set()
        for _schema, channel, message in reader.iter_messages():
            keys |= set(json.loads(message.data))
            assert channel.message_encoding == "json"
    assert topics == {"/platoon/state", "/platoon/v2v_rx", "/platoon/v2i_rx", "/infrastructure/mode", "/platoon/meta"}
    assert not any("truth" in k for k in keys)
    data = log.read_bytes()
    for secret in (b"truth", b"replay", b"attack", b"paper-v2v"):
        assert secret not in data


def test_meta_topic_is_latched_in_every_format(tmp_path: Path) -> None:
    sim = tiny_trace()
    mcap, bag1, bag2 = tmp_path / "l.mcap", tmp_path / "l.bag", tmp_path / "l.ros2"
    for path in (mcap, bag1, bag2):
        record_trace(sim, path)
    with open(mcap, "rb") as handle:
        channels = make_reader(handle).get_summary().channels.values()
        assert [c.metadata for c in channels if c.topic == "/platoon/meta"] == [{"latched": "true"}]
    with AnyReader([bag1]) as reader:
        (meta,) = [c for c in reader.connections if c.topic == "/platoon/meta"]
        assert meta.ext.latching == 1
    with AnyReader([bag2]) as reader:
        (meta,) = [c for c in reader.connections if c.topic == "/platoon/meta"]
        assert meta.ext.offered_qos_profiles[0].durability == QosDurability.TRANSIENT_LOCAL


@pytest.mark.parametrize(("name", "fmt"), [
    ("a.mcap", "mcap"), ("a.bag", "ros1"), ("a.ros2", "ros2"), ("drive_ros2", "ros2"),
])
def test_format_follows_the_name(name: str, fmt: str) -> None:
    assert record_format_for(Path(name)) == fmt


@pytest.mark.parametrize("name", ["a.db3", "a", "a.ros2x", "ros2"])
def test_unknown_names_are_refused_with_the_rule(name: str) -> None:
    with pytest.raises(ConfigError, match=r"\.mcap.*\.bag.*\.ros2"):
        record_format_for(Path(name))


def test_a_recording_is_never_overwritten(tmp_path: Path) -> None:
    log = tmp_path / "a.mcap"
    log.write_bytes(b"evidence")
    with pytest.raises(ConfigError, match="exists already"):
        record_trace(tiny_trace(), log)
    assert log.read_bytes() == b"evidence"
    with pytest.raises(ConfigError, match="unknown record format"):
        record_trace(tiny_trace(), tmp_path / "b.mcap", "mp4")


def test_cli_simulate_record_then_ingest(tmp_path: Path) -> None:
    from forensic.cli import app

    runner = CliRunner()
    trace_path, log = tmp_path / "sim.parquet", tmp_path / "rec.bag"
    result = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--duration", "25", "--out", str(trace_path),
                                 "--record", str(log)])
    assert result.exit_code == 0, result.output
    got = ingest_sources([log], options=IngestOptions())
    assert_contract_equal(got, read_trace(trace_path))
    again = runner.invoke(app, ["simulate", "paper-v2i-fdi", "--duration", "25", "--out", str(tmp_path / "b.parquet"),
                                "--record", str(log)])
    assert again.exit_code == 3 and "exists already" in again.output
