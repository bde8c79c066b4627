"""The streamed replay reads ``vehicle_id`` as a dictionary column: a vehicle whose id changes
in a later row group still fails its check (the whole-log reader then names the problem), and
the ids in the findings are the trace's strings."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq
import pytest

from forensic.app.options import ReplayOptions
from forensic.app.pipeline import replay_trace
from forensic.errors import TraceFormatError
from forensic.profiles import builtin_profile
from forensic.replay import model_from_meta
from forensic.replay_stream import replay_streamed
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, read_metadata, write_trace


def _small_row_groups(path: Path, rows: int = 97) -> Path:
    table = pq.read_table(path)
    metadata = pq.read_metadata(path).metadata
    pq.write_table(table.replace_schema_metadata(metadata), path, row_group_size=rows)
    return path


def _trace(tmp_path: Path) -> Path:
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=20.0, rate_hz=10.0)
    return write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=2), tmp_path / "t.parquet")


def _streamed(path: Path, out: Path) -> dict | None:
    options = ReplayOptions.parse(variant="recovered-control")
    meta = read_metadata(path)
    model, info = options.platoon_model(model_from_meta(meta, path), bool((meta.get("platoon") or {}).get("model")))
    return replay_streamed(path, meta, options.bank_config(model), options.default_mode(model),
                           options.calibration(), out, extra_inputs=[], model_info=info, batch_rows=53)


def test_ids_are_the_traces_strings(tmp_path: Path) -> None:
    path = _small_row_groups(_trace(tmp_path))
    doc = _streamed(path, tmp_path / "out" / "f.json")
    assert doc is not None
    ids = pl.read_parquet(path).group_by("vehicle", maintain_order=True).agg(pl.col("vehicle_id").first())
    assert [v["id"] for v in doc["vehicles"]] == ids["vehicle_id"].to_list()
    assert all(isinstance(v["id"], str) for v in doc["vehicles"])
    assert json.loads((tmp_path / "out" / "f.json").read_text())["vehicles"][2]["id"] == ids["vehicle_id"][2]


def test_an_id_that_changes_in_a_later_row_group_fails_the_check(tmp_path: Path) -> None:
    path = _trace(tmp_path)
    frame = pl.read_parquet(path)
    t_mid = frame.filter(pl.col("vehicle") == 2)["t_ns"].median()
    frame = frame.with_columns(pl.when((pl.col("vehicle") == 2) & (pl.col("t_ns") > t_mid)).then(pl.lit("renamed"))
                               .otherwise(pl.col("vehicle_id")).alias("vehicle_id"))
    meta = read_metadata(path)
    bad = tmp_path / "bad.parquet"
    pq.write_table(Trace(frame, meta).frame.to_arrow().replace_schema_metadata(pq.read_metadata(path).metadata),
                   bad, row_group_size=97)
    assert _streamed(bad, tmp_path / "out" / "bad.json") is None  # to the whole-log reader
    with pytest.raises(TraceFormatError, match="vehicle_id"):
        replay_trace(bad, ReplayOptions.parse(variant="recovered-control"), tmp_path / "out" / "bad2.json")


def test_stamps_taken_from_the_grid_give_the_whole_logs_findings(tmp_path: Path) -> None:
    """Every vehicle on the same stamps (pass 2 then takes ``t_ns`` from the grid): the streamed
    findings and residual series are the whole-log replay's."""
    from forensic.app.pipeline import replay_trace
    from forensic.trace import read_trace

    path = _small_row_groups(_trace(tmp_path))
    options = ReplayOptions.parse(variant="recovered-control")
    streamed = replay_trace(path, options, tmp_path / "s" / "f.json").findings
    whole = replay_trace(path, options, tmp_path / "w" / "f.json", trace=read_trace(path)).findings
    for doc in (streamed, whole):
        doc.pop("generated_at")
        doc["residuals"].pop("path")
    assert streamed == whole
    a, b = (pl.read_parquet(tmp_path / d / "f.residuals.parquet") for d in ("s", "w"))
    assert a.equals(b)
