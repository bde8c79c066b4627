"""Builders of hostile inputs, shared by tests/ingest/test_hostile.py and bench/hostile.py.

Every builder writes a new file (or folder) from a good, small recording built here; none
reads /work/shared. Offsets are found by walking the records, never hard-coded.
"""

from __future__ import annotations

import io
import random
import shutil
import struct
import tempfile
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import lz4.frame
import zstandard

from ingest.record import record_trace
from tests.ingest._v2x import tiny_trace

GiB = 1 << 30


@lru_cache(maxsize=1)
def good_logs() -> dict[str, bytes | dict[str, bytes]]:
    """The tiny recording as MCAP (several chunks), ROS 1 bag, ROS 2 sqlite bag (name -> bytes)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        record_trace(tiny_trace(), root / "t.mcap", chunk_size=2000)
        record_trace(tiny_trace(), root / "t.bag")
        record_trace(tiny_trace(), root / "t.ros2")
        record_trace(tiny_trace(), root / "z.ros2", fmt="ros2", compact=True)
        return {
            "mcap": (root / "t.mcap").read_bytes(),
            "bag": (root / "t.bag").read_bytes(),
            "ros2": {p.name: p.read_bytes() for p in sorted((root / "t.ros2").iterdir())},
            "ros2z": {p.name: p.read_bytes() for p in sorted((root / "z.ros2").iterdir())},
        }


def write_folder(files: dict[str, bytes], folder: Path) -> Path:
    """A bag folder from ``{name: bytes}`` (names keep their original stem)."""
    folder.mkdir(parents=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder


# --- MCAP ---------------------------------------------------------------------------------


def mcap_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """``(offset, opcode, length)`` of the top-level records of an intact MCAP file."""
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        yield pos, opcode, length
        if opcode == 0x02:
            return
        pos += 9 + length


def mcap_chunks(data: bytes) -> list[tuple[int, int]]:
    """``(offset, record length)`` of each chunk."""
    return [(p, n) for p, op, n in mcap_records(data) if op == 0x06]


def mcap_replace_chunk(data: bytes, k: int, compression: str, payload: bytes, declared: int) -> bytes:
    """The file with chunk ``k`` replaced by one holding ``payload`` (CRC 0: not checked)."""
    offset, length = mcap_chunks(data)[k]
    t0, t1 = struct.unpack_from("<QQ", data, offset + 9)
    comp = compression.encode()
    body = struct.pack("<QQQII", t0, t1, declared, 0, len(comp)) + comp + struct.pack("<Q", len(payload)) + payload
    record = struct.pack("<BQ", 0x06, len(body)) + body
    return data[:offset] + record + data[offset + 9 + length:]


def zstd_bomb(claimed: int = GiB) -> bytes:
    """A zstd frame whose header says ``claimed`` bytes of zeros (about 32 kB for 1 GiB)."""
    buf = io.BytesIO()
    writer = zstandard.ZstdCompressor(level=1).stream_writer(buf, size=claimed, closefd=False)
    block = bytes(1 << 20)
    for _ in range(claimed // len(block)):
        writer.write(block)
    writer.flush(zstandard.FLUSH_FRAME)
    return buf.getvalue()


def lz4_bomb(size: int = GiB) -> bytes:
    """An lz4 frame of ``size`` zeros (4.4 MB for 1 GiB)."""
    comp = lz4.frame.LZ4FrameCompressor()
    parts = [comp.begin()]
    block = bytes(1 << 20)
    for _ in range(size // len(block)):
        parts.append(comp.compress(block))
    parts.append(comp.flush())
    return b"".join(parts)


def ros2msg_schema_mcap(path: Path, fields: int) -> None:
    """An MCAP file whose state channel is CDR with a ros2msg schema of ``fields`` fields."""
    from mcap.writer import Writer

    text = "".join(f"float64 f{i}\n" for i in range(fields)).encode()
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema = writer.register_schema("forensic_msgs/msg/VehicleState", "ros2msg", text)
        channel = writer.register_channel("/platoon/state", "cdr", schema)
        writer.add_message(channel, log_time=0, publish_time=0, data=b"\x00\x01\x00\x00" + bytes(16))
        writer.finish()


# --- ROS 1 --------------------------------------------------------------------------------


def bag_records(data: bytes) -> Iterator[tuple[int, dict[str, bytes], int, int]]:
    """``(offset, header fields, data offset, data length)`` of an intact bag's top-level records."""
    pos = 13
    while pos + 4 <= len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        hdr: dict[str, bytes] = {}
        i = pos + 4
        while i < pos + 4 + hlen:
            (n,) = struct.unpack_from("<I", data, i)
            name, _, value = data[i + 4:i + 4 + n].partition(b"=")
            hdr[name.decode()] = value
            i += 4 + n
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        yield pos, hdr, pos + 8 + hlen, dlen
        pos += 8 + hlen + dlen


def bag_edit_index_conn(data: bytes, topic_conn: int, new_conn: int) -> bytes:
    """The bag with the ``conn`` field of every IndexData record of one connection changed."""
    out = bytearray(data)
    for pos, hdr, _, _ in bag_records(data):
        if hdr.get("op") == b"\x04" and struct.unpack("<I", hdr["conn"])[0] == topic_conn:
            at = data.find(b"conn=", pos, pos + 64)
            struct.pack_into("<I", out, at + 5, new_conn)
    return bytes(out)


def bag_conn_of(data: bytes, topic: str) -> int:
    """The connection id of a topic."""
    for _, hdr, _, _ in bag_records(data):
        if hdr.get("op") == b"\x07" and hdr.get("topic") == topic.encode():
            return int(struct.unpack("<I", hdr["conn"])[0])
    raise KeyError(topic)


def bag_huge_length(data: bytes, which: str) -> bytes:
    """The bag with the chunk record's header or data length set to 2**32 - 1."""
    out = bytearray(data)
    for pos, hdr, dpos, _ in bag_records(data):
        if hdr.get("op") == b"\x05":
            if which == "header":
                struct.pack_into("<I", out, pos, 0xFFFFFFFF)
            else:
                struct.pack_into("<I", out, dpos - 4, 0xFFFFFFFF)
            return bytes(out)
    raise ValueError("no chunk")


# --- generic damage -----------------------------------------------------------------------


def flips(data: bytes, rng: random.Random, n: int = 1) -> bytes:
    """``data`` with ``n`` random single-bit flips."""
    out = bytearray(data)
    for _ in range(n):
        out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def copy_tree(src: Path, dest: Path) -> Path:
    """A copy of a file or folder."""
    if src.is_dir():
        shutil.copytree(src, dest)
    else:
        shutil.copyfile(src, dest)
    return dest
