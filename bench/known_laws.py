"""Identification on simulations with known laws (docs/identification.md records a run).

For each impairment grade and each true structure, ``--draws`` random follower laws
(:func:`forensic.identification.random_follower_law`, parameters away from the paper's):
follower 2 of a 3-vehicle platoon runs the drawn law (300 s of the urban drive at 10 Hz,
process noise std 0.02, the grade's impairments on top). Per draw:

- **coverage**: ``identify`` restricted to the true structure; is each true parameter in
  its reported 95 % interval? Counted per parameter, and separately for the parameters the
  report calls identified (``identified: true``) and those it calls not identified;
- **structure**: ``identify`` over every structure; did it choose the true one?
- **verdicts**: the nominal log and an attacked one (the same drive and seed; from 200 s
  follower 2 runs its urban law while the infrastructure says highway, a V2I attack)
  replayed in-process (``forensic replay``'s defaults, ``threshold_policy`` auto) with the
  identified model and with the true one, for the default variant (control-residual) and
  recovered-control: the same flagged followers and the same isolated ones?

Run: ``python bench/known_laws.py [--draws 5] [--grades clean,low,mid,high]
[--structures cacc-u,cacc-a,acc,human] [--variants control-residual,recovered-control]
[--duration 300] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from forensic import identification as idf
from forensic.app.options import ReplayOptions
from forensic.attacks import Attack
from forensic.errors import ForensicError
from forensic.identification_run import LogSignals, identification_grid, identify
from forensic.impairments import GRADES
from forensic.model import PlatoonModel
from forensic.profiles import builtin_profile
from forensic.replay import replay, trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import Trace

#: Follower under identification, and the attack of the attacked run.
FOLLOWER = 2
ATTACK_S = 200.0


def simulated(law_model: PlatoonModel, grade: str, seed: int, duration_s: float, attacked: bool = False) -> Trace:
    attacks = (Attack("v2i", "fdi", (FOLLOWER,), min(ATTACK_S, 0.66 * duration_s), mode=2),) if attacked else ()
    sc = Scenario("known-law", "", n_vehicles=3, mode=1, duration_s=duration_s, rate_hz=10.0,
                  uncertainty=Uncertainty(std=0.02), model=law_model, impairments=GRADES[grade], attacks=attacks)
    return simulate(sc, builtin_profile("urban", duration_s), seed=seed)


def verdict(trace: Trace, model: PlatoonModel, variant: str) -> dict[str, Any]:
    """Flagged and isolated followers of an in-process replay (the CLI's defaults)."""
    opts = ReplayOptions.parse(variant=variant)
    try:
        res = replay(trace, opts.bank_config(model), None, calibration=opts.calibration())
    except ForensicError as err:
        return {"error": str(err)}
    det, iso = res.outputs.detected_k[0], res.outputs.isolated_k[0]
    return {"flagged": [i for i in range(1, det.size + 1) if det[i - 1] >= 0],
            "isolated": [i for i in range(1, iso.size + 1) if iso[i - 1] >= 0]}


def coverage(section: dict[str, Any], true: dict[str, float]) -> dict[str, dict[str, Any]]:
    """Per parameter: in its 95 % interval, and whether the report calls it identified."""
    rep = section["followers"][str(FOLLOWER)]
    rows = {**rep["modes"]["1"], **rep["shared"]}
    return {name: {"inside": bool(r["ci95"][0] <= true[name] <= r["ci95"][1]),
                   "identified": bool(r.get("identified", True)),
                   "z": None if not r["se"] else round((r["estimate"] - true[name]) / r["se"], 2)}
            for name, r in rows.items() if name in true}


def one_draw(task: tuple[str, str, int, Any, dict[str, float], float, tuple[str, ...]]) -> dict[str, Any]:
    grade, structure, draw, law, true, duration_s, variants = task
    true_model = PlatoonModel(followers={FOLLOWER: law})
    nominal = simulated(true_model, grade, draw, duration_s)
    logs = [LogSignals("sim", trace_to_inputs(nominal, 1.0, grid=identification_grid(nominal))[1])]
    started = time.perf_counter()
    model, section = identify(logs, PlatoonModel(), followers=[FOLLOWER])
    chosen = section["followers"][str(FOLLOWER)]["structure"]
    # The true structure's fit is the same whether it is chosen or fitted alone.
    own = section if chosen == structure else identify(logs, PlatoonModel(), followers=[FOLLOWER],
                                                       structures=(structure,))[1]
    true = {**true, "accel_bias_mps2": GRADES[grade].bias_accel_mps2}
    out: dict[str, Any] = {"true": {k: round(v, 4) for k, v in true.items()},
                           "identify_s": round(time.perf_counter() - started, 1),
                           "coverage": coverage(own, true), "chosen": chosen, "verdicts": {}}
    attacked = simulated(true_model, grade, draw, duration_s, attacked=True)
    for run, trace in (("nominal", nominal), ("v2i-attack", attacked)):
        for variant in variants:
            v_id, v_true = verdict(trace, model, variant), verdict(trace, true_model, variant)
            out["verdicts"][f"{run}/{variant}"] = {"identified": v_id, "true": v_true,
                                                  "same": "error" not in v_id and v_id == v_true}
    missed = [n for n, c in out["coverage"].items() if not c["inside"]]
    print(f"  {grade} {structure} draw {draw}: chose {chosen}; outside their intervals {missed or 'none'}; "
          f"verdicts differ on {[k for k, v in out['verdicts'].items() if not v['same']] or 'none'}", flush=True)
    return out


def known_laws(draws: int, grades: tuple[str, ...] = ("clean", "low", "mid", "high"),
               structures: tuple[str, ...] = idf.STRUCTURES, duration_s: float = 300.0,
               variants: tuple[str, ...] = ("control-residual", "recovered-control"), workers: int = 1
               ) -> dict[str, Any]:
    out: dict[str, Any] = {}
    tasks = []
    for grade in grades:
        for structure in structures:
            rng = np.random.default_rng(zlib.crc32(f"{grade}/{structure}".encode()))
            for d in range(draws):
                law, true = idf.random_follower_law(structure, rng)
                tasks.append((grade, structure, d, law, true, duration_s, variants))
    if workers > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            results = pool.map(one_draw, tasks, chunksize=1)
    else:
        results = [one_draw(task) for task in tasks]
    for grade in grades:
        for structure in structures:
            rows = [r for task, r in zip(tasks, results, strict=True) if task[:2] == (grade, structure)]
            names = list(rows[0]["coverage"])
            per = {n: sum(r["coverage"][n]["inside"] for r in rows) for n in names}
            ident = [c for r in rows for c in r["coverage"].values() if c["identified"]]
            unident = [c for r in rows for c in r["coverage"].values() if not c["identified"]]
            runs = list(rows[0]["verdicts"])
            same = {k: sum(r["verdicts"][k]["same"] for r in rows) for k in runs}
            cell: dict[str, Any] = {"draws": draws, "coverage_95": {n: f"{per[n]}/{draws}" for n in names},
                    "inside": sum(per.values()), "pairs": draws * len(names),
                    "identified_inside": f"{sum(c['inside'] for c in ident)}/{len(ident)}",
                    "not_identified_inside": f"{sum(c['inside'] for c in unident)}/{len(unident)}",
                    "structure_right": f"{sum(r['chosen'] == structure for r in rows)}/{draws}",
                    "chosen": [r["chosen"] for r in rows], "same_verdicts": {k: f"{v}/{draws}" for k, v in same.items()},
                    "draw_rows": rows}
            out[f"{grade}/{structure}"] = cell
            print(f"{grade:5s} {structure:7s}: {cell['inside']}/{cell['pairs']} in their 95 % intervals ("
                  + ", ".join(f"{n} {c}" for n, c in cell["coverage_95"].items())
                  + f"; identified {cell['identified_inside']}, not identified {cell['not_identified_inside']}); "
                  f"structure right {cell['structure_right']} {cell['chosen']}; same verdicts "
                  + ", ".join(f"{k} {v}" for k, v in cell["same_verdicts"].items()), flush=True)
    inside = sum(c["inside"] for c in out.values())
    pairs = sum(c["pairs"] for c in out.values())
    print(f"total: {inside}/{pairs} ({inside / max(pairs, 1):.0%}) (draw, parameter) pairs in their 95 % intervals",
          flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--draws", type=int, default=5)
    parser.add_argument("--grades", default="clean,low,mid,high", help="impairment grades, comma-separated")
    parser.add_argument("--structures", default=",".join(idf.STRUCTURES), help="true structures, comma-separated")
    parser.add_argument("--variants", default="control-residual,recovered-control", help="variants replayed")
    parser.add_argument("--duration", type=float, default=300.0, help="length of each simulated log, s")
    parser.add_argument("--workers", type=int, default=1, help="processes (each draw is one task)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    grades, structures = tuple(args.grades.split(",")), tuple(args.structures.split(","))
    bad = [g for g in grades if g not in GRADES] + [s for s in structures if s not in idf.STRUCTURES]
    if bad or args.draws < 1 or args.duration < 60:
        parser.error(f"unknown grade or structure {bad}" if bad else "--draws must be >= 1 and --duration >= 60")
    result = {"known_laws": known_laws(args.draws, grades, structures, args.duration, tuple(args.variants.split(",")),
                                       max(args.workers, 1))}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
