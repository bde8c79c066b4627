"""The noise-aware variants in a streamed replay (:mod:`forensic.replay_stream`):
``control-residual`` segment by segment from the spool, and ``combined``.

The whole-log replay cuts a long log into segments (:func:`forensic.control_segments.segment_bounds`),
each processed as a log of its own from its warm-up on, and puts the segments' samples end to
end in (K, B, n) arrays of the whole log. Here each segment's inputs are read from the spool
(its warm-up included), :func:`forensic.control_residual.control_residuals` runs on them, and
what the findings need of its tested samples goes back to the spool: the statistic
(``r_c``), the isolator's ratio (``psi``), the evaluated samples, the data gaps and the
control discrepancy. The flags are folded in time order (:class:`_Flags`): detection is the
first crossing of the statistic, the isolator is tested from there on, both causal, so the
fold gives :func:`forensic.observer._run_control_residual`'s values sample for sample. What
the whole log decides is decided the same way: the segment bounds from the whole grid, the
noisiest segment's report from every segment's (:func:`forensic.control_segments.segmented_report`).
Memory: one segment's inputs and its ``control_residuals`` (a segment with its warm-up, not
the log), and one (n,) state of the flags.

``combined`` runs its ``recovered-control`` part with the compiled bank over chunks
(:func:`forensic.replay_spool.run_chunks`) and its ``control-residual`` part as above, and
combines them follower by follower with :func:`forensic.bank_combined.combine_outputs`.
"""

from __future__ import annotations

import os
from concurrent.futures import Executor, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import replace
from typing import Any, cast

import numpy as np

from forensic.bank_combined import combine_outputs
from forensic.bank_types import COMBINED_PARTS, BankConfig, BankInputs, BankOutputs
from forensic.control_residual import ControlResidualResult, control_residuals
from forensic.control_segments import segment_bounds, segmented_report
from forensic.memory import release_freed_memory
from forensic.replay_spool import Spool, SpoolView, run_chunks
from forensic.trace_values import NS_PER_S

__all__ = ["AWARE_VARIANTS", "run_aware", "run_combined_chunks"]

#: The variants of this module.
AWARE_VARIANTS = ("control-residual", "combined")

_INPUTS = ("gap_m", "speed_mps", "accel_mps2", "u_rx", "valid")


