"""The CLI tells its own flags for the settings the library names (forensic.app.flags).

The library's messages name settings (``pass `format```, ``msg_dir DIR: no such folder``);
each command turns them into its flags, and the texts a user sees are the ones the commands
always printed: whole lines are compared here, with the exit code.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import polars as pl
import pytest

from forensic.app.flags import AUDIT_FLAGS, INGEST_FLAGS, LIMIT_FLAGS, REPLAY_FLAGS, tell, told
from forensic.errors import ConfigError, IngestError, UsageError
from forensic.profiles import builtin_profile
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, write_trace
from ingest.limits import Limits, limits_from
from ingest.registry import IngestOptions, ingest_sources
from tests.app.conftest import SAMPLES, cli
from tests.ingest import _hostile as h
from tests.ingest._v2x import paper_trace
from tests.ingest.test_mcap_topic_map import write_user_log
from tests.ingest.test_rosbag import CAR_MAP
from tests.ingest.test_rosbag import _write_acme_bag as write_acme_bag


def error_line(code: int, stderr: str, want_code: int = 3) -> str:
    assert code == want_code, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    return lines[0].removeprefix("error: ")


# ----------------------------------------------------------------------------- the rule


def test_a_setting_in_backticks_is_told_as_the_flag() -> None:
    assert told("x: pass `format`", INGEST_FLAGS) == "x: pass --format"
    assert told("`msg_dir` d: no such folder; also `topic_map`", INGEST_FLAGS) == \
        "--msg-dir d: no such folder; also --topic-map"
    # Only single backticks around a whole setting; a ``literal`` and other words stay.
    assert told("``mode`` and `modes` and mode", REPLAY_FLAGS) == "``mode`` and `modes` and mode"
    assert told("a profile for `simulate.profile`", REPLAY_FLAGS) == "a profile for `forensic simulate --profile`"


def test_tell_keeps_type_and_setting_and_leaves_other_errors() -> None:
    err = tell(UsageError("`mode` is unknown", setting="mode"), REPLAY_FLAGS)
    assert isinstance(err, UsageError) and err.setting == "mode" and str(err) == "--mode is unknown"
    lead = tell(ConfigError("mode 'x' is unknown", setting="mode"), REPLAY_FLAGS)
    assert isinstance(lead, ConfigError) and str(lead) == "--mode 'x' is unknown"
    assert tell(IngestError("f.csv: line 3: bad"), AUDIT_FLAGS) is None


def test_the_library_names_the_setting() -> None:
    with pytest.raises(IngestError, match=r"^`msg_dir` .*nothing: no such folder$"):
        from ingest.ros_types import read_msg_dir

        read_msg_dir(Path("nothing"))
    with pytest.raises(IngestError, match=r"pass `format`$"):
        ingest_sources([SAMPLES / "generate.py"], "auto", IngestOptions())


# ----------------------------------------------------------------------------- ingest


@pytest.fixture(scope="module")
def user_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An MCAP log recorded under other topic names (needs a topic map)."""
    log = tmp_path_factory.mktemp("user") / "user.mcap"
    write_user_log(log, paper_trace("paper-v2x-mixed", duration_s=5.0))
    return log


def test_ingest_tells_its_flags(tmp_path: Path, user_log: Path) -> None:
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00\x01garbage")
    line = error_line(*cli("ingest", junk, "--out", tmp_path / "a.parquet")[::2])
    assert line.startswith(f"{junk}: unknown input format (tried: ") and line.endswith("); pass --format")

    line = error_line(*cli("ingest", user_log, "--out", tmp_path / "b.parquet")[::2])
    assert line.endswith("; map them with --topic-map.") and "Topics in the log: /cav_0/gnss" in line
    missing = tmp_path / "nomap.toml"
    assert error_line(*cli("ingest", user_log, "--topic-map", missing, "--out", tmp_path / "c.parquet")[::2]) \
        == f"--topic-map {missing}: no such file"

    folder = tmp_path / "f"
    folder.mkdir()
    shutil.copy(user_log, folder / "x.mcap")
    assert error_line(*cli("ingest", folder, "--format", "mcap", "--out", tmp_path / "d.parquet")[::2]) \
        == f"{folder}: is a folder; the mcap format reads .mcap files (a ROS 2 bag folder is --format ros2bag)"
    assert error_line(*cli("ingest", folder, "--format", "ros2bag", "--out", tmp_path / "e.parquet")[::2]) == (
        f"{folder}: ROS 2 bag folder has no metadata.yaml (an interrupted recording?); its MCAP storage can be "
        f"read directly: --format mcap {folder / 'x.mcap'}")


