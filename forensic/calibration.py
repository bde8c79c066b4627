"""Thresholds from data: Monte Carlo nominal runs -> J_DS, J_IS (paper Section "V2X attack
decision", PAPER_NOTES item 7), with confidence intervals, and the thresholds file.

Method (docs/design-and-calibration.md, "Calibration and evaluation"):

1. Seeded nominal runs (no attack, the uncertainty of the scenarios), alternating the leader
   profiles, each a window of the built-in drive at a random offset, a third of them with
   an infrastructure mode switch, all on the grid of the evaluation (duration, rate).
2. Per run and follower, the maximum over the run of ``r_c`` and of ``|psi|``. The isolator
   only runs after a V2X flag, so in a nominal run ``psi`` is what it *would* show if
   activated: the bank is run with ``J_DS`` at the smallest positive float, which activates
   every isolator at the first sample with ``r_c > 0`` (the second sample for the variants
   whose ``r_c = r^2``), i.e. from the start of the run.
3. The unit of a false alarm is the *run* by default: a nominal run of this duration raises
   a flag on some vehicle. Runs are independent, so the Clopper-Pearson interval on the
   achieved false-alarm probability is exact. ``unit="vehicle"`` uses every (run, follower)
   maximum, the paper's per-residual ``P(r_c,i > J_DS)``; followers of one platoon are
   correlated, so that interval is optimistic.
4. ``J`` is the order statistic ``m_(N - a)`` of the N maxima with ``a = floor(pfa N)``: at
   most ``a`` of them exceed it. Its distribution-free confidence interval is the pair of
   order statistics that brackets the ``(1 - pfa)`` quantile with the stated confidence
   (binomial ranks).
5. ``J_IS`` separates V2I attacks from everything else, so its null hypothesis is "no V2I
   attack", which includes V2V attacks. An isolator starts from the detector's state at the
   V2X flag (eq. chihat2), so it inherits the detector error ``|r| > sqrt(J_DS)`` of that
   moment; isolators started at the first sample of nominal runs never see that. By
   default (``is_null="v2v"``) ``J_IS`` is therefore calibrated on nominal runs *and* as
   many V2V-only attacked runs (the evaluation's V2V attack recipe), the bank run with the
   calibrated ``J_DS``: per run the maximum of ``|psi|`` over its activated isolators.
   ``is_null="nominal"`` is the paper's recipe (nominal runs only).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from forensic import __version__, paper
from forensic.attacks import Attack
from forensic.baselines import CusumConfig, cusum_statistic
from forensic.batch import BatchSimulation, map_chunks
from forensic.errors import ConfigError, UsageError
from forensic.impairments import CLEAN, Impairments
from forensic.observer import BankConfig, BankOutputs
from forensic.profiles import BUILTIN_PROFILES, LeaderProfile
from forensic.provenance import sha256_file
from forensic.scenarios import Scenario, Uncertainty

THRESHOLDS_FORMAT = "forensic.thresholds/1"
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
            raise UsageError(f"--runs must be >= 1, got {self.runs}")
        if not self.profiles:
            raise UsageError("--profiles: at least one profile")
        for p in self.profiles:
            name, mode = profile_spec(p)
            if name not in BUILTIN_PROFILES and not Path(name).is_file():
                # a path that is not there is a missing input (exit 3); any other name a usage error
                kind = ConfigError if name.endswith(".parquet") or "/" in name else UsageError
                raise kind(f"--profiles: unknown profile {p!r}; built-in: {', '.join(sorted(BUILTIN_PROFILES))}, "
                           "or a trace file TRACE.parquet[:MODE] (its vehicle 0 is the leader)")
            drive = _source_drive(name).duration_s
            if not 0 < self.duration_s <= drive / 2:
                raise UsageError(f"--duration must be in (0, {drive / 2:g}] s (half the drive {p!r}), got {self.duration_s}")
        if not 0 < self.rate_hz <= 1000:
            raise UsageError(f"--rate must be in (0, 1000] Hz, got {self.rate_hz}")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise UsageError(f"--noise-std must be a finite number >= 0, got {self.noise_std}")
        if not 0 < self.pfa < 1:
            raise UsageError(f"--pfa must be in (0, 1), got {self.pfa}")
        if self.unit not in UNITS:
            raise UsageError(f"--unit must be one of {', '.join(UNITS)}, got {self.unit!r}")
        if not 0 < self.confidence < 1:
            raise ConfigError(f"confidence must be in (0, 1), got {self.confidence}")
        if not 0 <= self.switch_fraction <= 1:
            raise ConfigError(f"switch_fraction must be in [0, 1], got {self.switch_fraction}")
        if not 2 <= self.n_vehicles <= 200:
            raise ConfigError(f"n_vehicles must be in 2..200, got {self.n_vehicles}")
        if self.is_null not in IS_NULLS:
            raise UsageError(f"--is-null must be one of {', '.join(IS_NULLS)}, got {self.is_null!r}")
        if self.is_null == "v2v" and (self.n_vehicles < 5 or self.duration_s < 10):
            raise UsageError("--is-null v2v needs >= 5 vehicles and runs of >= 10 s (V2V attack runs)")
        self.impairments.validate("--impairments")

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


def _activated_psi(sim: BatchSimulation, outputs: dict[str, BankOutputs]) -> dict[str, np.ndarray]:
    """Per run and follower: max ``|psi|`` over the activated samples (0: never activated)."""
    out = next(iter(outputs.values()))
    return {"psi": np.nan_to_num(np.abs(out.psi_m), nan=0.0).max(axis=1), "activation_k": out.detected_k}


def _nominal_maxima(sim: BatchSimulation, outputs: dict[str, BankOutputs], cusum_drift_m: float,
                    cusum_source: str) -> dict[str, np.ndarray]:
    """Per run and follower maxima of one chunk: each (C, n)."""
    out = next(iter(outputs.values()))
    g = cusum_statistic(outputs[cusum_source].r_m, sim.inputs.t_s, cusum_drift_m)
    with np.errstate(all="ignore"):
        return {
            "r_c": np.nanmax(np.nan_to_num(out.r_c, nan=0.0), axis=1),
            "psi": np.nanmax(np.nan_to_num(np.abs(out.psi_m), nan=0.0), axis=1),
            "cusum": np.nanmax(np.nan_to_num(g, nan=0.0), axis=1),
            "activation_k": out.detected_k,
        }


# ----------------------------------------------------------------------------- statistics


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


# ----------------------------------------------------------------------------- calibrate


def calibrate(setup: CalibrationSetup, config: BankConfig, cusum: CusumConfig | None = None,
              gains_source: str | None = None, model_source: str | None = None) -> dict[str, Any]:
    """Run the nominal Monte Carlo and derive the thresholds.

    Args:
        setup: runs, grid, target.
        config: the bank configuration (variant, C, gains, model); its thresholds are ignored.
        cusum: CUSUM baseline parameters (its ``h`` is calibrated too); default
            :class:`CusumConfig`.
        gains_source: where the gains came from (recorded in the document).
        model_source: the platoon model file the runs simulate (``config.model``), hashed
            into the document's inputs.

    Returns:
        The thresholds document (``forensic.thresholds/1``), deterministic for a setup.

    Raises:
        ConfigError, ModelError: an invalid setup or configuration.
    """
    setup.validate()
    cusum = cusum or CusumConfig(source_variant=config.variant)
    maxima = nominal_maxima(setup, config, cusum)
    if setup.is_null == "v2v":
        j_ds = max(threshold_for(unit_maxima(maxima["r_c"], setup.unit), setup.pfa), float(np.nextafter(0.0, 1.0)))
        maxima["psi_v2v"] = v2v_psi_maxima(setup, config, j_ds)
    doc = thresholds_document(setup, config, cusum, maxima, gains_source)
    if model_source is not None and Path(model_source).is_file():
        path = Path(model_source)
        doc["inputs"].append({"path": str(path), "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
                              "role": "model"})
    return doc


def v2v_psi_maxima(setup: CalibrationSetup, config: BankConfig, J_DS: float) -> np.ndarray:
    """Max ``|psi|`` of the activated isolators of V2V-only attacked runs (:func:`v2v_runs`).

    The campaign generator is seeded with ``seed + 1`` (the nominal runs use ``seed``).

    Args:
        setup: runs, grid.
        config: the bank configuration.
        J_DS: the detection threshold that activates the isolators, m^2.

    Returns:
        (runs, n) maxima in m (0 where an isolator never started).
    """
    scenarios, profiles = v2v_runs(setup, np.random.default_rng(setup.seed + 1))
    scenarios = [replace(sc, model=config.model) for sc in scenarios]  # the platoon the bank models
    cfg = replace(config, J_DS=J_DS, J_IS=float(np.finfo(float).max))
    parts = map_chunks(scenarios, profiles, {config.variant: cfg}, _activated_psi, setup.chunk_runs, setup.workers)
    return np.concatenate([p["psi"] for p in parts])


def nominal_maxima(setup: CalibrationSetup, config: BankConfig, cusum: CusumConfig | None = None
                   ) -> dict[str, np.ndarray]:
    """Simulate the nominal runs of a setup and keep the per-run, per-follower maxima.

    Args:
        setup: runs, grid (validated here).
        config: the bank configuration; its thresholds are ignored.
        cusum: the CUSUM baseline whose statistic is also maximised.

    Returns:
        ``{"r_c": m^2, "psi": m, "cusum": m s}`` maxima, each (runs, n), and
        ``"activation_k"`` (runs, n), the sample where each isolator started (-1: never).

    Raises:
        ConfigError, ModelError: an invalid setup or configuration.
    """
    setup.validate()
    cusum = cusum or CusumConfig(source_variant=config.variant)
    cusum.validate()
    rng = np.random.default_rng(setup.seed)
    scenarios, profiles = nominal_runs(setup, rng)
    scenarios = [replace(sc, model=config.model) for sc in scenarios]  # the platoon the bank models
    # J_DS at the smallest positive float: every isolator starts at the first r_c > 0.
    cfg_open = replace(config, J_DS=float(np.nextafter(0.0, 1.0)), J_IS=float(np.finfo(float).max))
    configs = {config.variant: cfg_open}
    if cusum.source_variant != config.variant:
        configs[cusum.source_variant] = replace(cfg_open, variant=cusum.source_variant)
    reducer = functools.partial(_nominal_maxima, cusum_drift_m=cusum.drift_m, cusum_source=cusum.source_variant)
    parts = map_chunks(scenarios, profiles, configs, reducer, setup.chunk_runs, setup.workers)
    return {key: np.concatenate([p[key] for p in parts]) for key in ("r_c", "psi", "cusum", "activation_k")}


def thresholds_document(setup: CalibrationSetup, config: BankConfig, cusum: CusumConfig,
                        maxima: dict[str, np.ndarray], gains_source: str | None) -> dict[str, Any]:
    """The thresholds document from per-run, per-follower maxima (each (runs, n))."""
    q = 1.0 - setup.pfa
    result: dict[str, Any] = {}
    units = {key: unit_maxima(maxima[key], setup.unit) for key in ("r_c", "psi", "cusum")}
    if "psi_v2v" in maxima:
        # No V2I attack: nominal runs (isolators from the start) and V2V-only attacked runs.
        units["psi_null"] = np.concatenate([units["psi"], unit_maxima(maxima["psi_v2v"], setup.unit)])
    else:
        units["psi_null"] = units["psi"]
    for name, key in (("J_DS", "r_c"), ("J_IS", "psi_null"), ("cusum_h_m_s", "cusum")):
        u = units[key]
        # A residual that never leaves 0 in nominal runs (a CUSUM whose drift is above every
        # nominal |r|) gives 0: keep the smallest positive threshold, "any excursion flags".
        j = max(threshold_for(u, setup.pfa), float(np.nextafter(0.0, 1.0)))
        lo, hi = quantile_ci(u, q, setup.confidence)
        result[name] = {
            "value": j,
            "threshold_ci": [lo, hi],
            "achieved": exceedance(u, j, setup.confidence),
            "maxima_quantiles": {f"{p:g}": float(np.quantile(u, p)) for p in (0.5, 0.9, 0.99, 1.0)},
        }
    paper_rows = {
        "J_DS": exceedance(unit_maxima(maxima["r_c"], setup.unit), paper.J_DS, setup.confidence),
        "J_IS": exceedance(units["psi_null"], paper.J_IS, setup.confidence),
        "cusum_default_h_m_s": exceedance(unit_maxima(maxima["cusum"], setup.unit), CusumConfig().h_m_s,
                                          setup.confidence),
    }
    act = maxima["activation_k"]
    started = act[act >= 0]
    inputs = []
    for entry in setup.profiles:
        name = profile_spec(entry)[0]
        if name not in BUILTIN_PROFILES:
            path = Path(name)
            inputs.append({"path": str(path), "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
                           "role": "leader profile"})
    if gains_source is not None and Path(gains_source).is_file():
        path = Path(gains_source)
        inputs.append({"path": str(path), "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
                       "role": "gains"})
    return {
        "format": THRESHOLDS_FORMAT,
        "tool_version": __version__,
        "inputs": inputs,
        "J_DS": result["J_DS"]["value"],
        "J_IS": result["J_IS"]["value"],
        "pfa_target": setup.pfa,
        "unit": setup.unit,
        "runs": setup.runs,
        "ci": {
            "confidence": setup.confidence,
            "method": {"pfa": "Clopper-Pearson (exact binomial)",
                       "threshold": "order statistics bracketing the (1 - pfa) quantile (binomial ranks)"},
            "J_DS": {k: v for k, v in result["J_DS"].items() if k != "value"},
            "J_IS": {**{k: v for k, v in result["J_IS"].items() if k != "value"},
                     "null": "nominal runs and V2V-only attacked runs" if setup.is_null == "v2v"
                     else "nominal runs"},
        },
        "baselines": {"cusum": {**replace(cusum, h_m_s=result["cusum_h_m_s"]["value"]).to_json(),
                                "ci": {k: v for k, v in result["cusum_h_m_s"].items() if k != "value"}}},
        "paper_thresholds": {"J_DS": paper.J_DS, "J_IS": paper.J_IS, "false_alarms": paper_rows},
        "isolator_activation": {
            "rule": "J_DS = smallest positive float: isolator i starts at the first sample with r_c,i > 0",
            "activated_fraction": float(started.size / act.size) if act.size else 0.0,
            "median_activation_s": float(np.median(started) / setup.rate_hz) if started.size else None,
        },
        "config": {"setup": setup.to_json(), "bank": _bank_json(config), "gains_source": gains_source},
    }


def _bank_json(config: BankConfig) -> dict[str, Any]:
    d = config.to_json()
    d.pop("thresholds", None)
    return d


# ----------------------------------------------------------------------------- the file


def _positive(doc: dict[str, Any], name: str, where: str) -> float:
    if name not in doc:
        raise ConfigError(f"{where}: field {name!r}: required")
    v = doc[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{where}: field {name!r}: expected a finite number > 0, got {v!r}")
    return float(v)


def load_thresholds(path: str | Path) -> dict[str, float]:
    """Read a thresholds file written by ``forensic calibrate``.

    Args:
        path: the JSON file.

    Returns:
        ``{"J_DS": float (m^2), "J_IS": float (m)}``.

    Raises:
        ConfigError: unreadable file, not JSON, wrong format, or a bad field (named).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such thresholds file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: cannot read the thresholds file ({err})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{p}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{p}: expected a JSON object, got {type(doc).__name__}")
    fmt = doc.get("format")
    if fmt != THRESHOLDS_FORMAT:
        raise ConfigError(f"{p}: field 'format': expected {THRESHOLDS_FORMAT!r}, got {fmt!r}")
    return {"J_DS": _positive(doc, "J_DS", str(p)), "J_IS": _positive(doc, "J_IS", str(p))}


def load_cusum(path: str | Path) -> CusumConfig | None:
    """The calibrated CUSUM baseline of a thresholds file, if it has one.

    Raises:
        ConfigError: as :func:`load_thresholds`, or a bad ``baselines.cusum`` field.
    """
    load_thresholds(path)
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    raw = (doc.get("baselines") or {}).get("cusum")
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: field 'baselines.cusum': expected an object")
    where = f"{path}: baselines.cusum"
    cfg = CusumConfig(_positive(raw, "drift_m", where), _positive(raw, "h_m_s", where),
                      str(raw.get("source_variant", CusumConfig().source_variant)))
    cfg.validate()
    return cfg
