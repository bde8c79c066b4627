"""OpenACC on a 30-row excerpt written here (a fresh clone tests the reader without ../shared).

Three vehicles drive east at about 20 m/s, 0.1 s apart; the GNSS antennas sit 4 m
ahead of each bumper, so ``|P_i - P_{i+1}| - IVS_i`` is 4 m for every pair.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from forensic.errors import IngestError
from forensic.trace import read_trace, write_trace
from ingest.openacc import OpenAccIngester, sniff_openacc
from ingest.registry import IngestOptions, detect_format

ING = OpenAccIngester()
ROWS = 30
NAMES = ("LEAD", "MID", "TAIL")
OFFSET_M = 4.0


def excerpt_lines(rows: int = ROWS) -> list[str]:
    """The lines of a synthetic OpenACC file: preamble, header, ``rows`` data rows."""
    k = len(NAMES)
    header = ["Time"] + [f"{c}{i}" for i in range(1, k + 1) for c in ("Speed", "E", "N", "Lon", "Lat", "Alt")]
    header += [f"IVS{i}" for i in range(1, k)]
    lines = ["Date,8,10,2019", "Vehicle_order," + ",".join(NAMES) + ",", f"Number_of_vehicles,{k}", "ACC,1",
             "Distance_setting,S", ",".join(header)]
    t = 100.0 + 0.1 * np.arange(rows)
    speed = 20.0 + 0.5 * np.sin(0.3 * np.arange(rows))[:, None] * np.array([1.0, 0.9, 0.8])
    gaps = np.stack([12.0 + 0.1 * np.arange(rows), 15.0 - 0.05 * np.arange(rows)], axis=1)
    east_lead = 500.0 + np.concatenate([[0.0], np.cumsum(0.1 * speed[1:, 0])])
    east = np.stack([east_lead, east_lead - gaps[:, 0] - OFFSET_M,
                     east_lead - gaps[:, 0] - gaps[:, 1] - 2 * OFFSET_M], axis=1)
    for r in range(rows):
        cells = [f"{t[r]:.1f}"]
        for j in range(k):
            cells += [repr(float(speed[r, j])), repr(float(east[r, j])), "-140.0", "16.84", "46.89", "243.1"]
        cells += [repr(float(g)) for g in gaps[r]]
        lines.append(",".join(cells))
    return lines


@pytest.fixture
def excerpt(tmp_path: Path) -> Path:
    path = tmp_path / "openacc.csv"
    path.write_text("\n".join(excerpt_lines()) + "\n", encoding="utf-8")
    return path


def test_counts_spot_values_and_the_gnss_check(excerpt: Path, tmp_path: Path) -> None:
    assert detect_format(excerpt) == "openacc"
    trace = ING.ingest([excerpt], IngestOptions())
    rec = trace.meta["provenance"][0]
    assert rec["rows"] == {"read": ROWS, "kept": ROWS, "rejected": {}}
    assert trace.meta["warnings"] == []
    t = read_trace(write_trace(trace, tmp_path / "t.parquet"))
    assert t.n_vehicles == 3 and t.vehicle_ids == list(NAMES)
    f = t.frame
    lead = f.filter(f["vehicle"] == 0)
    assert lead["t_ns"][0] == 100_000_000_000 and lead["t_ns"][-1] == 102_900_000_000
    assert lead["pos_m"][0] == 0.0 and lead["gap_m"].null_count() == ROWS
    assert lead["speed_mps"][0] == pytest.approx(20.0)
    mid = f.filter(f["vehicle"] == 1)
    assert mid["gap_m"][-1] == pytest.approx(12.0 + 0.1 * (ROWS - 1))
    check = rec["gnss_check"]
    assert check["offsets_m"] == pytest.approx([OFFSET_M, OFFSET_M], abs=1e-6)
    assert check["ahead_fraction"] == [1.0, 1.0] and "bumper to bumper" in check["finding"]


def test_damaged_rows_are_counted_and_located(tmp_path: Path) -> None:
    lines = excerpt_lines()
    first = 6  # index of the first data line (file line 7)
    lines[first + 3] = "abc" + lines[first + 3][lines[first + 3].index(","):]   # bad cell
    lines[first + 5] = lines[first + 5] + ",1"                                  # one field too many
    lines[first + 8] = lines[first + 7]                                         # repeated time
    cells = lines[first + 10].split(",")
    cells[1] = "NaN"
    lines[first + 10] = ",".join(cells)                                         # a vehicle without speed
    damaged = tmp_path / "d.csv"
    damaged.write_text("\n".join(lines) + "\n", encoding="utf-8")
    trace = ING.ingest([damaged], IngestOptions())
    rows = trace.meta["provenance"][0]["rows"]
    assert rows == {"read": ROWS, "kept": ROWS - 4, "rejected": {"bad_cell": 2, "duplicate": 1, "nan": 1}}
    where = {w["reason"]: w["location"] for w in trace.meta["warnings"]}
    assert where == {"bad_cell": f"line {first + 4}", "duplicate": f"line {first + 9}", "nan": f"line {first + 11}"}
    assert {w["code"] for w in trace.meta["warnings"]} == {"bad_cell", "duplicate", "nan"}
    with pytest.raises(IngestError, match="strict refuses damaged input"):
        ING.ingest([damaged], IngestOptions(strict=True))


def test_sniffing_and_files_that_are_not_openacc(tmp_path: Path) -> None:
    lines = excerpt_lines()
    assert sniff_openacc("\n".join(lines).encode())
    assert not sniff_openacc(b"Time,Speed\n1,2\n")
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:7]) + "\n", encoding="utf-8")
    with pytest.raises(IngestError, match="1 valid rows"):
        ING.ingest([short], IngestOptions())
    noheader = tmp_path / "noheader.csv"
    noheader.write_text("\n".join(lines[:5] + lines[6:]) + "\n", encoding="utf-8")
    with pytest.raises(IngestError, match="not OpenACC"):
        ING.ingest([noheader], IngestOptions())
