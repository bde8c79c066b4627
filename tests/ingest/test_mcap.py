"""The ``mcap`` ingester: clean files, damage built from good files, salvage and --strict."""

from __future__ import annotations

import contextlib
import json
import random
import struct
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from forensic.errors import ForensicError, IngestError
from forensic.trace import Trace
from ingest.mcap_log import MAGIC, McapIngester
from ingest.record import record_trace, recorded_messages
from ingest.registry import IngestOptions, ingest_sources
from ingest.v2x_common import DEFAULT_TOPICS, KINDS
from tests.ingest._v2x import assert_contract_equal, message_count, paper_trace, time_limit, tiny_trace

STRICT = IngestOptions(strict=True)


@lru_cache(maxsize=1)
def good_file() -> tuple[bytes, list[tuple[int, int]]]:
    """A 30 s recording in 16 KiB chunks, and ``(offset, messages)`` of each chunk."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "good.mcap"
        record_trace(paper_trace("paper-v2v-replay"), path, chunk_size=16 * 1024)
        with open(path, "rb") as handle:
            counts = [sum(isinstance(r, Message) for r in breakup_chunk(record))
                      for record in StreamReader(handle, emit_chunks=True).records if isinstance(record, Chunk)]
        with open(path, "rb") as handle:
            offsets = sorted(ci.chunk_start_offset for ci in make_reader(handle).get_summary().chunk_indexes)
        return path.read_bytes(), list(zip(offsets, counts, strict=True))


def _ingest(tmp_path: Path, data: bytes, options: IngestOptions | None = None, name: str = "x.mcap") -> Trace:
    path = tmp_path / name
    path.write_bytes(data)
    return McapIngester().ingest([path], options or IngestOptions())


def _damage_warnings(trace: Trace) -> list[dict[str, Any]]:
    return [w for w in trace.meta["warnings"] if w["location"].startswith("byte")]


def test_clean_file_reports_every_check(tmp_path: Path) -> None:
    data, chunks = good_file()
    trace = _ingest(tmp_path, data)
    assert_contract_equal(trace, paper_trace("paper-v2v-replay"))
    (prov,) = trace.meta["provenance"]
    assert prov["integrity"][1:] == [
        "mcap read through a read-only memory map",
        f"mcap chunk CRCs verified: {len(chunks)} of {len(chunks)} chunks",
        "mcap data section CRC: verified",
        "mcap summary section: CRC verified",
        f"mcap statistics: {message_count(paper_trace('paper-v2v-replay'))} messages in {len(chunks)} chunks; "
        f"{message_count(paper_trace('paper-v2v-replay'))} messages read",
        "mcap footer and end magic: ok",
    ]
    assert prov["messages_lost_to_damage"] == 0 and trace.meta["warnings"] == []


@pytest.mark.parametrize("k", [3, 7])
def test_one_corrupt_chunk_is_skipped_and_counted(tmp_path: Path, k: int) -> None:
    data, chunks = good_file()
    offset, lost = chunks[k]
    bad = bytearray(data)
    bad[offset + 200] ^= 0x5A
    trace = _ingest(tmp_path, bytes(bad))
    (warning,) = _damage_warnings(trace)
    assert warning["location"] == f"byte {offset}, chunk {k}"
    assert f"{lost} messages lost (/platoon/state: " in warning["message"]
    (prov,) = trace.meta["provenance"]
    total = message_count(paper_trace("paper-v2v-replay"))
    assert prov["messages_lost_to_damage"] == lost
    assert prov["rows"]["read"] == total - lost
    assert prov["rows"]["read"] == prov["rows"]["kept"] + sum(prov["rows"]["rejected"].values())
    assert f"mcap chunk CRCs verified: {len(chunks) - 1} of {len(chunks)} chunks; 1 damaged chunks skipped" in prov["integrity"]
    assert "mcap data section CRC: mismatch" in prov["integrity"]
    assert trace.frame.height < paper_trace("paper-v2v-replay").frame.height
    with pytest.raises(IngestError, match=rf"x\.mcap: byte {offset}, chunk {k}: chunk skipped .*\(strict\)$"):
        _ingest(tmp_path, bytes(bad), STRICT)


def test_a_broken_chunk_length_resyncs_at_the_next_chunk(tmp_path: Path) -> None:
    data, chunks = good_file()
    (offset, lost), (following, _) = chunks[4], chunks[5]
    bad = bytearray(data)
    struct.pack_into("<Q", bad, offset + 1, 2**62)
    trace = _ingest(tmp_path, bytes(bad))
    first = _damage_warnings(trace)[0]
    assert first["location"] == f"byte {offset}"
    assert "declares 4611686018427387904 bytes" in first["message"]
    assert f"skipped to the next intact chunk at byte {following}" in first["message"]
    total = message_count(paper_trace("paper-v2v-replay"))
    assert trace.meta["provenance"][0]["rows"]["read"] == total - lost


def test_lost_channel_definitions_come_back_from_the_summary(tmp_path: Path) -> None:
    data, chunks = good_file()
    offset, lost = chunks[0]
    bad = bytearray(data)
    bad[offset + 300] ^= 0xFF
    trace = _ingest(tmp_path, bytes(bad))
    total = message_count(paper_trace("paper-v2v-replay"))
    assert trace.meta["provenance"][0]["rows"]["read"] == total - lost
    assert trace.meta["platoon"]["model"] is None  # /platoon/meta was in chunk 0
    assert trace.vehicle_ids[3] == "cav-03"


def test_truncations_salvage_what_precedes_the_cut(tmp_path: Path) -> None:
    data, chunks = good_file()
    total = message_count(paper_trace("paper-v2v-replay"))
    rng = random.Random(7)
    cuts = sorted({0, 1, 7, 8, 9, 30, chunks[1][0], chunks[1][0] + 5, len(data) - 1, len(data) - 8,
                   *rng.sample(range(len(data)), 24)})
    salvaged = 0
    for cut in cuts:
        try:
            trace = _ingest(tmp_path, data[:cut])
        except IngestError as err:
            assert "x.mcap" in str(err)
        else:
            salvaged += 1
            rows = trace.meta["provenance"][0]["rows"]
            assert rows["read"] <= total
            assert any("truncated" in w["message"] for w in trace.meta["warnings"])
        with pytest.raises(IngestError, match=r"x\.mcap"):
            _ingest(tmp_path, data[:cut], STRICT)
    assert salvaged >= 20


def test_truncated_summary_keeps_every_message(tmp_path: Path) -> None:
    data, chunks = good_file()
    trace = _ingest(tmp_path, data[: len(data) - 100])
    assert_contract_equal(trace, paper_trace("paper-v2v-replay"))
    assert any("no footer" in w["message"] for w in trace.meta["warnings"])


def test_every_byte_flip_is_caught_under_strict_and_salvaged_without(tmp_path: Path) -> None:
    data = _tiny_files()[0]
    rng = random.Random(11)
    for pos in rng.sample(range(len(data)), 150):
        bad = bytearray(data)
        bad[pos] ^= 1 << rng.randrange(8)
        with pytest.raises(IngestError):
            _ingest(tmp_path, bytes(bad), STRICT)
        try:
            _ingest(tmp_path, bytes(bad))
        except IngestError as err:
            assert "x.mcap" in str(err)


def test_cdr_channels_without_crcs(tmp_path: Path) -> None:
    record_trace(paper_trace("paper-v2x-mixed"), tmp_path / "bag_ros2", "ros2-mcap")
    (inner,) = (tmp_path / "bag_ros2").glob("*.mcap")
    trace = McapIngester().ingest([inner], IngestOptions())
    assert_contract_equal(trace, paper_trace("paper-v2x-mixed"))
    assert any("carry no CRC (not verifiable)" in line for line in trace.meta["provenance"][0]["integrity"])
    assert "mcap data section CRC: none written" in trace.meta["provenance"][0]["integrity"]


def _json(fields: dict[str, Any]) -> bytes:
    out = dict(fields)
    sec, nsec = divmod(out["stamp"], 10**9)
    out["stamp"] = {"sec": sec, "nsec": nsec}
    out = {k: (None if isinstance(v, float) and v != v else v) for k, v in out.items()}
    return json.dumps(out).encode()


def _write_json_mcap(path: Path, trace: Trace, crcs: bool, mutate: Any = None, encoding: str = "json") -> None:
    with open(path, "wb") as handle:
        writer = Writer(handle, chunk_size=4096, enable_crcs=crcs)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        ids = {k: writer.register_channel(DEFAULT_TOPICS[k], encoding, schema) for k in KINDS}
        for n, (kind, fields) in enumerate(recorded_messages(trace)):
            data = _json(fields)
            if mutate is not None:
                data = mutate(n, kind, data)
            writer.add_message(ids[kind], log_time=fields["stamp"], publish_time=fields["stamp"], data=data)
        writer.finish()


def test_undecodable_json_is_counted_and_located(tmp_path: Path) -> None:
    sim = tiny_trace()
    path = tmp_path / "nocrc.mcap"
    _write_json_mcap(path, sim, crcs=False, mutate=lambda n, kind, d: b"{not json" if n == 10 else d)
    trace = McapIngester().ingest([path], IngestOptions())
    rows = trace.meta["provenance"][0]["rows"]
    assert rows["rejected"] == {"undecodable": 1}
    assert rows["read"] == message_count(sim)
    (warning,) = trace.meta["warnings"]
    assert warning["location"].startswith("topic /platoon/state, message ") and "JSONDecodeError" in warning["message"]
    with pytest.raises(IngestError, match="does not decode"):
        McapIngester().ingest([path], STRICT)


def test_missing_field_is_malformed_and_names_the_field(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"

    def drop_speed(n: int, kind: str, d: bytes) -> bytes:
        if kind != "state" or n % 7:
            return d
        doc = json.loads(d)
        doc.pop("speed_mps")
        return json.dumps(doc).encode()

    _write_json_mcap(path, tiny_trace(), crcs=True, mutate=drop_speed)
    trace = McapIngester().ingest([path], IngestOptions())
    (warning,) = [w for w in trace.meta["warnings"] if "malformed" in w["message"] or "missing" in w["message"]]
    assert "field 'speed_mps' (state.speed_mps) is missing" in warning["message"] and warning["count"] > 1
    assert trace.meta["provenance"][0]["rows"]["rejected"]["malformed"] == warning["count"]
    with pytest.raises(IngestError, match="speed_mps"):
        McapIngester().ingest([path], STRICT)


def test_impossible_values_and_duplicates_are_rejected_with_reasons(tmp_path: Path) -> None:
    path, copy = tmp_path / "q.mcap", tmp_path / "q2.mcap"

    def spoil(n: int, kind: str, d: bytes) -> bytes:
        doc = json.loads(d)
        if kind == "state" and doc["index"] == 1 and doc["stamp"] == {"sec": 0, "nsec": 500_000_000}:
            doc["speed_mps"] = 250.0
        return json.dumps(doc).encode()

    _write_json_mcap(path, tiny_trace(), crcs=True, mutate=spoil)
    _write_json_mcap(copy, tiny_trace(), crcs=True)
    trace = ingest_sources([path, copy])
    total = message_count(tiny_trace())
    rows = [p["rows"] for p in trace.meta["provenance"]]
    assert rows[0] == {"read": total, "kept": total - 1, "rejected": {"impossible_value": 1}}
    assert rows[1] == {"read": total, "kept": 1, "rejected": {"duplicate": total - 1}}
    (bad,) = [w for w in trace.meta["warnings"] if "plausible" in w["message"]]
    assert bad["location"].startswith("topic /platoon/state, message ") and "speed_mps = 250.0" in bad["message"]
    assert_contract_equal(trace, tiny_trace())  # the second file's sample fills the hole


def test_not_mcap_empty_and_folders_are_errors(tmp_path: Path) -> None:
    with pytest.raises(IngestError, match="not an MCAP file"):
        _ingest(tmp_path, b"hello world, not an mcap file")
    with pytest.raises(IngestError, match="cannot map the file"):
        _ingest(tmp_path, b"")
    with pytest.raises(IngestError, match="is a folder"):
        McapIngester().ingest([tmp_path], IngestOptions())
    with pytest.raises(IngestError, match="no such file"):
        McapIngester().ingest([tmp_path / "missing.mcap"], IngestOptions())


def test_unsupported_encoding_names_topic_and_encoding(tmp_path: Path) -> None:
    path = tmp_path / "pb.mcap"
    _write_json_mcap(path, tiny_trace(), crcs=True, encoding="protobuf")
    with pytest.raises(IngestError, match=r"topic /platoon/\w+ \(channel \d\): message encoding 'protobuf' is not supported"):
        McapIngester().ingest([path], IngestOptions())


@lru_cache(maxsize=1)
def _tiny_files() -> tuple[bytes, bytes]:
    with tempfile.TemporaryDirectory() as tmp:
        record_trace(tiny_trace(), Path(tmp) / "t.mcap", chunk_size=1024)
        record_trace(tiny_trace(), Path(tmp) / "t_ros2", "ros2-mcap")
        (inner,) = (Path(tmp) / "t_ros2").glob("*.mcap")
        return (Path(tmp) / "t.mcap").read_bytes(), inner.read_bytes()


def _only_forensic_errors(data: bytes, strict: bool = False) -> None:
    with tempfile.TemporaryDirectory() as tmp, time_limit(30):
        path = Path(tmp) / "fuzz.mcap"
        path.write_bytes(data)
        with contextlib.suppress(ForensicError):
            McapIngester().ingest([path], IngestOptions(strict=strict))


FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=4096), st.sampled_from([b"", MAGIC, MAGIC + b"\x01"]))
def test_no_bytes_raise_anything_but_forensic_errors(data: bytes, prefix: bytes) -> None:
    _only_forensic_errors(prefix + data)


@FUZZ
@given(st.integers(0, 1), st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 255)), min_size=1, max_size=12),
       st.integers(0, 10**9), st.booleans())
def test_no_mutation_of_a_good_file_raises_anything_else(which: int, edits: list[tuple[int, int]], cut: int,
                                                         strict: bool) -> None:
    data = bytearray(_tiny_files()[which])
    for pos, value in edits:
        data[pos % len(data)] = value
    _only_forensic_errors(bytes(data[: len(data) - cut % 64]), strict)
