"""Bounded decompression of chunks (MCAP, ROS 1) and compressed files (ROS 2 ``.zstd``).

Decompressors are run in streaming mode with an output cap, never trusting the size a
frame header or a record claims: a zstd frame that says 1 GiB inside a chunk that says
1000 B yields at most 1001 bytes here before it is refused. The cap comes from
:class:`ingest.limits.Budget` (declared size, per-chunk limit, inflation ratio, budget).
"""

from __future__ import annotations

import bz2
import io
from pathlib import Path
from typing import BinaryIO

import lz4.frame  # type: ignore[import-untyped]
import zstandard

from ingest.limits import Budget

_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


class InflateError(ValueError):
    """Compressed bytes that do not decompress, or decompress to more than allowed.

    Attributes:
        over_limit: the output exceeded a limit (not necessarily damage).
    """

    def __init__(self, message: str, over_limit: bool = False) -> None:
        super().__init__(message)
        self.over_limit = over_limit


def _limit_text(budget: Budget, stored: int, declared: int | None, cap: int) -> str:
    """Which bound ``cap`` is, for messages."""
    lim = budget.limits
    if declared is not None and cap == declared:
        return f"its declared size {declared} bytes"
    if cap == lim.max_chunk_bytes:
        return f"`max_chunk_bytes` {lim.max_chunk_bytes}"
    if cap == max(stored, 1) * lim.max_inflation:
        return f"`max_inflation` {lim.max_inflation} x {stored} stored bytes"
    return f"the `max_decompressed_bytes` budget ({budget.left} of {lim.max_decompressed_bytes} bytes left)"


def inflate(compression: str, data: bytes | memoryview, budget: Budget, declared: int | None = None) -> bytes:
    """Decompress one chunk with a cap; the result is charged to ``budget``.

    Args:
        compression: ``""``/``"none"``, ``"zstd"``, ``"lz4"`` or ``"bz2"``.
        data: the stored (compressed) bytes.
        budget: the ingest's decompression budget and limits.
        declared: the uncompressed size the container declares, if it does.

    Returns:
        The decompressed bytes (at most the cap; exactly ``declared`` when given).

    Raises:
        InflateError: unknown compression, damaged stream, or output over the cap
            (``over_limit`` when a limit, not the declared size, was hit).
    """
    stored = len(data)
    cap = budget.chunk_cap(stored, declared)
    if declared is not None and declared > cap:
        raise InflateError(f"declares {declared} uncompressed bytes, over {_limit_text(budget, stored, None, cap)}",
                           over_limit=True)
    try:
        if compression in ("", "none"):
            out = bytes(data[:cap + 1])
        elif compression == "zstd":
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(bytes(data)), read_across_frames=True) as r:
                out = _read_capped(r, cap)
        elif compression == "lz4":
            dec = lz4.frame.LZ4FrameDecompressor()
            out = dec.decompress(bytes(data), max_length=cap + 1)
            if len(out) <= cap and not dec.eof:
                raise InflateError("lz4 stream ends before its end mark (truncated or damaged)")
        elif compression == "bz2":
            bdec = bz2.BZ2Decompressor()
            out = bdec.decompress(bytes(data), max_length=cap + 1)
            if len(out) <= cap and not bdec.eof:
                raise InflateError("bz2 stream ends before its end mark (truncated or damaged)")
        else:
            raise InflateError(f"unknown compression {compression!r}")
    except InflateError:
        raise
    except Exception as err:  # zstd, lz4 and bz2 raise their own types on damaged bytes
        raise InflateError(f"{compression} stream does not decompress ({type(err).__name__}: {str(err)[:120]})") from None
    if len(out) > cap:
        budget.spend(cap)
        if declared is not None and cap == declared:
            raise InflateError(f"{compression or 'uncompressed'} data inflates beyond its declared size "
                               f"{declared} bytes")
        raise InflateError(f"{compression or 'uncompressed'} data inflates to more than {cap} bytes "
                           f"({_limit_text(budget, stored, None, cap)})", over_limit=True)
    budget.spend(len(out))
    if declared is not None and len(out) != declared:
        raise InflateError(f"decompresses to {len(out)} bytes, the chunk declares {declared}")
    return out


def _read_capped(reader: BinaryIO, cap: int) -> bytes:
    """Read at most ``cap + 1`` bytes from a decompressing reader."""
    parts = []
    left = cap + 1
    while left > 0:
        piece = reader.read(min(left, 1 << 20))
        if not piece:
            break
        parts.append(piece)
        left -= len(piece)
    return b"".join(parts)


def inflate_zstd_file(src: Path, dest: Path, budget: Budget) -> int:
    """Decompress a ``.zstd`` file into ``dest``, streaming, within the budget.

    Returns:
        The decompressed size in bytes.

    Raises:
        InflateError: not zstd, damaged, or over the inflation ratio or budget (the partial
            output is removed).
    """
    stored = src.stat().st_size
    lim = budget.limits
    cap = min(max(stored, 1) * lim.max_inflation, budget.left)
    written = 0
    try:
        with open(src, "rb") as fin, open(dest, "xb") as fout:
            if fin.read(4) != _ZSTD_MAGIC:
                raise InflateError("not a zstd file (no zstd frame magic)")
            fin.seek(0)
            with zstandard.ZstdDecompressor().stream_reader(fin, read_across_frames=True) as reader:
                while True:
                    piece = reader.read(1 << 20)
                    if not piece:
                        break
                    written += len(piece)
                    if written > cap:
                        bound = (f"`max_inflation` {lim.max_inflation} x {stored} stored bytes"
                                 if cap == max(stored, 1) * lim.max_inflation else
                                 f"the `max_decompressed_bytes` budget ({budget.left} bytes left)")
                        raise InflateError(f"zstd file inflates to more than {cap} bytes ({bound})", over_limit=True)
                    fout.write(piece)
    except InflateError:
        dest.unlink(missing_ok=True)
        raise
    except (OSError, zstandard.ZstdError) as err:
        dest.unlink(missing_ok=True)
        raise InflateError(f"zstd file does not decompress ({type(err).__name__}: {str(err)[:120]})") from None
    budget.spend(written)
    return written


__all__ = ["InflateError", "inflate", "inflate_zstd_file"]
