"""Real V2X message decoding: every sentinel, presence bits, both name generations, STATUS/INFO.

Messages are built from the definitions in ``samples/v2x/msg`` (written from the field tables
of docs/ingest.md) with rosbags, then handed to the ingesters' parsers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from ingest import carma, etsi_cam, units
from ingest.j2735_json import iso_ns, parse_record
from ingest.v2x_common import WarningLog
from ingest.v2x_vehicle import FieldError, RawCollector
from tests.ingest._v2x_real import enc

ID = bytes([0x12, 0x34, 0x56, 0x78])


def _col() -> RawCollector:
    return RawCollector(carma.classify, "ingest.carma", Path("veh.bag"), WarningLog())


def _raw_bsm(gen: str, **core: Any) -> Any:
    ts = enc.typestore(gen, ros1=gen.endswith("ros1"))
    pkg = "j2735_msgs" if gen == "carma3-ros1" else "j2735_v2x_msgs"
    field = "accelSet" if gen == "carma3-ros1" else "accel_set"
    data = enc.raw_bsm_core(5, ID, 12345, 42.0, -83.0, 10.0, 1.0, field)
    accel = core.pop("accel", None)
    if accel is not None:
        data[field]["longitudinal"] = accel
    data.update(core)
    return enc.build(ts, f"{pkg}/msg/BSM", {"core_data": data})


@pytest.mark.parametrize("gen", ["carma3-ros1", "carma4-ros1", "carma4-ros2"])
def test_raw_bsm_values_scaled(gen: str) -> None:
    rec = carma.parse_bsm(_col(), "/message/incoming_j2735_bsm", 0, _raw_bsm(gen), 7, "received")
    assert rec.sender == "12345678" and rec.seq == 5 and rec.sender_time_ms == 12345
    assert rec.speed_mps == pytest.approx(10.0) and rec.accel_mps2 == pytest.approx(1.0)
    assert rec.lat_deg == pytest.approx(42.0) and rec.lon_deg == pytest.approx(-83.0)
    assert rec.key == ("bsm", "12345678", 5, 12345)


@pytest.mark.parametrize(("core", "field"), [
    ({"speed": 8191}, "speed_mps"),
    ({"accel": 2001}, "accel_mps2"),
    ({"latitude": 900000001}, "lat_deg"),
    ({"longitude": 1800000001}, "lon_deg"),
    ({"sec_mark": 65535}, "sender_time_ms"),
])
@pytest.mark.parametrize("gen", ["carma3-ros1", "carma4-ros2"])
def test_raw_bsm_sentinels_are_unavailable_not_zero(gen: str, core: dict[str, int], field: str) -> None:
    col = _col()
    rec = carma.parse_bsm(col, "/message/incoming_j2735_bsm", 3, _raw_bsm(gen, **core), 7, "received")
    assert getattr(rec, field) is None
    if field in ("speed_mps", "accel_mps2", "sender_time_ms"):
        assert sum(col.log.unavailable.values()) == 1
        assert col.warnings.items[0]["code"] == "unavailable"
        assert "message 3" in col.warnings.items[0]["location"]


def test_raw_bsm_saturation_is_a_value() -> None:
    rec = carma.parse_bsm(_col(), "/t", 0, _raw_bsm("carma4-ros2", accel=-2000), 0, "received")
    assert rec.accel_mps2 == pytest.approx(-20.0)


def test_units_sentinels_and_ranges() -> None:
    assert units.j2735_speed_mps(8190) == pytest.approx(163.8) and units.j2735_speed_mps(8192) is None
    assert units.j2735_accel_mps2(2002) is None and units.j2735_accel_mps2(0) == 0.0
    assert units.j2735_elev_m(-4096) is None and units.j2735_elev_m(100) == pytest.approx(10.0)
    assert units.j2735_heading_deg(28800) is None and units.j2735_heading_deg(80) == pytest.approx(1.0)
    assert units.j2735_length_m(0) is None and units.j2735_length_m(500) == pytest.approx(5.0)
    assert units.j2735_secmark_ms(60500) == 60500 and units.j2735_secmark_ms(61000) is None
    assert units.cam_speed_mps(16383) is None and units.cam_speed_mps(1234) == pytest.approx(12.34)
    assert units.cam_accel_mps2(161) is None and units.cam_accel_mps2(-160) == pytest.approx(-16.0)
    assert units.cam_lat_deg(900000001) is None and units.cam_lon_deg(1800000001) is None
    assert units.cam_heading_deg(3601) is None and units.cam_length_m(1023) is None
    assert units.cam_length_m(1022) is None and units.cam_length_m(45) == pytest.approx(4.5)


def _si_bsm(gen: str, speed: float | None, accel: float | None) -> Any:
    ts = enc.typestore(gen, ros1=gen.endswith("ros1"))
    pkg = "cav_msgs" if gen.endswith("ros1") else "carma_v2x_msgs"
    field = "accelSet" if gen == "carma3-ros1" else "accel_set"
    return enc.build(ts, f"{pkg}/msg/BSM", {"core_data": enc.si_bsm_core(9, ID, 100, 42.0, -83.0, speed, accel,
                                                                          field)})


@pytest.mark.parametrize("gen", ["carma3-ros1", "carma4-ros1", "carma4-ros2"])
def test_si_bsm_presence_bits(gen: str) -> None:
    col = _col()
    ok = carma.parse_bsm(col, "/message/incoming_bsm", 0, _si_bsm(gen, 12.5, -0.75), 1, "received")
    assert ok.speed_mps == pytest.approx(12.5) and ok.accel_mps2 == pytest.approx(-0.75)
    msg = _si_bsm(gen, None, None)
    # CARMA writes 0.0 with the presence bit clear: the value must not be read.
    accel_set = getattr(msg.core_data, "accelSet" if gen == "carma3-ros1" else "accel_set")
    assert msg.core_data.speed == 0.0 and accel_set.longitudinal == 0.0
    gone = carma.parse_bsm(col, "/message/incoming_bsm", 1, msg, 2, "received")
    assert gone.speed_mps is None and gone.accel_mps2 is None
    assert col.log.unavailable == {"bsm.speed": 1, "bsm.accel_set.longitudinal": 1}
    assert col.log.representations["/message/incoming_bsm"] == "SI floats with presence bits"


def _mobility(gen: str, params: str, ros1: bool) -> Any:
    ts = enc.typestore(gen, ros1)
    pkg = "cav_msgs" if ros1 else "carma_v2x_msgs"
    hdr = "header" if gen == "carma3-ros1" else "m_header"
    return enc.build(ts, f"{pkg}/msg/MobilityOperation", {
        hdr: {"sender_id": "USDOT-49096", "sender_bsm_id": "12345678", "timestamp": 1765000000123},
        "strategy": "Carma/Platooning", "strategy_params": params})


@pytest.mark.parametrize(("gen", "ros1", "dtd"), [("carma3-ros1", True, 1234.5), ("carma4-ros1", True, None),
                                                  ("carma4-ros2", False, None)])
def test_status_both_plugin_generations(gen: str, ros1: bool, dtd: float | None) -> None:
    params = enc.status_params(26.2619, 25.9003, 42.0, -83.0, dtd)
    rec = carma.parse_mobility(_col(), "/message/incoming_mobility_operation", 0, _mobility(gen, params, ros1), 5,
                               "received")
    assert rec is not None and rec.kind == "status" and rec.sender == "USDOT-49096"
    assert rec.cmd_speed_mps == pytest.approx(26.2619) and rec.speed_mps == pytest.approx(25.9003)
    assert rec.dtd_m == (None if dtd is None else pytest.approx(dtd))
    assert rec.sender_time_ms == 1765000000123 and rec.key == ("status", "USDOT-49096", 1765000000123)


def test_info_and_other_strategies() -> None:
    info = carma.parse_mobility(_col(), "/t", 0, _mobility("carma4-ros2", enc.info_params(20.0, 3, 42, -83), False),
                                0, "received")
    assert info is not None and info.kind == "info" and info.speed_mps == pytest.approx(20.0)
    assert carma.parse_strategy_params("INFO|LENGTH:5.00,SPEED:1,SIZE:2,REAR:ab12cd34,DTD:5") == (
        "INFO", {"LENGTH": "5.00", "SPEED": "1", "SIZE": "2", "REAR": "ab12cd34", "DTD": "5"})
    assert carma.parse_mobility(_col(), "/t", 0, _mobility("carma4-ros2", "SIZE:2,SPEED:3,JOINIDX:-1", False), 0,
                                "received") is None


@pytest.mark.parametrize("params", ["STATUS|CMDSPEED,SPEED:2", "STATUS|CMDSPEED:x,SPEED:2", "STATUS|SPEED:2",
                                    "STATUS|CMDSPEED:nan,SPEED:2"])
def test_malformed_status_is_rejected(params: str) -> None:
    with pytest.raises(FieldError):
        carma.parse_mobility(_col(), "/t", 0, _mobility("carma4-ros2", params, False), 0, "received")


def test_malformed_message_counted_and_located() -> None:
    col = _col()
    col.kind_of("/message/incoming_mobility_operation")
    col.add(0, "/message/incoming_mobility_operation", _mobility("carma4-ros2", "STATUS|SPEED:2", False), 99)
    assert col.log.file.read == 1 and col.log.file.rejected == {"malformed": 1} and col.log.kept == 0
    w = col.warnings.items[0]
    assert w["code"] == "malformed" and w["location"] == "topic /message/incoming_mobility_operation, message 0, " \
                                                          "log time 99 ns"


def _cam(**values: Any) -> Any:
    ts = enc.typestore("etsi", ros1=False)
    return enc.build(ts, "etsi_its_cam_msgs/msg/CAM", enc.cam_dict(4101, 777, values.get("lat", 42.0),
                                                                   values.get("lon", -83.0), values.get("speed", 12.34),
                                                                   values.get("accel", -1.2)))


def test_cam_values_and_sentinels() -> None:
    col = RawCollector(etsi_cam.classify, "ingest.etsi_cam", Path("cam"), WarningLog())
    rec = etsi_cam.parse_cam(col, "/etsi_its_conversion/cam/out", 0, _cam(), 1, "received")
    assert rec.sender == "4101" and rec.key == ("cam", "4101", 777)
    assert rec.speed_mps == pytest.approx(12.34) and rec.accel_mps2 == pytest.approx(-1.2)
    gone = etsi_cam.parse_cam(col, "/t", 1, _cam(speed=None, accel=None, lat=None, lon=None), 1, "received")
    assert (gone.speed_mps, gone.accel_mps2, gone.lat_deg, gone.lon_deg) == (None, None, None, None)
    assert col.log.unavailable == {"cam.speed": 1, "cam.longitudinal_acceleration": 1, "cam.latitude": 1,
                                   "cam.longitude": 1}


def test_cam_json_dict_form_is_read_like_the_message() -> None:
    col = RawCollector(etsi_cam.classify, "ingest.etsi_cam", Path("cam.json"), WarningLog())
    rec = etsi_cam.parse_cam(col, "/v2x/cam", 0, enc.cam_dict(9, 1, 42.0, -83.0, 3.0, 0.5), 1, "received")
    assert rec.speed_mps == pytest.approx(3.0) and rec.accel_mps2 == pytest.approx(0.5)


def test_ode_record_null_and_omitted_are_unavailable() -> None:
    col = RawCollector(lambda _t: None, "ingest.j2735_json", Path("x.jsonl"), WarningLog())
    rec = enc.ode_record(False, 1765000000123000000, 4, ID, 500, 42.0, -83.0, None, None, "x.jsonl")
    parse_record(col, 0, rec, "line 1")
    got = col.log.received[0]
    assert got.speed_mps is None and got.accel_mps2 is None and got.seq == 4
    rec["payload"]["data"]["coreData"]["speed"] = None
    parse_record(col, 1, rec, "line 2")
    assert col.log.received[1].speed_mps is None
    assert col.log.unavailable["bsm.speed"] == 2 and col.log.unavailable["bsm.accelSet.accelLong"] == 2


def test_iso_times() -> None:
    assert iso_ns("2025-12-06T05:46:40.123Z") == 1765000000123000000
    assert iso_ns("2025-12-06T06:46:40.5+01:00") == 1765000000500000000
    with pytest.raises(FieldError):
        iso_ns("2025-12-06 05:46:40")
