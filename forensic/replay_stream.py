"""The streamed replay: a trace file read, checked, put on the grid and replayed in bounded
pieces, with the findings and the residual series of the whole-log replay, bit for bit.

Which path a replay takes is decided by :func:`stream_reason` (docs/observer-bank.md "Speed"):

- every variant is streamed (:data:`STREAMED_VARIANTS`): the observer variants of the
  compiled kernel over chunks of grid times, the noise-aware ones (``control-residual``,
  ``combined``) segment by segment (:mod:`forensic.replay_stream_aware`);
- a trace whose rows are not in ``(vehicle, t_ns)`` order (every file this tool writes is),
  that fails a check (the whole-log reader then reports the problem, naming row and
  column), or whose thresholds must be calibrated on the log (the self-calibration
  simulates the whole log) is replayed from the whole log (:func:`forensic.replay.replay`).

How it goes, for a trace in ``(vehicle, t_ns)`` order (the rows of a vehicle together):

1. the ``vehicle``, ``t_ns`` and ``mode_ref`` columns are read in row batches, vehicle by
   vehicle: the grid (:func:`forensic.replay_grid.grid_of`) and the mode at each grid time;
2. the columns the replay reads are read again vehicle by vehicle: each vehicle is
   checked, summarised, its impairments estimated and its signals put on the grid
   (:func:`forensic.replay.vehicle_on_grid`) into a spool on disk;
3. the bank runs over chunks of :data:`CHUNK_SAMPLES` grid times, each with one sample of
   the chunk before and two after, the kernel's state carried from chunk to chunk
   (:class:`forensic.bank_kernel.KernelState`); a noise-aware variant runs over the
   segments of :func:`forensic.control_segments.segment_bounds` (each from its warm-up on,
   as the whole-log replay cuts a long log); the residual series go to the spool;
4. the findings and the residual file are built follower by follower from the spool.

What is held in memory: a few vehicles' rows of the columns read, the grid and the mode
(one int64 each per grid time), two chunks of the bank or one segment of the noise-aware
detector, two followers' series.

Both cores (docs/observer-bank.md, "Whole-process path, session 7"): numba and the variant's
kernels are loaded on a thread from the start (:mod:`forensic.kernel_warmup`); each pass reads
the next vehicle on a thread (:mod:`forensic.prefetch`; pyarrow decodes outside the
interpreter lock), and pass 2 estimates the previous vehicle's impairments on another; the
bank's next chunk is prepared while the compiled recursion advances the current one; the
residual file's next row group is built while the writer encodes the current one. Pass 2
reads ``vehicle_id`` as a dictionary column, and takes ``t_ns`` from the grid when every
vehicle is stamped at the grid's times (checked in pass 1).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, cast

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from forensic import kernel_warmup
from forensic.bank_kernel import VARIANT_CODES
from forensic.bank_types import NOISE_AWARE_VARIANTS
from forensic.errors import ConfigError
from forensic.findings import TraceFacts, _round, model_warnings, payload_column, write_findings
from forensic.memory import release_freed_memory
from forensic.observer import BankConfig, BankInputs
from forensic.prefetch import prefetched
from forensic.replay import (
    DERIVED_NOTE,
    ReplayResult,
    assumed_mode,
    modes_at,
    require_followers,
    vehicle_on_grid,
)
from forensic.replay_grid import FirstMerge, grid_of, vehicle_period
from forensic.replay_spool import CHUNK_SAMPLES, Spool, SpoolView, run_chunks
from forensic.replay_stream_aware import AWARE_VARIANTS, run_aware, run_combined_chunks
from forensic.self_calibration import (
    SelfCalibrationOptions,
    impairments_from,
    needs_calibration,
    vehicle_estimate,
)
from forensic.trace import (
    CONTRACT_COLUMNS,
    NON_NULL_COLUMNS,
    OPTIONAL_COLUMNS,
    PAYLOAD_COLUMNS,
    PLAUSIBLE_RANGES,
    payload_of,
)
from forensic.trace_values import NS_PER_S, ns_to_s

#: The variants a replay streams: those of the compiled kernel and the noise-aware ones.
STREAMED_VARIANTS = (*VARIANT_CODES, *AWARE_VARIANTS)
#: Rows per batch read from the file.
BATCH_ROWS = 1 << 16
#: Columns checked for NaN and infinite values (as :func:`forensic.trace.validate_frame`).
FLOAT_COLUMNS = ("pos_m", "speed_mps", "accel_mps2", "gap_m", "v2v_u_rx_mps2", "v2v_accel_rx_mps2",
                 "v2v_cmd_speed_rx_mps", "v2v_speed_rx_mps")


def stream_reason(config: BankConfig, calibration: SelfCalibrationOptions | None) -> str | None:
    """Why a replay with this configuration is not streamed (None: it is streamed): its
    thresholds are calibrated on the log (every variant is streamed otherwise)."""
    if config.variant not in STREAMED_VARIANTS:
        return f"variant {config.variant!r} has no streamed replay"
    if calibration is not None and calibration.policy == "calibrated" and not (
            config.J_DS is not None and config.J_IS is not None):
        return "thresholds calibrated on the log (the self-calibration simulates the whole log)"
    return None


class _Whole(Exception):
    """This trace is replayed from the whole log (the reason is the message)."""


def _by_vehicle(pf: pq.ParquetFile, columns: list[str], batch_rows: int) -> Iterator[tuple[int, pl.DataFrame]]:
    """``(vehicle, rows)`` of a file whose rows are grouped by increasing vehicle, one
    vehicle at a time, read in batches of ``batch_rows``.

    Raises:
        _Whole: a null vehicle, or rows not grouped by increasing vehicle.
    """
    pending: list[pl.DataFrame] = []
    current = -1
    for batch in _batches(pf, columns, batch_rows):
        frame = cast(pl.DataFrame, pl.from_arrow(batch))
        if frame["vehicle"].null_count():
            raise _Whole("a null vehicle")
        veh = frame["vehicle"].to_numpy().astype(np.int64)
        bounds = [0, *(np.flatnonzero(veh[1:] != veh[:-1]) + 1).tolist(), veh.size]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            v = int(veh[a])
            if v == current:
                pending.append(frame.slice(a, b - a))
                continue
            if v < current:
                raise _Whole("rows not in (vehicle, t_ns) order")
            if pending:
                yield current, pl.concat(pending, rechunk=True)
            current, pending = v, [frame.slice(a, b - a)]
    if pending:
        yield current, pl.concat(pending, rechunk=True)


def _batches(pf: pq.ParquetFile, columns: list[str], batch_rows: int) -> Iterator[Any]:
    """The file's rows of ``columns`` in order: a row group at a time, or in batches of
    ``batch_rows`` within a row group larger than 16 batches (pyarrow's batch reader over
    the whole file kept the decoded column chunks of the file it had read: 380 MB of the
    24-hour trace's 10 columns, against one row group's with this)."""
    for i in range(pf.num_row_groups):
        try:
            if pf.metadata.row_group(i).num_rows <= 16 * batch_rows:
                parts: Any = [pf.read_row_group(i, columns=columns, use_threads=False)]
            else:
                parts = pf.iter_batches(batch_size=batch_rows, row_groups=[i], columns=columns, use_threads=False)
            yield from parts
        except MemoryError:
            raise
        except Exception as err:  # a damaged file: the whole-log reader names the problem
            raise _Whole(f"row group {i}: {type(err).__name__}") from None


def _open(path: Path, read_dictionary: list[str] | None = None) -> pq.ParquetFile:
    """The file, opened for reading row groups (``read_dictionary``: columns read as
    dictionary arrays).

    Raises:
        _Whole: it does not open as Parquet (the whole-log reader names the problem).
    """
    try:
        return pq.ParquetFile(path, read_dictionary=read_dictionary)
    except MemoryError:
        raise
    except Exception as err:
        raise _Whole(f"not Parquet: {type(err).__name__}") from None


def _schema_ok(pf: pq.ParquetFile) -> list[str]:
    """The file's columns, if its contract and optional columns have their dtypes.

    Raises:
        _Whole: a missing or mistyped column, or no rows.
    """
    schema = cast(pl.DataFrame, pl.from_arrow(pf.schema_arrow.empty_table())).schema
    for name, dtype in CONTRACT_COLUMNS.items():
        if schema.get(name) != dtype:
            raise _Whole(f"column {name!r} missing or of another dtype")
    for name, dtype in OPTIONAL_COLUMNS.items():
        if name in schema and schema[name] != dtype:
            raise _Whole(f"column {name!r} of another dtype")
    if pf.metadata.num_rows == 0:
        raise _Whole("no rows")
    return list(schema)


def _problem(rows: pl.DataFrame) -> bool:
    """Whether one vehicle's rows fail a check of :func:`forensic.trace.validate_frame`."""
    exprs = [pl.col(c).null_count() > 0 for c in NON_NULL_COLUMNS]
    exprs += [(pl.col(c).is_nan() | pl.col(c).is_infinite()).any() for c in FLOAT_COLUMNS if c in rows.columns]
    exprs.append((pl.col("vehicle_id") != pl.col("vehicle_id").first()).any())
    exprs += [((pl.col(c) < lo) | (pl.col(c) > hi)).any() for c, lo, hi, _ in PLAUSIBLE_RANGES if c in rows.columns]
    return bool(rows.select(pl.any_horizontal(exprs)).item())


