"""Unit conversion: the one place in ``ingest`` where source units become SI.

Every function multiplies by an exact factor, so it works alike on Python numbers, numpy
arrays and polars expressions (``ft_to_m(pl.col("Local_Y"))``). The factors are the exact
legal definitions (international foot and mile).
"""

from __future__ import annotations

from typing import TypeVar

from forensic.trace_values import NS_PER_S as _CONTRACT_NS_PER_S

#: Metres per international foot (exact).
M_PER_FT = 0.3048
#: Metres per international mile (exact: 5280 ft).
M_PER_MI = 1609.344
#: Seconds per hour.
S_PER_H = 3600.0
#: (m/s) per (mile per hour) (exact: 1609.344 / 3600).
MPS_PER_MPH = M_PER_MI / S_PER_H
#: (m/s) per (km/h).
MPS_PER_KPH = 1000.0 / S_PER_H
#: Nanoseconds per millisecond and per second (integers: timestamps stay exact).
NS_PER_MS = 1_000_000
NS_PER_S = _CONTRACT_NS_PER_S  # the trace contract's (forensic.trace_values)

T = TypeVar("T")


def ft_to_m(value: T) -> T:
    """Length: feet -> metres."""
    return value * M_PER_FT  # type: ignore[operator,return-value]


def ftps_to_mps(value: T) -> T:
    """Speed: feet per second -> metres per second."""
    return value * M_PER_FT  # type: ignore[operator,return-value]


def ftps2_to_mps2(value: T) -> T:
    """Acceleration: feet per second squared -> metres per second squared."""
    return value * M_PER_FT  # type: ignore[operator,return-value]


def mph_to_mps(value: T) -> T:
    """Speed: miles per hour -> metres per second."""
    return value * MPS_PER_MPH  # type: ignore[operator,return-value]


def mps_to_mph(value: T) -> T:
    """Speed: metres per second -> miles per hour (for human summaries)."""
    return value / MPS_PER_MPH  # type: ignore[operator,return-value]


def kph_to_mps(value: T) -> T:
    """Speed: kilometres per hour -> metres per second."""
    return value * MPS_PER_KPH  # type: ignore[operator,return-value]


def m_to_mi(value: T) -> T:
    """Length: metres -> miles (for human summaries)."""
    return value / M_PER_MI  # type: ignore[operator,return-value]


def ms_to_ns(value: T) -> T:
    """Time: integer milliseconds -> integer nanoseconds (exact for integers)."""
    return value * NS_PER_MS  # type: ignore[operator,return-value]


def s_to_ns(value: float) -> int:
    """Time: seconds (float) -> integer nanoseconds, rounded to the nearest ns."""
    return int(round(value * NS_PER_S))


def ns_to_s(value: T) -> T:
    """Time: nanoseconds -> seconds (float)."""
    return value / NS_PER_S  # type: ignore[operator,return-value]
