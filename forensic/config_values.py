"""One toolkit for the TOML and number fields of configuration files (design configs, attack
tables, scenario files), so that every field is checked alike and every error names the field
by its dotted path (``model.modes[1].gains[0]``).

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


def integer(value: Any, where: str, lo: int | None = None, hi: int | None = None, note: str = "") -> int:
    """An integer (not a bool, not a float) within ``[lo, hi]``; ``note`` follows the range in
    the message (``(leader included)``)."""
    if isinstance(value, bool) or not isinstance(value, int) or (lo is not None and value < lo) or (
            hi is not None and value > hi):
        if lo is not None and hi is not None:
            span = f" in {lo}..{hi}"
        elif lo is not None:
            span = f" >= {lo}"
        else:
            span = "" if hi is None else f" <= {hi}"
        raise ConfigError(f"{where}: expected an integer{span}{' ' + note if note else ''}, got {value!r}")
    return value


def string(value: Any, where: str) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def table_list(value: Any, where: str, what: str) -> list[dict[str, Any]]:
    """A list of tables (``[[where]]``), each checked; ``what`` says what was expected
    (``a list of tables ([[attacks]])``)."""
    if not isinstance(value, list):
        raise ConfigError(f"{where}: expected {what}")
    return [table(item, f"{where}[{k}]") for k, item in enumerate(value)]


def required(data: dict[str, Any], names: tuple[str, ...], where: str) -> None:
    """Refuse a table that lacks one of ``names`` (the first missing is named)."""
    for name in names:
        if name not in data:
            raise ConfigError(f"{field(where, name)}: required")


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
            required(m, MODE_FIELDS, at)
            integer(m["index"], f"{at}.index")
            string(m["name"], f"{at}.name")
            if not isinstance(m["gains"], list) or len(m["gains"]) != 3:
                raise ConfigError(f"{at}.gains: expected a list [kp, kd, kdd], got {m['gains']!r}")
            for j, g in enumerate(m["gains"]):
                finite(g, f"{at}.gains[{j}]")
            finite(m["time_headway_s"], f"{at}.time_headway_s")
    try:
        return PlatoonModel.from_json({**PlatoonModel().to_json(), **data})
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
