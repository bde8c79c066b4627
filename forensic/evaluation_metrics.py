"""The evaluation's per-run summaries and metrics: from a chunk's bank outputs to detection
probability, false alarms, delays, isolation accuracy and ROC curves.

Each chunk of the campaign is reduced (:func:`reduce_chunk`) to per-run, per-follower
summaries of each detector's decision statistic (maxima before and after the attack start,
first crossings of a grid of thresholds, the bank's flags); :func:`detector_metrics`
computes every metric and ROC point from them without re-simulation. The definitions are
those of :mod:`forensic.evaluation`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from forensic.baselines import CusumConfig, cusum_statistic
from forensic.batch import BatchSimulation
from forensic.calibration_stats import clopper_pearson, threshold_for
from forensic.observer import BankOutputs

#: Threshold grids of the ROC curves: r_c in m^2, |psi| in m, CUSUM g in m s.
RC_GRID = np.logspace(-3, 3, 61)
PSI_GRID = np.logspace(-2, 2, 41)
CUSUM_GRID = np.logspace(-3, 3, 61)


def stat_summary(stat: np.ndarray, onset_k: np.ndarray, grid: np.ndarray, op: float) -> dict[str, np.ndarray]:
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


def reduce_chunk(sim: BatchSimulation, outputs: dict[str, BankOutputs], cusum: CusumConfig,
                  ops: dict[str, float]) -> dict[str, Any]:
    """Per-run summaries of one chunk (see :func:`stat_summary`), by detector.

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
        summ = stat_summary(out.r_c, onset, RC_GRID, op)
        summ["psi_max"] = np.nan_to_num(np.abs(out.psi_m), nan=0.0).max(axis=1)
        summ["detected_k"] = out.detected_k
        summ["isolated_k"] = out.isolated_k
        part["detectors"][v] = summ
    g = cusum_statistic(outputs[cusum.source_variant].r_m, sim.inputs.t_s, cusum.drift_m)
    part["detectors"]["cusum"] = stat_summary(g, onset, CUSUM_GRID, cusum.h_m_s)
    return part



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
