"""MCAP record framing with every length checked against the bytes that hold it.

The mcap library's readers trust declared lengths (a short read is returned silently, a
chunk record longer than its content swallows the records after it, a huge inner length is
allocated). Here each record is parsed from a bounded view: a field that overruns its
record is damage (:class:`Broken`), and a chunk record whose declared length disagrees with
its own content is resolved by checking which of the two ends is followed by an intact
record.
"""

from __future__ import annotations

import io
import mmap
import struct
from collections import Counter
from dataclasses import dataclass
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

CHUNK_OPCODE = 0x06
_MESSAGE_OPCODE = 0x05
_READERS: dict[int, Any] = {
    0x01: Header, 0x02: Footer, 0x03: Schema, 0x04: Channel, 0x07: MessageIndex,
    0x08: ChunkIndex, 0x09: Attachment, 0x0A: AttachmentIndex, 0x0B: Statistics, 0x0C: Metadata,
    0x0D: MetadataIndex, 0x0E: SummaryOffset, 0x0F: DataEnd,
}
#: Fixed part of a chunk record: start/end time, uncompressed size, CRC, compression length.
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4
_COMPRESSIONS = (b"", b"zstd", b"lz4")
#: A message record's fixed fields: channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_MESSAGE_FIXED = _MESSAGE_HEAD.size


class Broken(Exception):
    """A record that cannot be read at ``offset`` (framing lost)."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


class _Strict(ReadDataStream):
    """A data stream whose reads are all-or-error (the library returns short reads)."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


@dataclass(frozen=True)
class ChunkHead:
    """A chunk record's fields; ``data`` is a view into the file.

    Attributes:
        start, end: the record's first byte and the byte after its content.
        message_start_time, message_end_time: log times the chunk claims, ns.
        uncompressed_size: bytes the chunk claims to inflate to.
        uncompressed_crc: CRC32 of the inflated records (0: none written).
        compression: ``""``, ``"zstd"`` or ``"lz4"`` (anything else is damage).
        data: the stored records (a copy, so the file's map can be closed).
    """

    start: int
    end: int
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: bytes


def parse_fields(opcode: int, body: bytes) -> McapRecord | None:
    """A non-chunk record from its body (None for unknown opcodes, skipped per the spec).

    Raises:
        Broken: a field overruns the body or does not decode (offset 0; the caller locates).
    """
    if opcode == _MESSAGE_OPCODE:  # the bulk of a log: its fixed fields unpacked at once
        if len(body) < _MESSAGE_FIXED:
            raise Broken(0, f"record (opcode 0x{opcode:02x}) fields overrun its declared length {len(body)}")
        channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
        return Message(channel_id=channel_id, log_time=log_time, data=body[_MESSAGE_FIXED:],
                       publish_time=publish_time, sequence=sequence)
    cls: Any = _READERS.get(opcode)
    if cls is None:
        return None
    stream = _Strict(io.BytesIO(body))
    try:
        record: McapRecord = cls.read(stream)
        return record
    except (EndOfFile, struct.error):
        raise Broken(0, f"record (opcode 0x{opcode:02x}) fields overrun its declared length {len(body)}") from None
    except (UnicodeDecodeError, ValueError, OverflowError, MemoryError) as err:
        raise Broken(0, f"record (opcode 0x{opcode:02x}) does not decode ({type(err).__name__})") from None


def chunk_inner_end(mm: mmap.mmap, start: int) -> int | None:
    """Where a chunk record at ``start`` ends by its own fields, or None if they do not fit."""
    size = len(mm)
    body = start + 9
    if body + _CHUNK_FIXED > size:
        return None
    (clen,) = struct.unpack_from("<I", mm, body + 28)
    if clen > 8 or body + _CHUNK_FIXED + clen + 8 > size:
        return None
    (dlen,) = struct.unpack_from("<Q", mm, body + _CHUNK_FIXED + clen)
    end = body + _CHUNK_FIXED + clen + 8 + dlen
    return end if end <= size else None


def plausible_at(mm: mmap.mmap, pos: int) -> bool:
    """Whether an intact-looking record starts at ``pos`` (the end of the file is not one: an
    MCAP file ends with a footer and the end magic, never right after a chunk)."""
    size = len(mm)
    if pos + 9 > size:
        return False
    opcode, length = struct.unpack_from("<BQ", mm, pos)
    if not 0x01 <= opcode <= 0x0F or length > size - pos - 9:
        return False
    if opcode == CHUNK_OPCODE:
        inner = chunk_inner_end(mm, pos)
        return inner == pos + 9 + length
    return True


