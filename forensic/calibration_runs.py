"""The calibration's setup and run recipes: what a Monte Carlo campaign simulates.

A :class:`CalibrationSetup` names the runs, grid and target; the recipes draw the seeded
nominal runs (windows of the built-in drives or of a trace's leader, a fraction of them with
an infrastructure mode switch) and the V2V-only attacked runs that :mod:`forensic.calibration`
and :mod:`forensic.evaluation` simulate (method: :mod:`forensic.calibration`, items 1 and 5).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from forensic.attacks import Attack
from forensic.errors import ConfigError, UsageError
from forensic.impairments import CLEAN, Impairments
from forensic.profiles import BUILTIN_PROFILES, LeaderProfile
from forensic.scenarios import Scenario, Uncertainty

UNITS = ("run", "vehicle")
IS_NULLS = ("v2v", "nominal")
#: Length of the built-in drives that run windows are cut from, s (the UDDS length).
SOURCE_DRIVE_S = 1369.0


@dataclass(frozen=True)
class CalibrationSetup:
    """What to simulate and what to aim for.

    Attributes:
        runs: number of nominal runs.
        profiles: built-in leader profiles, used in turn.
        duration_s: length of a run, s.
        rate_hz: sample rate, Hz.
        seed: seed of the campaign generator (run seeds, offsets, switches).
        noise_std: uncertainty standard deviation (see :class:`forensic.scenarios.Uncertainty`).
        pfa: target false-alarm probability per unit.
        unit: ``run`` or ``vehicle`` (module docstring, item 3).
        confidence: level of the confidence intervals.
        switch_fraction: fraction of runs with one infrastructure mode switch.
        n_vehicles: platoon size including the leader.
        chunk_runs: runs per chunk of the batched bank.
        workers: worker processes.
        is_null: the runs ``J_IS`` is calibrated on (module docstring, item 5): ``v2v``
            (nominal runs and as many V2V-only attacked runs, isolators started at the
            detection by the calibrated ``J_DS``) or ``nominal`` (nominal runs only).
        impairments: what every run's recording adds (:mod:`forensic.impairments`); clean
            by default.
    """

    runs: int = 400
    profiles: tuple[str, ...] = ("highway", "urban")
    duration_s: float = 60.0
    rate_hz: float = 100.0
    seed: int = 0
    noise_std: float = 0.1
    pfa: float = 0.01
    unit: str = "run"
    confidence: float = 0.95
    switch_fraction: float = 1.0 / 3.0
    n_vehicles: int = 12
    chunk_runs: int = 120
    workers: int = 1
    is_null: str = "v2v"
    impairments: Impairments = CLEAN

    def validate(self) -> None:
        """Raises:
            ConfigError: naming the option that is out of range.
        """
        if self.runs < 1:
            raise UsageError(f"runs must be >= 1, got {self.runs}", setting="runs")
        if not self.profiles:
            raise UsageError("profiles: at least one profile", setting="profiles")
        for p in self.profiles:
            name, mode = profile_spec(p)
            if name not in BUILTIN_PROFILES and not Path(name).is_file():
                # a path that is not there is a missing input (exit 3); any other name a usage error
                kind = ConfigError if name.endswith(".parquet") or "/" in name else UsageError
                raise kind(f"profiles: unknown profile {p!r}; built-in: {', '.join(sorted(BUILTIN_PROFILES))}, "
                           "or a trace file TRACE.parquet[:MODE] (its vehicle 0 is the leader)", setting="profiles")
            drive = _source_drive(name).duration_s
            if not 0 < self.duration_s <= drive / 2:
                raise UsageError(f"duration_s must be in (0, {drive / 2:g}] s (half the drive {p!r}), got {self.duration_s}",
                                 setting="duration_s")
        if not 0 < self.rate_hz <= 1000:
            raise UsageError(f"rate_hz must be in (0, 1000] Hz, got {self.rate_hz}", setting="rate_hz")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise UsageError(f"noise_std must be a finite number >= 0, got {self.noise_std}", setting="noise_std")
        if not 0 < self.pfa < 1:
            raise UsageError(f"pfa must be in (0, 1), got {self.pfa}", setting="pfa")
        if self.unit not in UNITS:
            raise UsageError(f"unit must be one of {', '.join(UNITS)}, got {self.unit!r}", setting="unit")
        if not 0 < self.confidence < 1:
            raise ConfigError(f"confidence must be in (0, 1), got {self.confidence}")
        if not 0 <= self.switch_fraction <= 1:
            raise ConfigError(f"switch_fraction must be in [0, 1], got {self.switch_fraction}")
        if not 2 <= self.n_vehicles <= 200:
            raise ConfigError(f"n_vehicles must be in 2..200, got {self.n_vehicles}")
        if self.is_null not in IS_NULLS:
            raise UsageError(f"is_null must be one of {', '.join(IS_NULLS)}, got {self.is_null!r}", setting="is_null")
        if self.is_null == "v2v" and (self.n_vehicles < 5 or self.duration_s < 10):
            raise UsageError("is_null v2v needs >= 5 vehicles and runs of >= 10 s (V2V attack runs)", setting="is_null")
        self.impairments.validate("impairments")

    def to_json(self) -> dict[str, Any]:
        """The setup, less ``workers`` (which does not change results); ``impairments`` only
        when some are active."""
        return setup_json(self)


def setup_json(setup: Any) -> dict[str, Any]:
    """A calibration or evaluation setup as JSON: less ``workers``, ``impairments`` only when
    some are active (clean setups keep the document they always had)."""
    d = asdict(setup)
    d["profiles"] = list(setup.profiles)
    d.pop("workers")
    d.pop("impairments")
    if not setup.impairments.is_clean:
        d["impairments"] = setup.impairments.to_json()
    return d


# ----------------------------------------------------------------------------- runs


def profile_spec(entry: str) -> tuple[str, int]:
    """``highway``, ``urban`` or ``TRACE.parquet[:MODE]`` -> (drive name, mode index).

    A built-in drive runs in its natural mode (highway 1, urban 2); a trace's leader runs in
    the mode named after the colon (default highway).

    """
    if entry in BUILTIN_PROFILES:
        return entry, 1 if entry == "highway" else 2
    modes = {"highway": 1, "1": 1, "urban": 2, "2": 2}
    name, sep, mode = entry.rpartition(":")
    if not sep or mode not in modes:
        return entry, 1
    return name, modes[mode]


@functools.lru_cache(maxsize=8)
def _source_drive(name: str) -> LeaderProfile:
    """A built-in drive of :data:`SOURCE_DRIVE_S`, or the leader of a trace file.

    Raises:
        ConfigError, TraceFormatError: the trace cannot be read or is too short.
    """
    if name in BUILTIN_PROFILES:
        return BUILTIN_PROFILES[name](duration_s=SOURCE_DRIVE_S)
    from forensic.profiles import profile_from_trace
    from forensic.trace import read_trace

    return profile_from_trace(read_trace(name))


def profile_window(name: str, offset_s: float, duration_s: float) -> LeaderProfile:
    """A window of a built-in drive: its samples over ``[offset, offset + duration]``, shifted to 0.

    Args:
        name: built-in profile name.
        offset_s: start of the window in the source drive, s (a multiple of its 0.1 s step).
        duration_s: window length, s.
    """
    src = _source_drive(profile_spec(name)[0])
    sel = (src.t_s >= offset_s - 1e-9) & (src.t_s <= offset_s + duration_s + 0.2)
    return LeaderProfile(f"{name}@{offset_s:.1f}s", src.t_s[sel] - src.t_s[sel][0], src.speed_mps[sel])


def base_scenario(name: str, profile: str, duration_s: float, rate_hz: float, noise_std: float,
                  n_vehicles: int, seed: int, impairments: Impairments = CLEAN) -> Scenario:
    """A nominal scenario on the campaign grid, in the profile's natural mode."""
    mode = profile_spec(profile)[1]
    return Scenario(name, "", n_vehicles=n_vehicles, profile="highway" if mode == 1 else "urban", mode=mode,
                    duration_s=duration_s, rate_hz=rate_hz, uncertainty=Uncertainty(std=noise_std), seed=seed,
                    impairments=impairments)


