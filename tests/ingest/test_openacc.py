"""JRC OpenACC CSV: counts, spot values and the IVS check on the real file, sniffing, damage."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from forensic.errors import IngestError
from forensic.trace import read_trace, write_trace
from ingest.openacc import OpenAccIngester, sniff_openacc
from ingest.registry import IngestOptions, detect_format
from tests.ingest._paths import shared

ING = OpenAccIngester()
REL = "openacc/zalazone_dynamic_part22.csv"


def test_real_counts_and_values(tmp_path: Path) -> None:
    path = shared(REL)
    assert detect_format(path) == "openacc"
    trace = ING.ingest([path], IngestOptions())
    rec = trace.meta["provenance"][0]
    assert rec["rows"] == {"read": 329, "kept": 323, "rejected": {"nan": 6}}
    t = read_trace(write_trace(trace, tmp_path / "t.parquet"))
    assert t.n_vehicles == 9 and t.vehicle_ids[0] == "SMART_TARGET" and t.vehicle_ids[8] == "AUDI_A4"
    f = t.frame
    assert f.height == 9 * 323
    lead = f.filter(f["vehicle"] == 0)
    assert lead["t_ns"][0] == 430_300_000_000 and lead["t_ns"][-1] == 462_800_000_000
    assert lead["speed_mps"][-1] == pytest.approx(8.147886904907411)
    assert lead["pos_m"][0] == 0.0 and lead["gap_m"].null_count() == 323
    last = f.filter(f["vehicle"] == 8)
    assert last["gap_m"][-1] == pytest.approx(9.162370719901066)
    check = rec["gnss_check"]
    assert check["ahead_fraction"] == [1.0] * 8
    assert check["offsets_m"][0] == pytest.approx(4.0596, abs=1e-3)
    assert max(check["offset_spread_m"]) < 1e-6 and "bumper to bumper" in check["finding"]


def test_sniff_and_bad_rows(tmp_path: Path) -> None:
    path = shared(REL)
    lines = path.read_text().splitlines()
    assert sniff_openacc(path.read_bytes()[:65536])
    assert not sniff_openacc(b"Time,Speed\n1,2\n")
    damaged = tmp_path / "d.csv"
    body = lines[:40]
    body[30] = "abc" + body[30][body[30].index(","):]
    body[31] = body[31] + ",1"
    body[33] = body[32]
    damaged.write_text("\n".join(body) + "\n")
    rows = ING.ingest([damaged], IngestOptions()).meta["provenance"][0]["rows"]
    assert rows == {"read": 34, "kept": 27, "rejected": {"bad_cell": 2, "duplicate": 1, "nan": 4}}
    with pytest.raises(IngestError, match="strict refuses damaged input"):
        ING.ingest([damaged], IngestOptions(strict=True))
    truncated = tmp_path / "t.csv"
    truncated.write_text("\n".join(lines[:7]) + "\n")
    with pytest.raises(IngestError, match=str(truncated)):
        ING.ingest([truncated], IngestOptions())
    noheader = tmp_path / "n.csv"
    noheader.write_text("\n".join(lines[:5] + lines[7:20]) + "\n")
    with pytest.raises(IngestError, match=str(noheader)):
        ING.ingest([noheader], IngestOptions())


def test_replay_real_platoon(tmp_path: Path) -> None:
    path = shared(REL)
    trace = tmp_path / "o.parquet"
    out = tmp_path / "o.json"
    subprocess.run(["forensic", "ingest", str(path), "--out", str(trace)], check=True, capture_output=True)
    run = subprocess.run(["forensic", "replay", str(trace), "--out", str(out), "--mode", "highway"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert json.loads(out.read_text())
