"""Write a trace as a platoon recorder would have logged it (docs/v2x-log-convention.md).

Only what a recorder on the road sees is written: each vehicle's GNSS state, the V2V and
V2I messages as received, the infrastructure's mode and the platoon description. Truth
columns, attack schedules and simulation details are never written.

Formats, chosen by the path (:func:`record_format_for`):

- ``*.mcap``: MCAP with JSON channels (``jsonschema`` schemas), zstd chunks, chunk and data
  section CRCs;
- ``*.bag``: ROS 1 bag (lz4 chunks);
- a folder name ending ``.ros2`` or ``_ros2``: ROS 2 bag, sqlite3 storage.

:func:`record_trace` also writes ``mcap-cdr`` (MCAP with ROS 2 CDR channels) and
``ros2-mcap`` (ROS 2 bag, MCAP storage) when asked by name.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from forensic import __version__
from forensic.errors import ConfigError
from forensic.trace import Trace
from forensic.trace_values import NS_PER_S
from ingest.ros_types import fallback_typestore
from ingest.v2x_common import DEFAULT_TOPICS, KINDS, MSG_TYPES

#: Formats :func:`record_trace` writes.
RECORD_FORMATS = ("mcap", "mcap-cdr", "ros1", "ros2", "ros2-mcap")
SCHEMA_DIR = Path(__file__).with_name("schemas")
#: Default MCAP chunk size in bytes (several chunks per minute of a 12-vehicle platoon).
CHUNK_BYTES = 256 * 1024


@dataclass
class RecordSummary:
    """What was recorded: path, format, messages per topic and size in bytes."""

    path: Path
    format: str
    messages: dict[str, int] = field(default_factory=dict)
    size_bytes: int = 0


def record_format_for(path: Path) -> str:
    """The log format for an output path: ``.mcap``, ``.bag``, or ``.ros2``/``_ros2`` folder.

    Raises:
        ConfigError: the name fits no rule.
    """
    name = path.name
    if name.endswith(".mcap"):
        return "mcap"
    if name.endswith(".bag"):
        return "ros1"
    if name.endswith(".ros2") or name.endswith("_ros2"):
        return "ros2"
    raise ConfigError(
        f"`record` {path}: cannot tell the log format from the name; use a name ending .mcap "
        "(MCAP, JSON channels), .bag (ROS 1 bag) or .ros2 / _ros2 (ROS 2 bag folder, sqlite3)"
    )


def _meta_message(trace: Trace, t_ns: int) -> dict[str, Any]:
    platoon = trace.meta.get("platoon") or {}
    model = platoon.get("model") or {}
    modes = model.get("modes") or []
    nan = float("nan")
    return {
        "stamp": t_ns,
        "vehicle_ids": list(trace.vehicle_ids),
        "mode_index": [int(m["index"]) for m in modes],
        "mode_name": [str(m["name"]) for m in modes],
        "mode_gains": [float(g) for m in modes for g in m["gains"]],
        "mode_time_headway_s": [float(m["time_headway_s"]) for m in modes],
        "engine_time_constant_s": float(model.get("engine_time_constant_s", nan)),
        "standstill_m": float(model.get("standstill_m", nan)),
        "vehicle_length_m": float(model.get("vehicle_length_m", nan)),
        "v2v_loss_policy": str(platoon.get("v2v_loss_policy") or "hold"),
        "description": f"recorded by forensic {__version__}",
    }


def recorded_messages(trace: Trace) -> Iterator[tuple[str, dict[str, Any]]]:
    """The messages a recorder logs, in arrival order (by stamp), as ``(kind, fields)``.

    ``fields["stamp"]`` is in integer ns; ``gap_m`` is NaN for the leader. Per sample time:
    the infrastructure's mode, then per vehicle its state, V2I and V2V receptions. A
    reception is stamped with its arrival time when the trace has it (``v2v_rx_t_ns``,
    ``v2i_rx_t_ns``: simulated traces with latency or jitter), else with its sample's time;
    messages are then written in the order they arrived (a stable sort by stamp, which keeps
    the per-sample order above for simultaneous messages). With jittered state stamps
    (``simulation.impairments.jitter_s`` in the metadata) the infrastructure's mode is
    written once per cycle (at the leader's sample) and whenever a vehicle's sample has a
    mode the last broadcast did not, so that every sample reads its own ``mode_ref``.

    Raises:
        ConfigError: the trace has negative times (not representable in ROS time).
    """
    frame = trace.frame.sort(["t_ns", "vehicle"])
    if frame.height and int(frame["t_ns"].min()) < 0:
        raise ConfigError("cannot record a trace with negative t_ns")
    cols = ["t_ns", "vehicle", "vehicle_id", "pos_m", "speed_mps", "accel_mps2", "gap_m",
            "v2v_u_rx_mps2", "v2i_mode_rx", "mode_ref"]
    optional = [c for c in ("v2v_seq", "v2v_sender", "v2v_rx_t_ns", "v2i_rx_t_ns") if c in frame.columns]
    jittered = bool((((trace.meta.get("simulation") or {}).get("impairments")) or {}).get("jitter_s"))
    yield "meta", _meta_message(trace, int(frame["t_ns"].min()))
    out: list[tuple[int, str, dict[str, Any]]] = []
    last_t: int | None = None
    last_mode: int | None = None
    for row in frame.select(cols + optional).iter_rows(named=True):
        t = int(row["t_ns"])
        i = int(row["vehicle"])
        if row["mode_ref"] is not None:
            mode = int(row["mode_ref"])
            if (not jittered and t != last_t) or (jittered and (i == 0 or mode != last_mode)):
                out.append((t, "mode", {"stamp": t, "receiver": -1, "mode": mode}))
                last_mode = mode
        last_t = t
        gap = row["gap_m"]
        out.append((t, "state", {"stamp": t, "vehicle_id": row["vehicle_id"], "index": i, "pos_m": row["pos_m"],
                                 "speed_mps": row["speed_mps"], "accel_mps2": row["accel_mps2"],
                                 "gap_m": float("nan") if gap is None or i == 0 else gap}))
        if row["v2i_mode_rx"] is not None:
            ts = row.get("v2i_rx_t_ns")
            ts = t if ts is None else int(ts)
            out.append((ts, "v2i_rx", {"stamp": ts, "receiver": i, "mode": int(row["v2i_mode_rx"])}))
        if row["v2v_u_rx_mps2"] is not None:
            sender = row.get("v2v_sender")
            seq = row.get("v2v_seq")
            ts = row.get("v2v_rx_t_ns")
            ts = t if ts is None else int(ts)
            out.append((ts, "v2v_rx", {"stamp": ts, "sender": i - 1 if sender is None else int(sender),
                                       "receiver": i, "seq": -1 if seq is None else int(seq),
                                       "u_mps2": row["v2v_u_rx_mps2"]}))
    out.sort(key=lambda m: m[0])  # stable: arrival order, ties in the per-sample order
    for _, kind, fields in out:
        yield kind, fields


def _json_bytes(fields: dict[str, Any]) -> bytes:
    out = {}
    for key, value in fields.items():
        if key == "stamp":
            sec, nsec = divmod(int(value), NS_PER_S)
            value = {"sec": sec, "nsec": nsec}
        elif isinstance(value, float) and value != value:
            value = None
        out[key] = value
    return json.dumps(out, separators=(",", ":"), allow_nan=False).encode()


class _RosEncoder:
    """Builds rosbags message objects of the convention's types and serializes them."""

    def __init__(self) -> None:
        self.store = fallback_typestore(None)
        self.time = self.store.types["builtin_interfaces/msg/Time"]
        self.classes = {kind: self.store.types[MSG_TYPES[kind]] for kind in KINDS}

    def message(self, kind: str, fields: dict[str, Any]) -> object:
        values = dict(fields)
        sec, nsec = divmod(int(values["stamp"]), NS_PER_S)
        values["stamp"] = self.time(sec=sec, nanosec=nsec)
        if kind == "meta":
            values["mode_index"] = np.array(values["mode_index"], dtype=np.int8)
            for key in ("mode_gains", "mode_time_headway_s"):
                values[key] = np.array(values[key], dtype=np.float64)
        return self.classes[kind](**values)

    def cdr(self, kind: str, fields: dict[str, Any]) -> bytes:
        return bytes(self.store.serialize_cdr(self.message(kind, fields), MSG_TYPES[kind]))

    def ros1(self, kind: str, fields: dict[str, Any]) -> bytes:
        return bytes(self.store.serialize_ros1(self.message(kind, fields), MSG_TYPES[kind]))


def _write_mcap(trace: Trace, path: Path, cdr: bool, chunk_size: int, compact: bool, counts: Counter[str]) -> None:
    enc = _RosEncoder() if cdr else None
    indexes = IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA if compact else IndexType.ALL
    with open(path, "xb") as handle:
        writer = McapWriter(handle, chunk_size=chunk_size, compression=CompressionType.ZSTD, index_types=indexes,
                            enable_crcs=True, enable_data_crcs=True)
        writer.start(profile="ros2" if cdr else "", library=f"forensic {__version__}")
        channels: dict[str, int] = {}
        for kind in KINDS:
            if enc is not None:
                text = enc.store.generate_msgdef(MSG_TYPES[kind], ros_version=2)[0]
                schema = writer.register_schema(MSG_TYPES[kind], "ros2msg", text.encode())
            else:
                name = MSG_TYPES[kind].rsplit("/", 1)[1]
                schema = writer.register_schema(MSG_TYPES[kind], "jsonschema",
                                                (SCHEMA_DIR / f"{name}.json").read_bytes())
            metadata = {"latched": "true"} if kind == "meta" else {}
            channels[kind] = writer.register_channel(DEFAULT_TOPICS[kind], "cdr" if cdr else "json",
                                                     schema, metadata)
        writer.add_metadata("forensic.recorder", {"tool": "forensic", "version": __version__,
                                                   "convention": "docs/v2x-log-convention.md"})
        for kind, fields in recorded_messages(trace):
            data = enc.cdr(kind, fields) if enc is not None else _json_bytes(fields)
            t = int(fields["stamp"])
            writer.add_message(channels[kind], log_time=t, data=data, publish_time=t, sequence=counts[kind])
            counts[kind] += 1
        writer.finish()


def _latched_qos() -> Qos:
    return Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
               QosTime(0, 0), QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)


