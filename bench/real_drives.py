"""Identification benchmark: simulations with known laws at the noise grades, and the real
drives in ../shared/data (docs/identification.md records a run).

1. Known laws: follower 2 of a 3-vehicle platoon runs a random law of each structure
   (300 s of the urban drive at 10 Hz, light process noise, each impairment grade); the
   known structure is fitted (coverage of the 95 % intervals, parameter by parameter) and
   ``identify`` chooses the structure (how often it picks the true one).
2. Real drives (NGSIM I-80 lanes 1-4, the OpenACC platoon) and simulated platoons led by the
   real UDDS and HWFET leaders with heterogeneous known laws: identified on the first 60 %
   of each log, replayed on the last 40 % (disjoint) with the identified and the paper's
   model: followers flagged.
3. Attacks spliced into those drives: from a time in the replayed segment one follower (and
   every follower behind it, re-simulated through their identified laws) runs its urban law
   while the infrastructure says highway (V2I), or, for a law with a V2V term, receives
   ``u_p + 1 m/s^2`` (V2V FDI): detection, delay after the onset, isolation.

Run: ``python bench/real_drives.py [--data ../shared/data] [--draws 2] [--skip-known]
[--skip-real] [--grades clean,low,mid,high] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
from scipy.linalg import expm

from forensic import identification as idf
from forensic.app.options import ReplayOptions
from forensic.errors import ForensicError
from forensic.identification_run import LogSignals, follower_data, identify
from forensic.impairments import GRADES
from forensic.model import PlatoonModel, follower_matrices
from forensic.observer import recovered_control
from forensic.profiles import builtin_profile, profile_from_trace
from forensic.replay import replay, trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import Trace, read_trace

FORENSIC = str(Path(sys.executable).with_name("forensic"))
SCALE = np.array([0.05, 0.01, 0.02])


def known_laws(draws: int, grades: tuple[str, ...] = ("clean", "low", "mid", "high")) -> dict:
    out: dict = {}
    for grade in grades:
        for structure in idf.STRUCTURES:
            rng = np.random.default_rng(zlib.crc32(f"{grade}/{structure}".encode()))
            inside = total = chosen = 0
            for draw in range(draws):
                law, true = idf.random_follower_law(structure, rng)
                sc = Scenario("id", "", n_vehicles=3, mode=1, duration_s=300.0, rate_hz=10.0,
                              uncertainty=Uncertainty(std=0.02), model=PlatoonModel(followers={2: law}),
                              impairments=GRADES[grade])
                trace = simulate(sc, builtin_profile("urban", 300.0), seed=draw)
                logs = [LogSignals("sim", trace_to_inputs(trace, 1.0)[1])]
                fit = idf.fit_structure(follower_data(logs, 2, PlatoonModel()), structure, SCALE, starts=2)
                for name, value in fit.params[1].items():
                    inside += abs(value - true[name]) <= 1.96 * fit.se[1][name]
                    total += 1
                if draw == 0:
                    _, section = identify(logs, PlatoonModel(), followers=[2])
                    chosen += section["followers"]["2"]["structure"] == structure
            out[f"{grade}/{structure}"] = {"coverage_95": round(inside / total, 3), "pairs": total,
                                           "structure_chosen_right": f"{chosen}/1"}
            print(f"known laws {grade:5s} {structure:7s}: {inside}/{total} (draw, parameter) in the 95 % "
                  f"interval; structure chosen right on draw 0: {bool(chosen)}", flush=True)
    return out


def ingest(data: Path, folder: Path) -> dict[str, Trace]:
    """The real logs (NGSIM lanes, OpenACC) and UDDS/HWFET-led heterogeneous platoons."""
    logs: dict[str, Trace] = {}
    for lane in (1, 2, 3, 4):
        src = data / "ngsim_i80_platoons" / f"lane_{lane}.mat"
        if src.is_file():
            out = folder / f"ngsim_lane{lane}.parquet"
            subprocess.run([FORENSIC, "ingest", str(src), "--out", str(out)], check=True, capture_output=True)
            logs[f"ngsim-lane{lane}"] = read_trace(out)
    src = data / "openacc" / "zalazone_dynamic_part22.csv"
    if src.is_file():
        out = folder / "openacc.parquet"
        subprocess.run([FORENSIC, "ingest", str(src), "--out", str(out)], check=True, capture_output=True)
        logs["openacc"] = read_trace(out)
    rng = np.random.default_rng(5)
    for name, path in (("udds", data / "udds" / "uddscol.txt"), ("hwfet", data / "hwfet" / "hwfet.csv")):
        if not path.is_file():
            continue
        out = folder / f"{name}.parquet"
        subprocess.run([FORENSIC, "ingest", str(path), "--out", str(out)], check=True, capture_output=True)
        leader = profile_from_trace(read_trace(out))
        followers = {i: idf.random_follower_law(s, rng)[0] for i, s in enumerate(("cacc-u", "acc", "cacc-u", "human"), start=1)}
        sc = Scenario(f"{name}-led", "", n_vehicles=5, mode=1, duration_s=600.0, rate_hz=10.0,
                      uncertainty=Uncertainty(std=0.02), model=PlatoonModel(followers=followers))
        logs[f"{name}-led (simulated, known laws)"] = simulate(sc, leader, seed=1)
    return logs


def with_mode(trace: Trace) -> Trace:
    """A log without the infrastructure's mode: mode 1 (highway) recorded, as --mode highway."""
    if trace.frame["mode_ref"].null_count() < trace.frame.height:
        return trace
    return Trace(trace.frame.with_columns(pl.lit(1, dtype=pl.Int8).alias("mode_ref")), trace.meta)


