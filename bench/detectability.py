"""Detection probability at ideal thresholds: how much a residual's information allows.

For each condition and variant, on the seeded campaign of ``bench/robustness.py``: the
threshold is set after the fact at the per-vehicle false-alarm rate ``--pfa`` of the nominal
drives' maxima of ``r_c``; an attacked vehicle counts as detected when ``r_c`` exceeds it
at or after its attack's start. No threshold rule can do better on these drives at that
false-alarm rate, so this separates what a threshold choice loses from what the residual
cannot see.

Usage: ``python bench/detectability.py [--runs 8] [--grades mid] [--variants a,b] [--pfa 0.01]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robustness import FAMILIES, campaign, condition  # noqa: E402

from forensic.batch import simulate_batch  # noqa: E402
from forensic.observer import VARIANTS, BankConfig, run_bank  # noqa: E402


def maxima(variant: str, scenarios: list, profiles: list, chunk: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Per (run, follower): max ``r_c`` from the attack's start (whole run if none), and attacked."""
    mx, att = [], []
    for a in range(0, len(scenarios), chunk):
        sim = simulate_batch(scenarios[a:a + chunk], profiles[a:a + chunk])
        truth = sim.truth_v2v | sim.truth_v2i
        out = run_bank(sim.inputs, replace(BankConfig(), variant=variant), series=True)
        rc = np.nan_to_num(out.r_c, nan=0.0)
        any_t = truth.any(axis=2)
        onset = np.where(any_t.any(axis=1), np.argmax(any_t, axis=1), 0)
        after = np.arange(rc.shape[1])[None, :, None] >= onset[:, None, None]
        mx.append(np.where(after, rc, 0.0).max(axis=1))
        att.append(truth.any(axis=1))
    return np.concatenate(mx), np.concatenate(att)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--grades", default="mid")
    parser.add_argument("--variants", default="recovered-control,control-residual")
    parser.add_argument("--pfa", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=10.0)
    args = parser.parse_args()
    t0 = time.perf_counter()
    rows = []
    for cond in args.grades.split(","):
        scenarios, profiles, labels = campaign(args.runs, args.seed, args.duration, args.rate, condition(cond))
        lab = np.array(labels)
        for v in args.variants.split(","):
            if v not in VARIANTS:
                raise SystemExit(f"unknown variant {v!r}")
            mx, att = maxima(v, scenarios, profiles)
            thr = float(np.quantile(mx[lab == "nominal"].ravel(), 1 - args.pfa))
            per = {f: float((mx[lab == f][att[lab == f]] > thr).mean()) for f in FAMILIES}
            hit = np.concatenate([mx[lab == f][att[lab == f]] > thr for f in FAMILIES])
            rows.append((cond, v, thr, float(hit.mean()), per))
    print(f"`python bench/detectability.py --runs {args.runs} --grades {args.grades} --variants {args.variants} "
          f"--pfa {args.pfa:g} --rate {args.rate:g}`; {platform.node()} ({os.cpu_count()} CPUs), "
          f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {time.perf_counter() - t0:.0f} s")
    print()
    print("| condition | variant | ideal threshold on r_c | attacked vehicles detected % | " + " | ".join(FAMILIES) + " |")
    print("|---|---|---|---|" + "---|" * len(FAMILIES))
    for cond, v, thr, pd, per in rows:
        print(f"| {cond} | {v} | {thr:.4g} | {100 * pd:.1f} | " + " | ".join(f"{100 * per[f]:.0f}" for f in FAMILIES) + " |")


if __name__ == "__main__":
    main()
