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

from forensic.app.flags import AUDIT_FLAGS, INGEST_FLAGS, REPLAY_FLAGS, tell, told
from forensic.errors import ConfigError, IngestError, UsageError
from forensic.profiles import builtin_profile
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, write_trace
from ingest.registry import IngestOptions, ingest_sources
from tests.app.conftest import SAMPLES, cli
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