def random_window(rng: np.random.Generator, name: str, duration_s: float) -> LeaderProfile:
    """A window of a built-in drive at a random offset (0.1 s steps)."""
    max_off = _source_drive(profile_spec(name)[0]).duration_s - duration_s - 1.0
    offset = round(float(rng.uniform(0.0, max_off)), 1)
    return profile_window(name, offset, duration_s)


def nominal_runs(setup: CalibrationSetup, rng: np.random.Generator) -> tuple[list[Scenario], list[LeaderProfile]]:
    """The nominal runs of a calibration.

    Args:
        setup: the setup (validated).
        rng: the campaign generator; draws, per run, a seed, a profile offset and whether
            and when the infrastructure switches mode.

    Returns:
        ``(scenarios, profiles)``, each (runs,).
    """
    scenarios, profiles = [], []
    for r in range(setup.runs):
        prof = setup.profiles[r % len(setup.profiles)]
        sc = base_scenario(f"nominal-{r}", prof, setup.duration_s, setup.rate_hz, setup.noise_std,
                           setup.n_vehicles, int(rng.integers(0, 2**31 - 1)), setup.impairments)
        profiles.append(random_window(rng, prof, setup.duration_s))
        if rng.uniform() < setup.switch_fraction:
            at = round(float(rng.uniform(0.2, 0.8)) * setup.duration_s, 2)
            sc = replace(sc, mode_schedule=((at, 3 - sc.mode),))
        scenarios.append(sc)
    return scenarios, profiles