def test_ingest_tells_msg_dir_mode_map_and_payload(tmp_path: Path) -> None:
    v2x = SAMPLES / "v2x"
    rec = tmp_path / "rec"
    shutil.copytree(v2x / "carma-ros1-accel-fdi", rec)
    (rec / "mode-map.toml").unlink()
    absent = tmp_path / "absent.toml"
    assert error_line(*cli("ingest", rec, "--format", "carma", "--mode-map", absent,
                           "--out", tmp_path / "a.parquet")[::2]) == f"--mode-map {absent}: no such file"
    assert error_line(*cli("ingest", v2x / "etsi-cam-replay", "--format", "etsi-cam", "--payload", "control",
                           "--out", tmp_path / "b.parquet")[::2]) == (
        "--payload 'control': expected one of acceleration, speed_command (no real V2X format carries the "
        "predecessor's control)")
    bag, tmap = tmp_path / "acme.ros2", tmp_path / "map.toml"
    write_acme_bag(bag, strip_definitions=True)  # a vendor type the bag does not define
    tmap.write_text(CAR_MAP)
    line = error_line(*cli("ingest", bag, "--topic-map", tmap, "--out", tmp_path / "c.parquet")[::2])
    assert line == (f"{bag}: topic /acme/car_state: message type acme_msgs/msg/CarState has no definition in the "
                    "log and is not registered; pass --msg-dir with a folder of <package>/msg/<Name>.msg files")
    nomsgs = tmp_path / "nomsgs"
    assert error_line(*cli("ingest", bag, "--topic-map", tmap, "--msg-dir", nomsgs,
                           "--out", tmp_path / "d.parquet")[::2]) == f"--msg-dir {nomsgs}: no such folder"


# ----------------------------------------------------------------------------- replay, report, simulate


@pytest.fixture(scope="module")
def nominal(tmp_path_factory: pytest.TempPathFactory) -> Trace:
    sc = BUILTIN_SCENARIOS["nominal-highway"].with_options(duration_s=10.0)
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s))


def test_replay_tells_mode_and_the_simulate_profile(tmp_path: Path, nominal: Trace) -> None:
    frame = nominal.frame.with_columns(pl.lit(None, dtype=pl.Int8).alias("mode_ref"))
    nomode = write_trace(Trace(frame, nominal.meta), tmp_path / "nomode.parquet")
    assert error_line(*cli("replay", nomode, "--out", tmp_path / "a.json")[::2]) == (
        f"{nomode}: no mode_ref in the trace (no infrastructure mode recorded); pass --mode to say which mode "
        "the platoon ran")
    lead = tmp_path / "lead.parquet"
    assert cli("ingest", SAMPLES / "epa" / "synurb.txt", "--out", lead)[0] == 0
    assert error_line(*cli("replay", lead, "--out", tmp_path / "b.json")[::2]) == (
        f"{lead}: the trace holds only the leader (vehicle 0): there is no follower to monitor; a leader-only "
        "trace is a drive profile for `forensic simulate --profile`")


def test_report_tells_trace_and_simulate_tells_record(tmp_path: Path, nominal: Trace) -> None:
    trace = write_trace(nominal, tmp_path / "t.parquet")
    findings = tmp_path / "f.json"
    assert cli("replay", trace, "--out", findings)[0] == 0
    absent = tmp_path / "none.parquet"
    assert error_line(*cli("report", findings, "--trace", absent)[::2]) == f"--trace {absent}: no such trace file"
    bad = tmp_path / "s.xyz"
    assert error_line(*cli("simulate", "paper-v2i-fdi", "--duration", "3", "--out", tmp_path / "s.parquet",
                           "--record", bad)[::2]) == (
        f"--record {bad}: cannot tell the log format from the name; use a name ending .mcap (MCAP, JSON "
        "channels), .bag (ROS 1 bag) or .ros2 / _ros2 (ROS 2 bag folder, sqlite3)")


def test_the_audit_records_the_ingest_flag_per_log(tmp_path: Path, user_log: Path) -> None:
    folder = tmp_path / "logs"
    folder.mkdir()
    shutil.copy(user_log, folder / "user.mcap")
    code, _, _ = cli("audit", folder, "--out", tmp_path / "out", "--workers", "1")
    assert code == 3  # no log could be audited
    (row,) = json.loads((tmp_path / "out" / "summary.json").read_text())["logs"]
    assert row["status"] == "error" and row["error"].endswith("; map them with --topic-map.")