def cut(trace: Trace, t0_s: float, t1_s: float) -> Trace:
    t0 = int(trace.frame["t_ns"].min())
    f = trace.frame.filter((pl.col("t_ns") >= t0 + int(t0_s * 1e9)) & (pl.col("t_ns") <= t0 + int(t1_s * 1e9)))
    return Trace(f, trace.meta)


def verdicts(trace: Trace, model: PlatoonModel) -> dict:
    options = ReplayOptions()
    config = options.bank_config(model)
    gains = "paper"
    try:
        config.validate()
    except ForensicError:
        # The paper's gains do not stabilise an observer of some identified law: the gains
        # of `forensic design --model` (one certified gain per mode for every law).
        from forensic.design import design_gains
        from forensic.design_config import load_design_config

        try:
            designed = design_gains(replace(load_design_config(None), model=model))
        except ForensicError as err:
            return {"error": f"paper's gains unstable and design failed: {err}"}
        config = replace(config, detector_gains={k: d.L for k, d in designed.modes.items()},
                         isolator_gains={k: d.L for k, d in designed.modes.items()})
        gains = "designed"
    result = replay(trace, config, 1, calibration=options.calibration())
    o, t = result.outputs, result.inputs.t_s
    return {"flagged": [int(j + 1) for j in np.flatnonzero(o.detected_k[0] >= 0)],
            "detected_s": {str(j + 1): round(float(t[k]), 2) for j, k in enumerate(o.detected_k[0]) if k >= 0},
            "isolated": [int(j + 1) for j in np.flatnonzero(o.isolated_k[0] >= 0)], "gains": gains}


def _law_step(fm: PlatoonModel, mode: int, dt: float):
    F = follower_matrices(fm.mode(mode), fm.engine_time_constant_s)
    big = np.zeros((10, 10))
    big[:4, :4] = F.A * dt
    big[:4, 4:6] = F.D[:, 1:3] * dt
    big[4:6, 6:8] = np.eye(2)
    big[:4, 8] = F.D[:, 3] * dt
    big[:4, 9] = -F.H * fm.standstill_m * dt
    E = expm(big)
    return E[:4, :4], E[:4, 4:6] - E[:4, 6:8], E[:4, 6:8], E[:4, 8:10]


def splice(trace: Trace, model: PlatoonModel, j: int, t_a: float, kind: str) -> Trace:
    """Re-simulate followers ``j..n`` from ``t_a`` (s from the log's start) through their
    identified laws, follower ``j`` attacked (``v2i``: its urban law; ``v2v``: ``u_p + 1``)."""
    x = trace_to_inputs(trace, 1.0, 1)[1]
    t = x.t_s
    K, n = t.size, x.gap_m.shape[2] - 1
    k_a = int(np.searchsorted(t, t_a))
    h, v, a = (np.copy(arr[0]) for arr in (x.gap_m, x.speed_mps, x.accel_mps2))
    u_rx = np.copy(x.u_rx_mps2[0])
    u = np.zeros((K, n + 1))
    u[:, 0] = a[:, 0]
    for i in range(1, n + 1):
        fm = model.for_follower(i)
        u[:, i] = recovered_control(a[:, i], t, fm.engine_time_constant_s)
    for i in range(j, n + 1):
        fm = model.for_follower(i)
        mode = 2 if (kind == "v2i" and i == j) else 1
        state = np.array([h[k_a, i], v[k_a, i], a[k_a, i], u[k_a, i]])
        for k in range(k_a, K - 1):
            P, G0, G1, Gz = _law_step(fm, mode, float(t[k + 1] - t[k]))
            up = u_rx[k, i] if np.isfinite(u_rx[k, i]) else u[k, i - 1]
            if kind == "v2v" and i == j:
                up = u[k, i - 1] + 1.0
                u_rx[k, i] = up
            w0 = np.array([v[k, i - 1], a[k, i - 1]])
            w1 = np.array([v[k + 1, i - 1], a[k + 1, i - 1]])
            state = P @ state + G0 @ w0 + G1 @ w1 + Gz @ np.array([up, 1.0])
            h[k + 1, i], v[k + 1, i], a[k + 1, i], u[k + 1, i] = state
    t_ns = np.asarray(trace.frame["t_ns"].unique().sort())
    rows = []
    for i in range(n + 1):
        part = trace.frame.filter(pl.col("vehicle") == i).sort("t_ns")
        idx = np.searchsorted(t_ns, part["t_ns"].to_numpy())
        pos = part["pos_m"].to_numpy().copy()
        if i >= j:
            d = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:, i] + v[:-1, i]) * np.diff(t))])
            pos[idx >= k_a] = pos[np.searchsorted(idx, k_a)] + (d[idx[idx >= k_a]] - d[k_a])
        cols = {"pos_m": pos, "speed_mps": v[idx, i], "accel_mps2": a[idx, i]}
        if i >= 1:
            cols["gap_m"] = h[idx, i]
            cols["v2v_u_rx_mps2"] = u_rx[idx, i]
        rows.append(part.with_columns([pl.Series(k, c) for k, c in cols.items()]))
    meta = json.loads(json.dumps(trace.meta))
    meta["platoon"]["model"] = None
    return Trace(pl.concat(rows).sort(["vehicle", "t_ns"]), meta)


