"""One toolkit for the TOML and number fields of configuration files (design configs, attack
tables; scenario files are to move onto it), so that every field is checked alike and every
error names the field by its dotted path (``model.modes[1].gains[0]``).

Raises everywhere: :class:`~forensic.errors.ConfigError` naming the field and what was expected.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from forensic.errors import ConfigError
from forensic.model import PlatoonModel

#: Fields of a ``[[model.modes]]`` table.
MODE_FIELDS = ("index", "name", "gains", "time_headway_s")


def field(where: str, name: str) -> str:
    """The dotted path of a field: ``attacks[0]`` + ``start_s`` -> ``attacks[0].start_s``."""
    return f"{where}.{name}" if where else name


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file (``what`` names it in messages: ``config``, ``scenario``)."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{what} {p}: cannot read ({err.strerror or err})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{what} {p}: not valid TOML ({err})") from None


def table(value: Any, where: str) -> dict[str, Any]:
    """``value`` if it is a TOML table."""
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a table")
    return value


def no_unknown(data: dict[str, Any], known: set[str] | tuple[str, ...], where: str) -> None:
    """Refuse a field that is not in ``known`` (the first, sorted, is named)."""
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{field(where, unknown[0])}: unknown field (known: {sorted(known)})")


def finite(value: Any, where: str, lo: float | None = None, hi: float | None = None,
           strict_lo: bool = False) -> float:
    """A finite number (not a bool) within ``[lo, hi]`` (``lo`` exclusive with ``strict_lo``)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    if lo is not None and ((value <= lo) if strict_lo else (value < lo)):
        raise ConfigError(f"{where}: expected a number {'>' if strict_lo else '>='} {lo:g}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where}: expected a number <= {hi:g}, got {value!r}")
    return float(value)


def number_field(data: dict[str, Any], name: str, where: str, required: bool) -> float | None:
    """The finite number ``data[name]``; None when absent and not ``required``."""
    value = data.get(name)
    if value is None:
        if required:
            raise ConfigError(f"{field(where, name)}: required")
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{field(where, name)}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{field(where, name)}: must be finite")
    return float(value)


def model_table(data: Any, where: str = "model") -> PlatoonModel:
    """A ``[model]`` table (``modes``, ``engine_time_constant_s``, ``standstill_m``,
    ``vehicle_length_m``) over the paper's defaults."""
    data = table(data, where)
    known = {"modes", "engine_time_constant_s", "standstill_m", "vehicle_length_m"}
    no_unknown(data, known, where)
    for key in sorted(known - {"modes"}):
        if key in data:
            finite(data[key], field(where, key))
    if "modes" in data:
        if not isinstance(data["modes"], list) or not data["modes"]:
            raise ConfigError(f"{where}.modes: expected a non-empty list of [[{where}.modes]] tables")
        for k, m in enumerate(data["modes"]):
            at = f"{where}.modes[{k}]"
            m = table(m, at)
            no_unknown(m, MODE_FIELDS, at)
            for key in MODE_FIELDS:
                if key not in m:
                    raise ConfigError(f"{at}.{key}: required")
            if isinstance(m["index"], bool) or not isinstance(m["index"], int):
                raise ConfigError(f"{at}.index: expected an integer, got {m['index']!r}")
            if not isinstance(m["name"], str) or not m["name"]:
                raise ConfigError(f"{at}.name: expected a non-empty string, got {m['name']!r}")
            if not isinstance(m["gains"], list) or len(m["gains"]) != 3:
                raise ConfigError(f"{at}.gains: expected a list [kp, kd, kdd], got {m['gains']!r}")
            for j, g in enumerate(m["gains"]):
                finite(g, f"{at}.gains[{j}]")
            finite(m["time_headway_s"], f"{at}.time_headway_s")
    try:
        return PlatoonModel.from_json({**PlatoonModel().to_json(), **data})
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