# ----------------------------------------------------------------------------- limits


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The tiny recording as MCAP, ROS 1 bag, ROS 2 bag (file-compressed too), and a ROS 2 bag
    whose zstd storage file is a bomb (about 1 MB of stored bytes)."""
    root = tmp_path_factory.mktemp("limits")
    good = h.good_logs()
    mcap, bag = root / "t.mcap", root / "t.bag"
    mcap.write_bytes(good["mcap"])  # type: ignore[arg-type]
    bag.write_bytes(good["bag"])  # type: ignore[arg-type]
    files = dict(good["ros2z"])  # type: ignore[arg-type]
    (zstd,) = [n for n in files if n.endswith(".zstd")]
    files[zstd] = h.zstd_bomb(256 << 20)
    return {"mcap": mcap, "bag": bag, "ros2": h.write_folder(good["ros2"], root / "t.ros2"),  # type: ignore[arg-type]
            "ros2z": h.write_folder(good["ros2z"], root / "z.ros2"),  # type: ignore[arg-type]
            "bomb": h.write_folder(files, root / "bomb.ros2")}


def test_every_limit_has_an_ingest_flag() -> None:
    """Each limit setting is told as an option the ingest command has."""
    from dataclasses import fields

    import typer

    from forensic.cli import app

    assert set(LIMIT_FLAGS) == {f.name for f in fields(Limits)}
    assert all(INGEST_FLAGS[s] == f and AUDIT_FLAGS[s] == f for s, f in LIMIT_FLAGS.items())
    ingest = typer.main.get_command(app).commands["ingest"]  # type: ignore[attr-defined]
    assert set(LIMIT_FLAGS.values()) <= {o for p in ingest.params for o in p.opts}


def test_ingest_tells_its_limit_flags(tmp_path: Path, logs: dict[str, Path]) -> None:
    """The library names the limit (`max_chunk_bytes`), the ingest its flag: the lines are the
    ones the command printed when the library built the flag names itself."""
    epa = SAMPLES / "epa" / "synurb.txt"
    out = iter(tmp_path / f"o{k}.parquet" for k in range(100))
    for setting, flag in LIMIT_FLAGS.items():
        with pytest.raises(ConfigError, match=rf"^{setting}: expected a positive integer, got 0$") as lib:
            limits_from({setting: 0})
        assert lib.value.setting == setting
        for value in ("0", "-1"):
            assert error_line(*cli("ingest", epa, "--out", next(out), flag, value)[::2]) == \
                f"{flag}: expected a positive integer, got {value}"
    assert error_line(*cli("ingest", epa, "--out", next(out), "--max-line-bytes", "8")[::2]) == (
        f"{epa}: line 1 (byte offset 0): line longer than 8 bytes (no line break within --max-line-bytes); "
        "not a table of this format")
    mcap, bag, ros2, ros2z, bomb = (logs[k] for k in ("mcap", "bag", "ros2", "ros2z", "bomb"))
    cases = [
        ([mcap, "--max-chunk-bytes", "1000", "--strict"],
         f"{mcap}: byte 157: chunk record declares 1805 bytes, over --max-chunk-bytes 1000; skipped to the next "
         "intact chunk at byte 2002 (--strict)"),
        ([mcap, "--max-inflation", "1", "--strict"],
         f"{mcap}: byte 157, chunk 0: chunk skipped (limit: declares 8745 uncompressed bytes, over --max-inflation "
         "1 x 1761 stored bytes); 1 messages lost (channel 5: 1) (--strict)"),
        ([mcap, "--max-decompressed-bytes", "20000", "--strict"],
         f"{mcap}: byte 6613, chunk 6: chunk skipped (limit: declares 2055 uncompressed bytes, over the "
         "--max-decompressed-bytes budget (958 of 20000 bytes left)); 14 messages lost (/platoon/state: 6, "
         "/platoon/v2v_rx: 3, /platoon/v2i_rx: 3, /infrastructure/mode: 2) (--strict)"),
        ([bag, "--max-chunk-bytes", "1000", "--strict"],
         f"{bag}: bytes 4109..8935: chunk 0 at byte 4109 skipped (limit: declares 13860 uncompressed bytes, over "
         "--max-chunk-bytes 1000): /platoon/state: 63, /platoon/v2v_rx: 31, /platoon/v2i_rx: 42, "
         "/infrastructure/mode: 21, /platoon/meta: 1; 4826 bytes not read (158 messages lost; log times "
         "0..2000000000 ns) (--strict)"),
        ([bag, "--max-schema-fields", "1"],
         f"{bag}: topic /platoon/meta (connection 4): message definition forensic_msgs/PlatoonMeta has 11 field "
         "lines, over --max-schema-fields 1"),
        ([bag, "--max-schema-bytes", "10"],
         f"{bag}: topic /platoon/meta (connection 4): message definition forensic_msgs/PlatoonMeta is 239 bytes, "
         "over --max-schema-bytes 10"),
        ([ros2, "--max-schema-bytes", "10"],
         f"{ros2 / 't.ros2.db3'}: damaged bag: sqlite3 cannot read the database (IngestError: "
         f"{ros2 / 't.ros2.db3'}: table message_definitions: message definition forensic_msgs/msg/VehicleState "
         "is 260 bytes, over --max-schema-bytes 10)"),
        ([ros2z, "--max-decompressed-bytes", "10000"],
         f"{ros2z / 'z.ros2.db3.zstd'}: zstd file inflates to more than 10000 bytes (the --max-decompressed-bytes "
         "budget (10000 bytes left))"),
        ([bomb], f"{bomb / 'z.ros2.db3.zstd'}: zstd file inflates to more than 8411136 bytes (--max-inflation "
                 "1024 x 8214 stored bytes)"),
    ]
    for args, line in cases:
        assert error_line(*cli("ingest", *args[:1], "--out", next(out), *args[1:])[::2]) == line


def test_a_limit_warning_names_the_setting_in_the_trace_and_the_flag_on_the_terminal(
        tmp_path: Path, logs: dict[str, Path]) -> None:
    from forensic.trace import read_trace

    out = tmp_path / "t.parquet"
    code, _, err = cli("ingest", logs["mcap"], "--out", out, "--max-decompressed-bytes", "20000")
    assert code == 0, err
    shown = [line for line in err.splitlines() if line.startswith("  warning: ")]
    assert shown[0] == (
        "  warning: byte 6613, chunk 6: chunk skipped (limit: declares 2055 uncompressed bytes, over the "
        "--max-decompressed-bytes budget (958 of 20000 bytes left)); 14 messages lost (/platoon/state: 6, "
        "/platoon/v2v_rx: 3, /platoon/v2i_rx: 3, /infrastructure/mode: 2) (x1)")
    assert len(shown) == 5 and all("over the --max-decompressed-bytes budget" in line for line in shown)
    meta = read_trace(out).meta
    recorded = [w["message"] for w in meta["warnings"]] + [u["reason"] for u in meta["provenance"][0]["unread"]]
    assert sum("over the `max_decompressed_bytes` budget (958 of 20000 bytes left)" in m for m in recorded) == 12
    assert not any("--max" in m for m in recorded)


def test_the_audit_tells_limit_flags_per_log_and_its_findings_name_settings(
        tmp_path: Path, logs: dict[str, Path]) -> None:
    """An audit's per-log error tells the flag of ``forensic ingest`` (what to run by hand); the
    trace warnings its findings and incidents carry name the setting."""
    folder = tmp_path / "logs"
    folder.mkdir()
    shutil.copytree(logs["bomb"], folder / "bomb.ros2")
    data = h.good_logs()["mcap"]
    assert isinstance(data, bytes)
    (folder / "big.mcap").write_bytes(h.mcap_replace_chunk(data, 1, "", bytes(100), declared=1 << 30))
    code, _, err = cli("audit", folder, "--out", tmp_path / "out", "--workers", "1")
    assert code == 0, err
    rows = {r["name"].split("-")[0]: r for r in json.loads((tmp_path / "out" / "summary.json").read_text())["logs"]}
    assert rows["bomb.ros2"]["error"] == (
        f"{folder / 'bomb.ros2' / 'z.ros2.db3.zstd'}: zstd file inflates to more than 8411136 bytes "
        "(--max-inflation 1024 x 8214 stored bytes)")
    assert f"error: {rows['bomb.ros2']['error']}" in err.splitlines()
    log = tmp_path / "out" / "logs" / rows["big.mcap"]["name"]
    for doc in ("findings.json", "incidents.json"):
        text = (log / doc).read_text()
        assert "chunk skipped (limit: declares 1073741824 uncompressed bytes, over `max_inflation` 1024 x 100 " \
               "stored bytes)" in text and "--max-" not in text, doc
