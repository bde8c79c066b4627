"""The common trace format: round trip, plain-reader access and each reader check."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from forensic.attacks import Attack
from forensic.errors import TraceFormatError
from forensic.profiles import highway_profile
from forensic.scenarios import Scenario
from forensic.simulator import simulate
from forensic.trace import (
    CONTRACT_COLUMNS,
    FORMAT_NAME,
    FORMAT_VERSION,
    METADATA_KEY,
    Trace,
    conform,
    new_metadata,
    read_metadata,
    read_trace,
    summarize,
    validate_frame,
    write_trace,
)


@pytest.fixture(scope="module")
def trace() -> Trace:
    sc = Scenario("t", "", n_vehicles=4, duration_s=2.0, seed=5,
                  attacks=(Attack("v2v", "dos", (2,), 1.0), Attack("v2i", "fdi", (3,), 1.5, mode=2)))
    return simulate(sc, highway_profile(5.0))


def _write_raw(frame: pl.DataFrame, path: Path, meta: dict | None) -> Path:
    """Write Parquet without the writer's checks (to build broken traces)."""
    kv = None if meta is None else {METADATA_KEY: json.dumps(meta)}
    frame.write_parquet(path, metadata=kv)
    return path


def test_round_trip(trace: Trace, tmp_path: Path) -> None:
    path = write_trace(trace, tmp_path / "sub" / "t.parquet")
    assert path == tmp_path / "sub" / "t.parquet"
    back = read_trace(path)
    assert back.path == path
    assert back.frame.equals(trace.frame)
    assert back.frame.schema == trace.frame.schema
    assert back.meta == trace.meta
    assert back.meta["format"] == FORMAT_NAME and back.meta["version"] == FORMAT_VERSION


def test_plain_readers(trace: Trace, tmp_path: Path) -> None:
    path = write_trace(trace, tmp_path / "t.parquet")
    df = pl.read_parquet(path)
    for name, dtype in CONTRACT_COLUMNS.items():
        assert df.schema[name] == dtype, name
    meta = json.loads(pq.read_metadata(path).metadata[METADATA_KEY.encode()])
    assert meta == trace.meta
    assert meta["platoon"]["vehicle_ids"] == ["cav-00", "cav-01", "cav-02", "cav-03"]
    assert [a["kind"] for a in meta["attacks"]] == ["dos", "fdi"]
    assert pq.read_table(path).num_rows == trace.frame.height


def test_conform_adds_nullable_columns_and_sorts() -> None:
    frame = pl.DataFrame({
        "t_ns": [1, 0, 0, 1], "vehicle": [1, 1, 0, 0], "vehicle_id": ["b", "b", "a", "a"],
        "pos_m": [0.0, 1.0, 20.0, 21.0], "speed_mps": [1.0] * 4, "accel_mps2": [0.0] * 4,
        "extra": [1, 2, 3, 4],
    })
    out = conform(frame)
    assert out.columns == [*CONTRACT_COLUMNS, "extra"]
    assert out["vehicle"].to_list() == [0, 0, 1, 1] and out["t_ns"].to_list() == [0, 1, 0, 1]
    assert out["gap_m"].null_count() == 4
    validate_frame(out, "x")
    with pytest.raises(TraceFormatError, match="lacks required columns"):
        conform(frame.drop("speed_mps"))


def _rows_of(frame: pl.DataFrame, vehicle: int) -> np.ndarray:
    return np.flatnonzero(frame["vehicle"].to_numpy() == vehicle)


def _set(frame: pl.DataFrame, column: str, row: int, value) -> pl.DataFrame:
    s = frame[column].to_list()
    s[row] = value
    return frame.with_columns(pl.Series(column, s, dtype=frame.schema[column]))


