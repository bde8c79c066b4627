"""Progress of long computations, reported to whoever listens (the CLI draws it on stderr).

The core never prints: it calls :func:`start` and :func:`advance`, which do nothing unless a
listener was installed with :func:`listening` (one per process; worker processes report
nothing, their parent advances when a chunk comes back).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

#: ``listener(event, n)``: ``("start", total)`` when a batch of ``total`` units begins,
#: ``("advance", n)`` when ``n`` more are done.
Listener = Callable[[str, int], None]

_listener: Listener | None = None


def start(total: int) -> None:
    """A batch of ``total`` units (simulated runs, messages) begins."""
    if _listener is not None:
        _listener("start", int(total))


def advance(n: int = 1) -> None:
    """``n`` more units of the current batch are done."""
    if _listener is not None:
        _listener("advance", int(n))


@contextmanager
def listening(listener: Listener) -> Iterator[None]:
    """Install ``listener`` while the block runs (the previous one is restored after)."""
    global _listener
    previous, _listener = _listener, listener
    try:
        yield
    finally:
        _listener = previous
