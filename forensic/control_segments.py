"""Long logs for the noise-aware detector: time segments, each with its own noise.

:func:`forensic.control_residual.control_residuals` holds every filter state of the whole
log at once (a 24 h, 12-vehicle, 10 Hz log needed 8.5 GB) and estimates one noise level,
disturbance, latency and loss process for all of it. A day's recording is not one
stationary process: sensors warm up, roads and radio conditions change. So a log longer
than 1.5 ``segment_s`` (``NoiseOptions``) is cut into segments of ``segment_s``; each is
processed as a log of its own, starting ``segment_overlap_s`` earlier so that its filters,
baseline and estimates are settled when its first sample is tested, and the results are
put end to end. Memory is bounded by a segment and the outputs (``K x B x n`` arrays).

A batch of many runs (a campaign's chunk) is cut the other way, into blocks of
:data:`BLOCK_RUNS` runs (:func:`run_noise_aware`): each block is processed alone with what
the whole batch decides (:class:`forensic.control_residual.BatchFlags`), so its values are
those of one pass bit for bit, and only the bank's outputs are kept for the whole batch.

Findings of a segmented log report the **noisiest** segment's noise at the top level (the
one whose smallest detectable discrepancy is largest: what a warning about the log's noise
must cite) and every segment's under ``segments`` (``start_s``, ``end_s``, its report).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from forensic.bank_types import BankOutputs
from forensic.control_residual import BatchFlags, ControlResidualResult, batch_flags, control_residuals
from forensic.link_tests import LinkResult

__all__ = ["BLOCK_RUNS", "residuals_by_segment", "run_noise_aware", "segment_bounds", "segmented_report"]

#: Runs per block of the noise-aware detector over a batch: its filter states and
#: thresholds are about 60 arrays of a block's size (8 runs of 6,001 samples and 11
#: followers: 4 MB each).
BLOCK_RUNS = 8


def segment_bounds(t_s: np.ndarray, segment_s: float | None, overlap_s: float) -> list[tuple[int, int, int]]:
    """``(warm, start, end)`` sample indices of each segment of the grid ``t_s``: tested from
    ``start`` to ``end`` (exclusive), processed from ``warm``. One segment for a log up to
    1.5 ``segment_s`` long (or ``segment_s`` None); the last segment takes a short rest."""
    K = int(t_s.size)
    if segment_s is None or K < 2 or float(t_s[-1] - t_s[0]) <= 1.5 * segment_s:
        return [(0, 0, K)]
    t0, t1 = float(t_s[0]), float(t_s[-1])
    n_seg = max(1, int(np.floor((t1 - t0) / segment_s)))
    if (t1 - t0) - n_seg * segment_s > 0.5 * segment_s:
        n_seg += 1
    starts = [int(np.searchsorted(t_s, t0 + j * segment_s, side="left")) for j in range(n_seg)] + [K]
    out = []
    for j in range(n_seg):
        a, b = starts[j], starts[j + 1]
        warm = int(np.searchsorted(t_s, float(t_s[a]) - overlap_s, side="left")) if j else 0
        out.append((warm, a, b))
    return out


def _smallest_detectable(report: dict[str, Any]) -> float:
    """The largest over a segment's followers of their smallest threshold (m/s^2)."""
    worst = 0.0
    for v in report.get("vehicles", []):
        vals = [m["threshold_mps2"] for f in v["filters"] for m in f["modes"].values()
                if m.get("threshold_mps2") is not None]
        if vals:
            worst = max(worst, min(vals))
    return worst


