"""Long logs for the noise-aware detector: time segments, each with its own noise.

:func:`forensic.control_residual.control_residuals` holds every filter state of the whole
log at once (a 24 h, 12-vehicle, 10 Hz log needed 8.5 GB) and estimates one noise level,
disturbance, latency and loss process for all of it. A day's recording is not one
stationary process: sensors warm up, roads and radio conditions change. So a log longer
than 1.5 ``segment_s`` (``NoiseOptions``) is cut into segments of ``segment_s``; each is
processed as a log of its own, starting ``segment_overlap_s`` earlier so that its filters,
baseline and estimates are settled when its first sample is tested, and the results are
put end to end. Memory is bounded by a segment and the outputs (``K x B x n`` arrays).

Findings of a segmented log report the **noisiest** segment's noise at the top level (the
one whose smallest detectable discrepancy is largest: what a warning about the log's noise
must cite) and every segment's under ``segments`` (``start_s``, ``end_s``, its report).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from forensic.control_residual import ControlResidualResult, control_residuals
from forensic.link_tests import LinkResult

__all__ = ["residuals_by_segment", "segment_bounds", "segmented_report"]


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


def residuals_by_segment(inputs: Any, config: Any) -> ControlResidualResult:
    """:func:`forensic.control_residual.control_residuals`, segment by segment on a long log.

    Args:
        inputs: :class:`forensic.observer.BankInputs` ((B, K, n+1) arrays on one grid).
        config: :class:`forensic.observer.BankConfig` (``noise.segment_s``, ``noise.segment_overlap_s``).

    Returns:
        The same result as for a short log, the segments' samples end to end; ``noise`` per
        run is the noisiest segment's report with ``segments`` (each one's).
    """
    opts = config.noise
    t = np.asarray(inputs.t_s, dtype=float)
    bounds = segment_bounds(t, opts.segment_s, opts.segment_overlap_s)
    if len(bounds) == 1:
        return control_residuals(inputs, config)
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
