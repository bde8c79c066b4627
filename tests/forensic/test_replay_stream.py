"""The streamed replay against the whole-log replay: the same findings (JSON apart from
``generated_at`` and the residual file's name) and the same residual series, on traces cut
into several chunks with a data gap, a headway dropout, a mode change at a chunk edge and lost
V2V messages; and the dispatch to the whole-log path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from forensic.app.options import ReplayOptions
from forensic.app.pipeline import replay_trace
from forensic.errors import TraceFormatError
from forensic.profiles import builtin_profile
from forensic.replay import model_from_meta
from forensic.replay_stream import STREAMED_VARIANTS, replay_streamed
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate
from forensic.trace import Trace, read_metadata, read_trace, write_trace

CHUNK = 50  # grid points per chunk: the 10 Hz grid's chunk edges at 5 s, 10 s, ...


def _trace(tmp_path: Path, name: str = "t.parquet") -> Path:
    """A one-minute paper-v2x-mixed drive (detections and isolations) with a data gap of
    vehicle 3 from 15 s (a chunk edge) to 18 s, a headway dropout of vehicle 5, a mode
    change at 10 s (a chunk edge), 30 % of the followers' V2V messages lost."""
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=60.0, rate_hz=10.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=3)
    f = trace.frame
    t0 = int(f["t_ns"].min())
    rel = pl.col("t_ns") - t0
    rng = np.random.default_rng(0)
    f = (f.filter(~((pl.col("vehicle") == 3) & (rel >= 15_000_000_000) & (rel < 18_000_000_000)))
         .with_columns(pl.when(rel >= 10_000_000_000).then(pl.lit(2, dtype=pl.Int8))
                       .otherwise(pl.col("mode_ref")).alias("mode_ref")))
    lost = pl.Series(rng.random(f.height) < 0.3)
    f = f.with_columns(
        pl.when((pl.col("vehicle") > 0) & lost).then(None).otherwise(pl.col("v2v_u_rx_mps2")).alias("v2v_u_rx_mps2"),
        pl.when((pl.col("vehicle") == 5) & (rel >= 30_000_000_000) & (rel < 32_000_000_000)).then(None)
        .otherwise(pl.col("gap_m")).alias("gap_m"))
    return write_trace(Trace(f, trace.meta), tmp_path / name)


def _streamed(path: Path, options: ReplayOptions, out: Path, chunk: int = CHUNK, batch_rows: int = 97) -> dict | None:
    meta = read_metadata(path)
    model, info = options.platoon_model(model_from_meta(meta, path), bool((meta.get("platoon") or {}).get("model")))
    return replay_streamed(path, meta, options.bank_config(model), options.default_mode(model), options.calibration(),
                           out, extra_inputs=[], model_info=info, chunk_samples=chunk, batch_rows=batch_rows)


def _same(whole: Path, streamed: Path) -> None:
    a, b = (json.loads(p.read_text()) for p in (whole, streamed))
    for doc in (a, b):
        doc.pop("generated_at")
        doc["residuals"].pop("path")
    assert a == b
    ra = pq.read_table(whole.with_name(whole.stem + ".residuals.parquet"))
    rb = pq.read_table(streamed.with_name(streamed.stem + ".residuals.parquet"))
    assert ra.equals(rb)  # every value, exactly (the sha256 in the findings says the same of the bytes)


@pytest.mark.parametrize("variant", STREAMED_VARIANTS)
def test_streamed_replay_equals_the_whole_log(tmp_path: Path, variant: str) -> None:
    path = _trace(tmp_path)
    options = ReplayOptions.parse(variant=variant)
    whole = tmp_path / "whole" / "f.json"
    replay_trace(path, options, whole, trace=read_trace(path))
    streamed = tmp_path / "streamed" / "f.json"
    assert _streamed(path, options, streamed) is not None
    _same(whole, streamed)
    doc = json.loads(whole.read_text())
    kinds = {e["type"] for v in doc["vehicles"] for e in v["events"]}
    assert "data_gap" in kinds and doc["summary"]["v2x_detected"]  # the cases the fixture is for
    assert not list(streamed.parent.glob(".forensic-replay-*"))  # the spool is removed


@pytest.mark.parametrize("loss", ["either", "drop"])
def test_streamed_replay_under_each_loss_policy_and_chunk_size(tmp_path: Path, loss: str) -> None:
    path = _trace(tmp_path)
    options = ReplayOptions.parse(variant="recovered-control", v2v_loss=loss, isolator_start="measured")
    whole = tmp_path / "whole.json"
    replay_trace(path, options, whole, trace=read_trace(path))
    for chunk in (2, 7, 600, 601, 10_000):
        streamed = tmp_path / f"s{chunk}" / "f.json"
        assert _streamed(path, options, streamed, chunk=chunk, batch_rows=10_000) is not None
        _same(whole, streamed)


