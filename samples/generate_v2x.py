"""Write the real-format V2X samples (``samples/v2x/``) from simulated drives, deterministically.

Run from the repository root: ``python samples/generate_v2x.py`` (``samples/generate.py``
calls it too). Each sample is a folder of per-vehicle logs of one drive of three vehicles
(20 s at 10 Hz), each log on its own clock (offsets :data:`CLOCK_OFFSETS_NS`), plus a
``mode-map.toml`` saying which mode the infrastructure commanded:

| folder | format | payload the followers use | attack on vehicle 2's reception from vehicle 1 |
|---|---|---|---|
| ``carma-ros1-accel-fdi`` | CARMA 3.x ROS 1 bags (lz4): raw and SI BSMs, geofence | acceleration (BSM) | +1.5 m/s^2 from 10 s |
| ``carma-ros2-cmdspeed-fdi`` | CARMA 4.x ROS 2 bags (MCAP storage): SI BSMs, IHP STATUS/INFO | speed_command (STATUS) | CMDSPEED +2 m/s from 10 s |
| ``etsi-cam-replay`` | etsi_its_messages ROS 2 bags (sqlite3) | acceleration (CAM) | replay of 5 s old CAMs from 10 s |
| ``j2735-json-inject`` | ODE BSM JSON lines (gzip) | acceleration (BSM) | forged BSMs (-2 m/s^2) from 10 s |

Sentinels are written where the formats have them: the leader's BSM speed is unavailable in
3 messages (raw 8191 / SI presence bit clear and 0) and its BSM acceleration in 3 others (raw
2001 / bit clear); the follower's controller holds its last value there.
"""

from __future__ import annotations

import gzip
import json
import shutil
import sys
from pathlib import Path
from typing import Any

SAMPLES = Path(__file__).resolve().parent
sys.path.insert(0, str(SAMPLES))
sys.path.insert(0, str(SAMPLES.parent))

from v2x_drive import Attack, Drive, at, cmd_speed, road_point, simulate_drive, speed_str  # noqa: E402
from v2x_encode import (  # noqa: E402
    build,
    cam_dict,
    generation_delta_time,
    info_params,
    ode_record,
    raw_bsm_core,
    si_bsm_core,
    stamp,
    status_params,
    typestore,
)

#: Each vehicle's clock minus the reference clock, ns (vehicle index order).
CLOCK_OFFSETS_NS = (0, 437_000_000, -861_000_000)
#: The reference clock's time of the first sample (UNIX ns).
T0_NS = 1_765_000_000_000_000_000
STEP_NS = 100_000_000
#: How long before its sample each vehicle generates its messages, ns (front vehicles earlier, so a
#: follower has its predecessor's message of step k before its own message of step k).
LEAD_NS = (70_000_000, 40_000_000, 10_000_000)
IDS = ("USDOT-49096", "USDOT-49101", "USDOT-49107")
STATIONS = (4101, 4102, 4103)
#: Route down-track of the leader's start, m.
ROUTE_START_M = 250.0
#: Steps where the leader's BSM speed / acceleration is unavailable.
SPEED_UNAVAILABLE = (50, 51, 52)
ACCEL_UNAVAILABLE = (80, 81, 82)
MODE_MAP = """# The infrastructure's mode as the investigator states it (vehicle logs hold none), and
# which mode a geofence's maximum speed commands.
reference_mode = "highway"

[[rule]]
source = "maxspeed"
max = 20.0
mode = "urban"

[[rule]]
source = "maxspeed"
min = 20.0
mode = "highway"

[[rule]]
source = "speed_limit"
max = 20.0
mode = "urban"

[[rule]]
source = "speed_limit"
min = 20.0
mode = "highway"
"""


def bsm_id(j: int, k: int) -> bytes:
    """Vehicle j's TemporaryID at step k (vehicle 1 re-draws it at step 100, as every 300 s in CARMA)."""
    return bytes([0x10 + j, 0xA0, 0x00 if (j != 1 or k < 100) else 0x01, 0x5C])


def local(ns: int, j: int) -> int:
    return ns + CLOCK_OFFSETS_NS[j]


