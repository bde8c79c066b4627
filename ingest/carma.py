"""Ingester ``carma``: USDOT CARMA Platform bags, one per vehicle (ROS 1 ``.bag`` or ROS 2 folders).

What is read (topics and fields as CARMA records them; docs/ingest.md, "CARMA"):

- own state: ``/hardware_interface/vehicle/twist`` (``twist.linear.x``, m/s),
  ``/hardware_interface/velocity_accel_cov`` (``accleration`` as CARMA spells it, m/s^2),
  ``/guidance/route_state`` (``down_track``, m; each change of ``speed_limit``, m/s, is a
  regime record for ``--mode-map`` source ``speed_limit``);
- BSMs sent (``/message/bsm_outbound`` SI, ``/message/outgoing_j2735_bsm`` raw) and
  received (``/message/incoming_bsm`` SI, ``/message/incoming_j2735_bsm`` raw). SI values
  count only with their presence bit set (the converter writes 0 and clears the bit for an
  unavailable value); raw values are scaled and their sentinels become null;
- MobilityOperation sent and received (``/message/{outgoing,incoming}_mobility_operation``):
  ``STATUS|...`` and ``INFO|...`` strategy parameters of both platooning generations
  (CARMA 3.x ``platooning_strategic`` with ``DTD``, 4.x ``platooning_strategic_IHP`` without);
  the header is ``header`` (ROS 1 up to 3.x) or ``m_header`` (4.x);
- TrafficControlMessage geofences (``/message/incoming_geofence_control``): max/min speed,
  minimum (platoon) headway, maximum platoon size, for ``--mode-map``.

Field names of every generation are accepted (``accelSet``/``accel_set``,
``header``/``m_header``, package ``j2735_msgs``/``j2735_v2x_msgs``/``cav_msgs``/
``carma_v2x_msgs``): fields are looked up by name, and the message definitions come from
the bag (ROS 1 connection headers, ROS 2 MCAP schemas), else from ``--msg-dir``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from forensic.trace import Trace
from ingest import units
from ingest.registry import Ingester, IngestOptions, register
from ingest.rosbag_log import ROS1_MAGIC, read_bag
from ingest.v2x_common import WarningLog
from ingest.v2x_vehicle import (
    MISSING,
    FieldError,
    Handler,
    LimitRecord,
    RawCollector,
    V2VRecord,
    VehicleLog,
    as_float,
    as_int,
    folder_holds_a_log,
    get,
    id_hex,
    need,
)

#: Topic suffixes of each kind (a vehicle namespace in front is accepted).
TOPICS: dict[str, str] = {
    "twist": "/hardware_interface/vehicle/twist",
    "accel": "/hardware_interface/velocity_accel_cov",
    "route": "/guidance/route_state",
    "bsm_tx_si": "/message/bsm_outbound",
    "bsm_tx_raw": "/message/outgoing_j2735_bsm",
    "bsm_rx_si": "/message/incoming_bsm",
    "bsm_rx_raw": "/message/incoming_j2735_bsm",
    "mob_tx": "/message/outgoing_mobility_operation",
    "mob_rx": "/message/incoming_mobility_operation",
    "tcm_rx": "/message/incoming_geofence_control",
}

#: BSMCoreData presence bits (SI representation).
SEC_MARK_BIT, LATITUDE_BIT, LONGITUDE_BIT, SPEED_BIT = 1, 2, 4, 16
#: AccelerationSet4Way presence bit (SI): longitudinal and lateral.
ACCELERATION_BIT = 1
#: TrafficControlDetail choices read (and the field holding the value).
TCM_CHOICES: dict[int, str] = {11: "minspeed", 12: "maxspeed", 13: "minhdwy", 20: "maxplatoonsize",
                               21: "minplatoonhdwy"}

_PARAM = re.compile(r"^(STATUS|INFO)\|(.*)$", re.S)


def _series(kind: str) -> Handler:
    def handle(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int) -> None:
        log = col.log
        if kind == "twist":
            value = as_float(need(msg, "twist.linear.x"), "twist.linear.x")
            series = log.speed
        elif kind == "accel":
            value = as_float(need(msg, "accleration", "acceleration"), "accleration")
            series = log.accel
        else:
            value = as_float(need(msg, "down_track"), "down_track")
            series = log.pos
            limit = get(msg, "speed_limit")
            if limit is not MISSING:
                limit_mps = as_float(limit, "speed_limit")
                last = [lim for lim in log.limits if lim.source == "speed_limit"]
                if limit_mps == limit_mps and (not last or last[-1].value != limit_mps):
                    log.limits.append(LimitRecord(t_ns, "speed_limit", limit_mps, topic, n))
        if value != value:  # NaN
            col.reject(topic, n, t_ns, "nan", f"{kind} value is NaN; message rejected")
            return
        series.topic = topic
        series.add(t_ns, value)
        col.keep()
    return handle


def _bit(obj: Any, mask: int, what: str) -> bool:
    pv = get(obj, "presence_vector")
    if pv is MISSING:
        raise FieldError(f"{what}.presence_vector is missing (SI BSM)")
    return bool(as_int(pv, f"{what}.presence_vector") & mask)


def parse_bsm(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int, direction: str) -> V2VRecord:
    """A CARMA BSM (raw J2735 integers or SI floats with presence bits) -> a V2V record.

    Raises:
        FieldError: a field is missing or of the wrong type.
    """
    core = need(msg, "core_data")
    accel_set = need(core, "accel_set", "accelSet")
    raw_speed = need(core, "speed")
    raw = not isinstance(raw_speed, float) and not (hasattr(raw_speed, "dtype") and raw_speed.dtype.kind == "f")
    col.log.representations[topic] = "raw J2735 integers" if raw else "SI floats with presence bits"
    bsm_id = id_hex(need(core, "id"))
    count = as_int(need(core, "msg_count"), "core_data.msg_count")
    if not 0 <= count <= 127:
        raise FieldError(f"core_data.msg_count: expected 0..127, got {count}")
    sec_raw = as_int(need(core, "sec_mark"), "core_data.sec_mark")
    if raw:
        speed = units.j2735_speed_mps(as_int(raw_speed, "core_data.speed"))
        accel = units.j2735_accel_mps2(as_int(need(accel_set, "longitudinal"), "accel_set.longitudinal"))
        lat = units.j2735_lat_deg(as_int(need(core, "latitude"), "core_data.latitude"))
        lon = units.j2735_lon_deg(as_int(need(core, "longitude"), "core_data.longitude"))
        sec = units.j2735_secmark_ms(sec_raw)
    else:
        speed = as_float(raw_speed, "core_data.speed") if _bit(core, SPEED_BIT, "core_data") else None
        accel = (as_float(need(accel_set, "longitudinal"), "accel_set.longitudinal")
                 if _bit(accel_set, ACCELERATION_BIT, "accel_set") else None)
        lat = as_float(need(core, "latitude"), "core_data.latitude") if _bit(core, LATITUDE_BIT, "core_data") else None
        lon = as_float(need(core, "longitude"), "core_data.longitude") if _bit(core, LONGITUDE_BIT, "core_data") else None
        sec = sec_raw if _bit(core, SEC_MARK_BIT, "core_data") else None
    for name, value in (("bsm.speed", speed), ("bsm.accel_set.longitudinal", accel), ("bsm.sec_mark", sec)):
        if value is None:
            col.unavailable(topic, n, t_ns, name)
    return V2VRecord("bsm", direction, t_ns, topic, n, bsm_id, ("bsm", bsm_id, count, sec), seq=count,
                     speed_mps=speed, accel_mps2=accel, lat_deg=lat, lon_deg=lon, sender_time_ms=sec, bsm_id=bsm_id)


def _bsm(direction: str) -> Handler:
    def handle(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int) -> None:
        rec = parse_bsm(col, topic, n, msg, t_ns, direction)
        if direction == "sent":
            col.log.own_bsm_ids[rec.sender] += 1
            col.log.sent.append(rec)
        else:
            col.log.received.append(rec)
        col.keep()
    return handle


def parse_strategy_params(text: str) -> tuple[str, dict[str, str]] | None:
    """``STATUS|CMDSPEED:1.5,SPEED:2,...`` -> ``("STATUS", {"CMDSPEED": "1.5", ...})``; None if not STATUS/INFO.

    Raises:
        FieldError: a STATUS/INFO string whose items are not ``KEY:VALUE``.
    """
    m = _PARAM.match(text.strip())
    if m is None:
        return None
    items: dict[str, str] = {}
    for item in m.group(2).split(","):
        key, sep, value = item.partition(":")
        if not sep or not key.strip():
            raise FieldError(f"strategy_params: {m.group(1)} item {item[:30]!r} is not KEY:VALUE")
        items[key.strip().upper()] = value.strip()
    return m.group(1), items


def _number(items: dict[str, str], key: str, what: str) -> float | None:
    if key not in items:
        return None
    try:
        value = float(items[key])
    except ValueError:
        raise FieldError(f"strategy_params {what} {key}: not a number ({items[key][:20]!r})") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise FieldError(f"strategy_params {what} {key}: not a finite number ({items[key][:20]!r})")
    return value


def parse_mobility(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int, direction: str) -> V2VRecord | None:
    """A MobilityOperation -> a V2V record for ``STATUS``/``INFO`` of ``Carma/Platooning``, else None.

    Raises:
        FieldError: a field is missing, or the parameters do not parse.
    """
    sender = need(msg, "m_header.sender_id", "header.sender_id")
    stamp = as_int(need(msg, "m_header.timestamp", "header.timestamp"), "m_header.timestamp")
    bsm_id = get(msg, "m_header.sender_bsm_id", "header.sender_bsm_id")
    params = need(msg, "strategy_params")
    if not isinstance(sender, str) or not isinstance(params, str):
        raise FieldError("sender_id and strategy_params must be strings")
    parsed = parse_strategy_params(params)
    if parsed is None:
        return None
    what, items = parsed
    kind = what.lower()
    speed = _number(items, "SPEED", what)
    cmd = _number(items, "CMDSPEED", what)
    dtd = _number(items, "DTD", what)
    if kind == "status" and (cmd is None or speed is None):
        raise FieldError("strategy_params STATUS lacks CMDSPEED or SPEED")
    return V2VRecord(kind, direction, t_ns, topic, n, sender, (kind, sender, stamp), speed_mps=speed,
                     cmd_speed_mps=cmd, dtd_m=dtd, sender_time_ms=stamp,
                     bsm_id=bsm_id.lower() if isinstance(bsm_id, str) and bsm_id else None)


def _mobility(direction: str) -> Handler:
    def handle(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int) -> None:
        rec = parse_mobility(col, topic, n, msg, t_ns, direction)
        col.keep()
        if rec is None:
            return
        if direction == "sent":
            col.log.static_ids[rec.sender] += 1
            col.log.sent.append(rec)
        else:
            col.log.received.append(rec)
    return handle


def _tcm(col: RawCollector, topic: str, n: int, msg: Any, t_ns: int) -> None:
    detail = need(msg, "tcm_v01.params.detail")
    choice = as_int(need(detail, "choice"), "tcm_v01.params.detail.choice")
    exists = get(msg, "tcm_v01.params_exists")
    name = TCM_CHOICES.get(choice)
    col.keep()
    if name is None or exists is False:
        return
    value = as_float(need(detail, name), f"detail.{name}")
    col.log.limits.append(LimitRecord(t_ns, name, value, topic, n))


_HANDLERS: dict[str, Handler] = {
    "twist": _series("twist"), "accel": _series("accel"), "route": _series("route"),
    "bsm_tx_si": _bsm("sent"), "bsm_tx_raw": _bsm("sent"), "bsm_rx_si": _bsm("received"),
    "bsm_rx_raw": _bsm("received"), "mob_tx": _mobility("sent"), "mob_rx": _mobility("received"),
    "tcm_rx": _tcm,
}


def classify(topic: str) -> Handler | None:
    """The handler of a CARMA topic (matched on its suffix), or None."""
    for kind, suffix in TOPICS.items():
        if topic == suffix or topic.endswith(suffix):
            return _HANDLERS[kind]
    return None


def prefer_raw(log: VehicleLog, col: RawCollector) -> None:
    """Where a bag holds the same BSMs raw and SI, keep the raw ones (they keep the sentinels).

    The SI copies are counted ``duplicate`` with one warning per topic.
    """
    for direction, records in (("sent", log.sent), ("received", log.received)):
        raw_topics = {r.topic for r in records if r.kind == "bsm" and "j2735" in r.topic}
        if not raw_topics:
            continue
        raw_keys = {r.key for r in records if r.topic in raw_topics}
        kept = []
        for r in records:
            if r.kind == "bsm" and r.topic not in raw_topics and r.key in raw_keys:
                log.kept -= 1
                col.reject(r.topic, r.index, r.t_ns, "duplicate",
                           f"{direction} BSM also recorded raw on {sorted(raw_topics)[0]}; the raw copy is used",
                           code="duplicate_representation")
                continue
            kept.append(r)
        records[:] = kept


def read_carma_bag(path: Path, warnings: WarningLog, options: IngestOptions) -> VehicleLog:
    """Read one CARMA bag (ROS 1 file or ROS 2 folder) into a vehicle log.

    Raises:
        IngestError: the bag is damaged or a type is known nowhere (names it).
    """
    ros1 = path.is_file()
    col = RawCollector(classify, "ingest.carma", path, warnings, options.strict, options.name("strict"))
    read_bag(path, ros1, col, options.msg_dir)
    prefer_raw(col.log, col)
    if not col.log.speed.t_ns:
        raise IngestError(f"{path}: no own speed on {TOPICS['twist']}: not a CARMA vehicle bag, or the topic "
                          "was excluded from the recording")
    return col.log


def _bag_topics(path: Path) -> set[str]:
    """Topic names and types of a bag without reading messages (empty if it cannot be opened)."""
    try:
        if path.is_dir():
            text = (path / "metadata.yaml").read_text(encoding="utf-8", errors="replace")
            return set(re.findall(r"name:\s*(\S+)", text)) | set(re.findall(r"type:\s*(\S+)", text))
        from rosbags.rosbag1 import Reader

        with Reader(path) as reader:
            return {c.topic for c in reader.connections} | {c.msgtype for c in reader.connections}
    except Exception:  # not a bag, or damaged: another ingester will say
        return set()


def is_carma_bag(path: Path, head: bytes = b"") -> bool:
    """A ROS 1 bag or ROS 2 bag folder with CARMA's own-speed topic and a V2X message topic."""
    if path.is_file() and not head.startswith(ROS1_MAGIC):
        return False
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        return False
    names = _bag_topics(path)
    has_twist = any(t.endswith(TOPICS["twist"]) for t in names)
    has_v2x = any(t.endswith(TOPICS[k]) for t in names for k in ("bsm_rx_si", "bsm_rx_raw", "mob_rx", "bsm_tx_si"))
    return has_twist and has_v2x


