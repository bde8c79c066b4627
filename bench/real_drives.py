"""Identification benchmark on the real drives in ../shared/data (docs/identification.md
records a run; the simulations with known laws are bench/known_laws.py).

1. Real drives (NGSIM I-80 lanes 1-4, the OpenACC platoon) and simulated platoons led by the
   real UDDS and HWFET leaders with heterogeneous known laws (at ``--led-grades``): per
   follower the log's kinematic consistency (``a - v'``, ``h' - (v_p - v)``); identified on
   60 % of each log (``--splits``: the first 60 % or the last), replayed with ``forensic
   replay`` on the disjoint 40 % with the identified and the paper's model, for each of
   ``--variants`` and with recovered-control at thresholds taken from the fit segment's own
   replay; the best static linear car-following law's error on both segments; the
   designed gains (``forensic design --model``) when the paper's do not stabilise an
   identified law.
2. Attacks spliced into those drives from 30 % into the replayed segment: one follower runs
   its urban law while the infrastructure says highway (V2I), or, for a follower whose law
   reads ``u_p``, receives ``u_p + 1 m/s^2`` (V2V FDI); it and the followers behind it go
   through their identified laws, written over the log (``replace``) or added to it as the
   attack's effect (``effect``). Detection (at or after the onset, and only of a follower
   the nominal replay does not flag), delay, isolation, and the attacked follower's peak
   against its nominal peak.

Run: ``python bench/real_drives.py [--data ../shared/data] [--variants ...] [--splits first,last]
[--led-grades clean,mid] [--only NAME,...] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
from splicing import splice  # bench/ is on sys.path when run

from forensic import identification as idf
from forensic.app.options import ReplayOptions
from forensic.errors import ForensicError
from forensic.identification_run import LogSignals, identify
from forensic.impairments import GRADES
from forensic.model import PlatoonModel
from forensic.profiles import profile_from_trace
from forensic.replay import trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import Trace, read_trace, write_trace

FORENSIC = str(Path(sys.executable).with_name("forensic"))


def ingest(data: Path, folder: Path, grades: tuple[str, ...] = ("clean",)) -> dict[str, Trace]:
    """The real logs (NGSIM lanes, OpenACC) and UDDS/HWFET-led heterogeneous platoons
    recorded at each impairment grade of ``grades``."""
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
        for grade in grades:
            sc = Scenario(f"{name}-led", "", n_vehicles=5, mode=1, duration_s=600.0, rate_hz=10.0,
                          uncertainty=Uncertainty(std=0.02), model=PlatoonModel(followers=followers),
                          impairments=GRADES[grade])
            logs[f"{name}-led (simulated, known laws, {grade})"] = simulate(sc, leader, seed=1)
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


def _gains_file(model: PlatoonModel, model_file: Path, folder: Path) -> Path | None:
    """None when the paper's gains stabilise every observer of ``model``; else a gains file
    of ``forensic design --model`` (one certified gain per mode for every follower law)."""
    try:
        ReplayOptions.parse("recovered-control").bank_config(model).validate()  # the observers need the gains
        return None
    except ForensicError:
        pass
    out, failed = folder / "designed-gains.json", ""
    # The default design settings first; then a slower observer with a larger gain (every
    # error mode still decays: the LMI needs A - L C stable, not the plant).
    # Last, mode 2 (urban, which a log without mode_ref never runs: the paper's urban law
    # with each follower's own Sigma) at the default gain bound (OpenACC, docs/identification.md).
    slow = "[design]\ndecay_rate_per_s = 0.0\ngain_bound = 200.0\n"
    for settings in ("", slow, slow + "[design.modes.2]\ngain_bound = 20.0\n"):
        cmd = [FORENSIC, "design", "--model", str(model_file), "--out", str(out)]
        if settings:
            (folder / "design.toml").write_text(settings)
            cmd += ["--config", str(folder / "design.toml")]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode == 0:
            return out
        failed = p.stderr.strip()[-300:]
    raise ForensicError(f"paper's gains unstable and design failed: {failed}")


#: The pseudo-variant replayed with thresholds taken from the fit segment's own replay.
FIT_THRESHOLDS = "recovered-control+fit-thresholds"


def verdicts(trace: Trace, model_file: Path | None, variant: str, folder: Path, gains: Path | None = None,
             after_s: float | None = None, thresholds: dict | None = None) -> dict:
    """``forensic replay`` of ``trace`` (the CLI, default options but the variant): per
    follower the flag, its time, the isolation, the largest ``r_c`` over ``J_DS``, and for
    the noise-aware variants the largest control deviation ``|rho|`` against its threshold."""
    src, out = folder / "replayed.parquet", folder / "findings.json"
    write_trace(trace, src)
    cmd = [FORENSIC, "replay", str(src), "--out", str(out), "--variant", variant.split("+")[0]]
    if variant == FIT_THRESHOLDS:
        if not thresholds:
            return {"error": "no thresholds from the fit segment"}
        cmd += ["--j-ds", repr(thresholds["J_DS"]), "--j-is", repr(thresholds["J_IS"])]
    cmd += ["--model", str(model_file)] if model_file else []
    cmd += ["--gains", str(gains)] if gains else []
    p = subprocess.run(cmd, capture_output=True, text=True)
    if not out.is_file() or p.returncode > 2:
        return {"error": p.stderr.strip()[-300:]}
    d = json.loads(out.read_text())
    res = pl.read_parquet(folder / "findings.residuals.parquet")
    jds = float(d["config"]["thresholds"]["J_DS"])
    per: dict = {}
    for v in d["vehicles"]:
        i = v["index"]
        if i == 0:
            continue
        r = res.filter(pl.col("vehicle") == i)
        rc = r["r_c"].drop_nulls()
        row = {"peak_over_threshold": round(float(rc.max()) / jds, 2) if rc.len() else None,
               "evaluated_fraction": v.get("evaluated_fraction")}
        # The raw peak (r_c; for the noise-aware variants |rho|, m/s^2): thresholds derived
        # for each log differ between a log and its spliced copy.
        raw = "u_dev_mps2" if "u_dev_mps2" in r.columns else "r_c"
        whole = r[raw].drop_nulls().abs()
        row["raw_peak"] = float(whole.max()) if whole.len() else None
        psi = r["psi_m"].drop_nulls().abs()
        row["raw_peak_psi"] = float(psi.max()) if psi.len() else None
        if after_s is not None:
            late = r.filter(pl.col("t_s") >= after_s)[raw].drop_nulls().abs()
            row["raw_peak_after"] = float(late.max()) if late.len() else None
        if "u_dev_mps2" in r.columns and v.get("noise"):
            u = r["u_dev_mps2"].drop_nulls().to_numpy()
            mode1 = v["noise"]["filters"][0]["modes"]["1"]
            row.update(max_abs_rho_mps2=round(float(np.abs(u).max()), 3) if u.size else None,
                       rms_rho_mps2=round(float(np.sqrt(np.mean(u**2))), 3) if u.size else None,
                       threshold_mps2=mode1["threshold_mps2"], noise_sigma_rho_mps2=mode1["sigma_rho_mps2"])
        per[str(i)] = row
    for v in d["vehicles"]:
        if str(v["index"]) in per and v.get("not_evaluated"):
            per[str(v["index"])]["not_evaluated"] = {k: v["not_evaluated"].get(k) for k in (
                "code", "fit_error_mps2", "smallest_detectable_mps2", "detector_flagged_s", "detector_isolated_s")}
    return {"flagged": d["summary"]["v2x_detected"], "isolated": d["summary"]["v2i_isolated"],
            "not_evaluated": d["summary"].get("not_evaluated", []),
            "flagged_by_detector": sorted(d["summary"]["v2x_detected"] + [
                int(i) for i, f in per.items() if (f.get("not_evaluated") or {}).get("detector_flagged_s") is not None]),
            "detected_s": {str(v["index"]): v["v2x_detected_s"] for v in d["vehicles"] if v["v2x_detected_s"] is not None},
            "verdict": d["summary"]["verdict"], "gains": "designed" if gains else "paper", "followers": per}


def consistency(trace: Trace) -> dict:
    """Model-free checks of a log's kinematics, per follower: RMS of ``a - v'`` (the
    accelerometer against the speed's slope) and of ``h' - (v_p - v)`` (the gap's slope
    against the relative speed), and the largest drift of the gap from the integrated
    relative speed. Any law's observer reads these inconsistencies as departures."""
    out = {}
    frame = trace.frame.sort(["vehicle", "t_ns"])
    parts = [frame.filter(pl.col("vehicle") == i) for i in range(trace.n_vehicles)]
    for i in range(1, trace.n_vehicles):
        p, q = parts[i], parts[i - 1]
        t = p["t_ns"].to_numpy() / 1e9
        v, a, h = p["speed_mps"].to_numpy(), p["accel_mps2"].to_numpy(), p["gap_m"].to_numpy()
        vp = np.interp(t, q["t_ns"].to_numpy() / 1e9, q["speed_mps"].to_numpy())  # stamps may differ (jitter)
        rel = vp - v
        drift = h - h[0] - np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * np.diff(t))])
        out[str(i)] = {"rms_a_minus_dv_dt_mps2": round(float(np.sqrt(np.mean((a - np.gradient(v, t)) ** 2))), 3),
                       "rms_dh_dt_minus_rel_speed_mps": round(float(np.sqrt(np.mean((np.gradient(h, t) - rel) ** 2))), 3),
                       "max_gap_drift_m": round(float(np.abs(drift).max()), 2)}
    return out


