"""The V2X platoon log convention's topics and fields, and the topic map that renames them.

``docs/v2x-log-convention.md`` is the description; :func:`load_topic_map` reads a user's
topic-map TOML (``[topics]`` and ``[fields.<kind>]``) on top of the convention's names.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from ingest.files import open_regular

#: Message kinds of the convention.
KINDS = ("state", "v2v_rx", "v2i_rx", "mode", "meta")

#: The convention's topic of each kind.
DEFAULT_TOPICS: dict[str, str] = {
    "state": "/platoon/state",
    "v2v_rx": "/platoon/v2v_rx",
    "v2i_rx": "/platoon/v2i_rx",
    "mode": "/infrastructure/mode",
    "meta": "/platoon/meta",
}

#: The convention's message type of each kind (ROS 2 name; JSON schema title).
MSG_TYPES: dict[str, str] = {
    "state": "forensic_msgs/msg/VehicleState",
    "v2v_rx": "forensic_msgs/msg/V2VMessage",
    "v2i_rx": "forensic_msgs/msg/ModeCommand",
    "mode": "forensic_msgs/msg/ModeCommand",
    "meta": "forensic_msgs/msg/PlatoonMeta",
}

#: Per kind: value name -> (default field path in the message, required).
FIELDS: dict[str, dict[str, tuple[str, bool]]] = {
    "state": {
        "stamp": ("stamp", True),
        "vehicle": ("index", True),
        "vehicle_id": ("vehicle_id", False),
        "pos_m": ("pos_m", True),
        "speed_mps": ("speed_mps", True),
        "accel_mps2": ("accel_mps2", True),
        "gap_m": ("gap_m", True),
    },
    "v2v_rx": {
        "stamp": ("stamp", True),
        "sender": ("sender", False),
        "receiver": ("receiver", True),
        "seq": ("seq", False),
        "u_mps2": ("u_mps2", True),
    },
    "v2i_rx": {
        "stamp": ("stamp", True),
        "receiver": ("receiver", True),
        "mode": ("mode", True),
    },
    "mode": {
        "stamp": ("stamp", True),
        "mode": ("mode", True),
    },
    "meta": {
        "vehicle_ids": ("vehicle_ids", False),
        "mode_index": ("mode_index", False),
        "mode_name": ("mode_name", False),
        "mode_gains": ("mode_gains", False),
        "mode_time_headway_s": ("mode_time_headway_s", False),
        "engine_time_constant_s": ("engine_time_constant_s", False),
        "standstill_m": ("standstill_m", False),
        "vehicle_length_m": ("vehicle_length_m", False),
        "v2v_loss_policy": ("v2v_loss_policy", False),
    },
}

#: Field path meaning "the container's log time" (for logs whose messages carry no stamp).
LOG_TIME = "@log_time"
#: Field path meaning "the vehicle index in the topic name" (topic patterns with ``{index}``).
TOPIC_INDEX = "@topic"
_INDEX_FIELDS = {"state": "vehicle", "v2v_rx": "receiver", "v2i_rx": "receiver"}
#: A topic map is a few lines of TOML.
_MAX_TOPIC_MAP_BYTES = 1 << 20


@dataclass(frozen=True)
class TopicMap:
    """Where each kind of message is in a log, and which field holds each value.

    Attributes:
        topics: kind -> topic name, or a pattern with ``{index}`` standing for the vehicle
            index (``/cav_{index}/state``); ``""`` means the log has no such topic.
        fields: kind -> value name -> dotted field path (``header.stamp``), ``@log_time``,
            ``@topic``, or ``""`` (absent; optional values only).
        source: ``"convention"`` or the topic-map file.
    """

    topics: dict[str, str]
    fields: dict[str, dict[str, str]]
    source: str = "convention"
    _patterns: tuple[tuple[str, re.Pattern[str]], ...] = field(default=(), repr=False, compare=False)

    def __post_init__(self) -> None:
        pats = []
        for kind, topic in self.topics.items():
            if "{index}" in topic:
                rx = re.escape(topic).replace(re.escape("{index}"), r"(\d{1,5})")
                pats.append((kind, re.compile(f"^{rx}$")))
        object.__setattr__(self, "_patterns", tuple(pats))

    def kind_of(self, topic: str) -> tuple[str, int | None] | None:
        """``(kind, index from the topic name or None)`` for a topic, None if not mapped."""
        for kind, name in self.topics.items():
            if name and name == topic:
                return kind, None
        for kind, rx in self._patterns:
            m = rx.match(topic)
            if m:
                return kind, int(m.group(1))
        return None

    def to_json(self) -> dict[str, Any]:
        return {"source": self.source, "topics": dict(self.topics),
                "fields": {k: dict(v) for k, v in self.fields.items()}}


def convention_topic_map() -> TopicMap:
    """The topic map of the convention itself (no renaming)."""
    return TopicMap(dict(DEFAULT_TOPICS), {k: {n: p for n, (p, _) in v.items()} for k, v in FIELDS.items()})


def load_topic_map(path: Path | None) -> TopicMap:
    """Read a topic-map TOML file (``[topics]`` and ``[fields.<kind>]`` tables).

    Entries not given keep the convention's names. See docs/v2x-log-convention.md.

    Raises:
        IngestError: the file is missing or not TOML, or an entry is unknown or of the wrong
            type (names the file and the entry, e.g. ``fields.state.speed_mps``).
    """
    base = convention_topic_map()
    if path is None:
        return base
    where = f"`topic_map` {path}"
    try:
        with open_regular(Path(path), "a topic-map TOML") as handle:
            raw = handle.read(_MAX_TOPIC_MAP_BYTES + 1)
        if len(raw) > _MAX_TOPIC_MAP_BYTES:
            raise IngestError(f"{where}: larger than {_MAX_TOPIC_MAP_BYTES} bytes; not a topic map")
        data = tomllib.loads(raw.decode("utf-8"))
    except IngestError as err:
        raise IngestError(f"`topic_map` {err}") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise IngestError(f"{where}: not a readable TOML file ({err})") from None
    unknown = sorted(set(data) - {"topics", "fields"})
    if unknown:
        raise IngestError(f"{where}: {unknown[0]}: unknown table (known: topics, fields)")
    topics = dict(base.topics)
    raw_topics = data.get("topics", {})
    if not isinstance(raw_topics, dict):
        raise IngestError(f"{where}: topics: expected a table of kind = \"topic name\"")
    for kind, value in raw_topics.items():
        if kind not in DEFAULT_TOPICS:
            raise IngestError(f"{where}: topics.{kind}: unknown kind (known: {', '.join(KINDS)})")
        if not isinstance(value, str):
            raise IngestError(f"{where}: topics.{kind}: expected a topic name string, got {value!r}")
        if kind == "state" and not value:
            raise IngestError(f"{where}: topics.state: the vehicle state topic is required")
        if value.count("{index}") > 1 or ("{" in value.replace("{index}", "")):
            raise IngestError(f"{where}: topics.{kind}: only one {{index}} placeholder is allowed, got {value!r}")
        if "{index}" in value and kind not in _INDEX_FIELDS:
            raise IngestError(f"{where}: topics.{kind}: {{index}} is allowed for state, v2v_rx, v2i_rx only")
        topics[kind] = value
    fields = {k: dict(v) for k, v in base.fields.items()}
    for kind, index_field in _INDEX_FIELDS.items():
        if "{index}" in topics[kind]:
            fields[kind][index_field] = TOPIC_INDEX
    raw_fields = data.get("fields", {})
    if not isinstance(raw_fields, dict):
        raise IngestError(f"{where}: fields: expected tables [fields.<kind>]")
    for kind, table in raw_fields.items():
        if kind not in FIELDS:
            raise IngestError(f"{where}: fields.{kind}: unknown kind (known: {', '.join(KINDS)})")
        if not isinstance(table, dict):
            raise IngestError(f"{where}: fields.{kind}: expected a table of value = \"field.path\"")
        for name, value in table.items():
            entry = f"fields.{kind}.{name}"
            if name not in FIELDS[kind]:
                raise IngestError(f"{where}: {entry}: unknown value (known: {', '.join(FIELDS[kind])})")
            if not isinstance(value, str):
                raise IngestError(f"{where}: {entry}: expected a field path string, got {value!r}")
            required = FIELDS[kind][name][1]
            if not value and required:
                raise IngestError(f"{where}: {entry}: this value is required and cannot be empty")
            if value == LOG_TIME and name != "stamp":
                raise IngestError(f"{where}: {entry}: {LOG_TIME} is allowed for stamp only")
            if value == TOPIC_INDEX and (name != _INDEX_FIELDS.get(kind) or "{index}" not in topics[kind]):
                raise IngestError(f"{where}: {entry}: {TOPIC_INDEX} needs a topics.{kind} pattern with {{index}}")
            if value and value not in (LOG_TIME, TOPIC_INDEX) and not re.fullmatch(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*", value):
                raise IngestError(f"{where}: {entry}: {value!r} is not a dotted field path (a.b.c)")
            fields[kind][name] = value
    return TopicMap(topics, fields, str(path))
