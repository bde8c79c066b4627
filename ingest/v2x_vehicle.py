"""One vehicle's own V2X recording: its state, what it sent, what it received.

The real stacks (CARMA, ETSI ITS through ``etsi_its_messages``, J2735 OBU logs) record one
log per vehicle, each on the vehicle's own clock. Their ingesters (:mod:`ingest.carma`,
:mod:`ingest.etsi_cam`, :mod:`ingest.j2735_json`) turn each log into a :class:`VehicleLog`;
:mod:`ingest.v2x_platoon` then identifies the vehicles, aligns their clocks and builds one
trace. Message reading reuses the container layers (:func:`ingest.rosbag_log.read_bag`)
through :class:`RawCollector`, a :class:`~ingest.v2x_common.Collector` that keeps decoded
messages of the topics a format names instead of the convention's values.

Accounting: every message read on a mapped topic is kept or rejected with one reason
(``FileRecord.rejected``); a field whose value is the format's "unavailable" sentinel, or
whose presence bit is clear, is counted per field in :attr:`VehicleLog.unavailable` and
becomes a null, never a 0.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ingest.v2x_common import Collector, FileRecord, WarningLog, convention_topic_map
from ingest.v2x_values import MISSING, get_path

#: Payload kinds a V2V message can carry (docs/trace-format.md).
PAYLOAD_KINDS = ("control", "acceleration", "speed_command")


def get(obj: Any, *paths: str) -> Any:
    """The first of the dotted ``paths`` present in ``obj`` (object attributes or dict keys).

    Several paths name one field across message generations (``m_header.sender_id`` and
    ``header.sender_id``, ``accel_set`` and ``accelSet``). Returns :data:`MISSING` if none is.
    """
    for path in paths:
        value = get_path(obj, tuple(path.split(".")))
        if value is not MISSING:
            return value
    return MISSING


class FieldError(ValueError):
    """A message lacks a field the format requires, or holds a value of the wrong type."""


def need(obj: Any, *paths: str) -> Any:
    """Like :func:`get`, but a missing field raises :class:`FieldError` naming the paths.

    Raises:
        FieldError: none of the paths is present.
    """
    value = get(obj, *paths)
    if value is MISSING:
        raise FieldError(f"field {' or '.join(repr(p) for p in paths)} is missing")
    return value


def as_int(value: Any, what: str) -> int:
    """An integer field (Python or numpy integer).

    Raises:
        FieldError: not an integer.
    """
    if isinstance(value, bool) or value is None:
        raise FieldError(f"{what}: expected an integer, got {value!r}")
    if hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0 and value.dtype.kind in "iu":
        return int(value)
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    raise FieldError(f"{what}: expected an integer, got {str(value)[:40]!r}")


def as_float(value: Any, what: str) -> float:
    """A numeric field as float.

    Raises:
        FieldError: not a number.
    """
    if isinstance(value, bool) or value is None:
        raise FieldError(f"{what}: expected a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise FieldError(f"{what}: expected a number, got {str(value)[:40]!r}") from None


def id_hex(value: Any) -> str:
    """A TemporaryID (4 octets: list, array, bytes, or a hex string) as lower-case hex.

    Raises:
        FieldError: not octets.
    """
    if isinstance(value, str):
        text = value.strip().lower()
        if text and all(c in "0123456789abcdef" for c in text):
            return text
        raise FieldError(f"id: expected hex octets, got {value[:20]!r}")
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, (bytes, bytearray)):
        value = list(value)
    if isinstance(value, (list, tuple)) and value and all(isinstance(b, int) and 0 <= b <= 255 for b in value):
        return "".join(f"{b:02x}" for b in value)
    raise FieldError(f"id: expected octets, got {str(value)[:20]!r}")


@dataclass
class V2VRecord:
    """One V2V message as one vehicle's log saw it (sent or received).

    Attributes:
        kind: ``bsm``, ``status``, ``info`` or ``cam``.
        direction: ``sent`` (the log's own outgoing message) or ``received``.
        t_ns: the log's time of the message (the bag's log time), ns on this log's clock.
        topic: topic (or record type) it was on; ``index``: its number there (0-based).
        sender: the sender's identity as carried (static id, BSM TemporaryID hex, station id).
        key: identity of the message for matching a sent copy with a received one.
        seq: the sender's message counter (BSM ``msg_count``) or None.
        speed_mps, accel_mps2, cmd_speed_mps, dtd_m: claimed values (None: not carried
            or unavailable).
        lat_deg, lon_deg: claimed position, or None.
        sender_time_ms: the sender's own time field (MobilityHeader timestamp, secMark,
            generation_delta_time), for citation.
    """

    kind: str
    direction: str
    t_ns: int
    topic: str
    index: int
    sender: str
    key: tuple[Any, ...]
    seq: int | None = None
    speed_mps: float | None = None
    accel_mps2: float | None = None
    cmd_speed_mps: float | None = None
    dtd_m: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    sender_time_ms: int | None = None
    bsm_id: str | None = None

    def where(self, source: str) -> str:
        """A citation: ``FILE: topic T, message N, log time X ns``."""
        return f"{source}: topic {self.topic}, message {self.index}, log time {self.t_ns} ns"


@dataclass
class Series:
    """A sampled own-state quantity: times (log clock, ns) and values, in file order."""

    t_ns: list[int] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    topic: str = ""

    def add(self, t_ns: int, value: float) -> None:
        self.t_ns.append(t_ns)
        self.values.append(value)


@dataclass
class LimitRecord:
    """An infrastructure regime message received (geofence / speed limit / headway)."""

    t_ns: int
    source: str  # maxspeed, minspeed, minhdwy, minplatoonhdwy, maxplatoonsize
    value: float
    topic: str
    index: int


@dataclass
class VehicleLog:
    """Everything one vehicle's log says, on the log's own clock.

    Attributes:
        path: the input (file or bag folder). ``producer``: ``ingest.<format>``.
        file: the reading record (messages read, rejected by reason, integrity checks).
        static_ids: the vehicle's own static ids found on its outgoing messages
            (MobilityHeader ``sender_id``, CAM ``station_id``, ...), with counts.
        own_bsm_ids: TemporaryIDs of its own outgoing BSMs (they rotate).
        speed, accel, pos: own-state series (m/s, m/s^2, down-track m).
        lat, lon: own position series in degrees (formats without a down-track).
        sent, received: V2V messages.
        limits: regime messages received.
        unavailable: field -> count of values that were the sentinel or had their
            presence bit clear (never read as 0).
        representations: notes on which representation a topic held (raw / SI ...).
    """

    path: Path
    producer: str
    file: FileRecord
    static_ids: Counter[str] = field(default_factory=Counter)
    own_bsm_ids: Counter[str] = field(default_factory=Counter)
    speed: Series = field(default_factory=Series)
    accel: Series = field(default_factory=Series)
    pos: Series = field(default_factory=Series)
    lat: Series = field(default_factory=Series)
    lon: Series = field(default_factory=Series)
    sent: list[V2VRecord] = field(default_factory=list)
    received: list[V2VRecord] = field(default_factory=list)
    limits: list[LimitRecord] = field(default_factory=list)
    unavailable: Counter[str] = field(default_factory=Counter)
    representations: dict[str, str] = field(default_factory=dict)
    kept: int = 0

    @property
    def source(self) -> str:
        return str(self.path)

    def identity(self) -> str | None:
        """The vehicle's static id: the most frequent one on its outgoing messages."""
        if self.static_ids:
            return sorted(self.static_ids.items(), key=lambda kv: (-kv[1], kv[0]))[0][0]
        return None