class _Flags:
    """The flags and peaks of :func:`forensic.observer._run_control_residual`, folded over
    blocks of samples in time order; each block's isolator ratio and data gaps."""

    def __init__(self, n: int, j_ds: float, j_is: float) -> None:
        self.j_ds, self.j_is = j_ds, j_is
        self.detected = np.full((1, n), -1, dtype=np.int64)
        self.isolated = np.full((1, n), -1, dtype=np.int64)
        self.seen = np.zeros((1, n), dtype=bool)
        self.peak_rc = np.full((1, n), -np.inf)
        self.peak_psi = np.full((1, n), -np.inf)

    def block(self, k0: int, statistic: np.ndarray, evaluated: np.ndarray, iso: np.ndarray, j_iso: np.ndarray,
              present: np.ndarray, restart: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Samples ``k0..`` ((m, 1, n) each, time first): their ``psi`` and data gaps."""
        m = statistic.shape[0]
        k = k0 + np.arange(m)[:, None, None]
        over = np.nan_to_num(statistic, nan=0.0) > self.j_ds
        first = over.any(axis=0) & (self.detected < 0)
        self.detected = np.where(first, k0 + over.argmax(axis=0), self.detected)
        start = np.where(self.detected < 0, k0 + m, self.detected)[None]  # never: after every sample here
        psi = np.where(evaluated & (k >= start), iso / j_iso, np.nan)
        abs_psi = np.abs(np.nan_to_num(psi))
        iso_over = abs_psi > self.j_is
        first = iso_over.any(axis=0) & (self.isolated < 0)
        self.isolated = np.where(first, k0 + iso_over.argmax(axis=0), self.isolated)
        seen_before = np.empty_like(present)
        seen_before[0] = self.seen
        seen_before[1:] = np.logical_or.accumulate(present[:-1], axis=0) | self.seen
        self.seen = self.seen | present.any(axis=0)
        self.peak_rc = np.maximum(self.peak_rc, np.nan_to_num(statistic).max(axis=0))
        self.peak_psi = np.maximum(self.peak_psi, abs_psi.max(axis=0))
        return psi, restart & seen_before


def _cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def _segment(spool: Spool, t_s: np.ndarray, mode: np.ndarray, config: BankConfig, payload_kind: str,
             bounds: tuple[int, int, int], link_pool: Executor | None) -> tuple[int, ControlResidualResult]:
    """One segment's :func:`forensic.control_residuals.control_residuals` from its spooled
    inputs (its warm-up included), and the offset of its first tested sample."""
    warm, a, b = bounds
    blk = {name: spool.block(name, warm, b)[None] for name in _INPUTS}
    inputs = BankInputs(t_s[warm:b], blk["gap_m"], blk["speed_mps"], blk["accel_mps2"], blk["u_rx"],
                        mode[None, warm:b], blk["valid"], payload_kind=payload_kind)
    return a - warm, control_residuals(inputs, config, link_pool=link_pool)


def run_aware(spool: Spool, grid: np.ndarray, mode: np.ndarray, config: BankConfig, payload_kind: str,
              prefix: str = "", link_thread: bool | None = None) -> BankOutputs:
    """``control-residual`` over the spooled inputs, segment by segment: the outputs of
    :func:`forensic.observer.run_bank` on the whole log, with the series in the spool.

    Args:
        spool: holds the inputs on the grid (see :func:`forensic.replay_spool.run_chunks`).
        grid: (K,) the grid, ns; ``mode``: (K,) the mode at each grid time.
        config: a ``control-residual`` configuration.
        payload_kind: the trace's V2V payload (:attr:`forensic.bank_types.BankInputs.payload_kind`).
        prefix: of the names of the spooled outputs (``r_c``, ``psi_m``, ``evaluated``,
            ``gaps``, ``deviation``).
        link_thread: run each segment's link tests on a thread of their own beside its
            detector (default: when the process has two cores or more). The same outputs.
    """
    K, n = grid.size, spool.columns("valid") - 1
    t_s = (grid - grid[0]) / NS_PER_S
    names = {"r_c": np.float64, "psi_m": np.float64, "evaluated": np.bool_, "gaps": np.bool_,
             "deviation": np.float64}
    for name, dtype in names.items():
        spool.create(prefix + name, n, dtype)
    bounds = segment_bounds(t_s, config.noise.segment_s, config.noise.segment_overlap_s)
    flags = _Flags(n, config.j_ds, config.j_is)
    reports = []

    threaded = _cores() >= 2 if link_thread is None else link_thread
    with ThreadPoolExecutor(max_workers=1) if threaded else nullcontext() as pool:
        for seg in bounds:
            a = seg[1]
            s, res = _segment(spool, t_s, mode, config, payload_kind, seg, pool)
            psi, gaps = flags.block(a, res.statistic[s:], res.evaluated[s:], res.iso_deviation_mps2[s:],
                                    res.j_iso_mps2[s:], res.present[s:], res.restart[s:])
            for name, values in (("r_c", res.statistic[s:]), ("psi_m", psi), ("evaluated", res.evaluated[s:]),
                                 ("gaps", gaps), ("deviation", res.deviation_mps2[s:])):
                spool.put_block(prefix + name, a, values[:, 0])
            reports.append(res.noise[0])
            del res, psi, gaps
    noise = [reports[0] if len(bounds) == 1 else segmented_report(t_s, bounds, reports)]
    release_freed_memory()  # the segments' temporaries: not kept resident under the findings' peak

    def view(name: str) -> np.ndarray:
        return cast(np.ndarray, SpoolView(spool, prefix + name))

    assert K == spool.K
    return BankOutputs(None, view("r_c"), view("psi_m"), view("evaluated"), flags.detected, flags.isolated,
                       view("gaps"), flags.peak_rc, flags.peak_psi, deviation_mps2=view("deviation"), noise=noise)


def run_combined_chunks(spool: Spool, grid: np.ndarray, mode: np.ndarray, config: BankConfig,
                        facts: dict[str, Any], chunk_samples: int) -> BankOutputs:
    """``combined`` over the spooled inputs: its parts (:data:`forensic.bank_types.COMBINED_PARTS`)
    as :func:`forensic.bank_combined.run_combined` runs them, combined follower by follower."""
    fixed_variant, aware_variant = COMBINED_PARTS
    fixed = run_chunks(spool, grid, mode, replace(config, variant=fixed_variant), facts, chunk_samples)
    aware = run_aware(spool, grid, mode, replace(config, variant=aware_variant, J_DS=None, J_IS=None),
                      facts["payload_kind"], prefix="aware_")
    n = spool.columns("valid") - 1
    for name, dtype in (("combined_r_c", np.float64), ("combined_psi_m", np.float64), ("combined_valid", np.bool_)):
        spool.create(name, n, dtype)
    detected, isolated = np.empty((1, n), dtype=np.int64), np.empty((1, n), dtype=np.int64)
    peak_rc, peak_psi = np.empty((1, n)), np.empty((1, n))
    for j in range(n):
        parts = []
        for out in (fixed, aware):
            def one(x: Any, j: int = j) -> np.ndarray:
                return cast(np.ndarray, x[0, :, j])[None, :, None]

            parts.append(BankOutputs(None, one(out.r_c), one(out.psi_m), one(out.valid), out.detected_k[:, j:j + 1],
                                     out.isolated_k[:, j:j + 1], one(out.gap_starts), out.peak_r_c[:, j:j + 1],
                                     out.peak_psi[:, j:j + 1]))
        both = combine_outputs(parts[0], parts[1], config.j_ds, config.j_is)
        assert both.r_c is not None and both.psi_m is not None
        spool.put("combined_r_c", j, both.r_c[0, :, 0])
        spool.put("combined_psi_m", j, both.psi_m[0, :, 0])
        spool.put("combined_valid", j, both.valid[0, :, 0])
        detected[0, j], isolated[0, j] = both.detected_k[0, 0], both.isolated_k[0, 0]
        peak_rc[0, j], peak_psi[0, j] = both.peak_r_c[0, 0], both.peak_psi[0, 0]

    def view(name: str) -> np.ndarray:
        return cast(np.ndarray, SpoolView(spool, name))

    return BankOutputs(fixed.r_m, view("combined_r_c"), view("combined_psi_m"), view("combined_valid"), detected,
                       isolated, fixed.gap_starts, peak_rc, peak_psi, deviation_mps2=aware.deviation_mps2,
                       noise=aware.noise)
