"""The calibration's statistics: order-statistic thresholds and exact confidence intervals
(method: :mod:`forensic.calibration`, items 3 and 4).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import stats

from forensic.errors import ConfigError


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) confidence interval of a binomial proportion.

    Args:
        k: successes (0 <= k <= n).
        n: trials (> 0).
        confidence: level in (0, 1).

    Returns:
        ``(low, high)`` with ``low = Beta(a/2; k, n-k+1)``, ``high = Beta(1-a/2; k+1, n-k)``.

    Raises:
        ConfigError: counts out of range.
    """
    if n < 1 or not 0 <= k <= n:
        raise ConfigError(f"clopper_pearson: need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    a = 1.0 - confidence
    low = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return low, high


def threshold_for(maxima: np.ndarray, pfa: float) -> float:
    """The order statistic ``m_(N-a)``, ``a = floor(pfa N)``: at most ``a`` maxima exceed it.

    Args:
        maxima: (N,) per-unit maxima of a residual under no attack.
        pfa: target false-alarm probability.
    """
    m = np.sort(np.asarray(maxima, dtype=float))
    a = int(math.floor(pfa * m.size + 1e-12))
    return float(m[max(m.size - a - 1, 0)])


def quantile_ci(maxima: np.ndarray, q: float, confidence: float = 0.95) -> tuple[float | None, float | None]:
    """Distribution-free confidence interval of the ``q`` quantile from order statistics.

    Ranks ``l = F^-1(a/2)`` and ``u = F^-1(1-a/2) + 1`` of ``F = Binomial(N, q)``, so that
    ``P(m_(l) <= x_q < m_(u)) >= confidence``; a bound whose rank falls outside 1..N is None
    (too few runs to bound the quantile on that side).
    """
    m = np.sort(np.asarray(maxima, dtype=float))
    N = m.size
    a = 1.0 - confidence
    lo_rank = int(stats.binom.ppf(a / 2, N, q))
    hi_rank = int(stats.binom.ppf(1 - a / 2, N, q)) + 1
    lo = float(m[lo_rank - 1]) if 1 <= lo_rank <= N else None
    hi = float(m[hi_rank - 1]) if 1 <= hi_rank <= N else None
    return lo, hi


def exceedance(maxima: np.ndarray, threshold: float, confidence: float) -> dict[str, Any]:
    """False alarms of a threshold on per-unit maxima, with the Clopper-Pearson interval."""
    m = np.asarray(maxima, dtype=float)
    k = int(np.sum(m > threshold))
    lo, hi = clopper_pearson(k, m.size, confidence)
    return {"threshold": threshold, "alarms": k, "units": int(m.size), "pfa": k / m.size,
            "pfa_ci": [lo, hi]}


def unit_maxima(per_vehicle: np.ndarray, unit: str) -> np.ndarray:
    """(runs, n) maxima -> per-unit maxima: per run (max over followers) or all entries."""
    return per_vehicle.max(axis=1) if unit == "run" else per_vehicle.ravel()
