"""NGSIM ingester: exact counts and spot values on the samples, every rejection reason,
platoon chains and the gap convention, selection errors."""

from __future__ import annotations

import csv
import hashlib
import shutil
from pathlib import Path

import polars as pl
import pytest

from forensic.errors import IngestError
from forensic.trace import read_trace, write_trace
from ingest.ngsim import NgsimIngester, list_platoons, parse_ref, read_layout
from ingest.registry import IngestOptions
from tests.ingest._paths import NGSIM_BROKEN, NGSIM_CSV, NGSIM_TEXT

BASE_MS = 1_113_433_036_100  # Global_Time of frame 0 in the samples (samples/generate.py)
ING = NgsimIngester()


def ingest(path: Path, **options: object):
    return ING.ingest([path], IngestOptions(**options))


def rows_of(trace) -> dict:
    return trace.meta["provenance"][0]["rows"]


def csv_rows(path: Path) -> list[dict[str, str]]:
    """The sample parsed independently with the csv module (thousands separators removed)."""
    with open(path, newline="") as handle:
        return [{k: v.replace(",", "") for k, v in r.items()} for r in csv.DictReader(handle)]


# ---------------------------------------------------------------- layouts and parsing

def test_layouts() -> None:
    assert read_layout(NGSIM_CSV).name == "csv-25"
    assert read_layout(NGSIM_CSV).has_location
    assert read_layout(NGSIM_TEXT).name == "text-18"
    assert not read_layout(NGSIM_TEXT).has_location


def test_vehicle_csv_counts_and_every_value(tmp_path: Path) -> None:
    trace = ingest(NGSIM_CSV, vehicle="130")
    assert rows_of(trace) == {"read": 120, "kept": 120, "rejected": {}}
    assert trace.meta["warnings"] == []
    out = write_trace(trace, tmp_path / "t.parquet")
    t = read_trace(out)
    assert t.n_vehicles == 1 and t.vehicle_ids == ["130"]
    f = t.frame
    assert f["vehicle"].unique().to_list() == [0]
    assert f["gap_m"].null_count() == 120
    assert f["v2v_u_rx_mps2"].null_count() == 120 and f["v2i_mode_rx"].null_count() == 120
    assert f["t_ns"][0] == (BASE_MS + 100 * 1000) * 1_000_000
    assert f["t_ns"].diff().drop_nulls().unique().to_list() == [100_000_000]
    ref = sorted((r for r in csv_rows(NGSIM_CSV) if r["Vehicle_ID"] == "130"), key=lambda r: int(r["Global_Time"]))
    assert [int(r["Global_Time"]) * 1_000_000 for r in ref] == f["t_ns"].to_list()
    assert [float(r["Local_Y"]) * 0.3048 for r in ref] == f["pos_m"].to_list()  # includes "1,0xx.xxx" cells
    assert [float(r["v_Vel"]) * 0.3048 for r in ref] == f["speed_mps"].to_list()
    assert [float(r["v_Acc"]) * 0.3048 for r in ref] == f["accel_mps2"].to_list()
    assert f["pos_m"].max() > 1000 * 0.3048  # some positions were written with a separator


def test_legacy_text_matches_csv() -> None:
    text = ingest(NGSIM_TEXT, vehicle="130").frame
    csv_ = ingest(NGSIM_CSV, vehicle="130").frame
    assert text.height == 80
    common = csv_.join(text.select("t_ns"), on="t_ns", how="semi")
    assert common.select("t_ns", "pos_m", "speed_mps", "accel_mps2").equals(
        text.select("t_ns", "pos_m", "speed_mps", "accel_mps2"))


def test_lane_changer_keeps_all_its_rows() -> None:
    trace = ingest(NGSIM_TEXT, vehicle="120")
    assert rows_of(trace) == {"read": 80, "kept": 80, "rejected": {}}
    assert trace.meta["provenance"][0]["selection"]["lane_ids"] == [2, 3]