class _Scan:
    """Pass 1: the grid, the modes and the vehicles' times, from three columns."""

    def __init__(self, pf: pq.ParquetFile, batch_rows: int) -> None:
        times, modes = FirstMerge(), FirstMerge()
        periods = []
        self.rows = 0
        self.mode_nulls = 0
        self.vehicles: list[int] = []
        first: np.ndarray | None = None
        same = True  # every vehicle stamped at the first vehicle's times
        for v, rows in prefetched(_by_vehicle(pf, ["vehicle", "t_ns", "mode_ref"], batch_rows)):  # read ahead
            if rows["t_ns"].null_count():
                raise _Whole("a null t_ns")
            t = rows["t_ns"].to_numpy()
            if t.size > 1 and not bool(np.all(np.diff(t) > 0)):
                raise _Whole("t_ns not strictly increasing")
            self.vehicles.append(v)
            self.rows += rows.height
            self.mode_nulls += rows["mode_ref"].null_count()
            periods.append(vehicle_period(t))
            if first is None:
                first = t
            else:
                same = same and bool(np.array_equal(t, first))
            times.add(t, t)
            known = rows.filter(pl.col("mode_ref").is_not_null())
            modes.add(known["t_ns"].to_numpy(), known["mode_ref"].to_numpy().astype(np.int64))
        if self.vehicles != list(range(len(self.vehicles))):
            raise _Whole("vehicle indices with holes")
        self.union = times.result()[0]
        self.grid, self.choice = grid_of(self.union, periods)
        self.mt, self.mv = modes.result()
        #: Every vehicle's stamps are the grid's times (the usual log): pass 2 takes them from
        #: the grid instead of decoding the column again.
        self.times_are_grid = same and self.choice["kind"] == "union" and self.grid.size == self.union.size

    def mode_assumed(self, default_mode: int | None) -> dict[str, Any] | None:
        """:func:`forensic.replay.mode_assumed` from the scan."""
        if self.mt.size == 0:
            return assumed_mode(None, int(self.union.size), 0, default_mode)
        before = int(np.searchsorted(self.union, int(self.mt[0])))
        return assumed_mode(int(self.mt[0]), before, int(self.mv[0]), default_mode) if before else None