def test_forensic_replay_streams_every_variant(tmp_path: Path) -> None:
    path = _trace(tmp_path)
    for variant, streamed in (("recovered-control", True), ("control-residual", True), ("combined", True)):
        options = ReplayOptions.parse(variant=variant)
        assert (_streamed(path, options, tmp_path / variant / "f.json") is not None) is streamed
        whole = tmp_path / f"{variant}-whole.json"
        replay_trace(path, options, whole, trace=read_trace(path))
        cli = tmp_path / f"{variant}-cli.json"
        replay_trace(path, options, cli)  # what `forensic replay` runs: the dispatch by variant
        _same(whole, cli)


def test_an_unsorted_or_failing_trace_takes_the_whole_log_path(tmp_path: Path) -> None:
    path = _trace(tmp_path)
    options = ReplayOptions.parse(variant="recovered-control")
    table = pq.read_table(path).replace_schema_metadata(pq.read_metadata(path).metadata)
    shuffled = tmp_path / "shuffled.parquet"
    pq.write_table(table.take(np.random.default_rng(1).permutation(table.num_rows)), shuffled)
    assert _streamed(shuffled, options, tmp_path / "a" / "f.json") is None
    whole = tmp_path / "whole.json"
    replay_trace(path, options, whole, trace=read_trace(path))
    cli = tmp_path / "cli.json"
    replay_trace(shuffled, options, cli)
    a, b = (json.loads(p.read_text()) for p in (whole, cli))
    assert a["vehicles"] == b["vehicles"] and a["summary"] == b["summary"]
    # A NaN speed: the whole-log reader's message, naming the file, column and row.
    speed = table.column("speed_mps").to_numpy().copy()
    speed[1234] = np.nan
    bad = tmp_path / "bad.parquet"
    pq.write_table(table.set_column(table.schema.get_field_index("speed_mps"), "speed_mps", [speed]), bad)
    assert _streamed(bad, options, tmp_path / "b" / "f.json") is None
    with pytest.raises(TraceFormatError, match=r"bad.parquet: column 'speed_mps' has 1 NaN .*row 1234"):
        replay_trace(bad, options, tmp_path / "c.json")


def jittered_heterogeneous_trace() -> Trace:
    """A 40 s, 10 Hz paper-v2x-mixed drive with +-5 ms stamp jitter and a follower law per
    vehicle (the heterogeneous bank's model); vehicle 9 from 5 s on, vehicle 7 gone after 30 s."""
    from dataclasses import replace

    from tests.forensic.test_bank_heterogeneous import heterogeneous_model

    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=40.0, rate_hz=10.0)
    sc = replace(sc, model=heterogeneous_model(), impairments=replace(sc.impairments, jitter_s=0.005))
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=1)
    f = trace.frame
    rel = pl.col("t_ns") - int(f["t_ns"].min())
    return Trace(f.filter(~((pl.col("vehicle") == 9) & (rel < 5_000_000_000))
                          & ~((pl.col("vehicle") == 7) & (rel > 30_000_000_000))), trace.meta)


def test_streamed_replay_of_a_jittered_heterogeneous_platoon_with_a_late_and_a_leaving_vehicle(tmp_path: Path) -> None:
    """The regular grid of a jittered log, a follower law per vehicle, vehicle 9 from 5 s on,
    vehicle 7 gone after 30 s; then the same log without mode_ref, replayed with a mode."""
    trace = jittered_heterogeneous_trace()
    f = trace.frame
    path = write_trace(trace, tmp_path / "het.parquet")
    no_mode = write_trace(Trace(f.with_columns(pl.lit(None, dtype=pl.Int8).alias("mode_ref")), trace.meta),
                          tmp_path / "nomode.parquet")
    for p, options in ((path, ReplayOptions.parse(variant="paper")), (path, ReplayOptions.parse(variant="recovered-control")),
                       (no_mode, ReplayOptions.parse(variant="measured-inputs", mode="1"))):
        whole = tmp_path / f"{p.stem}-{options.variant}" / "whole.json"
        replay_trace(p, options, whole, trace=read_trace(p))
        streamed = whole.with_name("streamed.json")
        assert _streamed(p, options, streamed, chunk=33) is not None
        _same(whole, streamed)
        doc = json.loads(whole.read_text())
        assert doc["config"]["thresholds_source"]["grid"]["kind"] == "regular"
        assert any(e["type"] == "left_platoon" for e in doc["vehicles"][7]["events"])


def test_a_damaged_trace_file_gives_the_whole_log_readers_error(tmp_path: Path) -> None:
    path = _trace(tmp_path)
    data = bytearray(path.read_bytes())
    meta = pq.read_metadata(path)
    chunk = meta.row_group(0).column(meta.schema.to_arrow_schema().get_field_index("t_ns"))
    start = chunk.data_page_offset
    data[start:start + chunk.total_compressed_size] = bytes(chunk.total_compressed_size)  # t_ns pages zeroed
    bad = tmp_path / "damaged.parquet"
    bad.write_bytes(bytes(data))
    options = ReplayOptions.parse(variant="recovered-control")
    assert _streamed(bad, options, tmp_path / "a" / "f.json") is None
    with pytest.raises(TraceFormatError) as whole:
        read_trace(bad)
    with pytest.raises(TraceFormatError) as streamed:
        replay_trace(bad, options, tmp_path / "b.json")
    assert str(streamed.value) == str(whole.value) and "damaged.parquet" in str(whole.value)
