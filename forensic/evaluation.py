"""The Monte Carlo attack campaign of the paper's Section "Attack sensitivity and statistical
significance": detection probability, false alarms, isolation accuracy, detection delays
and ROC curves of the bank's variants and of a baseline, on the same runs.

A campaign (:func:`attack_campaign`) is seeded: attack type x channel x vehicles x start
time x magnitude, on highway and urban drives, plus nominal runs (1/6 by default). The
runs go through the batched simulator and bank chunk by chunk (:func:`forensic.batch.map_chunks`);
each chunk is reduced to per-run, per-follower summaries (maxima before and after the
attack start, first crossings of a grid of thresholds, the bank's flags), from which every
metric and every ROC point is computed without re-simulation (:mod:`forensic.evaluation_metrics`).

Definitions (the unit of each is stated in the result):

- a run is *detected* when some attacked vehicle crosses the threshold at or after the
  attack start; the *delay* is from the (earliest) attack start to that first crossing;
- a *false alarm* is a flag in a nominal run (per run: any follower; per vehicle);
  *false flags* are flags on non-attacked vehicles of attacked runs;
- *isolation* is correct for a detected attacked vehicle when it is isolated exactly if it
  is V2I-attacked; a run's isolation is correct when every detected attacked vehicle is and
  no non-attacked vehicle is isolated.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from forensic import __version__, paper
from forensic.attacks import Attack
from forensic.baselines import CusumConfig
from forensic.batch import map_chunks
from forensic.calibration_runs import (
    CalibrationSetup,
    base_scenario,
    nominal_runs,
    random_v2v_attack,
    random_vehicles,
    random_window,
    setup_json,
)
from forensic.errors import ConfigError, UsageError
from forensic.evaluation_metrics import (
    CUSUM_GRID,
    PSI_GRID,
    RC_GRID,
    detector_metrics,
    reduce_chunk,
    stat_summary,
)
from forensic.impairments import CLEAN, Impairments
from forensic.observer import BankConfig
from forensic.profiles import LeaderProfile
from forensic.scenarios import Scenario

EVALUATION_FORMAT = "forensic.evaluation/1"
DEFAULT_VARIANTS = ("paper", "recovered-control", "measured-inputs")
#: The paper's reported Monte Carlo results (Section "Attack sensitivity...").
PAPER_RESULTS = {"runs": 720, "detection_probability": 0.93, "mean_delay_s_at_most": 11.0,
                 "J_DS": paper.J_DS, "J_IS": paper.J_IS}
CATEGORY_WEIGHTS = {"v2v": 0.45, "v2i": 0.30, "mixed": 0.25}

__all__ = [
    "CATEGORY_WEIGHTS", "CUSUM_GRID", "DEFAULT_VARIANTS", "EVALUATION_FORMAT", "PAPER_RESULTS", "PSI_GRID", "RC_GRID",
    "CampaignRun", "EvaluationSetup", "attack_campaign", "detector_metrics", "evaluate", "evaluate_grades",
    "stat_summary",
]


@dataclass(frozen=True)
class EvaluationSetup:
    """Campaign size and grid.

    Attributes:
        runs: total runs (attacked and nominal).
        duration_s: run length, s.
        rate_hz: sample rate, Hz.
        seed: seed of the campaign generator.
        noise_std: uncertainty standard deviation.
        nominal_fraction: share of nominal runs.
        n_vehicles: platoon size including the leader.
        profiles: leader profiles drawn from.
        chunk_runs: runs per chunk of the batched bank.
        workers: worker processes.
        impairments: what every run's recording adds (:mod:`forensic.impairments`).
    """

    runs: int = 720
    duration_s: float = 60.0
    rate_hz: float = 100.0
    seed: int = 0
    noise_std: float = 0.1
    nominal_fraction: float = 1.0 / 6.0
    n_vehicles: int = 12
    profiles: tuple[str, ...] = ("highway", "urban")
    chunk_runs: int = 120
    workers: int = 1
    impairments: Impairments = CLEAN

    def validate(self) -> None:
        """Raises:
            ConfigError: naming the option out of range.
        """
        if self.runs < 2:
            raise UsageError(f"runs must be >= 2, got {self.runs}", setting="runs")
        if not 0 < self.nominal_fraction < 1:
            raise ConfigError(f"nominal_fraction must be in (0, 1), got {self.nominal_fraction}")
        if self.n_vehicles < 5:
            raise ConfigError(f"n_vehicles must be >= 5 for the campaign, got {self.n_vehicles}")
        if self.duration_s < 10:
            raise UsageError(f"duration_s must be >= 10 s for the campaign, got {self.duration_s}", setting="duration_s")
        self._calibration_like().validate()

    def _calibration_like(self) -> CalibrationSetup:
        return CalibrationSetup(runs=self.runs, profiles=self.profiles, duration_s=self.duration_s,
                                rate_hz=self.rate_hz, seed=self.seed, noise_std=self.noise_std,
                                n_vehicles=self.n_vehicles, chunk_runs=self.chunk_runs, workers=self.workers,
                                impairments=self.impairments)

    def to_json(self) -> dict[str, Any]:
        """The setup, less ``workers`` (which does not change results); ``impairments`` only
        when some are active."""
        return setup_json(self)


@dataclass(frozen=True)
class CampaignRun:
    """One run of the campaign.

    Attributes:
        scenario: the scenario (seed, mode, schedule, attacks).
        profile: the leader drive.
        label: ``nominal``, ``v2v/<kind>``, ``v2i/<kind>`` or ``mixed``.
    """

    scenario: Scenario
    profile: LeaderProfile
    label: str


# ----------------------------------------------------------------------------- campaign


def _v2i_attack(rng: np.random.Generator, sc: Scenario, vehicles: tuple[int, ...], start: float,
                end: float | None) -> tuple[Attack, tuple[tuple[float, int], ...]]:
    """A V2I attack and the mode schedule that gives it an effect."""
    other = 3 - sc.mode
    kind = str(rng.choice(["fdi", "dos", "replay"]))
    if kind == "fdi":
        return Attack("v2i", kind, vehicles, start, end, mode=other), ()
    if kind == "dos":
        # The infrastructure switches mode while the vehicles cannot hear it.
        at = round(start + float(rng.uniform(1.0, 0.25 * sc.duration_s)), 2)
        if end is not None and end <= at:
            end = None
        return Attack("v2i", kind, vehicles, start, end), ((at, other),)
    # Replay of a window that holds a mode switch: the old and new modes alternate.
    window = round(float(rng.uniform(2.0, min(8.0, start))), 1)
    at = round(start - window * float(rng.uniform(0.2, 0.8)), 2)
    return Attack("v2i", kind, vehicles, start, end, window_s=window), ((at, other),)


def attack_campaign(setup: EvaluationSetup, rng: np.random.Generator) -> list[CampaignRun]:
    """The seeded runs of an evaluation.

    Args:
        setup: size and grid (validated).
        rng: the campaign generator (run seeds, profile windows, attack parameters).

    Returns:
        ``setup.runs`` runs; ``round(runs * nominal_fraction)`` of them nominal (the same
        recipe as the calibration's nominal runs), the others attacked: category V2V-only,
        V2I-only or mixed (weights :data:`CATEGORY_WEIGHTS`), one or several vehicles, start
        uniform in [0.15, 0.6] of the duration, 30 % ending after 2-30 % of the duration,
        magnitudes as in :func:`forensic.calibration.random_v2v_attack` and
        :func:`_v2i_attack`.
    """
    n_nominal = max(1, int(round(setup.runs * setup.nominal_fraction)))
    nominal_idx = set(np.sort(rng.permutation(setup.runs)[:n_nominal]).tolist())
    cal = replace(setup._calibration_like(), runs=n_nominal)
    nom_sc, nom_pr = nominal_runs(cal, rng)
    nominal = iter(zip(nom_sc, nom_pr, strict=True))
    n = setup.n_vehicles - 1
    D = setup.duration_s
    cats = list(CATEGORY_WEIGHTS)
    weights = np.array([CATEGORY_WEIGHTS[c] for c in cats])
    out: list[CampaignRun] = []
    for r in range(setup.runs):
        if r in nominal_idx:
            sc, pr = next(nominal)
            out.append(CampaignRun(replace(sc, name=f"run-{r}"), pr, "nominal"))
            continue
        prof = str(rng.choice(list(setup.profiles)))
        sc = base_scenario(f"run-{r}", prof, D, setup.rate_hz, setup.noise_std, setup.n_vehicles,
                           int(rng.integers(0, 2**31 - 1)), setup.impairments)
        pr = random_window(rng, prof, D)
        cat = str(rng.choice(cats, p=weights))
        start = round(float(rng.uniform(0.15, 0.6)) * D, 2)
        end = round(start + float(rng.uniform(0.02, 0.3)) * D, 2) if rng.uniform() < 0.3 else None
        vehicles = random_vehicles(rng, n)
        attacks: list[Attack] = []
        schedule: tuple[tuple[float, int], ...] = ()
        if cat in ("v2v", "mixed"):
            attacks.append(random_v2v_attack(rng, vehicles, start, end))
        if cat in ("v2i", "mixed"):
            target = vehicles if cat == "v2i" else (
                (int(rng.choice(vehicles)),) if rng.uniform() < 0.5 else (int(rng.integers(1, n + 1)),))
            atk, schedule = _v2i_attack(rng, sc, target, start, end)
            attacks.append(atk)
        label = "mixed" if cat == "mixed" else f"{attacks[0].channel}/{attacks[0].kind}"
        out.append(CampaignRun(replace(sc, attacks=tuple(attacks), mode_schedule=schedule), pr, label))
    return out


# ----------------------------------------------------------------------------- evaluate


def evaluate(setup: EvaluationSetup, base: BankConfig, variants: tuple[str, ...] = DEFAULT_VARIANTS,
             cusum: CusumConfig | None = None, thresholds_source: str | None = None,
             thresholds: dict[str, dict[str, float]] | None = None) -> dict[str, Any]:
    """Run the campaign and compute the metrics of every variant and of the baseline.

    Args:
        setup: campaign size and grid.
        base: the bank configuration (C, gains, thresholds, model); each variant is this
            configuration with its ``variant`` replaced.
        variants: bank variants to compare.
        cusum: the CUSUM baseline (default :class:`CusumConfig`).
        thresholds_source: where the thresholds came from (recorded).
        thresholds: per variant ``{"J_DS", "J_IS"}`` replacing ``base``'s (calibrated ones).

    Returns:
        The evaluation document (``forensic.evaluation/1``): deterministic for a setup,
        configuration and chunk size (JSON-ready, floats rounded to 6 digits).

    Raises:
        ConfigError, ModelError: an invalid setup, variant list or configuration.
    """
    setup.validate()
    if not variants:
        raise UsageError("variants: at least one variant", setting="variants")
    cusum = cusum or CusumConfig()
    cusum.validate()
    runs = attack_campaign(setup, np.random.default_rng(setup.seed))
    thresholds = thresholds or {}
    configs = {v: replace(base, variant=v, **thresholds.get(v, {})) for v in variants}
    if cusum.source_variant not in configs:
        configs[cusum.source_variant] = replace(base, variant=cusum.source_variant)
    for cfg in configs.values():
        cfg.validate()
    reducer = functools.partial(reduce_chunk, cusum=cusum, ops={v: configs[v].j_ds for v in variants})
    parts = map_chunks([r.scenario for r in runs], [r.profile for r in runs], configs, reducer,
                       setup.chunk_runs, setup.workers)
    onset = np.concatenate([p["onset_k"] for p in parts])
    v2v = np.concatenate([p["v2v"] for p in parts])
    v2i = np.concatenate([p["v2i"] for p in parts])
    labels = [r.label for r in runs]
    dt = 1.0 / setup.rate_hz
    detectors: dict[str, Any] = {}
    for name in (*variants, "cusum"):
        s = {k: np.concatenate([p["detectors"][name][k] for p in parts]) for k in parts[0]["detectors"][name]}
        if name == "cusum":
            m = detector_metrics(s, onset, v2v, v2i, labels, CUSUM_GRID, dt, setup.duration_s,
                                 cusum.h_m_s, isolation=False)
            m["kind"] = "baseline"
            m["description"] = (f"CUSUM on |r| of the {cusum.source_variant} detector, drift "
                                f"{cusum.drift_m:g} m, h {cusum.h_m_s:g} m s (forensic/baselines.py); detects only")
            m["parameters"] = cusum.to_json()
        else:
            m = detector_metrics(s, onset, v2v, v2i, labels, RC_GRID, dt, setup.duration_s,
                                 configs[name].j_ds, isolation=True)
            m["kind"] = "observer"
            m["thresholds"] = {"J_DS": configs[name].j_ds, "J_IS": configs[name].j_is}
        detectors[name] = m
    counts: dict[str, int] = {}
    for lab in labels:
        counts[lab] = counts.get(lab, 0) + 1
    return {
        "format": EVALUATION_FORMAT,
        "tool_version": __version__,
        "setup": setup.to_json(),
        "thresholds_source": thresholds_source or "paper (J_DS = 0.25 m^2, J_IS = 0.75 m)",
        "runs": {"total": len(runs), "attacked": int((onset >= 0).sum()),
                 "nominal": int((onset < 0).sum()), "by_class": dict(sorted(counts.items()))},
        "paper": PAPER_RESULTS,
        "definitions": {
            "detection_probability": "attacked runs where some attacked vehicle crosses the threshold at or after the attack start",
            "delay": "from the earliest attack start of the run to the first crossing on an attacked vehicle, s",
            "false_alarm_probability_runs": "nominal runs with a flag on any follower",
            "false_alarm_probability_vehicles": "followers of nominal runs that are flagged",
            "false_flags_unattacked_vehicles": "non-attacked followers of attacked runs that are flagged",
            "isolation_accuracy_vehicles": "detected attacked vehicles isolated exactly when V2I-attacked",
            "isolation_accuracy_runs": "runs with a detected attacked vehicle where every such vehicle is "
            "classified right and no non-attacked vehicle is isolated",
            "roc": "sweep of the detection threshold over the stored per-run maxima: pd over attacked runs "
            "(attacked vehicles, after the start), pfa over nominal runs (any follower)",
            "ci95": "Clopper-Pearson 95 % interval",
        },
        "detectors": detectors,
    }



def evaluate_grades(setup: EvaluationSetup, base: BankConfig, grades: list[Impairments],
                    variants: tuple[str, ...] = DEFAULT_VARIANTS, cusum: CusumConfig | None = None,
                    thresholds_source: str | None = None,
                    thresholds: dict[str, dict[str, float]] | None = None,
                    calibrate_per_grade: bool = False, calibration_runs: int = 40) -> dict[str, Any]:
    """The same campaign (same seeded runs) under each impairment grade.

    Args:
        setup: campaign size and grid; its ``impairments`` is replaced by each grade.
        base, variants, cusum, thresholds_source, thresholds: as :func:`evaluate`.
        grades: (G >= 1,) impairments, in the order to report.
        calibrate_per_grade: each variant's thresholds derived for each grade, as
            ``forensic replay``'s self-calibration does per log
            (:func:`forensic.self_calibration.thresholds_for_impairments`, ``calibration_runs``
            nominal drives of other seeds); given ``thresholds`` are kept.

    Returns:
        The evaluation document of the first grade (every field of :func:`evaluate`) plus
        ``impairment_grades``: per grade, in order, ``{"label", "impairments", "runs",
        "detectors"}`` with the same metrics.

    Raises:
        ConfigError, ModelError: as :func:`evaluate`, or no grade.
    """
    if not grades:
        raise UsageError("grades: at least one impairment grade", setting="grades")
    from forensic.self_calibration import thresholds_for_impairments

    docs, used = [], []
    for g in grades:
        per = dict(thresholds or {})
        if calibrate_per_grade:
            for v in variants:
                if v not in per:
                    per[v] = thresholds_for_impairments(
                        replace(base, variant=v), g, n_vehicles=setup.n_vehicles, duration_s=setup.duration_s,
                        rate_hz=setup.rate_hz, runs=calibration_runs, seed=setup.seed, noise_std=setup.noise_std)
        used.append(per)
        source = thresholds_source if not calibrate_per_grade else \
            (thresholds_source or "") + ("; " if thresholds_source else "") + "calibrated per grade"
        docs.append(evaluate(replace(setup, impairments=g), base, variants, cusum, source, per))
    out = dict(docs[0])
    out["impairment_grades"] = [
        {"label": g.label, "impairments": g.to_json(), "runs": d["runs"], "detectors": d["detectors"],
         **({"thresholds": {v: per[v] for v in sorted(per)}} if calibrate_per_grade else {})}
        for g, d, per in zip(grades, docs, used, strict=True)
    ]
    return out