def _write_ros2(trace: Trace, path: Path, storage: StoragePlugin, compact: bool, counts: Counter[str]) -> None:
    enc = _RosEncoder()
    writer = Ros2Writer(path, version=9, storage_plugin=storage)
    if compact:
        writer.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
    with writer:
        conns = {kind: writer.add_connection(DEFAULT_TOPICS[kind], MSG_TYPES[kind], typestore=enc.store,
                                             offered_qos_profiles=[_latched_qos()] if kind == "meta" else ())
                 for kind in KINDS}
        for kind, fields in recorded_messages(trace):
            writer.write(conns[kind], int(fields["stamp"]), enc.cdr(kind, fields))
            counts[kind] += 1


def _write_ros1(trace: Trace, path: Path, compact: bool, counts: Counter[str]) -> None:
    enc = _RosEncoder()
    writer = Ros1Writer(path)
    writer.set_compression(Ros1Writer.CompressionFormat.BZ2 if compact else Ros1Writer.CompressionFormat.LZ4)
    with writer:
        conns = {kind: writer.add_connection(DEFAULT_TOPICS[kind], MSG_TYPES[kind], typestore=enc.store,
                                             callerid="/forensic_recorder", latching=1 if kind == "meta" else None)
                 for kind in KINDS}
        for kind, fields in recorded_messages(trace):
            writer.write(conns[kind], int(fields["stamp"]), enc.ros1(kind, fields))
            counts[kind] += 1


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def record_trace(trace: Trace, path: Path, fmt: str | None = None, chunk_size: int = CHUNK_BYTES,
                 compact: bool = False) -> RecordSummary:
    """Write what a recorder would have logged of ``trace``.

    Args:
        trace: a trace (simulated or ingested); truth columns are ignored.
        path: the log to create; it must not exist.
        fmt: one of :data:`RECORD_FORMATS`; default from the name (:func:`record_format_for`).
        chunk_size: MCAP chunk size in bytes.
        compact: smaller files with the same messages: MCAP without message indexes, ROS 1
            bz2 chunks, ROS 2 database compressed as one zstd file.

    Returns:
        The path, format, message counts per topic and size.

    Raises:
        ConfigError: unknown format, the path exists, or the trace cannot be recorded.
    """
    path = Path(path)
    fmt = fmt or record_format_for(path)
    if fmt not in RECORD_FORMATS:
        raise ConfigError(f"unknown record format {fmt!r}; known: {', '.join(RECORD_FORMATS)}")
    if path.exists():
        raise ConfigError(f"`record` {path}: exists already; a recording is never overwritten")
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: Counter[str] = Counter()
    try:
        if fmt in ("mcap", "mcap-cdr"):
            _write_mcap(trace, path, fmt == "mcap-cdr", chunk_size, compact, counts)
        elif fmt == "ros1":
            _write_ros1(trace, path, compact, counts)
        else:
            storage = StoragePlugin.SQLITE3 if fmt == "ros2" else StoragePlugin.MCAP
            _write_ros2(trace, path, storage, compact, counts)
    except BaseException:
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        raise
    return RecordSummary(path, fmt, {DEFAULT_TOPICS[k]: counts[k] for k in KINDS}, _size(path))
