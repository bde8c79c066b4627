"""``--mode-map FILE``: infrastructure regime messages -> the paper's mode indices.

No real V2X format carries the paper's "mode": CARMA's geofences (TrafficControlMessage)
carry a maximum or minimum speed, a minimum (platoon) headway or a maximum platoon size.
Which mode such a message commands is the investigator's statement, written in a TOML file:

```toml
reference_mode = "highway"   # mode_ref: the mode the infrastructure commanded (vehicle logs hold none)

[[rule]]                     # first matching rule wins
source = "maxspeed"          # geofence maxspeed, minspeed (m/s); minhdwy, minplatoonhdwy (m); maxplatoonsize;
                             # speed_limit (m/s): CARMA route_state's limit in force, at each change
max = 20.0                   # value < max (optional)
mode = "urban"               # a mode name or index of the platoon model's table

[[rule]]
source = "maxspeed"
min = 20.0                   # value >= min (optional)
mode = "highway"
```

A regime message no rule matches gives no mode (counted, with a warning). The trace's
provenance records the file, its sha256 and the rules, and says that ``v2i_mode_rx`` and
``mode_ref`` come from it.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from forensic.errors import ConfigError, IngestError
from forensic.model import PlatoonModel

#: Values a rule can test, with units.
SOURCES: dict[str, str] = {"maxspeed": "m/s", "minspeed": "m/s", "minhdwy": "m", "minplatoonhdwy": "m",
                           "maxplatoonsize": "vehicles", "speed_limit": "m/s"}
#: A mode map found in a recording folder under this name is used when no --mode-map is given.
FOLDER_FILE = "mode-map.toml"


@dataclass(frozen=True)
class Rule:
    """``source`` in ``[min, max)`` -> ``mode``."""

    source: str
    low: float | None
    high: float | None
    mode: int

    def matches(self, source: str, value: float) -> bool:
        return (source == self.source and (self.low is None or value >= self.low)
                and (self.high is None or value < self.high))

    def to_json(self) -> dict[str, Any]:
        return {"source": self.source, "min": self.low, "max": self.high, "mode": self.mode}


@dataclass(frozen=True)
class ModeMap:
    """A loaded mode map: rules, the reference mode, and where it came from."""

    rules: tuple[Rule, ...]
    reference_mode: int | None
    path: Path
    sha256: str
    found_in_folder: bool = False

    def mode_of(self, source: str, value: float) -> int | None:
        """The mode of a regime message, or None when no rule matches."""
        for rule in self.rules:
            if rule.matches(source, value):
                return rule.mode
        return None

    def to_json(self) -> dict[str, Any]:
        return {"path": str(self.path), "sha256": self.sha256, "reference_mode": self.reference_mode,
                "rules": [r.to_json() for r in self.rules],
                "found_in_recording_folder": self.found_in_folder,
                "note": "v2i_mode_rx and mode_ref come from this investigator's table, not from the logs"}


def _mode(model: PlatoonModel, value: Any, where: str) -> int:
    try:
        return model.mode_by_name(str(value)).index
    except ConfigError as err:
        raise IngestError(f"{where}: {err}") from None


def load_mode_map(path: Path, model: PlatoonModel | None = None, found_in_folder: bool = False) -> ModeMap:
    """Read and check a mode-map TOML file.

    Raises:
        IngestError: missing or not TOML, or an entry is unknown or of the wrong type
            (names the file and the entry, e.g. ``rule[1].source``).
    """
    model = model or PlatoonModel()
    where = f"`mode_map` {path}"
    try:
        raw = Path(path).read_bytes()
        data = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise IngestError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise IngestError(f"{where}: not a readable TOML file ({err})") from None
    unknown = sorted(set(data) - {"reference_mode", "rule"})
    if unknown:
        raise IngestError(f"{where}: {unknown[0]}: unknown entry (known: reference_mode, rule)")
    reference = _mode(model, data["reference_mode"], f"{where}: reference_mode") if "reference_mode" in data else None
    rules = []
    items = data.get("rule", [])
    if not isinstance(items, list):
        raise IngestError(f"{where}: rule: expected [[rule]] tables")
    for i, item in enumerate(items):
        at = f"{where}: rule[{i}]"
        if not isinstance(item, dict):
            raise IngestError(f"{at}: expected a table")
        bad = sorted(set(item) - {"source", "min", "max", "mode"})
        if bad:
            raise IngestError(f"{at}.{bad[0]}: unknown entry (known: source, min, max, mode)")
        source = item.get("source")
        if source not in SOURCES:
            raise IngestError(f"{at}.source: expected one of {', '.join(SOURCES)}, got {source!r}")
        if "mode" not in item:
            raise IngestError(f"{at}.mode: missing")
        bounds = []
        for key in ("min", "max"):
            v = item.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise IngestError(f"{at}.{key}: expected a number, got {v!r}")
            bounds.append(None if v is None else float(v))
        rules.append(Rule(source, bounds[0], bounds[1], _mode(model, item["mode"], f"{at}.mode")))
    return ModeMap(tuple(rules), reference, Path(path), hashlib.sha256(raw).hexdigest(), found_in_folder)
