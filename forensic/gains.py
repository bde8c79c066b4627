"""The gains file ``forensic.gains/1``: detector and isolator gains per driving mode.

Written by ``forensic design``, read by ``forensic replay --gains FILE``. The schema
(``docs/design-and-calibration.md``)::

    {
      "format": "forensic.gains/1",
      "tool_version": "0.1.0",
      "C": [[...4 numbers...], ...],              # q x 4 output matrix, y = C zeta
      "modes": {
        "1": {"name": "highway", "L": [[...q...] x 4], "M": [[...q...] x 4],
              "certificate": {...}},             # certificate optional, not interpreted
        "2": {...}
      },
      ...                                         # other top-level keys are kept, not read
    }

``zeta = [h, v, a, u]`` (m, m/s, m/s^2, m/s^2). ``L`` is the detector gain, ``M`` the
isolator gain (the paper uses ``M = L``), both 4 x q in 1/s per unit of output.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from forensic import __version__
from forensic.errors import ConfigError, ModelError
from forensic.model import PlatoonModel, matrices_for
from forensic.provenance import dumps_deterministic

GAINS_FORMAT = "forensic.gains/1"


class LoadedGains(NamedTuple):
    """Gains read from a gains file; unpacks as ``gains, C = load_gains(path)``.

    Attributes:
        gains: mode index -> ``(L, M)``, each (4, q), detector and isolator gain.
        C: output matrix (q, 4).
    """

    gains: dict[int, tuple[np.ndarray, np.ndarray]]
    C: np.ndarray


def gains_document(
    C: np.ndarray,
    modes: dict[int, dict[str, Any]],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Assemble a ``forensic.gains/1`` document (validated).

    Args:
        C: output matrix (q, 4).
        modes: mode index -> ``{"name": str, "L": (4, q), "M": (4, q), "certificate": dict}``
            (``certificate`` optional).
        extra: further top-level keys (for example the design settings and the model).

    Returns:
        The JSON-ready document (arrays as nested lists).

    Raises:
        ConfigError: a shape or a number is invalid.
    """
    doc: dict[str, Any] = dict(extra or {})
    doc.update(
        {
            "format": GAINS_FORMAT,
            "tool_version": __version__,
            "C": np.asarray(C, dtype=float).tolist(),
            "modes": {
                str(k): {
                    key: (np.asarray(v, dtype=float).tolist() if key in ("L", "M") else v)
                    for key, v in entry.items()
                }
                for k, entry in sorted(modes.items())
            },
        }
    )
    parse_gains_document(doc, source="gains document")
    return doc


def write_gains(path: str | os.PathLike[str], document: dict[str, Any]) -> Path:
    """Write a gains document as deterministic JSON (sorted keys); returns the path.

    Raises:
        ConfigError: the document is invalid or the path is a directory.
    """
    parse_gains_document(document, source=str(path))
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory")
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(dumps_deterministic(document), encoding="utf-8")
    return p