def best_linear_law(fit: Trace, test: Trace) -> dict:
    """The best static linear car-following law ``a(t) = c0 h + c1 v + c2 (v_p - v) + c3``
    at a reaction delay of 0, 0.5, 1 or 1.5 s, least squares on ``fit`` (delay chosen there):
    its acceleration error on ``fit`` and on the disjoint ``test``. No law of that family
    does better on the fit segment; on ``test`` it says how well any such law predicts."""
    def signals(trace: Trace, i: int) -> tuple[np.ndarray, ...]:
        f = trace.frame.sort("t_ns")
        p, q = f.filter(pl.col("vehicle") == i), f.filter(pl.col("vehicle") == i - 1)
        vp = np.interp(p["t_ns"].to_numpy(), q["t_ns"].to_numpy(), q["speed_mps"].to_numpy())
        return p["gap_m"].to_numpy(), p["speed_mps"].to_numpy(), p["accel_mps2"].to_numpy(), vp

    out = {}
    for i in range(1, fit.n_vehicles):
        (h, v, a, vp), (th, tv, ta, tvp) = signals(fit, i), signals(test, i)
        best = None
        for d in (0, 5, 10, 15):
            X = np.column_stack([h[:h.size - d], v[:h.size - d], (vp - v)[:h.size - d], np.ones(h.size - d)])
            beta = np.linalg.lstsq(X, a[d:], rcond=None)[0]
            r_in = a[d:] - X @ beta
            Xt = np.column_stack([th[:th.size - d], tv[:th.size - d], (tvp - tv)[:th.size - d], np.ones(th.size - d)])
            r_out = ta[d:] - Xt @ beta
            row = {"delay_s": d / 10, "rms_fit_mps2": round(float(np.sqrt(np.mean(r_in**2))), 3),
                   "r2_fit": round(1.0 - float(np.mean(r_in**2) / np.var(a[d:])), 3),
                   "rms_test_mps2": round(float(np.sqrt(np.mean(r_out**2))), 3),
                   "max_abs_test_mps2": round(float(np.abs(r_out).max()), 3),
                   "accel_std_mps2": round(float(np.std(a)), 3)}
            if best is None or row["rms_fit_mps2"] < best["rms_fit_mps2"]:
                best = row
        out[str(i)] = best
    return out


