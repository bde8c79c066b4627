"""Identification on simulations with known laws (docs/identification.md records a run).

Follower 2 of a 3-vehicle platoon runs a random law of each structure (300 s of the urban
drive at 10 Hz, light process noise, each impairment grade); the known structure is fitted
(coverage of the 95 % intervals, parameter by parameter) and ``identify`` chooses the
structure (how often it picks the true one).

Run: ``python bench/known_laws.py [--draws 5] [--grades clean,low,mid,high]
[--structures cacc-u,cacc-a,acc,human] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import zlib
from pathlib import Path

import numpy as np

from forensic import identification as idf
from forensic.identification_run import LogSignals, follower_data, identify
from forensic.impairments import GRADES
from forensic.model import PlatoonModel
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate

SCALE = np.array([0.05, 0.01, 0.02])


def known_laws(draws: int, grades: tuple[str, ...] = ("clean", "low", "mid", "high"),
               structures: tuple[str, ...] = idf.STRUCTURES) -> dict:
    out: dict = {}
    for grade in grades:
        for structure in structures:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--draws", type=int, default=5)
    parser.add_argument("--grades", default="clean,low,mid,high", help="impairment grades, comma-separated")
    parser.add_argument("--structures", default=",".join(idf.STRUCTURES), help="true structures, comma-separated")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    grades, structures = tuple(args.grades.split(",")), tuple(args.structures.split(","))
    bad = [g for g in grades if g not in GRADES] + [s for s in structures if s not in idf.STRUCTURES]
    if bad or args.draws < 1:
        parser.error(f"unknown grade or structure {bad}" if bad else "--draws must be at least 1")
    result = {"known_laws": known_laws(args.draws, grades, structures)}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
