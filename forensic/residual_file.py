"""The residual series' file (docs/findings-format.md, ``*.residuals.parquet``): its rows,
built one row group at a time, and its writer.

:func:`residual_tables` builds each row group as an Arrow table straight from the bank's
arrays (the same schema and values as :func:`residual_frame`'s polars frames, tested),
without polars' per-piece expressions. :func:`write_residual_pieces` writes them with
encodings chosen per column (docs/findings-format.md): dictionary pages only for the columns
that repeat (``vehicle``, ``vehicle_id``, ``mode_ref``), delta encoding for the increasing
``t_ns``, byte-stream-split for the float columns, all zstd-compressed. Dictionary pages for
the float columns, as pyarrow would try by default, cost most of the writing time and made
the file larger (each column falls back to plain pages once its dictionary is full).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import polars as pl

if TYPE_CHECKING:
    import pyarrow as pa

    from forensic.replay import ReplayResult

RESIDUALS_KEY = "forensic.residuals"

#: Residual columns that are never null (declared non-nullable in the Parquet schema).
NON_NULL_COLUMNS = ("t_ns", "t_s", "vehicle", "vehicle_id", "v2x_flag", "v2i_flag", "mode_ref", "valid")
#: The residual series' declared sort order.
SORTED_BY = ("vehicle", "t_ns")


def _series(result: ReplayResult) -> tuple[np.ndarray, np.ndarray]:
    """``(r_c, psi_m)``, each (1, K, n): a replay always keeps its series.

    Raises:
        ValueError: the replay was run without series (a programming error).
    """
    out = result.outputs
    if out.r_c is None or out.psi_m is None:
        raise ValueError("findings need the residual series; replay with series kept")
    return out.r_c, out.psi_m


#: Rows per row group of the residual file: the series is built and written one row group
#: at a time, so writing it needs memory for one group, not for the whole table.
ROW_GROUP_ROWS = 1 << 20


class _RowGroup(NamedTuple):
    """One row group's slices of the bank's arrays: follower ``j`` (0-based), samples
    ``k0:k1``; ``r_m`` and ``deviation`` None where the replay has none."""

    vehicle: int
    vehicle_id: str
    t_ns: np.ndarray
    t_s: np.ndarray
    r_m: np.ndarray | None
    r_c: np.ndarray
    psi: np.ndarray
    v2x_flag: np.ndarray
    v2i_flag: np.ndarray
    mode: np.ndarray
    valid: np.ndarray
    deviation: np.ndarray | None


def _row_groups(result: ReplayResult, rows: int) -> Iterator[_RowGroup]:
    """The residual series' row groups in file order (follower, then time), at most ``rows``
    rows each."""
    out = result.outputs
    cfg = result.config
    r_c_all, psi_all = _series(result)
    K, n = r_c_all.shape[1], r_c_all.shape[2]
    t_s = np.asarray(result.inputs.t_s, dtype=np.float64)
    t_ns = np.asarray(result.t_ns, dtype=np.int64)
    mode = result.inputs.mode[0].astype(np.int8)
    step = max(1, min(K, rows))
    for j in range(n):
        vid = str(result.vehicle_ids[j + 1])
        for k0 in range(0, K, step):
            k1 = min(k0 + step, K)
            r_c = np.asarray(r_c_all[0, k0:k1, j], dtype=np.float64)
            psi = np.asarray(psi_all[0, k0:k1, j], dtype=np.float64)
            yield _RowGroup(
                j + 1, vid, t_ns[k0:k1], t_s[k0:k1],
                out.r_m[0, k0:k1, j] if out.r_m is not None else None, r_c, psi,
                np.nan_to_num(r_c, nan=-1.0) > cfg.j_ds, np.nan_to_num(np.abs(psi), nan=-1.0) > cfg.j_is,
                mode[k0:k1], np.asarray(out.valid[0, k0:k1, j], dtype=bool),
                out.deviation_mps2[0, k0:k1, j] if out.deviation_mps2 is not None else None)


def _residual_pieces(result: ReplayResult, rows: int = ROW_GROUP_ROWS) -> Iterator[pl.DataFrame]:
    """The residual series in file order (follower, then time), at most ``rows`` rows a piece."""
    for g in _row_groups(result, rows):
        m = g.r_c.size
        frame = pl.DataFrame({
            "t_ns": g.t_ns,
            "t_s": g.t_s,
            "vehicle": np.full(m, g.vehicle, dtype=np.int16),
            "r_m": g.r_m if g.r_m is not None else np.full(m, np.nan),
            "r_c": g.r_c,
            "psi_m": g.psi,
            "v2x_flag": g.v2x_flag,
            "v2i_flag": g.v2i_flag,
            "mode_ref": g.mode,
            "valid": g.valid,
        }).with_columns(pl.repeat(g.vehicle_id, m, dtype=pl.String).alias("vehicle_id"))
        if g.deviation is not None:
            frame = frame.with_columns(pl.Series("u_dev_mps2", g.deviation).fill_nan(None))
        yield frame.with_columns(pl.col("r_m").fill_nan(None), pl.col("r_c").fill_nan(None),
                                 pl.col("psi_m").fill_nan(None))


#: Columns written with dictionary pages (the others: none); the increasing ``t_ns`` is
#: delta-encoded and the float columns byte-stream-split (docs/findings-format.md).
DICTIONARY_COLUMNS = ("vehicle", "vehicle_id", "mode_ref")
FLOAT_COLUMNS = ("t_s", "r_m", "r_c", "psi_m", "u_dev_mps2")


def _nullable(x: np.ndarray) -> pa.Array:
    import pyarrow as pa

    x = np.ascontiguousarray(x, dtype=np.float64)
    nan = np.isnan(x)
    return pa.array(x, mask=nan) if nan.any() else pa.array(x)


def _repeated(text: str, n: int) -> pa.Array:
    """``n`` copies of ``text`` as an Arrow large string array (polars' string type)."""
    import pyarrow as pa

    raw = text.encode()
    offsets = np.arange(n + 1, dtype=np.int64) * len(raw)
    return pa.LargeStringArray.from_buffers(n, pa.py_buffer(offsets), pa.py_buffer(raw * n))


def residual_tables(result: ReplayResult, rows: int = ROW_GROUP_ROWS) -> Iterator[pa.Table]:
    """:func:`_residual_pieces` as Arrow tables (the same columns, types and values)."""
    import pyarrow as pa

    for g in _row_groups(result, rows):
        m = g.r_c.size
        columns = {
            "t_ns": pa.array(g.t_ns),
            "t_s": pa.array(g.t_s),
            "vehicle": pa.array(np.full(m, g.vehicle, dtype=np.int16)),
            "r_m": _nullable(g.r_m) if g.r_m is not None else pa.nulls(m, pa.float64()),
            "r_c": _nullable(g.r_c),
            "psi_m": _nullable(g.psi),
            "v2x_flag": pa.array(g.v2x_flag),
            "v2i_flag": pa.array(g.v2i_flag),
            "mode_ref": pa.array(g.mode),
            "valid": pa.array(g.valid),
            "vehicle_id": _repeated(g.vehicle_id, m),
        }
        if g.deviation is not None:
            columns["u_dev_mps2"] = _nullable(g.deviation)
        yield pa.table(columns)


def residual_frame(result: ReplayResult) -> pl.DataFrame:
    """The residual series (docs/findings-format.md), one row per (follower, sample).

    Sorted by ``(vehicle, t_ns)``; ``vehicle_id`` is the follower's id as in the trace.
    """
    return pl.concat(list(_residual_pieces(result)))


def write_residuals(frame: pl.DataFrame, path: str | os.PathLike[str], meta: dict[str, Any]) -> Path:
    """Write the residual series as Parquet: non-null columns declared non-nullable,
    the sort order ``(vehicle, t_ns)`` declared, ``meta`` under ``forensic.residuals``.

    Raises:
        ValueError: a column declared non-null holds a null (a bug, never input).
    """
    return write_residual_pieces([frame], path, meta)


def write_residual_pieces(pieces: Iterable[pl.DataFrame | pa.Table], path: str | os.PathLike[str],
                          meta: dict[str, Any]) -> Path:
    """:func:`write_residuals` from pieces of the series in file order (polars frames or
    Arrow tables), one row group at a time (pyarrow's ``ParquetWriter``): memory for one
    piece, not for the whole series. The columns' encodings: see the module's docstring.

    Raises:
        ValueError: a column declared non-null holds a null (a bug, never input).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(path)
    writer = None
    try:
        for piece in pieces:
            table = piece.to_arrow() if isinstance(piece, pl.DataFrame) else piece
            fields = [f.with_nullable(f.name not in NON_NULL_COLUMNS) for f in table.schema]
            schema = pa.schema(fields, metadata={RESIDUALS_KEY.encode(): json.dumps(meta, sort_keys=True).encode()})
            for name in NON_NULL_COLUMNS:
                if table.column(name).null_count:
                    raise ValueError(f"residual column {name} holds nulls")
            table = pa.Table.from_arrays(table.columns, schema=schema)
            if writer is None:
                sorting = [pq.SortingColumn(table.schema.get_field_index(c)) for c in SORTED_BY]
                names = table.schema.names
                writer = pq.ParquetWriter(
                    out, table.schema, compression="zstd", sorting_columns=sorting,
                    use_dictionary=[c for c in DICTIONARY_COLUMNS if c in names],
                    column_encoding={"t_ns": "DELTA_BINARY_PACKED",
                                     **{c: "BYTE_STREAM_SPLIT" for c in FLOAT_COLUMNS if c in names}})
            writer.write_table(table)
    finally:
        if writer is not None:
            writer.close()
    return out


