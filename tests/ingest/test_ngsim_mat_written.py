"""NGSIM I-80 platoon MAT-files written here with scipy.io.savemat (a fresh clone tests the
reader without ../shared): counts, spot values, ids, the length option, damage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from forensic.errors import IngestError
from forensic.trace import read_trace, write_trace
from ingest.ngsim_mat import NgsimMatIngester, sniff_mat
from ingest.registry import IngestOptions, detect_format

ING = NgsimMatIngester()
N = 40  # frames at 10 Hz
CARS = 5


def cells(frames: int = N) -> list[np.ndarray]:
    """Cell 1 is the rear car, cell 5 the leader: ``[v m/s, a m/s^2, Space_Headway m]``."""
    k = np.arange(frames)
    out = []
    for i in range(CARS):
        v = 10.0 + 0.1 * i + 0.02 * k
        a = np.full(frames, 0.2)
        h = 15.0 + i + 0.01 * k
        out.append(np.stack([v, a, h], axis=1))
    return out


def write_mat(path: Path, items: list[np.ndarray], compress: bool = True) -> Path:
    cell = np.empty((len(items), 1), dtype=object)
    for i, arr in enumerate(items):
        cell[i, 0] = arr
    scipy.io.savemat(str(path), {"data2save": cell}, do_compression=compress)
    return path


@pytest.mark.parametrize("compress", [True, False])
def test_counts_ids_and_spot_values(tmp_path: Path, compress: bool) -> None:
    path = write_mat(tmp_path / "lane_3.mat", cells(), compress)
    assert detect_format(path) == "ngsim-mat"
    trace = ING.ingest([path], IngestOptions())
    assert trace.meta["provenance"][0]["rows"] == {"read": CARS * N, "kept": CARS * N, "rejected": {}}
    t = read_trace(write_trace(trace, tmp_path / "t.parquet"))
    assert t.vehicle_ids == [f"lane3-veh{j}" for j in range(CARS)]
    f = t.frame
    assert f["t_ns"].max() == (N - 1) * 100_000_000
    first = f.filter(f["t_ns"] == 0).sort("vehicle")
    # trace vehicle 0 = cell 5 (leader): v = 10.4; vehicle j's gap = cell (5 - j)'s headway
    assert first["speed_mps"].to_list() == pytest.approx([10.4, 10.3, 10.2, 10.1, 10.0])
    assert first["accel_mps2"].to_list() == pytest.approx([0.2] * CARS)
    assert first["gap_m"].to_list()[1:] == pytest.approx([18.0, 17.0, 16.0, 15.0])
    assert first["pos_m"].to_list() == pytest.approx([0.0, -18.0, -35.0, -51.0, -66.0])
    assert f.filter(f["vehicle"] == 0)["gap_m"].null_count() == N
    assert any("front bumper to front bumper" in w["message"] for w in t.meta["warnings"])


def test_vehicle_length_option(tmp_path: Path) -> None:
    path = write_mat(tmp_path / "lane_1.mat", cells())
    trace = ING.ingest([path], IngestOptions(extra={"vehicle_length_m": 4.5}))
    f = trace.frame.filter(trace.frame["t_ns"] == 0).sort("vehicle")
    assert f["gap_m"][1] == pytest.approx(18.0 - 4.5) and f["pos_m"][1] == pytest.approx(-18.0)
    assert any("4.5 m" in w["message"] for w in trace.meta["warnings"])


def test_bad_rows_are_counted_and_located(tmp_path: Path) -> None:
    items = cells()
    items[0][7, 0] = np.nan        # rear car, frame 8: NaN speed
    items[2][12, 1] = 80.0         # car 3, frame 13: impossible acceleration
    path = write_mat(tmp_path / "x.mat", items)
    trace = ING.ingest([path], IngestOptions())
    rows = trace.meta["provenance"][0]["rows"]
    assert rows["read"] == CARS * N and rows["rejected"]["nan"] == 1 and rows["rejected"]["impossible_value"] == 1
    where = {w["reason"]: w["location"] for w in trace.meta["warnings"] if w.get("reason") in ("nan", "impossible_value")}
    assert where == {"nan": "data2save{1} row 8", "impossible_value": "data2save{3} row 13"}
    assert rows["kept"] + sum(rows["rejected"].values()) == rows["read"]
    with pytest.raises(IngestError, match="strict refuses damaged input"):
        ING.ingest([path], IngestOptions(strict=True))


def test_sniffing_and_damage(tmp_path: Path) -> None:
    path = write_mat(tmp_path / "lane_2.mat", cells())
    data = path.read_bytes()
    assert sniff_mat(data[:65536])
    assert not sniff_mat(b"MATLAB 5.0 MAT-file" + b" " * 200)
    truncated = tmp_path / "lane_9.mat"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(IngestError, match=str(truncated)):
        ING.ingest([truncated], IngestOptions())
    corrupt = tmp_path / "corrupt.mat"
    corrupt.write_bytes(data[:200] + bytes(len(data) - 200))
    with pytest.raises(IngestError, match=str(corrupt)):
        ING.ingest([corrupt], IngestOptions())
    other = tmp_path / "other.mat"
    scipy.io.savemat(str(other), {"x": np.zeros((3, 3))})
    with pytest.raises(IngestError, match="no variable 'data2save'"):
        ING.ingest([other], IngestOptions())
    ragged = write_mat(tmp_path / "ragged.mat", [cells()[0], cells(N - 1)[1]])
    with pytest.raises(IngestError, match="share frames"):
        ING.ingest([ragged], IngestOptions())