def _laws(section: dict) -> dict:
    def est(block: dict, name: str) -> list:
        return [block[name]["estimate"], block[name]["ci95"]] if name in block else []

    return {i: {"structure": r["structure"], "cacc_law": r["v2v_term"], "at_bound": r["at_bound"],
                **{k: est(r["modes"]["1"], k) for k in ("kp", "kd", "kdd", "T", "ff_u", "ff_a") if k in r["modes"]["1"]},
                "standstill_m": est(r["shared"], "standstill_m"),
                "sigma_s": est(r["shared"], "engine_time_constant_s"),
                "fit_residual_std": r["fit"]["residual_std"], "windows": r["fit"]["windows"],
                "criterion": "in sample" if "in sample" in r["criterion"] else "held-out",
                "rejected_blocks": len(r["segments_rejected"]), "ljung_box_p": r["fit"]["whiteness"]["p_value"]}
            for i, r in section["followers"].items()}


def _attack(trace: Trace, model: PlatoonModel, model_file: Path, j: int, t_a: float, kind: str, how: str,
            window: tuple[float, float], variants: tuple[str, ...], folder: Path, gains: Path | None,
            nominal: dict, thresholds: dict | None) -> dict:
    spliced = cut(splice(trace, model, j, t_a, kind, how), *window)
    onset = t_a - window[0]
    out: dict = {"follower": j, "onset_s": round(onset, 2)}
    for variant in variants:
        v = verdicts(spliced, model_file, variant, folder, gains, after_s=onset, thresholds=thresholds)
        det = v.get("detected_s", {}).get(str(j))
        # Could any threshold tell them apart? The attacked follower's peak after the onset
        # against its peak over the whole nominal replay (> 1: a threshold between the two
        # is quiet on the nominal drive and flags the attack, for this follower alone).
        peak = (v.get("followers") or {}).get(str(j), {}).get("raw_peak_after")
        base = (nominal[variant]["identified"].get("followers") or {}).get(str(j), {}).get("raw_peak")
        # A flag before the onset is not a detection of the attack (a false alarm); nor is a
        # flag of a follower the nominal replay of the same segment flags too.
        quiet = str(j) not in nominal[variant]["identified"].get("detected_s", {})
        out[variant] = {"detected": det is not None and det >= onset and quiet,
                        "flagged_after_onset": det is not None and det >= onset,
                        "flagged_in_nominal_replay": not quiet,
                        "flagged_before_onset": det is not None and det < onset,
                        "delay_s": None if det is None else round(det - onset, 2),
                        "isolated": j in v.get("isolated", []), "flagged": v.get("flagged"),
                        "not_evaluated": j in v.get("not_evaluated", []),
                        "attacked_peak_over_nominal_peak": round(peak / base, 3) if peak and base else None,
                        **({"error": v["error"]} if "error" in v else {})}
    return out


