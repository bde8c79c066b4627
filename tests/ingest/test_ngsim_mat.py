"""NGSIM I-80 platoon MAT-files: counts and spot values on the real files, sniffing, damage."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from forensic.errors import IngestError
from forensic.trace import read_trace, write_trace
from ingest.ngsim_mat import NgsimMatIngester, sniff_mat
from ingest.registry import IngestOptions, detect_format
from tests.ingest._paths import shared

ING = NgsimMatIngester()
FRAMES = {1: 240, 2: 369, 3: 369, 4: 379}


@pytest.mark.parametrize("lane", sorted(FRAMES))
def test_real_counts_and_ids(lane: int, tmp_path: Path) -> None:
    path = shared(f"ngsim_i80_platoons/lane_{lane}.mat")
    assert detect_format(path) == "ngsim-mat"
    trace = ING.ingest([path], IngestOptions())
    n = FRAMES[lane]
    assert trace.meta["provenance"][0]["rows"] == {"read": 5 * n, "kept": 5 * n, "rejected": {}}
    t = read_trace(write_trace(trace, tmp_path / "t.parquet"))
    assert t.vehicle_ids == [f"lane{lane}-veh{j}" for j in range(5)]
    f = t.frame
    assert f["t_ns"].max() == (n - 1) * 100_000_000
    assert f.filter(f["vehicle"] == 0)["gap_m"].null_count() == n
    assert any("front bumper to front bumper" in w["message"] for w in t.meta["warnings"])


def test_real_spot_values_lane1() -> None:
    path = shared("ngsim_i80_platoons/lane_1.mat")
    f = ING.ingest([path], IngestOptions()).frame
    first = f.filter(f["t_ns"] == 0).sort("vehicle")
    # cell 5 (leader) row 1: v 11.6586 m/s, a -0.006096; cell 4 headway 20.631912 m
    assert first["speed_mps"].to_list()[0] == pytest.approx(11.6586)
    assert first["accel_mps2"].to_list()[0] == pytest.approx(-0.006096)
    assert first["gap_m"].to_list()[1:] == pytest.approx([20.631912, 15.02664, 20.628864, 29.419296])
    assert first["pos_m"].to_list() == pytest.approx([0.0, -20.631912, -35.658552, -56.287416, -85.706712])
    assert first["speed_mps"].to_list()[4] == pytest.approx(9.168384)


def test_vehicle_length_option() -> None:
    path = shared("ngsim_i80_platoons/lane_1.mat")
    trace = ING.ingest([path], IngestOptions(extra={"vehicle_length_m": 4.5}))
    f = trace.frame.filter(trace.frame["t_ns"] == 0).sort("vehicle")
    assert f["gap_m"][1] == pytest.approx(20.631912 - 4.5)
    assert f["pos_m"][1] == pytest.approx(-20.631912)  # positions are front bumpers either way
    assert any("4.5 m" in w["message"] for w in trace.meta["warnings"])


def test_sniff_and_damage(tmp_path: Path) -> None:
    path = shared("ngsim_i80_platoons/lane_2.mat")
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


def test_replay_real_platoon(tmp_path: Path) -> None:
    path = shared("ngsim_i80_platoons/lane_1.mat")
    trace = tmp_path / "lane1.parquet"
    out = tmp_path / "lane1.json"
    subprocess.run(["forensic", "ingest", str(path), "--out", str(trace)], check=True, capture_output=True)
    run = subprocess.run(["forensic", "replay", str(trace), "--out", str(out), "--mode", "highway"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert json.loads(out.read_text())
