"""Per-vehicle V2X logs -> one trace: values equal the simulation, clocks, accounting, no fake zeros."""

from __future__ import annotations

import json
import shutil
from functools import lru_cache
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from forensic.errors import IngestError
from forensic.trace import Trace
from ingest.registry import IngestOptions, detect_format, ingest_sources, per_vehicle_format
from tests.ingest._v2x import assert_floats_close
from tests.ingest._v2x_real import V2X, gen

SAMPLE_FORMATS = {"carma-ros1-accel-fdi": "carma", "carma-ros2-cmdspeed-fdi": "carma",
                  "etsi-cam-replay": "etsi-cam", "j2735-json-inject": "j2735-json"}
STEP_S = 0.1


@lru_cache(maxsize=8)
def sample(name: str) -> Trace:
    return ingest_sources([V2X / name], "auto", IngestOptions())


def _steps(frame: pl.DataFrame, lead_ns: int) -> np.ndarray:
    """Sample index k of each row (rows are at t_k, or at t_k - lead for message-based state)."""
    k = (frame["t_ns"].to_numpy() + lead_ns - gen.T0_NS) / gen.STEP_NS
    return np.round(k).astype(int)


@pytest.mark.parametrize(("name", "fmt"), sorted(SAMPLE_FORMATS.items()))
def test_sample_folders_sniff_and_audit_as_one_recording(name: str, fmt: str) -> None:
    assert detect_format(V2X / name) == fmt
    assert per_vehicle_format(V2X / name) == fmt


@pytest.mark.parametrize("name", ["carma-ros1-accel-fdi", "carma-ros2-cmdspeed-fdi"])
def test_carma_trace_equals_the_simulation(name: str) -> None:
    """Speeds, accelerations, gaps and received payloads equal the simulated ones within resolution."""
    trace, d = sample(name), gen.drive(name)
    assert trace.vehicle_ids == list(gen.IDS)
    kind = trace.meta["v2v_payload"]["kind"]
    assert kind == gen.DRIVES[name][0]
    for veh in range(3):
        rows = trace.frame.filter(pl.col("vehicle") == veh)
        k = _steps(rows, 0)
        assert rows.height == 201 and np.array_equal(k, np.arange(201))
        # as written (the committed sample); to 1e-9: a simulation's last bits depend on the machine
        assert np.abs(rows["speed_mps"].to_numpy() - d.v_mps[k, veh]).max() <= 1e-9
        assert np.abs(rows["accel_mps2"].to_numpy() - d.a_mps2[k, veh]).max() <= 1e-9
        if veh == 0:
            continue
        gap = rows["gap_m"].cast(pl.Float64).to_numpy()
        truth = d.x_m[k, veh - 1] - d.x_m[k, veh] - 5.0
        # clock offsets are recovered to < 0.2 ms: at 30 m/s that is < 6 mm of position
        assert np.nanmax(np.abs(gap - truth)) < 0.01 and np.isnan(gap).sum() <= 1
        if kind == "acceleration":
            got = rows["v2v_accel_rx_mps2"].cast(pl.Float64).to_numpy()
            res = 0.01
        else:
            got = (rows["v2v_cmd_speed_rx_mps"].cast(pl.Float64) - rows["v2v_speed_rx_mps"]).to_numpy()
            res = 1e-4  # CMDSPEED and SPEED are written with 6 significant digits
        used = d.rx_value[k, veh - 1]
        ok = np.isfinite(got)
        assert np.abs(got[ok] - used[ok]).max() <= res
        assert rows["v2v_sender"].drop_nulls().unique().to_list() == [veh - 1]


@pytest.mark.parametrize("name", sorted(SAMPLE_FORMATS))
def test_clock_offsets_recovered_within_one_sample(name: str) -> None:
    trace = sample(name)
    offsets = {o["vehicle"]: o for o in trace.meta["clock_alignment"]["offsets"]}
    ids = gen.STATIONS if name.startswith("etsi") else gen.IDS
    for j, ident in enumerate(ids):
        got = offsets[str(ident)]
        err = got["offset_ns"] - gen.CLOCK_OFFSETS_NS[j]
        assert abs(err) < STEP_S * 1e9
        assert abs(err) < 1_000_000  # measured: below 0.2 ms
        assert got["bound_ns"] is not None and abs(err) <= got["bound_ns"]
    for rec in trace.meta["provenance"]:
        assert rec["clock"]["offset_ns"] == offsets[rec["vehicle"]["id"]]["offset_ns"]


