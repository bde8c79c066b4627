"""Benchmark of the observer bank and of `forensic replay`, each figure beside its baseline
measured in the same run on this machine.

Prints:
  (a) whole-process `forensic replay` of one long 12-vehicle 10 Hz trace (default 24 h,
      `forensic simulate nominal-highway --duration 86400`, generated first and not timed),
      with `--variant recovered-control` and with the default variant (each run says which
      variant it measured and whether it was streamed): wall and CPU time, vehicle-steps/s,
      peak RSS of the replay process (os.wait4), beside the same replay from the whole log
      (whole process; and whether the findings are identical) and the plain per-vehicle, per-step
      Python loop with exact discretisation (`naive_bank`) on the first minutes of the same
      trace; target (issue 13) >= 50x, under 1 GB;
  (b) a log with +-5 ms stamp jitter against the same log without jitter (12-vehicle 10 Hz
      paper-v2x-mixed drives): the replay in this process of a one-minute and a ten-minute
      log (wall and CPU, medians of repeats) with the verdicts, and whole-process
      `forensic replay --variant recovered-control` of a one-hour log; target within 10 %,
      the same verdicts;
  (c) the batched bank: 720 runs of 60 s at 100 Hz (12 vehicles), flags and peaks only,
      with series, and split between 2 processes, beside the naive loop; target 30 M
      vehicle-steps/s;
  (d) whole-process `forensic evaluate --runs 720` (three variants and the CUSUM baseline);
      target under 30 s.

The machine is shared: the load average is printed with the figures; read the ratios.

Run: python bench/replay.py [--duration 86400] [--runs 720] [--skip a,b,c,d]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# One BLAS thread per process, before numpy loads, as the command line does (forensic/cli/__init__.py).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from forensic import observer as ob  # noqa: E402
from forensic.memory import reuse_freed_memory  # noqa: E402
from forensic.profiles import builtin_profile  # noqa: E402
from forensic.replay import replay, trace_to_inputs  # noqa: E402
from forensic.replay_stream import stream_reason  # noqa: E402
from forensic.replay_stream_aware import AWARE_VARIANTS, _cores  # noqa: E402
from forensic.scenarios import BUILTIN_SCENARIOS  # noqa: E402
from forensic.self_calibration import SelfCalibrationOptions  # noqa: E402
from forensic.simulator import simulate  # noqa: E402
from forensic.trace import read_trace, write_trace  # noqa: E402

FORENSIC = [str(Path(sys.executable).with_name("forensic"))]  # the installed command


def naive_bank(inputs: ob.BankInputs, config: ob.BankConfig) -> tuple[np.ndarray, np.ndarray]:
    """The detector/isolator equations of the ``recovered-control`` variant, one vehicle and
    one step at a time (plain Python, exact discretisation): the baseline.

    Returns ``(r_c, psi)`` of shape (B, K, n) like :func:`forensic.observer.run_bank`.
    """
    disc = ob._Discretizer(config)
    C = disc.C
    B, K, n = inputs.shape
    t = inputs.t_s
    sigma = config.model.engine_time_constant_s
    r_c = np.full((B, K, n), np.nan)
    psi = np.full((B, K, n), np.nan)

    def rec(sig: np.ndarray, k: int) -> float:
        if k == 0:
            return sig[0] + sigma * (sig[1] - sig[0]) / (t[1] - t[0])
        if k == K - 1:
            return sig[k] + sigma * (sig[k] - sig[k - 1]) / (t[k] - t[k - 1])
        hb, hf = t[k] - t[k - 1], t[k + 1] - t[k]
        sb, sf = (sig[k] - sig[k - 1]) / hb, (sig[k + 1] - sig[k]) / hf
        return sig[k] + sigma * (sb * hf + sf * hb) / (hb + hf)

    for b in range(B):
        for i in range(1, n + 1):
            h = inputs.gap_m[b, :, i]
            v = inputs.speed_mps[b, :, i]
            a = inputs.accel_mps2[b, :, i]
            vp = inputs.speed_mps[b, :, i - 1]
            ap = inputs.accel_mps2[b, :, i - 1]
            urx = inputs.u_rx_mps2[b, :, i]
            x_det = np.array([h[0], v[0], a[0], rec(a, 0)])
            x_iso = x_det.copy()
            active = False
            last_rx = np.nan
            for k in range(K):
                r = h[k] - x_det[0]
                r_c[b, k, i - 1] = r * r
                if not active and r * r > config.j_ds:
                    active = True
                    x_iso = np.array([h[k], v[k], a[k], rec(a, k)])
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


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.1f} {five:.1f} {fifteen:.1f}"


def _timed_process(args: list[str]) -> tuple[float, float, float, int]:
    """Run a command; ``(wall s, CPU s, peak RSS MB, exit code)`` of that process alone."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}): {err[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, proc.returncode


