"""A ROS 1 bag (format 2.0) reader that trusts the chunks, not the index, and bounds every length.

The bag is read front to back through a read-only memory map: every record's header and
data length is checked against the bytes left in the file before anything is allocated,
chunks are inflated with the ingest's limits (:mod:`ingest.inflate`), and the messages are
taken from the chunks themselves. The index records (``IndexData`` after each chunk,
``ChunkInfo`` at the end) are only cross-checked against what the chunks hold: a
discrepancy is counted and warned, never a reason to skip data. A chunk that cannot be read
is skipped and its messages counted from the index; a broken record is skipped by
searching for the next chunk record; a truncated bag yields what precedes the cut and says
which byte range and time span could not be read.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from forensic.errors import IngestError
from forensic.trace_values import NS_PER_S
from ingest.files import open_regular
from ingest.inflate import InflateError, inflate
from ingest.limits import Budget
from ingest.ros_types import check_definition, complete_from, normalize_typename
from ingest.v2x_common import Collector

MAGIC = b"#ROSBAG V2.0\n"
_OP_MSG, _OP_BAG, _OP_INDEX, _OP_CHUNK, _OP_INFO, _OP_CONN = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
_COMPRESSION = {b"none": "", b"bz2": "bz2", b"lz4": "lz4"}
#: Longest record header (a few named fields; a connection record's header is small too).
_MAX_HEADER = 1 << 16


class _Broken(Exception):
    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset, self.why = offset, why


def _fields(buf: bytes, where: int) -> dict[str, bytes]:
    """``name=value`` fields of a record header (or a connection header).

    Raises:
        _Broken: a field overruns the header or has no ``=``.
    """
    out: dict[str, bytes] = {}
    pos, size = 0, len(buf)
    while pos < size:
        if pos + 4 > size:
            raise _Broken(where, "record header ends inside a field length")
        (n,) = struct.unpack_from("<I", buf, pos)
        if n > size - pos - 4:
            raise _Broken(where, f"header field of {n} bytes overruns the header ({size - pos - 4} left)")
        name, eq, value = buf[pos + 4:pos + 4 + n].partition(b"=")
        if not eq:
            raise _Broken(where, "header field without '='")
        out[name.decode("latin-1")] = value
        pos += 4 + n
    return out


def _u32(f: dict[str, bytes], name: str, where: int) -> int:
    v = f.get(name)
    if v is None or len(v) != 4:
        raise _Broken(where, f"header field {name!r} missing or not 4 bytes")
    return int(struct.unpack("<I", v)[0])


def _time(f: dict[str, bytes], name: str, where: int) -> int:
    v = f.get(name)
    if v is None or len(v) != 8:
        raise _Broken(where, f"header field {name!r} missing or not 8 bytes")
    sec, nsec = struct.unpack("<II", v)
    return sec * NS_PER_S + nsec


def _records(buf: bytes | mmap.mmap, start: int, end: int) -> Any:
    """``(offset, header fields, data start, data end)`` of records in ``buf[start:end]``.

    Raises:
        _Broken: a length overruns ``end`` (offset of the record).
    """
    pos = start
    while pos < end:
        if pos + 4 > end:
            raise _Broken(pos, f"ends inside a record header length ({end - pos} of 4 bytes)")
        (hlen,) = struct.unpack_from("<I", buf, pos)
        if hlen > min(end - pos - 4, _MAX_HEADER):
            raise _Broken(pos, f"record header declares {hlen} bytes, {end - pos - 4} remain")
        hdr = _fields(bytes(buf[pos + 4:pos + 4 + hlen]), pos)
        dpos = pos + 4 + hlen
        if dpos + 4 > end:
            raise _Broken(pos, "ends inside a record data length")
        (dlen,) = struct.unpack_from("<I", buf, dpos)
        if dlen > end - dpos - 4:
            raise _Broken(pos, f"record data declares {dlen} bytes, {end - dpos - 4} remain")
        yield pos, hdr, dpos + 4, dpos + 4 + dlen
        pos = dpos + 4 + dlen


@dataclass
class _Conn:
    topic: str
    msgtype: str
    msgdef: str
    decoder: tuple[Typestore, str] | None = None


@dataclass
class _Chunk:
    number: int
    start: int
    end: int
    t_ns: tuple[int | None, int | None] = (None, None)
    held: Counter[int] = field(default_factory=Counter)  # messages per connection in the chunk
    indexed: Counter[int] = field(default_factory=Counter)  # IndexData counts after it
    ok: bool = True
    why: str = ""


class Ros1Reader:
    """Reads one ROS 1 bag into a collector (see the module docstring)."""

    def __init__(self, path: Path, col: Collector, fallback: Typestore, budget: Budget) -> None:
        self.path, self.col, self.fallback, self.budget = path, col, fallback, budget
        self.file = col.open_file(path)
        self.conns: dict[int, _Conn] = {}
        self.chunks: list[_Chunk] = []
        self.infos: dict[int, tuple[tuple[int, int], Counter[int]]] = {}
        self.broken: list[dict[str, Any]] = []
        self.index_pos = 0
        self.chunk_count: int | None = None
        self.last_time: int | None = None
        self.read_by_conn: Counter[int] = Counter()
        self._await: list[dict[str, Any]] = []
        self.index_mismatch: list[str] = []

    def read(self) -> None:
        """Raises IngestError: not a bag, an unknown type, or damage under ``--strict``."""
        with open_regular(self.path, "a ROS 1 bag") as handle:
            if os.fstat(handle.fileno()).st_size == 0:
                raise IngestError(f"{self.path}: empty file; not a ROS 1 bag")
            try:
                mm = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
            except (ValueError, OSError) as err:
                raise IngestError(f"{self.path}: cannot map the file (empty or not a regular file: {err})") from None
            try:
                self._scan(mm)
            finally:
                mm.close()
        self._finish()

    # -- scanning -----------------------------------------------------------------------

    def _scan(self, mm: mmap.mmap) -> None:
        size = len(mm)
        if mm[:len(MAGIC)] != MAGIC:
            raise IngestError(f"{self.path}: byte 0: not a ROS 1 bag (expected {MAGIC!r})")
        pos = len(MAGIC)
        while True:
            try:
                for start, hdr, d0, d1 in _records(mm, pos, size):
                    self._record(mm, start, hdr, d0, d1)
                return
            except _Broken as err:
                nxt = self._resync(mm, err.offset + 1)
                tail = (f"; skipped to the next chunk record at byte {nxt}" if nxt is not None
                        else "; no chunk record follows, the rest of the bag is unread")
                self._damage(f"byte {err.offset}", err.why + tail)
                rng = {"bytes": (err.offset, size if nxt is None else nxt), "t_before": self.last_time,
                       "t_after": None, "why": err.why}
                self.broken.append(rng)
                self._await.append(rng)
                if nxt is None:
                    return
                pos = nxt

    def _resync(self, mm: mmap.mmap, pos: int) -> int | None:
        """The next offset where a chunk record parses with consistent lengths, or None."""
        size = len(mm)
        needle = b"\x04\x00\x00\x00op=\x05"
        while True:
            f = mm.find(needle, pos)
            if f < 0:
                return None
            pos = f + 1
            for r in range(max(f - 200, 0), f - 3):
                try:
                    (hlen,) = struct.unpack_from("<I", mm, r)
                    if not 8 <= hlen <= 200 or r + 4 + hlen < f + 8 or r + 8 + hlen > size:
                        continue
                    hdr = _fields(bytes(mm[r + 4:r + 4 + hlen]), r)
                    (dlen,) = struct.unpack_from("<I", mm, r + 4 + hlen)
                except (_Broken, struct.error):
                    continue
                if hdr.get("op") == b"\x05" and "size" in hdr and dlen <= size - r - 8 - hlen:
                    return r

    def _record(self, mm: mmap.mmap, start: int, hdr: dict[str, bytes], d0: int, d1: int) -> None:
        op = hdr.get("op", b"")
        if op == bytes([_OP_CHUNK]):
            self._chunk(mm, start, hdr, d0, d1)
        elif op == bytes([_OP_INDEX]):
            conn, count = _u32(hdr, "conn", start), _u32(hdr, "count", start)
            if d1 - d0 != 12 * count:
                self._damage(f"byte {start}", f"index record of connection {conn} lists {count} entries in "
                                              f"{d1 - d0} bytes (12 per entry expected)")
            if self.chunks:
                self.chunks[-1].indexed[conn] += count
        elif op == bytes([_OP_CONN]):
            self._connection(start, hdr, bytes(mm[d0:d1]))
        elif op == bytes([_OP_INFO]):
            self._chunk_info(start, hdr, bytes(mm[d0:d1]))
        elif op == bytes([_OP_BAG]):
            v = hdr.get("index_pos", b"")
            self.index_pos = int(struct.unpack("<Q", v)[0]) if len(v) == 8 else 0
            c = hdr.get("chunk_count", b"")
            self.chunk_count = int(struct.unpack("<I", c)[0]) if len(c) == 4 else None
        elif op == bytes([_OP_MSG]):
            self._message(start, hdr, bytes(mm[d0:d1]), f"byte {start}", None)
        else:
            self._damage(f"byte {start}", f"record with unknown op {op[:4]!r} skipped")

    def _connection(self, start: int, hdr: dict[str, bytes], data: bytes) -> None:
        conn = _u32(hdr, "conn", start)
        info = _fields(data, start)
        topic = hdr.get("topic", info.get("topic", b"")).decode("utf-8", "replace")
        msgtype = info.get("type", b"").decode("utf-8", "replace")
        msgdef = info.get("message_definition", b"").decode("utf-8", "replace")
        known = self.conns.get(conn)
        if known is not None:
            if (known.topic, known.msgtype) != (topic, msgtype):
                self._damage(f"byte {start}", f"connection {conn} is redefined ({known.topic} {known.msgtype} -> "
                                              f"{topic} {msgtype}); the first definition is kept")
            return
        self.conns[conn] = _Conn(topic, msgtype, msgdef)

    def _chunk_info(self, start: int, hdr: dict[str, bytes], data: bytes) -> None:
        pos = struct.unpack("<Q", hdr["chunk_pos"])[0] if len(hdr.get("chunk_pos", b"")) == 8 else None
        count = _u32(hdr, "count", start)
        if pos is None or len(data) != 8 * count:
            self._damage(f"byte {start}", "chunk info record is malformed; not used")
            return
        counts: Counter[int] = Counter()
        for k in range(count):
            c, n = struct.unpack_from("<II", data, 8 * k)
            counts[c] += n
        self.infos[int(pos)] = ((_time(hdr, "start_time", start), _time(hdr, "end_time", start)), counts)

    def _chunk(self, mm: mmap.mmap, start: int, hdr: dict[str, bytes], d0: int, d1: int) -> None:
        chunk = _Chunk(len(self.chunks), start, d1)
        self.chunks.append(chunk)
        try:
            comp = _COMPRESSION.get(hdr.get("compression", b""))
            if comp is None:
                raise InflateError(f"unknown chunk compression {hdr.get('compression', b'')[:16]!r}")
            size = _u32(hdr, "size", start)
            data = inflate(comp, bytes(mm[d0:d1]), self.budget, declared=size)
            records = list(_records(data, 0, len(data)))
        except (InflateError, _Broken) as err:
            chunk.ok = False
            text = err.why if isinstance(err, _Broken) else str(err)
            limit = isinstance(err, InflateError) and err.over_limit
            chunk.why = ("limit: " if limit else "") + (f"inner record at chunk byte {err.offset}: {text}"
                                                        if isinstance(err, _Broken) else text)
            return
        where = f"chunk {chunk.number} at byte {start}"
        for at, inner, r0, r1 in records:
            op = inner.get("op", b"")
            try:
                if op == bytes([_OP_CONN]):
                    self._connection(start, inner, data[r0:r1])
                elif op == bytes([_OP_MSG]):
                    self._message(start, inner, data[r0:r1], where, chunk)
                else:
                    raise _Broken(at, f"record with op {op[:4]!r} where a chunk holds connections and messages")
            except _Broken as err:
                # A damaged record inside a chunk is most likely a message (chunks hold few
                # connection records): it is counted lost, and the index check below says
                # which topic lost it.
                is_conn = op == bytes([_OP_CONN])
                if not is_conn:
                    self.col.lost(self.file, 1)
                self._damage(f"{where}, inner byte {at}", f"record inside the chunk skipped: {err.why}"
                             + ("" if is_conn else " (counted as a lost message)"))

    # -- messages -----------------------------------------------------------------------

    def _message(self, start: int, hdr: dict[str, bytes], raw: bytes, where: str, chunk: _Chunk | None) -> None:
        conn = _u32(hdr, "conn", start)
        t = _time(hdr, "time", start)
        self.read_by_conn[conn] += 1
        if chunk is not None:
            chunk.held[conn] += 1
            lo, hi = chunk.t_ns
            chunk.t_ns = (t if lo is None else min(lo, t), t if hi is None else max(hi, t))
        self.last_time = t
        while self._await:
            self._await.pop()["t_after"] = t
        info = self.conns.get(conn)
        if info is None:
            self.col.lost(self.file, 1)
            self.col.damage(self.file, f"connection {conn}", "message on a connection with no connection record: "
                                                              "skipped (counted lost)")
            return
        if self.col.kind_of(info.topic) is None:
            self.col.other(self.file, info.topic)
            return
        store, typename = self._decoder(conn, info)
        try:
            value = store.deserialize_ros1(raw, typename)
        except Exception as err:  # rosbags raises several types on bad payloads
            self.col.undecodable(self.file, info.topic, f"bag time {t} ns, {where}",
                                 f"{type(err).__name__}: {' '.join(str(err).split())[:200]}")
            return
        self.col.add(self.file, info.topic, value, t, "")

    def _decoder(self, conn: int, info: _Conn) -> tuple[Typestore, str]:
        if info.decoder is not None:
            return info.decoder
        where = f"{self.path}: topic {info.topic} (connection {conn})"
        typename = normalize_typename(info.msgtype)
        store = get_typestore(Stores.EMPTY)
        if info.msgdef.strip():
            check_definition(info.msgdef, info.msgtype, where, self.budget.limits)
            try:
                store.register(get_types_from_msg(info.msgdef, typename))
            except Exception as err:  # rosbags parser errors are of several types
                raise IngestError(f"{where}: message definition {info.msgtype!r} does not parse "
                                  f"({' '.join(str(err).split())[:200]})") from None
        complete_from(store, typename, self.fallback, where)
        info.decoder = (store, typename)
        return info.decoder

    # -- accounting ---------------------------------------------------------------------

    def _damage(self, location: str, message: str) -> None:
        self.col.damage(self.file, location, message)

    def _topic(self, conn: int) -> str:
        return self.conns[conn].topic if conn in self.conns else f"connection {conn}"

    def _topics(self, counts: Counter[int]) -> str:
        return ", ".join(f"{self._topic(c)}: {n}" for c, n in sorted(counts.items()))

    def _finish(self) -> None:
        col, f = self.col, self.file
        col.integrity(f, "ros1 bag: the format carries no checksums (record lengths and an index only)")
        col.integrity(f, "ros1 bag read through a read-only memory map; messages taken from the chunks, "
                         "the index cross-checked")
        exact = True
        for chunk in self.chunks:
            info = self.infos.get(chunk.start)
            if chunk.ok:
                if chunk.indexed != chunk.held:
                    self._index_mismatch(chunk, "index records after it", chunk.indexed)
                if info is not None and info[1] != chunk.held:
                    self._index_mismatch(chunk, "chunk info record", info[1])
                continue
            counts = info[1] if info is not None else (chunk.indexed or None)
            span = info[0] if info is not None else (None, None)
            if counts is None:
                exact = False
            detail = f": {self._topics(counts)}" if counts else ""
            col.unread(f, (chunk.start, chunk.end), span, None if counts is None else sum(counts.values()),
                       f"chunk {chunk.number} at byte {chunk.start} skipped ({chunk.why}){detail}")
        # Every chunk the bag header announces was met: what is unread holds no messages.
        all_chunks = self.chunk_count is not None and len(self.chunks) == self.chunk_count
        in_index = [all_chunks or (self.index_pos > 0 and rng["bytes"][0] >= self.index_pos) for rng in self.broken]
        data_whole = all_chunks or (self.index_pos > 0 and all(in_index))
        for rng, index_part in zip(self.broken, in_index, strict=True):
            a, b = rng["bytes"]
            if index_part:  # the index section holds no messages: nothing of the recording is lost
                col.unread(f, (a, b), (None, None), 0, f"index section from byte {a} unread (see its warning); "
                                                        "it holds no messages")
                continue
            inside = [(pos, info) for pos, info in sorted(self.infos.items()) if a <= pos < b
                      and not any(c.start == pos for c in self.chunks)]
            counts = Counter[int]()
            for _, (_, c) in inside:
                counts += c
            # With the chunk infos read, every chunk is listed: a range holding none lost nothing.
            known = bool(self.infos)
            span = ((min(i[0][0] for _, i in inside), max(i[0][1] for _, i in inside)) if inside
                    else (rng["t_before"], rng["t_after"]))
            if not known and b > a:
                exact = False
            col.unread(f, (a, b), span, sum(counts.values()) if known else None,
                       f"framing lost at byte {a} (see its warning)" + (f": {self._topics(counts)}" if counts else ""))
        if not self.infos and not data_whole:
            exact = False
            after = "" if self.last_time is None else f" after bag time {self.last_time} ns"
            self._damage("bag index", f"the bag has no chunk info records (truncated, or never closed): what it "
                                      f"held{after} beyond the chunks read cannot be counted")
        elif not self.infos:
            self._damage("bag index", f"the bag has no chunk info records (its index section is truncated); all "
                                      f"{len(self.chunks)} chunks of the data section were read, nothing is lost")
        col.files[f].lost_exact = exact
        expected = sum(sum(c.values()) for _, c in self.infos.values())
        col.integrity(f, f"ros1 chunk info: {expected} messages in {len(self.infos)} chunks; "
                         f"{sum(self.read_by_conn.values())} read from {sum(c.ok for c in self.chunks)} of "
                         f"{len(self.chunks)} chunks")
        if self.index_mismatch:
            col.integrity(f, "ros1 index disagrees with the chunks: " + "; ".join(self.index_mismatch[:5]))

    def _index_mismatch(self, chunk: _Chunk, what: str, listed: Counter[int]) -> None:
        diff = {c: (listed[c], chunk.held[c]) for c in sorted(set(listed) | set(chunk.held)) if listed[c] != chunk.held[c]}
        text = ", ".join(f"{self._topic(c)}: index {a}, chunk {b}" for c, (a, b) in diff.items())
        self.index_mismatch.append(f"chunk {chunk.number}: {text}")
        self._damage(f"byte {chunk.start}, chunk {chunk.number}",
                     f"the {what} disagree with the chunk's content ({text}); the chunk's messages were read, "
                     "the index is not trusted")


__all__ = ["MAGIC", "Ros1Reader"]
