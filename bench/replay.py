"""Benchmark of the observer bank: vehicle-steps per second, against a naive implementation.

Prints, measured in this run on this machine:
  (a) one 12-vehicle trace of the full UDDS length (1369 s) at 10 Hz and at 100 Hz:
      the bank alone and the whole replay (grid + bank);
  (b) a batch of 720 runs (60 s at 100 Hz each), processed in chunks of runs;
  the naive per-step, per-vehicle Python implementation of the same equations (the default
  variant, `recovered-control`) on a subset, checked to give the same residuals, and the
  ratios. Targets (issue 3): >= 10 million vehicle-steps/s for the batch, >= 300x naive.

The batch is timed keeping only flags and peaks (what a Monte Carlo campaign needs,
`run_bank(..., series=False)`), keeping the full residual series, and with the runs split
between the machine's 2 cores (2 processes, each banking its share; the inputs are built
before a common start and not timed). The targets are judged on the best of these.

Run: python bench/replay.py [--runs 720] [--chunk 240] [--naive-runs 2]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time

import numpy as np

from forensic import observer as ob
from forensic.memory import reuse_freed_memory
from forensic.profiles import builtin_profile
from forensic.replay import replay, trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate


def naive_bank(inputs: ob.BankInputs, config: ob.BankConfig) -> tuple[np.ndarray, np.ndarray]:
    """The same detector/isolator equations, one vehicle and one step at a time.

    Returns ``(r_c, psi)`` of shape (B, K, n) like :func:`forensic.observer.run_bank`.
    """
    disc = ob._Discretizer(config)
    C = disc.C
    B, K, n = inputs.shape
    t = inputs.t_s
    sigma = config.model.engine_time_constant_s
    r_c = np.full((B, K, n), np.nan)
    psi = np.full((B, K, n), np.nan)
    for b in range(B):
        for i in range(1, n + 1):
            h = inputs.gap_m[b, :, i]
            v = inputs.speed_mps[b, :, i]
            a = inputs.accel_mps2[b, :, i]
            vp = inputs.speed_mps[b, :, i - 1]
            ap = inputs.accel_mps2[b, :, i - 1]
            urx = inputs.u_rx_mps2[b, :, i]
            x_det = None
            x_iso = None
            active = False
            last_rx = np.nan
            for k in range(K):
                # Recovered predecessor control (leader: u_0 = a_0) and own control.
                def rec(sig: np.ndarray, k: int) -> float:
                    if k == 0:
                        return sig[0] + sigma * (sig[1] - sig[0]) / (t[1] - t[0])
                    if k == K - 1:
                        return sig[k] + sigma * (sig[k] - sig[k - 1]) / (t[k] - t[k - 1])
                    hb, hf = t[k] - t[k - 1], t[k + 1] - t[k]
                    sb, sf = (sig[k] - sig[k - 1]) / hb, (sig[k + 1] - sig[k]) / hf
                    return sig[k] + sigma * (sb * hf + sf * hb) / (hb + hf)

                if x_det is None:
                    x_det = np.array([h[k], v[k], a[k], rec(a, k)])
                    x_iso = x_det.copy()
                r = h[k] - x_det[0]
                r_c[b, k, i - 1] = r * r
                if not active and r * r > config.j_ds:
                    active = True
                    x_iso = x_det.copy()
                if active:
                    psi[b, k, i - 1] = h[k] - x_iso[0]
                if not np.isnan(urx[k]):
                    last_rx = urx[k]
                if k == K - 1:
                    break
                up = ap[k] if i == 1 else rec(ap, k)
                u_iso = up if np.isnan(last_rx) else last_rx
                mode = int(inputs.mode[b, k])
                y0 = C @ np.array([h[k], v[k], a[k], 0.0])
                y1 = C @ np.array([h[k + 1], v[k + 1], a[k + 1], 0.0])
                Pd, G0d, G1d = disc.get(mode, "detector", t[k + 1] - t[k])
                Pi, G0i, G1i = disc.get(mode, "isolator", t[k + 1] - t[k])
                w0 = np.concatenate([[vp[k], ap[k]], y0, [up, 1.0]])
                w1 = np.concatenate([[vp[k + 1], ap[k + 1]], y1, [up, 1.0]])
                x_det = Pd @ x_det + G0d @ w0 + G1d @ w1
                w0[-2] = u_iso
                w1[-2] = u_iso
                x_iso = Pi @ x_iso + G0i @ w0 + G1i @ w1
    return r_c, psi


def _inputs_for(name: str, duration_s: float, rate_hz: float, seeds: range) -> ob.BankInputs:
    sc = BUILTIN_SCENARIOS[name].with_options(duration_s=duration_s, rate_hz=rate_hz)
    profile = builtin_profile(sc.profile, sc.duration_s)
    parts = [trace_to_inputs(simulate(sc, profile, seed=s), 1.0)[1] for s in seeds]
    cat = lambda f: np.concatenate([getattr(p, f) for p in parts], axis=0)  # noqa: E731
    return ob.BankInputs(parts[0].t_s, cat("gap_m"), cat("speed_mps"), cat("accel_mps2"),
                         cat("u_rx_mps2"), cat("mode"), cat("valid"))


def _tile(inputs: ob.BankInputs, reps: int) -> ob.BankInputs:
    rep = lambda x: np.concatenate([x] * reps, axis=0)  # noqa: E731
    return ob.BankInputs(inputs.t_s, rep(inputs.gap_m), rep(inputs.speed_mps), rep(inputs.accel_mps2),
                         rep(inputs.u_rx_mps2), rep(inputs.mode), rep(inputs.valid))


def _parallel_worker(args: tuple) -> tuple[float, float, int]:
    """One worker of the 2-process batch: build its runs (not timed), wait, bank them."""
    barrier, runs, chunk = args
    reuse_freed_memory()
    base = _inputs_for("paper-v2x-mixed", 60.0, 100.0, range(12))
    part = _take(_tile(base, -(-chunk // 12)), chunk)
    config = ob.BankConfig()
    barrier.wait()
    start = time.time()
    done = 0
    while done < runs:
        take = min(chunk, runs - done)
        ob.run_bank(part if take == chunk else _take(part, take), config, series=False)
        done += take
    return start, time.time(), runs * part.shape[1] * part.shape[2]


def _take(inputs: ob.BankInputs, runs: int) -> ob.BankInputs:
    return ob.BankInputs(inputs.t_s, inputs.gap_m[:runs], inputs.speed_mps[:runs], inputs.accel_mps2[:runs],
                         inputs.u_rx_mps2[:runs], inputs.mode[:runs], inputs.valid[:runs])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=720)
    parser.add_argument("--chunk", type=int, default=240, help="runs per bank call")
    parser.add_argument("--naive-runs", type=int, default=2, help="runs of the batch timed with the naive code")
    args = parser.parse_args()
    reuse_freed_memory()  # as the CLI does (forensic/memory.py)
    config = ob.BankConfig()
    print(f"machine: {os.cpu_count()} cores; variant {config.variant}")

    print("(a) one 12-vehicle trace, full UDDS length (1369 s), nominal-urban")
    for rate in (10.0, 100.0):
        sc = BUILTIN_SCENARIOS["nominal-urban"].with_options(duration_s=1369.0, rate_hz=rate)
        trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
        _, inputs = trace_to_inputs(trace, 1.0)
        B, K, n = inputs.shape
        t0 = time.perf_counter()
        ob.run_bank(inputs, config)
        bank_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        replay(trace, config)
        whole_s = time.perf_counter() - t0
        steps = B * K * n
        print(f"    {rate:5.0f} Hz: {steps:>9d} vehicle-steps  bank {bank_s:6.2f} s = "
              f"{steps / bank_s / 1e6:6.2f} M/s   replay incl. grid {whole_s:6.2f} s = {steps / whole_s / 1e6:6.2f} M/s")

    print(f"(b) batch of {args.runs} runs, 60 s at 100 Hz, 12 vehicles (paper-v2x-mixed, 12 seeds tiled)")
    base = _inputs_for("paper-v2x-mixed", 60.0, 100.0, range(12))
    chunk = _take(_tile(base, -(-args.chunk // 12)), args.chunk)
    Bc, K, n = chunk.shape
    batch_steps = args.runs * K * n
    rates = {}
    for series in (False, True):
        done = 0
        t0 = time.perf_counter()
        while done < args.runs:
            take = min(Bc, args.runs - done)
            ob.run_bank(chunk if take == Bc else _take(chunk, take), config, series=series)
            done += take
        batch_s = time.perf_counter() - t0
        rates[series] = batch_steps / batch_s
        what = "flags and peaks (Monte Carlo)" if not series else "with full residual series"
        print(f"    bank, {what}: {batch_steps} vehicle-steps in {batch_s:.2f} s = "
              f"{rates[series] / 1e6:.2f} M vehicle-steps/s (chunks of {Bc} runs)")
    batch_rate = rates[False]
    workers = min(2, os.cpu_count() or 1)
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Manager() as manager:
            barrier = manager.Barrier(workers)
            share = [args.runs // workers + (1 if w < args.runs % workers else 0) for w in range(workers)]
            with ctx.Pool(workers) as pool:
                spans = pool.map(_parallel_worker, [(barrier, r, min(Bc, r)) for r in share])
        wall = max(e for _, e, _ in spans) - min(s for s, _, _ in spans)
        par_rate = sum(n for _, _, n in spans) / wall
        print(f"    bank, flags and peaks, {workers} processes (runs split between them): "
              f"{sum(n for _, _, n in spans)} vehicle-steps in {wall:.2f} s = {par_rate / 1e6:.2f} M vehicle-steps/s")
        batch_rate = max(batch_rate, par_rate)
    nr = max(1, args.naive_runs)
    sub = _take(base, nr)
    t0 = time.perf_counter()
    naive_rc, naive_psi = naive_bank(sub, config)
    naive_s = time.perf_counter() - t0
    naive_steps = nr * K * n
    naive_rate = naive_steps / naive_s
    fast = ob.run_bank(sub, config)
    diff = float(np.nanmax(np.abs(naive_rc - fast.r_c)))
    same_flags = bool(np.array_equal(np.isfinite(naive_psi), np.isfinite(fast.psi_m)))
    print(f"    naive per-step, per-vehicle Python: {naive_steps} vehicle-steps in {naive_s:.2f} s = "
          f"{naive_rate / 1e3:.1f} k vehicle-steps/s (max |r_c difference| {diff:.2e}, same isolator activations: {same_flags})")
    ratio = batch_rate / naive_rate
    print(f"    ratio batch / naive: {ratio:.0f}x (with series: {rates[True] / naive_rate:.0f}x)")
    print(f"targets: batch >= 10 M vehicle-steps/s: {'met' if batch_rate >= 1e7 else 'NOT met'} "
          f"({batch_rate / 1e6:.1f} M/s); >= 300x naive: {'met' if ratio >= 300 else 'NOT met'} ({ratio:.0f}x)")


if __name__ == "__main__":
    main()
