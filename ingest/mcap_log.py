"""Ingester ``mcap``: MCAP logs of the V2X convention, JSON or ROS 2 CDR channels.

The file is read through a read-only memory map, so no read can go past its end and the
evidence cannot be written to. Records are read in file order with ``StreamReader``
(chunks emitted whole) and each chunk is checked against its CRC before use. Damage is
salvaged: a chunk that fails its CRC or does not decompress is skipped (its message index
tells how many messages of which topic were lost), a broken record is skipped by searching
for the next intact chunk, and a truncated file yields what precedes the cut. Each such
event is a located warning (byte offset, chunk, topic); ``--strict`` makes it an error.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Schema,
    Statistics,
)
from rosbags.typesys.store import Typestore

from forensic.errors import IngestError
from forensic.provenance import input_record
from forensic.trace import Trace
from ingest.files import check_input, open_regular
from ingest.inflate import InflateError, inflate
from ingest.limits import Budget, Limits
from ingest.mcap_decode import Decoder, describe, make_decoder
from ingest.mcap_records import (
    CHUNK_OPCODE,
    Broken,
    ChunkHead,
    chunk_records,
    indexed_counts,
    parse_fields,
    read_chunk,
    resync,
)
from ingest.registry import Ingester, IngestOptions, register
from ingest.ros_types import fallback_typestore
from ingest.v2x_assemble import build_trace
from ingest.v2x_common import Collector, load_topic_map

MAGIC = b"\x89MCAP0\r\n"
#: Exceptions the mcap library and its decompressors raise on damaged bytes: McapError,
#: CRCValidationError, struct.error, ZstdError, RuntimeError (lz4), UnicodeDecodeError,
#: MemoryError/OverflowError on absurd lengths... (LIBRARY_NOTES); all are caught as damage.
_DAMAGE = (Exception,)


class _Scan:
    """One pass over one MCAP file, feeding a :class:`Collector`."""

    def __init__(self, path: Path, mm: mmap.mmap, col: Collector, file: int, msg_dir: Path | None,
                 budget: Budget) -> None:
        self.path, self.mm, self.size = path, mm, len(mm)
        self.col, self.file, self.msg_dir = col, file, msg_dir
        self.budget = budget
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.decoders: dict[int, tuple[str, str | None, Decoder | None]] = {}
        self.pending: list[tuple[int, int, bytes, str]] = []
        self.chunks = Counter[str]()
        self.damaged = False
        self.lost_chunk: dict[str, Any] | None = None  # a skipped chunk awaiting its message index
        self.skipped: list[dict[str, Any]] = []  # skipped chunks: number, bytes, times, by_channel
        self.broken: list[dict[str, Any]] = []  # byte ranges lost to broken framing
        self.chunk_index: dict[int, ChunkIndex] = {}
        self.read_by_channel: Counter[int] = Counter()
        self.statistics: Statistics | None = None
        self.messages = 0
        self.last_time: int | None = None
        self.data_end = "not reached"
        self.summary = "not reached"
        self.footer = False
        self._fallback: Typestore | None = None
        self._await_after: list[dict[str, Any]] = []

    # -- framing ------------------------------------------------------------------------

    def run(self) -> None:
        if self.mm[:8] != MAGIC:
            raise IngestError(f"{self.path}: byte 0: not an MCAP file (starts {bytes(self.mm[:8])!r}, expected {MAGIC!r})")
        pos = 8
        while True:
            try:
                for start, record in self._records(pos):
                    self._handle(start, record)
                break
            except Broken as err:
                self.damaged = True
                self._close_lost()
                nxt = resync(self.mm, err.offset + 1)
                tail = (f"; skipped to the next intact chunk at byte {nxt}" if nxt is not None
                        else "; no intact chunk follows, the rest of the file is unread")
                self._damage(f"byte {err.offset}", err.why + tail)
                self.broken.append({"bytes": (err.offset, self.size if nxt is None else nxt),
                                    "t_before": self.last_time, "t_after": None, "why": err.why})
                self._await_after.append(self.broken[-1])
                if nxt is None:
                    break
                pos = nxt
        self._close_lost()
        self._finish()

    def _records(self, pos: int) -> Iterator[tuple[int, McapRecord | ChunkHead]]:
        """Records from ``pos`` with their start offsets; raises :class:`Broken` on damage."""
        mm, size = self.mm, self.size
        start = pos
        while start < size:
            if start + 9 > size:
                raise Broken(start, f"the file ends inside a record header ({size - start} of 9 bytes): truncated file")
            opcode, length = struct.unpack_from("<BQ", mm, start)
            if length > size - start - 9:
                raise Broken(start, f"record (opcode 0x{opcode:02x}) declares {length} bytes but only "
                                    f"{size - start - 9} remain: truncated file or damaged length")
            if opcode == CHUNK_OPCODE:
                if length > self.budget.limits.max_chunk_bytes:
                    raise Broken(start, f"chunk record declares {length} bytes, over "
                                        f"`max_chunk_bytes` {self.budget.limits.max_chunk_bytes}")
                head, note = read_chunk(mm, start, length)
                if note:
                    self._damage(f"byte {start}", note)
                yield start, head
                start = head.end
                continue
            try:
                record = parse_fields(opcode, bytes(mm[start + 9:start + 9 + length]))
            except Broken as err:
                raise Broken(start, err.why) from None
            if record is not None:
                yield start, record
            start += 9 + length
            if isinstance(record, Footer):
                self._footer(start - 9 - length, record)
                self.footer = True
                end = bytes(mm[start:start + 8])
                if len(end) < 8:
                    raise Broken(start, f"the file ends inside the end magic ({len(end)} of 8 bytes): truncated file")
                if end != MAGIC:
                    raise Broken(start, f"end magic is {end!r}, expected {MAGIC!r}")
                if start + 8 != size:
                    self._damage(f"byte {start + 8}", f"{size - start - 8} bytes after the end magic ignored")
                return

    def _damage(self, location: str, message: str) -> None:
        self.damaged = True
        self.col.damage(self.file, location, message)

    # -- records ------------------------------------------------------------------------

    def _handle(self, start: int, record: McapRecord | ChunkHead) -> None:
        if not isinstance(record, MessageIndex):
            self._close_lost()
        if isinstance(record, ChunkHead):
            self._chunk(start, record)
        elif isinstance(record, MessageIndex):
            if self.lost_chunk is not None:
                self.lost_chunk["by_channel"][record.channel_id] += len(record.records)
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self._channel(record)
        elif isinstance(record, Message):
            self._message(record, f"byte {start}")
        elif isinstance(record, Header):
            self.col.integrity(self.file, f"mcap header: profile {record.profile!r}, library {record.library!r}")
        elif isinstance(record, DataEnd):
            self._data_end(start, record)
        elif isinstance(record, ChunkIndex):
            self.chunks["indexed"] += 1
            self.chunk_index[record.chunk_start_offset] = record
        elif isinstance(record, Statistics):
            self.statistics = record

    def _channel(self, channel: Channel) -> None:
        self.channels[channel.id] = channel
        self.decoders.pop(channel.id, None)

    def _chunk(self, start: int, chunk: ChunkHead) -> None:
        number = self.chunks["seen"]
        self.chunks["seen"] += 1
        where = f"chunk {number} at byte {start}"
        if chunk.uncompressed_crc == 0:
            self.chunks["no_crc"] += 1
        try:
            data = inflate(chunk.compression, chunk.data, self.budget, declared=chunk.uncompressed_size)
            if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
                raise ValueError(f"chunk CRC mismatch (expected 0x{chunk.uncompressed_crc:08x}, "
                                 f"computed 0x{zlib.crc32(data):08x})")
            records = chunk_records(data)
        except (InflateError, ValueError, Broken) as err:
            self.chunks["bad"] += 1
            self.damaged = True
            if isinstance(err, InflateError):
                why = f"limit: {err}" if err.over_limit else str(err)
            else:
                why = err.why if isinstance(err, Broken) else describe(err)
            self.lost_chunk = {"number": number, "start": start, "end": chunk.end, "by_channel": Counter(),
                               "t_ns": (chunk.message_start_time, chunk.message_end_time), "why": why,
                               "indexed": False}
            return
        if chunk.uncompressed_crc != 0:
            self.chunks["verified"] += 1
        for record in records:
            if isinstance(record, Message):
                self._message(record, where)
            elif isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self._channel(record)

    def _close_lost(self) -> None:
        """Report a skipped chunk once the message index records after it are read."""
        lost = self.lost_chunk
        if lost is None:
            return
        self.lost_chunk = None
        by_channel = lost["by_channel"]
        lost["indexed"] = bool(by_channel)
        n = sum(by_channel.values())
        detail = (f"{n} messages lost ({self._topics(by_channel)})" if by_channel
                  else "its message count is unknown (no message index)")
        self._damage(f"byte {lost['start']}, chunk {lost['number']}", f"chunk skipped ({lost['why']}); {detail}")
        self.skipped.append(lost)

    def _topics(self, by_channel: Counter[int]) -> str:
        return ", ".join(
            f"{self.channels[c].topic if c in self.channels else f'channel {c}'}: {n}"
            for c, n in sorted(by_channel.items())
        )

    def _crc(self, begin: int, end: int) -> int:
        view = memoryview(self.mm)
        try:
            return zlib.crc32(view[begin:end])
        finally:
            view.release()

    def _footer(self, start: int, record: Footer) -> None:
        """Check the summary section's CRC (summary start .. the footer's offset fields)."""
        if record.summary_start == 0:
            self.summary = "absent"
        elif record.summary_crc == 0:
            self.summary = "present, no CRC written"
        elif record.summary_start > start:
            self.summary = "mismatch"
            self._damage(f"byte {start}", f"footer points to a summary at byte {record.summary_start}, "
                                                         "after the footer")
        elif self._crc(record.summary_start, start + 25) == record.summary_crc:
            self.summary = "CRC verified"
        else:
            self.summary = "mismatch"
            self._damage(f"byte {record.summary_start}",
                            "summary section CRC mismatch: the index, statistics or repeated schemas were altered")

    def _data_end(self, start: int, record: DataEnd) -> None:
        if record.data_section_crc == 0:
            self.data_end = "none written"
            return
        crc = self._crc(0, start)
        if crc == record.data_section_crc:
            self.data_end = "verified"
        else:
            self.data_end = "mismatch"
            if not self.damaged:
                self._damage(f"byte {start}",
                                f"data section CRC mismatch (expected 0x{record.data_section_crc:08x}, computed "
                                f"0x{crc:08x}): records outside chunks were altered")

    # -- messages -----------------------------------------------------------------------

    def _message(self, msg: Message, where: str, again: bool = False) -> None:
        if not again:
            self.messages += 1
            self.read_by_channel[msg.channel_id] += 1
            self.last_time = msg.log_time
            while self._await_after:
                self._await_after.pop()["t_after"] = msg.log_time
        channel = self.channels.get(msg.channel_id)
        if channel is None:
            self.pending.append((msg.channel_id, msg.log_time, msg.data, where))
            return
        topic, kind, decode = self._decoder(channel)
        if kind is None or decode is None:
            self.col.other(self.file, topic)
            return
        try:
            value = decode(msg.data)
        except Exception as err:  # decoders raise many types on damaged payloads
            self.col.undecodable(self.file, topic, where, describe(err))
            return
        self.col.add(self.file, topic, value, msg.log_time, where)

    def _decoder(self, channel: Channel) -> tuple[str, str | None, Decoder | None]:
        hit = self.decoders.get(channel.id)
        if hit is not None:
            return hit
        kind = self.col.kind_of(channel.topic)
        decode = None if kind is None else self._make_decoder(channel, kind)
        hit = (channel.topic, kind, decode)
        self.decoders[channel.id] = hit
        return hit

    def _make_decoder(self, channel: Channel, kind: str) -> Decoder:
        return make_decoder(self.path, channel, self.schemas.get(channel.schema_id), kind, self._fallback_store,
                            self.budget.limits)

    def _fallback_store(self) -> Typestore:
        """The typestore of the bundled and ``msg_dir`` definitions, made on first use."""
        if self._fallback is None:
            self._fallback = fallback_typestore(self.msg_dir)
        return self._fallback

    # -- end ----------------------------------------------------------------------------

    def _finish(self) -> None:
        col, f = self.col, self.file
        unknown: Counter[int] = Counter()
        for channel_id, log_time, data, where in self.pending:
            channel = self.channels.get(channel_id)
            if channel is None:
                unknown[channel_id] += 1
                continue
            self._message(Message(channel_id=channel_id, log_time=log_time, data=data, publish_time=log_time,
                                  sequence=0), where, again=True)
        for channel_id, n in sorted(unknown.items()):
            col.lost(f, n)
            self._damage(f"channel id {channel_id}",
                         f"{n} messages on a channel whose definition was lost to damage: skipped")
        self._account_unread()
        seen, bad, verified, no_crc = (self.chunks[k] for k in ("seen", "bad", "verified", "no_crc"))
        col.integrity(f, "mcap read through a read-only memory map")
        if seen:
            text = f"mcap chunk CRCs verified: {verified} of {seen} chunks"
            if bad:
                text += f"; {bad} damaged chunks skipped"
            if no_crc:
                text += f"; {no_crc} chunks carry no CRC (not verifiable)"
            col.integrity(f, text)
        else:
            col.integrity(f, "mcap: no chunks (messages outside chunks carry no CRC)")
        col.integrity(f, f"mcap data section CRC: {self.data_end}")
        col.integrity(f, f"mcap summary section: {self.summary}")
        if self.statistics is not None:
            stats = self.statistics
            col.integrity(f, f"mcap statistics: {stats.message_count} messages in {stats.chunk_count} chunks; "
                             f"{self.messages} messages read")
            if not self.damaged and (stats.message_count, stats.chunk_count) != (self.messages, seen):
                self._damage("summary statistics", f"the statistics record counts {stats.message_count} messages "
                                                    f"in {stats.chunk_count} chunks; the file holds {self.messages} in {seen}")
        if not self.footer:
            col.integrity(f, "mcap footer and end magic: missing (file truncated)")
            col.files[f].lost_exact = False
            after = "" if self.last_time is None else f" after log time {self.last_time} ns"
            self._damage(f"byte {self.size}", f"the file has no footer: truncated at byte {self.size}; what the "
                                              f"recording held{after} is missing and how much cannot be known "
                                              "(no summary); everything before was read")
        else:
            col.integrity(f, "mcap footer and end magic: ok")

    # -- loss accounting ----------------------------------------------------------------

    def _account_unread(self) -> None:
        """Count what damaged chunks and broken ranges held, from the indexes and statistics.

        Skipped chunks are counted from their message index records (right after them, or
        through the summary's chunk index); byte ranges lost to broken framing from the chunk
        index entries inside them. What the statistics record counts beyond what was read
        or counted so is lost too. Without any of these the count is unknown, and the
        provenance says the lost count is a lower bound.
        """
        col, f = self.col, self.file
        located: Counter[int] = Counter()
        exact = True
        for lost in self.skipped:
            counts = lost["by_channel"] if lost["indexed"] else indexed_counts(self.mm, self.chunk_index, lost["start"])
            if counts is None:
                exact = False
            else:
                located += counts
            col.unread(f, (lost["start"], lost["end"]), lost["t_ns"],
                       None if counts is None else sum(counts.values()),
                       f"chunk {lost['number']} skipped ({lost['why']})", warn=not lost["indexed"] and counts is not None)
        for rng in self.broken:
            a, b = rng["bytes"]
            inside = [ci for off, ci in sorted(self.chunk_index.items()) if a <= off < b]
            counts = Counter[int]()
            known = bool(inside)
            for ci in inside:
                c = indexed_counts(self.mm, self.chunk_index, ci.chunk_start_offset)
                if c is None:
                    known = False
                    break
                counts += c
            if inside:
                span: tuple[int | None, int | None] = (min(ci.message_start_time for ci in inside),
                                                       max(ci.message_end_time for ci in inside))
            else:
                span = (rng["t_before"], rng["t_after"])
            if known:
                located += counts
            elif b > a:
                exact = False
            col.unread(f, (a, b), span, sum(counts.values()) if known else None,
                       f"framing lost at byte {a} (see its warning)" + (f": {self._topics(counts)}" if known and counts else ""))
        if self.statistics is None:
            col.files[f].lost_exact = exact and col.files[f].lost_exact
            return
        missing = Counter[int]()
        for channel_id, n in self.statistics.channel_message_counts.items():
            gap = n - self.read_by_channel[channel_id] - located[channel_id]
            if gap > 0:
                missing[channel_id] = gap
        if missing:
            total = sum(missing.values())
            col.lost(f, total)
            self._damage("summary statistics", f"the statistics record counts {total} more messages than were read "
                                               f"or located in damaged chunks ({self._topics(missing)}): lost to damage")


def read_mcap(path: Path, col: Collector, msg_dir: Path | None = None, budget: Budget | None = None) -> None:
    """Read one MCAP file into ``col`` (one file record).

    Args:
        path: the MCAP file (a regular file; opened read-only, never blocking).
        col: the collector of the recording.
        msg_dir: a folder of ``.msg`` definitions for CDR channels.
        budget: the ingest's decompression budget and limits (defaults when None).

    Raises:
        IngestError: the file cannot be opened, is empty or not MCAP, a mapped topic has an
            unsupported encoding or type, a definition over the limits, or damage under
            ``--strict``.
    """
    file = col.open_file(path)
    budget = budget or Budget(Limits())
    with open_regular(path, "an MCAP file") as handle:
        try:
            mm = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError) as err:
            raise IngestError(f"{path}: cannot map the file (empty or not a regular file: {err})") from None
        try:
            _Scan(path, mm, col, file, msg_dir, budget).run()
        finally:
            mm.close()


class McapIngester(Ingester):
    """MCAP logs (JSON or ROS 2 CDR channels) following docs/v2x-log-convention.md."""

    name = "mcap"
    description = "MCAP log of a platoon recorder (JSON or ROS 2 CDR channels), CRC-checked"

    def sniff(self, path: Path, head: bytes) -> bool:
        return head.startswith(MAGIC)

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read MCAP files of one recording into a trace.

        Raises:
            IngestError: naming the file and the place.
        """
        col = Collector(load_topic_map(options.topic_map), options.strict, options.name("strict"))
        records = []
        for path in paths:
            path = Path(path)
            if path.is_dir():
                raise IngestError(f"{path}: is a folder; the mcap format reads .mcap files (a ROS 2 bag folder is `format` ros2bag)")
            check_input(path)
            read_mcap(path, col, options.msg_dir, options.shared_budget)
            try:
                records.append(input_record(path, f"ingest.{self.name}", {"format": self.name, **options.to_json()}))
            except OSError as err:
                raise IngestError(f"{path}: cannot hash ({err.strerror or err})") from None
        return build_trace(col, records)


register(McapIngester())

__all__ = ["MAGIC", "McapIngester", "read_mcap"]
