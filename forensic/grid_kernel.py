"""One vehicle's samples put on the replay grid in one compiled pass (numba, cached).

:func:`on_grid` gives, from one walk of the grid and the vehicle's sorted stamps, what
:func:`forensic.replay_grid.samples_on_grid` and ``numpy.interp`` give (the same values, bit for
bit, tested): where the vehicle has data, which sample sits at each grid point, and the
linear interpolation of its columns at every grid time. The interpolation is numpy's formula
(``slope * (x - x_j) + y_j``, with its NaN fallbacks), evaluated without contraction to
fused multiply-adds, as numpy's baseline build does. A jittered log (vehicles on their own
clocks, the regular grid) then costs about what a log on one clock does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

_KERNEL: Any = None


def _on_grid_kernel(tv, tvf, cols, tg, tgf, gap_ns, valid, pos, exact, out):  # pragma: no cover - compiled
    """``tv`` (N,) int64 stamps (increasing), ``tvf`` them as floats, ``cols`` (C, N) values,
    ``tg`` (K,) int64 grid, ``tgf`` as floats; writes ``valid``, ``pos``, ``exact`` (K,) and
    ``out`` (C, K); returns the number of grid times at a stamp."""
    N = tv.size
    K = tg.size
    C = cols.shape[0]
    j = 0  # first stamp at or after the grid time (searchsorted, left)
    m = -1  # last stamp (as a float) at or before the grid time (numpy.interp's search)
    count = 0
    for i in range(K):
        g = tg[i]
        while j < N and tv[j] < g:
            j += 1
        at = j < N and tv[j] == g
        exact[i] = at
        pos[i] = j if j < N else N - 1
        if at:
            count += 1
            valid[i] = True
        else:
            valid[i] = 0 < j < N and tv[j] - tv[j - 1] <= gap_ns
        x = tgf[i]
        while m + 1 < N and tvf[m + 1] <= x:
            m += 1
        for c in range(C):
            if m < 0:
                out[c, i] = cols[c, 0]
            elif m >= N - 1 or tvf[m] == x:
                out[c, i] = cols[c, m]
            else:
                y0 = cols[c, m]
                y1 = cols[c, m + 1]
                slope = (y1 - y0) / (tvf[m + 1] - tvf[m])
                r = slope * (x - tvf[m]) + y0
                if np.isnan(r):
                    r = slope * (x - tvf[m + 1]) + y1
                    if np.isnan(r) and y0 == y1:
                        r = y0
                out[c, i] = r
    return count


def _compiled() -> Callable[..., int]:
    global _KERNEL
    if _KERNEL is None:
        import numba

        _KERNEL = numba.njit(cache=True, nogil=True)(_on_grid_kernel)
    return _KERNEL


def on_grid(tv: np.ndarray, t_grid: np.ndarray, t_grid_f: np.ndarray, gap_ns: int, cols: list[np.ndarray],
            step_ns: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One vehicle on the grid: ``(pos, exact, supported, values)``.

    Args:
        tv: (N,) the vehicle's stamps, ns, strictly increasing (N > 0).
        t_grid: (K,) the grid, ns; ``t_grid_f`` the same as floats.
        gap_ns: the longest step between two stamps interpolated over.
        cols: columns of the vehicle's rows without NaN, each (N,) float.
        step_ns: the grid's median step (:func:`forensic.replay_grid.grid_step`), if known.

    Returns:
        ``pos``, ``exact`` of :func:`forensic.replay_grid._sample_at`, ``supported`` of
        :func:`forensic.replay_grid._supported`, and (len(cols), K) ``numpy.interp`` of each
        column at the grid times (where not supported too: the caller masks them).
    """
    K, N = t_grid.size, tv.size
    valid = np.empty(K, dtype=bool)
    pos = np.empty(K, dtype=np.int64)
    exact = np.empty(K, dtype=bool)
    values = np.empty((len(cols), K))
    stacked = np.array(cols, dtype=float).reshape(len(cols), N)
    count = _compiled()(np.ascontiguousarray(tv, dtype=np.int64), tv.astype(float), stacked,
                        np.ascontiguousarray(t_grid, dtype=np.int64), np.ascontiguousarray(t_grid_f, dtype=float),
                        np.int64(gap_ns), valid, pos, exact, values)
    if K > 1 and count != N:
        # Regular grid: each sample to its nearest grid point (as _sample_at).
        step = float(np.median(np.diff(t_grid))) if step_ns is None else step_ns
        near = np.clip(np.round((tv - t_grid[0]) / step).astype(np.int64), 0, K - 1)
        pos = np.zeros(K, dtype=np.int64)
        exact = np.zeros(K, dtype=bool)
        pos[near] = np.arange(N)
        exact[near] = True
    return pos, exact, valid, values


_MODES: Any = None


def _modes_kernel(t_cat, v_cat, starts, tg, mode, has):  # pragma: no cover - compiled
    """Parts ``p`` are ``t_cat[starts[p]:starts[p+1]]`` (increasing) with values ``v_cat``;
    for each grid time, the value at the latest part time at or before it (the first part
    holding that time); ``has`` False before every part's first time. Returns the value
    at the earliest time (the first part holding it; -1 without any time)."""
    P = starts.size - 1
    ptr = starts[:-1] - 1  # last index of each part at or before the grid time
    K = tg.size
    for i in range(K):
        g = tg[i]
        found = False
        best_t = 0
        best_v = 0
        for p in range(P):
            q = ptr[p]
            while q + 1 < starts[p + 1] and t_cat[q + 1] <= g:
                q += 1
            ptr[p] = q
            if q >= starts[p] and (not found or t_cat[q] > best_t):
                found = True
                best_t = t_cat[q]
                best_v = v_cat[q]
        has[i] = found
        mode[i] = best_v
    first = -1
    first_t = 0
    seen = False
    for p in range(P):
        if starts[p + 1] > starts[p] and (not seen or t_cat[starts[p]] < first_t):
            seen = True
            first_t = t_cat[starts[p]]
            first = v_cat[starts[p]]
    return first


def modes_on_grid(parts: list[tuple[np.ndarray, np.ndarray]], t_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, int | None]:
    """The recorded value at or before each grid time over several parts, as
    :func:`forensic.replay.modes_at` of :func:`forensic.replay_grid._merge_first`'s merge of
    them gives it (the first part holding a time wins), without merging.

    Args:
        parts: ``(t (m,) int64 increasing, value (m,) int64)``, in frame order.
        t_grid: (K,) increasing.

    Returns:
        ``(value (K,), has (K,) bool, first)``: ``has`` False before the earliest recorded
        time; ``first`` the value at the earliest time (None without any).
    """
    global _MODES
    if _MODES is None:
        import numba

        _MODES = numba.njit(cache=True, nogil=True)(_modes_kernel)
    sizes = np.array([t.size for t, _ in parts], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    t_cat = np.concatenate([t for t, _ in parts]).astype(np.int64) if parts else np.zeros(0, dtype=np.int64)
    v_cat = np.concatenate([v for _, v in parts]).astype(np.int64) if parts else np.zeros(0, dtype=np.int64)
    mode = np.empty(t_grid.size, dtype=np.int64)
    has = np.empty(t_grid.size, dtype=bool)
    first = _MODES(t_cat, v_cat, starts, np.ascontiguousarray(t_grid, dtype=np.int64), mode, has)
    return mode, has, (int(first) if int(starts[-1]) else None)
