"""Topic maps: a log with the user's own topic and field names, and map validation errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from mcap.writer import Writer

from forensic.errors import IngestError
from forensic.trace import Trace
from ingest.record import recorded_messages
from ingest.registry import IngestOptions, ingest_sources
from ingest.v2x_common import convention_topic_map, load_topic_map
from tests.ingest._v2x import assert_contract_equal, paper_trace

USER_MAP = """
[topics]
state = "/cav_{index}/gnss"
v2v_rx = "/v2x/cacc_rx"
v2i_rx = "/v2x/mode_rx"
mode = "/rsu/mode"
meta = ""

[fields.state]
stamp = "header.stamp"
vehicle_id = "name"
pos_m = "odom.s"
speed_mps = "odom.v"
accel_mps2 = "imu.ax"
gap_m = "radar.range"

[fields.v2v_rx]
stamp = "header.stamp"
sender = "src"
receiver = "dst"
seq = "counter"
u_mps2 = "payload.u_des"

[fields.v2i_rx]
stamp = "t"
receiver = "car"
mode = "m"

[fields.mode]
stamp = "@log_time"
mode = "mode_id"
"""


def _ros_time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(t_ns, 10**9)
    return {"sec": sec, "nanosec": nsec}


def _user_message(kind: str, f: dict[str, Any]) -> tuple[str, dict[str, Any]] | None:
    """The same content under the user's own names (no meta topic in this log)."""
    if kind == "state":
        gap = None if f["gap_m"] != f["gap_m"] else f["gap_m"]
        return f"/cav_{f['index']}/gnss", {"header": {"stamp": _ros_time(f["stamp"])}, "name": f["vehicle_id"],
                                            "odom": {"s": f["pos_m"], "v": f["speed_mps"]},
                                            "imu": {"ax": f["accel_mps2"]}, "radar": {"range": gap}}
    if kind == "v2v_rx":
        return "/v2x/cacc_rx", {"header": {"stamp": _ros_time(f["stamp"])}, "src": f["sender"], "dst": f["receiver"],
                                "counter": f["seq"], "payload": {"u_des": f["u_mps2"]}}
    if kind == "v2i_rx":
        return "/v2x/mode_rx", {"t": f["stamp"], "car": f["receiver"], "m": f["mode"]}
    if kind == "mode":
        return "/rsu/mode", {"mode_id": f["mode"]}
    return None


def write_user_log(path: Path, trace: Trace) -> None:
    """An MCAP log of ``trace`` written with other topic and field names, plus noise topics."""
    with open(path, "wb") as handle:
        writer = Writer(handle, chunk_size=64 * 1024)
        writer.start(profile="", library="someone else's recorder")
        schema = writer.register_schema("any", "jsonschema", b'{"type": "object"}')
        noise = writer.register_channel("/diagnostics", "json", schema)
        channels: dict[str, int] = {}
        for kind, fields in recorded_messages(trace):
            hit = _user_message(kind, fields)
            if hit is None:
                continue
            topic, doc = hit
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "json", schema)
            writer.add_message(channels[topic], log_time=fields["stamp"], publish_time=fields["stamp"],
                               data=json.dumps(doc).encode())
            if kind == "mode":
                writer.add_message(noise, log_time=fields["stamp"], publish_time=fields["stamp"], data=b'{"ok": 1}')
        writer.finish()


def test_a_users_log_is_mapped_without_code(tmp_path: Path) -> None:
    sim = paper_trace("paper-v2x-mixed")
    log, tmap = tmp_path / "user.mcap", tmp_path / "map.toml"
    write_user_log(log, sim)
    tmap.write_text(USER_MAP)
    got = ingest_sources([log], options=IngestOptions(topic_map=tmap))
    assert_contract_equal(got, sim)
    assert got.meta["platoon"]["model"] is None
    assert got.vehicle_ids == sim.vehicle_ids
    (prov,) = got.meta["provenance"]
    assert prov["messages_other_topics"] == {"/diagnostics": sim.frame["t_ns"].n_unique()}
    assert prov["topic_map"]["source"] == str(tmap)
    assert prov["options"]["topic_map"] == str(tmap)


def test_without_the_map_the_error_lists_the_logs_topics(tmp_path: Path) -> None:
    log = tmp_path / "user.mcap"
    write_user_log(log, paper_trace("paper-v2x-mixed"))
    with pytest.raises(IngestError) as err:
        ingest_sources([log])
    text = str(err.value)
    assert "no vehicle state kept from topic '/platoon/state'" in text
    assert "/cav_0/gnss" in text and "map them with `topic_map`" in text


def test_a_wrong_field_path_is_malformed_and_named(tmp_path: Path) -> None:
    log, tmap = tmp_path / "user.mcap", tmp_path / "map.toml"
    write_user_log(log, paper_trace("paper-v2x-mixed"))
    tmap.write_text(USER_MAP.replace('speed_mps = "odom.v"', 'speed_mps = "odom.speed"'))
    with pytest.raises(IngestError, match=r"field 'odom\.speed' \(state\.speed_mps\) is missing"):
        ingest_sources([log], options=IngestOptions(topic_map=tmap))


def test_the_convention_map_loads_without_a_file() -> None:
    assert load_topic_map(None) == convention_topic_map()
    assert convention_topic_map().kind_of("/platoon/state") == ("state", None)
    assert convention_topic_map().kind_of("/elsewhere") is None


@pytest.mark.parametrize(("text", "message"), [
    ("[topic]\nstate = '/a'\n", "topic: unknown table"),
    ("[topics]\nstat = '/a'\n", "topics.stat: unknown kind"),
    ("[topics]\nstate = 3\n", "topics.state: expected a topic name string, got 3"),
    ("[topics]\nstate = ''\n", "topics.state: the vehicle state topic is required"),
    ("[topics]\nmode = '/rsu_{index}'\n", "topics.mode: {index} is allowed for state, v2v_rx, v2i_rx only"),
    ("[topics]\nstate = '/a/{index}/{index}'\n", "only one {index} placeholder"),
    ("[fields.state]\nsped_mps = 'v'\n", "fields.state.sped_mps: unknown value"),
    ("[fields.gnss]\nspeed_mps = 'v'\n", "fields.gnss: unknown kind"),
    ("[fields.state]\nspeed_mps = 1.5\n", "fields.state.speed_mps: expected a field path string, got 1.5"),
    ("[fields.state]\nspeed_mps = ''\n", "fields.state.speed_mps: this value is required"),
    ("[fields.state]\nspeed_mps = 'odom..v'\n", "fields.state.speed_mps: 'odom..v' is not a dotted field path"),
    ("[fields.state]\nspeed_mps = '@log_time'\n", "fields.state.speed_mps: @log_time is allowed for stamp only"),
    ("[fields.state]\nvehicle = '@topic'\n", "fields.state.vehicle: @topic needs a topics.state pattern"),
    ("fields = 3\n", "fields: expected tables"),
    ("this is = not toml [\n", "not a readable TOML file"),
])
def test_map_errors_name_the_file_and_the_entry(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "map.toml"
    path.write_text(text)
    with pytest.raises(IngestError) as err:
        load_topic_map(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_a_missing_map_file_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(IngestError, match="no such file"):
        load_topic_map(tmp_path / "absent.toml")
