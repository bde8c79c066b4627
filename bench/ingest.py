"""Benchmark: NGSIM ingest throughput and peak memory against a bare polars CSV -> Parquet.

Usage: ``python bench/ingest.py [--rows N] [--keep DIR]``. Writes a synthetic NGSIM CSV of
at least ``N`` rows (default 10 million, about the size of the real 1.5 GB file) into a
temporary folder (never into the repository), then runs each measurement in its own child
process and reads that child's peak resident memory from ``os.wait4``:

- ``polars-bare``: ``scan_csv(schema=...)`` -> ``sink_parquet`` of the whole file, the floor;
- ``ngsim-vehicle``: ``forensic ingest --vehicle ID`` (one streaming pass, then the selection);
- ``ngsim-platoon``: ``forensic ingest --platoon ID`` (follow graph pass + selection pass);
- ``ngsim-list``: ``--list-platoons`` (follow graph pass and the chain search over the file).

Rows/s are data rows of the file over wall time. Other formats add measurements through
:data:`EXTRA_MEASUREMENTS` (see :func:`extra_measurements`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEADER = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "O_Zone", "D_Zone",
    "Int_ID", "Section_ID", "Direction", "Movement", "Preceding", "Following", "Space_Headway",
    "Time_Headway", "Location",
)
INT_COLUMNS = {"Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "v_Class", "Lane_ID", "O_Zone",
               "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement", "Preceding", "Following"}
BASE_MS = 1_113_433_036_100
LANES = 6
ENTRY_STEP_FRAMES = 40  # a vehicle enters each lane every 4 s
#: The brief's bound for the full 1.5 GB file.
PEAK_LIMIT_MB = 1024.0


@dataclass(frozen=True)
class Measurement:
    """One child-process measurement.

    Attributes:
        name: what ran.
        seconds: wall time in s.
        peak_mb: peak resident memory of the child in MiB.
        units: items processed (rows, messages).
        unit: what ``units`` counts.
        detail: a short note (what was selected, output size).
    """

    name: str
    seconds: float
    peak_mb: float
    units: int
    unit: str
    detail: str = ""

    @property
    def rate(self) -> float:
        return self.units / self.seconds if self.seconds > 0 else math.inf


@dataclass(frozen=True)
class Synthetic:
    """Which vehicles the synthetic file holds (for choosing selections)."""

    path: Path
    rows: int
    vehicles: int
    bytes: int


def write_synthetic_ngsim(path: Path, min_rows: int, batch_vehicles: int = 1500) -> Synthetic:
    """Write a synthetic 25-column NGSIM CSV of at least ``min_rows`` rows.

    Six lanes; a vehicle enters each lane every 4 s and stays 60..90 s, all driving the same
    wave ``v = 40 + 3 sin(2 pi t / 12 s)`` ft/s, each following the previous entrant of its
    lane while that one is still present. Deterministic (no random numbers). Runs in a child
    process (:func:`generate`) so that the measuring parent stays small: Linux children
    inherit the parent's peak RSS as the floor of their own ``ru_maxrss``.
    """
    import numpy as np
    import polars as pl

    durations = []
    total = 0
    while total < min_rows:
        d = 600 + (len(durations) * 37) % 301
        durations.append(d)
        total += d
    n = len(durations)
    dur = np.asarray(durations, dtype=np.int64)
    k = np.arange(n)
    lane = k % LANES + 1
    entry = (k // LANES) * ENTRY_STEP_FRAMES + lane * 7
    exit_ = entry + dur - 1
    omega = 2 * math.pi / 12.0

    def p_ft(frames: np.ndarray) -> np.ndarray:
        t = frames / 10.0
        return 40.0 * t - 3.0 / omega * np.cos(omega * t)

    with open(path, "wb") as handle:
        handle.write((",".join(HEADER) + "\n").encode())
        for start in range(0, n, batch_vehicles):
            idx = np.arange(start, min(n, start + batch_vehicles))
            veh = np.repeat(idx, dur[idx])
            first_row = np.repeat(np.cumsum(dur[idx]) - dur[idx], dur[idx])
            frame = entry[veh] + (np.arange(veh.size) - first_row)
            t = frame / 10.0
            pos = p_ft(frame) - p_ft(entry[veh])
            pred_idx = veh - LANES
            has_pred = (pred_idx >= 0) & (frame <= exit_[np.maximum(pred_idx, 0)])
            fol_idx = veh + LANES
            has_fol = (fol_idx < n) & (frame >= entry[np.minimum(fol_idx, n - 1)])
            headway = np.where(has_pred, p_ft(entry[veh]) - p_ft(entry[np.maximum(pred_idx, 0)]), 0.0)
            speed = 40.0 + 3.0 * np.sin(omega * t)
            zeros = np.zeros(veh.size, dtype=np.int64)
            df = pl.DataFrame({
                "Vehicle_ID": veh + 1, "Frame_ID": frame, "Total_Frames": dur[veh],
                "Global_Time": BASE_MS + 100 * frame, "Local_X": 6.0 + 12.0 * (lane[veh] - 1),
                "Local_Y": pos, "Global_X": 6042842.116 + 0.4 * pos, "Global_Y": 2133117.662 + 0.9 * pos,
                "v_length": 14.0 + (veh % 5), "v_Width": np.full(veh.size, 6.0), "v_Class": zeros + 2,
                "v_Vel": speed, "v_Acc": 3.0 * omega * np.cos(omega * t), "Lane_ID": lane[veh],
                "O_Zone": zeros, "D_Zone": zeros, "Int_ID": zeros, "Section_ID": zeros,
                "Direction": zeros, "Movement": zeros,
                "Preceding": np.where(has_pred, pred_idx + 1, 0), "Following": np.where(has_fol, fol_idx + 1, 0),
                "Space_Headway": headway, "Time_Headway": np.where(has_pred, headway / speed, 9999.99),
                "Location": np.full(veh.size, "i-80"),
            }).sort(["Frame_ID", "Vehicle_ID"])
            df.write_csv(handle, include_header=False, float_precision=3)
    return Synthetic(path, total, n, path.stat().st_size)


def _child(code: str, args: list[str]) -> tuple[float, float, str]:
    """Run Python ``code`` in a child; return wall s, the child's peak RSS (MiB) and its stdout.

    The child is reaped with ``os.wait4``, which reports that one child's resource usage.

    Raises:
        RuntimeError: the child failed.
    """
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=out, stderr=err, env=env, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            raise RuntimeError(f"child failed ({proc.returncode}): {err.read().strip()[-2000:]}")
        return seconds, usage.ru_maxrss / 1024.0, out.read().strip()  # ru_maxrss is KiB on Linux


BARE = """
import sys, polars as pl
src, out, cols, ints = sys.argv[1], sys.argv[2], sys.argv[3].split(","), set(sys.argv[4].split(","))
schema = {c: (pl.Int64 if c in ints else pl.String if c == "Location" else pl.Float64) for c in cols}
pl.scan_csv(src, schema=schema).sink_parquet(out)
print(pl.scan_parquet(out).select(pl.len()).collect().item())
"""

INGEST = """
import json, sys
from pathlib import Path
from forensic.trace import write_trace
from ingest.registry import IngestOptions, ingest_sources
src, out, opts = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
trace = ingest_sources([Path(src)], "auto", IngestOptions(**opts))
write_trace(trace, out)
p = trace.meta["provenance"][0]
print(json.dumps({"rows": p["rows"], "vehicles": trace.n_vehicles, "samples": trace.frame.height}))
"""

LIST = """
import json, sys
from pathlib import Path
from ingest.ngsim import list_platoons
chains = list_platoons(Path(sys.argv[1]))
print(json.dumps([c.describe() for c in chains[:3]]))
"""


def measure_ngsim(syn: Synthetic, work: Path) -> list[Measurement]:
    """The bare polars baseline and the NGSIM ingest variants on the synthetic file."""
    out: list[Measurement] = []
    s, peak, text = _child(BARE, [str(syn.path), str(work / "bare.parquet"), ",".join(HEADER), ",".join(INT_COLUMNS)])
    out.append(Measurement("polars-bare", s, peak, syn.rows, "rows", f"{text} rows to Parquet"))
    middle = syn.vehicles // 2
    for name, opts in (("ngsim-vehicle", {"vehicle": str(middle)}), ("ngsim-platoon", {"platoon": str(middle)})):
        s, peak, text = _child(INGEST, [str(syn.path), str(work / f"{name}.parquet"), json.dumps(opts)])
        info = json.loads(text)
        out.append(Measurement(name, s, peak, syn.rows, "rows",
                               f"{opts}: {info['vehicles']} vehicle(s), {info['samples']} samples, rows {info['rows']}"))
    s, peak, text = _child(LIST, [str(syn.path)])
    out.append(Measurement("ngsim-list", s, peak, syn.rows, "rows", f"top chains {json.loads(text)[:1]}"))
    return out


RECORD = """
import sys
from pathlib import Path
from forensic.profiles import builtin_profile
from forensic.scenarios import get_scenario
from forensic.simulator import simulate
from ingest.record import record_trace
sc = get_scenario(sys.argv[1]).with_options(duration_s=float(sys.argv[2]))
trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
for path, fmt in zip(sys.argv[3::2], sys.argv[4::2]):
    record_trace(trace, Path(path), fmt)
