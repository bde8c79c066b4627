"""Benchmark of ``forensic evaluate``: the 720-run campaign of 12-vehicle platoons, 60 s at
100 Hz, through the batched simulator and bank. Prints wall times (and the evaluation
table of the last configuration) for: the simulation alone, one variant (the default
``recovered-control`` plus the CUSUM baseline, which reuses its residual) with 1 and 2
worker processes, and the three compared variants with 2 workers. Wall time and CPU time
(this process and its workers) are printed side by side with the load average, because on
a shared machine the wall time also counts other processes.

Usage: ``python bench/evaluate.py [--runs 720] [--workers 1,2] [--out RESULT.json]``.
Target: under 60 s for one variant on the project machine (2 cores).
"""

from __future__ import annotations

import argparse
import os
import resource
import time

# One BLAS thread per process, before numpy loads, as the command line does (forensic/cli/__init__.py).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from forensic.batch import simulate_batch  # noqa: E402
from forensic.evaluation import DEFAULT_VARIANTS, EvaluationSetup, attack_campaign, evaluate  # noqa: E402
from forensic.observer import BankConfig, run_bank  # noqa: E402
from forensic.provenance import dumps_deterministic  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=720)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--workers", default="1,2", help="worker counts for the one-variant run")
    parser.add_argument("--chunk", type=int, default=120)
    parser.add_argument("--out", default=None, help="write the three-variant result JSON here")
    args = parser.parse_args()
    setup = EvaluationSetup(runs=args.runs, duration_s=args.duration, rate_hz=args.rate, chunk_runs=args.chunk)
    timings: list[tuple[str, float, float]] = []

    def cpu_s() -> float:
        """CPU time of this process and of its finished children, s."""
        me = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    load_start = os.getloadavg()[0]

    runs = attack_campaign(setup, np.random.default_rng(setup.seed))
    chunk = runs[: args.chunk]
    t0, c0 = time.perf_counter(), cpu_s()
    sim = simulate_batch([r.scenario for r in chunk], [r.profile for r in chunk])
    timings.append((f"simulate_batch, one chunk of {len(chunk)} runs", time.perf_counter() - t0, cpu_s() - c0))
    t0, c0 = time.perf_counter(), cpu_s()
    run_bank(sim.inputs, BankConfig())
    timings.append((f"run_bank recovered-control, one chunk of {len(chunk)} runs", time.perf_counter() - t0,
                    cpu_s() - c0))
    del sim

    for w in (int(x) for x in args.workers.split(",")):
        t0, c0 = time.perf_counter(), cpu_s()
        evaluate(EvaluationSetup(**{**setup.__dict__, "workers": w}), BankConfig(), ("recovered-control",))
        timings.append((f"evaluate {args.runs} runs, recovered-control + cusum, {w} worker(s)",
                        time.perf_counter() - t0, cpu_s() - c0))

    t0, c0 = time.perf_counter(), cpu_s()
    doc = evaluate(EvaluationSetup(**{**setup.__dict__, "workers": 2}), BankConfig(), DEFAULT_VARIANTS)
    timings.append((f"evaluate {args.runs} runs, {', '.join(DEFAULT_VARIANTS)} + cusum, 2 workers",
                    time.perf_counter() - t0, cpu_s() - c0))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(dumps_deterministic(doc))

    print(f"campaign: {args.runs} runs, {setup.n_vehicles} vehicles, {args.duration:g} s at {args.rate:g} Hz, "
          f"chunks of {args.chunk}; {os.cpu_count()} CPUs, load average {load_start:.2f} at start, "
          f"{os.getloadavg()[0]:.2f} at end (other processes share the CPUs when > 0)")
    print(f"{'wall s':>8s} {'CPU s':>8s}  what")
    for label, sec, cpu in timings:
        print(f"{sec:8.1f} {cpu:8.1f}  {label}")
    print(f"{'detector':20s} {'P_D':>6s} {'P_FA run':>8s} {'P_FA veh':>8s} {'falseflag':>9s} {'iso acc':>7s} "
          f"{'mean s':>6s} {'med s':>6s} {'p90 s':>6s}")
    for name, d in doc["detectors"].items():
        iso = d.get("isolation_accuracy_vehicles", {}).get("p")
        dl = d["delay"]
        f = lambda x, n=6, p=3: f"{'-':>{n}s}" if x is None else f"{x:{n}.{p}f}"  # noqa: E731
        print(f"{name:20s} {f(d['detection_probability']['p'])} {f(d['false_alarm_probability_runs']['p'], 8)} "
              f"{f(d['false_alarm_probability_vehicles']['p'], 8)} {f(d['false_flags_unattacked_vehicles']['p'], 9)} "
              f"{f(iso, 7)} {f(dl['mean_s'], 6, 2)} {f(dl['median_s'], 6, 2)} {f(dl['p90_s'], 6, 2)}")


if __name__ == "__main__":
    main()
