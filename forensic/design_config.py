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

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from forensic.config_values import finite, model_table, no_unknown, read_toml, table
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
        finite(self.mu, "design.mu", lo=0.0, hi=1.0)
        finite(self.decay_rate_per_s, "design.decay_rate_per_s", lo=0.0)
        finite(self.trace_bound, "design.trace_bound", lo=0.0, strict_lo=True)
        finite(self.lyapunov_min_eig, "design.lyapunov_min_eig", lo=0.0, strict_lo=True)
        if 4 * self.lyapunov_min_eig > self.trace_bound:
            raise ConfigError(
                f"design.lyapunov_min_eig: 4 x {self.lyapunov_min_eig!r} exceeds design.trace_bound "
                f"{self.trace_bound!r}: no P can satisfy both"
            )
        finite(self.gain_bound, "design.gain_bound", lo=0.0, strict_lo=True)
        finite(self.sensitivity_band_rad_s, "design.sensitivity_band_rad_s", lo=0.0, strict_lo=True)
        finite(self.lmi_margin, "design.lmi_margin", lo=0.0, strict_lo=True)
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
        mode_settings: LMI options of single modes (``[design.modes.N]``: the common
            options with some replaced), e.g. a mode whose laws need a larger gain bound.
        n_followers: how many followers the gains are for (None: not known). When every one
            of them has its own law (``model.followers``), the platoon's own law, which no
            follower runs, is not certified (``forensic identify``'s model files say how many
            followers their logs hold).
    """

    model: PlatoonModel = field(default_factory=PlatoonModel)
    C: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_C))
    settings: DesignSettings = field(default_factory=DesignSettings)
    n_followers: int | None = None
    mode_settings: dict[int, DesignSettings] = field(default_factory=dict)

    def settings_for(self, index: int) -> DesignSettings:
        """The LMI options of mode ``index``: its own (``[design.modes.N]``), else the
        common ones."""
        return self.mode_settings.get(int(index), self.settings)

    def __post_init__(self) -> None:
        C = np.asarray(self.C, dtype=float)
        if C.ndim != 2 or C.shape[1] != 4 or C.shape[0] < 1:
            raise ConfigError(f"observer.C: expected a q x 4 matrix, got shape {C.shape}")
        if not np.all(np.isfinite(C)):
            raise ConfigError("observer.C: entries must be finite numbers")
        if np.linalg.matrix_rank(C) < C.shape[0]:
            raise ConfigError("observer.C: rows must be linearly independent")
        object.__setattr__(self, "C", C)
        if self.n_followers is not None and (isinstance(self.n_followers, bool) or self.n_followers < 1):
            raise ConfigError(f"n_followers: expected an integer >= 1, got {self.n_followers!r}")

    def with_mu(self, mu: float | None) -> DesignConfig:
        """A copy with ``settings.mu`` replaced (``None``: unchanged).

        Raises:
            ConfigError: ``mu`` is outside [0, 1].
        """
        if mu is None:
            return self
        s = self.settings.to_json()
        s["mu"] = mu
        return DesignConfig(self.model, self.C, DesignSettings(**s), self.n_followers, self.mode_settings)

    def to_json(self) -> dict[str, Any]:
        out = {"model": self.model.to_json(), "C": self.C.tolist(), "design": self.settings.to_json()}
        if self.mode_settings:
            out["mode_settings"] = {str(k): v.to_json() for k, v in sorted(self.mode_settings.items())}
        return out


def load_design_config(path: str | Path | None) -> DesignConfig:
    """Read a design TOML file; ``None`` gives the paper's defaults.

    Raises:
        ConfigError: unreadable file, bad TOML, or an invalid field (named in the message).
    """
    if path is None:
        return DesignConfig()
    p = Path(path)
    data = read_toml(p, "config")
    try:
        return design_config_from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"config {p}: {err}") from None


def design_config_from_dict(data: dict[str, Any]) -> DesignConfig:
    """Build a :class:`DesignConfig` from parsed TOML (tables ``model``, ``observer``, ``design``).

    Raises:
        ConfigError: an unknown table or field, or an invalid value (named in the message).
    """
    no_unknown(data, {"model", "observer", "design"}, "")
    model = model_table(data.get("model", {}))
    observer = table(data.get("observer", {}), "observer")
    no_unknown(observer, {"C"}, "observer")
    C = _parse_matrix(observer["C"], "observer.C") if "C" in observer else np.array(DEFAULT_C)
    design = dict(table(data.get("design", {}), "design"))
    per_mode = table(design.pop("modes", {}), "design.modes")
    values = _settings_values(design, "design")
    settings = DesignSettings(**values)
    mode_settings = {}
    for key, sub in per_mode.items():
        where = f"design.modes.{key}"
        if not str(key).isdigit() or int(key) not in model.modes:
            raise ConfigError(f"{where}: not a mode of the model ({sorted(model.modes)})")
        mode_settings[int(key)] = DesignSettings(**{**values, **_settings_values(table(sub, where), where)})
    return DesignConfig(model=model, C=C, settings=settings, mode_settings=mode_settings)


def _settings_values(design: dict[str, Any], where: str) -> dict[str, Any]:
    no_unknown(design, set(DesignSettings().to_json()), where)
    for key, value in design.items():
        if key == "solver":
            if not isinstance(value, str):
                raise ConfigError(f"{where}.solver: expected a string, got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}.{key}: expected a number, got {value!r}")
    return {k: (v if k == "solver" else float(v)) for k, v in design.items()}


def _parse_matrix(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise ConfigError(f"{where}: expected a q x 4 matrix (a list of rows)")
    for i, row in enumerate(value):
        if len(row) != 4:
            raise ConfigError(f"{where}: row {i} has {len(row)} entries, expected 4")
        for j, x in enumerate(row):
            finite(x, f"{where}[{i}][{j}]")
    return np.array(value, dtype=float)
