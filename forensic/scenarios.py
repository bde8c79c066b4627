"""Attack scenarios: the paper's case studies built in, custom ones from TOML.

A scenario is a platoon (size, model), a leader profile, the infrastructure's mode
schedule, the uncertainty, and a list of attacks.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from forensic.attacks import Attack, parse_attack
from forensic.config_values import (
    finite,
    integer,
    model_table,
    no_unknown,
    required,
    string,
    table,
    table_list,
)
from forensic.errors import ConfigError, UsageError
from forensic.impairments import Impairments, from_table
from forensic.model import PlatoonModel

#: Bounds of a simulation (a day at most, 1 kHz at most, 2 million samples per vehicle).
MAX_DURATION_S = 86400.0
MAX_RATE_HZ = 1000.0
MAX_STEPS = 2e6


@dataclass(frozen=True)
class Uncertainty:
    """The paper's uncertainty ``w_i ~ N(0,1)[1,1]``, at most +-5 % of velocity.

    Our reading (PAPER_NOTES item 5, documented in docs/trace-format.md): a Gaussian
    disturbance with standard deviation ``std`` enters the speed and acceleration channels
    of each follower's dynamics (the "[1,1]"), each draw clipped to +-``cap_fraction`` of
    the vehicle's current speed, and held for ``hold_s`` seconds so that the disturbance
    does not depend on the simulation step.

    Attributes:
        std: standard deviation (m/s^2 on the speed channel, m/s^3 on the acceleration one).
        cap_fraction: clip at this fraction of the current speed (0.05 = 5 %).
        hold_s: correlation time of the disturbance in s.
        measurement_std_mps: optional GNSS speed noise in the recorded trace (m/s).
    """

    std: float = 0.1
    cap_fraction: float = 0.05
    hold_s: float = 0.1
    measurement_std_mps: float = 0.0

    def to_json(self) -> dict[str, float]:
        return {
            "std": self.std,
            "cap_fraction": self.cap_fraction,
            "hold_s": self.hold_s,
            "measurement_std_mps": self.measurement_std_mps,
        }


@dataclass(frozen=True)
class Scenario:
    """A platoon drive with its attacks.

    Attributes:
        name: short name.
        description: one line.
        n_vehicles: platoon size including the leader.
        profile: built-in leader profile name (``highway``, ``urban``).
        mode: the infrastructure's initial mode index.
        mode_schedule: later mode switches as ``(time s, mode index)``.
        duration_s: simulated time in s.
        rate_hz: sample rate of the trace in Hz.
        attacks: the attacks.
        uncertainty: the process uncertainty.
        model: the platoon model (mode table, Sigma, standstill distance).
        seed: default random seed.
        paper_claim: the paper's result for this scenario (for docs and reports).
        impairments: what a real recording adds (sensor noise, bias, disturbance, V2X
            loss and latency, stamp jitter); clean by default.
    """

    name: str
    description: str
    n_vehicles: int = 12
    profile: str = "highway"
    mode: int = 1
    mode_schedule: tuple[tuple[float, int], ...] = ()
    duration_s: float = 60.0
    rate_hz: float = 10.0
    attacks: tuple[Attack, ...] = ()
    uncertainty: Uncertainty = field(default_factory=Uncertainty)
    model: PlatoonModel = field(default_factory=PlatoonModel)
    seed: int = 0
    paper_claim: str = ""
    impairments: Impairments = field(default_factory=Impairments)

    def with_options(self, duration_s: float | None = None, seed: int | None = None,
                     rate_hz: float | None = None, impairments: Impairments | None = None) -> Scenario:
        """A copy with some options overridden.

        Raises:
            ConfigError: a non-positive duration or rate.
        """
        if duration_s is not None and not 0 < duration_s <= MAX_DURATION_S:
            raise UsageError(f"duration_s must be > 0 and at most {MAX_DURATION_S:g} s, got {duration_s}",
                             setting="duration_s")
        if rate_hz is not None and not 0 < rate_hz <= MAX_RATE_HZ:
            raise UsageError(f"rate_hz must be > 0 and at most {MAX_RATE_HZ:g} Hz, got {rate_hz}", setting="rate_hz")
        if seed is not None and seed < 0:
            raise UsageError(f"seed must be >= 0, got {seed}", setting="seed")
        steps = (self.duration_s if duration_s is None else duration_s) * (self.rate_hz if rate_hz is None else rate_hz)
        if steps > MAX_STEPS:
            raise UsageError(f"duration_s x rate_hz gives {steps:.3g} samples per vehicle; at most {MAX_STEPS:g}",
                             setting="duration_s x rate_hz")
        if impairments is not None:
            impairments.validate()
        return replace(
            self,
            duration_s=self.duration_s if duration_s is None else float(duration_s),
            seed=self.seed if seed is None else int(seed),
            rate_hz=self.rate_hz if rate_hz is None else float(rate_hz),
            impairments=self.impairments if impairments is None else impairments,
        )

    def to_json(self) -> dict[str, Any]:
        """The scenario; ``impairments`` only when some are active (clean scenarios keep
        the document they always had)."""
        out = self._base_json()
        if not self.impairments.is_clean:
            out["impairments"] = self.impairments.to_json()
        return out

    def _base_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "n_vehicles": self.n_vehicles,
            "profile": self.profile,
            "mode": self.mode,
            "mode_schedule": [list(m) for m in self.mode_schedule],
            "duration_s": self.duration_s,
            "rate_hz": self.rate_hz,
            "attacks": [a.to_json() for a in self.attacks],
            "uncertainty": self.uncertainty.to_json(),
            "seed": self.seed,
            "paper_claim": self.paper_claim,
        }


def _builtin() -> dict[str, Scenario]:
    hw, ur = 1, 2
    return {
        s.name: s
        for s in (
            Scenario(
                "nominal-highway", "No attack; highway mode, synthetic highway leader.",
                profile="highway", mode=hw, duration_s=300.0,
                paper_claim="no flag",
            ),
            Scenario(
                "nominal-urban", "No attack; urban mode, synthetic UDDS-length urban leader.",
                profile="urban", mode=ur, duration_s=1369.0,
                paper_claim="no flag",
            ),
            Scenario(
                "paper-v2v-replay",
                "Vehicle 3's V2V link from 2: u_2 recorded over 18-25 s, replayed in a loop from 25 s.",
                profile="highway", mode=hw, duration_s=60.0,
                attacks=(Attack("v2v", "replay", (3,), 25.0, window_s=7.0),),
                paper_claim="r_c,3 > J_DS within 5 s; psi_3 never crosses J_IS",
            ),
            Scenario(
                "paper-v2i-fdi",
                "Vehicle 8 receives the urban mode (gains and headway) from 20 s on a highway.",
                profile="highway", mode=hw, duration_s=60.0,
                attacks=(Attack("v2i", "fdi", (8,), 20.0, mode=ur),),
                paper_claim="r_c,8 > J_DS within 2 s; psi_8 > J_IS within 2 s of activation",
            ),
            Scenario(
                "paper-v2x-mixed",
                "DDoS on the V2V links of vehicles 5-7 and V2I FDI (highway mode) on 6, at 25 s, urban.",
                profile="urban", mode=ur, duration_s=60.0,
                attacks=(
                    Attack("v2v", "dos", (5, 6, 7), 25.0),
                    Attack("v2i", "fdi", (6,), 25.0, mode=hw),
                ),
                paper_claim="detection within 4 s; only psi_6 crosses J_IS, within 2 s of activation",
            ),
        )
    }


BUILTIN_SCENARIOS: dict[str, Scenario] = _builtin()


def get_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a custom one from a ``.toml`` file.

    Raises:
        ConfigError: unknown name, or an invalid TOML file (naming the field).
    """
    if name_or_path in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[name_or_path]
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.is_file():
        return load_scenario_toml(path)
    raise ConfigError(
        f"unknown scenario {name_or_path!r}; built-in: {', '.join(BUILTIN_SCENARIOS)} "
        "(or a path to a .toml scenario file)"
    )


