"""Leader drives: built-in synthetic profiles and leader profiles taken from traces.

A profile is a leader speed as a function of time. The simulator interpolates the speed
linearly between samples, so the leader acceleration is piecewise constant and the
zero-order-hold discretisation integrates it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from forensic.errors import ConfigError
from forensic.trace import Trace
from forensic.trace_values import ns_array_to_s


@dataclass(frozen=True)
class LeaderProfile:
    """A leader speed profile.

    Attributes:
        name: where it comes from (``highway``, ``urban`` or a trace path).
        t_s: (k,) sample times in s, strictly increasing, starting at 0.
        speed_mps: (k,) leader speed in m/s, >= 0.
        t0_ns: absolute time of ``t_s = 0`` in ns (0 when the source has no absolute time).
    """

    name: str
    t_s: np.ndarray
    speed_mps: np.ndarray
    t0_ns: int = 0

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def speed_at(self, t_s: np.ndarray) -> np.ndarray:
        """Leader speed (m/s) at times ``t_s``; held at the last value past the end."""
        return np.interp(t_s, self.t_s, self.speed_mps)


def _smooth_step(x: np.ndarray) -> np.ndarray:
    """0 -> 1 cosine ramp on [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def highway_profile(duration_s: float = 1369.0, rate_hz: float = 10.0) -> LeaderProfile:
    """Synthetic highway drive: about 25 m/s with slow waves and a few speed changes.

    Stands in for the paper's NGSIM vehicle 1067 (the paper does not say which site).
    Deterministic: no random numbers.
    """
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    v = 25.0 + 1.5 * np.sin(2 * np.pi * t / 47.0) + 0.8 * np.sin(2 * np.pi * t / 13.0 + 1.0)
    # Braking and recovery episodes (start s, length s, delta m/s).
    for start, length, delta in ((40.0, 8.0, -6.0), (70.0, 10.0, 4.0), (130.0, 12.0, -8.0)):
        period = 180.0
        phase = np.mod(t, period)
        v = v + delta * (_smooth_step((phase - start) / length) - _smooth_step((phase - start - 25.0) / length))
    return LeaderProfile("highway", t, np.maximum(v, 0.0))


def urban_profile(duration_s: float = 1369.0, rate_hz: float = 10.0) -> LeaderProfile:
    """Synthetic urban stop-and-go drive in the spirit of EPA's UDDS (1369 s, up to 25 m/s).

    A repeating sequence of micro-trips (idle, accelerate, cruise with speed fluctuations,
    brake); like the UDDS it starts with 20 s at rest. Deterministic.
    """
    trips = (  # (idle s, accelerate s, cruise s, brake s, peak m/s)
        (20.0, 9.0, 25.0, 10.0, 10.0),
        (6.0, 15.0, 30.0, 12.0, 13.0),
        (8.0, 20.0, 60.0, 18.0, 25.0),
        (10.0, 10.0, 15.0, 8.0, 7.0),
        (5.0, 14.0, 40.0, 14.0, 15.0),
        (12.0, 12.0, 20.0, 10.0, 11.0),
    )
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    v = np.zeros_like(t)
    t_start = 0.0
    i = 0
    while t_start < duration_s:
        idle, acc, cruise, brake, peak = trips[i % len(trips)]
        t_go = t_start + idle
        up = _smooth_step((t - t_go) / acc)
        down = _smooth_step((t - t_go - acc - cruise) / brake)
        # Speed fluctuations while moving, as in real stop-and-go traffic (+-15 % of peak).
        wobble = 0.15 * peak * np.sin(2 * np.pi * (t - t_go) / 11.0) * up * (1.0 - down)
        window = (t >= t_go) & (t < t_go + acc + cruise + brake)
        v = np.where(window, np.maximum(peak * (up - down) + wobble, 0.0), v)
        t_start = t_go + acc + cruise + brake
        i += 1
    return LeaderProfile("urban", t, v)


BUILTIN_PROFILES = {"highway": highway_profile, "urban": urban_profile}


def builtin_profile(name: str, duration_s: float) -> LeaderProfile:
    """A built-in profile by name, covering at least ``duration_s``.

    Raises:
        ConfigError: unknown name.
    """
    try:
        maker = BUILTIN_PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"unknown leader profile {name!r}; built-in: {sorted(BUILTIN_PROFILES)} "
            "(or a trace's leader drive: profile_from_trace)"
        ) from None
    return maker(duration_s=max(duration_s, 1.0))


def profile_from_trace(trace: Trace, vehicle: int = 0) -> LeaderProfile:
    """The drive of one vehicle of a trace (default the leader) as a leader profile.

    Raises:
        ConfigError: the vehicle is absent or has fewer than two samples.
    """
    rows = trace.frame.filter(pl.col("vehicle") == vehicle).sort("t_ns")
    where = trace.path or "trace"
    if rows.height < 2:
        raise ConfigError(f"{where}: vehicle {vehicle} has {rows.height} samples; a profile needs >= 2")
    t_ns = rows["t_ns"].to_numpy()
    t0 = int(t_ns[0])
    t_s = ns_array_to_s(t_ns, t0)
    speed = np.maximum(rows["speed_mps"].to_numpy().astype(float), 0.0)
    return LeaderProfile(str(where), t_s, speed, t0)
