"""Process-level memory tuning for batch work.

The bank's batched passes allocate and free arrays of hundreds of megabytes. With glibc's
defaults each such block is mapped fresh from the kernel and returned to it when freed, so
every chunk of runs pays the page faults again (measured: a 240-run control recovery took
0.4-1.0 s cold and 0.05 s with reused memory). :func:`reuse_freed_memory` asks glibc to keep
large freed blocks in the heap for reuse. It is called by the command line and the
benchmarks, never by library code, and does nothing where glibc's ``mallopt`` is absent.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.lru_cache(maxsize=1)
def _libc() -> ctypes.CDLL | None:
    """The C library, looked up once (``find_library`` runs ``ldconfig``: 10-15 ms a call)."""
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


def reuse_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Keep freed blocks up to ``threshold_bytes`` in the heap; True if glibc accepted it.

    The processes this one starts afterwards (the spawned workers of a campaign, the audit's
    fork server) get the same setting through the environment glibc reads at their start
    (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``; values already set are kept):
    without it each chunk a worker simulates paid its page faults again (measured: 12 s of
    system time in a 720-run evaluation).
    """
    os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", str(int(threshold_bytes)))
    os.environ.setdefault("MALLOC_TRIM_THRESHOLD_", str(2 * int(threshold_bytes)))
    libc = _libc()
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, int(threshold_bytes)) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, 2 * int(threshold_bytes)) == 1 and ok
    return bool(ok)


def release_freed_memory() -> bool:
    """Return the heap's free memory to the system (glibc's ``malloc_trim``); True if it did.

    Under :func:`reuse_freed_memory` the heap keeps what was freed, so a process's resident
    memory stays at its largest heap. A phase that ends with large temporaries freed (the
    noise-aware detector's segments of a streamed replay) calls this before the next phase,
    whose own allocators (polars', pyarrow's) cannot reuse glibc's heap, so the two peaks do
    not add up. Does nothing where glibc's ``malloc_trim`` is absent.
    """
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return False
    return bool(trim(0))
