"""Messages of real V2X formats from a simulated drive (for ``generate_v2x.py`` and the tests).

Values are encoded as each format does (docs/ingest.md): J2735 raw integers with their LSBs
and sentinels, CARMA's SI floats with presence bits (an unavailable value written as 0 with
its bit clear, as CARMA's converter does), CARMA STATUS strings, ETSI CAM integers, ODE JSON.
:func:`build` makes a rosbags message object of any registered type from nested dicts, so
tests can build messages from the definitions in ``samples/v2x/msg`` directly.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

MSG_ROOT = Path(__file__).resolve().parent / "v2x" / "msg"
_NP = {"bool": np.bool_, "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
       "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64, "float32": np.float32,
       "float64": np.float64, "byte": np.uint8, "char": np.uint8}
_DEFAULT = {"string": "", "bool": False, "float32": 0.0, "float64": 0.0}


def typestore(generation: str, ros1: bool) -> Typestore:
    """Standard types plus the definitions of one generation (``samples/v2x/msg/<generation>``)."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for path in sorted((MSG_ROOT / generation).rglob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{path.parent.parent.name}/msg/{path.stem}"))
    ts.register(types)
    return ts


def build(ts: Typestore, typename: str, data: dict[str, Any] | None = None) -> Any:
    """A message object of ``typename`` from a nested dict (absent fields take zero values)."""
    data = data or {}
    cls = ts.types[typename]
    kwargs: dict[str, Any] = {}
    for name, (node, arg) in ts.fielddefs[typename][1]:
        value = data.get(name)
        if node == Nodetype.NAME:
            kwargs[name] = value if value is not None and not isinstance(value, dict) else build(ts, arg, value)
        elif node == Nodetype.BASE:
            base = arg[0]
            kwargs[name] = value if value is not None else _DEFAULT.get(base, 0)
        else:
            (sub, subarg), _count = arg
            if sub == Nodetype.BASE:
                kwargs[name] = np.array(value or [], dtype=_NP.get(subarg[0], np.uint8)) if subarg[0] != "string" \
                    else list(value or [])
            else:
                kwargs[name] = [build(ts, subarg, v) for v in (value or [])]
    return cls(**kwargs)


def stamp(ns: int, ros1: bool) -> dict[str, int]:
    """A header stamp dict (ROS 1 ``sec``/``nanosec`` as rosbags names them too)."""
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def raw_bsm_core(count: int, bsm_id: bytes, sec_mark: int, lat: float, lon: float, speed: float | None,
                 accel: float | None, accel_field: str) -> dict[str, Any]:
    """J2735 raw BSMCoreData: None values are written as the sentinel."""
    return {"msg_count": count, "id": list(bsm_id), "sec_mark": sec_mark,
            "latitude": round(lat * 1e7), "longitude": round(lon * 1e7), "elev": -4096,
            "speed": 8191 if speed is None else max(0, min(8190, round(speed / 0.02))),
            "heading": 28800, "angle": 127,
            accel_field: {"longitudinal": 2001 if accel is None else max(-2000, min(2000, round(accel / 0.01))),
                          "lateral": 2001, "vert": -127, "yaw_rate": 0},
            "size": {"vehicle_width": 200, "vehicle_length": 500}}


def si_bsm_core(count: int, bsm_id: bytes, sec_mark: int, lat: float, lon: float, speed: float | None,
                accel: float | None, accel_field: str) -> dict[str, Any]:
    """CARMA SI BSMCoreData: an unavailable value is 0 with its presence bit clear (as CARMA writes it)."""
    pv = 1 | 2 | 4 | (0 if speed is None else 16)
    return {"presence_vector": pv, "msg_count": count, "id": list(bsm_id), "sec_mark": sec_mark,
            "latitude": lat, "longitude": lon,
            "speed": 0.0 if speed is None else round(speed / 0.02) * 0.02,
            accel_field: {"presence_vector": 0 if accel is None else 1,
                          "longitudinal": 0.0 if accel is None else round(accel / 0.01) * 0.01},
            "size": {"presence_vector": 1 | 2, "vehicle_width": 2.0, "vehicle_length": 5.0}}