def replay_streamed(trace_path: Path, meta: dict[str, Any], config: BankConfig, default_mode: int | None,
                    calibration: SelfCalibrationOptions | None, findings_out: Path, *,
                    require_mode: bool = False, extra_inputs: list[Any] | None = None,
                    trace_sha256: Any = None, model_info: dict[str, Any] | None = None,
                    chunk_samples: int = CHUNK_SAMPLES, batch_rows: int = BATCH_ROWS) -> dict[str, Any] | None:
    """Replay a trace file in bounded pieces and write the findings and the residual series;
    None when the trace is to be replayed from the whole log (see the module's notes).

    Args:
        trace_path: the trace file; ``meta`` its checked metadata document.
        config, default_mode, calibration: as :func:`forensic.replay.replay`.
        findings_out: the findings file to write (the residual series beside it).
        require_mode: refuse a trace without ``mode_ref`` when no default mode is given.
        extra_inputs, model_info: as :func:`forensic.findings.write_findings`.
        trace_sha256: the trace's sha256, or a future of it.
        chunk_samples: grid times per chunk of the bank.
        batch_rows: rows per batch read from the file.

    Raises:
        ConfigError, ModelError: invalid configuration, as the whole-log replay.
    """
    config.validate()
    if stream_reason(config, calibration) is not None:
        return None
    warmup = kernel_warmup.start(config.variant)  # numba's first use, while the trace is read
    try:
        pf = _open(trace_path)
        columns = _schema_ok(pf)
        scan = _Scan(pf, batch_rows)
    except _Whole:
        return None
    where = trace_path
    if require_mode and default_mode is None and scan.mode_nulls == scan.rows:
        raise ConfigError(f"{trace_path}: no mode_ref in the trace (the infrastructure's mode was not "
                          "recorded) and no default mode given")
    require_followers(len(scan.vehicles), where)
    truth = config.variant == "paper-truth"
    if truth and "truth_u_mps2" not in columns:
        raise ConfigError("variant 'paper-truth' needs the true control (a simulated trace with truth_u_mps2)")
    grid = scan.grid
    mode = modes_at(scan.mt, scan.mv, grid, default_mode, where)
    unknown = sorted(set(np.unique(mode).tolist()) - set(config.model.modes))
    if unknown:
        raise ConfigError(f"{where}: column 'mode_ref' holds modes {unknown} that are not in the mode "
                          f"table {sorted(config.model.modes)} of the platoon model")
    findings_out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".forensic-replay-", dir=findings_out.parent) as folder:
        spool = Spool(Path(folder), grid.size)
        try:
            return _replay(pf, columns, scan, mode, spool, trace_path, meta, config, default_mode, calibration,
                           findings_out, extra_inputs, trace_sha256, model_info, chunk_samples, batch_rows, warmup)
        except _Whole:
            return None
        finally:
            spool.close()


