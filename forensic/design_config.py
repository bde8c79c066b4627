"""Settings of ``forensic design``: the platoon model, the output matrix C and the LMI options.

An optional TOML file (``forensic design --config FILE``)::

    [model]                       # as in a scenario file; omitted fields keep the paper's
    engine_time_constant_s = 0.1  # Sigma, s
    [[model.modes]]
    index = 1
    name = "highway"
    gains = [0.2, 1.0, 2.0]       # k_p (1/s^2), k_d (1/s), k_dd (-)
    time_headway_s = 0.5

    [observer]
    C = [[0, 1, 0, 0], [0, 0, 1, 0]]   # q x 4, y = C [h, v, a, u]; default y = [v; a]

    [design]
    mu = 0.5                      # 0 = all weight on sensitivity, 1 = all on robustness
    decay_rate_per_s = 0.5        # lambda: every error mode decays at least like exp(-lambda t)
    trace_bound = 100.0           # trace(P) <= this (scale of the Lyapunov matrix)
    lyapunov_min_eig = 0.1        # P >= this * I (with trace_bound: cond(P) <= 1000)
    gain_bound = 20.0             # ||L||_2 <= this (1/s), certified by an LMI
    sensitivity_band_rad_s = 0.2  # varpi: attacks with content in |omega| <= varpi
    lmi_margin = 1e-6             # strict LMIs are imposed as <= -margin * I
    solver = "CLARABEL"           # or "SCS"

Every field is validated and an error names it (``design.mu: ...``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from forensic.errors import ConfigError
from forensic.model import PlatoonModel
from forensic.paper import DEFAULT_C

#: Solvers that may be named in ``design.solver``.
KNOWN_SOLVERS = ("CLARABEL", "SCS")


@dataclass(frozen=True)
class DesignSettings:
    """Options of the LMI design (see the module docstring for units)."""

    mu: float = 0.5
    decay_rate_per_s: float = 0.5
    trace_bound: float = 100.0
    lyapunov_min_eig: float = 0.1
    gain_bound: float = 20.0
    sensitivity_band_rad_s: float = 0.2
    lmi_margin: float = 1e-6
    solver: str = "CLARABEL"

    def __post_init__(self) -> None:
        _check_number("design.mu", self.mu, lo=0.0, hi=1.0)
        _check_number("design.decay_rate_per_s", self.decay_rate_per_s, lo=0.0)
        _check_number("design.trace_bound", self.trace_bound, lo=0.0, strict=True)
        _check_number("design.lyapunov_min_eig", self.lyapunov_min_eig, lo=0.0, strict=True)
        if 4 * self.lyapunov_min_eig > self.trace_bound:
            raise ConfigError(
                f"design.lyapunov_min_eig: 4 x {self.lyapunov_min_eig!r} exceeds design.trace_bound "
                f"{self.trace_bound!r}: no P can satisfy both"
            )
        _check_number("design.gain_bound", self.gain_bound, lo=0.0, strict=True)
        _check_number("design.sensitivity_band_rad_s", self.sensitivity_band_rad_s, lo=0.0, strict=True)
        _check_number("design.lmi_margin", self.lmi_margin, lo=0.0, strict=True)
        if self.lmi_margin > 1e-2:
            raise ConfigError(f"design.lmi_margin: expected a small number (<= 0.01), got {self.lmi_margin!r}")
        if self.solver not in KNOWN_SOLVERS:
            raise ConfigError(f"design.solver: expected one of {list(KNOWN_SOLVERS)}, got {self.solver!r}")

    def to_json(self) -> dict[str, Any]:
        return {
            "mu": self.mu,
            "decay_rate_per_s": self.decay_rate_per_s,
            "trace_bound": self.trace_bound,
            "lyapunov_min_eig": self.lyapunov_min_eig,
            "gain_bound": self.gain_bound,
            "sensitivity_band_rad_s": self.sensitivity_band_rad_s,
            "lmi_margin": self.lmi_margin,
            "solver": self.solver,
        }


@dataclass(frozen=True)
class DesignConfig:
    """Everything ``forensic design`` needs.

    Attributes:
        model: the platoon model (mode table, Sigma).
        C: output matrix (q, 4), ``y = C zeta`` with ``zeta = [h, v, a, u]``.
        settings: the LMI options.
    """

    model: PlatoonModel = field(default_factory=PlatoonModel)
    C: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_C))
    settings: DesignSettings = field(default_factory=DesignSettings)

    def __post_init__(self) -> None:
        C = np.asarray(self.C, dtype=float)
        if C.ndim != 2 or C.shape[1] != 4 or C.shape[0] < 1:
            raise ConfigError(f"observer.C: expected a q x 4 matrix, got shape {C.shape}")
        if not np.all(np.isfinite(C)):
            raise ConfigError("observer.C: entries must be finite numbers")
        if np.linalg.matrix_rank(C) < C.shape[0]:
            raise ConfigError("observer.C: rows must be linearly independent")
        object.__setattr__(self, "C", C)

    def with_mu(self, mu: float | None) -> DesignConfig:
        """A copy with ``settings.mu`` replaced (``None``: unchanged).

        Raises:
            ConfigError: ``mu`` is outside [0, 1].
        """
        if mu is None:
            return self
        s = self.settings.to_json()
        s["mu"] = mu
        return DesignConfig(self.model, self.C, DesignSettings(**s))

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model.to_json(), "C": self.C.tolist(), "design": self.settings.to_json()}


def load_design_config(path: str | Path | None) -> DesignConfig:
    """Read a design TOML file; ``None`` gives the paper's defaults.

    Raises:
        ConfigError: unreadable file, bad TOML, or an invalid field (named in the message).
    """
    if path is None:
        return DesignConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"config {p}: cannot read ({err.strerror or err})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"config {p}: not valid TOML ({err})") from None
    try:
        return design_config_from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"config {p}: {err}") from None


def design_config_from_dict(data: dict[str, Any]) -> DesignConfig:
    """Build a :class:`DesignConfig` from parsed TOML (tables ``model``, ``observer``, ``design``).

    Raises:
        ConfigError: an unknown table or field, or an invalid value (named in the message).
    """
    _no_unknown(data, {"model", "observer", "design"}, "")
    model = _parse_model(data.get("model", {}))
    observer = data.get("observer", {})
    if not isinstance(observer, dict):
        raise ConfigError("observer: expected a table")
    _no_unknown(observer, {"C"}, "observer.")
    C = _parse_matrix(observer["C"], "observer.C") if "C" in observer else np.array(DEFAULT_C)
    design = data.get("design", {})
    if not isinstance(design, dict):
        raise ConfigError("design: expected a table")
    known = set(DesignSettings().to_json())
    _no_unknown(design, known, "design.")
    for key, value in design.items():
        if key == "solver":
            if not isinstance(value, str):
                raise ConfigError(f"design.solver: expected a string, got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"design.{key}: expected a number, got {value!r}")
    values: dict[str, Any] = {k: (v if k == "solver" else float(v)) for k, v in design.items()}
    settings = DesignSettings(**values)
    return DesignConfig(model=model, C=C, settings=settings)


def _no_unknown(table: dict[str, Any], known: set[str], prefix: str) -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown field (known: {sorted(known)})")


def _parse_model(data: Any) -> PlatoonModel:
    if not isinstance(data, dict):
        raise ConfigError("model: expected a table")
    base = PlatoonModel().to_json()
    _no_unknown(data, set(base), "model.")
    if "modes" in data:
        if not isinstance(data["modes"], list) or not data["modes"]:
            raise ConfigError("model.modes: expected a non-empty list of [[model.modes]] tables")
        for k, m in enumerate(data["modes"]):
            for key in ("index", "name", "gains", "time_headway_s"):
                if not isinstance(m, dict) or key not in m:
                    raise ConfigError(f"model.modes[{k}].{key}: required")
    try:
        return PlatoonModel.from_json({**base, **data})
    except ConfigError as err:
        raise ConfigError(f"model: {err}") from None


def _parse_matrix(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise ConfigError(f"{where}: expected a q x 4 matrix (a list of rows)")
    for i, row in enumerate(value):
        if len(row) != 4:
            raise ConfigError(f"{where}: row {i} has {len(row)} entries, expected 4")
        for j, x in enumerate(row):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ConfigError(f"{where}[{i}][{j}]: expected a finite number, got {x!r}")
    return np.array(value, dtype=float)


def _check_number(name: str, value: Any, lo: float, hi: float | None = None, strict: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name}: expected a finite number, got {value!r}")
    if (value <= lo) if strict else (value < lo):
        raise ConfigError(f"{name}: expected a number {'>' if strict else '>='} {lo:g}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{name}: expected a number <= {hi:g}, got {value!r}")