def _naive_rate(inputs: ob.BankInputs, config: ob.BankConfig, samples: int, repeats: int = 5) -> float:
    """Vehicle-steps/s of :func:`naive_bank` on the first ``samples`` samples: the fastest of
    ``repeats`` runs (the strictest baseline: a slower run, on a shared machine, would make
    every ratio look better; one run of 0.5-0.9 s read 38-65 k/s on the same quiet machine)."""
    sub = ob.BankInputs(inputs.t_s[:samples], *(getattr(inputs, f)[:, :samples] for f in
                                                ("gap_m", "speed_mps", "accel_mps2", "u_rx_mps2", "mode", "valid")))
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        naive_rc, _ = naive_bank(sub, config)
        times.append(time.perf_counter() - t0)
    dt = min(times)
    fast = ob.run_bank(sub, config)
    diff = float(np.nanmax(np.abs(naive_rc - fast.r_c)))
    B, K, n = sub.shape
    steps = B * K * n
    print(f"    baseline, plain per-step loop: {steps} vehicle-steps, fastest of {len(times)} runs {dt:.2f} s = "
          f"{steps / dt / 1e3:.1f} k/s (median {steps / float(np.median(times)) / 1e3:.1f} k/s; "
          f"max |r_c - compiled r_c| {diff:.1e})")
    return steps / dt


#: The whole-log replay of a trace (``argv``: trace, findings), as ``forensic replay`` ran it
#: before streaming: the pipeline given the trace read whole.
_WHOLE_LOG = """
import os, sys
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from pathlib import Path
from forensic.memory import reuse_freed_memory
reuse_freed_memory()
from forensic.app.options import ReplayOptions
from forensic.app.pipeline import replay_trace
from forensic.trace import read_trace
path = Path(sys.argv[1])
options = ReplayOptions.parse(variant=sys.argv[3]) if sys.argv[3] else ReplayOptions.parse()
replay_trace(path, options, Path(sys.argv[2]), trace=read_trace(path))
"""


def _same_findings(a: Path, b: Path) -> bool:
    """The findings apart from ``generated_at`` and the residual file's name, and the residual
    files' sha256 (in the findings) equal."""
    docs = [json.loads(p.read_text()) for p in (a, b)]
    for doc in docs:
        doc.pop("generated_at")
        doc["residuals"].pop("path")
    return docs[0] == docs[1]


