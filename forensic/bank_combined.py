"""The ``combined`` variant: the default detector and the noise-aware one on the same log.

``recovered-control`` (thresholds ``J_DS``, ``J_IS``, calibrated per log like it) and
``control-residual`` (its thresholds derived from the log's noise) each miss attacks the
other sees (docs/observer-bank.md: at the ``mid`` grade 75 % and 77 % of attacked vehicles
alone, 84 % together, no nominal follower flagged). A follower is flagged at the first
flag of either and isolated when either isolator fires. The series are in the units of the
``recovered-control`` part: ``r_c = max(r_c^rc, J_DS rho / j)`` and ``psi`` the isolator
residual with the larger ratio to its threshold, so ``J_DS``, ``J_IS`` keep their meaning.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from forensic.bank_types import COMBINED_PARTS, BankConfig, BankInputs, BankOutputs

__all__ = ["combine_outputs", "run_combined"]


def _first(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per follower, the earlier of two first-flag samples (-1: never)."""
    return np.where((a >= 0) & (b >= 0), np.minimum(a, b), np.maximum(a, b))


def combine_outputs(fixed: BankOutputs, aware: BankOutputs, j_ds: float, j_is: float) -> BankOutputs:
    """One bank's outputs from both parts'.

    Args:
        fixed: the ``recovered-control`` part (thresholds ``j_ds`` m^2, ``j_is`` m).
        aware: the ``control-residual`` part (statistics over their thresholds: 1).
        j_ds, j_is: the thresholds of the fixed part.
    """
    r_c = psi = None
    if fixed.r_c is not None and aware.r_c is not None:
        r_c = np.fmax(fixed.r_c, aware.r_c * j_ds)
    if fixed.psi_m is not None and aware.psi_m is not None:
        ratio_fixed = np.abs(np.nan_to_num(fixed.psi_m / j_is, nan=-1.0))
        ratio_aware = np.abs(np.nan_to_num(aware.psi_m, nan=-1.0))
        psi = np.where(np.isnan(fixed.psi_m) | (ratio_aware > ratio_fixed), aware.psi_m * j_is, fixed.psi_m)
    return BankOutputs(
        r_m=fixed.r_m, r_c=r_c, psi_m=psi, valid=fixed.valid | aware.valid,
        detected_k=_first(fixed.detected_k, aware.detected_k), isolated_k=_first(fixed.isolated_k, aware.isolated_k),
        gap_starts=fixed.gap_starts, peak_r_c=np.maximum(fixed.peak_r_c, aware.peak_r_c * j_ds),
        peak_psi=np.maximum(fixed.peak_psi, aware.peak_psi * j_is), deviation_mps2=aware.deviation_mps2,
        noise=aware.noise)


def run_combined(inputs: BankInputs, config: BankConfig, series: bool) -> BankOutputs:
    """Both parts of :data:`forensic.bank_types.COMBINED_PARTS` on ``inputs``, combined."""
    from forensic.observer import run_bank

    fixed_variant, aware_variant = COMBINED_PARTS
    fixed = run_bank(inputs, replace(config, variant=fixed_variant), series)
    aware = run_bank(inputs, replace(config, variant=aware_variant, J_DS=None, J_IS=None), series)
    return combine_outputs(fixed, aware, config.j_ds, config.j_is)