def test_row_accounting_of_the_ros1_sample() -> None:
    trace = sample("carma-ros1-accel-fdi")
    for rec in trace.meta["provenance"]:
        rows = rec["rows"]
        assert rows == {"read": 1609, "kept": 1207, "rejected": {"duplicate": 402}}
        assert rows["read"] == rows["kept"] + sum(rows["rejected"].values())
        assert rec["representations"]["/message/incoming_j2735_bsm"] == "raw J2735 integers"
        assert rec["samples"]["rows"] == 201
    lead = trace.meta["provenance"][0]
    assert lead["vehicle"]["id"] == "USDOT-49096"
    assert lead["unavailable"] == {"bsm.accel_set.longitudinal": 3, "bsm.speed": 3}
    follower = trace.meta["provenance"][1]
    # counted per message read: the raw and the SI copy of each received BSM
    assert follower["unavailable"] == {"bsm.accel_set.longitudinal": 6, "bsm.speed": 6}
    assert any(w.get("code") == "duplicate_representation" and w["count"] == 402 for w in trace.meta["warnings"])


def test_unavailable_bsm_speed_and_accel_never_zero() -> None:
    """The leader's BSM speed (steps 50-52) and acceleration (80-82) were unavailable: null, not 0."""
    trace = sample("carma-ros1-accel-fdi")
    rows = trace.frame.filter(pl.col("vehicle") == 1)
    k = _steps(rows, 0)
    accel = rows["v2v_accel_rx_mps2"].to_list()
    speed = rows["v2v_speed_rx_mps"].to_list()
    for step in gen.ACCEL_UNAVAILABLE:
        assert accel[int(np.nonzero(k == step)[0][0])] is None
    for step in gen.SPEED_UNAVAILABLE:
        assert speed[int(np.nonzero(k == step)[0][0])] is None
    sent = rows["v2v_sent_value"].to_list()
    zeros = [i for i, a in enumerate(accel) if a == 0.0]
    assert zeros and all(sent[i] == 0.0 for i in zeros)  # only zeros the sender's own BSM carried
    # ODE: the leader's own BSMs without a speed give no row (never a 0 m/s sample)
    ode = sample("j2735-json-inject").frame.filter(pl.col("vehicle") == 0)
    assert ode.height == 201 - len(gen.SPEED_UNAVAILABLE)
    assert (ode["speed_mps"] > 1.0).all()


def test_geofence_mapped_through_the_mode_map_in_the_folder() -> None:
    trace = sample("carma-ros1-accel-fdi")
    assert trace.meta["mode_map"]["found_in_recording_folder"] is True
    assert trace.frame["mode_ref"].unique().to_list() == [1]
    rx = trace.frame.filter(pl.col("v2i_mode_rx").is_not_null())
    # per vehicle: the route's speed limit at the start, and the geofence (MAXSPEED 31.29 m/s) at 5 s
    assert rx.height == 6 and rx["v2i_mode_rx"].unique().to_list() == [1]
    assert sorted(rx.group_by("vehicle").len()["len"].to_list()) == [2, 2, 2]
    assert all(r["mode_map"]["sha256"] == trace.meta["mode_map"]["sha256"] for r in trace.meta["provenance"])