#: A handler gets (the collector, topic, message number on the topic, decoded message, log time ns).
Handler = Callable[["RawCollector", str, int, Any, int], None]


class RawCollector(Collector):
    """A collector that hands decoded messages of chosen topics to per-topic handlers.

    Args:
        classify: topic -> a handler, or None for a topic that is not read.
        producer: ``ingest.<format>`` for the vehicle log's provenance.
        path: the input; :attr:`log` is the vehicle log being filled.
        warnings: where located warnings go.
    """

    def __init__(self, classify: Callable[[str], Handler | None], producer: str, path: Path,
                 warnings: WarningLog, strict: bool = False, strict_name: str = "strict") -> None:
        super().__init__(convention_topic_map(), strict, strict_name)
        self.warnings = warnings
        self._classify = classify
        self._handlers: dict[str, Handler | None] = {}
        file = self.open_file(path)
        self.log = VehicleLog(Path(path), producer, self.files[file])
        self._counts: Counter[str] = Counter()

    def open_file(self, path: Path) -> int:
        """One file per collector: the reader's call re-uses the record made at construction."""
        if self.files:
            return 0
        return super().open_file(path)

    def kind_of(self, topic: str) -> str | None:
        if topic not in self._handlers:
            self._handlers[topic] = self._classify(topic)
        return None if self._handlers[topic] is None else topic

    def add(self, file: int, topic: str, message: Any, log_time_ns: int, where: str = "") -> None:
        """Hand a decoded message to its topic's handler; a :class:`FieldError` rejects it.

        Raises:
            IngestError: a malformed message under ``--strict``.
        """
        handler = self._handlers.get(topic) if topic in self._handlers else self._classify(topic)
        if handler is None:
            self.other(file, topic)
            return
        n = self._counts[topic]
        self._counts[topic] += 1
        self._seen[(file, topic)] += 1
        rec = self.log.file
        rec.read += 1
        try:
            handler(self, topic, n, message, log_time_ns)
        except FieldError as err:
            self.reject(topic, n, log_time_ns, "malformed", f"{err}; message rejected")

    def reject(self, topic: str, n: int, log_time_ns: int, reason: str, message: str,
               code: str | None = None) -> None:
        """Reject one message with a located warning (one record per topic and reason, counted).

        Raises:
            IngestError: a ``malformed`` message under ``--strict``.
        """
        from forensic.errors import IngestError

        rec = self.log.file
        rec.rejected[reason] += 1
        loc = f"topic {topic}, message {n}, log time {log_time_ns} ns"
        if self.strict and reason == "malformed":
            raise IngestError(f"{rec.path}: {loc}: {message} ({self.strict_name})")
        self.warnings.add(str(rec.path), loc, message, key=f"{topic}|{reason}", code=code or reason)

    def keep(self) -> None:
        """Count one message as kept."""
        self.log.kept += 1

    def unavailable(self, topic: str, n: int, log_time_ns: int, name: str) -> None:
        """Count a field that was unavailable (sentinel or presence bit), with a located warning."""
        self.log.unavailable[name] += 1
        self.warnings.add(str(self.log.path), f"topic {topic}, message {n}, log time {log_time_ns} ns",
                          f"{name} unavailable (sentinel value or presence bit clear): null, not 0",
                          key=f"{topic}|unavailable|{name}", code="unavailable")


def folder_holds_a_log(path: Path, accept: Callable[[Path], bool], ros2_bag_is_one_log: bool = True) -> bool | None:
    """Sniff a folder of per-vehicle logs: True when some entry is a log ``accept`` takes.

    Returns None when ``path`` is not such a folder (a file, or a ROS 2 bag folder, which is
    one log, when ``ros2_bag_is_one_log``), so the caller sniffs it as a single log.
    """
    if not path.is_dir() or (ros2_bag_is_one_log and (path / "metadata.yaml").is_file()):
        return None
    try:
        return any(accept(q) for q in path.iterdir())
    except OSError:
        return False
