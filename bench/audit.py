"""Benchmark of `forensic audit`: logs per minute on a folder of one-minute 12-vehicle 10 Hz
recordings, beside a baseline measured in the same run.

The folder holds ``--logs`` MCAP recordings written by the code behind `forensic simulate
--record` (:func:`ingest.record.record_trace`, called in this process to save a process start
per log; not timed): nominal-highway drives of different seeds and, one in four,
paper-v2x-mixed drives (attacks). Then, timed as whole processes (os.wait4):

- the baseline: `forensic audit` started once per log (a fresh process per log, the way a
  shell loop over files runs it) on the first ``--baseline-logs`` logs, extrapolated;
- `forensic audit FOLDER` once over the whole folder (default workers; ``--workers``).

Target (issue 13): 100 logs in under 30 s on this machine (2 cores, shared: the load average
is printed).

Run: python bench/audit.py [--logs 100] [--baseline-logs 4] [--workers N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# bench/ingest.py would shadow the `ingest` package for a script run from bench/.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from forensic.profiles import builtin_profile  # noqa: E402
from forensic.scenarios import BUILTIN_SCENARIOS  # noqa: E402
from forensic.simulator import simulate  # noqa: E402
from ingest.record import record_trace  # noqa: E402

FORENSIC = [str(Path(sys.executable).with_name("forensic"))]  # the installed command


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.1f} {five:.1f} {fifteen:.1f}"


def _timed(args: list[str]) -> tuple[float, float, float]:
    """``(wall s, CPU s of the process and its children, peak RSS MB)`` of one command."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code not in (0, 1):
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        raise SystemExit(f"{' '.join(args)} failed ({code}): {err[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def make_logs(folder: Path, count: int) -> None:
    """``count`` one-minute 12-vehicle 10 Hz MCAP recordings in ``folder``."""
    folder.mkdir(parents=True)
    for i in range(count):
        name = "paper-v2x-mixed" if i % 4 == 3 else "nominal-highway"
        sc = BUILTIN_SCENARIOS[name].with_options(duration_s=60.0, rate_hz=10.0)
        trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=i)
        record_trace(trace, folder / f"log{i:03d}.mcap")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--logs", type=int, default=100)
    parser.add_argument("--baseline-logs", type=int, default=4)
    parser.add_argument("--workers", type=int, default=None, help="audit workers (default: the audit's own)")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores; {_load()}")
    with tempfile.TemporaryDirectory(prefix="bench-audit-") as d:
        tmp = Path(d)
        logs = tmp / "logs"
        t0 = time.perf_counter()
        make_logs(logs, args.logs)
        print(f"{args.logs} one-minute 12-vehicle 10 Hz MCAP logs written in {time.perf_counter() - t0:.1f} s "
              "(not timed below)")
        files = sorted(logs.iterdir())
        nb = min(args.baseline_logs, len(files))
        wall_b = cpu_b = 0.0
        for i, f in enumerate(files[:nb]):
            w, c, _ = _timed([*FORENSIC, "audit", str(f), "--out", str(tmp / f"one{i}")])
            wall_b += w
            cpu_b += c
        per_log = wall_b / nb
        print(f"baseline, one `forensic audit` process per log: {per_log:.2f} s per log (wall, mean of {nb}), "
              f"CPU {cpu_b / nb:.2f} s = {60 / per_log:.1f} logs/min; {args.logs} logs would take "
              f"{per_log * args.logs:.0f} s")
        cmd = [*FORENSIC, "audit", str(logs), "--out", str(tmp / "audit")]
        if args.workers:
            cmd += ["--workers", str(args.workers)]
        wall, cpu, rss = _timed(cmd)
        summary = json.loads((tmp / "audit" / "summary.json").read_text())
        audited = sum(1 for e in summary.get("logs", []) if e.get("status", "ok") in ("ok", "audited")) \
            if isinstance(summary.get("logs"), list) else None
        print(f"`forensic audit` of the folder: {args.logs} logs in {wall:.1f} s (wall), CPU {cpu:.1f} s, peak RSS "
              f"of the largest process {rss:.0f} MB = {60 * args.logs / wall:.0f} logs/min, "
              f"{per_log * args.logs / wall:.1f}x the baseline; logs listed as audited: {audited}; {_load()}")
        print(f"target: {args.logs} logs under 30 s: {'met' if wall < 30 else 'NOT met'}")


if __name__ == "__main__":
    main()
