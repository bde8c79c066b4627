"""Ingester ``etsi-cam``: ETSI ITS CAMs as decoded by ``etsi_its_messages``, one log per vehicle.

Inputs: ROS 1 bags or ROS 2 bag folders, or the JSON form of the V2AIX data set (one JSON
object mapping each topic to ``[{"recording_timestamp_nsec": int, "message": {...}}]``).

Topics (docs/ingest.md, "ETSI CAM"): CAMs the vehicle sent are the input of the
``etsi_its_conversion`` node (``.../cam/in``: ROS -> UDP); CAMs it received are the node's
output (``.../cam/out``) or V2AIX's ``/v2x/cam``. The vehicle's own state (speed,
longitudinal acceleration, position) comes from its own sent CAMs, so a vehicle log without
sent CAMs has no state. Fields are looked up by name (``etsi_its_cam_msgs/msg/CAM``: speed
0.01 m/s, 16383 unavailable; longitudinal acceleration 0.1 m/s^2, 161 unavailable; position
1e-7 deg, 900000001 / 1800000001 unavailable); CAM TS v2's ``AccelerationComponent`` is read
too. A CAM has no sequence number: its identity is (station id, generation_delta_time).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from forensic.trace import Trace
from ingest import units
from ingest.carma import _bag_topics, expand
from ingest.registry import Ingester, IngestOptions, read_head, register
from ingest.rosbag_log import ROS1_MAGIC, read_bag
from ingest.v2x_common import WarningLog
from ingest.v2x_vehicle import (
    MISSING,
    FieldError,
    Handler,
    RawCollector,
    V2VRecord,
    as_int,
    folder_holds_a_log,
    get,
    need,
)

#: Topic suffixes: sent CAMs, received CAMs.
SENT_SUFFIXES = ("/cam/in", "/v2x/cam_tx")
RECEIVED_SUFFIXES = ("/cam/out", "/v2x/cam")
_HF = "cam.cam_parameters.high_frequency_container"
_BV = f"{_HF}.basic_vehicle_container_high_frequency"


def _raw(obj: Any, *paths: str) -> int | None:
    value = get(obj, *paths)
    if value is MISSING:
        return None
    return as_int(value, paths[0])


def parse_cam(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int, direction: str) -> V2VRecord:
    """An ``etsi_its_cam_msgs/CAM`` (object or dict) -> a V2V record; sentinels become None.

    Raises:
        FieldError: the station id, generation_delta_time or the vehicle container is missing.
    """
    station = as_int(need(msg, "header.station_id.value", "header.station_id"), "header.station_id")
    gdt = as_int(need(msg, "cam.generation_delta_time.value", "cam.generation_delta_time"),
                 "cam.generation_delta_time")
    choice = get(msg, f"{_HF}.choice")
    if choice is not MISSING and as_int(choice, "high_frequency_container.choice") != 0:
        raise FieldError("high_frequency_container is not a basic vehicle container (an RSU CAM)")
    need(msg, _BV)
    speed = units.cam_speed_mps(_raw(msg, f"{_BV}.speed.speed_value.value", f"{_BV}.speed.speed_value"))
    accel = units.cam_accel_mps2(_raw(
        msg, f"{_BV}.longitudinal_acceleration.longitudinal_acceleration_value.value",
        f"{_BV}.longitudinal_acceleration.value.value", f"{_BV}.longitudinal_acceleration.value"))
    lat = units.cam_lat_deg(_raw(msg, "cam.cam_parameters.basic_container.reference_position.latitude.value"))
    lon = units.cam_lon_deg(_raw(msg, "cam.cam_parameters.basic_container.reference_position.longitude.value"))
    for name, value in (("cam.speed", speed), ("cam.longitudinal_acceleration", accel), ("cam.latitude", lat),
                        ("cam.longitude", lon)):
        if value is None:
            col.unavailable(topic, n, t_ns, name)
    sid = str(station)
    return V2VRecord("cam", direction, t_ns, topic, n, sid, ("cam", sid, gdt), speed_mps=speed, accel_mps2=accel,
                     lat_deg=lat, lon_deg=lon, sender_time_ms=gdt)


def _handler(direction: str) -> Handler:
    def handle(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int) -> None:
        rec = parse_cam(col, topic, n, msg, t_ns, direction)
        log = col.log
        col.keep()
        if direction == "received":
            log.received.append(rec)
            return
        log.static_ids[rec.sender] += 1
        log.sent.append(rec)
        if rec.speed_mps is not None:
            log.speed.topic = topic
            log.speed.add(t_ns, rec.speed_mps)
        if rec.accel_mps2 is not None:
            log.accel.add(t_ns, rec.accel_mps2)
        if rec.lat_deg is not None and rec.lon_deg is not None:
            log.lat.add(t_ns, rec.lat_deg)
            log.lon.add(t_ns, rec.lon_deg)
    return handle


_SENT, _RECEIVED = _handler("sent"), _handler("received")


def classify(topic: str) -> Handler | None:
    """The handler of a CAM topic (sent or received), or None."""
    if topic.endswith(SENT_SUFFIXES):
        return _SENT
    if topic.endswith(RECEIVED_SUFFIXES):
        return _RECEIVED
    return None


def _is_json(head: bytes) -> bool:
    text = head.lstrip()[:4096].decode("utf-8", errors="replace")
    return text.startswith("{") and "recording_timestamp_nsec" in text


def read_cam_json(path: Path, col: RawCollector) -> None:
    """Read the V2AIX JSON form: ``{topic: [{"recording_timestamp_nsec", "message"}]}``.

    Raises:
        IngestError: not JSON, or not that layout (names the file and the place).
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise IngestError(f"{path}: not a readable JSON document ({err})") from None
    if not isinstance(data, dict):
        raise IngestError(f"{path}: expected a JSON object of topic -> records")
    col.integrity(0, "json: the format carries no checksums")
    for topic in sorted(data):
        records = data[topic]
        if col.kind_of(topic) is None:
            col.other(0, topic, len(records) if isinstance(records, list) else 1)
            continue
        if not isinstance(records, list):
            raise IngestError(f"{path}: topic {topic}: expected a list of records")
        for i, item in enumerate(records):
            stamp = item.get("recording_timestamp_nsec") if isinstance(item, dict) else None
            if not isinstance(stamp, int) or isinstance(stamp, bool) or "message" not in item:
                col.log.file.read += 1
                col._counts[topic] += 1
                col.reject(topic, i, 0, "malformed", "record lacks an integer recording_timestamp_nsec or a message; "
                           "rejected")
                continue
            col.add(0, topic, item["message"], stamp, f"record {i}")