def expand(paths: Sequence[Path], accept: Callable[[Path], bool]) -> list[Path]:
    """Inputs with folders of per-vehicle logs replaced by the logs they hold (sorted).

    Raises:
        IngestError: a folder holds no log of the format.
    """
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            found = sorted(q for q in p.iterdir() if not q.name.startswith(".") and accept(q))
            if not found:
                raise IngestError(f"{p}: folder holds no vehicle log of this format")
            out.extend(found)
        else:
            out.append(p)
    return out


def _accept(path: Path) -> bool:
    from ingest.registry import read_head

    return is_carma_bag(path, read_head(path) if path.is_file() else b"")


class CarmaIngester(Ingester):
    """CARMA Platform bags, one per vehicle, merged into one platoon trace."""

    name = "carma"
    description = "USDOT CARMA Platform bags (ROS 1 .bag or ROS 2 folder), one per vehicle"
    refines = ("ros1bag", "ros2bag")
    per_vehicle = True

    def sniff(self, path: Path, head: bytes) -> bool:
        in_folder = folder_holds_a_log(path, _accept)
        return is_carma_bag(path, head) if in_folder is None else in_folder

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read per-vehicle CARMA bags (or folders of them) into one trace.

        Raises:
            IngestError: naming the file and the place.
        """
        from ingest.v2x_platoon import build_platoon_trace

        files = expand(paths, _accept)
        warnings = WarningLog()
        logs = []
        for p in files:
            if not p.exists():
                raise IngestError(f"{p}: no such file or folder")
            logs.append(read_carma_bag(p, warnings, options))
        return build_platoon_trace(self.name, logs, warnings, options, list(paths))


register(CarmaIngester())

__all__ = ["CarmaIngester", "classify", "parse_bsm", "parse_mobility", "parse_strategy_params", "read_carma_bag"]
