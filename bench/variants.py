"""Measure every variant of the scheme against the paper's claims (docs/observer-bank.md).

For each case study of the paper (PAPER_NOTES table) and N seeds, and for nominal runs,
prints a markdown table: how often exactly the attacked vehicles are flagged, detection and
isolation delays (mean and max over seeds and attacked vehicles), false flags (vehicles
flagged that were not attacked) and false isolations, per variant.

Run: python bench/variants.py [--seeds 10] [--rate 10] [--profile-udds PATH]
With --profile-udds the urban scenarios use the real EPA UDDS schedule as the leader.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forensic import observer as ob
from forensic.profiles import LeaderProfile, builtin_profile
from forensic.replay import replay
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate

CASES = {
    "paper-v2v-replay": ({3}, set(), 25.0, "r_c,3 > J_DS within 5 s; psi_3 never crosses J_IS"),
    "paper-v2i-fdi": ({8}, {8}, 20.0, "r_c,8 > J_DS within 2 s; psi_8 > J_IS within 2 s of activation"),
    "paper-v2x-mixed": ({5, 6, 7}, {6}, 25.0, "detection within 4 s; only psi_6 crosses J_IS, within 2 s"),
}
NOMINAL = ("nominal-highway", "nominal-urban")
VARIANTS = ("paper", "paper-truth", "measured-inputs", "recovered-control")


@dataclass
class Tally:
    runs: int = 0
    exact: int = 0  # flagged set == attacked set and isolated set == V2I set
    det_delays: list[float] = field(default_factory=list)
    first_delays: list[float] = field(default_factory=list)
    iso_delays: list[float] = field(default_factory=list)
    missed: int = 0
    false_flags: int = 0
    false_isolations: int = 0


def _udds(path: Path) -> LeaderProfile:
    rows = [line.split() for line in path.read_text().replace("\r", "").split("\n")[2:] if line.strip()]
    t = np.array([float(r[0]) for r in rows])
    v = np.array([float(r[1]) for r in rows]) * 0.44704
    return LeaderProfile(str(path), t, v)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--nominal-duration", type=float, default=1369.0)
    parser.add_argument("--profile-udds", type=Path, default=None)
    args = parser.parse_args()
    udds = _udds(args.profile_udds) if args.profile_udds else None
    tallies: dict[tuple[str, str], Tally] = {}
    for name, (attacked, v2i, start, _) in list(CASES.items()) + [(n, (set(), set(), 0.0, "")) for n in NOMINAL]:
        sc = BUILTIN_SCENARIOS[name].with_options(rate_hz=args.rate)
        if name in NOMINAL:
            sc = sc.with_options(duration_s=args.nominal_duration)
        profile = udds if (udds is not None and sc.profile == "urban") else builtin_profile(sc.profile, sc.duration_s)
        for seed in range(args.seeds):
            trace = simulate(sc, profile, seed=seed)
            for variant in VARIANTS:
                res = replay(trace, ob.BankConfig(variant=variant))
                t = res.inputs.t_s
                det = {j + 1: t[k] for j, k in enumerate(res.outputs.detected_k[0]) if k >= 0}
                iso = {j + 1: t[k] for j, k in enumerate(res.outputs.isolated_k[0]) if k >= 0}
                tally = tallies.setdefault((name, variant), Tally())
                tally.runs += 1
                tally.exact += int(set(det) == attacked and set(iso) == v2i)
                tally.missed += len(attacked - set(det))
                tally.false_flags += len(set(det) - attacked)
                tally.false_isolations += len(set(iso) - v2i)
                tally.det_delays += [det[i] - start for i in attacked if i in det]
                if attacked & set(det):
                    tally.first_delays.append(min(det[i] for i in attacked if i in det) - start)
                tally.iso_delays += [iso[i] - det[i] for i in v2i if i in iso]
    src = "real UDDS for urban" if udds is not None else "synthetic profiles"
    print(f"seeds per scenario: {args.seeds}, rate {args.rate:g} Hz, {src}; "
          f"nominal runs {args.nominal_duration:g} s\n")
    print("| scenario | paper's claim | variant | exact verdicts | first detection s (mean / max) | "
          "per-vehicle detection s (mean / max) | isolation after detection s (mean / max) | missed | "
          "false flags | false isolations |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in list(CASES) + list(NOMINAL):
        claim = CASES[name][3] if name in CASES else "no flag"
        for variant in VARIANTS:
            t = tallies[(name, variant)]
            dd = f"{np.mean(t.det_delays):.2f} / {np.max(t.det_delays):.2f}" if t.det_delays else "-"
            fd = f"{np.mean(t.first_delays):.2f} / {np.max(t.first_delays):.2f}" if t.first_delays else "-"
            idl = f"{np.mean(t.iso_delays):.2f} / {np.max(t.iso_delays):.2f}" if t.iso_delays else "-"
            print(f"| {name} | {claim} | {variant} | {t.exact}/{t.runs} | {fd} | {dd} | {idl} | {t.missed} | "
                  f"{t.false_flags} | {t.false_isolations} |")


if __name__ == "__main__":
    main()