def test_mode_map_option_and_errors(tmp_path: Path) -> None:
    folder = tmp_path / "rec"
    shutil.copytree(V2X / "carma-ros1-accel-fdi", folder)
    (folder / "mode-map.toml").unlink()
    plain = ingest_sources([folder], "carma", IngestOptions())
    assert plain.frame["mode_ref"].null_count() == plain.frame.height
    assert any(w.get("code") == "no_mode_map" for w in plain.meta["warnings"])
    urban = tmp_path / "urban.toml"
    urban.write_text('reference_mode = "urban"\n[[rule]]\nsource = "maxspeed"\nmode = "urban"\n')
    t = ingest_sources([folder], "carma", IngestOptions(extra={"mode_map": str(urban)}))
    assert t.frame["mode_ref"].unique().to_list() == [2]
    assert t.meta["mode_map"]["path"] == str(urban) and len(t.meta["mode_map"]["sha256"]) == 64
    bad = tmp_path / "bad.toml"
    bad.write_text('[[rule]]\nsource = "speed"\nmode = "urban"\n')
    with pytest.raises(IngestError, match=r"rule\[0\]\.source"):
        ingest_sources([folder], "carma", IngestOptions(extra={"mode_map": str(bad)}))


def test_bags_given_one_by_one_in_any_order_and_length_option() -> None:
    folder = V2X / "carma-ros2-cmdspeed-fdi"
    bags = [folder / "USDOT-49107", folder / "USDOT-49096", folder / "USDOT-49101"]
    t = ingest_sources(bags, "auto", IngestOptions(extra={"vehicle_length_m": 4.0}))
    assert t.vehicle_ids == list(gen.IDS)
    ref = sample("carma-ros2-cmdspeed-fdi")
    a = t.frame.filter(pl.col("vehicle") == 1)["gap_m"].drop_nulls().to_numpy()
    b = ref.frame.filter(pl.col("vehicle") == 1)["gap_m"].drop_nulls().to_numpy()
    assert np.allclose(a - b, 1.0)
    assert t.meta["positions"]["vehicle_length_m"] == 4.0


def test_payload_option() -> None:
    t = ingest_sources([V2X / "carma-ros2-cmdspeed-fdi"], "carma", IngestOptions(extra={"payload": "acceleration"}))
    assert t.meta["v2v_payload"]["kind"] == "acceleration"
    assert t.meta["v2v_payload"]["available"] == ["acceleration", "speed_command"]
    with pytest.raises(IngestError, match="no follower received"):
        ingest_sources([V2X / "etsi-cam-replay"], "etsi-cam", IngestOptions(extra={"payload": "speed_command"}))
    with pytest.raises(IngestError, match="control"):
        ingest_sources([V2X / "etsi-cam-replay"], "etsi-cam", IngestOptions(extra={"payload": "control"}))


def test_carma4_generation_in_ros1_bags(tmp_path: Path) -> None:
    """CARMA 4.x types bridged into ROS 1 bags: cav_msgs with accel_set and m_header, raw j2735_v2x_msgs."""
    d = gen.simulate_drive("speed_command", 3, 3.0, None, seed=5, lead_s=(0.07, 0.04, 0.01))
    gen.write_carma(d, tmp_path, ros1=True, generation="carma4-ros1", status=True)
    t = ingest_sources([tmp_path], "auto", IngestOptions())
    assert t.vehicle_ids == list(gen.IDS) and t.meta["v2v_payload"]["kind"] == "speed_command"
    rows = t.frame.filter(pl.col("vehicle") == 2)
    got = (rows["v2v_cmd_speed_rx_mps"] - rows["v2v_speed_rx_mps"]).to_numpy()
    assert np.abs(got - d.rx_value[_steps(rows, 0), 1]).max() < 1e-4


def test_carma3_status_with_dtd(tmp_path: Path) -> None:
    d = gen.simulate_drive("speed_command", 3, 2.0, None, seed=6, lead_s=(0.07, 0.04, 0.01))
    gen.write_carma(d, tmp_path, ros1=True, status=True)
    t = ingest_sources([tmp_path], "carma", IngestOptions())
    assert t.meta["v2v_payload"]["kind"] == "speed_command"
    assert t.frame["v2v_kind"].drop_nulls().unique().to_list() == ["status"]


def test_not_a_carma_bag_and_one_vehicle_twice(tmp_path: Path) -> None:
    with pytest.raises(IngestError, match="holds no vehicle log"):
        ingest_sources([tmp_path], "carma", IngestOptions())
    bag = V2X / "carma-ros1-accel-fdi" / "USDOT-49096.bag"
    (tmp_path / "copy.bag").write_bytes(bag.read_bytes())
    with pytest.raises(IngestError, match="the same vehicle twice"):
        ingest_sources([bag, tmp_path / "copy.bag"], "carma", IngestOptions())