"""

#: Times inside the child (best of 3 runs, imports excluded); prints messages and seconds.
MCAP_RUN = """
import json, sys, time
from pathlib import Path
mode, src = sys.argv[1], Path(sys.argv[2])
def bare():
    from mcap.reader import make_reader
    with open(src, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())
def bare_json():
    from mcap.reader import make_reader
    with open(src, "rb") as f:
        return sum(1 for _s, _c, m in make_reader(f).iter_messages() if json.loads(m.data) is not None)
def bare_cdr():
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(src, "rb") as f:
        return sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
def ours():
    from ingest.registry import IngestOptions, ingest_sources
    return ingest_sources([src], "mcap", IngestOptions()).meta["provenance"][0]["rows"]["read"]
run = {"bare": bare, "bare-json": bare_json, "bare-cdr": bare_cdr, "ingest": ours}[mode]
run()
best, n = float("inf"), 0
for _ in range(3):
    start = time.perf_counter()
    n = run()
    best = min(best, time.perf_counter() - start)
print(json.dumps({"messages": n, "seconds": best}))
"""


def measure_mcap(work: Path, scenario: str = "nominal-highway", duration_s: float = 300.0) -> list[Measurement]:
    """MCAP messages/s of our ingester against bare ``mcap`` iteration of the same file.

    Records ``scenario`` over ``duration_s`` as MCAP with JSON channels and with ROS 2 CDR
    channels (in a child), then times, per file: bare ``iter_messages`` (no decoding), bare
    iteration plus decoding (``json.loads`` / mcap-ros2's decoder), and ``ingest_sources``
    (CRC checks, decoding, checks, assembly into a trace). The detail gives the ratio of our
    time to the bare iteration's and to the bare decoding's.
    """
    files = {"json": work / "bench.mcap", "cdr": work / "bench-cdr.mcap"}
    _child(RECORD, [scenario, str(duration_s), str(files["json"]), "mcap", str(files["cdr"]), "mcap-cdr"])
    out: list[Measurement] = []
    for enc, path in files.items():
        timed: dict[str, tuple[float, float, int]] = {}
        decoded = "bare-json" if enc == "json" else "bare-cdr"
        for mode in ("bare", decoded, "ingest"):
            _, peak, text = _child(MCAP_RUN, [mode, str(path)])
            info = json.loads(text)
            timed[mode] = (info["seconds"], peak, info["messages"])
        for mode, (seconds, peak, n) in timed.items():
            detail = f"{path.name}, {path.stat().st_size / 2**20:.1f} MiB"
            if mode == "ingest":
                detail += (f"; x{seconds / timed['bare'][0]:.2f} the bare iteration's time, "
                           f"x{seconds / timed[decoded][0]:.2f} the bare decoding's")
            out.append(Measurement(f"mcap-{enc}-{mode}", seconds, peak, n, "messages", detail))
    return out


#: Further measurements: functions of the work folder returning measurements;
#: :func:`extra_measurements` runs each and reports them with the rest.
EXTRA_MEASUREMENTS: list[Callable[[Path], list[Measurement]]] = [measure_mcap]


def extra_measurements(work: Path) -> list[Measurement]:
    """Run every function of :data:`EXTRA_MEASUREMENTS` in ``work`` and collect the results."""
    results: list[Measurement] = []
    for func in EXTRA_MEASUREMENTS:
        results.extend(func(work))
    return results


def report(syn: Synthetic, results: list[Measurement], floor_mb: float) -> str:
    """A plain-text table with the ratios to the bare polars baseline."""
    bare = next(r for r in results if r.name == "polars-bare")
    lines = [f"synthetic NGSIM CSV: {syn.rows} rows, {syn.vehicles} vehicles, {syn.bytes / 2**20:.0f} MiB",
             f"peak RSS of an empty Python child (the floor): {floor_mb:.0f} MiB",
             f"{'measurement':<15} {'wall s':>8} {'units/s':>12} {'peak MiB':>9} {'x time':>7} {'x peak':>7}"]
    for r in results:
        ratio_t = r.seconds / bare.seconds if r.unit == "rows" else float("nan")
        ratio_m = r.peak_mb / bare.peak_mb if r.unit == "rows" else float("nan")
        lines.append(f"{r.name:<15} {r.seconds:8.2f} {r.rate:12,.0f} {r.peak_mb:9.0f} {ratio_t:7.2f} {ratio_m:7.2f}"
                     f"  {r.unit}; {r.detail}")
    worst = max(r.peak_mb for r in results if r.name.startswith("ngsim"))
    verdict = "within" if worst < PEAK_LIMIT_MB else "OVER"
    lines.append(f"NGSIM peak {worst:.0f} MiB: {verdict} the {PEAK_LIMIT_MB:.0f} MiB bound")
    return "\n".join(lines)


GENERATE = """
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[3])
from ingest_bench_generator import write_synthetic_ngsim
syn = write_synthetic_ngsim(Path(sys.argv[1]), int(sys.argv[2]))
print(json.dumps({"rows": syn.rows, "vehicles": syn.vehicles, "bytes": syn.bytes}))
"""


def generate(path: Path, min_rows: int) -> Synthetic:
    """Write the synthetic file in a child process (see :func:`write_synthetic_ngsim`)."""
    code = GENERATE.replace("ingest_bench_generator", Path(__file__).stem)
    _, _, text = _child(code, [str(path), str(min_rows), str(Path(__file__).parent)])
    info = json.loads(text)
    return Synthetic(path, info["rows"], info["vehicles"], info["bytes"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", type=int, default=10_000_000, help="minimum rows of the synthetic file")
    parser.add_argument("--keep", type=Path, help="write the synthetic file here and keep it")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="forensic-bench-"))
    try:
        target = (args.keep or work) / "ngsim-synthetic.csv"
        target.parent.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        syn = generate(target, args.rows)
        print(f"generated {target} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
        _, floor_mb, _ = _child("pass", [])
        results = measure_ngsim(syn, work) + extra_measurements(work)
        print(report(syn, results, floor_mb))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
