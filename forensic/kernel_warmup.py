"""The compiled kernels loaded on a thread while a replay reads its trace.

A process's first use of numba costs 0.4-0.7 s before any sample is processed: importing
numba (0.25-0.4 s), its first dispatch (LLVM's initialisation) and loading each kernel's
cached machine code; scipy.linalg (the discretisation's ``expm``, 0.15-0.25 s to import) is
imported here too. A streamed replay spends its first second reading row groups (pyarrow
decodes outside the interpreter lock), so :func:`start` pays that cost on a thread then, by
running the kernels of the variant's bank once on a two-vehicle, four-sample input (the
argument types of the replay's own calls: it then finds them loaded). The replay
:meth:`Warmup.wait` s for it before the bank's first chunk. Nothing of the warm-up's results
is used: an error there is left for the replay's own call to raise, with its message.
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import replace

import numpy as np

from forensic.bank_types import NOISE_AWARE_VARIANTS, BankConfig, BankInputs
from forensic.trace_values import NS_PER_S


def _warm(variant: str) -> None:
    import scipy.linalg  # noqa: F401 - the discretisation's expm, imported at its first use otherwise

    from forensic import grid_kernel, observer

    # Two followers (the step tables are then a broadcast view, as a platoon's) with every
    # message received: the argument types of a log without losses, the usual one (a log
    # with losses loads the held-message fill at its first use).
    K, n1 = 4, 3
    t = np.arange(K) * 0.1
    signal = np.linspace(0.0, 1.0, K * n1).reshape(1, K, n1)
    inputs = BankInputs(t, signal + 20.0, signal + 25.0, signal.copy(), signal.copy(),
                        np.ones((1, K), dtype=np.int64), np.ones((1, K, n1), dtype=bool), payload_kind="control")
    observer.recovered_control(inputs.accel_mps2, t, 0.5, inputs.valid, axis=1)
    # A vehicle on a grid not of its own stamps (a jittered log's regular grid): its kernel
    # takes fresh contiguous arrays, one type whatever the log.
    stamps = np.array([0, 150_000_000], dtype=np.int64)
    stamps.setflags(write=False)  # as a column's memory seen from polars
    grid_ns = np.arange(K, dtype=np.int64) * 100_000_000
    grid_kernel.on_grid(stamps, grid_ns, grid_ns.astype(float), NS_PER_S, [np.array([1.0, 2.0])], 1e8)
    if variant in NOISE_AWARE_VARIANTS or variant in ("combined", "paper-truth"):
        return  # numba and LLVM are up; these variants' own kernels load at their first use
    observer.run_bank(inputs, BankConfig(variant=variant))
    # A log with a sample missing somewhere (a jittered log's regular grid starts before most
    # vehicles' first stamps): the bank's signals are then copies, another type.
    gap = inputs.gap_m.copy()
    gap[0, 0, 1] = np.nan
    observer.run_bank(replace(inputs, gap_m=gap), BankConfig(variant=variant))


class Warmup:
    """A warm-up running on its thread (:func:`start`)."""

    def __init__(self, variant: str) -> None:
        self._thread = threading.Thread(target=self._run, args=(variant,), name="forensic-warmup", daemon=True)
        self._thread.start()

    @staticmethod
    def _run(variant: str) -> None:
        with contextlib.suppress(Exception):  # the replay's own call raises it, with its message
            _warm(variant)

    def wait(self) -> None:
        """Until the warm-up is over (the kernels are then loaded, or will load at first use)."""
        self._thread.join()


def start(variant: str) -> Warmup:
    """Start warming the kernels of ``variant``'s bank on a thread."""
    return Warmup(variant)
