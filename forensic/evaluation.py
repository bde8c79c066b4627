"""The Monte Carlo attack campaign of the paper's Section "Attack sensitivity and statistical
significance": detection probability, false alarms, isolation accuracy, detection delays
and ROC curves of the bank's variants and of a baseline, on the same runs.

A campaign (:func:`attack_campaign`) is seeded: attack type x channel x vehicles x start
time x magnitude, on highway and urban drives, plus nominal runs (1/6 by default). The
runs go through the batched simulator and bank chunk by chunk (:func:`forensic.batch.map_chunks`);
each chunk is reduced to per-run, per-follower summaries (maxima before and after the
attack start, first crossings of a grid of thresholds, the bank's flags), from which every
metric and every ROC point is computed without re-simulation (:func:`metrics`).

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
from forensic.baselines import CusumConfig, cusum_statistic
from forensic.batch import BatchSimulation, map_chunks
from forensic.calibration import (
    CalibrationSetup,
    base_scenario,
    clopper_pearson,
    nominal_runs,
    random_v2v_attack,
    random_vehicles,
    random_window,
    setup_json,
    threshold_for,
)
from forensic.errors import ConfigError, UsageError
from forensic.impairments import CLEAN, Impairments
from forensic.observer import BankConfig, BankOutputs
from forensic.profiles import LeaderProfile
from forensic.scenarios import Scenario

EVALUATION_FORMAT = "forensic.evaluation/1"
DEFAULT_VARIANTS = ("paper", "recovered-control", "measured-inputs")
#: The paper's reported Monte Carlo results (Section "Attack sensitivity...").
PAPER_RESULTS = {"runs": 720, "detection_probability": 0.93, "mean_delay_s_at_most": 11.0,
                 "J_DS": paper.J_DS, "J_IS": paper.J_IS}
#: Threshold grids of the ROC curves: r_c in m^2, |psi| in m, CUSUM g in m s.
RC_GRID = np.logspace(-3, 3, 61)
PSI_GRID = np.logspace(-2, 2, 41)
CUSUM_GRID = np.logspace(-3, 3, 61)
CATEGORY_WEIGHTS = {"v2v": 0.45, "v2i": 0.30, "mixed": 0.25}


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
            raise UsageError(f"--runs must be >= 2, got {self.runs}")
        if not 0 < self.nominal_fraction < 1:
            raise ConfigError(f"nominal_fraction must be in (0, 1), got {self.nominal_fraction}")
        if self.n_vehicles < 5:
            raise ConfigError(f"n_vehicles must be >= 5 for the campaign, got {self.n_vehicles}")
        if self.duration_s < 10:
            raise UsageError(f"--duration must be >= 10 s for the campaign, got {self.duration_s}")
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


# ----------------------------------------------------------------------------- reduction


def _stat_summary(stat: np.ndarray, onset_k: np.ndarray, grid: np.ndarray, op: float) -> dict[str, np.ndarray]:
    """Summaries of a decision statistic ``stat`` (C, K, n) (>= 0, NaN: not evaluated).

    Returns (C, n) arrays ``max_all``, ``max_post`` (after the run's attack start, 0 for
    nominal runs), ``first_post_k`` and ``first_any_k`` at the operating threshold ``op``
    (-1: never), and ``cross_k`` (C, n, G): first sample at or after the start where
    ``stat`` exceeds ``grid[j]``.
    """
    C, K, n = stat.shape
    s = np.nan_to_num(stat, nan=0.0)
    post = np.arange(K)[None, :] >= np.where(onset_k < 0, K, onset_k)[:, None]  # (C, K)
    s_post = np.where(post[..., None], s, 0.0)
    cm = np.maximum.accumulate(s_post, axis=1)
    cm_all = np.maximum.accumulate(s, axis=1)
    cross = np.full((C, n, grid.size), -1, dtype=np.int32)
    first_post = np.full((C, n), -1, dtype=np.int64)
    first_any = np.full((C, n), -1, dtype=np.int64)
    for c in range(C):
        for i in range(n):
            col = cm[c, :, i]
            idx = np.searchsorted(col, grid, side="right")
            cross[c, i] = np.where(idx < K, idx, -1)
            j = int(np.searchsorted(col, op, side="right"))
            first_post[c, i] = j if j < K else -1
            j = int(np.searchsorted(cm_all[c, :, i], op, side="right"))
            first_any[c, i] = j if j < K else -1
    return {"max_all": s.max(axis=1), "max_post": s_post.max(axis=1), "first_post_k": first_post,
            "first_any_k": first_any, "cross_k": cross}


def _reduce_chunk(sim: BatchSimulation, outputs: dict[str, BankOutputs], cusum: CusumConfig,
                  ops: dict[str, float]) -> dict[str, Any]:
    """Per-run summaries of one chunk (see :func:`_stat_summary`), by detector.

    Args:
        sim: the chunk's simulation.
        outputs: bank outputs by variant.
        cusum: the baseline.
        ops: operating ``J_DS`` of each variant to summarise (m^2).
    """
    truth = sim.truth_v2v | sim.truth_v2i
    attacked_any = truth.any(axis=2)
    onset = np.where(attacked_any.any(axis=1), np.argmax(attacked_any, axis=1), -1)
    part: dict[str, Any] = {
        "onset_k": onset,
        "v2v": sim.truth_v2v.any(axis=1),
        "v2i": sim.truth_v2i.any(axis=1),
        "detectors": {},
    }
    for v, op in ops.items():
        out = outputs[v]
        summ = _stat_summary(out.r_c, onset, RC_GRID, op)
        summ["psi_max"] = np.nan_to_num(np.abs(out.psi_m), nan=0.0).max(axis=1)
        summ["detected_k"] = out.detected_k
        summ["isolated_k"] = out.isolated_k
        part["detectors"][v] = summ
    g = cusum_statistic(outputs[cusum.source_variant].r_m, sim.inputs.t_s, cusum.drift_m)
    part["detectors"]["cusum"] = _stat_summary(g, onset, CUSUM_GRID, cusum.h_m_s)
    return part


# ----------------------------------------------------------------------------- metrics


def _r(x: float | None, digits: int = 6) -> float | None:
    if x is None or not np.isfinite(x):
        return None
    return float(round(float(x), digits))


def _rate(k: int, n: int) -> dict[str, Any]:
    if n == 0:
        return {"k": 0, "n": 0, "p": None, "ci95": [None, None]}
    lo, hi = clopper_pearson(k, n)
    return {"k": int(k), "n": int(n), "p": _r(k / n), "ci95": [_r(lo), _r(hi)]}


def _delays(d: np.ndarray) -> dict[str, Any]:
    if d.size == 0:
        return {"n": 0, "mean_s": None, "median_s": None, "p90_s": None, "max_s": None}
    return {"n": int(d.size), "mean_s": _r(d.mean()), "median_s": _r(np.median(d)),
            "p90_s": _r(np.quantile(d, 0.9)), "max_s": _r(d.max())}


def _auc(pos: np.ndarray, neg: np.ndarray) -> float | None:
    """Area under the ROC: P(score of an attacked run > that of a nominal one), ties half."""
    if pos.size == 0 or neg.size == 0:
        return None
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return _r((greater + 0.5 * ties) / (pos.size * neg.size))


def detector_metrics(s: dict[str, np.ndarray], onset: np.ndarray, v2v: np.ndarray, v2i: np.ndarray,
                     labels: list[str], grid: np.ndarray, dt_s: float, duration_s: float,
                     op: float, isolation: bool) -> dict[str, Any]:
    """Metrics of one detector from the per-run summaries (all arrays over the whole campaign).

    Args:
        s: summaries, (R, n) arrays and ``cross_k`` (R, n, G).
        onset: (R,) first attacked sample (-1: nominal run).
        v2v, v2i: (R, n) vehicle attacked over that channel at some time.
        labels: (R,) run classes.
        grid: (G,) ROC thresholds.
        dt_s: sample step, s.
        duration_s: run length, s (histogram range).
        op: operating threshold.
        isolation: the detector has the bank's isolator (observer variants).
    """
    attacked_run = onset >= 0
    nominal_run = ~attacked_run
    att = v2v | v2i
    big = np.iinfo(np.int64).max
    fp = np.where(att & (s["first_post_k"] >= 0), s["first_post_k"], big)
    first_det = fp.min(axis=1)
    detected = attacked_run & (first_det < big)
    delays = (first_det[detected] - onset[detected]) * dt_s
    flagged = s["first_any_k"] >= 0
    nom_flag_run = flagged[nominal_run].any(axis=1)
    unatt = ~att & attacked_run[:, None]
    res: dict[str, Any] = {
        "operating_threshold": _r(op),
        "detection_probability": _rate(int(detected.sum()), int(attacked_run.sum())),
        "false_alarm_probability_runs": _rate(int(nom_flag_run.sum()), int(nominal_run.sum())),
        "false_alarm_probability_vehicles": _rate(int(flagged[nominal_run].sum()), int(flagged[nominal_run].size)),
        "false_flags_unattacked_vehicles": _rate(int(flagged[unatt].sum()), int(unatt.sum())),
        "delay": _delays(delays),
    }
    edges = np.arange(0.0, np.ceil(duration_s) + 1.0, 1.0)
    counts, _ = np.histogram(delays, bins=edges)
    res["delay_histogram"] = {"edges_s": edges.tolist(), "counts": counts.tolist()}
    by: dict[str, Any] = {}
    labels_arr = np.array(labels)
    for lab in sorted(set(labels) - {"nominal"}):
        m = labels_arr == lab
        dm = detected & m
        by[lab] = {"runs": int(m.sum()), "detection_probability": _r(dm.sum() / m.sum()),
                   "mean_delay_s": _r(((first_det[dm] - onset[dm]) * dt_s).mean()) if dm.any() else None}
        if isolation:
            da = (s["detected_k"] >= 0) & att & m[:, None]
            ok = ((s["isolated_k"] >= 0) == v2i) & da
            by[lab]["isolation_accuracy_vehicles"] = _r(ok.sum() / da.sum()) if da.any() else None
    res["by_class"] = by
    # ROC from the stored maxima and first crossings.
    score_att = np.where(att, s["max_post"], -np.inf).max(axis=1)[attacked_run]
    score_nom = s["max_all"][nominal_run].max(axis=1)
    pd_curve = [(score_att > j).mean() if score_att.size else None for j in grid]
    pfa_curve = [(score_nom > j).mean() if score_nom.size else None for j in grid]
    cross = np.where(att[..., None] & (s["cross_k"] >= 0), s["cross_k"], big).min(axis=1)  # (R, G)
    mean_delay = []
    for g in range(grid.size):
        ok = attacked_run & (cross[:, g] < big)
        mean_delay.append(_r(((cross[ok, g] - onset[ok]) * dt_s).mean()) if ok.any() else None)
    res["roc"] = {"thresholds": [_r(j, 9) for j in grid], "pd": [_r(p) for p in pd_curve],
                  "pfa": [_r(p) for p in pfa_curve], "mean_delay_s": mean_delay}
    res["auc"] = _auc(score_att, score_nom)
    res["pd_at_pfa"] = {}
    for target in (0.01, 0.05, 0.1):
        if score_nom.size:
            thr = threshold_for(score_nom, target)
            res["pd_at_pfa"][f"{target:g}"] = {"threshold": _r(thr, 9), "pd": _r((score_att > thr).mean())}
    if isolation:
        res.update(_isolation_metrics(s, att, v2i, attacked_run))
    return res


def _isolation_metrics(s: dict[str, np.ndarray], att: np.ndarray, v2i: np.ndarray,
                       attacked_run: np.ndarray) -> dict[str, Any]:
    det = s["detected_k"] >= 0
    iso = s["isolated_k"] >= 0
    da = det & att
    correct_v = (iso == v2i) & da
    run_has = da.any(axis=1) & attacked_run
    wrong_unatt = (iso & ~att).any(axis=1)
    run_ok = np.all(~da | correct_v, axis=1) & ~wrong_unatt
    non_v2i_det = det & ~v2i & attacked_run[:, None]
    v2i_det = det & v2i
    roc = {"thresholds": [_r(j, 9) for j in PSI_GRID],
           "tpr": [_r((s["psi_max"][v2i_det] > j).mean()) if v2i_det.any() else None for j in PSI_GRID],
           "fpr": [_r((s["psi_max"][non_v2i_det] > j).mean()) if non_v2i_det.any() else None for j in PSI_GRID]}
    return {
        "isolation_accuracy_vehicles": _rate(int(correct_v.sum()), int(da.sum())),
        "isolation_accuracy_runs": _rate(int((run_ok & run_has).sum()), int(run_has.sum())),
        "v2i_isolated": _rate(int((iso & v2i).sum()), int(v2i.sum())),
        "v2v_only_isolated": _rate(int((iso & att & ~v2i).sum()), int((att & ~v2i).sum())),
        "roc_isolation": roc,
    }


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
        raise UsageError("--variants: at least one variant")
    cusum = cusum or CusumConfig()
    cusum.validate()
    runs = attack_campaign(setup, np.random.default_rng(setup.seed))
    thresholds = thresholds or {}
    configs = {v: replace(base, variant=v, **thresholds.get(v, {})) for v in variants}
    if cusum.source_variant not in configs:
        configs[cusum.source_variant] = replace(base, variant=cusum.source_variant)
    for cfg in configs.values():
        cfg.validate()
    reducer = functools.partial(_reduce_chunk, cusum=cusum, ops={v: configs[v].j_ds for v in variants})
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
        raise UsageError("--impairments: at least one grade")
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