def read_chunk(mm: mmap.mmap, start: int, length: int) -> tuple[ChunkHead, str]:
    """The chunk at ``start`` with declared record ``length``, and a note when they disagree.

    When the chunk's content (its data length field) ends before the declared record
    length, and an intact record follows the content but not the declared end, the content
    is trusted (a damaged record length); the note says so.

    Raises:
        Broken: the fields overrun the record, or the compression name is not one of MCAP's.
    """
    body = start + 9
    if length < _CHUNK_FIXED + 8:
        raise Broken(start, f"chunk record of {length} bytes is shorter than its fixed fields")
    inner = chunk_inner_end(mm, start)
    declared_end = body + length
    if inner is None or inner > declared_end:
        raise Broken(start, f"chunk fields overrun its declared length {length}")
    note = ""
    end = declared_end
    if inner != declared_end and plausible_at(mm, inner) and not plausible_at(mm, declared_end):
        end = inner
        note = (f"chunk record declares {length} bytes but its content is {inner - body} bytes and an intact "
                f"record follows the content at byte {inner}: the record length is damaged; read on from there")
    t0, t1, usize, crc, clen = struct.unpack_from("<QQQII", mm, body)
    comp = bytes(mm[body + _CHUNK_FIXED:body + _CHUNK_FIXED + clen])
    if comp not in _COMPRESSIONS:
        raise Broken(start, f"chunk compression {comp[:8]!r} is not one of MCAP's ('', zstd, lz4)")
    data_at = body + _CHUNK_FIXED + clen + 8
    return ChunkHead(start, end, t0, t1, usize, crc, comp.decode(), bytes(mm[data_at:inner])), note


def chunk_records(data: bytes) -> list[McapRecord]:
    """The schema, channel and message records of an inflated chunk, lengths checked.

    Raises:
        Broken: a record overruns the chunk (``offset`` is the position inside it).
    """
    out: list[McapRecord] = []
    pos, size = 0, len(data)
    view = memoryview(data)
    while pos < size:
        if pos + 9 > size:
            raise Broken(pos, f"chunk content ends inside a record header ({size - pos} of 9 bytes)")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if length > size - pos - 9:
            raise Broken(pos, f"record (opcode 0x{opcode:02x}) inside the chunk declares {length} bytes, "
                              f"{size - pos - 9} remain")
        if opcode in (0x03, 0x04, _MESSAGE_OPCODE):
            try:
                record = parse_fields(opcode, bytes(view[pos + 9:pos + 9 + length]))
            except Broken as err:
                raise Broken(pos, err.why) from None
            if record is not None:
                out.append(record)
        pos += 9 + length
    return out


def resync(mm: mmap.mmap, pos: int) -> int | None:
    """Offset of the next record at or after ``pos`` that parses as a consistent chunk, or None."""
    size = len(mm)
    while True:
        q = mm.find(bytes([CHUNK_OPCODE]), pos)
        if q < 0 or q + 9 + _CHUNK_FIXED + 8 > size:
            return None
        pos = q + 1
        (length,) = struct.unpack_from("<Q", mm, q + 1)
        if length > size - q - 9 or chunk_inner_end(mm, q) != q + 9 + length:
            continue
        (clen,) = struct.unpack_from("<I", mm, q + 9 + 28)
        if bytes(mm[q + 9 + _CHUNK_FIXED:q + 9 + _CHUNK_FIXED + clen]) not in _COMPRESSIONS:
            continue
        return q



def indexed_counts(mm: mmap.mmap, chunk_index: dict[int, ChunkIndex], chunk_offset: int) -> Counter[int] | None:
    """Messages per channel of the chunk at ``chunk_offset``, from the summary's chunk index
    (``chunk_index``: chunk start offset -> its entry) and the message index records it points
    to; None when they cannot be read."""
    ci = chunk_index.get(chunk_offset)
    if ci is None:
        return None
    size = len(mm)
    counts: Counter[int] = Counter()
    for channel_id, off in ci.message_index_offsets.items():
        if off + 9 > size:
            return None
        opcode, length = struct.unpack_from("<BQ", mm, off)
        if opcode != 0x07 or length > size - off - 9:
            return None
        try:
            record = parse_fields(opcode, bytes(mm[off + 9:off + 9 + length]))
        except Broken:
            return None
        if not isinstance(record, MessageIndex) or record.channel_id != channel_id:
            return None
        counts[channel_id] += len(record.records)
    return counts


__all__ = ["CHUNK_OPCODE", "Broken", "ChunkHead", "chunk_records", "indexed_counts", "parse_fields", "plausible_at",
           "read_chunk", "resync"]