def sec_mark(ns_local: int) -> int:
    return (ns_local // 1_000_000) % 60000


def state(d: Drive, k: int, j: int, lead_ns: int = 0) -> dict[str, Any]:
    """Vehicle j's state at ``t_k - lead_ns`` (a message's content; lead 0: the sample itself)."""
    lead, dt = lead_ns / 1e9, STEP_NS / 1e9
    x = at(d.x_m, k, j, lead, dt)
    lat, lon = road_point(x)
    return {"v": at(d.v_mps, k, j, lead, dt), "a": at(d.a_mps2, k, j, lead, dt), "u": at(d.u_mps2, k, j, lead, dt),
            "lat": lat, "lon": lon, "x": x}


def messages(d: Drive) -> list[dict[str, Any]]:
    """Every V2V message event of the drive: sent copies and received copies, with times (ref clock)."""
    out = []
    K, n1 = d.x_m.shape
    for k in range(K):
        for j in range(n1):
            t_gen = T0_NS + k * STEP_NS - LEAD_NS[j]
            msg = {"k": k, "j": j, "t_gen": t_gen, **state(d, k, j, LEAD_NS[j])}
            msg["speed_na"] = j == 0 and k in SPEED_UNAVAILABLE
            msg["accel_na"] = j == 0 and k in ACCEL_UNAVAILABLE
            out.append({"dir": "sent", "at": j, "t": t_gen, "msg": msg})
            for i in range(n1):
                if i == j:
                    continue
                rx = dict(msg)
                atk = d.attack
                attacked = atk is not None and atk.vehicle == i and j == i - 1 and d.rx_src[k, i - 1] != k
                offset = atk is not None and atk.kind == "fdi-offset" and atk.vehicle == i and j == i - 1 \
                    and d.t_s[k] >= atk.start_s - 1e-9
                if offset:
                    rx["offset_accel" if d.payload == "acceleration" else "offset_cmd"] = atk.value
                if attacked and atk.kind == "replay":
                    src = int(d.rx_src[k, i - 1])
                    rx = {"k": src, "j": j, "t_gen": T0_NS + src * STEP_NS - LEAD_NS[j], **state(d, src, j, LEAD_NS[j]),
                          "speed_na": False, "accel_na": False}
                t_rx = t_gen + int(d.latency_ns[k, j, i])
                out.append({"dir": "received", "at": i, "t": t_rx, "msg": rx})
                if attacked and atk.kind == "inject":
                    forged = dict(msg, forged=True, a=atk.value, accel_na=False, count=(k + 64) % 128)
                    out.append({"dir": "received", "at": i, "t": t_rx + 2_000_000, "msg": forged})
    return out


def _bsm_values(m: dict[str, Any]) -> tuple[float | None, float | None]:
    speed = None if m["speed_na"] else m["v"]
    accel = None if m["accel_na"] else m["a"] + m.get("offset_accel", 0.0)
    return speed, accel


def write_carma(d: Drive, folder: Path, ros1: bool, generation: str | None = None, status: bool | None = None) -> None:
    """Per-vehicle CARMA bags: 3.x ROS 1 (raw + SI BSMs, geofence) or 4.x ROS 2 (SI BSMs, IHP STATUS/INFO).

    ``generation`` ``carma4-ros1`` writes CARMA 4.x types bridged into ROS 1 bags (``cav_msgs`` with
    ``accel_set`` and ``m_header``, raw ``j2735_v2x_msgs``) with STATUS (tests); ``status`` forces
    STATUS/INFO messages on or off (3.x STATUS carries ``DTD``).
    """
    gen = generation or ("carma3-ros1" if ros1 else "carma4-ros2")
    ts = typestore(gen, ros1)
    si_pkg = "cav_msgs" if ros1 else "carma_v2x_msgs"
    raw_pkg = "j2735_msgs" if gen == "carma3-ros1" else "j2735_v2x_msgs"
    accel_field, hdr_field = ("accelSet", "header") if gen == "carma3-ros1" else ("accel_set", "m_header")
    plan_pkg = "cav_msgs" if ros1 else "carma_planning_msgs"
    with_status = (not ros1) if status is None else status
    events = messages(d)
    n1 = d.n_vehicles
    for j in range(n1):
        rows: list[tuple[str, str, int, Any]] = []
        for k in range(d.t_s.size):
            t = local(T0_NS + k * STEP_NS, j)
            s = state(d, k, j)
            hdr = {"stamp": stamp(t, ros1), "frame_id": "base_link"}
            rows.append(("/hardware_interface/vehicle/twist", "geometry_msgs/msg/TwistStamped", t,
                         {"header": hdr, "twist": {"linear": {"x": s["v"]}}}))
            rows.append(("/hardware_interface/velocity_accel_cov", "automotive_platform_msgs/msg/VelocityAccelCov", t,
                         {"header": hdr, "velocity": s["v"], "accleration": s["a"]}))
            rows.append(("/guidance/route_state", f"{plan_pkg}/msg/RouteState", t,
                         {"header": hdr, "down_track": s["x"] + ROUTE_START_M, "speed_limit": 31.29, "state": 1}))
            if k == 50:
                rows.append(("/message/incoming_geofence_control", f"{si_pkg}/msg/TrafficControlMessage", t + 3_000_000,
                             {"choice": 1, "tcm_v01": {"reqid": [1] * 8, "msgtot": 1, "msgnum": 1, "id": [7] * 16,
                                                       "params_exists": True, "params": {"regulatory": True, "detail": {
                                                           "choice": 12, "maxspeed": 31.29}}}}))
        for ev in events:
            if ev["at"] != j:
                continue
            m = ev["msg"]
            sender = m["j"]
            t = local(ev["t"], j)
            speed, accel = _bsm_values(m)
            sm = sec_mark(local(m["t_gen"], sender))
            count = m.get("count", m["k"] % 128)
            args = (count, bsm_id(sender, m["k"]), sm, m["lat"], m["lon"], speed, accel, accel_field)
            topic = "/message/bsm_outbound" if ev["dir"] == "sent" else "/message/incoming_bsm"
            rows.append((topic, f"{si_pkg}/msg/BSM", t, {"header": {"stamp": stamp(0, ros1)},
                                                           "core_data": si_bsm_core(*args)}))
            if ros1 and ev["dir"] == "received":
                rows.append(("/message/incoming_j2735_bsm", f"{raw_pkg}/msg/BSM", t,
                             {"header": {"stamp": stamp(0, ros1)}, "core_data": raw_bsm_core(*args)}))
            if not with_status:
                continue
            cmd = cmd_speed(m["v"], m["u"]) + m.get("offset_cmd", 0.0)
            dtd = m["x"] + ROUTE_START_M if gen == "carma3-ros1" else None
            params = status_params(float(f"{cmd:.6g}"), speed_str(m["v"]), m["lat"], m["lon"], dtd)
            mtopic = "/message/outgoing_mobility_operation" if ev["dir"] == "sent" else "/message/incoming_mobility_operation"
            header = {"sender_id": IDS[sender], "recipient_id": "", "sender_bsm_id": bsm_id(sender, m["k"]).hex(),
                      "plan_id": "0f8e2bb6-1c7a-4b52-9a3c-6d2d8e2b1a00", "timestamp": local(m["t_gen"], sender) // 1_000_000}
            rows.append((mtopic, f"{si_pkg}/msg/MobilityOperation", t,
                         {hdr_field: header, "strategy": "Carma/Platooning", "strategy_params": params}))
            if sender == 0 and m["k"] % 2 == 0:
                info = {hdr_field: dict(header, timestamp=header["timestamp"] + 1), "strategy": "Carma/Platooning",
                        "strategy_params": info_params(m["v"], 3, m["lat"], m["lon"])}
                rows.append((mtopic, f"{si_pkg}/msg/MobilityOperation", t + 1_000, info))
        _write_bag(folder / (f"{IDS[j]}.bag" if ros1 else IDS[j]), ts, rows, ros1, mcap=True)


def _write_bag(path: Path, ts: Any, rows: list[tuple[str, str, int, Any]], ros1: bool, mcap: bool) -> None:
    rows.sort(key=lambda r: (r[2], r[0]))
    conns: dict[str, Any] = {}
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        writer.set_compression(Writer.CompressionFormat.LZ4)
    else:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer  # type: ignore[assignment]

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3)
        writer.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
    with writer:
        for topic, typename, t, data in rows:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typename, typestore=ts)
            msg = build(ts, typename, data)
            raw = ts.serialize_ros1(msg, typename) if ros1 else ts.serialize_cdr(msg, typename)
            writer.write(conns[topic], t, raw)


