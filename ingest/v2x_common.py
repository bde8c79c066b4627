"""The V2X platoon log convention, shared by the MCAP and rosbag ingesters.

``docs/v2x-log-convention.md`` is the description. This module holds the convention's
topics and fields, the topic map that renames them for a user's own logs
(:func:`load_topic_map`), and :class:`Collector`, which the format readers feed with decoded
messages and which assembles them into a trace (:mod:`ingest.v2x_assemble`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forensic.errors import IngestError
from forensic.trace_values import Warning as TraceWarning
from ingest.v2x_topic_map import (
    DEFAULT_TOPICS,
    FIELDS,
    KINDS,
    LOG_TIME,
    MSG_TYPES,
    TOPIC_INDEX,
    TopicMap,
    convention_topic_map,
    load_topic_map,
)
from ingest.v2x_values import CONVERT, MISSING, Malformed, as_float, as_int, get_path, stamp_ns

__all__ = [
    "DEFAULT_TOPICS", "FIELDS", "KINDS", "LOG_TIME", "MSG_TYPES", "TOPIC_INDEX", "Collector", "FileRecord",
    "Malformed", "TopicMap", "WarningLog", "as_float", "as_int", "convention_topic_map", "load_topic_map",
    "stamp_ns",
]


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

    def __init__(self, topic_map: TopicMap, strict: bool = False, strict_name: str = "strict") -> None:
        self.topic_map = topic_map
        self.strict = strict
        #: How messages name strict mode (:meth:`ingest.registry.IngestOptions.name`).
        self.strict_name = strict_name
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
        """Container damage: a located warning, or an IngestError in strict mode.

        Raises:
            IngestError: in strict mode.
        """
        path = str(self.files[file].path)
        if self.strict:
            raise IngestError(f"{path}: {location}: {message} ({self.strict_name})")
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
            raise IngestError(f"{rec.path}: {loc}: message does not decode ({err}) ({self.strict_name})")
        self.warnings.add(str(rec.path), loc, f"message does not decode ({err}); rejected",
                          key=f"{topic}|undecodable")

    def _compile(self, kind: str) -> list[_Getter]:
        """Per value of a kind: how to get it (log time, topic index, absent, key or path)."""
        spec: list[tuple[str, int, tuple[str, ...], bool, Any]] = []
        for name, (_default, required) in FIELDS[kind].items():
            path = self.topic_map.fields[kind][name]
            if path == LOG_TIME:
                spec.append((name, _FROM_LOG_TIME, (), required, CONVERT[name]))
            elif path == TOPIC_INDEX:
                spec.append((name, _FROM_TOPIC, (), required, CONVERT[name]))
            elif not path:
                spec.append((name, _ABSENT, (), False, CONVERT[name]))
            else:
                parts = tuple(path.split("."))
                spec.append((name, _FROM_KEY if len(parts) == 1 else _FROM_PATH, parts, required, CONVERT[name]))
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
                    value: Any = message.get(parts[0], MISSING) if is_dict else getattr(message, parts[0], MISSING)
                elif how == _FROM_PATH:
                    value = get_path(message, parts)
                elif how == _FROM_LOG_TIME:
                    value = log_time_ns
                elif how == _FROM_TOPIC:
                    value = topic_index
                else:
                    values.append(None)
                    continue
                if value is MISSING:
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
                raise IngestError(f"{rec.path}: {loc}: {err} ({self.strict_name})") from None
            self.warnings.add(str(rec.path), loc, f"{err}; message rejected", key=f"{topic}|malformed")
            return
        cols = self.rows[kind]
        for getter, value in zip(getters, values, strict=True):
            cols[getter[0]].append(value)
        cols["file"].append(file)
        cols["msg"].append(n)
        cols["topic"].append(topic)
        cols["where"].append(where)
