"""The common trace format: the contract between ingesters and the replayer.

A trace is a Parquet file with one row per (vehicle, sample), SI units, sorted by
``(vehicle, t_ns)``, and a JSON document in the Parquet key-value metadata under the key
``forensic.trace``. See ``docs/trace-format.md`` for the full description.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from forensic import __version__
from forensic.errors import TraceFormatError
from forensic.trace_values import (
    NS_PER_S,
    Warning,
    ns_to_s,
    s_to_ns,
    scalar_float,
    scalar_int,
    warning_records,
)

FORMAT_NAME = "forensic.trace"
FORMAT_VERSION = 2
OLDEST_READABLE_VERSION = 1
METADATA_KEY = "forensic.trace"

__all__ = ["NS_PER_S", "Trace", "Warning", "ns_to_s", "read_trace", "s_to_ns", "write_trace"]

#: Columns every trace has, with their dtypes (the contract).
CONTRACT_COLUMNS: dict[str, pl.DataType] = {
    "t_ns": pl.Int64(),
    "vehicle": pl.Int16(),
    "vehicle_id": pl.String(),
    "pos_m": pl.Float64(),
    "speed_mps": pl.Float64(),
    "accel_mps2": pl.Float64(),
    "gap_m": pl.Float64(),
    "v2v_u_rx_mps2": pl.Float64(),
    "v2i_mode_rx": pl.Int8(),
    "mode_ref": pl.Int8(),
}

#: Optional columns the project knows; their dtype is checked when present.
OPTIONAL_COLUMNS: dict[str, pl.DataType] = {
    "v2v_seq": pl.Int64(),
    "v2v_sender": pl.Int16(),
    "truth_v2v": pl.Boolean(),
    "truth_v2i": pl.Boolean(),
    "truth_u_mps2": pl.Float64(),
    "truth_mode": pl.Int8(),
    "truth_v2v_u_used_mps2": pl.Float64(),
    # Version 2: V2V payloads other than the control, and what the sender's log shows as sent.
    "v2v_accel_rx_mps2": pl.Float64(),
    "v2v_cmd_speed_rx_mps": pl.Float64(),
    "v2v_speed_rx_mps": pl.Float64(),
    "v2v_kind": pl.String(),
    "v2v_msg_key": pl.String(),
    "v2v_rx_ref": pl.String(),
    "v2v_sent_found": pl.Boolean(),
    "v2v_sent_t_ns": pl.Int64(),
    "v2v_sent_value": pl.Float64(),
    "v2v_sent_speed_mps": pl.Float64(),
    "v2v_sent_ref": pl.String(),
}

#: V2V payload kinds (metadata ``v2v_payload.kind``) and the column holding each.
PAYLOAD_COLUMNS: dict[str, str] = {"control": "v2v_u_rx_mps2", "acceleration": "v2v_accel_rx_mps2",
                                   "speed_command": "v2v_cmd_speed_rx_mps"}

#: Time constant turning a received speed command into a feed-forward acceleration,
#: ``(v2v_cmd_speed_rx_mps - v2v_speed_rx_mps) / SPEED_COMMAND_TIME_S``, s.
SPEED_COMMAND_TIME_S = 1.0


def payload_of(meta: dict[str, Any]) -> dict[str, Any]:
    """The trace's V2V payload description; ``control`` for version-1 traces and simulations.

    Returns:
        ``{"kind", "column", ...}`` with ``kind`` in :data:`PAYLOAD_COLUMNS`.
    """
    payload = meta.get("v2v_payload")
    if isinstance(payload, dict) and payload.get("kind") in PAYLOAD_COLUMNS:
        return payload
    return {"kind": "control", "column": PAYLOAD_COLUMNS["control"]}


#: Columns that must never be null.
NON_NULL_COLUMNS = ("t_ns", "vehicle", "vehicle_id", "pos_m", "speed_mps", "accel_mps2")

#: Plausible ranges (inclusive) checked on read: (column, low, high, unit).
PLAUSIBLE_RANGES = (
    ("speed_mps", -5.0, 100.0, "m/s"),
    ("accel_mps2", -50.0, 50.0, "m/s^2"),
    ("gap_m", -500.0, 20000.0, "m"),
    ("v2v_u_rx_mps2", -50.0, 50.0, "m/s^2"),
    ("v2v_accel_rx_mps2", -50.0, 50.0, "m/s^2"),
    ("v2v_cmd_speed_rx_mps", -5.0, 170.0, "m/s"),
)


@dataclass
class Trace:
    """A trace in memory.

    Attributes:
        frame: the rows, sorted by ``(vehicle, t_ns)``.
        meta: the metadata document (format, version, platoon, provenance, warnings,
            attacks, ...).
        path: where it was read from, if anywhere.
    """

    frame: pl.DataFrame
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_vehicles(self) -> int:
        return scalar_int(self.frame["vehicle"].max()) + 1 if self.frame.height else 0

    @property
    def vehicle_ids(self) -> list[str]:
        """Ids by platoon index, from the rows (the metadata's list is only a description)."""
        first = self.frame.group_by("vehicle").agg(pl.col("vehicle_id").first()).sort("vehicle")
        return first["vehicle_id"].to_list()

    @property
    def t0_ns(self) -> int:
        return scalar_int(self.frame["t_ns"].min())

    @property
    def duration_s(self) -> float:
        return ns_to_s(scalar_int(self.frame["t_ns"].max()) - self.t0_ns)

    def has_truth(self) -> bool:
        return "truth_v2v" in self.frame.columns


def new_metadata(
    vehicle_ids: list[str],
    model_json: dict[str, Any] | None,
    provenance: list[dict[str, Any]],
    warnings: list[dict[str, Any]] | None = None,
    attacks: list[dict[str, Any]] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Build a metadata document of the current format version."""
    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "tool_version": __version__,
        "platoon": {
            "vehicle_ids": list(vehicle_ids),
            "model": model_json,
            "v2v_loss_policy": "hold",
        },
        "provenance": provenance,
        "warnings": warning_records(warnings or []),
        "attacks": attacks,
    }
    if extra:
        meta.update(extra)
    return meta


def conform(frame: pl.DataFrame) -> pl.DataFrame:
    """Add missing nullable contract columns, cast to contract dtypes and sort.

    Raises:
        TraceFormatError: a column that must be present and non-null is missing.
    """
    missing = [c for c in NON_NULL_COLUMNS if c not in frame.columns]
    if missing:
        raise TraceFormatError(f"trace frame lacks required columns {missing}")
    exprs = []
    for name, dtype in CONTRACT_COLUMNS.items():
        if name in frame.columns:
            exprs.append(pl.col(name).cast(dtype))
        else:
            exprs.append(pl.lit(None, dtype=dtype).alias(name))
    for name, dtype in OPTIONAL_COLUMNS.items():
        if name in frame.columns:
            exprs.append(pl.col(name).cast(dtype))
    others = [c for c in frame.columns if c not in CONTRACT_COLUMNS and c not in OPTIONAL_COLUMNS]
    return frame.select(exprs + [pl.col(c) for c in others]).sort(["vehicle", "t_ns"])


def write_trace(trace: Trace, path: str | os.PathLike[str]) -> Path:
    """Validate and write a trace as Parquet with its metadata.

    Raises:
        TraceFormatError: the trace does not validate.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame = conform(trace.frame)
    validate_frame(frame, str(out))
    meta = dict(trace.meta)
    meta.setdefault("format", FORMAT_NAME)
    meta.setdefault("version", FORMAT_VERSION)
    frame.write_parquet(
        out,
        compression="zstd",
        statistics=True,
        metadata={METADATA_KEY: json.dumps(meta, sort_keys=True, allow_nan=False)},
    )
    return out


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check the metadata document of a trace file.

    Raises:
        TraceFormatError: not a Parquet file, no metadata, wrong format or version.
    """
    p = Path(path)
    if not p.is_file():
        if os.path.lexists(p) and not p.is_dir():
            raise TraceFormatError(f"{p}: not a regular file (a FIFO, device or socket); never read")
        if p.is_dir():
            raise TraceFormatError(f"{p}: is a folder, expected a trace file (TRACE.parquet; `forensic ingest` "
                                   "makes one from a log or a folder of logs)")
        raise TraceFormatError(f"{p}: no such trace file")
    try:
        kv = pq.read_metadata(p).metadata or {}
    except MemoryError:  # a memory limit, not a damaged file (pyarrow's ArrowMemoryError is one)
        raise
    except Exception as err:  # pyarrow raises several types for non-Parquet input
        raise TraceFormatError(f"{p}: not a Parquet trace ({type(err).__name__}: {err})") from None
    raw = kv.get(METADATA_KEY.encode())
    if raw is None:
        raise TraceFormatError(f"{p}: Parquet file has no '{METADATA_KEY}' metadata; not a trace")
    try:
        meta = json.loads(raw)
    except ValueError as err:  # JSONDecodeError, or bytes that are not UTF-8
        raise TraceFormatError(f"{p}: metadata is not valid JSON ({err})") from None
    if not isinstance(meta, dict):
        raise TraceFormatError(f"{p}: metadata is a JSON {type(meta).__name__}, expected an object")
    if meta.get("format") != FORMAT_NAME:
        raise TraceFormatError(f"{p}: metadata format is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    for key, kind, label in (("platoon", dict, "an object"), ("provenance", list, "a list"),
                             ("warnings", list, "a list"), ("attacks", list, "a list or null")):
        if key in meta and meta[key] is not None and not isinstance(meta[key], kind):
            raise TraceFormatError(f"{p}: metadata field {key!r} is a JSON {type(meta[key]).__name__}, expected {label}")
    version = meta.get("version")
    if not isinstance(version, int) or not OLDEST_READABLE_VERSION <= version <= FORMAT_VERSION:
        raise TraceFormatError(
            f"{p}: trace format version {version!r} is not readable "
            f"(this tool reads {OLDEST_READABLE_VERSION}..{FORMAT_VERSION})"
        )
    return meta


def read_trace(path: str | os.PathLike[str]) -> Trace:
    """Read and validate a trace file.

    Raises:
        TraceFormatError: the file is not a valid trace (message names file and place).
    """
    p = Path(path)
    meta = read_metadata(p)
    try:
        frame = pl.read_parquet(p, glob=False)  # a path holding [ or * is a name, not a pattern
    except MemoryError:
        raise
    except Exception as err:
        raise TraceFormatError(f"{p}: cannot read Parquet rows ({type(err).__name__}: {err})") from None
    # Any row order is accepted (files from DuckDB or pyarrow need not be sorted); messages
    # give the file's own row numbers.
    if "vehicle" not in frame.columns or "t_ns" not in frame.columns:
        validate_frame(frame, str(p))  # raises: a contract column is missing
    if _sorted_by_vehicle_time(frame):  # the usual file: no reordered copy (half the memory)
        validate_frame(frame, str(p))
        return Trace(frame, meta, p)
    frame = frame.with_row_index("__file_row").sort(["vehicle", "t_ns"], maintain_order=True)
    validate_frame(frame, str(p), row_col="__file_row")
    return Trace(frame.drop("__file_row"), meta, p)


def _sorted_by_vehicle_time(frame: pl.DataFrame) -> bool:
    """The rows are already in ``(vehicle, t_ns)`` order (sorting would leave them as they
    are, so the file's row numbers are the positions)."""
    if frame.height < 2:
        return True
    dv = pl.col("vehicle").cast(pl.Int64).diff()
    ok = frame.select(((dv > 0) | ((dv == 0) & (pl.col("t_ns").diff() >= 0))).all().alias("ok"))
    return bool(ok["ok"][0])


def _indexed(frame: pl.DataFrame, row_col: str | None) -> pl.DataFrame:
    """The frame with an ``index`` column: the file's row numbers (``row_col``) or positions."""
    if row_col is None:
        return frame.with_row_index()
    return frame.with_columns(pl.col(row_col).alias("index"))


def _grouped_by_vehicle(frame: pl.DataFrame) -> bool:
    """Each vehicle's rows are together, vehicles in increasing order (a trace read from a
    file or written by this tool)."""
    veh = frame["vehicle"].to_numpy()
    return bool(np.all(np.diff(veh.astype(np.int64)) >= 0))


def _first_row(rows: pl.DataFrame) -> dict[str, Any] | None:
    return rows.row(0, named=True) if rows.height else None


def _first_other_id(frame: pl.DataFrame) -> dict[str, Any] | None:
    """The first row (frame order) whose ``vehicle_id`` differs from its vehicle's first,
    as ``{"vehicle", "vehicle_id", "index"}``, over a frame grouped by vehicle: one vehicle's
    rows at a time (zero-copy slices), so the check holds no column of the log's length."""
    start = 0
    for _, rows in vehicle_rows(frame.select("vehicle", "vehicle_id")):
        ids = rows["vehicle_id"]
        other = (ids != ids[0]).arg_true()
        if other.len():
            k = int(other[0])
            return {"vehicle": int(rows["vehicle"][k]), "vehicle_id": ids[k], "index": start + k}
        start += rows.height
    return None


def _first_unordered(frame: pl.DataFrame) -> dict[str, Any] | None:
    """The first row (frame order) whose ``t_ns`` is not after the previous row of the same
    vehicle, as ``{"vehicle", "t_ns", "index"}``, over a frame grouped by vehicle."""
    veh = frame["vehicle"].to_numpy()
    t = frame["t_ns"].to_numpy()
    bad = np.flatnonzero((veh[1:] == veh[:-1]) & (t[1:] <= t[:-1]))
    if bad.size == 0:
        return None
    k = int(bad[0]) + 1
    return {"vehicle": int(veh[k]), "t_ns": int(t[k]), "index": k}


def vehicle_rows(frame: pl.DataFrame) -> Iterator[tuple[int, pl.DataFrame]]:
    """``(vehicle index, rows)`` per vehicle in the frame's order of first appearance; rows
    are zero-copy slices when the frame is grouped by vehicle (a trace read from a file
    always is), else partitions."""
    veh = frame["vehicle"].to_numpy()
    if veh.size and bool(np.all(np.diff(veh.astype(np.int64)) >= 0)):
        starts = np.flatnonzero(np.concatenate([[True], veh[1:] != veh[:-1]]))
        ends = np.concatenate([starts[1:], [veh.size]])
        for a, b in zip(starts, ends, strict=True):
            yield int(veh[a]), frame.slice(int(a), int(b - a))
        return
    for key, rows in frame.partition_by("vehicle", as_dict=True, maintain_order=True).items():
        yield int(key[0]) if isinstance(key, tuple) else int(key), rows


def validate_frame(frame: pl.DataFrame, where: str, row_col: str | None = None) -> None:
    """Check columns, dtypes, nulls, NaN, vehicle numbering, time order and ranges.

    ``row_col`` names a column holding the file's row numbers, for messages about a frame
    that was reordered after reading.

    Raises:
        TraceFormatError: the first problem found, naming ``where``, column and row.
    """
    for name, dtype in CONTRACT_COLUMNS.items():
        if name not in frame.columns:
            raise TraceFormatError(f"{where}: missing contract column {name!r}")
        if frame.schema[name] != dtype:
            raise TraceFormatError(
                f"{where}: column {name!r} has dtype {frame.schema[name]}, expected {dtype}"
            )
    for name, dtype in OPTIONAL_COLUMNS.items():
        if name in frame.columns and frame.schema[name] != dtype:
            raise TraceFormatError(
                f"{where}: column {name!r} has dtype {frame.schema[name]}, expected {dtype}"
            )
    if frame.height == 0:
        raise TraceFormatError(f"{where}: trace has no rows")
    for name in NON_NULL_COLUMNS:
        nulls = frame[name].null_count()
        if nulls:
            row = int(_indexed(frame, row_col).filter(pl.col(name).is_null())["index"][0])
            raise TraceFormatError(f"{where}: column {name!r} has {nulls} nulls (first at row {row})")
    for name in ("pos_m", "speed_mps", "accel_mps2", "gap_m", "v2v_u_rx_mps2", "v2v_accel_rx_mps2",
                 "v2v_cmd_speed_rx_mps", "v2v_speed_rx_mps"):
        if name not in frame.columns:
            continue
        bad = _indexed(frame, row_col).filter(pl.col(name).is_nan() | pl.col(name).is_infinite())
        if bad.height:
            raise TraceFormatError(
                f"{where}: column {name!r} has {bad.height} NaN or infinite values (first at row {bad['index'][0]})"
            )
    vehicles = frame["vehicle"].unique().sort().to_list()
    if vehicles != list(range(len(vehicles))):
        raise TraceFormatError(
            f"{where}: column 'vehicle': indices must be 0..n without holes (0 = leader), "
            f"got {vehicles}"
        )
    grouped = row_col is None and _grouped_by_vehicle(frame)
    r = _first_other_id(frame) if grouped else _first_row(_indexed(frame, row_col).filter(
        pl.col("vehicle_id") != pl.col("vehicle_id").first().over("vehicle")))
    if r is not None:
        raise TraceFormatError(
            f"{where}: column 'vehicle_id': vehicle {r['vehicle']} has more than one vehicle_id "
            f"({r['vehicle_id']!r} at row {r['index']})"
        )
    r = _first_unordered(frame) if grouped else _first_row(_indexed(frame, row_col).with_columns(
        (pl.col("t_ns").diff().over("vehicle")).alias("dt")
    ).filter(pl.col("dt") <= 0))
    if r is not None:
        raise TraceFormatError(
            f"{where}: t_ns not strictly increasing for vehicle {r['vehicle']} at row {r['index']} "
            f"(t_ns={r['t_ns']}); sort and de-duplicate first"
        )
    for name, low, high, unit in PLAUSIBLE_RANGES:
        if name not in frame.columns:
            continue
        bad = _indexed(frame, row_col).filter((pl.col(name) < low) | (pl.col(name) > high))
        if bad.height:
            r = bad.row(0, named=True)
            raise TraceFormatError(
                f"{where}: column {name!r} value {r[name]} at row {r['index']} is outside the "
                f"plausible range [{low}, {high}] {unit}"
            )


def summarize(trace: Trace) -> dict[str, Any]:
    """A JSON-ready summary of a trace (what ``forensic inspect`` prints)."""
    frame = trace.frame
    aggs = [
        pl.col("vehicle").first(),
        pl.col("vehicle_id").first(),
        pl.len().alias("samples"),
        pl.col("t_ns").min().alias("t_first_ns"),
        pl.col("t_ns").max().alias("t_last_ns"),
        pl.col("t_ns").diff().median().alias("dt_median_ns"),
        pl.col("speed_mps").max().alias("speed_max_mps"),
        pl.col("gap_m").min().alias("gap_min_m"),
        pl.col("v2v_u_rx_mps2").is_not_null().sum().alias("v2v_messages"),
    ]
    # One vehicle at a time over zero-copy slices: the temporaries are one vehicle's, not
    # the log's (a grouped aggregation of a day-long log took 600 MB).
    cols = frame.select("vehicle", "vehicle_id", "t_ns", "speed_mps", "gap_m", "v2v_u_rx_mps2")
    per_vehicle = pl.concat([rows.select(aggs) for _, rows in vehicle_rows(cols)]).sort("vehicle")
    dt_med = per_vehicle["dt_median_ns"].drop_nulls()
    dt = scalar_float(dt_med.median()) if len(dt_med) else 0.0
    rate = NS_PER_S / dt if dt > 0 else None
    vehicles = []
    for r in per_vehicle.iter_rows(named=True):
        vehicles.append(
            {
                "index": r["vehicle"],
                "id": r["vehicle_id"],
                "samples": r["samples"],
                "start_s": ns_to_s(r["t_first_ns"] - trace.t0_ns),
                "end_s": ns_to_s(r["t_last_ns"] - trace.t0_ns),
                "speed_max_mps": r["speed_max_mps"],
                "gap_min_m": r["gap_min_m"],
                "v2v_messages": r["v2v_messages"],
            }
        )
    truth = None
    if trace.has_truth():
        truth = []
        for col, channel in (("truth_v2v", "v2v"), ("truth_v2i", "v2i")):
            hit = (
                frame.filter(pl.col(col))
                .group_by("vehicle")
                .agg(pl.col("t_ns").min())
                .sort("vehicle")
            )
            for r in hit.iter_rows(named=True):
                truth.append(
                    {"vehicle": r["vehicle"], "channel": channel,
                     "from_s": ns_to_s(r["t_ns"] - trace.t0_ns)}
                )
    return {
        "path": str(trace.path) if trace.path else None,
        "format": trace.meta.get("format"),
        "version": trace.meta.get("version"),
        "rows": frame.height,
        "n_vehicles": trace.n_vehicles,
        "vehicle_ids": trace.vehicle_ids,
        "t0_ns": trace.t0_ns,
        "duration_s": trace.duration_s,
        "sample_rate_hz": rate,
        "columns": frame.columns,
        "vehicles": vehicles,
        "provenance": trace.meta.get("provenance", []),
        "warnings": trace.meta.get("warnings") or [],
        "attacks": trace.meta.get("attacks"),
        "truth_attack_onsets": truth,
    }
