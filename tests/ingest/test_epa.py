"""EPA drive schedules: layouts without depending on header text, derivation, rejections,
and the real UDDS/HWFET numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from forensic.errors import IngestError
from forensic.trace import read_trace, write_trace
from ingest.epa import EpaIngester, derive, sniff_schedule
from ingest.registry import SNIFF_BYTES, IngestOptions
from tests.ingest._paths import EPA_BROKEN, EPA_URBAN, shared

ING = EpaIngester()
MPH = 0.44704


def ingest(path: Path, **options: object):
    return ING.ingest([path], IngestOptions(**options))


def schedule(trace) -> dict:
    return trace.meta["provenance"][0]["schedule"]


def test_sample_counts_and_spot_values(tmp_path: Path) -> None:
    raw = EPA_URBAN.read_bytes()
    assert b"\r\n" in raw and not raw.endswith(b"\n")
    trace = ingest(EPA_URBAN)
    assert trace.meta["provenance"][0]["rows"] == {"read": 481, "kept": 481, "rejected": {}}
    t = read_trace(write_trace(trace, tmp_path / "u.parquet"))
    assert t.vehicle_ids == ["SYNURB"] and t.n_vehicles == 1
    f = t.frame
    assert f["t_ns"][0] == 0 and f["t_ns"][-1] == 480 * 1_000_000_000
    assert f["gap_m"].null_count() == 481
    body = [ln.split("\t") for ln in raw.decode().split("\r\n")[2:]]
    assert f["speed_mps"].to_list() == [float(v) * MPH for _, v in body]
    s = schedule(trace)
    assert s["name"] == "SYNURB" and s["speed_unit"] == "mph"
    assert s["duration_s"] == 480.0
    assert s["speed_max_mph"] == pytest.approx(49.8)
    assert f["pos_m"][0] == 0.0 and f["pos_m"][-1] == pytest.approx(s["distance_m"])


def test_derivation_closed_form() -> None:
    t = np.array([0.0, 1.0, 2.0, 4.0])
    v = 3.0 * t  # constant acceleration 3 m/s^2, also over the uneven step
    a, x = derive(t, v)
    np.testing.assert_allclose(a, [3.0, 3.0, 3.0, 3.0])
    np.testing.assert_allclose(x, 1.5 * t**2)  # trapezoids are exact on a linear speed
    a2, _ = derive(np.array([0.0, 1.0, 2.0]), np.array([0.0, 2.0, 0.0]))
    np.testing.assert_allclose(a2, [2.0, 0.0, -2.0])  # central in the middle, one-sided at the ends


LAYOUTS = {
    "epa-tab": ("UDDS.TXT\tUrban Dynamometer Driving Schedule\r\nTest Time, secs\tTarget Speed, mph\r\n", "\t", "\r\n"),
    "epa-spaces": ("US06.TXT  US06 Supplemental FTP\nTest Time, secs  Target Speed, mph\n", "   ", "\n"),
    "squashed": ("TestTimesecs TargetSpeedmph\n", " ", "\n"),
    "csv-comments": ("# EPA New York City Cycle (NYCC)\n# one value per second\ntime_s,speed_mph\n", ",", "\n"),
    "no-header": ("", "\t", "\n"),
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("final_newline", [True, False])
def test_layouts(tmp_path: Path, layout: str, final_newline: bool) -> None:
    head, sep, eol = LAYOUTS[layout]
    rows = [(0, 0.0), (1, 2.5), (2, 6.0), (3, 9.5), (4, 12.0), (5, 12.0)]
    text = head + eol.join(f"{t}{sep}{v:g}" for t, v in rows) + (eol if final_newline else "")
    path = tmp_path / "cycle.dat"
    path.write_bytes(text.encode())
    assert sniff_schedule(path.read_bytes(), complete=True)
    trace = ingest(path)
    assert trace.meta["provenance"][0]["rows"] == {"read": 6, "kept": 6, "rejected": {}}
    assert trace.frame["speed_mps"].to_list() == [v * MPH for _, v in rows]
    expected_name = {"epa-tab": "UDDS", "epa-spaces": "US06", "csv-comments": "NYCC"}.get(layout, "CYCLE")
    assert trace.vehicle_ids == [expected_name]


def test_speed_unit_from_header(tmp_path: Path) -> None:
    path = tmp_path / "wltc.csv"
    path.write_text("time_s,speed_kmh km/h\n0,0\n1,36\n2,72\n")
    trace = ingest(path)
    assert schedule(trace)["speed_unit"] == "km/h"
    assert trace.frame["speed_mps"].to_list() == pytest.approx([0.0, 10.0, 20.0])


def test_broken_sample_each_reason() -> None:
    trace = ingest(EPA_BROKEN)
    assert trace.meta["provenance"][0]["rows"] == {"read": 42, "kept": 36, "rejected": {
        "bad_cell": 2, "duplicate": 1, "impossible_value": 1, "nan": 1, "non_monotonic": 1}}
    got = [(w["reason"], w["location"]) for w in trace.meta["warnings"]]
    assert got == [
        ("bad_cell", "line 8 (byte offset 117)"), ("bad_cell", "line 11 (byte offset 135)"),
        ("nan", "line 15 (byte offset 161)"), ("impossible_value", "line 18 (byte offset 181)"),
        ("duplicate", "line 24 (byte offset 220)"), ("non_monotonic", "line 29 (byte offset 258)"),
    ]
    raw = EPA_BROKEN.read_bytes()
    assert raw[117:123] == b"5\tfast" and raw[258:261] == b"3\t0"
    assert "3 fields" in trace.meta["warnings"][1]["message"]
    assert trace.frame["t_ns"].diff().drop_nulls().min() > 0
    with pytest.raises(IngestError, match=r"line 8 \(byte offset 117\): bad cell.*; strict refuses damaged input\)$"):
        ingest(EPA_BROKEN, strict=True)


def test_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.txt"
    empty.write_text("Test Time, secs\tTarget Speed, mph\n")
    with pytest.raises(IngestError, match="no data lines"):
        ingest(empty)
    one = tmp_path / "one.txt"
    one.write_text("0\t0\nx\ty\n")
    with pytest.raises(IngestError, match="1 valid samples, a drive needs at least 2"):
        ingest(one)
    prose = tmp_path / "prose.txt"
    prose.write_text("a\nb\nc\nd\n1 2\n3 4\n")
    with pytest.raises(IngestError, match=r"line 4 \(byte offset 6\): 4 text lines before the data"):
        ingest(prose)
    with pytest.raises(IngestError, match="one drive schedule at a time"):
        ING.ingest([EPA_URBAN, EPA_URBAN], IngestOptions())
    with pytest.raises(IngestError, match="do not apply"):
        ingest(EPA_URBAN, vehicle="1")
    with pytest.raises(IngestError, match="no such file"):
        ingest(tmp_path / "missing.txt")


def test_sniff_rejects_other_tables() -> None:
    assert not sniff_schedule(b"a,b,c\n1,2,3\n4,5,6\n", complete=True)
    assert not sniff_schedule(b"0\t0\n", complete=True)
    assert sniff_schedule(EPA_BROKEN.read_bytes()[:SNIFF_BYTES], complete=True)


# ---------------------------------------------------------------- real schedules

def test_real_udds() -> None:
    trace = ingest(shared("udds/uddscol.txt"))
    s = schedule(trace)
    assert trace.vehicle_ids == ["UDDS"]
    assert trace.meta["provenance"][0]["rows"] == {"read": 1370, "kept": 1370, "rejected": {}}
    assert trace.meta["provenance"][0]["sha256"] == "68fc8e9732ddad59fffa7124264a63fedbc31416501df650ebc34ed458d87105"
    assert s["duration_s"] == 1369.0
    assert round(s["distance_mi"], 2) == 7.45
    assert round(s["speed_max_mph"], 1) == 56.7


def test_real_hwfet() -> None:
    trace = ingest(shared("hwfet/hwfet.csv"))
    s = schedule(trace)
    assert trace.vehicle_ids == ["HWFET"]
    assert trace.meta["provenance"][0]["rows"] == {"read": 766, "kept": 766, "rejected": {}}
    assert s["duration_s"] == 765.0
    assert round(s["distance_mi"], 2) == 10.26
    assert round(s["speed_max_mph"], 1) == 59.9