def _replay(pf: pq.ParquetFile, columns: list[str], scan: _Scan, mode: np.ndarray, spool: Spool,
            trace_path: Path, meta: dict[str, Any], config: BankConfig, default_mode: int | None,
            calibration: SelfCalibrationOptions | None, findings_out: Path,
            extra_inputs: list[Any] | None, trace_sha256: Any,
            model_info: dict[str, Any] | None, chunk_samples: int, batch_rows: int,
            warmup: kernel_warmup.Warmup) -> dict[str, Any]:
    """Passes 2 to 4 of :func:`replay_streamed` (raises :class:`_Whole` to fall back)."""
    grid = scan.grid
    n1 = len(scan.vehicles)
    truth = config.variant == "paper-truth"
    for name in ("gap_m", "speed_mps", "accel_mps2", "u_rx", *(["truth_u"] if truth else [])):
        spool.create(name, n1, np.float64)
    spool.create("valid", n1, np.bool_)
    source: dict[str, Any] = {"policy": calibration.policy if calibration else "fixed", "applied": "fixed"}
    estimate = calibration is not None and calibration.policy != "fixed"
    if estimate:
        assert calibration is not None
        calibration.validate()
        if config.J_DS is not None and config.J_IS is not None:
            source["note"] = "thresholds given by the user are kept"
            estimate = False
        elif calibration.policy == "auto" and config.variant in NOISE_AWARE_VARIANTS:
            source.update(applied="derived", note=DERIVED_NOTE)  # as forensic.replay.replay
            estimate = False
    facts = _put_on_grid(pf, columns, scan, spool, config, meta, trace_path, truth, estimate, batch_rows)
    pa.default_memory_pool().release_unused()  # the rows read: not kept resident under the bank's peak
    release_freed_memory()
    if estimate:
        assert calibration is not None
        report = impairments_from(facts.pop("estimates"), calibration)[1]
        source["impairments"] = report
        if needs_calibration(report, calibration):
            raise _Whole("a noisy log: thresholds calibrated on it")
        source["note"] = "the log is as clean as a simulation: the variant's fixed thresholds"
    source["grid"] = scan.choice
    warmup.wait()
    if config.variant in NOISE_AWARE_VARIANTS:
        outputs = run_aware(spool, grid, mode, config, facts["payload_kind"])
    elif config.variant == "combined":
        outputs = run_combined_chunks(spool, grid, mode, config, facts, chunk_samples)
    else:
        outputs = run_chunks(spool, grid, mode, config, facts, chunk_samples)
    view = {name: cast(np.ndarray, SpoolView(spool, name)) for name in spool._files}
    t_s = (grid - grid[0]) / NS_PER_S
    inputs = BankInputs(t_s, view["gap_m"], view["speed_mps"], view["accel_mps2"], view["u_rx"], mode[None, :],
                        view["valid"], payload_kind=facts["payload_kind"])
    result = ReplayResult(grid, inputs, outputs, config, facts["vehicle_ids"], source, scan.mode_assumed(default_mode))
    sha = trace_sha256.result() if hasattr(trace_sha256, "result") else trace_sha256
    return write_findings(result, facts["facts"], trace_path, findings_out, extra_inputs=extra_inputs,
                          trace_sha256=sha, model_info=model_info)