def _cases(frame: pl.DataFrame) -> list[tuple[str, pl.DataFrame, list[str]]]:
    r = int(_rows_of(frame, 2)[5])
    return [
        ("missing column", frame.drop("gap_m"), ["'gap_m'", "missing"]),
        ("wrong dtype", frame.with_columns(pl.col("speed_mps").cast(pl.Float32)), ["'speed_mps'", "Float32"]),
        ("wrong optional dtype", frame.with_columns(pl.col("truth_v2v").cast(pl.Int8)), ["'truth_v2v'"]),
        ("null", _set(frame, "pos_m", r, None), ["'pos_m'", f"row {r}"]),
        ("null id", _set(frame, "vehicle_id", r, None), ["'vehicle_id'", f"row {r}"]),
        ("nan", _set(frame, "speed_mps", r, float("nan")), ["'speed_mps'", "NaN", f"row {r}"]),
        ("nan gap", _set(frame, "gap_m", r, float("nan")), ["'gap_m'", "NaN", f"row {r}"]),
        ("hole", frame.filter(pl.col("vehicle") != 1), ["'vehicle'", "holes", "[0, 2, 3]"]),
        ("no leader", frame.filter(pl.col("vehicle") != 0), ["'vehicle'", "[1, 2, 3]"]),
        ("two ids", _set(frame, "vehicle_id", r, "intruder"),
         ["'vehicle_id'", "vehicle 2", "'intruder'", f"row {r}"]),
        ("repeated time", _set(frame, "t_ns", r, frame["t_ns"][r - 1]),
         ["t_ns", "vehicle 2", f"row {r}", "strictly increasing"]),
        ("backwards time", _set(frame, "t_ns", r, frame["t_ns"][r - 3]), ["t_ns", f"row {r}"]),
        ("implausible speed", _set(frame, "speed_mps", r, 150.0), ["'speed_mps'", "150.0", f"row {r}", "plausible"]),
        ("implausible accel", _set(frame, "accel_mps2", r, -80.0), ["'accel_mps2'", f"row {r}"]),
        ("implausible gap", _set(frame, "gap_m", r, 1e6), ["'gap_m'", f"row {r}"]),
        ("implausible v2v", _set(frame, "v2v_u_rx_mps2", r, 99.0), ["'v2v_u_rx_mps2'", f"row {r}"]),
        ("empty", frame.clear(), ["no rows"]),
    ]


def test_each_validation_error_names_file_and_place(trace: Trace, tmp_path: Path) -> None:
    frame = trace.frame
    cases = _cases(frame)
    assert len({c[0] for c in cases}) == len(cases)
    for name, broken, expected in cases:
        path = _write_raw(broken, tmp_path / f"{name.replace(' ', '-')}.parquet", trace.meta)
        with pytest.raises(TraceFormatError) as info:
            read_trace(path)
        msg = str(info.value)
        assert msg.startswith(f"{path}: "), (name, msg)
        for part in expected:
            assert part in msg, (name, part, msg)
        with pytest.raises(TraceFormatError) as info:
            validate_frame(broken, "where.parquet")
        assert str(info.value).startswith("where.parquet: ")
        # The writer refuses it too (after conforming), naming the output file.
        if name not in ("missing column", "wrong dtype", "wrong optional dtype"):
            out = tmp_path / "w" / f"{name.replace(' ', '-')}.parquet"
            with pytest.raises(TraceFormatError, match=re.escape(str(out))):
                write_trace(Trace(broken, trace.meta), out)


def test_valid_trace_passes(trace: Trace) -> None:
    validate_frame(trace.frame, "ok")
    # Unsorted vehicles are fine as long as each vehicle's times increase.
    validate_frame(trace.frame.sort("t_ns", "vehicle"), "ok")


