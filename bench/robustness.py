"""Robustness of the observer bank to recording impairments (issue 9, item 4).

For each condition (a named impairment grade, or one impairment of issue 9's table alone)
and each bank variant, on the same seeded runs:

- nominal drives: the fraction of followers flagged, of runs with any flag, and of
  followers isolated (false isolations);
- attacked drives, per attack family (those of ``forensic evaluate`` plus FDI offsets down
  to 0.2 m/s^2, replay of another window, DoS, V2I wrong mode, mixed DDoS + V2I FDI): the
  detection probability over attacked vehicles (a flag at or after the attack start; a flag
  before it counts as early, not detected), the mean delay, and the isolation accuracy
  (a detected attacked vehicle is isolated exactly when V2I-attacked).

Runs go through the batched simulator (:func:`forensic.batch.simulate_batch`) and bank
(:func:`forensic.observer.run_bank`, flags only) chunk by chunk, in worker processes. The
variants are read from :data:`forensic.observer.VARIANTS` at run time (``--variants`` to
choose); each runs with its default :class:`forensic.observer.BankConfig`.

Usage: ``python bench/robustness.py [--runs 10] [--grades clean,low,mid,high,gap-noise,...]
[--variants a,b] [--seed 0] [--duration 60] [--rate 100] [--workers 2] [--json OUT.json]``.
``--runs`` is per attack family and the number of nominal drives.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from datetime import UTC, datetime
from multiprocessing import get_context
from typing import Any

import numpy as np

from forensic.attacks import Attack
from forensic.batch import simulate_batch
from forensic.calibration import base_scenario, random_vehicles, random_window
from forensic.impairments import CLEAN, GRADES, Impairments, with_fields
from forensic.observer import VARIANTS, BankConfig, run_bank
from forensic.profiles import LeaderProfile
from forensic.scenarios import Scenario
from forensic.self_calibration import thresholds_for_impairments

#: Single impairments of issue 9's table (each alone on a clean drive) and its "mid" combination.
SINGLES: dict[str, dict[str, Any]] = {
    "gap-noise-0.15": {"noise_gap_m": 0.15},
    "accel-noise-0.1": {"noise_accel_mps2": 0.1},
    "accel-bias-0.02": {"bias_accel_mps2": 0.02},
    "disturbance-0.01": {"disturbance_mps2": 0.01},
    "noise+loss+latency": {"noise_speed_mps": 0.1, "noise_accel_mps2": 0.1, "noise_gap_m": 0.15,
                           "v2v_loss": 0.08, "v2v_latency_s": 0.05, "v2i_latency_s": 0.05},
}
FAMILIES = ("v2v/dos", "v2v/dos-cut", "v2v/fdi", "v2v/fdi-offset-0.2", "v2v/fdi-offset-0.5",
            "v2v/fdi-offset-1.0", "v2v/replay", "v2i/fdi", "v2i/dos", "v2i/replay", "mixed")


def condition(name: str) -> Impairments:
    """A named grade or a single impairment of :data:`SINGLES`."""
    if name in GRADES:
        return GRADES[name]
    if name in SINGLES:
        return with_fields(CLEAN, SINGLES[name], name)
    raise SystemExit(f"unknown condition {name!r}; known: {', '.join([*GRADES, *SINGLES])}")


def _attacks(family: str, rng: np.random.Generator, sc: Scenario, n: int, D: float
             ) -> tuple[tuple[Attack, ...], tuple[tuple[float, int], ...]]:
    """One attack of a family, from a start uniform in [0.3, 0.5] of the drive, to the end."""
    start = round(float(rng.uniform(0.3, 0.5)) * D, 2)
    veh = random_vehicles(rng, n)
    other = 3 - sc.mode
    kind = family.split("/")[-1]
    if family.startswith("v2v/fdi-offset"):
        value = float(family.rsplit("-", 1)[1]) * float(rng.choice([-1.0, 1.0]))
        return (Attack("v2v", "fdi-offset", veh, start, value=value),), ()
    if family == "v2v/fdi":
        return (Attack("v2v", "fdi", veh, start, value=round(float(rng.uniform(-2.5, 2.5)), 3)),), ()
    if family == "v2v/replay":  # another window of the drive, replayed in a loop
        return (Attack("v2v", "replay", veh, start, window_s=round(float(rng.uniform(4.0, min(8.0, start))), 1)),), ()
    if family in ("v2v/dos", "v2v/dos-cut"):
        return (Attack("v2v", kind, veh, start),), ()
    if family == "v2i/fdi":  # the wrong mode
        return (Attack("v2i", "fdi", veh, start, mode=other),), ()
    if family == "v2i/dos":  # the infrastructure switches while the vehicles cannot hear it
        at = round(start + float(rng.uniform(1.0, 0.25 * D)), 2)
        return (Attack("v2i", "dos", veh, start),), ((at, other),)
    if family == "v2i/replay":  # a window holding a mode switch: old and new modes alternate
        window = round(float(rng.uniform(2.0, min(8.0, start))), 1)
        at = round(start - window * float(rng.uniform(0.2, 0.8)), 2)
        return (Attack("v2i", "replay", veh, start, window_s=window),), ((at, other),)
    # mixed: DDoS on the block and the wrong mode on one of its vehicles
    target = (int(rng.choice(veh)),)
    return (Attack("v2v", "dos", veh, start), Attack("v2i", "fdi", target, start, mode=other)), ()


def campaign(runs: int, seed: int, duration_s: float, rate_hz: float, imp: Impairments
             ) -> tuple[list[Scenario], list[LeaderProfile], list[str]]:
    """``runs`` nominal drives and ``runs`` per family, the same for every condition."""
    rng = np.random.default_rng(seed)
    n_veh = 12
    scenarios, profiles, labels = [], [], []
    for family in ("nominal", *FAMILIES):
        for r in range(runs):
            prof = ("highway", "urban")[r % 2]
            sc = base_scenario(f"{family}-{r}", prof, duration_s, rate_hz, 0.1, n_veh,
                               int(rng.integers(0, 2**31 - 1)), imp)
            pr = random_window(rng, prof, duration_s)
            if family != "nominal":
                attacks, schedule = _attacks(family, rng, sc, n_veh - 1, duration_s)
                sc = replace(sc, attacks=attacks, mode_schedule=schedule)
            scenarios.append(sc)
            profiles.append(pr)
            labels.append(family)
    return scenarios, profiles, labels


def _chunk(scenarios: list[Scenario], profiles: list[LeaderProfile], variants: tuple[str, ...],
           configs: dict[str, BankConfig] | None = None) -> dict[str, Any]:
    """Simulate one chunk and keep, per variant, the first detection and isolation samples.

    ``configs`` maps a label of ``variants`` to its configuration (default: the variant's
    defaults, the label being the variant's name)."""
    sim = simulate_batch(scenarios, profiles)
    truth = sim.truth_v2v | sim.truth_v2i
    any_t = truth.any(axis=2)
    out: dict[str, Any] = {
        "onset_k": np.where(any_t.any(axis=1), np.argmax(any_t, axis=1), -1),
        "v2v": sim.truth_v2v.any(axis=1), "v2i": sim.truth_v2i.any(axis=1), "flags": {},
    }
    for v in variants:
        cfg = (configs or {}).get(v) or replace(BankConfig(), variant=v)
        o = run_bank(sim.inputs, cfg, series=False)
        out["flags"][v] = (o.detected_k, o.isolated_k)
    return out


def calibrated_config(variant: str, imp: Impairments, runs: int, seed: int, duration_s: float, rate_hz: float,
                      pfa: float) -> tuple[BankConfig, dict[str, float]]:
    """The variant with thresholds calibrated for a condition, as ``forensic replay`` does per
    log and ``forensic evaluate --threshold-policy calibrated`` per grade
    (:func:`forensic.self_calibration.thresholds_for_impairments`)."""
    base = replace(BankConfig(), variant=variant)
    j = thresholds_for_impairments(base, imp, duration_s=duration_s, rate_hz=rate_hz, runs=runs, seed=seed, pfa=pfa)
    return replace(base, **j), j


def run_condition(scenarios: list[Scenario], profiles: list[LeaderProfile], variants: tuple[str, ...],
                  chunk: int, pool: ProcessPoolExecutor | None,
                  configs: dict[str, BankConfig] | None = None) -> dict[str, Any]:
    """Every chunk of one condition, concatenated in run order."""
    jobs = [(scenarios[a:a + chunk], profiles[a:a + chunk]) for a in range(0, len(scenarios), chunk)]
    if pool is None:
        parts = [_chunk(s, p, variants, configs) for s, p in jobs]
    else:
        parts = [f.result() for f in [pool.submit(_chunk, s, p, variants, configs) for s, p in jobs]]
    return {
        "onset_k": np.concatenate([p["onset_k"] for p in parts]),
        "v2v": np.concatenate([p["v2v"] for p in parts]),
        "v2i": np.concatenate([p["v2i"] for p in parts]),
        "flags": {v: tuple(np.concatenate([p["flags"][v][j] for p in parts]) for j in range(2)) for v in variants},
    }


def metrics(res: dict[str, Any], labels: list[str], variant: str, dt_s: float) -> dict[str, Any]:
    """False alarms on nominal drives and detection per family for one variant."""
    det, iso = res["flags"][variant]
    lab = np.array(labels)
    nom = lab == "nominal"
    out: dict[str, Any] = {
        "nominal": {"followers_flagged": float((det[nom] >= 0).mean()),
                    "runs_flagged": float((det[nom] >= 0).any(axis=1).mean()),
                    "followers_isolated": float((iso[nom] >= 0).mean())},
        "families": {},
    }
    att_all = res["v2v"] | res["v2i"]
    onset = res["onset_k"][:, None]
    tot_att = tot_det = tot_early = tot_iso_ok = tot_iso_n = 0
    delays_all = []
    unatt_flag = unatt_n = 0
    for fam in FAMILIES:
        m = lab == fam
        att = att_all[m]
        d = det[m]
        on = onset[m]
        hit = att & (d >= on)
        early = att & (d >= 0) & (d < on)
        delays = ((d - on) * dt_s)[hit]
        v2i = res["v2i"][m]
        ok = ((iso[m] >= 0) == v2i) & hit
        out["families"][fam] = {
            "attacked_vehicles": int(att.sum()),
            "detection_probability": float(hit.sum() / att.sum()) if att.any() else None,
            "early": float(early.sum() / att.sum()) if att.any() else None,
            "mean_delay_s": float(delays.mean()) if delays.size else None,
            "isolation_accuracy": float(ok.sum() / hit.sum()) if hit.any() else None,
        }
        tot_att += int(att.sum())
        tot_det += int(hit.sum())
        tot_early += int(early.sum())
        tot_iso_ok += int(ok.sum())
        tot_iso_n += int(hit.sum())
        delays_all.append(delays)
        unatt_flag += int(((d >= 0) & ~att).sum())
        unatt_n += int((~att).sum())
    dl = np.concatenate(delays_all)
    out["attacked"] = {"detection_probability": tot_det / tot_att, "early": tot_early / tot_att,
                       "mean_delay_s": float(dl.mean()) if dl.size else None,
                       "isolation_accuracy": tot_iso_ok / tot_iso_n if tot_iso_n else None,
                       "unattacked_flagged": unatt_flag / unatt_n}
    return out


def _f(x: float | None, pct: bool = True) -> str:
    if x is None:
        return "-"
    return f"{100 * x:.1f}" if pct else f"{x:.2f}"


def print_tables(results: dict[str, dict[str, Any]], variants: tuple[str, ...]) -> None:
    """Markdown tables: false alarms and overall detection; detection and delay per family."""
    print("| condition | variant | followers flagged % | runs flagged % | followers isolated % | "
          "attacked vehicles detected % | flagged before the start % | mean delay s | isolation acc. % | "
          "unattacked flagged % |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cond, by_v in results.items():
        for v in variants:
            m = by_v[v]
            n, a = m["nominal"], m["attacked"]
            print(f"| {cond} | {v} | {_f(n['followers_flagged'])} | {_f(n['runs_flagged'])} | "
                  f"{_f(n['followers_isolated'])} | {_f(a['detection_probability'])} | {_f(a['early'])} | "
                  f"{_f(a['mean_delay_s'], False)} | {_f(a['isolation_accuracy'])} | {_f(a['unattacked_flagged'])} |")
    print()
    print("Per family: detected % / mean delay s / isolation accuracy %")
    print()
    print("| condition | variant | " + " | ".join(FAMILIES) + " |")
    print("|---|---|" + "---|" * len(FAMILIES))
    for cond, by_v in results.items():
        for v in variants:
            cells = []
            for fam in FAMILIES:
                c = by_v[v]["families"][fam]
                cells.append(f"{_f(c['detection_probability'])} / {_f(c['mean_delay_s'], False)} / "
                             f"{_f(c['isolation_accuracy'])}")
            print(f"| {cond} | {v} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="nominal drives, and attacked drives per family")
    parser.add_argument("--grades", default=",".join([*GRADES, *SINGLES]),
                        help=f"conditions: grades ({', '.join(GRADES)}) and single impairments ({', '.join(SINGLES)})")
    parser.add_argument("--variants", default=None, help="bank variants (default: every one of forensic.observer.VARIANTS)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--chunk", type=int, default=40, help="runs per chunk (memory: about 10 MB per run at 100 Hz)")
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument("--thresholds", default="fixed",
                        help="fixed (each variant's defaults), calibrated (per condition, as replay's self-calibration "
                             "does per log; labels VARIANT+cal), or both")
    parser.add_argument("--cal-runs", type=int, default=40, help="nominal drives per calibration")
    parser.add_argument("--pfa", type=float, default=0.005, help="target false alarms per vehicle of the calibration")
    args = parser.parse_args()
    base_variants = tuple(args.variants.split(",")) if args.variants else tuple(VARIANTS)
    for v in base_variants:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    kinds = {"fixed": ("fixed",), "calibrated": ("calibrated",), "both": ("fixed", "calibrated")}[args.thresholds]
    variants = tuple(v if k == "fixed" else f"{v}+cal" for v in base_variants for k in kinds)
    conds = [c.strip() for c in args.grades.split(",") if c.strip()]
    imps = {c: condition(c) for c in conds}
    t_start = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    pool = ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) if args.workers > 1 else None
    try:
        for c, imp in imps.items():
            t0 = time.perf_counter()
            scenarios, profiles, labels = campaign(args.runs, args.seed, args.duration, args.rate, imp)
            configs: dict[str, BankConfig] = {}
            for label in variants:
                if label.endswith("+cal"):
                    configs[label], j = calibrated_config(label[:-4], imp, args.cal_runs, args.seed, args.duration,
                                                          args.rate, args.pfa)
                    print(f"# {c}: {label} thresholds J_DS = {j['J_DS']:.4g}, J_IS = {j['J_IS']:.4g}", flush=True)
            res = run_condition(scenarios, profiles, variants, args.chunk, pool, configs)
            results[c] = {v: metrics(res, labels, v, 1.0 / args.rate) for v in variants}
            print(f"# {c} ({imp.label}): {len(scenarios)} runs in {time.perf_counter() - t0:.1f} s", flush=True)
    finally:
        if pool is not None:
            pool.shutdown()
    wall = time.perf_counter() - t_start
    print()
    print(f"`python bench/robustness.py --runs {args.runs} --seed {args.seed} --duration {args.duration:g} "
          f"--rate {args.rate:g} --workers {args.workers}`; {platform.node()} ({os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}), {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, "
          f"{wall:.0f} s wall; each variant with its default configuration (observer variants at the paper's "
          f"J_DS = 0.25 m^2, J_IS = 0.75 m; noise-aware ones at their thresholds derived per log); "
          f"{args.runs} nominal drives and {args.runs} per family, 12 vehicles.")
    print()
    print_tables(results, variants)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"setup": vars(args), "conditions": {c: imps[c].to_json() for c in conds},
                       "results": results}, f, indent=1, sort_keys=True)


if __name__ == "__main__":
    main()
