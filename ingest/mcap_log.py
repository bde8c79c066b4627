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

import json
import mmap
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from mcap.records import (
    Channel,
    Chunk,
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
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from forensic.errors import IngestError
from forensic.provenance import input_record
from forensic.trace import Trace
from ingest.registry import Ingester, IngestOptions, register
from ingest.ros_types import complete_from, fallback_typestore, normalize_typename, typestore_for_schema
from ingest.v2x_assemble import build_trace
from ingest.v2x_common import MSG_TYPES, Collector, load_topic_map

MAGIC = b"\x89MCAP0\r\n"
_CHUNK_OPCODE = 0x06
#: A chunk claiming to inflate more than this many times its stored size is not trusted.
_MAX_INFLATION = 1024
#: Exceptions the mcap library and its decompressors raise on damaged bytes: McapError,
#: CRCValidationError, struct.error, ZstdError, RuntimeError (lz4), UnicodeDecodeError,
#: MemoryError/OverflowError on absurd lengths... (LIBRARY_NOTES); all are caught as damage.
_DAMAGE = (Exception,)
Decoder = Callable[[bytes], Any]


class _Broken(Exception):
    """A record that cannot be read at ``offset`` (framing lost)."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


def _describe(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    return f"{type(err).__name__}: {text[:200]}"


class _Scan:
    """One pass over one MCAP file, feeding a :class:`Collector`."""

    def __init__(self, path: Path, mm: mmap.mmap, col: Collector, file: int, msg_dir: Path | None) -> None:
        self.path, self.mm, self.size = path, mm, len(mm)
        self.col, self.file, self.msg_dir = col, file, msg_dir
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.decoders: dict[int, tuple[str, str | None, Decoder | None]] = {}
        self.pending: list[tuple[int, int, bytes, str]] = []
        self.chunks = Counter[str]()
        self.damaged = False
        self.lost_chunk: tuple[int, int] | None = None  # (chunk number, offset) awaiting its index
        self.lost_by_channel: Counter[int] = Counter()
        self.statistics: Statistics | None = None
        self.messages = 0
        self.data_end = "not reached"
        self.summary = "not reached"
        self.footer = False
        self._fallback: Typestore | None = None
        self._damage_text = ""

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
            except _Broken as err:
                self.damaged = True
                nxt = self._resync(err.offset + 1)
                tail = (f"; skipped to the next intact chunk at byte {nxt}" if nxt is not None
                        else "; no intact chunk follows, the rest of the file is unread")
                self._damage(f"byte {err.offset}", err.why + tail)
                self._close_lost()
                if nxt is None:
                    break
                pos = nxt
        self._close_lost()
        self._finish()

    def _records(self, pos: int) -> Iterator[tuple[int, McapRecord]]:
        """Records from ``pos`` with their start offsets; raises :class:`_Broken` on damage."""
        mm, size = self.mm, self.size
        mm.seek(pos)
        reader = StreamReader(mm, skip_magic=True, emit_chunks=True, validate_crcs=False, record_size_limit=size)
        records = iter(reader.records)
        start = pos
        while True:
            if start == size:
                return
            if start + 9 > size:
                raise _Broken(start, f"the file ends inside a record header ({size - start} of 9 bytes): truncated file")
            opcode, length = struct.unpack_from("<BQ", mm, start)
            if length > size - start - 9:
                raise _Broken(start, f"record (opcode 0x{opcode:02x}) declares {length} bytes but only "
                                     f"{size - start - 9} remain: truncated file or damaged length")
            try:
                record = next(records)
            except StopIteration:
                return
            except _DAMAGE as err:
                raise _Broken(start, f"unreadable record (opcode 0x{opcode:02x}): {_describe(err)}") from None
            if mm.tell() != start + 9 + length:
                raise _Broken(start, f"record (opcode 0x{opcode:02x}) fields overrun its declared length {length}")
            yield start, record
            if isinstance(record, Footer):
                self._footer(start, record)
            start += 9 + length
            if isinstance(record, Footer):
                self.footer = True
                end = bytes(mm[start:start + 8])
                if len(end) < 8:
                    raise _Broken(start, f"the file ends inside the end magic ({len(end)} of 8 bytes): truncated file")
                if end != MAGIC:
                    raise _Broken(start, f"end magic is {end!r}, expected {MAGIC!r}")
                if start + 8 != size:
                    self._damage(f"byte {start + 8}", f"{size - start - 8} bytes after the end magic ignored")
                return

    def _resync(self, pos: int) -> int | None:
        """Offset of the next record that parses as a consistent chunk, or None."""
        mm, size = self.mm, self.size
        while True:
            q = mm.find(bytes([_CHUNK_OPCODE]), pos)
            if q < 0 or q + 9 + 40 > size:
                return None
            pos = q + 1
            (length,) = struct.unpack_from("<Q", mm, q + 1)
            if length < 40 or length > size - q - 9:
                continue
            (clen,) = struct.unpack_from("<I", mm, q + 9 + 28)
            if clen > 8 or 40 + clen > length:
                continue
            (dlen,) = struct.unpack_from("<Q", mm, q + 9 + 32 + clen)
            if 40 + clen + dlen != length:
                continue
            if bytes(mm[q + 9 + 32:q + 9 + 32 + clen]) not in (b"", b"zstd", b"lz4"):
                continue
            return q

    def _damage(self, location: str, message: str) -> None:
        self.damaged = True
        self.col.damage(self.file, location, message)

    # -- records ------------------------------------------------------------------------

    def _handle(self, start: int, record: McapRecord) -> None:
        if not isinstance(record, MessageIndex):
            self._close_lost()
        if isinstance(record, Chunk):
            self._chunk(start, record)
        elif isinstance(record, MessageIndex):
            if self.lost_chunk is not None:
                self.lost_by_channel[record.channel_id] += len(record.records)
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
        elif isinstance(record, Statistics):
            self.statistics = record

    def _channel(self, channel: Channel) -> None:
        self.channels[channel.id] = channel
        self.decoders.pop(channel.id, None)

    def _chunk(self, start: int, chunk: Chunk) -> None:
        number = self.chunks["seen"]
        self.chunks["seen"] += 1
        where = f"chunk {number} at byte {start}"
        if chunk.uncompressed_crc == 0:
            self.chunks["no_crc"] += 1
        limit = max(len(chunk.data), 1) * _MAX_INFLATION + (1 << 20)
        try:
            if chunk.compression not in ("", "zstd", "lz4"):
                raise ValueError(f"unknown compression {chunk.compression!r}")
            if chunk.uncompressed_size > limit:
                raise ValueError(f"implausible uncompressed size {chunk.uncompressed_size}")
            records = breakup_chunk(chunk, validate_crc=True)
        except _DAMAGE as err:
            self.chunks["bad"] += 1
            self.damaged = True
            self.lost_chunk = (number, start)
            self._damage_text = _describe(err)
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
        if self.lost_chunk is None:
            return
        number, start = self.lost_chunk
        self.lost_chunk = None
        lost = sum(self.lost_by_channel.values())
        topics = ", ".join(
            f"{self.channels[c].topic if c in self.channels else f'channel {c}'}: {n}"
            for c, n in sorted(self.lost_by_channel.items())
        )
        self.col.lost(self.file, lost)
        detail = f"{lost} messages lost ({topics})" if lost else "its message count is unknown (no message index)"
        self.lost_by_channel = Counter()
        self._damage(f"byte {start}, chunk {number}",
                        f"chunk skipped ({self._damage_text}); {detail}")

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

    def _message(self, msg: Message, where: str) -> None:
        self.messages += 1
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
            self.col.undecodable(self.file, topic, where, _describe(err))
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
        where = f"{self.path}: topic {channel.topic} (channel {channel.id})"
        schema = self.schemas.get(channel.schema_id)
        encoding = channel.message_encoding
        if encoding == "json":
            return json.loads
        if self._fallback is None:
            self._fallback = fallback_typestore(self.msg_dir)
        if encoding == "cdr":
            if schema is None:
                name, text = MSG_TYPES[kind], ""
            elif schema.encoding == "ros2msg":
                name, text = schema.name, _text(schema.data, where)
            else:
                raise IngestError(f"{where}: CDR schema encoding {schema.encoding!r} is not supported (ros2msg)")
            store, typename = typestore_for_schema(name, text, self._fallback, where)
            return lambda data, s=store, t=typename: s.deserialize_cdr(data, t)
        if encoding == "ros1":
            if schema is None or schema.encoding != "ros1msg":
                raise IngestError(f"{where}: ROS 1 channel without a ros1msg schema")
            typename = normalize_typename(schema.name)
            store = get_typestore(Stores.EMPTY)
            try:
                store.register(get_types_from_msg(_text(schema.data, where), typename))
            except Exception as err:  # rosbags parser errors
                raise IngestError(f"{where}: schema {schema.name!r} does not parse as ros1msg ({err})") from None
            complete_from(store, typename, self._fallback, where)
            return lambda data, s=store, t=typename: s.deserialize_ros1(data, t)
        raise IngestError(f"{where}: message encoding {encoding!r} is not supported (json, cdr, ros1)")

    # -- end ----------------------------------------------------------------------------

    def _finish(self) -> None:
        col, f = self.col, self.file
        unknown: Counter[int] = Counter()
        for channel_id, log_time, data, where in self.pending:
            channel = self.channels.get(channel_id)
            if channel is None:
                unknown[channel_id] += 1
                continue
            self._message(Message(channel_id=channel_id, log_time=log_time, data=data, publish_time=log_time, sequence=0), where)
            self.messages -= 1
        for channel_id, n in sorted(unknown.items()):
            col.lost(f, n)
            self._damage(f"channel id {channel_id}",
                       f"{n} messages on a channel whose definition was lost to damage: skipped")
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
            self._damage(f"byte {self.size}", "the file has no footer: truncated; everything before was read")
        else:
            col.integrity(f, "mcap footer and end magic: ok")


def _text(data: bytes, where: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise IngestError(f"{where}: schema text is not UTF-8 ({err})") from None


def read_mcap(path: Path, col: Collector, msg_dir: Path | None = None) -> None:
    """Read one MCAP file into ``col`` (one file record).

    Raises:
        IngestError: the file cannot be opened, is empty or not MCAP, a mapped topic has an
            unsupported encoding or type, or damage under ``--strict``.
    """
    file = col.open_file(path)
    try:
        handle = open(path, "rb")  # noqa: SIM115 - closed below, after the map
    except OSError as err:
        raise IngestError(f"{path}: cannot open ({err.strerror or err})") from None
    with handle:
        try:
            mm = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError) as err:
            raise IngestError(f"{path}: cannot map the file (empty or not a regular file: {err})") from None
        try:
            _Scan(path, mm, col, file, msg_dir).run()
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
        col = Collector(load_topic_map(options.topic_map), options.strict)
        records = []
        for path in paths:
            path = Path(path)
            if path.is_dir():
                raise IngestError(f"{path}: is a folder; the mcap format reads .mcap files (a ROS 2 bag folder is --format ros2bag)")
            read_mcap(path, col, options.msg_dir)
            try:
                records.append(input_record(path, f"ingest.{self.name}", {"format": self.name, **options.to_json()}))
            except OSError as err:
                raise IngestError(f"{path}: cannot hash ({err.strerror or err})") from None
        return build_trace(col, records)


register(McapIngester())

__all__ = ["MAGIC", "McapIngester", "read_mcap"]