def test_ode_broken_lines_counted_and_located(tmp_path: Path) -> None:
    import gzip

    src = V2X / "j2735-json-inject"
    for p in sorted(src.glob("*.jsonl.gz")):
        lines = gzip.decompress(p.read_bytes()).decode().splitlines()
        if p.name.startswith("USDOT-49101"):
            lines[3] = "{not json"
            rec = json.loads(lines[5])
            del rec["payload"]["data"]["coreData"]["msgCnt"]
            lines[5] = json.dumps(rec)
        (tmp_path / p.name.replace(".gz", "")).write_text("\n".join(lines) + "\n")
    t = ingest_sources([tmp_path], "auto", IngestOptions())
    rec = next(r for r in t.meta["provenance"] if r["vehicle"]["id"] == "USDOT-49101")
    assert rec["rows"]["rejected"] == {"malformed": 1, "undecodable": 1}
    assert rec["rows"]["read"] == rec["rows"]["kept"] + 2
    located = {w["code"]: w["location"] for w in t.meta["warnings"] if w.get("code") in ("malformed", "undecodable")}
    assert located["undecodable"].startswith("line 4 (byte offset ")
    assert located["malformed"].startswith("line 6 (byte offset ")
    with pytest.raises(IngestError, match="line 4"):
        ingest_sources([tmp_path], "auto", IngestOptions(strict=True))


def test_samples_regenerate_byte_identical(tmp_path: Path) -> None:
    """Deterministic byte for byte on one machine; the committed samples hold the same
    recordings (their values to 1e-9: a simulation's last bits depend on the machine)."""
    gen.main(tmp_path / "a")
    gen.main(tmp_path / "b")
    for name in SAMPLE_FORMATS:
        want = sorted(p.relative_to(V2X / name) for p in (V2X / name).rglob("*") if p.is_file())
        first, second = tmp_path / "a" / "v2x" / name, tmp_path / "b" / "v2x" / name
        got = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
        assert got == want
        for rel in want:
            assert (first / rel).read_bytes() == (second / rel).read_bytes(), rel
        where = ["v2v_rx_ref", "v2v_sent_ref"]  # name the files, which are elsewhere
        fresh, committed = ingest_sources([first]).frame, sample(name).frame
        assert_floats_close(fresh.drop(where, strict=False), committed.drop(where, strict=False))
        assert sum((V2X / name / rel).stat().st_size for rel in want) < 300_000


def _cam_drive() -> tuple[object, list[dict]]:
    d = gen.simulate_drive("acceleration", 3, 2.0, None, seed=8, lsb=0.1, lead_s=(0.07, 0.04, 0.01))
    return d, gen.messages(d)


def test_etsi_cam_v2aix_json_form(tmp_path: Path) -> None:
    from tests.ingest._v2x_real import enc

    d, events = _cam_drive()
    for j in range(3):
        doc: dict[str, list[dict]] = {"/v2x/cam_tx": [], "/v2x/cam": [], "/gps/cohda_mk5/fix": [{"x": 1}]}
        for ev in events:
            if ev["at"] != j:
                continue
            m = ev["msg"]
            cam = enc.cam_dict(gen.STATIONS[m["j"]], enc.generation_delta_time(gen.local(m["t_gen"], m["j"])),
                               m["lat"], m["lon"], m["v"], m["a"])
            topic = "/v2x/cam_tx" if ev["dir"] == "sent" else "/v2x/cam"
            doc[topic].append({"recording_timestamp_nsec": gen.local(ev["t"], j), "message": cam})
        doc["/v2x/cam"].append({"recording_timestamp_nsec": "bad"})
        (tmp_path / f"joined-{j}.json").write_text(json.dumps(doc))
    t = ingest_sources([tmp_path], "auto", IngestOptions())
    assert t.vehicle_ids == [str(s) for s in gen.STATIONS]
    for rec in t.meta["provenance"]:
        assert rec["rows"]["rejected"] == {"malformed": 1}
        assert rec["messages_other_topics"] == {"/gps/cohda_mk5/fix": 1}
    rows = t.frame.filter(pl.col("vehicle") == 1)
    got = rows["v2v_accel_rx_mps2"].cast(pl.Float64).to_numpy()
    used = d.rx_value[_steps(rows, gen.LEAD_NS[1]), 0]  # type: ignore[attr-defined]
    assert np.nanmax(np.abs(got - used)) < 1e-9 and np.isnan(got).sum() <= 1


