"""Hostile input (issue 15): each class is built here, small and seeded, and its outcome
asserted: a one-line IngestError naming the file and place, or a counted, located warning;
never a hang, a traceback or a silent loss, and the input's bytes, size and mtime unchanged.
bench/hostile.py runs the larger campaign."""

from __future__ import annotations

import os
import random
import struct
import sys
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from forensic.cli import app
from forensic.errors import ConfigError, IngestError
from forensic.replay import mode_assumed
from forensic.trace import Trace
from ingest.limits import Limits, limits_from
from ingest.record import record_trace
from ingest.registry import IngestOptions, ingest_sources, load_all
from tests.ingest import _hostile as h
from tests.ingest._v2x import assert_contract_equal, message_count, time_limit, tiny_trace

ROOT = Path(__file__).resolve().parents[2]
EPA = ROOT / "samples" / "epa" / "synurb.txt"
NGSIM = ROOT / "samples" / "ngsim" / "trajectories-excerpt.csv"


def _stat(path: Path) -> dict[str, tuple[int, int, bytes]]:
    """Bytes, size and mtime of every file under ``path`` (or of the file)."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file() and not p.is_symlink())
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes()) for p in files}


def _outcome(paths: list[Path], fmt: str = "auto", options: IngestOptions | None = None,
             seconds: int = 20) -> Trace | IngestError:
    """Ingest within a time limit; the inputs must be unchanged afterwards."""
    before = {str(p): _stat(p) for p in paths if p.exists() and (p.is_file() or p.is_dir())}
    try:
        with time_limit(seconds):
            result: Trace | IngestError = ingest_sources(paths, fmt, options or IngestOptions())
    except IngestError as err:
        assert "\n" not in str(err), f"error of several lines: {err!r}"
        result = err
    after = {str(p): _stat(p) for p in paths if p.exists() and (p.is_file() or p.is_dir())}
    assert after == before, "an input changed"
    return result


def _prov(trace: Trace | IngestError) -> dict:
    assert isinstance(trace, Trace), f"expected a trace, got {trace}"
    return trace.meta["provenance"][0]


def _accounted(prov: dict) -> None:
    rows = prov["rows"]
    assert rows["read"] == rows["kept"] + sum(rows["rejected"].values())


# --- regular files only -------------------------------------------------------------------


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
@pytest.mark.parametrize("fmt", ["auto", *sorted(load_all())])
def test_a_fifo_is_refused_at_once_under_every_format(tmp_path: Path, fmt: str) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    err = _outcome([fifo], fmt, seconds=5)
    assert isinstance(err, IngestError) and "FIFO" in str(err) and str(fifo) in str(err)


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
@pytest.mark.parametrize("fmt", ["auto", "epa", "openacc", "ngsim", "mcap", "ros1bag"])
def test_a_device_is_refused(fmt: str) -> None:
    with time_limit(5), pytest.raises(IngestError, match="character device"):
        ingest_sources([Path("/dev/zero")], fmt)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_bag_folders_hold_regular_files_only(tmp_path: Path) -> None:
    files = h.good_logs()["ros2"]
    assert isinstance(files, dict)
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"x" * 1000)
    cases = {
        "fifo": lambda f: os.mkfifo(f / "x.db3"),
        "link-out": lambda f: (f / "big.db3").symlink_to(outside),
        "self-link": lambda f: (f / "loop").symlink_to(f / "loop"),
        "dir-link": lambda f: (f / "up").symlink_to(f),
    }
    expected = {"fifo": "FIFO", "link-out": "outside the bag folder", "self-link": "does not resolve",
                "dir-link": "symbolic link to a folder"}
    for name, make in cases.items():
        folder = h.write_folder(files, tmp_path / f"{name}.ros2")
        make(folder)
        err = _outcome([folder], "ros2bag", seconds=5)
        assert isinstance(err, IngestError) and expected[name] in str(err), (name, err)


def test_topic_map_and_msg_dir_must_be_regular_files(tmp_path: Path) -> None:
    if not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs")
    bag = tmp_path / "t.bag"
    bag.write_bytes(h.good_logs()["bag"])  # type: ignore[arg-type]
    fifo = tmp_path / "map.toml"
    os.mkfifo(fifo)
    err = _outcome([bag], options=IngestOptions(topic_map=fifo), seconds=5)
    assert isinstance(err, IngestError) and str(err).startswith("`topic_map`") and "FIFO" in str(err)


# --- MCAP: decompression bounded, every loss counted ------------------------------------


def _mcap(tmp_path: Path, data: bytes, name: str = "x.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_a_zstd_frame_claiming_1_gib_in_a_1000_byte_chunk_is_skipped_and_counted(tmp_path: Path) -> None:
    data = h.good_logs()["mcap"]
    assert isinstance(data, bytes)
    bomb = h.mcap_replace_chunk(data, 2, "zstd", h.zstd_bomb(h.GiB), declared=1000)
    prov = _prov(_outcome([_mcap(tmp_path, bomb)], seconds=10))
    (skip,) = [u for u in prov["unread"] if "chunk 2 skipped" in u["reason"]]
    assert "beyond its declared size 1000 bytes" in skip["reason"]
    assert prov["messages_lost_to_damage"] > 0 and prov["messages_lost_exact"]
    _accounted(prov)


def test_an_lz4_chunk_is_not_inflated_beyond_the_limits(tmp_path: Path) -> None:
    data = h.good_logs()["mcap"]
    assert isinstance(data, bytes)
    bomb = h.mcap_replace_chunk(data, 1, "lz4", h.lz4_bomb(h.GiB), declared=h.GiB)
    trace = _outcome([_mcap(tmp_path, bomb)], seconds=10)
    prov = _prov(trace)
    (skip,) = [u for u in prov["unread"] if "chunk 1 skipped" in u["reason"]]
    assert "limit: declares 1073741824 uncompressed bytes, over `max_chunk_bytes` 268435456" in skip["reason"]
    small = IngestOptions(limits=Limits(max_chunk_bytes=1 << 30, max_inflation=16))
    prov = _prov(_outcome([_mcap(tmp_path, bomb, "y.mcap")], options=small, seconds=10))
    assert any("`max_inflation` 16 x " in u["reason"] for u in prov["unread"])


def test_the_decompression_budget_is_shared_by_every_chunk(tmp_path: Path) -> None:
    data = h.good_logs()["mcap"]
    assert isinstance(data, bytes)
    options = IngestOptions(limits=Limits(max_decompressed_bytes=20_000))
    prov = _prov(_outcome([_mcap(tmp_path, data)], options=options))
    assert any("the `max_decompressed_bytes` budget" in u["reason"] for u in prov["unread"])
    assert prov["messages_lost_to_damage"] > 0
    with pytest.raises(IngestError, match="`max_decompressed_bytes`"):
        ingest_sources([tmp_path / "x.mcap"], options=IngestOptions(strict=True, limits=options.limits))


def test_a_chunk_length_set_to_the_end_of_the_file_loses_nothing(tmp_path: Path) -> None:
    data = bytearray(h.good_logs()["mcap"])  # type: ignore[arg-type]
    offset, _ = h.mcap_chunks(bytes(data))[1]
    struct.pack_into("<Q", data, offset + 1, len(data) - offset - 9)
    trace = _outcome([_mcap(tmp_path, bytes(data))])
    prov = _prov(trace)
    assert prov["rows"]["read"] == message_count(tiny_trace()) and prov["messages_lost_to_damage"] == 0
    assert any("the record length is damaged; read on from there" in w["message"] for w in trace.meta["warnings"])
    assert_contract_equal(trace, tiny_trace())


def test_a_damaged_chunk_length_counts_the_lost_messages(tmp_path: Path) -> None:
    data = bytearray(h.good_logs()["mcap"])  # type: ignore[arg-type]
    offset, length = h.mcap_chunks(bytes(data))[3]
    struct.pack_into("<Q", data, offset + 1, length - 100)
    prov = _prov(_outcome([_mcap(tmp_path, bytes(data))]))
    total = message_count(tiny_trace())
    lost = prov["messages_lost_to_damage"]
    assert lost > 0 and prov["messages_lost_exact"]
    assert prov["rows"]["read"] + lost == total
    (rng,) = prov["unread"]
    assert rng["bytes"][0] == offset and rng["messages"] == lost and None not in rng["t_ns"]


@pytest.mark.parametrize("seed", range(3))
def test_truncated_mcap_files_state_what_could_not_be_read(tmp_path: Path, seed: int) -> None:
    data = h.good_logs()["mcap"]
    assert isinstance(data, bytes)
    first_chunk_end = sum(h.mcap_chunks(data)[1])
    cut = random.Random(seed).randrange(first_chunk_end + 10, len(data) - 400)
    trace = _outcome([_mcap(tmp_path, data[:cut])])
    prov = _prov(trace)
    assert prov["messages_lost_exact"] is False
    (last,) = [w for w in trace.meta["warnings"] if "no footer" in w["message"]]
    assert f"truncated at byte {cut}" in last["message"] and "cannot be known" in last["message"]
    for rng in prov["unread"]:
        assert rng["bytes"][1] <= cut and rng["t_ns"][0] is not None
    _accounted(prov)


def test_a_ros2msg_schema_with_200k_fields_is_refused_quickly(tmp_path: Path) -> None:
    path = tmp_path / "schema.mcap"
    h.ros2msg_schema_mcap(path, 200_000)
    err = _outcome([path], seconds=10)
    assert isinstance(err, IngestError) and "over `max_schema_bytes` 1048576" in str(err)
    options = IngestOptions(limits=Limits(max_schema_bytes=1 << 24))
    err = _outcome([path], options=options, seconds=10)
    assert isinstance(err, IngestError) and "200000 field lines, over `max_schema_fields` 10000" in str(err)


# --- ROS 1 -------------------------------------------------------------------------------


def test_edited_index_records_do_not_hide_the_v2v_messages(tmp_path: Path) -> None:
    data = h.good_logs()["bag"]
    assert isinstance(data, bytes)
    v2v, mode = h.bag_conn_of(data, "/platoon/v2v_rx"), h.bag_conn_of(data, "/infrastructure/mode")
    path = tmp_path / "idx.bag"
    path.write_bytes(h.bag_edit_index_conn(data, v2v, mode))
    trace = _outcome([path])
    assert_contract_equal(trace, tiny_trace())
    (w,) = [w for w in trace.meta["warnings"] if "index is not trusted" in w["message"]]
    assert "/platoon/v2v_rx: index 0, chunk" in w["message"]
    assert _prov(trace)["rows"]["read"] == message_count(tiny_trace())


@pytest.mark.parametrize("which", ["header", "data"])
def test_hostile_bag_lengths_are_bounded_by_the_file(tmp_path: Path, which: str) -> None:
    data = h.good_logs()["bag"]
    assert isinstance(data, bytes)
    path = tmp_path / "len.bag"
    path.write_bytes(h.bag_huge_length(data, which))
    result = _outcome([path], seconds=10)
    if isinstance(result, Trace):  # the chunk is lost; what follows is located
        assert _prov(result)["unread"]
    else:
        assert str(path) in str(result)


def test_a_bag_chunk_over_the_limit_is_counted(tmp_path: Path) -> None:
    data = h.good_logs()["bag"]
    assert isinstance(data, bytes)
    path = tmp_path / "t.bag"
    path.write_bytes(data)
    result = _outcome([path], options=IngestOptions(limits=Limits(max_chunk_bytes=1000)))
    assert isinstance(result, IngestError) and "no vehicle state kept" in str(result)
    with pytest.raises(IngestError, match=r"chunk 0 at byte \d+ skipped \(limit: .*`max_chunk_bytes` 1000"):
        ingest_sources([path], options=IngestOptions(strict=True, limits=Limits(max_chunk_bytes=1000)))


# --- ROS 2 -------------------------------------------------------------------------------


def test_ros2_file_compression_is_inflated_within_the_budget(tmp_path: Path) -> None:
    files = h.good_logs()["ros2z"]
    assert isinstance(files, dict)
    good = h.write_folder(files, tmp_path / "good.ros2")
    assert_contract_equal(_outcome([good]), tiny_trace())
    bomb = dict(files)
    (name,) = [n for n in bomb if n.endswith(".zstd")]
    bomb[name] = h.zstd_bomb(256 << 20)
    folder = h.write_folder(bomb, tmp_path / "bomb.ros2")
    err = _outcome([folder], seconds=10)
    assert isinstance(err, IngestError) and "(`max_inflation` 1024 x " in str(err) and name in str(err)
    err = _outcome([good], options=IngestOptions(limits=Limits(max_decompressed_bytes=10_000)))
    assert isinstance(err, IngestError) and "the `max_decompressed_bytes` budget" in str(err)


# --- tables ------------------------------------------------------------------------------


def test_a_long_line_is_a_located_error_before_any_parser(tmp_path: Path) -> None:
    text = NGSIM.read_text()
    lines = text.splitlines()
    lines.insert(7, "9" * 5000)
    path = tmp_path / "long.csv"
    path.write_text("\n".join(lines) + "\n")
    options = IngestOptions(vehicle="130", limits=Limits(max_line_bytes=4096))
    err = _outcome([path], "ngsim", options)
    assert isinstance(err, IngestError) and "line 8 (byte offset" in str(err)
    assert "(no line break within `max_line_bytes`)" in str(err)
    for sample, fmt in ((EPA, "epa"),):
        err = _outcome([sample], fmt, IngestOptions(limits=Limits(max_line_bytes=10)))
        assert isinstance(err, IngestError) and "line 1 (byte offset 0)" in str(err)


def test_a_stray_carriage_return_in_an_openacc_row_is_a_bad_cell(tmp_path: Path) -> None:
    path = tmp_path / "acc.csv"
    h.openacc_csv(path)
    lines = path.read_bytes().split(b"\n")
    lines[20] = lines[20][:15] + b"\r" + lines[20][15:]
    path.write_bytes(b"\n".join(lines))
    prov = _prov(_outcome([path], "openacc"))
    assert prov["rows"]["rejected"] == {"bad_cell": 1}
    _accounted(prov)


def test_ngsim_vehicle_ids_are_integers_or_bad_cells(tmp_path: Path) -> None:
    lines = NGSIM.read_text().splitlines()
    rows = [k for k, line in enumerate(lines) if line.startswith("130,")]
    for k, bad in zip(rows[3:7], ["NaN", "1.5", "1e3", "130.0"], strict=True):
        lines[k] = bad + lines[k][3:]
    path = tmp_path / "ids.csv"
    path.write_text("\n".join(lines) + "\n")
    prov = _prov(_outcome([path], "ngsim", IngestOptions(vehicle="130")))
    assert prov["rows"]["rejected"] == {"bad_cell": 4}
    assert prov["rows"]["read"] == len(rows)
    err = _outcome([path], "ngsim", IngestOptions(vehicle="1000"))
    assert isinstance(err, IngestError) and "1000" in str(err)


# --- honest recorders --------------------------------------------------------------------


def _mcap_with(path: Path, trace: Trace, order: str = "time", meta_policy: str | None = None,
               mode_every: int = 1, mode_from_s: float = 0.0) -> None:
    """A JSON MCAP of ``trace`` whose messages are written in ``order`` (time, reversed, arrival)."""
    import json

    from mcap.writer import Writer

    from ingest.record import recorded_messages
    from ingest.v2x_common import DEFAULT_TOPICS, KINDS

    msgs = list(recorded_messages(trace))
    if order == "reversed":
        msgs = msgs[:1] + msgs[1:][::-1]
    elif order == "arrival":
        rng = random.Random(3)
        keyed = [(f["stamp"] + (rng.randrange(0, 300_000_000) if k == "state" else 0), n, k, f)
                 for n, (k, f) in enumerate(msgs)]
        msgs = [(k, f) for _, _, k, f in sorted(keyed)]
    modes_seen = 0
    with open(path, "wb") as handle:
        writer = Writer(handle, chunk_size=4096)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        ids = {k: writer.register_channel(DEFAULT_TOPICS[k], "json", schema) for k in KINDS}
        for kind, fields in msgs:
            if kind == "mode":
                modes_seen += 1
                if fields["stamp"] < mode_from_s * 1e9 or modes_seen % mode_every:
                    continue
            doc = dict(fields)
            if kind == "meta" and meta_policy is not None:
                doc["v2v_loss_policy"] = meta_policy
            for key, value in list(doc.items()):
                if key == "stamp":
                    doc[key] = {"sec": value // 10**9, "nsec": value % 10**9}
                elif isinstance(value, float) and value != value:
                    doc[key] = None
            writer.add_message(ids[kind], log_time=fields["stamp"], publish_time=fields["stamp"],
                               data=json.dumps(doc).encode())
        writer.finish()


@pytest.mark.parametrize("order", ["reversed", "arrival"])
def test_states_in_any_file_order_are_sorted_by_stamp(tmp_path: Path, order: str) -> None:
    path = tmp_path / f"{order}.mcap"
    _mcap_with(path, tiny_trace(), order)
    trace = _outcome([path])
    rows = _prov(trace)["rows"]
    assert "non_monotonic_time" not in rows["rejected"]
    assert_contract_equal(trace, tiny_trace())


def test_the_logs_v2v_loss_policy_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "drop.mcap"
    _mcap_with(path, tiny_trace(), meta_policy="drop")
    platoon = _outcome([path]).meta["platoon"]  # type: ignore[union-attr]
    assert platoon["v2v_loss_policy"] == "drop" and platoon["v2v_loss_policy_source"] == "log"
    odd = tmp_path / "odd.mcap"
    _mcap_with(odd, tiny_trace(), meta_policy="zero-order")
    trace = _outcome([odd])
    assert trace.meta["platoon"]["v2v_loss_policy"] == "zero-order"  # type: ignore[union-attr]
    assert any("kept as recorded" in w["message"] for w in trace.meta["warnings"])  # type: ignore[union-attr]


def test_periodic_mode_broadcasts_are_kept_and_mode_ref_is_null_before_the_first(tmp_path: Path) -> None:
    path = tmp_path / "modes.mcap"
    _mcap_with(path, tiny_trace(), mode_every=2, mode_from_s=0.5)
    trace = _outcome([path])
    assert isinstance(trace, Trace)
    rows = _prov(trace)["rows"]
    assert "duplicate" not in rows["rejected"] and "superseded" not in rows["rejected"]
    frame = trace.frame
    first = int(frame.filter(pl.col("mode_ref").is_not_null())["t_ns"].min())
    assert first >= 500_000_000
    assert frame.filter(pl.col("t_ns") < first)["mode_ref"].null_count() == frame.filter(pl.col("t_ns") < first).height
    assumed = mode_assumed(trace)
    assert assumed is not None and assumed["until_ns"] == first and assumed["source"] == "first broadcast"
    assert assumed["samples"] == frame.filter(pl.col("t_ns") < first)["t_ns"].n_unique()
    assert mode_assumed(trace, 2) == {**assumed, "mode": 2, "source": "--mode"}
    assert mode_assumed(tiny_trace()) is None


def test_replay_reports_the_assumed_mode(tmp_path: Path) -> None:
    from forensic.observer import BankConfig
    from forensic.replay import replay

    path = tmp_path / "modes.mcap"
    _mcap_with(path, tiny_trace(), mode_from_s=0.5)
    trace = _outcome([path])
    assert isinstance(trace, Trace)
    result = replay(trace, BankConfig())
    assert result.mode_assumed is not None and result.mode_assumed["until_ns"] >= 500_000_000
    assert replay(tiny_trace(), BankConfig()).mode_assumed is None


# --- limits as options --------------------------------------------------------------------


def test_limits_are_cli_options_with_one_line_errors(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "t.parquet"
    result = runner.invoke(app, ["ingest", str(EPA), "--out", str(out), "--max-line-bytes", "8"])
    assert result.exit_code == 3 and result.output.count("\n") == 1 and "--max-line-bytes" in result.output
    result = runner.invoke(app, ["ingest", str(EPA), "--out", str(out), "--max-inflation", "0"])
    assert result.exit_code == 3 and "--max-inflation: expected a positive integer" in result.output
    result = runner.invoke(app, ["ingest", str(EPA), "--out", str(out), "--max-line-bytes", "4096"])
    assert result.exit_code == 0, result.output
    from forensic.trace import read_trace

    assert read_trace(out).meta["provenance"][0]["options"]["limits"]["max_line_bytes"] == 4096
    with pytest.raises(ConfigError):
        limits_from({"max_chunk_bytes": -1})


def test_bench_hostile_imports() -> None:
    """bench/hostile.py builds its cases from this module: it must import cleanly."""
    sys.path.insert(0, str(ROOT))
    try:
        import importlib

        mod = importlib.import_module("bench.hostile")
    finally:
        sys.path.remove(str(ROOT))
    assert callable(mod.main)


def test_recording_builders_are_deterministic(tmp_path: Path) -> None:
    record_trace(tiny_trace(), tmp_path / "a.mcap", chunk_size=2000)
    assert (tmp_path / "a.mcap").read_bytes() == h.good_logs()["mcap"]
