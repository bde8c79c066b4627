"""The thresholds file written by ``forensic calibrate``: its format and its readers."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from forensic.baselines import CusumConfig
from forensic.errors import ConfigError

THRESHOLDS_FORMAT = "forensic.thresholds/1"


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