def segmented_report(t: np.ndarray, bounds: list[tuple[int, int, int]], reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One run's noise report of a segmented log: the noisiest segment's report, with every
    segment's under ``segments`` and the noisiest one's index as ``segment_reported``.

    Args:
        t: (K,) the whole grid, s.
        bounds: :func:`segment_bounds` of ``t``.
        reports: the run's report of each segment, in order.
    """
    worst = int(np.argmax([_smallest_detectable(r) for r in reports]))
    top = dict(reports[worst])
    top["segments"] = [{"start_s": float(t[a]), "end_s": float(t[b - 1]), "processed_from_s": float(t[warm]),
                        **r} for (warm, a, b), r in zip(bounds, reports, strict=True)]
    top["segment_reported"] = worst
    return top


def residuals_by_segment(inputs: Any, config: Any, flags: BatchFlags | None = None) -> ControlResidualResult:
    """:func:`forensic.control_residual.control_residuals`, segment by segment on a long log.

    Args:
        inputs: :class:`forensic.observer.BankInputs` ((B, K, n+1) arrays on one grid).
        config: :class:`forensic.observer.BankConfig` (``noise.segment_s``, ``noise.segment_overlap_s``).
        flags: what the whole batch decides, for a log of one segment that is a block of
            a batch's runs (:func:`run_noise_aware`).

    Returns:
        The same result as for a short log, the segments' samples end to end; ``noise`` per
        run is the noisiest segment's report with ``segments`` (each one's).
    """
    opts = config.noise
    t = np.asarray(inputs.t_s, dtype=float)
    bounds = segment_bounds(t, opts.segment_s, opts.segment_overlap_s)
    if len(bounds) == 1:
        return control_residuals(inputs, config, flags)
    B, K, n = inputs.shape
    parts: list[tuple[int, int, int, ControlResidualResult]] = []
    names = ("deviation_mps2", "iso_deviation_mps2", "evaluated", "present", "restart", "statistic", "sequential",
             "j_det_mps2", "j_iso_mps2")
    out: dict[str, np.ndarray | None] = {}
    link_out: dict[str, np.ndarray | None] = {}
    for warm, a, b in bounds:
        res = control_residuals(inputs.window(warm, b), config)
        off = a - warm
        for name in names:
            x = getattr(res, name)
            if x is None:
                out.setdefault(name, None)
                continue
            if out.get(name) is None:
                fill: Any = False if x.dtype == bool else np.nan
                out[name] = np.full((K, B, n), fill, dtype=x.dtype)
            out[name][a:b] = x[off:]  # type: ignore[index]
        if res.link is not None:
            for name in ("content_ratio", "outage_ratio", "deviation_mps2"):
                x = getattr(res.link, name)
                if x is None:
                    continue
                if link_out.get(name) is None:
                    link_out[name] = np.full((K, B, n), np.nan)
                link_out[name][a:b] = x[off:]  # type: ignore[index]
        parts.append((warm, a, b, res))
    noise = [segmented_report(t, bounds, [p[3].noise[run] for p in parts]) for run in range(B)]
    link = None
    if any(p[3].link is not None for p in parts):
        link = LinkResult(link_out.get("content_ratio"), link_out.get("outage_ratio"), link_out.get("deviation_mps2"),
                          [n_["link"] for n_ in noise if "link" in n_])
    return ControlResidualResult(
        out["deviation_mps2"], out["iso_deviation_mps2"], out["evaluated"], out["present"], out["restart"],  # type: ignore[arg-type]
        out["statistic"], out.get("sequential"), out["j_det_mps2"], out["j_iso_mps2"], noise, link)  # type: ignore[arg-type]


def _runs(inputs: Any, a: int, b: int) -> Any:
    """Runs ``a`` to ``b`` (exclusive) of ``inputs`` (views)."""
    truth = inputs.truth_u_mps2[a:b] if inputs.truth_u_mps2 is not None else None
    return replace(inputs, gap_m=inputs.gap_m[a:b], speed_mps=inputs.speed_mps[a:b],
                   accel_mps2=inputs.accel_mps2[a:b], u_rx_mps2=inputs.u_rx_mps2[a:b],
                   mode=inputs.mode[a:b], valid=inputs.valid[a:b], truth_u_mps2=truth)


def run_noise_aware(inputs: Any, config: Any, series: bool = True, block_runs: int = BLOCK_RUNS) -> BankOutputs:
    """The noise-aware variant's bank outputs: equation errors over their derived thresholds.

    A log of one segment with more than ``block_runs`` runs is processed block by block of
    runs (the same values, bit for bit); a segmented log (:func:`residuals_by_segment`) as
    one batch.

    Args:
        inputs: :class:`forensic.observer.BankInputs` (validated by the caller).
        config: :class:`forensic.observer.BankConfig` of a noise-aware variant.
        series: keep the residual series (``r_c``, ``psi_m``, ``deviation_mps2``).
        block_runs: runs per block (>= 1).

    Returns:
        The outputs of :func:`forensic.observer.run_bank` (``r_m`` None).

    Raises:
        ValueError: ``block_runs`` < 1.
    """
    if block_runs < 1:
        raise ValueError(f"a block needs at least one run, got {block_runs}")
    B, K, n = inputs.shape
    t = np.asarray(inputs.t_s, dtype=float)
    if block_runs >= B or len(segment_bounds(t, config.noise.segment_s, config.noise.segment_overlap_s)) > 1:
        blocks = [(0, B)]
        flags = None
    else:
        blocks = [(a, min(a + block_runs, B)) for a in range(0, B, block_runs)]
        flags = batch_flags(inputs)
    r_c = np.empty((B, K, n)) if series else None
    psi = np.empty((B, K, n)) if series else None
    dev = np.empty((B, K, n)) if series else None
    valid = np.empty((B, K, n), dtype=bool)
    gaps = np.empty((B, K, n), dtype=bool)
    detected = np.empty((B, n), dtype=np.int64)
    isolated = np.empty((B, n), dtype=np.int64)
    peak_rc = np.empty((B, n))
    peak_psi = np.empty((B, n))
    noise: list[dict[str, Any]] = []
    for a, b in blocks:
        res = residuals_by_segment(inputs if (a, b) == (0, B) else _runs(inputs, a, b), config, flags)
        stat = res.statistic
        over = np.nan_to_num(stat, nan=0.0) > config.j_ds
        det = np.where(over.any(axis=0), over.argmax(axis=0), -1)
        start = np.where(det < 0, K, det)[None]  # (1, b - a, n)
        active = res.evaluated & (np.arange(K)[:, None, None] >= start)
        p = np.where(active, res.iso_deviation_mps2 / res.j_iso_mps2, np.nan)
        abs_p = np.abs(np.nan_to_num(p))
        iso_over = abs_p > config.j_is
        detected[a:b] = det
        isolated[a:b] = np.where(iso_over.any(axis=0), iso_over.argmax(axis=0), -1)
        seen_before = np.zeros_like(res.present)
        seen_before[1:] = np.logical_or.accumulate(res.present[:-1], axis=0)
        gaps[a:b] = np.swapaxes(res.restart & seen_before, 0, 1)
        valid[a:b] = np.swapaxes(res.evaluated, 0, 1)
        peak_rc[a:b] = np.nan_to_num(stat).max(axis=0)
        peak_psi[a:b] = abs_p.max(axis=0)
        if r_c is not None and psi is not None and dev is not None:
            r_c[a:b] = np.swapaxes(stat, 0, 1)
            psi[a:b] = np.swapaxes(p, 0, 1)
            dev[a:b] = np.swapaxes(res.deviation_mps2, 0, 1)
        noise.extend(res.noise)
        del res, stat, over, active, p, abs_p, iso_over, seen_before
    return BankOutputs(r_m=None, r_c=r_c, psi_m=psi, valid=valid, detected_k=detected, isolated_k=isolated,
                       gap_starts=gaps, peak_r_c=peak_rc, peak_psi=peak_psi, deviation_mps2=dev, noise=noise)
