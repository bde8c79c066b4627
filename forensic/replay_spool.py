"""The spool of a streamed replay (:mod:`forensic.replay_stream`): arrays of shape
(columns, grid times) in files on disk, written and read in pieces, and the compiled bank
run over chunks of grid times from it (:func:`run_chunks`)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from forensic.bank_kernel import KernelState, run_kernel
from forensic.observer import BankConfig, BankInputs, BankOutputs, WholeLog, _kernel_arrays, _prepare
from forensic.observer_steps import _Discretizer, _step_tables
from forensic.prefetch import prefetched
from forensic.trace_values import NS_PER_S

__all__ = ["CHUNK_SAMPLES", "Spool", "SpoolView", "run_chunks"]

#: Grid times per chunk of the bank.
CHUNK_SAMPLES = 1 << 15


class Spool:
    """Arrays of shape (columns, K) in files of one folder, written and read in pieces with
    ``pwrite``/``pread`` (never mapped: what was read is not kept resident)."""

    def __init__(self, folder: Path, K: int) -> None:
        self.folder, self.K = folder, K
        self._files: dict[str, tuple[int, np.dtype[Any], int]] = {}

    def create(self, name: str, columns: int, dtype: Any) -> None:
        dt = np.dtype(dtype)
        fd = os.open(self.folder / f"{name}.bin", os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        os.ftruncate(fd, columns * self.K * dt.itemsize)
        self._files[name] = (fd, dt, columns)

    def columns(self, name: str) -> int:
        return self._files[name][2]

    def put(self, name: str, j: int, values: np.ndarray, k0: int = 0) -> None:
        """Column ``j`` from sample ``k0`` on."""
        fd, dt, _ = self._files[name]
        data = np.ascontiguousarray(values, dtype=dt).reshape(-1).data.cast("B")  # no copy of a contiguous column
        offset = (j * self.K + k0) * dt.itemsize
        while data.nbytes:  # a write may take fewer bytes than given
            done = os.pwrite(fd, data, offset)
            data, offset = data[done:], offset + done

    def put_block(self, name: str, k0: int, block: np.ndarray) -> None:
        """Samples ``k0..`` of every column: ``block`` (samples, columns)."""
        for j in range(block.shape[1]):
            self.put(name, j, block[:, j], k0)

    def column(self, name: str, j: int, k0: int = 0, k1: int | None = None) -> np.ndarray:
        fd, dt, _ = self._files[name]
        k1 = self.K if k1 is None else k1
        data = os.pread(fd, (k1 - k0) * dt.itemsize, (j * self.K + k0) * dt.itemsize)
        return np.frombuffer(data, dtype=dt)

    def block(self, name: str, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, columns) samples of every column."""
        _, dt, cols = self._files[name]
        out = np.empty((k1 - k0, cols), dtype=dt)
        for j in range(cols):
            out[:, j] = self.column(name, j, k0, k1)
        return out

    def close(self) -> None:
        for fd, _, _ in self._files.values():
            os.close(fd)
        self._files.clear()


class SpoolView:
    """A spooled array seen as a (1, K, columns) array indexed ``[0, slice, j]`` (what the
    findings and the residual file read: one column at a time)."""

    def __init__(self, spool: Spool, name: str) -> None:
        self.spool, self.name = spool, name
        self.shape = (1, spool.K, spool.columns(name))

    def __getitem__(self, key: tuple[int, slice, int]) -> np.ndarray:
        b, ks, j = key
        if b != 0 or not isinstance(ks, slice) or not isinstance(j, int | np.integer):
            raise TypeError(f"spooled array {self.name}: index [0, slice, column], got {key!r}")
        k0, k1, step = ks.indices(self.spool.K)
        if step != 1:
            raise TypeError(f"spooled array {self.name}: slices of step 1 only")
        return self.spool.column(self.name, int(j), k0, k1)