def random_vehicles(rng: np.random.Generator, n: int) -> tuple[int, ...]:
    """One follower (half the time) or a contiguous block of 2-4 followers."""
    if rng.uniform() < 0.5:
        return (int(rng.integers(1, n + 1)),)
    size = int(rng.integers(2, 5))
    first = int(rng.integers(1, n - size + 2))
    return tuple(range(first, first + size))


def random_v2v_attack(rng: np.random.Generator, vehicles: tuple[int, ...], start: float, end: float | None) -> Attack:
    """A V2V attack of a random kind: FDI value uniform in [-2.5, 2.5] m/s^2, FDI offset
    log-uniform in [0.01, 1.5] m/s^2 with a random sign, replay window uniform in
    [1, min(10, start)] s."""
    kind = str(rng.choice(["dos", "dos-cut", "fdi", "fdi-offset", "replay"]))
    if kind == "fdi":
        return Attack("v2v", kind, vehicles, start, end, value=round(float(rng.uniform(-2.5, 2.5)), 3))
    if kind == "fdi-offset":
        # Log-uniform magnitude: many low-impact attacks, as in the paper's campaign.
        value = float(rng.choice([-1.0, 1.0])) * float(np.exp(rng.uniform(np.log(0.01), np.log(1.5))))
        return Attack("v2v", kind, vehicles, start, end, value=round(value, 3))
    if kind == "replay":
        window = round(float(rng.uniform(1.0, min(10.0, start))), 1)
        return Attack("v2v", kind, vehicles, start, end, window_s=window)
    return Attack("v2v", kind, vehicles, start, end)



def v2v_runs(setup: CalibrationSetup, rng: np.random.Generator) -> tuple[list[Scenario], list[LeaderProfile]]:
    """V2V-only attacked runs: the nominal recipe plus one V2V attack of a random kind on one
    follower or a block of 2-4, from a start uniform in [0.15, 0.6] of the duration (30 %
    ending after 2-30 % of it).

    Returns:
        ``(scenarios, profiles)``, each (runs,).
    """
    scenarios, profiles = nominal_runs(setup, rng)
    D = setup.duration_s
    out = []
    for sc in scenarios:
        start = round(float(rng.uniform(0.15, 0.6)) * D, 2)
        end = round(start + float(rng.uniform(0.02, 0.3)) * D, 2) if rng.uniform() < 0.3 else None
        atk = random_v2v_attack(rng, random_vehicles(rng, setup.n_vehicles - 1), start, end)
        out.append(replace(sc, name=sc.name.replace("nominal", "v2v"), attacks=(atk,)))
    return out, profiles