def write_cam(d: Drive, folder: Path) -> None:
    """Per-vehicle ROS 2 bags (sqlite3) of etsi_its_conversion: sent on cam/in, received on cam/out."""
    ts = typestore("etsi", ros1=False)
    for j in range(d.n_vehicles):
        rows = []
        for ev in messages(d):
            if ev["at"] != j:
                continue
            m = ev["msg"]
            gdt = generation_delta_time(local(m["t_gen"], m["j"]))
            topic = "/etsi_its_conversion/cam/in" if ev["dir"] == "sent" else "/etsi_its_conversion/cam/out"
            rows.append((topic, "etsi_its_cam_msgs/msg/CAM", local(ev["t"], j),
                         cam_dict(STATIONS[m["j"]], gdt, m["lat"], m["lon"], m["v"], m["a"] + m.get("offset_accel", 0.0))))
        _write_bag(folder / f"station-{STATIONS[j]}", ts, rows, ros1=False, mcap=False)


def write_ode(d: Drive, folder: Path) -> None:
    """Per-vehicle ODE BSM JSON lines (own bsmTx and received rxMsg records, in time order)."""
    for j in range(d.n_vehicles):
        name = f"{IDS[j]}.jsonl.gz"
        lines = []
        for ev in sorted((e for e in messages(d) if e["at"] == j), key=lambda e: e["t"]):
            m = ev["msg"]
            speed, accel = _bsm_values(m)
            if m.get("forged"):
                accel = m["a"]
            rec = ode_record(ev["dir"] == "sent", local(ev["t"], j), m.get("count", m["k"] % 128),
                             bsm_id(m["j"], m["k"]), sec_mark(local(m["t_gen"], m["j"])), m["lat"], m["lon"],
                             speed, accel, name)
            lines.append(json.dumps(rec, sort_keys=True, separators=(",", ":")))
        data = ("\n".join(lines) + "\n").encode("utf-8")
        (folder / name).write_bytes(gzip.compress(data, compresslevel=9, mtime=0))


