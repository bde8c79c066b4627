"""The V2X platoon log convention, shared by the MCAP and rosbag ingesters.

``docs/v2x-log-convention.md`` is the description. This module holds the convention's
topics and fields, the topic map that renames them for a user's own logs
(:func:`load_topic_map`), and :class:`Collector`, which the format readers feed with decoded
messages and which assembles them into a trace (:mod:`ingest.v2x_assemble`).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from forensic.trace_values import NS_PER_S, s_to_ns
from forensic.trace_values import Warning as TraceWarning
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
_MISSING = object()
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
#: A topic map is a few lines of TOML.
_MAX_TOPIC_MAP_BYTES = 1 << 20


def _short(value: Any) -> str:
    """A value for a message, at most 40 characters."""
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return f"<{type(value).__name__} too long to print>"
    return text if len(text) <= 40 else text[:37] + "..."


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
    where = f"--topic-map {path}"
    try:
        with open_regular(Path(path), "a topic-map TOML") as handle:
            raw = handle.read(_MAX_TOPIC_MAP_BYTES + 1)
        if len(raw) > _MAX_TOPIC_MAP_BYTES:
            raise IngestError(f"{where}: larger than {_MAX_TOPIC_MAP_BYTES} bytes; not a topic map")
        data = tomllib.loads(raw.decode("utf-8"))
    except IngestError as err:
        raise IngestError(f"--topic-map {err}") from None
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


# --- value conversion -----------------------------------------------------------------


class Malformed(ValueError):
    """A message lacks a required field or holds a value of the wrong type."""


def _get(obj: Any, parts: tuple[str, ...]) -> Any:
    for part in parts:
        if isinstance(obj, dict):
            obj = obj.get(part, _MISSING)
        else:
            obj = getattr(obj, part, _MISSING)
        if obj is _MISSING:
            return _MISSING
    return obj


def stamp_ns(value: Any) -> int:
    """A time value in integer ns: ``{sec, nsec|nanosec}`` (dict or object), int ns, or float s.

    Raises:
        Malformed: anything else.
    """
    if type(value) is dict and "sec" in value:
        sec, nsec = value["sec"], value.get("nsec", value.get("nanosec", _MISSING))
        if type(sec) is int and type(nsec) is int and 0 <= sec < 9_000_000_000 and 0 <= nsec < NS_PER_S:
            return sec * NS_PER_S + nsec
    if isinstance(value, bool):
        raise Malformed(f"a time, got {value!r}")
    if isinstance(value, int):
        return as_int(value)
    if isinstance(value, float):
        if not math.isfinite(value) or abs(value) > 9.2e9:
            raise Malformed(f"a finite time in s, got {value!r}")
        return s_to_ns(value)
    if isinstance(value, dict):
        sec, nsec = value.get("sec", _MISSING), value.get("nsec", value.get("nanosec", _MISSING))
    else:
        sec, nsec = getattr(value, "sec", _MISSING), getattr(value, "nanosec", getattr(value, "nsec", _MISSING))
    if sec is _MISSING or nsec is _MISSING:
        raise Malformed(f"a time {{sec, nsec}}, got {type(value).__name__}")
    total = as_int(sec) * NS_PER_S + as_int(nsec)
    if not _INT64_MIN <= total <= _INT64_MAX:
        raise Malformed(f"a time in the int64 ns range, got sec={_short(sec)}")
    return total


def as_int(value: Any) -> int:
    """An integer value (Python or numpy integer, or an integral float).

    Raises:
        Malformed: a bool, non-integral or non-numeric value.
    """
    if type(value) is int and _INT64_MIN <= value <= _INT64_MAX:
        return value
    if isinstance(value, bool) or value is None:
        raise Malformed(f"an integer, got {value!r}")
    integral_float = isinstance(value, float) and value.is_integer()
    if integral_float or (hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0 and value.dtype.kind in "iu"):
        value = int(value)
    if not isinstance(value, int):
        raise Malformed(f"an integer, got {_short(value)}")
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise Malformed(f"an integer in the int64 range, got {_short(value)}")
    return value


def as_float(value: Any) -> float | None:
    """A float value or None (null); NaN is kept (rejected later, and counted).

    Raises:
        Malformed: a bool or a non-numeric value.
    """
    if type(value) is float:
        return value
    if value is None:
        return None
    if isinstance(value, bool):
        raise Malformed(f"a number, got {value!r}")
    if isinstance(value, (int, float)) or (
        hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0 and value.dtype.kind in "iuf"
    ):
        try:
            return float(value)
        except OverflowError:
            raise Malformed(f"a number in the float64 range, got {_short(value)}") from None
    raise Malformed(f"a number, got {_short(value)}")


def _as_list(value: Any) -> list[Any]:
    if hasattr(value, "tolist"):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise Malformed(f"a list, got {type(value).__name__}")
    return list(value)


_CONVERT = {
    "stamp": stamp_ns, "vehicle": as_int, "receiver": as_int, "sender": as_int, "seq": as_int,
    "mode": as_int, "pos_m": as_float, "speed_mps": as_float, "accel_mps2": as_float,
    "gap_m": as_float, "u_mps2": as_float, "vehicle_id": lambda v: None if v is None else str(v),
    "vehicle_ids": lambda v: [str(x) for x in _as_list(v)],
    "mode_index": lambda v: [as_int(x) for x in _as_list(v)],
    "mode_name": lambda v: [str(x) for x in _as_list(v)],
    "mode_gains": lambda v: [as_float(x) for x in _as_list(v)],
    "mode_time_headway_s": lambda v: [as_float(x) for x in _as_list(v)],
    "engine_time_constant_s": as_float, "standstill_m": as_float, "vehicle_length_m": as_float,
    "v2v_loss_policy": lambda v: None if v is None else str(v),
}


# --- collection -----------------------------------------------------------------------

_FROM_KEY, _FROM_PATH, _FROM_LOG_TIME, _FROM_TOPIC, _ABSENT = range(5)
#: (value name, how to get it, field path parts, required, converter)
_Getter = tuple[str, int, tuple[str, ...], bool, Any]


@dataclass
class FileRecord:
    """What was read from one input: counts and integrity checks, for provenance."""

    path: Path
    integrity: list[str] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)
    read: int = 0
    other_topics: Counter[str] = field(default_factory=Counter)
    lost: int = 0
    unread: list[dict[str, Any]] = field(default_factory=list)
    lost_exact: bool = True


@dataclass
class WarningLog:
    """Located warnings; repeated ones (same file, topic and reason) are counted, not repeated."""

    items: list[dict[str, Any]] = field(default_factory=list)
    _index: dict[tuple[str, str, str], int] = field(default_factory=dict)

    def add(self, source: str, location: str, message: str, key: str | None = None,
            count: int = 1, code: str | None = None) -> None:
        """Add a warning; with ``key``, one record per ``(source, key)`` carries the count.

        ``code`` is a short machine-readable kind (``unavailable``, ``clock_offset``...); it
        defaults to the reason after the last ``|`` of ``key`` (``TOPIC|malformed`` ->
        ``malformed``), else ``damage`` (container damage).
        """
        if key is not None:
            k = (source, key, "")
            if k in self._index:
                self.items[self._index[k]]["count"] += count
                return
            self._index[k] = len(self.items)
        if code is None:
            code = key.rsplit("|", 1)[-1] if key and "|" in key else "damage"
        self.items.append(TraceWarning(code, source, location, message, count).to_json())


class Collector:
    """Collects decoded messages of one or more files of one recording.

    Format readers call :meth:`open_file`, then :meth:`add` per message on a mapped topic
    (:meth:`kind_of` tells), :meth:`undecodable` for a message that would not decode,
    :meth:`damage` for container damage, and :meth:`integrity` for checks done; then
    :func:`ingest.v2x_assemble.build_trace` makes the trace.
    """

    def __init__(self, topic_map: TopicMap, strict: bool = False) -> None:
        self.topic_map = topic_map
        self.strict = strict
        self.files: list[FileRecord] = []
        self.warnings = WarningLog()
        self.rows: dict[str, dict[str, list[Any]]] = {
            kind: {name: [] for name in (*FIELDS[kind], "file", "msg", "topic", "where")} for kind in KINDS
        }
        self._kinds: dict[str, tuple[str, int | None] | None] = {}
        self._getters: dict[str, list[_Getter]] = {}
        self._seen: Counter[tuple[int, str]] = Counter()

    def open_file(self, path: Path) -> int:
        """Start reading a file; returns its index."""
        self.files.append(FileRecord(Path(path)))
        return len(self.files) - 1

    def integrity(self, file: int, text: str) -> None:
        """Record an integrity check done (or not possible) on a file."""
        self.files[file].integrity.append(text)

    def kind_of(self, topic: str) -> str | None:
        """The convention kind of a topic, or None (the topic is ignored)."""
        if topic not in self._kinds:
            self._kinds[topic] = self.topic_map.kind_of(topic)
        hit = self._kinds[topic]
        return None if hit is None else hit[0]

    def other(self, file: int, topic: str, count: int = 1) -> None:
        """Count messages on a topic outside the convention (not decoded)."""
        self.files[file].other_topics[topic] += count

    def damage(self, file: int, location: str, message: str) -> None:
        """Container damage: a located warning, or an IngestError under ``--strict``.

        Raises:
            IngestError: in strict mode.
        """
        path = str(self.files[file].path)
        if self.strict:
            raise IngestError(f"{path}: {location}: {message} (--strict)")
        self.warnings.add(path, location, message)

    def lost(self, file: int, count: int) -> None:
        """Count messages known to exist (from indexes) but lost to damage."""
        self.files[file].lost += count

    def unread(self, file: int, byte_range: tuple[int, int], time_span_ns: tuple[int | None, int | None],
               messages: int | None, message: str, warn: bool = True) -> None:
        """A byte range of a file that could not be read, with what it held as far as known.

        Args:
            file: the file index.
            byte_range: ``(first byte, byte after the last)`` not read.
            time_span_ns: log times the range covers (from the container's own fields, or
                the messages read just before and after it); None where unknown.
            messages: messages lost in the range, when an index or statistics tell; None
                when the count cannot be known (then ``messages_lost_to_damage`` is a lower
                bound, and the provenance says so).
            message: what happened, for the warning.
            warn: add the located warning (False when the reader already warned).

        Raises:
            IngestError: in strict mode.
        """
        rec = self.files[file]
        t0, t1 = time_span_ns
        rec.unread.append({"bytes": [byte_range[0], byte_range[1]], "t_ns": [t0, t1], "messages": messages,
                           "reason": message})
        if messages:
            rec.lost += messages
        if not warn:
            return
        span = (f"; log times {'?' if t0 is None else t0}..{'?' if t1 is None else t1} ns"
                if (t0, t1) != (None, None) else "")
        count = f"{messages} messages lost" if messages is not None else "message count unknown"
        self.damage(file, f"bytes {byte_range[0]}..{byte_range[1]}",
                    f"{message}; {byte_range[1] - byte_range[0]} bytes not read ({count}{span})")

    def _location(self, topic: str, n: int, where: str) -> str:
        return f"topic {topic}, message {n}" + (f", {where}" if where else "")

    def undecodable(self, file: int, topic: str, where: str, err: str) -> None:
        """A message on a mapped topic that could not be decoded.

        Raises:
            IngestError: in strict mode.
        """
        n = self._seen[(file, topic)]
        self._seen[(file, topic)] += 1
        rec = self.files[file]
        rec.read += 1
        rec.rejected["undecodable"] += 1
        loc = self._location(topic, n, where)
        if self.strict:
            raise IngestError(f"{rec.path}: {loc}: message does not decode ({err}) (--strict)")
        self.warnings.add(str(rec.path), loc, f"message does not decode ({err}); rejected",
                          key=f"{topic}|undecodable")

    def _compile(self, kind: str) -> list[_Getter]:
        """Per value of a kind: how to get it (log time, topic index, absent, key or path)."""
        spec: list[tuple[str, int, tuple[str, ...], bool, Any]] = []
        for name, (_default, required) in FIELDS[kind].items():
            path = self.topic_map.fields[kind][name]
            if path == LOG_TIME:
                spec.append((name, _FROM_LOG_TIME, (), required, _CONVERT[name]))
            elif path == TOPIC_INDEX:
                spec.append((name, _FROM_TOPIC, (), required, _CONVERT[name]))
            elif not path:
                spec.append((name, _ABSENT, (), False, _CONVERT[name]))
            else:
                parts = tuple(path.split("."))
                spec.append((name, _FROM_KEY if len(parts) == 1 else _FROM_PATH, parts, required, _CONVERT[name]))
        return spec

    def add(self, file: int, topic: str, message: Any, log_time_ns: int, where: str = "") -> None:
        """Extract the convention's values from a decoded message and keep them.

        A message that lacks a required field or holds a value of the wrong type is
        rejected as ``malformed`` with a located warning.

        Raises:
            IngestError: a malformed message in strict mode.
        """
        hit = self._kinds[topic] if topic in self._kinds else self.topic_map.kind_of(topic)
        self._kinds[topic] = hit
        if hit is None:
            self.other(file, topic)
            return
        kind, topic_index = hit
        n = self._seen[(file, topic)]
        self._seen[(file, topic)] += 1
        rec = self.files[file]
        rec.read += 1
        getters = self._getters.get(kind)
        if getters is None:
            getters = self._getters[kind] = self._compile(kind)
        values: list[Any] = []
        is_dict = type(message) is dict
        try:
            for name, how, parts, required, convert in getters:
                if how == _FROM_KEY:
                    value: Any = message.get(parts[0], _MISSING) if is_dict else getattr(message, parts[0], _MISSING)
                elif how == _FROM_PATH:
                    value = _get(message, parts)
                elif how == _FROM_LOG_TIME:
                    value = log_time_ns
                elif how == _FROM_TOPIC:
                    value = topic_index
                else:
                    values.append(None)
                    continue
                if value is _MISSING:
                    if required:
                        raise Malformed(f"field {'.'.join(parts)!r} ({kind}.{name}) is missing")
                    value = None
                elif value is not None or name == "stamp":
                    try:
                        value = convert(value)
                    except Malformed as err:
                        raise Malformed(f"field {'.'.join(parts) or how!r} ({kind}.{name}): expected {err}") from None
                values.append(value)
        except Malformed as err:
            loc = self._location(topic, n, where)
            rec.rejected["malformed"] += 1
            if self.strict:
                raise IngestError(f"{rec.path}: {loc}: {err} (--strict)") from None
            self.warnings.add(str(rec.path), loc, f"{err}; message rejected", key=f"{topic}|malformed")
            return
        cols = self.rows[kind]
        for getter, value in zip(getters, values, strict=True):
            cols[getter[0]].append(value)
        cols["file"].append(file)
        cols["msg"].append(n)
        cols["topic"].append(topic)
        cols["where"].append(where)