def real_drives(data: Path, variants: tuple[str, ...], splits: tuple[str, ...], grades: tuple[str, ...],
                only: tuple[str, ...] = ()) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        logs = ingest(data, folder, grades)
        for name, trace in logs.items():
            if only and not any(o in name for o in only):
                continue
            trace = with_mode(trace)
            dur = trace.duration_s
            entry: dict = {"duration_s": round(dur, 1), "consistency": consistency(trace)}
            print(f"{name}: {dur:.0f} s; kinematic consistency per follower (rms a - v', rms h' - (v_p - v), "
                  "max gap drift): " + "; ".join(f"{i} {c['rms_a_minus_dv_dt_mps2']:.2f} {c['rms_dh_dt_minus_rel_speed_mps']:.2f} "
                                                f"{c['max_gap_drift_m']:.1f}" for i, c in entry["consistency"].items()), flush=True)
            for split in splits if "simulated" not in name else splits[:1]:
                fit_w, test_w = ((0.0, 0.6 * dur), (0.6 * dur, dur)) if split == "first" else ((0.4 * dur, dur), (0.0, 0.4 * dur))
                fit_part, test_part = cut(trace, *fit_w), cut(trace, *test_w)
                started = time.perf_counter()
                try:
                    model, section = identify([LogSignals(name, trace_to_inputs(fit_part, 1.0, 1)[1])], PlatoonModel())
                except ForensicError as err:
                    entry[split] = {"error": str(err)}
                    print(f"  {split}: identification failed: {err}", flush=True)
                    continue
                seconds = time.perf_counter() - started
                model_file = folder / f"model-{split}.json"
                section["vehicle_ids"] = trace.vehicle_ids
                model_file.write_text(json.dumps({**model.to_json(), "identification": section}))
                design_error = None
                try:
                    gains = _gains_file(model, model_file, folder)
                except ForensicError as err:  # the observers cannot replay; control-residual needs no gain
                    gains, design_error = None, str(err)
                    print(f"  {split}: {err}", flush=True)
                res: dict = {"design_error": design_error,"fit_s": [round(w, 1) for w in fit_w], "test_s": [round(w, 1) for w in test_w],
                             "identify_s": round(seconds, 1), "laws": _laws(section),
                             "best_linear_law": best_linear_law(fit_part, test_part), "replay": {}, "attacks": {}}
                # Thresholds from the identified model's own error on the fit segment: the
                # largest r_c and |psi| of its replay there (recovered-control), for every follower.
                own = verdicts(fit_part, model_file, "recovered-control", folder, gains).get("followers", {})
                peaks = [(f["raw_peak"], f["raw_peak_psi"]) for f in own.values() if f["raw_peak"] and f["raw_peak_psi"]]
                fit_thr = {"J_DS": max(p[0] for p in peaks), "J_IS": max(p[1] for p in peaks)} if peaks else None
                res["fit_thresholds"] = fit_thr
                variants = (*variants, FIT_THRESHOLDS)
                for variant in variants:
                    res["replay"][variant] = {"identified": verdicts(test_part, model_file, variant, folder, gains,
                                                                     thresholds=fit_thr),
                                              "paper": verdicts(test_part, None, variant, folder) if variant != FIT_THRESHOLDS
                                              else {"skipped": "thresholds of the identified model"}}
                n = trace.n_vehicles - 1
                j = max(1, n // 2)
                t_a = test_w[0] + 0.3 * (test_w[1] - test_w[0])
                v2v = [i for i in range(1, n + 1) if model.for_follower(i).mode(1).ff_u != 0.0]
                for kind in ("v2i", "v2v"):
                    target = j if kind == "v2i" else (v2v[len(v2v) // 2] if v2v else None)
                    if target is None:
                        res["attacks"][kind] = {"applicable": False, "reason": "no follower's identified law reads the "
                                                "V2V control (no u_p term): an FDI on a message the law ignores changes nothing the "
                                                "vehicle does, so its kinematics cannot show it"}
                        continue
                    res["attacks"][kind] = {how: _attack(trace, model, model_file, target, t_a, kind, how, test_w, variants,
                                                         folder, gains, res["replay"], fit_thr) for how in ("replace", "effect")}
                entry[split] = res
                _print_split(split, res, variants)
                variants = variants[:-1]
            out[name] = entry
    return out


def _print_split(split: str, res: dict, variants: tuple[str, ...]) -> None:
    print(f"  fit on {res['fit_s']} s, replay on {res['test_s']} s (identified in {res['identify_s']:.0f} s):", flush=True)
    for i, law in res["laws"].items():
        bl = res["best_linear_law"][i]
        print(f"    {i}: {law['structure']} T {law['T'][0]:.2f} [{law['T'][1][0]:.2f}, {law['T'][1][1]:.2f}] at bound "
              f"{law['at_bound']}; fit error a {law['fit_residual_std']['accel_mps2']:.2f} m/s^2 ({law['criterion']}); "
              f"best linear law a error fit {bl['rms_fit_mps2']:.2f} (R2 {bl['r2_fit']:.2f}) test {bl['rms_test_mps2']:.2f} "
              f"max {bl['max_abs_test_mps2']:.2f} (a std {bl['accel_std_mps2']:.2f})", flush=True)
    if res.get("fit_thresholds"):
        print(f"    thresholds from the fit segment's own replay: J_DS {res['fit_thresholds']['J_DS']:.3g} m^2, "
              f"J_IS {res['fit_thresholds']['J_IS']:.3g} m", flush=True)
    for variant in variants:
        for which in ("identified", "paper"):
            v = res["replay"][variant][which]
            if "skipped" in v:
                continue
            if "error" in v:
                print(f"    {variant} {which}: {v['error']}", flush=True)
                continue
            rows = []
            for i, f in v["followers"].items():
                cell = f"{i}{'F' if int(i) in v['flagged'] else '-'} x{f['peak_over_threshold']}"
                if "max_abs_rho_mps2" in f:
                    cell += f" |rho| {f['max_abs_rho_mps2']} / thr {f['threshold_mps2']:.2f}"
                rows.append(cell)
            print(f"    {variant:17s} {which:10s} ({v['gains']} gains) flagged {v['flagged']} not evaluated "
                  f"{v['not_evaluated']} (detector flagged {v['flagged_by_detector']}): " + "; ".join(rows), flush=True)
    for kind, a in res["attacks"].items():
        if not a.get("applicable", True):
            print(f"    spliced {kind}: not applicable ({a['reason']})", flush=True)
            continue
        for how, r in a.items():
            print(f"    spliced {kind} ({how}) on {r['follower']} at {r['onset_s']} s: " + "; ".join(
                f"{var} " + ("detected" if r[var]["detected"] else "not evaluated" if r[var].get("not_evaluated")
                             else "flagged before onset" if r[var]["flagged_before_onset"]
                             else "flagged after onset, but also in the nominal replay" if r[var]["flagged_after_onset"]
                             else "missed") + f" delay {r[var]['delay_s']} isolated {r[var]['isolated']}"
                f" peak/nominal peak {r[var]['attacked_peak_over_nominal_peak']}"
                for var in variants), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--variants", default="recovered-control,control-residual,combined",
                        help="variants the real drives are replayed with")
    parser.add_argument("--splits", default="first,last",
                        help="first: fit on the first 60 %%, replay the last 40 %%; last: fit on the last 60 %%, replay the first 40 %%")
    parser.add_argument("--led-grades", default="clean,mid", help="impairment grades of the UDDS/HWFET-led platoons")
    parser.add_argument("--only", default="", help="only the logs whose name contains one of these (comma-separated)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    result = {"real": real_drives(
        args.data, tuple(args.variants.split(",")), tuple(args.splits.split(",")), tuple(args.led_grades.split(",")),
        tuple(x for x in args.only.split(",") if x))}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
