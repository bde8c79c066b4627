"""The compiled observer bank over a batch of runs: blocks of runs on the process's cores.

:func:`run_compiled` is the fast path of :func:`forensic.observer.run_bank` for every
observer variant. The runs of a batch are independent, so the batch is cut into blocks of
:data:`BLOCK_RUNS` runs, each prepared (:func:`forensic.observer._prepare`) and advanced by
the compiled recursion (:mod:`forensic.bank_kernel`, which releases the GIL) on its own,
by :func:`bank_threads` threads. A block's signals (a few tens of MB) stay in the cache
between the preparation's passes and the recursion, and no array of the whole batch is
made apart from the outputs.

What the preparation decides from the whole batch (uniform steps, every sample present, a
V2V message lost anywhere: :class:`forensic.observer.WholeLog`) is decided once for the
batch and given to every block, so each block's signals, and so every output, are those
of one pass over the whole batch bit for bit (tested), whatever the block size and the
number of threads.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np

from forensic.bank_types import BankConfig, BankInputs, BankOutputs
from forensic.observer import WholeLog, _kernel_arrays, _prepare, _time_major
from forensic.observer_steps import _Discretizer, _step_tables

#: Runs per block: measured best between 8 and 16 runs of 6,001 samples and 12 vehicles
#: (a block's signals then stay in the 32 MB cache of this machine between passes).
BLOCK_RUNS = 16

_threads: int | None = None


def bank_threads() -> int:
    """Threads of the compiled bank in this process: :func:`set_bank_threads`'s value, else
    ``NUMBA_NUM_THREADS`` if set, else the cores available to the process."""
    if _threads is not None:
        return _threads
    env = os.environ.get("NUMBA_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def set_bank_threads(threads: int | None) -> None:
    """Set the threads of the compiled bank in this process (None: the default of
    :func:`bank_threads`); a campaign's worker processes share the cores this way."""
    global _threads
    if threads is not None and threads < 1:
        raise ValueError(f"the bank needs at least one thread, got {threads}")
    _threads = threads


def batch_decisions(inputs: BankInputs) -> WholeLog:
    """What :func:`forensic.observer._prepare` decides from the whole batch (uniform steps
    and the first step, every sample present, a V2V message lost anywhere)."""
    t = np.asarray(inputs.t_s, dtype=float)
    steps = np.diff(t)
    uniform = bool(steps.size) and bool(np.max(np.abs(steps - steps[0])) <= 1e-9 * steps[0])
    all_present = all(bool((inputs.valid[a:b] & np.isfinite(inputs.speed_mps[a:b])
                            & np.isfinite(inputs.accel_mps2[a:b])).all())
                      for a, b in _blocks(inputs.shape[0], BLOCK_RUNS))
    any_missing = any(bool(np.isnan(inputs.u_rx_mps2[a:b, :, 1:]).any()) for a, b in _blocks(inputs.shape[0], BLOCK_RUNS))
    return WholeLog(uniform, float(steps[0]) if steps.size else 0.0, all_present, any_missing)


def _blocks(B: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(a + size, B)) for a in range(0, B, size)]


def _runs(inputs: BankInputs, a: int, b: int) -> BankInputs:
    truth = inputs.truth_u_mps2[a:b] if inputs.truth_u_mps2 is not None else None
    return replace(inputs, gap_m=inputs.gap_m[a:b], speed_mps=inputs.speed_mps[a:b],
                   accel_mps2=inputs.accel_mps2[a:b], u_rx_mps2=inputs.u_rx_mps2[a:b],
                   mode=inputs.mode[a:b], valid=inputs.valid[a:b], truth_u_mps2=truth)


def run_compiled(inputs: BankInputs, config: BankConfig, series: bool = True,
                 block_runs: int = BLOCK_RUNS, threads: int | None = None) -> BankOutputs:
    """The bank of an observer variant over ``inputs`` (validated by the caller), block by
    block on ``threads`` threads (default :func:`bank_threads`)."""
    from forensic.bank_kernel import KernelState, load, run_kernel

    if block_runs < 1:
        raise ValueError(f"a block needs at least one run, got {block_runs}")
    disc = _Discretizer(config)
    B, K, n = inputs.shape
    cfg, tables = _step_tables(disc, config, np.asarray(inputs.t_s, dtype=float), np.asarray(inputs.mode), n)
    whole = batch_decisions(inputs)
    valid = np.empty((B, K, n), dtype=bool)
    gaps = np.empty((B, K, n), dtype=bool)
    state = KernelState.empty(B, n)
    out = (np.empty((B, K, n)), np.empty((B, K, n)), np.empty((B, K, n))) if series else None

    def one(a: int, b: int) -> None:
        part = _runs(inputs, a, b)
        prep = _prepare(part, config, disc.C, whole)
        sub = KernelState.empty(b - a, n)
        if K:
            sub.x[:] = prep.init(0)[None]
        run_kernel(_kernel_arrays(prep, part, config), disc.C, cfg[a:b], tables, config.variant, config.j_ds,
                   config.j_is, config.isolator_start_resolved == "detector", sub, series,
                   out=(out[0][a:b], out[1][a:b], out[2][a:b]) if out is not None else None)
        present = _time_major(prep.present)
        valid[a:b] = present
        # A restart after the follower's first evaluated sample is a data gap (a restart is
        # always at an evaluated sample, so one that never is has none).
        first = present.argmax(axis=1)
        np.logical_and(_time_major(prep.restart), np.arange(K)[None, :, None] > first[:, None, :], out=gaps[a:b])
        for name in ("detected", "isolated", "peak_rc", "peak_psi"):
            getattr(state, name)[a:b] = getattr(sub, name)

    blocks = _blocks(B, block_runs)
    workers = min(threads if threads is not None else bank_threads(), len(blocks))
    load(hold=whole.any_missing)  # the compiled code, loaded once before the threads start
    if workers > 1:
        with ThreadPoolExecutor(workers) as pool:
            for done in [pool.submit(one, a, b) for a, b in blocks]:
                done.result()
    else:
        for a, b in blocks:
            one(a, b)
    r_m, r_c, psi = out if out is not None else (None, None, None)
    return BankOutputs(r_m, r_c, psi, valid, state.detected, state.isolated, gaps, state.peak_rc, state.peak_psi)
