"""The link tests' latency search in one compiled pass (numba, cached, no fast-math).

:func:`forensic.link_tests.link_tests` estimates each link's latency as the shift in
``[0, max_latency_s]`` that makes the 2 s differences of the content deviation
``l = F[u_rx](t) - F[u](t - L)`` least spread (1.4826 MAD / sqrt 2). Written with numpy
it builds, per shift, the shifted series, the deviation and its differences as (K, B, n)
arrays and sorts each link's differences twice (their median, then the median of the
absolute deviations from it): 31 shifts, each with two ``np.partition`` per link, about
half of a one-hour segment's time.

Here the interpolation weights of every shift are computed once, and per link and shift
one pass makes the deviation, one its differences, each median is found by selection. The values
are those of the numpy code bit for bit (tested against it, :func:`spreads_reference`):
the same operations in the same order (no fused multiply-adds), and a median is an order
statistic (or the mean of two), which any selection finds exactly. The selection first
brackets the order statistic between two values of an evenly spaced sample, so that one
pass over the data counts what lies below and collects what lies between; when the
bracket misses (rarely: it is 3 sample standard deviations wide), it selects among all.

The same selection gives :func:`nanmedian_rows` (the noise estimates' medians); and two
passes of the noise-aware detector are here compiled as well: :func:`since_last` (the
time since an event, for settling) and :func:`nan_to_num` (numpy's, into C order).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["latency_spreads", "median_of", "nan_to_num", "nanmedian_rows", "since_last", "spreads_of",
           "spreads_reference"]

#: The sample of the bracketed selection, and its half-width in sample ranks (3 standard
#: deviations of a sample rank: 8 at most).
_SAMPLE = 256
_HALF_WIDTH = 24
#: Up to this many values a plain selection (no bracket).
_SHORT = 1024


def _select(v, m, k):  # pragma: no cover - compiled
    """The ``k``-th smallest (0-based) of ``v[:m]`` (no NaN), moving ``v``'s values so that
    ``v[:k] <= v[k] <= v[k + 1:m]`` (Hoare's selection, pivot the median of three)."""
    lo, hi = 0, m - 1
    while hi > lo:
        a, b, c = v[lo], v[(lo + hi) // 2], v[hi]
        if a > b:
            a, b = b, a
        if b > c:
            b = c
            if a > b:
                b = a
        pivot = b
        i, j = lo, hi
        while i <= j:
            while v[i] < pivot:
                i += 1
            while v[j] > pivot:
                j -= 1
            if i <= j:
                v[i], v[j] = v[j], v[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return v[k]


def _middle(v, m, lo, hi):  # pragma: no cover - compiled
    """The mean of the ``lo``-th and ``hi``-th smallest (``hi`` is ``lo`` or ``lo + 1``) of
    ``v[:m]``, which is reordered: ``np.median``'s value."""
    x = _select(v, m, lo)
    if hi == lo:
        return x
    y = v[lo + 1]
    for i in range(lo + 2, m):
        if v[i] < y:
            y = v[i]
    return (x + y) / 2.0


def _order_mean(v, m, lo, hi, work, sample):  # pragma: no cover - compiled
    """The mean of the ``lo``-th and ``hi``-th smallest (``hi`` is ``lo`` or ``lo + 1``) of
    ``v[:m]`` (no NaN); ``v`` is left as it was, ``work`` (2 m) and ``sample``
    (``_SAMPLE``) are scratch.

    While many values are left, the two order statistics are bracketed between values of
    an evenly spaced sample and one pass without branches keeps what lies between (into
    the other half of ``work``); then a selection among the few left."""
    src = v
    half = work.size // 2
    into = 0
    while m > _SHORT:
        for i in range(_SAMPLE):
            sample[i] = src[(i * m) // _SAMPLE]
        sample.sort()
        low, high = _bracket(sample, _SAMPLE, lo, hi, m)
        dst = work[into * half:(into + 1) * half]
        below = 0
        c = 0
        for i in range(m):
            x = src[i]
            dst[c] = x
            below += x < low
            c += (x >= low) & (x <= high)
        if not (below <= lo and hi < below + c) or 2 * c > m:
            break  # missed (or no progress: ties): select among all that are left
        lo -= below
        hi -= below
        m = c
        src = dst
        into = 1 - into
    dst = work[into * half:(into + 1) * half]
    for i in range(m):
        dst[i] = src[i]
    return _middle(dst, m, lo, hi)


def _bracket(sample, n_s, lo, hi, m):  # pragma: no cover - compiled
    """Values of the sorted ``sample[:n_s]`` (of ``m`` values) that bracket their ``lo``-th
    and ``hi``-th smallest but for a miss of about 3 standard deviations of a sample rank
    (infinite when the sample's end is reached)."""
    ra, rb = (lo * n_s) // m - _HALF_WIDTH, (hi * n_s) // m + _HALF_WIDTH + 1
    low = sample[ra] if ra > 0 else -np.inf
    high = sample[rb] if rb < n_s else np.inf
    return low, high


def _median(v, m, work, sample):  # pragma: no cover - compiled
    """The median of ``v[:m]`` (no NaN; NaN when ``m`` is 0), as ``np.median`` gives it;
    ``v`` is left as it was (:func:`_order_mean`)."""
    if m == 0:
        return np.nan
    return _order_mean(v, m, (m - 1) // 2, m // 2, work, sample)


def _robust_spread(v, m, work, sample):  # pragma: no cover - compiled
    """1.4826 MAD / sqrt 2 of ``v[:m]`` (no NaN; NaN when empty); ``v`` is overwritten."""
    return _deviations_spread(v, m, _median(v, m, work, sample), work, sample)


def _deviations_spread(v, m, med, work, sample):  # pragma: no cover - compiled
    """:func:`_robust_spread` of ``v[:m]`` given its median ``med``."""
    n_dev = 0
    for i in range(m):
        x = abs(v[i] - med)
        v[n_dev] = x
        n_dev += not np.isnan(x)  # an infinite value less an infinite median: ignored, as numpy does
    return 1.4826 * _median(v, n_dev, work, sample) / math.sqrt(2.0)


def _spread(ell, n_k, lag_k, stride, v, work, sample):  # pragma: no cover - compiled
    """1.4826 MAD / sqrt 2 of the ``lag_k``-sample differences of ``ell[:n_k]`` taken every
    ``stride``-th sample, ignoring NaN (NaN when there are none): :func:`_robust_spread` of
    them, with the first pass of each median in the pass that makes what it selects from.

    The differences' median is bracketed by a sample of them taken before (every
    ``n / _SAMPLE``-th), and the pass that gathers them keeps what lies between; the
    absolute deviations' median by a sample of those, in the pass that makes them. A
    bracket that misses falls back to :func:`_order_mean` of all. ``work``: 3 ``n_k``."""
    k0 = ((lag_k + stride - 1) // stride) * stride
    n_d = (n_k - k0 + stride - 1) // stride if n_k > k0 else 0
    if n_d <= _SHORT:
        m = 0
        for i in range(n_d):
            k = k0 + i * stride
            x = ell[k] - ell[k - lag_k]
            v[m] = x
            m += not np.isnan(x)  # without a branch
        return _robust_spread(v, m, work, sample)
    kept = work[2 * n_k:]
    scratch = work[:2 * n_k]
    n_s = 0
    for i in range(_SAMPLE):
        k = k0 + ((i * n_d) // _SAMPLE) * stride
        x = ell[k] - ell[k - lag_k]
        sample[n_s] = x
        n_s += not np.isnan(x)
    sample[:n_s].sort()
    # The sample's middle ranks stand for the median's (the count is known after the pass).
    low, high = _bracket(sample, n_s, (n_s - 1) // 2, n_s // 2, n_s) if n_s >= 2 * _HALF_WIDTH else (np.inf, -np.inf)
    m = 0
    below = 0
    c = 0
    for i in range(n_d):
        k = k0 + i * stride
        x = ell[k] - ell[k - lag_k]
        v[m] = x
        m += not np.isnan(x)  # without a branch
        kept[c] = x
        below += x < low
        c += (x >= low) & (x <= high)
    if m == 0:
        return np.nan
    lo, hi = (m - 1) // 2, m // 2
    if below <= lo and hi < below + c:
        med = _order_mean(kept, c, lo - below, hi - below, scratch, sample)
    else:
        med = _order_mean(v, m, lo, hi, scratch, sample)
    if not np.isfinite(med) or m <= _SHORT:  # deviations from an infinite median may be NaN
        return _deviations_spread(v, m, med, scratch, sample)
    for i in range(_SAMPLE):
        sample[i] = abs(v[(i * m) // _SAMPLE] - med)
    sample.sort()
    low, high = _bracket(sample, _SAMPLE, lo, hi, m)
    below = 0
    c = 0
    for i in range(m):
        x = abs(v[i] - med)
        v[i] = x
        kept[c] = x
        below += x < low
        c += (x >= low) & (x <= high)
    if below <= lo and hi < below + c:
        mad = _order_mean(kept, c, lo - below, hi - below, scratch, sample)
    else:
        mad = _order_mean(v, m, lo, hi, scratch, sample)
    return 1.4826 * mad / math.sqrt(2.0)


def _shift_weights(t, lags, before, weight):  # pragma: no cover - compiled
    """``before[l, k]``, ``weight[l, k]``: ``x(t[k] - lags[l])`` is ``x[b] (1 - w) + x[b + 1] w``
    (``b`` -1: off the grid), as numpy's ``searchsorted`` (right) and weights give them."""
    K = t.size
    for li in range(lags.size):
        shift = -lags[li]
        j = 0
        for k in range(K):
            q = t[k] + shift
            while j < K and t[j] <= q:
                j += 1
            if j < K and q >= t[0]:
                jj = max(j, 1)
                before[li, k] = jj - 1
                weight[li, k] = (q - t[jj - 1]) / (t[jj] - t[jj - 1])
            else:
                before[li, k] = -1
                weight[li, k] = 0.0


def _latency_kernel(t, f_rx, f_u, tested, lags, lag_k, stride, out):  # pragma: no cover - compiled
    """``out[l, c]``: the spread of column ``c``'s deviation ``f_rx - f_u(t - lags[l])``
    where tested (NaN elsewhere; ``f_u`` between samples linearly, NaN off the grid).
    ``f_rx``, ``f_u``, ``tested``: (C, K) contiguous. Column by column: its series stay in
    the cache over the shifts."""
    K = t.size
    C = f_rx.shape[0]
    L = lags.size
    before = np.empty((L, K), dtype=np.int32)
    weight = np.empty((L, K))
    _shift_weights(t, lags, before, weight)
    ell = np.empty(K)
    v = np.empty(K)
    work = np.empty(3 * K)
    sample = np.empty(_SAMPLE)
    for c in range(C):
        for li in range(L):
            zero = lags[li] == 0.0  # numpy takes the series itself
            bl = before[li]
            wl = weight[li]
            for k in range(K):
                if zero:
                    e = f_rx[c, k] - f_u[c, k]
                else:
                    b = bl[k]
                    w = wl[k]
                    e = f_rx[c, k] - (f_u[c, b] * (1.0 - w) + f_u[c, b + 1] * w) if b >= 0 else np.nan
                ell[k] = e if tested[c, k] else np.nan
            out[li, c] = _spread(ell, K, lag_k, stride, v, work, sample)


def _spreads_kernel(ell, lag_k, stride, out):  # pragma: no cover - compiled
    """``out[c]``: the spread of ``ell[c]`` ((C, K) contiguous)."""
    C, K = ell.shape
    v = np.empty(K)
    work = np.empty(3 * K)
    sample = np.empty(_SAMPLE)
    for c in range(C):
        out[c] = _spread(ell[c], K, lag_k, stride, v, work, sample)


def _nanmedian_kernel(rows, out):  # pragma: no cover - compiled
    """``out[r]``: the median of row ``r``'s values other than NaN (NaN when none)."""
    R, L = rows.shape
    v = np.empty(L)
    work = np.empty(2 * L)
    sample = np.empty(_SAMPLE)
    for r in range(R):
        m = 0
        for i in range(L):
            x = rows[r, i]
            v[m] = x
            m += not np.isnan(x)  # without a branch
        out[r] = _median(v, m, work, sample)


def _since_kernel(t, event, out):  # pragma: no cover - compiled
    """``out[k, m]``: ``t[k]`` less the latest ``t`` up to ``k`` where ``event`` (-inf: none)."""
    K, M = event.shape
    last = np.full(M, -np.inf)
    for k in range(K):
        tk = t[k]
        for m in range(M):
            if event[k, m] and tk > last[m]:
                last[m] = tk
            out[k, m] = tk - last[m]


def _finite_kernel(x, nan, big, out):  # pragma: no cover - compiled
    """``np.nan_to_num(x, nan=nan)`` of a 3-d ``x`` (any strides) into ``out`` (C order)."""
    n0, n1, n2 = x.shape
    for i in range(n0):
        for j in range(n1):
            for m in range(n2):
                v = x[i, j, m]
                if np.isnan(v):
                    v = nan
                elif v == np.inf:
                    v = big
                elif v == -np.inf:
                    v = -big
                out[i, j, m] = v


_KERNELS: dict[str, Any] = {}
_COMPILING = threading.Lock()  # segments run on threads (forensic.replay_stream_aware)


def _kernel(name: str) -> Callable[..., None]:
    """The kernel ``name``, compiled (or loaded from numba's cache) on first use."""
    with _COMPILING:
        if not _KERNELS:
            import numba

            jit = numba.njit(cache=True, nogil=True)
            g = globals()
            for fn in ("_select", "_middle", "_bracket", "_order_mean", "_median", "_deviations_spread",
                       "_robust_spread", "_spread", "_shift_weights"):
                g[fn] = jit(g[fn])
            _KERNELS["latency"] = jit(_latency_kernel)
            _KERNELS["spreads"] = jit(_spreads_kernel)
            _KERNELS["nanmedian"] = jit(_nanmedian_kernel)
            _KERNELS["since"] = jit(_since_kernel)
            _KERNELS["finite"] = jit(_finite_kernel)
    return _KERNELS[name]


def _columns(x: np.ndarray, dtype: type = float) -> np.ndarray:
    """(K, ...) -> (C, K) contiguous."""
    return np.ascontiguousarray(x.reshape(x.shape[0], -1).T, dtype=dtype)


def latency_spreads(t: np.ndarray, f_rx: np.ndarray, f_u: np.ndarray, tested: np.ndarray, lags: np.ndarray,
                    lag_k: int, stride: int) -> np.ndarray:
    """The spread of each link's content deviation at each latency.

    Args:
        t: (K,) grid times, s (increasing).
        f_rx, f_u: (K, ...) the filtered control received and the sender's, per link.
        tested: (K, ...) where the deviation is tested (NaN elsewhere).
        lags: (L,) latencies, s (>= 0).
        lag_k: the differences' lag, samples (>= 1); ``stride``: every ``stride``-th
            difference is taken (>= 1).

    Returns:
        (L, ...) ``1.4826 MAD / sqrt 2`` of ``d[::stride]``, ``d[k] = l[k] - l[k - lag_k]``,
        ``l = f_rx - f_u(t - lag)`` where tested: the numpy code's values
        (:func:`spreads_reference`) bit for bit.
    """
    shape = f_rx.shape[1:]
    lags = np.ascontiguousarray(lags, dtype=float)
    out = np.empty((lags.size, int(np.prod(shape, dtype=np.int64))))
    _kernel("latency")(np.ascontiguousarray(t, dtype=float), _columns(f_rx), _columns(f_u),
                       _columns(tested, np.bool_), lags, int(lag_k), int(stride), out)
    return out.reshape((lags.size, *shape))


def spreads_of(ell: np.ndarray, lag_k: int, stride: int) -> np.ndarray:
    """(K, ...) -> (...): the spread of each column of ``ell`` (NaN: not tested), as
    :func:`latency_spreads` takes it."""
    out = np.empty(int(np.prod(ell.shape[1:], dtype=np.int64)))
    _kernel("spreads")(_columns(ell), int(lag_k), int(stride), out)
    return out.reshape(ell.shape[1:])


def nanmedian_rows(rows: np.ndarray) -> np.ndarray:
    """(R, L) -> (R,): each row's median ignoring NaN (NaN for an all-NaN row), as
    ``np.nanmedian(rows, axis=1)`` gives it (but for the sign of a zero median)."""
    out = np.empty(rows.shape[0])
    _kernel("nanmedian")(np.ascontiguousarray(rows, dtype=float), out)
    return out


def median_of(x: np.ndarray) -> float:
    """``float(np.median(x))`` of values without NaN (grid steps, message intervals), compiled
    (:func:`nanmedian_rows`: the same value)."""
    return float(nanmedian_rows(np.asarray(x, dtype=float).reshape(1, -1))[0])


def since_last(t: np.ndarray, event: np.ndarray) -> np.ndarray:
    """(K, ...) time since the last True of ``event`` (K, ...) (inclusive), inf before the
    first: ``t - maximum.accumulate(where(event, t, -inf))`` along time, compiled (the
    same values)."""
    K = event.shape[0]
    out = np.empty(event.shape)
    _kernel("since")(np.ascontiguousarray(t, dtype=float), np.ascontiguousarray(event.reshape(K, -1), dtype=np.bool_),
                     out.reshape(K, -1))
    return out


def nan_to_num(x: np.ndarray, nan: float = 0.0) -> np.ndarray:
    """``np.nan_to_num(x, nan=nan)`` of a float array of up to 3 dimensions (any strides),
    as a new C-ordered array in one compiled pass (the same values: infinities to the
    largest finite values)."""
    x = np.asarray(x)
    if x.dtype != np.float64 or x.ndim > 3 or x.size == 0:
        return np.ascontiguousarray(np.nan_to_num(x, nan=nan))
    out = np.empty(x.shape)
    shape3 = (1,) * (3 - x.ndim) + x.shape
    _kernel("finite")(x.reshape(shape3) if x.ndim < 3 else x, float(nan), float(np.finfo(np.float64).max),
                      out.reshape(shape3))
    return out


def spreads_reference(t: np.ndarray, f_rx: np.ndarray, f_u: np.ndarray, tested: np.ndarray, lags: np.ndarray,
                      lag_k: int, stride: int) -> np.ndarray:
    """:func:`latency_spreads` as numpy computes it (the oracle of the tests): per latency,
    the shifted series, the deviation where tested, its differences and their robust spread."""
    from forensic.link_tests import _robust_scale, _shifted

    out = []
    for lag in lags:
        ell = np.where(tested, f_rx - _shifted(f_u, t, -float(lag)), np.nan)
        d = np.full_like(ell, np.nan)
        d[lag_k:] = ell[lag_k:] - ell[:-lag_k]
        out.append(_robust_scale(d[::stride]) / math.sqrt(2.0))
    return np.stack(out)
