"""The residual file (forensic/residual_file.py): the Arrow row groups are the polars
pieces' (schema and values), the file reads back as the residual frame with polars and
pyarrow, its bytes are deterministic, and each column has its documented encoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from forensic import observer as ob
from forensic.profiles import builtin_profile
from forensic.replay import replay
from forensic.residual_file import (
    _residual_pieces,
    residual_frame,
    residual_tables,
    write_residual_pieces,
)
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate


@pytest.fixture(scope="module")
def results() -> dict[str, object]:
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=30.0, rate_hz=10.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    return {variant: replay(trace, ob.BankConfig(variant=variant))
            for variant in ("recovered-control", "control-residual")}


@pytest.mark.parametrize("variant", ["recovered-control", "control-residual"])
def test_tables_are_the_pieces(results: dict, variant: str) -> None:
    result = results[variant]
    tables = list(residual_tables(result, rows=100))
    pieces = list(_residual_pieces(result, rows=100))
    assert len(tables) == len(pieces) > 11
    for table, piece in zip(tables, pieces, strict=True):
        want = piece.to_arrow()
        assert table.schema == want.schema
        assert table.equals(want)
    assert any(t.column("psi_m").null_count for t in tables)  # nulls where the isolator is inactive


@pytest.mark.parametrize("variant", ["recovered-control", "control-residual"])
def test_file_reads_back_and_is_deterministic(results: dict, variant: str, tmp_path: Path) -> None:
    result = results[variant]
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    write_residual_pieces(residual_tables(result, rows=128), a, {"format": "x"})
    write_residual_pieces(residual_tables(result, rows=128), b, {"format": "x"})
    assert a.read_bytes() == b.read_bytes()
    frame = residual_frame(result)
    assert pl.read_parquet(a).equals(frame)
    assert pl.from_arrow(pq.read_table(a)).equals(frame)
    # The same file from the polars pieces: the writer takes either.
    c = tmp_path / "c.parquet"
    write_residual_pieces(_residual_pieces(result, rows=128), c, {"format": "x"})
    assert c.read_bytes() == a.read_bytes()
    meta = pq.ParquetFile(a).metadata
    assert meta.num_row_groups == len(list(residual_tables(result, rows=128)))
    names = meta.schema.names
    encodings = {names[i]: set(meta.row_group(0).column(i).encodings) for i in range(meta.num_columns)}
    assert "DELTA_BINARY_PACKED" in encodings["t_ns"]
    for name in ("t_s", "r_c", "psi_m", "r_m") + (("u_dev_mps2",) if variant == "control-residual" else ()):
        assert "BYTE_STREAM_SPLIT" in encodings[name], name
        assert "RLE_DICTIONARY" not in encodings[name], name
    for name in ("vehicle", "vehicle_id", "mode_ref"):
        assert "RLE_DICTIONARY" in encodings[name] or "PLAIN_DICTIONARY" in encodings[name], name
    assert meta.row_group(0).column(0).compression == "ZSTD"


def test_nulls_in_a_non_null_column_are_refused(results: dict, tmp_path: Path) -> None:
    piece = next(_residual_pieces(results["recovered-control"]))
    bad = piece.with_columns(pl.when(pl.col("t_s") > 1.0).then(None).otherwise(pl.col("t_s")).alias("t_s"))
    with pytest.raises(ValueError, match="t_s holds nulls"):
        write_residual_pieces([bad], tmp_path / "x.parquet", {})
    assert np.isfinite(piece["t_s"].to_numpy()).all()