def test_reused_id_is_ambiguous_then_qualified() -> None:
    with pytest.raises(IngestError, match=r"names 2 trajectories.*i-80:140@1113433136100 \(40 rows\), "
                                          r"i-80:140@1113434336100 \(40 rows\)"):
        ingest(NGSIM_CSV, vehicle="140")
    later = ingest(NGSIM_CSV, vehicle="i-80:140@1113434336100")
    assert rows_of(later) == {"read": 80, "kept": 40, "rejected": {"other_trajectory": 40}}
    assert later.frame["t_ns"][0] == (BASE_MS + 1_200_000 + 100_000) * 1_000_000
    # A time inside the trajectory selects it too.
    assert ingest(NGSIM_CSV, vehicle="i-80:140@1113433137000").frame.height == 40


# ---------------------------------------------------------------- platoons

def test_longest_chains() -> None:
    chains = list_platoons(NGSIM_CSV)
    assert [(c.vehicle_ids, c.lane, c.location) for c in chains] == [
        ((101, 104, 107, 110, 113, 116, 120), 2, "i-80"),
        ((102, 105, 108, 120), 3, "i-80"),
    ]
    assert chains[0].leader_ref == "i-80:101@1113433136100"
    assert chains[0].duration_s == pytest.approx(6.4)
    text = list_platoons(NGSIM_TEXT)
    assert text[0].vehicle_ids == (101, 104, 107, 110, 113, 116)
    assert text[0].leader_ref == "101@1113433136100"


def test_platoon_default_is_the_longest_chain() -> None:
    trace = ingest(NGSIM_CSV, platoon="101")
    assert trace.vehicle_ids == ["101", "104", "107", "110", "113", "116", "120"]
    assert rows_of(trace) == {"read": 833, "kept": 455,
                              "rejected": {"duplicate": 3, "outside_platoon_frames": 375}}
    sel = trace.meta["provenance"][0]["selection"]
    assert (sel["t_first_ms"], sel["t_last_ms"], sel["frames"]) == (BASE_MS + 105_500, BASE_MS + 111_900, 65)
    f = trace.frame
    assert f.group_by("vehicle").len().sort("vehicle")["len"].to_list() == [65] * 7
    assert f.filter(pl.col("vehicle") == 0)["gap_m"].null_count() == 65
    assert f.filter(pl.col("vehicle") > 0)["gap_m"].null_count() == 0


