"""The recovered control ``u = a + Sigma da/dt`` of a batch, compiled (numba, cached).

:func:`recovered_runs` is :func:`forensic.observer.recovered_control` for the bank's (B, K,
n+1) arrays with time on axis 1, in one pass instead of numpy's dozen (whose operands
broadcast the steps over a short vehicle axis): the same formulas in the same order, without
contraction to fused multiply-adds, so the values are numpy's bit for bit (tested) for every
path: uniform or uneven steps, every sample present or not.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_KERNEL: Any = None


def _recovered_kernel(a, ok, dt, sigma, uniform, inv_step, all_ok, out):  # pragma: no cover - compiled
    """``a``, ``ok`` (B, K, n1), ``dt`` (K-1,) steps, ``sigma`` (n1,); ``out`` written."""
    B, K, n1 = a.shape
    for b in range(B):
        for j in range(n1):
            sg = sigma[j]
            half = 0.5 * sg
            for k in range(K):
                # slope of step k-1 -> k (back) and of k -> k+1 (forward), as numpy's passes
                x = a[b, k, j] if (all_ok or ok[b, k, j]) else 0.0
                if k + 1 < K:
                    x1 = a[b, k + 1, j] if (all_ok or ok[b, k + 1, j]) else 0.0
                    fwd = x1 - x
                    fwd = fwd * inv_step if uniform else fwd / dt[k]
                if k > 0:
                    x0 = a[b, k - 1, j] if (all_ok or ok[b, k - 1, j]) else 0.0
                    back = x - x0
                    back = back * inv_step if uniform else back / dt[k - 1]
                if all_ok:
                    if k == 0:
                        out[b, k, j] = x + sg * fwd
                    elif k == K - 1:
                        out[b, k, j] = x + sg * back
                    elif uniform:
                        out[b, k, j] = x + (back + fwd) * half
                    else:
                        wb = dt[k]
                        wf = dt[k - 1]
                        out[b, k, j] = x + sg * (back * (wb / (wb + wf)) + fwd * (wf / (wb + wf)))
                    continue
                if not ok[b, k, j]:
                    out[b, k, j] = 0.0
                    continue
                fwd_ok = k + 1 < K and ok[b, k + 1, j]
                back_ok = k > 0 and ok[b, k - 1, j]
                if k == 0:
                    g = fwd if fwd_ok else 0.0
                elif k == K - 1:
                    g = back if back_ok else 0.0
                elif fwd_ok and back_ok:
                    wb = dt[k]
                    wf = dt[k - 1]
                    g = (back * wb + fwd * wf) / (wb + wf)
                elif fwd_ok:
                    g = fwd
                elif back_ok:
                    g = back
                else:
                    g = 0.0
                out[b, k, j] = x + sg * g


def recovered_runs(a: np.ndarray, ok: np.ndarray, t_s: np.ndarray, sigma: float | np.ndarray, uniform: bool,
                   step0: float, all_ok: bool) -> np.ndarray:
    """:func:`forensic.observer.recovered_control` of (B, K, n1) ``a`` (time on axis 1,
    K >= 2), with its decisions made: where samples are ``ok``, whether the steps are
    ``uniform`` (then ``step0``) and whether every sample is ok (``all_ok``). Returns
    (B, K, n1)."""
    global _KERNEL
    if _KERNEL is None:
        import numba

        _KERNEL = numba.njit(cache=True, nogil=True)(_recovered_kernel)
    n1 = a.shape[2]
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (n1,)).copy()
    out = np.empty(a.shape)
    _KERNEL(a, ok, np.diff(t_s), sig, bool(uniform), 1.0 / step0 if uniform else 1.0, bool(all_ok), out)
    return out