def long_trace(duration_s: float, tmp: Path) -> None:
    print(f"(a) whole-process `forensic replay` of a {duration_s / 3600:g} h 12-vehicle 10 Hz trace "
          "(nominal-highway)")
    trace_path = tmp / "long.parquet"
    subprocess.run([*FORENSIC, "simulate", "nominal-highway", "--duration", str(duration_s), "--out",
                    str(trace_path)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    K = round(duration_s * 10) + 1
    steps = K * 11
    runs = []
    # The variant is named on the command line, then left to the default. The baseline of
    # each: the same replay from the whole log (the pipeline given the trace read whole, what
    # `forensic replay` ran before it streamed), whole process, in the same run.
    for label, extra in (("--variant recovered-control", ["--variant", "recovered-control"]),
                         (f"default variant ({ob.DEFAULT_VARIANT})", [])):
        whole_out = tmp / "whole" / f"FINDINGS-{len(extra)}.json"
        wall, cpu, rss, _ = _timed_process([sys.executable, "-c", _WHOLE_LOG, str(trace_path), str(whole_out),
                                            extra[1] if extra else ""])
        print(f"    whole-log replay (baseline), {label}: wall {wall:.1f} s, CPU {cpu:.1f} s, "
              f"peak RSS {rss:.0f} MB; {_load()}")
        out = tmp / "long" / f"FINDINGS-{len(extra)}.json"
        wall, cpu, rss, _ = _timed_process([*FORENSIC, "replay", str(trace_path), "--out", str(out), *extra])
        runs.append((label, whole_out, out, wall, cpu, rss))
    # The plain loop last: the trace read whole here would count in the peak RSS of the
    # processes started after it (Linux hands a vfork-ed child its parent's peak at exec).
    trace = read_trace(trace_path)
    _, inputs = trace_to_inputs(trace, 1.0)
    del trace
    naive = _naive_rate(inputs, ob.BankConfig(variant="recovered-control"), 3000)
    del inputs
    for label, whole_out, out, wall, cpu, rss in runs:
        doc = json.loads(out.read_text())
        variant = doc["config"]["variant"]
        reason = stream_reason(ob.BankConfig(variant=variant), SelfCalibrationOptions())
        print(f"    replay, {label}: variant {variant}, {'streamed' if reason is None else 'whole log: ' + reason}; "
              f"{steps} vehicle-steps, wall {wall:.1f} s, CPU {cpu:.1f} s = "
              f"{steps / wall / 1e6:.2f} M/s (wall), {steps / cpu / 1e6:.2f} M/s (CPU); peak RSS {rss:.0f} MB; "
              f"detected {doc['summary']['v2x_detected']}; {_load()}")
        ratio = steps / wall / naive
        print(f"      ratio whole process (wall) / plain loop: {ratio:.0f}x (CPU: {steps / cpu / naive:.0f}x); "
              f"target >= 50x: {'met' if ratio >= 50 else 'NOT met'}; peak RSS under 1 GB: "
              f"{'met' if rss < 1024 else 'NOT met'}")
        print(f"      findings and residual file identical to the whole-log replay's: {_same_findings(whole_out, out)}")
        if variant in AWARE_VARIANTS:
            segments = len((doc.get("noise") or {}).get("segments") or [None])
            print(f"      noise-aware segments: {segments}; each one's link tests on a thread beside its detector: "
                  f"{'yes' if _cores() >= 2 else 'no'} ({_cores()} cores)")


def _jitter_traces(duration_s: float):
    from dataclasses import replace

    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=duration_s, rate_hz=10.0)
    profile = builtin_profile(sc.profile, sc.duration_s)
    plain = simulate(sc, profile, seed=0)
    jittered = simulate(replace(sc, impairments=replace(sc.impairments, jitter_s=0.005)), profile, seed=0)
    return {"no jitter": plain, "+-5 ms jitter": jittered}


def _verdicts(res) -> tuple[list[bool], list[bool]]:
    return (res.outputs.detected_k[0] >= 0).tolist(), (res.outputs.isolated_k[0] >= 0).tolist()


def jitter(tmp: Path, repeats: int = 15, process_s: float = 3600.0, process_repeats: int = 3) -> None:
    print("(b) +-5 ms stamp jitter against the same log without jitter (paper-v2x-mixed, 12 vehicles, 10 Hz)")
    for duration_s in (60.0, 600.0):
        traces = _jitter_traces(duration_s)
        times: dict[str, list[float]] = {name: [] for name in traces}
        cpu: dict[str, list[float]] = {name: [] for name in traces}
        results = {name: replay(trace, ob.BankConfig()) for name, trace in traces.items()}  # warm
        for _ in range(repeats):  # interleaved, so that the load of the machine hits both alike
            for name, trace in traces.items():
                t0, c0 = time.perf_counter(), time.process_time()
                results[name] = replay(trace, ob.BankConfig())
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        rows = {}
        for name, res in results.items():
            verdicts = _verdicts(res)
            grid = res.thresholds_source["grid"]
            rows[name] = (float(np.median(times[name])), float(np.median(cpu[name])), verdicts)
            print(f"    {duration_s:4.0f} s log, {name:14s}: replay (in process) {rows[name][0] * 1e3:.1f} ms wall, "
                  f"{rows[name][1] * 1e3:.1f} ms CPU (medians of {repeats}), grid {grid['kind']} {grid['points']} "
                  f"points; V2X {np.flatnonzero(verdicts[0]) + 1}, V2I {np.flatnonzero(verdicts[1]) + 1}")
        ratio = rows["+-5 ms jitter"][0] / rows["no jitter"][0]
        ratio_cpu = rows["+-5 ms jitter"][1] / rows["no jitter"][1]
        same = rows["+-5 ms jitter"][2] == rows["no jitter"][2]
        print(f"      jittered / plain: {ratio:.2f} wall, {ratio_cpu:.2f} CPU; same verdicts: {same}; target within "
              f"10 %: {'met' if max(ratio, ratio_cpu) <= 1.1 and same else 'NOT met'}; {_load()}")
    # Whole process, a longer log: `forensic replay` of the trace file (streamed).
    paths = {}
    for name, trace in _jitter_traces(process_s).items():
        paths[name] = tmp / f"jitter-{len(paths)}.parquet"
        write_trace(trace, paths[name])
    walls: dict[str, list[float]] = {name: [] for name in paths}
    cpus: dict[str, list[float]] = {name: [] for name in paths}
    docs = {}
    for r in range(process_repeats):
        for name, path in paths.items():
            out = tmp / "jitter" / f"{r}-{path.stem}.json"
            wall, cpu_s, _, _ = _timed_process([*FORENSIC, "replay", str(path), "--variant", "recovered-control",
                                                "--out", str(out)])
            walls[name].append(wall)
            cpus[name].append(cpu_s)
            docs[name] = json.loads(out.read_text())["summary"]
    for name in paths:
        print(f"    {process_s / 3600:g} h log, {name:14s}: whole-process `forensic replay --variant recovered-control` "
              f"{np.median(walls[name]):.2f} s wall, {np.median(cpus[name]):.2f} s CPU (medians of {process_repeats}); "
              f"V2X detected {docs[name]['v2x_detected']}")
    ratio = float(np.median(walls["+-5 ms jitter"]) / np.median(walls["no jitter"]))
    ratio_cpu = float(np.median(cpus["+-5 ms jitter"]) / np.median(cpus["no jitter"]))
    same = docs["+-5 ms jitter"]["v2x_detected"] == docs["no jitter"]["v2x_detected"]
    print(f"      jittered / plain: {ratio:.2f} wall, {ratio_cpu:.2f} CPU; same detections: {same}; target within "
          f"10 %: {'met' if max(ratio, ratio_cpu) <= 1.1 and same else 'NOT met'}; {_load()}")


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


def _take(inputs: ob.BankInputs, runs: int) -> ob.BankInputs:
    return ob.BankInputs(inputs.t_s, inputs.gap_m[:runs], inputs.speed_mps[:runs], inputs.accel_mps2[:runs],
                         inputs.u_rx_mps2[:runs], inputs.mode[:runs], inputs.valid[:runs])


def _parallel_worker(args: tuple) -> tuple[float, float, int, float]:
    """One worker of the 2-process batch: build its runs (not timed), wait, bank them."""
    barrier, runs, chunk = args
    reuse_freed_memory()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    base = _inputs_for("paper-v2x-mixed", 60.0, 100.0, range(12))
    part = _take(_tile(base, -(-chunk // 12)), chunk)
    config = ob.BankConfig()
    ob.run_bank(_take(part, 1), config, series=False)  # load the compiled code before the start
    barrier.wait()
    start, c0 = time.time(), time.process_time()
    done = 0
    while done < runs:
        take = min(chunk, runs - done)
        ob.run_bank(part if take == chunk else _take(part, take), config, series=False)
        done += take
    return start, time.time(), runs * part.shape[1] * part.shape[2], time.process_time() - c0


def batch(runs: int, chunk_runs: int) -> None:
    from forensic.bank_blocks import bank_threads

    print(f"(c) batched bank: {runs} runs, 60 s at 100 Hz, 12 vehicles (paper-v2x-mixed, 12 seeds tiled)")
    config = ob.BankConfig()
    base = _inputs_for("paper-v2x-mixed", 60.0, 100.0, range(12))
    chunk = _take(_tile(base, -(-chunk_runs // 12)), chunk_runs)
    Bc, K, n = chunk.shape
    ob.run_bank(_take(chunk, 1), config)
    steps = runs * K * n
    rates = {}
    for series in (False, True):
        done = 0
        t0, c0 = time.perf_counter(), time.process_time()
        while done < runs:
            take = min(Bc, runs - done)
            ob.run_bank(chunk if take == Bc else _take(chunk, take), config, series=series)
            done += take
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        rates[series] = steps / dt
        what = "with full residual series" if series else "flags and peaks (Monte Carlo)"
        print(f"    one process ({bank_threads()} bank threads), {what}: {steps} vehicle-steps in {dt:.2f} s = "
              f"{rates[series] / 1e6:.1f} M/s ({cpu:.2f} s CPU: {steps / cpu / 1e6:.1f} M per CPU-second)")
    best = rates[False]
    workers = min(2, os.cpu_count() or 1)
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Manager() as manager:
            barrier = manager.Barrier(workers)
            share = [runs // workers + (1 if w < runs % workers else 0) for w in range(workers)]
            with ctx.Pool(workers) as pool:
                spans = pool.map(_parallel_worker, [(barrier, r, min(Bc, r)) for r in share])
        wall = max(e for _, e, _, _ in spans) - min(s for s, _, _, _ in spans)
        par = sum(x for _, _, x, _ in spans) / wall
        cpu = sum(c for _, _, _, c in spans)
        print(f"    {workers} processes (1 bank thread each), flags and peaks: {sum(x for _, _, x, _ in spans)} "
              f"vehicle-steps in {wall:.2f} s = {par / 1e6:.1f} M/s ({cpu:.2f} s CPU)")
        best = max(best, par)
    naive = _naive_rate(_take(base, 1), config, K)
    print(f"    best / plain loop: {best / naive:.0f}x; target >= 30 M vehicle-steps/s: "
          f"{'met' if best >= 3e7 else 'NOT met'} ({best / 1e6:.1f} M/s); {_load()}")


def evaluate_process(runs: int, tmp: Path) -> None:
    print(f"(d) whole-process `forensic evaluate --runs {runs}` (paper, recovered-control, measured-inputs, CUSUM)")
    wall, cpu, rss, _ = _timed_process([*FORENSIC, "evaluate", "--runs", str(runs), "--out",
                                        str(tmp / "evaluation.json")])
    print(f"    wall {wall:.1f} s, CPU {cpu:.1f} s (this process; its workers: children), peak RSS {rss:.0f} MB; "
          f"target under 30 s: {'met' if wall < 30 else 'NOT met'}; {_load()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=86400.0, help="length of the long trace, s")
    parser.add_argument("--runs", type=int, default=720)
    parser.add_argument("--chunk", type=int, default=240, help="runs per bank call")
    parser.add_argument("--skip", default="", help="sections to skip, e.g. a,d")
    args = parser.parse_args()
    reuse_freed_memory()  # as the CLI does (forensic/memory.py)
    skip = set(args.skip.split(",")) if args.skip else set()
    print(f"machine: {os.cpu_count()} cores; variant {ob.DEFAULT_VARIANT}; {_load()}")
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as d:
        tmp = Path(d)
        if "a" not in skip:
            long_trace(args.duration, tmp)
        if "b" not in skip:
            jitter(tmp)
        if "c" not in skip:
            batch(args.runs, args.chunk)
        if "d" not in skip:
            evaluate_process(args.runs, tmp)


if __name__ == "__main__":
    main()