def test_platoon_length_and_gap_convention() -> None:
    trace = ingest(NGSIM_CSV, platoon="101", length=6)
    assert trace.vehicle_ids == ["101", "104", "107", "110", "113", "116"]
    assert rows_of(trace) == {"read": 713, "kept": 660,
                              "rejected": {"duplicate": 3, "outside_platoon_frames": 50}}
    ref = {(r["Vehicle_ID"], r["Frame_ID"]): r for r in csv_rows(NGSIM_CSV)}
    f = trace.frame
    ids = trace.vehicle_ids
    for i in range(1, 6):
        rows = f.filter(pl.col("vehicle") == i)
        for t_ns, gap in zip(rows["t_ns"], rows["gap_m"], strict=True):
            frame = str((t_ns // 1_000_000 - BASE_MS) // 100)
            own, pred = ref[(ids[i], frame)], ref[(ids[i - 1], frame)]
            assert own["Preceding"] == ids[i - 1]
            # Bumper to bumper: front-to-front Space_Headway minus the predecessor's length.
            assert gap == float(own["Space_Headway"]) * 0.3048 - float(pred["v_length"]) * 0.3048
    truck_follower = f.filter(pl.col("vehicle") == 5)["gap_m"]  # 116 behind the 45 ft truck 113
    assert truck_follower.max() < 8.0


def test_platoon_legacy_text() -> None:
    trace = ingest(NGSIM_TEXT, platoon="101")
    assert trace.vehicle_ids == ["101", "104", "107", "110", "113", "116"]
    assert rows_of(trace) == {"read": 470, "kept": 420, "rejected": {"outside_platoon_frames": 50}}


def test_platoon_errors() -> None:
    with pytest.raises(IngestError, match="longest chain is 7 vehicles"):
        ingest(NGSIM_CSV, platoon="101", length=8)
    with pytest.raises(IngestError, match="at least 2 vehicles"):
        ingest(NGSIM_CSV, platoon="101", length=1)
    with pytest.raises(IngestError, match="no vehicle follows it"):
        ingest(NGSIM_CSV, platoon="130")
    with pytest.raises(IngestError, match="no such vehicle"):
        ingest(NGSIM_CSV, platoon="999")
    with pytest.raises(IngestError, match="^ngsim: length needs platoon LEADER$"):
        ingest(NGSIM_CSV, vehicle="130", length=3)
    with pytest.raises(IngestError, match="either vehicle or platoon"):
        ingest(NGSIM_CSV, vehicle="130", platoon="101")


def test_no_selection_lists_the_longest_chains() -> None:
    with pytest.raises(IngestError) as err:
        ingest(NGSIM_CSV)
    msg = str(err.value)
    assert str(NGSIM_CSV) in msg and "choose vehicle ID" in msg and "--" not in msg
    assert "platoon i-80:101@1113433136100: 7 vehicles [101, 104, 107, 110, 113, 116, 120]" in msg
    assert "\n" not in msg
    # the CLI names its flags instead
    flags = {"vehicle": "--vehicle", "platoon": "--platoon", "length": "--length"}
    with pytest.raises(IngestError) as err:
        ingest(NGSIM_CSV, names=flags)
    assert "choose --vehicle ID (one leader drive) or --platoon LEADER [--length N]" in str(err.value)
    assert "--platoon i-80:101@1113433136100: 7 vehicles" in str(err.value)


def test_vehicle_errors(tmp_path: Path) -> None:
    with pytest.raises(IngestError, match="no such vehicle"):
        ingest(NGSIM_CSV, vehicle="999")
    with pytest.raises(IngestError, match="expected an NGSIM Vehicle_ID"):
        ingest(NGSIM_CSV, vehicle="car-1")
    with pytest.raises(IngestError, match="one file at a time"):
        ING.ingest([NGSIM_CSV, NGSIM_TEXT], IngestOptions(vehicle="130"))
    assert parse_ref("us-101:12@5", "--vehicle").location == "us-101"


# ---------------------------------------------------------------- rejections, by reason

@pytest.mark.parametrize(("vehicle", "rows"), [
    ("201", {"read": 82, "kept": 77, "rejected": {"bad_cell": 3, "duplicate": 1, "nan": 1}}),
    ("202", {"read": 81, "kept": 77, "rejected": {"bad_cell": 2, "impossible_value": 1, "non_monotonic": 1}}),
    ("203", {"read": 82, "kept": 79, "rejected": {"bad_cell": 2, "duplicate": 1}}),
])
def test_broken_sample_vehicle_accounting(vehicle: str, rows: dict) -> None:
    trace = ingest(NGSIM_BROKEN, vehicle=vehicle)
    assert rows_of(trace) == rows
    assert rows["read"] == rows["kept"] + sum(rows["rejected"].values())


def test_broken_sample_platoon_and_each_warning() -> None:
    trace = ingest(NGSIM_BROKEN, platoon="201")
    assert rows_of(trace) == {"read": 243, "kept": 156, "rejected": {
        "bad_cell": 5, "duplicate": 2, "impossible_value": 1, "nan": 1, "non_monotonic": 1,
        "outside_platoon_frames": 77}}
    assert trace.meta["provenance"][0]["selection"]["frames"] == 52
    found = {(w["reason"], w["location"]): w["message"] for w in trace.meta["warnings"]}
    expected = {
        ("bad_cell", "line 18"): "v_Vel = 'abc' is not a number",
        ("bad_cell", "line 25"): "Local_Y = '1,23,4.5' is not a number (thousands separators",
        ("nan", "line 32"): "NaN: v_Vel = 'NaN'",
        ("impossible_value", "line 39"): "v_Vel = '-30.00' (-9.144 m/s in SI), expected 0..100 m/s",
        ("bad_cell", "line 77"): "fewer fields than the header's 25",
        ("bad_cell", "line 83"): "more fields than the header's 25",
        ("bad_cell", "line 94"): "Vehicle_ID = 'x7' is not an integer",
        ("duplicate", "line 243"): "duplicate row: repeats line 47",
        ("duplicate", "line 244"): "conflicting duplicate: differs from line 52",
        ("non_monotonic", "line 66"): "Frame_ID 520 at Global_Time 1113373088200 ms does not exceed",
    }
    for key, text in expected.items():
        assert key in found, (key, sorted(found))
        assert text in found[key], found[key]
    assert all(w["source"] == str(NGSIM_BROKEN) for w in trace.meta["warnings"])


def test_strict_refuses_damage() -> None:
    with pytest.raises(IngestError, match=r"line 18: bad cell: v_Vel = 'abc'.*; strict refuses damaged input\)$"):
        ingest(NGSIM_BROKEN, vehicle="202", strict=True)
    assert ingest(NGSIM_CSV, vehicle="130", strict=True).frame.height == 120


def _edit_csv(tmp_path: Path, edit) -> Path:
    lines = NGSIM_BROKEN.read_text().splitlines()
    out = tmp_path / "edited.csv"
    out.write_text("\n".join(edit(lines)) + "\n")
    return out


def test_thousands_separators_and_empty_cells(tmp_path: Path) -> None:
    def edit(lines: list[str]) -> list[str]:
        cells = lines[1].split(",")  # 201 @ 500
        cells[5] = '"1,120.500"'      # Local_Y with a well-formed separator
        lines[1] = ",".join(cells)
        cells = lines[4].split(",")   # 201 @ 501
        cells[11] = ""                # empty v_Vel
        lines[4] = ",".join(cells)
        return lines
    trace = ingest(_edit_csv(tmp_path, edit), vehicle="201")
    assert trace.frame["pos_m"][0] == 1120.5 * 0.3048
    assert rows_of(trace)["rejected"]["bad_cell"] == 4
    assert any("v_Vel is empty" in w["message"] and w["location"] == "line 5" for w in trace.meta["warnings"])


def test_all_rows_rejected_is_an_error(tmp_path: Path) -> None:
    def edit(lines: list[str]) -> list[str]:
        return [ln if not ln.startswith("203,") else ln.replace(",us-101", ",") for ln in lines]
    with pytest.raises(IngestError, match=r"vehicle 203: no valid rows \(82 rows read"):
        ingest(_edit_csv(tmp_path, edit), vehicle="203")


def test_unclosed_quote_names_line_and_offset(tmp_path: Path) -> None:
    def edit(lines: list[str]) -> list[str]:
        lines[10] = lines[10].replace(",6.", ',"6.', 1)
        return lines
    path = _edit_csv(tmp_path, edit)
    offset = sum(len(ln) + 1 for ln in path.read_text().splitlines()[:10])
    with pytest.raises(IngestError, match=rf"line 11 \(byte offset {offset}\): a quoted cell is never closed"):
        ingest(path, vehicle="201")


def test_legacy_text_bad_lines(tmp_path: Path) -> None:
    lines = NGSIM_TEXT.read_text().splitlines()
    first_130 = next(i for i, ln in enumerate(lines) if ln.split()[0] == "130")
    lines[first_130] = " ".join(lines[first_130].split()[:17])          # 17 fields
    second = next(i for i, ln in enumerate(lines) if i > first_130 and ln.split()[0] == "130")
    lines[second] = lines[second].replace(" 2  ", " two ", 1)            # v_Class: not parsed
    third = next(i for i, ln in enumerate(lines) if i > second and ln.split()[0] == "130")
    tokens = lines[third].split()
    tokens[11] = "4x.1"                                                   # v_Vel
    lines[third] = "   ".join(tokens)
    lines.insert(5, "")                                                   # blank line: not a row
    path = tmp_path / "t.txt"
    path.write_text("\n".join(lines) + "\n")
    trace = ingest(path, vehicle="130")
    assert rows_of(trace) == {"read": 80, "kept": 78, "rejected": {"bad_cell": 2}}
    messages = [w["message"] for w in trace.meta["warnings"]]
    assert any("line has 17 fields, expected 18" in m for m in messages)
    assert any("v_Vel = '4x.1' is not a number" in m for m in messages)


def test_inputs_are_left_untouched(tmp_path: Path) -> None:
    folder = tmp_path / "evidence"
    folder.mkdir()
    src = folder / "t.csv"
    shutil.copy(NGSIM_BROKEN, src)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()
    trace = ingest(src, platoon="201")
    assert sorted(p.name for p in folder.iterdir()) == ["t.csv"]
    assert hashlib.sha256(src.read_bytes()).hexdigest() == digest
    assert trace.meta["provenance"][0]["sha256"] == digest
    assert trace.meta["provenance"][0]["producer"] == "ingest.ngsim"