def _put_on_grid(pf: pq.ParquetFile, columns: list[str], scan: _Scan, spool: Spool, config: BankConfig,
                 meta: dict[str, Any], trace_path: Path, truth: bool, estimate: bool,
                 batch_rows: int) -> dict[str, Any]:
    """Pass 2: check, summarise and estimate each vehicle, and spool its signals on the grid."""
    grid = scan.grid
    kind = payload_of(meta)["kind"]
    column = payload_column(meta, columns)
    wanted = {"t_ns", "vehicle", "vehicle_id", *NON_NULL_COLUMNS, *FLOAT_COLUMNS, "truth_v2v", "truth_v2i",
              *PAYLOAD_COLUMNS.values(), column, *(["truth_u_mps2"] if truth else [])}
    read = [c for c in columns if c in wanted and not (c == "t_ns" and scan.times_are_grid)]
    gap_ns = int(config.gap_s * NS_PER_S)
    grid_f: dict[str, np.ndarray] = {}
    ids, dt_medians, onsets = [], [], []
    estimates: list[Future[dict[str, Any] | None]] = []
    all_present, any_missing, follower_rows, follower_nulls = True, False, 0, 0
    t0 = int(scan.union[0])
    # The next vehicle's rows are read (pyarrow decodes outside the interpreter lock) and the
    # previous vehicle's impairments estimated (numpy's partitions, outside it too) while
    # this one is checked and put on the grid: at most three vehicles' rows held.
    # ``vehicle_id`` read as a dictionary column (polars: categorical): its one string per
    # row group is decoded once, not once a row (half of this pass's reading and checking).
    by_id = _open(trace_path, read_dictionary=["vehicle_id"])
    with ThreadPoolExecutor(max_workers=1) as estimator:
        for v, rows in prefetched(_by_vehicle(by_id, read, batch_rows)):
            if scan.times_are_grid:  # the stamps pass 1 read: the grid's times, checked there
                if rows.height != grid.size:
                    raise _Whole(f"vehicle {v}: rows changed between the passes")
                rows.insert_column(0, pl.Series("t_ns", grid, dtype=pl.Int64))
            if estimates and not estimates[-1].done():
                estimates[-1].result()  # one estimate pending at most
            one = _vehicle_on_spool(v, rows, grid, spool, gap_ns, kind, column, truth, t0, grid_f)
            if estimate:
                estimates.append(estimator.submit(vehicle_estimate, rows))
            del rows
            ids.append(one["id"])
            dt_medians.append(one["dt_median"])
            onsets.extend(one["onsets"])
            if v > 0:
                follower_rows += one["rows"]
                follower_nulls += one["nulls"]
                any_missing = any_missing or one["missing"]
            all_present = all_present and one["present"]
        done = [f.result() for f in estimates]
    dt = pl.Series(dt_medians, dtype=pl.Float64).drop_nulls()
    dt_med = float(cast(float, dt.median())) if len(dt) else 0.0
    has_truth = "truth_v2v" in columns
    facts = TraceFacts(trace_path, meta, NS_PER_S / dt_med if dt_med > 0 else None,
                       model_warnings(trace_path, meta, column, follower_rows > 0 and follower_nulls == follower_rows,
                                      scan.mode_nulls == scan.rows),
                       sorted(onsets, key=lambda d: (d["vehicle"], d["channel"])) if has_truth else None)
    return {"facts": facts, "vehicle_ids": ids, "estimates": done, "all_present": all_present,
            "any_missing": any_missing, "payload_kind": kind}


def _vehicle_on_spool(v: int, rows: pl.DataFrame, grid: np.ndarray, spool: Spool, gap_ns: int, kind: str,
                      column: str, truth: bool, t0: int, grid_f: dict[str, np.ndarray]) -> dict[str, Any]:
    """One vehicle of pass 2: checked, summarised, its signals put on the grid and spooled.

    Raises:
        _Whole: the vehicle fails a check (the whole-log reader names the problem).
    """
    if _problem(rows):
        raise _Whole(f"vehicle {v} fails a check")
    onsets = []
    for col, channel in (("truth_v2v", "v2v"), ("truth_v2i", "v2i")):
        if col in rows.columns:
            hit = rows.filter(pl.col(col))
            if hit.height:
                onsets.append({"vehicle": v, "channel": channel,
                               "from_s": _round(ns_to_s(int(hit["t_ns"].min()) - t0))})  # type: ignore[arg-type]
    K = grid.size
    out = {name: np.full(K, np.nan) for name in ("gap_m", "speed_mps", "accel_mps2", "u_rx")}
    out["valid"] = np.zeros(K, dtype=bool)
    if truth:
        out["truth_u"] = np.full(K, np.nan)
    vehicle_on_grid(rows, grid, gap_ns, kind, out, grid_f)
    facts = {"id": str(rows["vehicle_id"][0]), "dt_median": rows.select(pl.col("t_ns").diff().median()).item(),
             "rows": rows.height, "nulls": rows[column].null_count(), "onsets": onsets,
             "present": bool((out["valid"] & np.isfinite(out["speed_mps"]) & np.isfinite(out["accel_mps2"])).all()),
             "missing": bool(np.isnan(out["u_rx"]).any())}
    for name, values in out.items():
        spool.put(name, v, values)
    return facts