def run_chunks(spool: Spool, grid: np.ndarray, mode: np.ndarray, config: BankConfig, facts: dict[str, Any],
               chunk_samples: int) -> BankOutputs:
    """The compiled bank of ``config``'s variant over chunks of grid times from the spooled
    inputs, its state carried; the series (``r_m``, ``r_c``, ``psi_m``), ``present`` and
    ``gaps`` spooled.

    Args:
        spool: holds the inputs on the grid (``gap_m``, ``speed_mps``, ``accel_mps2``,
            ``u_rx``, ``valid``, and ``truth_u`` for ``paper-truth``), one column a vehicle.
        grid: (K,) the grid, ns; ``mode``: (K,) the mode at each grid time.
        facts: what the whole log decides (``all_present``, ``any_missing``, ``payload_kind``).
        chunk_samples: grid times per chunk.
    """
    K, n1 = grid.size, spool.columns("valid")
    n = n1 - 1
    t_s = (grid - grid[0]) / NS_PER_S
    steps = np.diff(t_s)
    uniform = bool(steps.size) and bool(np.max(np.abs(steps - steps[0])) <= 1e-9 * steps[0])
    step0 = float(steps[0]) if steps.size else 0.0
    for name in ("r_m", "r_c", "psi_m"):
        spool.create(name, n, np.float64)
    spool.create("present", n, np.bool_)
    spool.create("gaps", n, np.bool_)
    truth = config.variant == "paper-truth"
    disc = _Discretizer(config)
    state = KernelState.empty(1, n)
    from_detector = config.isolator_start_resolved == "detector"
    chunk = max(2, int(chunk_samples))
    whole = WholeLog(uniform, step0, facts["all_present"], facts["any_missing"])

    def prepared() -> Iterator[tuple[int, int, dict[str, np.ndarray], np.ndarray, Any, np.ndarray | None]]:
        """Each chunk's kernel inputs, in order: what needs no kernel state (the chunk's
        signals, its step tables, ``present`` and ``gaps``, spooled here)."""
        seen = np.zeros(n, dtype=bool)
        held = np.full(n, np.nan)
        for k0 in range(0, K, chunk):
            k1 = min(k0 + chunk, K)
            e0, e1 = max(k0 - 1, 0), min(k1 + 2, K)  # one sample before, two after (the look-ahead's neighbour)
            blk = {name: spool.block(name, e0, e1)[None] for name in
                   ("gap_m", "speed_mps", "accel_mps2", "u_rx", "valid", *(["truth_u"] if truth else []))}
            inputs = BankInputs(t_s[e0:e1], blk["gap_m"], blk["speed_mps"], blk["accel_mps2"], blk["u_rx"],
                                mode[None, e0:e1], blk["valid"], blk.get("truth_u"), payload_kind=facts["payload_kind"])
            prep = _prepare(inputs, config, disc.C, replace(whole, held=held if e0 < k0 else None))
            s, L, m = k0 - e0, min(k1 + 1, K) - k0, k1 - k0
            arrays = {name: a[:, s:s + L] for name, a in _kernel_arrays(prep, inputs, config).items()}
            cfg, tables = _step_tables(disc, config, t_s[k0:k0 + L], mode[None, k0:k0 + L], n)
            present = prep.present[s:s + m, 0]
            cum = np.logical_or.accumulate(present, axis=0)
            before = np.empty_like(present)
            before[0] = seen
            before[1:] = cum[:-1] | seen
            seen = seen | cum[-1]
            spool.put_block("present", k0, present)
            spool.put_block("gaps", k0, prep.restart[s:s + m, 0] & before)
            rx = blk["u_rx"][0, s:s + m, 1:]  # the message held at the chunk's last sample
            has = ~np.isnan(rx)
            last = m - 1 - np.argmax(has[::-1], axis=0)
            held = np.where(has.any(axis=0), rx[last, np.arange(n)], held)
            yield k0, k1, arrays, cfg, tables, prep.init(0)[None] if k0 == 0 else None

    # The next chunk is prepared on a thread while the compiled recursion (outside the
    # interpreter lock) advances this one.
    for k0, k1, arrays, cfg, tables, init in prefetched(prepared()):
        if init is not None:
            state.x[:] = init
        state.offset = k0
        series = run_kernel(arrays, disc.C, cfg, tables, config.variant, config.j_ds, config.j_is, from_detector,
                            state, True, last_chunk=k1 == K)
        assert series is not None
        for name, values in zip(("r_m", "r_c", "psi_m"), series, strict=True):
            spool.put_block(name, k0, values[0])
    return BankOutputs(cast(np.ndarray, SpoolView(spool, "r_m")), cast(np.ndarray, SpoolView(spool, "r_c")),
                       cast(np.ndarray, SpoolView(spool, "psi_m")), cast(np.ndarray, SpoolView(spool, "present")),
                       state.detected, state.isolated, cast(np.ndarray, SpoolView(spool, "gaps")), state.peak_rc,
                       state.peak_psi)