def read_gains_document(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate a gains file; returns the whole document (with certificates).

    Raises:
        ConfigError: the file cannot be read, is not JSON, or a field is invalid.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"gains file {p}: cannot read ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"gains file {p}: not UTF-8 text") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as err:
        raise ConfigError(f"gains file {p}: not JSON (line {err.lineno}: {err.msg})") from None
    except ValueError as err:
        raise ConfigError(f"gains file {p}: {err}") from None
    parse_gains_document(doc, source=f"gains file {p}")
    return doc


def load_gains(path: str | os.PathLike[str], model: PlatoonModel | None = None) -> LoadedGains:
    """Load the detector and isolator gains of every mode from a gains file.

    Args:
        path: a ``forensic.gains/1`` JSON file.
        model: if given, every mode of ``model`` must have gains in the file, and
            ``A_alpha - L C`` and ``A_alpha - M C`` must be Hurwitz for each of them.

    Returns:
        ``LoadedGains(gains={mode: (L, M)}, C=C)``; L, M are (4, q), C is (q, 4).

    Raises:
        ConfigError: the file or one of its fields is invalid (the message names it).
        ModelError: with ``model``: a mode is missing or an observer is not stable.
    """
    loaded = parse_gains_document(read_gains_document(path), source=f"gains file {path}")
    if model is not None:
        check_gains_against_model(loaded, model, source=f"gains file {path}")
    return loaded


def check_gains_against_model(loaded: LoadedGains, model: PlatoonModel, source: str = "gains") -> None:
    """Refuse gains that miss a mode of ``model`` or give an unstable observer.

    Raises:
        ModelError: a mode of the model has no gains, or ``A - L C`` / ``A - M C`` has an
            eigenvalue with real part >= 0 (the message gives it).
    """
    for index in sorted(model.modes):
        if index not in loaded.gains:
            raise ModelError(f"{source}: modes.{index}: missing (the model has modes {sorted(model.modes)})")
        A = matrices_for(model, index).A
        for name, gain in zip(("L", "M"), loaded.gains[index], strict=True):
            worst = float(np.linalg.eigvals(A - gain @ loaded.C).real.max())
            if worst >= 0.0:
                raise ModelError(
                    f"{source}: modes.{index}.{name}: observer not stable "
                    f"(max real eigenvalue of A - {name} C is {worst:.4g} >= 0)"
                )


def parse_gains_document(doc: Any, source: str = "gains") -> LoadedGains:
    """Validate a gains document and return its gains.

    Raises:
        ConfigError: naming the field: ``format``, ``tool_version``, ``C``, ``modes``,
            ``modes.<k>``, ``modes.<k>.name``, ``modes.<k>.L``, ``modes.<k>.M``,
            ``modes.<k>.certificate``.
    """
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: expected a JSON object at the top level")
    fmt = doc.get("format")
    if fmt != GAINS_FORMAT:
        raise ConfigError(f"{source}: format: expected {GAINS_FORMAT!r}, got {fmt!r}")
    if not isinstance(doc.get("tool_version"), str):
        raise ConfigError(f"{source}: tool_version: expected a string")
    C = _matrix(doc.get("C"), f"{source}: C", rows=None, cols=4)
    q = C.shape[0]
    modes = doc.get("modes")
    if not isinstance(modes, dict) or not modes:
        raise ConfigError(f"{source}: modes: expected a non-empty object keyed by mode index")
    gains: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for key, entry in modes.items():
        if not (isinstance(key, str) and key.isdigit() and key == str(int(key)) and int(key) >= 1):
            raise ConfigError(f"{source}: modes.{key}: mode keys must be integers >= 1 written as strings")
        where = f"{source}: modes.{key}"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: expected an object with name, L, M")
        if not isinstance(entry.get("name"), str) or not entry["name"]:
            raise ConfigError(f"{where}.name: expected a non-empty string")
        L = _matrix(entry.get("L"), f"{where}.L", rows=4, cols=q)
        M = _matrix(entry.get("M"), f"{where}.M", rows=4, cols=q)
        if "certificate" in entry and not isinstance(entry["certificate"], dict):
            raise ConfigError(f"{where}.certificate: expected an object")
        gains[int(key)] = (L, M)
    return LoadedGains(dict(sorted(gains.items())), C)


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")


def _matrix(value: Any, where: str, rows: int | None, cols: int) -> np.ndarray:
    """A finite float matrix of the given shape from nested lists (rows None: any >= 1)."""
    shape = f"{rows if rows is not None else 'q'} x {cols}"
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise ConfigError(f"{where}: expected a {shape} matrix (a list of rows)")
    if rows is not None and len(value) != rows:
        raise ConfigError(f"{where}: expected a {shape} matrix, got {len(value)} rows")
    for i, row in enumerate(value):
        if len(row) != cols:
            raise ConfigError(f"{where}: expected a {shape} matrix, row {i} has {len(row)} entries")
        for j, x in enumerate(row):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ConfigError(f"{where}[{i}][{j}]: expected a finite number, got {x!r}")
    return np.array(value, dtype=float)