def is_cam_log(path: Path, head: bytes = b"") -> bool:
    """A ROS bag or V2AIX JSON file holding CAM topics of etsi_its_messages."""
    if path.is_file() and _is_json(head):
        return True
    if (path.is_file() and head.startswith(ROS1_MAGIC)) or (path.is_dir() and (path / "metadata.yaml").is_file()):
        names = _bag_topics(path)
        return any(re.search(r"etsi_its_cam(_ts)?_msgs", t) for t in names) and any(
            t.endswith(SENT_SUFFIXES + RECEIVED_SUFFIXES) for t in names)
    return False


def _accept(path: Path) -> bool:
    return is_cam_log(path, read_head(path) if path.is_file() else b"")


class EtsiCamIngester(Ingester):
    """ETSI CAM logs of etsi_its_messages (ROS 1/2 bags, V2AIX JSON), one per vehicle."""

    name = "etsi-cam"
    description = "ETSI ITS CAMs of etsi_its_messages (ROS 1/2 bag or V2AIX JSON), one log per vehicle"
    refines = ("ros1bag", "ros2bag")
    per_vehicle = True

    def sniff(self, path: Path, head: bytes) -> bool:
        in_folder = folder_holds_a_log(path, _accept)
        return is_cam_log(path, head) if in_folder is None else in_folder

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read per-vehicle CAM logs into one trace.

        Raises:
            IngestError: naming the file and the place.
        """
        from ingest.v2x_platoon import build_platoon_trace

        warnings = WarningLog()
        logs = []
        for p in expand(paths, _accept):
            if not p.exists():
                raise IngestError(f"{p}: no such file or folder")
            col = RawCollector(classify, "ingest.etsi_cam", p, warnings, options.strict, options.name("strict"))
            if p.is_file() and _is_json(read_head(p)):
                read_cam_json(p, col)
            else:
                read_bag(p, p.is_file(), col, options.msg_dir)
            if not col.log.speed.t_ns:
                raise IngestError(f"{p}: no own CAM with a speed on a sent-CAM topic ({', '.join(SENT_SUFFIXES)}): "
                                  "the vehicle's own state is unknown")
            logs.append(col.log)
        return build_platoon_trace(self.name, logs, warnings, options, list(paths))


register(EtsiCamIngester())

__all__ = ["EtsiCamIngester", "classify", "parse_cam", "read_cam_json"]