def ecef_cm(lat: float, lon: float) -> tuple[int, int, int]:
    """WGS84 lat/lon (height 0) -> ECEF in integer cm."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    p, la = math.radians(lat), math.radians(lon)
    n = a / math.sqrt(1 - e2 * math.sin(p) ** 2)
    return (round(n * math.cos(p) * math.cos(la) * 100), round(n * math.cos(p) * math.sin(la) * 100),
            round(n * (1 - e2) * math.sin(p) * 100))


def status_params(cmd: float, speed: float, lat: float, lon: float, dtd: float | None) -> str:
    """CARMA STATUS: ``platooning_strategic_IHP`` (dtd None) or 3.x ``platooning_strategic`` (with DTD)."""
    x, y, z = ecef_cm(lat, lon)
    if dtd is None:
        return f"STATUS|CMDSPEED:{cmd:.6g},SPEED:{speed:.6g},ECEFX:{x},ECEFY:{y},ECEFZ:{z}"
    return f"STATUS|CMDSPEED:{cmd:.6g},DTD:{dtd:.6g},SPEED:{speed:.6g},ECEFX:{x},ECEFY:{y},ECEFZ:{z}"


def info_params(speed: float, size: int, lat: float, lon: float) -> str:
    """CARMA IHP INFO of a platoon leader."""
    x, y, z = ecef_cm(lat, lon)
    return f"INFO|LENGTH:5.00,SPEED:{speed:.2f},SIZE:{size},ECEFX:{x},ECEFY:{y},ECEFZ:{z}"


#: 2004-01-01T00:00:00Z in UNIX s (the TimestampIts epoch) and the leap seconds since then.
ITS_EPOCH_S = 1072915200
ITS_LEAP_S = 5


def generation_delta_time(unix_ns: int) -> int:
    """ETSI generation_delta_time: TimestampIts (ms since 2004, leap seconds included) mod 65536."""
    return ((unix_ns // 1_000_000) - ITS_EPOCH_S * 1000 + ITS_LEAP_S * 1000) % 65536


def cam_dict(station: int, gdt: int, lat: float | None, lon: float | None, speed: float | None,
             accel: float | None) -> dict[str, Any]:
    """An etsi_its_cam_msgs/CAM as nested dicts; None values are written as the sentinel."""
    bv = {"heading": {"heading_value": {"value": 3601}},
          "speed": {"speed_value": {"value": 16383 if speed is None else round(speed / 0.01)},
                    "speed_confidence": {"value": 127}},
          "vehicle_length": {"vehicle_length_value": {"value": 50}},
          "longitudinal_acceleration": {
              "longitudinal_acceleration_value": {"value": 161 if accel is None else max(-160, min(160, round(accel / 0.1)))},
              "longitudinal_acceleration_confidence": {"value": 102}}}
    return {"header": {"protocol_version": 2, "message_id": 2, "station_id": {"value": station}},
            "cam": {"generation_delta_time": {"value": gdt},
                    "cam_parameters": {
                        "basic_container": {"station_type": {"value": 5}, "reference_position": {
                            "latitude": {"value": 900000001 if lat is None else round(lat * 1e7)},
                            "longitude": {"value": 1800000001 if lon is None else round(lon * 1e7)}}},
                        "high_frequency_container": {"choice": 0, "basic_vehicle_container_high_frequency": bv}}}}


def iso(ns: int) -> str:
    """UNIX ns -> ISO 8601 UTC with ms (``2025-12-06T05:46:40.123Z``)."""
    import datetime as _dt

    s = _dt.datetime.fromtimestamp(ns // 1_000_000_000, tz=_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S")
    return f"{s}.{(ns // 1_000_000) % 1000:03d}Z"


def ode_record(sent: bool, t_ns: int, count: int, bsm_id: bytes, sec_mark: int | None, lat: float, lon: float,
               speed: float | None, accel: float | None, log_name: str) -> dict[str, Any]:
    """One ODE BSM record (schemaVersion 8 layout); None values are left out, as the ODE does."""
    core: dict[str, Any] = {"msgCnt": count, "id": bsm_id.hex().upper(),
                            "position": {"latitude": round(lat, 7), "longitude": round(lon, 7)},
                            "accelSet": {"accelYaw": 0.0}, "size": {"width": 200, "length": 500}}
    if sec_mark is not None:
        core["secMark"] = sec_mark
    if speed is not None:
        core["speed"] = round(speed / 0.02) * 0.02
    if accel is not None:
        core["accelSet"]["accelLong"] = round(accel / 0.01) * 0.01
    return {"metadata": {"logFileName": log_name, "recordType": "bsmTx" if sent else "rxMsg",
                         "bsmSource": "EV" if sent else "RV", "recordGeneratedAt": iso(t_ns),
                         "recordGeneratedBy": "OBU", "schemaVersion": 8, "sanitized": False},
            "payload": {"dataType": "us.dot.its.jpo.ode.plugin.j2735.J2735Bsm", "data": {"coreData": core}}}