def real_drives(data: Path) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        logs = ingest(data, Path(tmp))
    for name, trace in logs.items():
        trace = with_mode(trace)
        dur = trace.duration_s
        fit_part, test_part = cut(trace, 0.0, 0.6 * dur), cut(trace, 0.6 * dur, dur)
        started = time.perf_counter()
        inputs = trace_to_inputs(fit_part, 1.0, 1)[1]
        try:
            model, section = identify([LogSignals(name, inputs)], PlatoonModel())
        except ForensicError as err:
            out[name] = {"error": str(err)}
            print(f"{name}: identification failed: {err}", flush=True)
            continue
        seconds = time.perf_counter() - started
        laws = {i: {"structure": r["structure"],
                    "T_s": r["modes"]["1"]["T"]["estimate"], "T_ci95": r["modes"]["1"]["T"]["ci95"],
                    "kp": r["modes"]["1"]["kp"]["estimate"], "kp_ci95": r["modes"]["1"]["kp"]["ci95"],
                    "kd": r["modes"]["1"]["kd"]["estimate"], "kd_ci95": r["modes"]["1"]["kd"]["ci95"],
                    "standstill_m": r["shared"]["standstill_m"]["estimate"],
                    "standstill_ci95": r["shared"]["standstill_m"]["ci95"],
                    "sigma_s": r["shared"]["engine_time_constant_s"]["estimate"],
                    "sigma_ci95": r["shared"]["engine_time_constant_s"]["ci95"],
                    "windows": r["fit"]["windows"], "rejected_blocks": len(r["segments_rejected"]),
                    "ljung_box_p": r["fit"]["whiteness"]["p_value"]}
                for i, r in section["followers"].items()}
        ident = verdicts(test_part, model)
        paper = verdicts(test_part, PlatoonModel())
        attacks = {}
        n = trace.n_vehicles - 1
        j = max(1, n // 2)
        t_a = 0.6 * dur + 0.3 * (0.4 * dur)
        for kind in ("v2i", "v2v"):
            if kind == "v2v" and model.for_follower(j).mode(1).ff_u == 0.0:
                attacks[kind] = {"applicable": False, "reason": f"follower {j}'s identified law has no u_p term"}
                continue
            spliced = cut(splice(trace, model, j, t_a, kind), 0.6 * dur, dur)
            v = verdicts(spliced, model)
            det = v.get("detected_s", {}).get(str(j))
            onset = t_a - 0.6 * dur
            # A flag before the onset is not a detection of the attack (a false alarm).
            attacks[kind] = {"follower": j, "onset_s": round(onset, 2),
                             "detected": det is not None and det >= onset,
                             "flagged_before_onset": det is not None and det < onset,
                             "delay_s": None if det is None else round(det - onset, 2),
                             "isolated": j in v.get("isolated", []), "flagged": v.get("flagged"),
                             **({"error": v["error"]} if "error" in v else {})}
        out[name] = {"duration_s": round(dur, 1), "identify_s": round(seconds, 1), "laws": laws,
                     "replay_identified": ident, "replay_paper": paper, "attacks": attacks}
        print(f"{name}: {dur:.0f} s, identified in {seconds:.0f} s: "
              + "; ".join(f"{i} {law['structure']} T {law['T_s']:.2f} s [{law['T_ci95'][0]:.2f}, {law['T_ci95'][1]:.2f}]"
                          for i, law in laws.items())
              + f"\n  replay of the last 40 %: identified model flags {ident.get('flagged', ident.get('error'))}; "
              f"paper's flags {paper.get('flagged', paper.get('error'))}"
              + "".join(f"\n  spliced {k}: {a}" for k, a in attacks.items()), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--draws", type=int, default=2)
    parser.add_argument("--skip-known", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--grades", default="clean,low,mid,high", help="impairment grades of the known-law runs")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    result = {} if args.skip_real else {"real": real_drives(args.data)}
    if not args.skip_known:
        result["known_laws"] = known_laws(args.draws, tuple(args.grades.split(",")))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