@pytest.mark.parametrize(
    ("meta_change", "expected"),
    [
        ({"format": "other.trace"}, ["metadata format is 'other.trace'", "'forensic.trace'"]),
        ({"format": None}, ["metadata format is None"]),
        ({"version": 3}, ["version 3 is not readable", "1..2"]),
        ({"version": 0}, ["version 0 is not readable"]),
        ({"version": "1"}, ["version '1' is not readable"]),
        ({"version": None}, ["version None is not readable"]),
    ],
)
def test_metadata_errors(trace: Trace, tmp_path: Path, meta_change: dict, expected: list[str]) -> None:
    path = _write_raw(trace.frame, tmp_path / "m.parquet", trace.meta | meta_change)
    with pytest.raises(TraceFormatError) as info:
        read_trace(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    for part in expected:
        assert part in msg


def test_not_a_trace(trace: Trace, tmp_path: Path) -> None:
    text = tmp_path / "notes.parquet"
    text.write_text("t_ns,vehicle\n0,0\n")
    with pytest.raises(TraceFormatError, match=rf"^{re.escape(str(text))}: not a Parquet trace"):
        read_trace(text)
    bare = _write_raw(trace.frame, tmp_path / "bare.parquet", None)
    with pytest.raises(TraceFormatError, match=rf"^{re.escape(str(bare))}: Parquet file has no 'forensic.trace' metadata"):
        read_trace(bare)
    garbled = tmp_path / "garbled.parquet"
    trace.frame.write_parquet(garbled, metadata={METADATA_KEY: "{not json"})
    with pytest.raises(TraceFormatError, match=rf"^{re.escape(str(garbled))}: metadata is not valid JSON"):
        read_metadata(garbled)
    missing = tmp_path / "absent.parquet"
    with pytest.raises(TraceFormatError, match=rf"^{re.escape(str(missing))}: no such trace file"):
        read_trace(missing)
    with pytest.raises(TraceFormatError, match=rf"^{re.escape(str(tmp_path))}: is a folder, expected a trace file"):
        read_trace(tmp_path)  # a directory is named as such, not as missing


def test_new_metadata_and_summary(trace: Trace, tmp_path: Path) -> None:
    meta = new_metadata(["a", "b"], None, [], warnings=[{"message": "w"}], extra={"x": 1})
    assert meta["format"] == FORMAT_NAME and meta["version"] == FORMAT_VERSION
    assert meta["platoon"] == {"vehicle_ids": ["a", "b"], "model": None, "v2v_loss_policy": "hold"}
    assert meta["x"] == 1 and meta["attacks"] is None
    summary = summarize(read_trace(write_trace(trace, tmp_path / "s.parquet")))
    assert summary["n_vehicles"] == 4 and summary["rows"] == 4 * 21
    assert summary["duration_s"] == pytest.approx(2.0)
    assert summary["sample_rate_hz"] == pytest.approx(10.0)
    assert summary["truth_attack_onsets"] == [
        {"vehicle": 2, "channel": "v2v", "from_s": 1.0},
        {"vehicle": 3, "channel": "v2i", "from_s": 1.5},
    ]
    by_index = {v["index"]: v for v in summary["vehicles"]}
    assert by_index[2]["v2v_messages"] == 10  # DoS from 1 s: samples 0..9 only
    assert by_index[0]["v2v_messages"] == 0
    json.dumps(summary)


def test_grouped_frames_get_the_messages_of_the_whole_frame_checks(trace: Trace) -> None:
    """A frame grouped by vehicle is checked one vehicle at a time (no column of the log's
    length): the same first row and message as the whole-frame window checks."""
    frame = trace.frame
    for name, broken, _ in _cases(frame):
        if name not in ("two ids", "repeated time", "backwards time"):
            continue
        with pytest.raises(TraceFormatError) as fast:
            validate_frame(broken, "w.parquet")
        with pytest.raises(TraceFormatError) as whole:
            validate_frame(broken.with_row_index("__row"), "w.parquet", row_col="__row")
        assert str(fast.value) == str(whole.value), name
    # Two faults of one kind in different vehicles: the first in frame order is named.
    r1, r2 = int(_rows_of(frame, 1)[7]), int(_rows_of(frame, 3)[2])
    twice = _set(_set(frame, "vehicle_id", r2, "x"), "vehicle_id", r1, "y")
    with pytest.raises(TraceFormatError, match=f"vehicle 1 .*'y' at row {r1}"):
        validate_frame(twice, "w.parquet")