#: name -> (payload, quantisation of the payload, attack, writer)
DRIVES: dict[str, tuple[str, float, Attack]] = {
    "carma-ros1-accel-fdi": ("acceleration", 0.01, Attack("fdi-offset", 2, 10.0, 1.5)),
    "carma-ros2-cmdspeed-fdi": ("speed_command", 0.01, Attack("fdi-offset", 2, 10.0, 2.0)),
    "etsi-cam-replay": ("acceleration", 0.1, Attack("replay", 2, 10.0, window_s=5.0)),
    "j2735-json-inject": ("acceleration", 0.01, Attack("inject", 2, 10.0, -2.0)),
}


def drive(name: str) -> Drive:
    """The simulated drive of a sample (seeded by its position in :data:`DRIVES`)."""
    payload, lsb, attack = DRIVES[name]
    hold = {1: set(ACCEL_UNAVAILABLE)} if payload == "acceleration" and name != "etsi-cam-replay" else {}
    return simulate_drive(payload, 3, 20.0, attack, seed=1200 + list(DRIVES).index(name), lsb=lsb, hold=hold,
                          lead_s=tuple(x / 1e9 for x in LEAD_NS))


def main(out: Path | None = None) -> int:
    root = (out or SAMPLES) / "v2x"
    for name in DRIVES:
        folder = root / name
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        d = drive(name)
        if name.startswith("carma-ros1"):
            write_carma(d, folder, ros1=True)
        elif name.startswith("carma-ros2"):
            write_carma(d, folder, ros1=False)
        elif name.startswith("etsi"):
            write_cam(d, folder)
        else:
            write_ode(d, folder)
        (folder / "mode-map.toml").write_text(MODE_MAP, encoding="utf-8")
        size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
        print(f"wrote {folder} ({size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
