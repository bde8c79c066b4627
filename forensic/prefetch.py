"""An iterator run ahead on a thread: the next items are produced while the caller works on
the current one (a streamed replay reads the next vehicle's row groups, which pyarrow decodes
outside the interpreter lock, while it puts the current one on the grid; it prepares the
bank's next chunk while the compiled recursion advances the current one).
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def prefetched(items: Iterable[T], ahead: int = 1) -> Iterator[T]:
    """``items`` in order, produced on a thread at most ``ahead`` items ahead of the caller.

    An exception raised while producing an item is raised to the caller at that item. When
    the caller stops early (an exception, ``break``, or the generator closed), the thread
    stops after the item it is producing and the items produced ahead are dropped.
    """
    # (item, error, end): one item, the error that ended the items, or their end.
    out: queue.Queue[tuple[T | None, BaseException | None, bool]] = queue.Queue(maxsize=max(1, ahead))
    stop = threading.Event()

    def put(item: tuple[T | None, BaseException | None, bool]) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None, False)):
                    return
        except BaseException as err:  # handed to the caller, raised there
            put((None, err, False))
            return
        put((None, None, True))

    worker = threading.Thread(target=produce, name="forensic-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item, err, end = out.get()
            if end:
                return
            if err is not None:
                raise err
            yield item  # type: ignore[misc]
    finally:
        stop.set()
        while worker.is_alive():
            with contextlib.suppress(queue.Empty):
                out.get(timeout=0.05)
        worker.join()
