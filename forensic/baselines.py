"""Baseline detectors to compare the observer bank against.

``cusum``: Page's one-sided CUSUM on the magnitude of the detector residual
``r_i = h_i - hat h_i`` of a bank variant (by default ``recovered-control``), written in
continuous time so that it does not depend on the sample rate::

    g(t_0) = 0,    g(t_k) = max(0, g(t_{k-1}) + (|r(t_k)| - drift) (t_k - t_{k-1}))

flagging when ``g > h``. ``drift`` (m) is the residual magnitude regarded as normal, ``h``
(m s) the accumulated excess that raises a flag. It is the textbook change detector on a
residual (Basseville and Nikiforov, ch. 2) and uses the same observer as the bank, so a
comparison isolates the decision rule: a threshold on the instantaneous ``r_c`` against an
accumulated one. It detects only; it does not isolate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from forensic.errors import ConfigError
from forensic.observer import NOISE_AWARE_VARIANTS, REFERENCE_VARIANT, VARIANTS


@dataclass(frozen=True)
class CusumConfig:
    """Parameters of the CUSUM baseline.

    Attributes:
        drift_m: reference drift in m, the ``|r|`` regarded as normal (default 0.25 m, about
            the median of the per-run maximum ``|r|`` of nominal runs of the default variant,
            half the ``|r|`` at which ``r^2`` reaches the paper's ``J_DS = 0.25 m^2``).
        h_m_s: decision threshold in m s (default 0.5 m s: an excess of 0.5 m over the
            drift held for 1 s).
        source_variant: the bank variant whose residual ``r`` is accumulated.
    """

    drift_m: float = 0.25
    h_m_s: float = 0.5
    source_variant: str = REFERENCE_VARIANT

    def validate(self) -> None:
        """Raises:
            ConfigError: a non-positive or non-finite parameter, or an unknown variant.
        """
        for name in ("drift_m", "h_m_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"cusum.{name}: expected a finite number > 0, got {value!r}")
        if self.source_variant not in VARIANTS:
            raise ConfigError(
                f"cusum.source_variant: unknown variant {self.source_variant!r}; known: {', '.join(VARIANTS)}"
            )
        if not has_headway_residual(self.source_variant):
            raise ConfigError(f"cusum.source_variant: {self.source_variant!r} has no headway residual r to "
                              f"accumulate; an observer variant is needed (e.g. {REFERENCE_VARIANT!r})")

    def to_json(self) -> dict[str, Any]:
        return {"drift_m": self.drift_m, "h_m_s": self.h_m_s, "source_variant": self.source_variant}

    @classmethod
    def for_variant(cls, variant: str) -> CusumConfig:
        """The baseline beside a variant: on its own residual ``r`` when it has one, else on
        the reference observer's (the noise-aware variants test equation errors, not ``r``)."""
        return cls(source_variant=variant if has_headway_residual(variant) else REFERENCE_VARIANT)


def has_headway_residual(variant: str) -> bool:
    """Whether a variant's outputs carry the observer's headway residual ``r`` (m)."""
    return variant not in (*NOISE_AWARE_VARIANTS, "combined")


def cusum_statistic(r_m: np.ndarray, t_s: np.ndarray, drift_m: float) -> np.ndarray:
    """The CUSUM statistic ``g`` of every residual series of a batch.

    Args:
        r_m: (B, K, n) detector residuals in m; NaN (not evaluated) restarts ``g`` at 0.
        t_s: (K,) sample times in s.
        drift_m: reference drift in m.

    Returns:
        (B, K, n) ``g`` in m s (NaN where ``r_m`` is NaN).
    """
    B, K, n = r_m.shape
    dt = np.concatenate([[0.0], np.diff(np.asarray(t_s, dtype=float))])
    inc = (np.abs(r_m) - drift_m) * dt[None, :, None]
    g = np.empty((B, K, n))
    acc = np.zeros((B, n))
    for k in range(K):
        step = inc[:, k]
        bad = np.isnan(step)
        acc = np.where(bad, 0.0, np.maximum(0.0, acc + step))
        g[:, k] = np.where(bad, np.nan, acc)
    return g