def load_scenario_toml(path: Path) -> Scenario:
    """Read and validate a custom scenario.

    Raises:
        ConfigError: naming the file and the field.
    """
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scenario file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    try:
        return scenario_from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


#: Fields of a scenario file, of its ``[uncertainty]`` table and of a ``[[mode_schedule]]`` entry.
SCENARIO_FIELDS = ("name", "description", "vehicles", "profile", "mode", "mode_schedule", "duration_s", "rate_hz",
                   "attacks", "uncertainty", "model", "seed", "impairments")
UNCERTAINTY_FIELDS = ("std", "cap_fraction", "hold_s", "measurement_std_mps")
SCHEDULE_FIELDS = ("at_s", "mode")


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """Validate a scenario mapping (the TOML schema of docs/trace-format.md) with the shared
    toolkit (:mod:`forensic.config_values`).

    Raises:
        ConfigError: naming the field.
    """
    no_unknown(data, SCENARIO_FIELDS, "")
    model = model_table(data["model"]) if "model" in data else PlatoonModel()

    def mode_lookup(value: Any) -> int:
        return model.mode_by_name(str(value)).index

    name = string(data.get("name", "custom"), "name")
    n = integer(data.get("vehicles", 12), "vehicles", 2, 200, "(leader included)")
    profile = data.get("profile", "highway")
    if profile not in ("highway", "urban"):
        raise ConfigError(f"profile: expected 'highway' or 'urban' (or a trace's leader drive instead), got {profile!r}")
    try:
        mode = mode_lookup(data.get("mode", "highway" if profile == "highway" else "urban"))
    except ConfigError as err:
        raise ConfigError(f"mode: {err}") from None
    schedule = []
    for k, item in enumerate(table_list(data.get("mode_schedule", []), "mode_schedule",
                                        "a list of tables {at_s, mode}")):
        where = f"mode_schedule[{k}]"
        required(item, SCHEDULE_FIELDS, where)
        no_unknown(item, SCHEDULE_FIELDS, where)
        at = finite(item["at_s"], f"{where}.at_s", lo=0.0)
        try:
            schedule.append((at, mode_lookup(item["mode"])))
        except ConfigError as err:
            raise ConfigError(f"{where}.mode: {err}") from None
    duration = finite(data.get("duration_s", 60.0), "duration_s", lo=0.0, strict_lo=True)
    rate = finite(data.get("rate_hz", 10.0), "rate_hz", lo=0.0, strict_lo=True)
    seed = integer(data.get("seed", 0), "seed", lo=0)
    attacks = tuple(
        parse_attack(a, f"attacks[{k}]", n, mode_lookup)
        for k, a in enumerate(table_list(data.get("attacks", []), "attacks", "a list of tables ([[attacks]])"))
    )
    uncertainty = _parse_uncertainty(data.get("uncertainty", {}))
    impairments = from_table(data.get("impairments", {}), "impairments")
    return Scenario(
        name=name, description=str(data.get("description", "")), n_vehicles=n,
        profile=profile, mode=mode, mode_schedule=tuple(sorted(schedule)), duration_s=duration,
        rate_hz=rate, attacks=attacks, uncertainty=uncertainty, model=model, seed=seed,
        impairments=impairments,
    )


def _parse_uncertainty(data: Any) -> Uncertainty:
    """The ``[uncertainty]`` table: finite numbers >= 0, ``hold_s`` > 0."""
    data = table(data, "uncertainty")
    no_unknown(data, UNCERTAINTY_FIELDS, "uncertainty")
    values = {key: finite(data[key], f"uncertainty.{key}", lo=0.0, strict_lo=key == "hold_s")
              for key in UNCERTAINTY_FIELDS if key in data}
    return Uncertainty(**values)