def test_etsi_cam_ros1_bag_and_msg_dir(tmp_path: Path) -> None:
    """A ROS 1 CAM bag stores its definitions; a ROS 2 bag without them needs --msg-dir."""
    import sqlite3
    from contextlib import closing

    from rosbags.rosbag2 import StoragePlugin, Writer

    from tests.ingest._v2x_real import enc

    _, events = _cam_drive()
    ros1 = tmp_path / "ros1"
    ros1.mkdir()
    ts1 = enc.typestore("etsi", ros1=True)
    for j in range(3):
        rows = [("/etsi_its_conversion/cam/in" if ev["dir"] == "sent" else "/etsi_its_conversion/cam/out",
                 "etsi_its_cam_msgs/msg/CAM", gen.local(ev["t"], j),
                 enc.cam_dict(gen.STATIONS[ev["msg"]["j"]], ev["msg"]["k"], ev["msg"]["lat"], ev["msg"]["lon"],
                              ev["msg"]["v"], ev["msg"]["a"])) for ev in events if ev["at"] == j]
        gen._write_bag(ros1 / f"cam-{j}.bag", ts1, rows, ros1=True, mcap=False)
    assert detect_format(ros1 / "cam-0.bag") == "etsi-cam"
    assert ingest_sources([ros1], "auto", IngestOptions()).n_vehicles == 3
    ts2 = enc.typestore("etsi", ros1=False)
    bare = tmp_path / "bare"
    rows2 = [("/etsi_its_conversion/cam/in", "etsi_its_cam_msgs/msg/CAM", gen.local(ev["t"], 0),
              enc.cam_dict(4101, ev["msg"]["k"], ev["msg"]["lat"], ev["msg"]["lon"], ev["msg"]["v"], ev["msg"]["a"]))
             for ev in events if ev["at"] == 0 and ev["dir"] == "sent"]
    with Writer(bare, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection(rows2[0][0], rows2[0][1], typestore=ts2)
        for _topic, typename, t_ns, data in rows2:
            writer.write(conn, t_ns, ts2.serialize_cdr(enc.build(ts2, typename, data), typename))
    with closing(sqlite3.connect(next(bare.glob("*.db3")))) as db:  # a bag that stores no definitions
        db.execute("DELETE FROM message_definitions")
        db.commit()
    with pytest.raises(IngestError, match="pass `msg_dir` with a folder"):
        ingest_sources([bare], "etsi-cam", IngestOptions())
    t = ingest_sources([bare], "etsi-cam", IngestOptions(msg_dir=enc.MSG_ROOT / "etsi"))
    assert t.n_vehicles == 1 and t.frame.height == 21


def test_cli_ingest_folder_and_bad_mode_map(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from forensic.cli import app

    runner = CliRunner()
    out = tmp_path / "t.parquet"
    res = runner.invoke(app, ["ingest", str(V2X / "carma-ros2-cmdspeed-fdi"), "--out", str(out), "--json",
                              "--vehicle-length", "5"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["format"] == "carma" and summary["vehicle_ids"] == list(gen.IDS)
    bad = tmp_path / "m.toml"
    bad.write_text("reference_mode = 'motorway'\n")
    res = runner.invoke(app, ["ingest", str(V2X / "carma-ros2-cmdspeed-fdi"), "--out", str(tmp_path / "u.parquet"),
                              "--mode-map", str(bad)])
    assert res.exit_code == 3 and "reference_mode" in res.output and "Traceback" not in res.output
