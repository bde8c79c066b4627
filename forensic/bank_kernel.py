"""The observer bank's recursion along time, compiled (numba): no per-sample Python.

One kernel runs every observer variant (``recovered-control``, ``measured-inputs``,
``paper``, ``paper-truth``), the detectors, the isolators (both loss hypotheses) and the
online flags and peaks, run by run and sample by sample, with the equations of the
step-by-step reference :func:`forensic.observer._run_coupled` (the test oracle; they agree
to rounding, 1e-9 in the tests). Because the kernel is sequential per run, the isolators
start at the detectors' flags in the same pass.

The discretisations are tabulated per configuration that actually occurs (mode, step
length in ns, follower model): ``cfg[b, k, j]`` indexes the tables for the step
``k -> k+1`` of follower ``j`` of run ``b``, so each follower runs its own law.

The compiled code is cached on disk (``cache=True``, beside this module or in
``NUMBA_CACHE_DIR``), so only the first run on a machine pays the compilation.

Carrying :class:`KernelState` between calls makes the recursion resumable: a long log is
processed in chunks of time with exactly the result of one call over the whole log.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Variant codes of the kernel.
VARIANT_CODES = {"recovered-control": 0, "measured-inputs": 1, "paper": 2, "paper-truth": 3}


@dataclass
class KernelState:
    """What the recursion carries from one chunk of time to the next, per run and follower.

    Attributes:
        x: (3, B, n, 4) detector, isolator and second-hypothesis isolator states.
        active: (B, n) the isolators are active (the detector has flagged).
        detected, isolated: (B, n) absolute sample index of the first flag (-1: none).
        peak_rc, peak_psi: (B, n) running peaks.
        offset: absolute index of the chunk's first sample.
    """

    x: np.ndarray
    active: np.ndarray
    detected: np.ndarray
    isolated: np.ndarray
    peak_rc: np.ndarray
    peak_psi: np.ndarray
    offset: int = 0

    @classmethod
    def empty(cls, B: int, n: int) -> KernelState:
        return cls(np.zeros((3, B, n, 4)), np.zeros((B, n), dtype=np.bool_),
                   np.full((B, n), -1, dtype=np.int64), np.full((B, n), -1, dtype=np.int64),
                   np.zeros((B, n)), np.zeros((B, n)))


_KERNEL: Any = None
#: Serialises the first compilation of each kernel: threads (the campaign's bank blocks, a
#: replay's warm-up) may ask for a kernel at once, and ``_one_run`` is rebound when compiled.
_COMPILE_LOCK = threading.Lock()


def _compiled() -> Callable[..., None]:
    """The numba kernel, compiled (or loaded from the cache) on first use."""
    global _KERNEL, _one_run
    if _KERNEL is None:
        with _COMPILE_LOCK:
            if _KERNEL is None:
                import numba

                _one_run = numba.njit(cache=True, nogil=True, fastmath={"contract"})(_one_run)
                _KERNEL = numba.njit(cache=True, nogil=True, fastmath={"contract"})(_bank_kernel)
    return _KERNEL


def load(hold: bool = False) -> None:
    """Load the bank's compiled code (and the held-message fill's when ``hold``) now, e.g.
    before threads share it."""
    _compiled()
    if hold:
        _hold()


def _bank_kernel(h, v, a, u_own, present, restart, v_prev, a_prev, u_rec, u_iso, u_alt, truth,
                 C, cfg, Pd, Gd0, Gd1, Pi, Gi0, Gi1, variant, J, J_IS, from_detector, has_alt,
                 series, x, active, detected, isolated, peak_rc, peak_psi, offset, last_chunk,
                 r_m, r_c, psi_m):  # pragma: no cover - compiled
    """The recursion, run after run (without the GIL: threads run blocks of runs,
    :mod:`forensic.bank_blocks`). Arrays (B, K, n) unless said; ``truth`` (B, K, n+1)
    (``paper-truth``); ``C`` (q, 4); ``cfg`` (B, K, n) table index of step k -> k+1 of
    follower j; tables
    transposed, (T, 4, 4) and (T, m, 4) with ``m = 4 + q`` (``[c, column, state]``); state arrays
    as :class:`KernelState` (updated in place); ``r_m``, ``r_c``, ``psi_m`` (B, K, n)
    outputs when ``series``.
    """
    for b in range(h.shape[0]):
        _one_run(b, h, v, a, u_own, present, restart, v_prev, a_prev, u_rec, u_iso, u_alt, truth,
                 C, cfg, Pd, Gd0, Gd1, Pi, Gi0, Gi1, variant, J, J_IS, from_detector, has_alt,
                 series, x, active, detected, isolated, peak_rc, peak_psi, offset, last_chunk,
                 r_m, r_c, psi_m)


def _one_run(b, h, v, a, u_own, present, restart, v_prev, a_prev, u_rec, u_iso, u_alt, truth,
             C, cfg, Pd, Gd0, Gd1, Pi, Gi0, Gi1, variant, J, J_IS, from_detector, has_alt,
             series, x, active, detected, isolated, peak_rc, peak_psi, offset, last_chunk,
             r_m, r_c, psi_m):  # pragma: no cover - compiled
    """Run ``b`` of :func:`_bank_kernel`, sample by sample."""
    _, K, n = h.shape
    K_eval = K if last_chunk else K - 1  # without the look-ahead sample of a chunk
    q = C.shape[0]
    m = 2 + q  # first-order-hold columns: v_p, a_p, y...; then u_p (zero-order) and 1
    coupled = variant >= 2
    nan = np.nan
    xd = np.empty((n, 4))
    xi = np.empty((n, 4))
    xa = np.empty((n, 4))
    nd = np.empty((n, 4))
    ni = np.empty((n, 4))
    na = np.empty((n, 4))
    w0 = np.empty(m)
    w1 = np.empty(m)
    own0 = np.empty(3)
    own1 = np.empty(3)
    for j in range(n):
        for s in range(4):
            xd[j, s] = x[0, b, j, s]
            xi[j, s] = x[1, b, j, s]
            xa[j, s] = x[2, b, j, s]
    for k in range(K_eval):
        # Re-initialise where a vehicle starts or a data gap ends.
        for j in range(n):
            if restart[b, k, j]:
                xd[j, 0] = h[b, k, j]
                xd[j, 1] = v[b, k, j]
                xd[j, 2] = a[b, k, j]
                xd[j, 3] = u_own[b, k, j]
                for s in range(4):
                    xi[j, s] = xd[j, s]
                    xa[j, s] = xd[j, s]
        # Residuals, detection, isolator start, isolation.
        for j in range(n):
            hk = h[b, k, j]
            r = hk - xd[j, 0]
            rc = r * r
            if coupled:
                e = 0.0
                if j > 0:
                    d0 = h[b, k, j - 1] - xd[j - 1, 0]
                    d1 = v[b, k, j - 1] - xd[j - 1, 1]
                    d2 = a[b, k, j - 1] - xd[j - 1, 2]
                    e = d0 * d0 + d1 * d1 + d2 * d2
                    if variant == 3:
                        du = truth[b, k, j] - xd[j - 1, 3]
                        du2 = du * du
                        if np.isfinite(du2):
                            e += du2
                        elif du2 > 0:  # +inf: nan_to_num's largest float
                            e += 1.7976931348623157e308
                rc = rc - e
                if rc < 0.0:
                    rc = 0.0
            ok = present[b, k, j]
            if ok and rc > J and not active[b, j]:
                detected[b, j] = offset + k
                active[b, j] = True
                if from_detector:
                    for s in range(4):
                        xi[j, s] = xd[j, s]
                        xa[j, s] = xd[j, s]
                else:
                    xi[j, 0] = hk
                    xi[j, 1] = v[b, k, j]
                    xi[j, 2] = a[b, k, j]
                    xi[j, 3] = u_own[b, k, j]
                    for s in range(4):
                        xa[j, s] = xi[j, s]
            hi = xi[j, 0]
            if has_alt and abs(hk - xa[j, 0]) < abs(hk - hi):
                hi = xa[j, 0]
            p = hk - hi
            if ok:
                if rc > peak_rc[b, j]:
                    peak_rc[b, j] = rc
                if active[b, j]:
                    ap = abs(p)
                    if ap > peak_psi[b, j]:
                        peak_psi[b, j] = ap
                    if ap > J_IS and isolated[b, j] < 0:
                        isolated[b, j] = offset + k
            if series:
                if ok:
                    r_m[b, k, j] = r
                    r_c[b, k, j] = rc
                    psi_m[b, k, j] = p if active[b, j] else nan
                else:
                    r_m[b, k, j] = nan
                    r_c[b, k, j] = nan
                    psi_m[b, k, j] = nan
        if k == K - 1:
            break
        for j in range(n):
            c = cfg[b, k, j]
            # Inputs of follower j: the predecessor's kinematics, the own outputs.
            if coupled:
                if j == 0:
                    vp0 = v_prev[b, k, 0]
                    ap0 = a_prev[b, k, 0]
                    up = ap0
                    vpi0 = vp0
                    api0 = ap0
                else:
                    vp0 = xd[j - 1, 1]
                    ap0 = xd[j - 1, 2]
                    up = xd[j - 1, 3]
                    if active[b, j - 1]:
                        vpi0 = xi[j - 1, 1]
                        api0 = xi[j - 1, 2]
                    else:
                        vpi0 = vp0
                        api0 = ap0
                vp1, ap1, vpi1, api1 = vp0, ap0, vpi0, api0  # estimates: zero-order hold
            else:
                vp0 = v_prev[b, k, j]
                ap0 = a_prev[b, k, j]
                vp1 = v_prev[b, k + 1, j]
                ap1 = a_prev[b, k + 1, j]
                vpi0, api0, vpi1, api1 = vp0, ap0, vp1, ap1
                if variant == 0:
                    up = u_rec[b, k, j]
                elif j == 0:
                    up = a_prev[b, k, 0]
                else:
                    up = xd[j - 1, 3]
            own0[0] = h[b, k, j]
            own0[1] = v[b, k, j]
            own0[2] = a[b, k, j]
            own1[0] = h[b, k + 1, j]
            own1[1] = v[b, k + 1, j]
            own1[2] = a[b, k + 1, j]
            for r_ in range(q):
                y0 = 0.0
                y1 = 0.0
                for cc in range(3):
                    if C[r_, cc] != 0.0:
                        y0 += C[r_, cc] * own0[cc]
                        y1 += C[r_, cc] * own1[cc]
                w0[2 + r_] = y0
                w1[2 + r_] = y1
            # Detector.
            w0[0] = vp0
            w0[1] = ap0
            w1[0] = vp1
            w1[1] = ap1
            # The tables are transposed, (T, column, state): the four states of each
            # column are contiguous, so each update is one vector operation per column, and
            # each state's sum is taken in the order of the reference (the same bits).
            z0 = Gd0[c, m, 0] * up + Gd0[c, m + 1, 0]
            z1 = Gd0[c, m, 1] * up + Gd0[c, m + 1, 1]
            z2 = Gd0[c, m, 2] * up + Gd0[c, m + 1, 2]
            z3 = Gd0[c, m, 3] * up + Gd0[c, m + 1, 3]
            for t in range(4):
                xt = xd[j, t]
                z0 += Pd[c, t, 0] * xt
                z1 += Pd[c, t, 1] * xt
                z2 += Pd[c, t, 2] * xt
                z3 += Pd[c, t, 3] * xt
            for t in range(m):
                p0 = w0[t]
                p1 = w1[t]
                z0 += Gd0[c, t, 0] * p0 + Gd1[c, t, 0] * p1
                z1 += Gd0[c, t, 1] * p0 + Gd1[c, t, 1] * p1
                z2 += Gd0[c, t, 2] * p0 + Gd1[c, t, 2] * p1
                z3 += Gd0[c, t, 3] * p0 + Gd1[c, t, 3] * p1
            nd[j, 0] = z0
            nd[j, 1] = z1
            nd[j, 2] = z2
            nd[j, 3] = z3
            # Isolators (shared first-order-hold part, own u column).
            w0[0] = vpi0
            w0[1] = api0
            w1[0] = vpi1
            w1[1] = api1
            ui = u_iso[b, k, j]
            ua = u_alt[b, k, j] if has_alt else 0.0
            f0 = Gi0[c, m + 1, 0]
            f1 = Gi0[c, m + 1, 1]
            f2 = Gi0[c, m + 1, 2]
            f3 = Gi0[c, m + 1, 3]
            for t in range(m):
                p0 = w0[t]
                p1 = w1[t]
                f0 += Gi0[c, t, 0] * p0 + Gi1[c, t, 0] * p1
                f1 += Gi0[c, t, 1] * p0 + Gi1[c, t, 1] * p1
                f2 += Gi0[c, t, 2] * p0 + Gi1[c, t, 2] * p1
                f3 += Gi0[c, t, 3] * p0 + Gi1[c, t, 3] * p1
            i0 = f0 + Gi0[c, m, 0] * ui
            i1 = f1 + Gi0[c, m, 1] * ui
            i2 = f2 + Gi0[c, m, 2] * ui
            i3 = f3 + Gi0[c, m, 3] * ui
            e0 = f0 + Gi0[c, m, 0] * ua
            e1 = f1 + Gi0[c, m, 1] * ua
            e2 = f2 + Gi0[c, m, 2] * ua
            e3 = f3 + Gi0[c, m, 3] * ua
            for t in range(4):
                xt = xi[j, t]
                yt = xa[j, t]
                i0 += Pi[c, t, 0] * xt
                i1 += Pi[c, t, 1] * xt
                i2 += Pi[c, t, 2] * xt
                i3 += Pi[c, t, 3] * xt
                e0 += Pi[c, t, 0] * yt
                e1 += Pi[c, t, 1] * yt
                e2 += Pi[c, t, 2] * yt
                e3 += Pi[c, t, 3] * yt
            ni[j, 0] = i0
            ni[j, 1] = i1
            ni[j, 2] = i2
            ni[j, 3] = i3
            na[j, 0] = e0
            na[j, 1] = e1
            na[j, 2] = e2
            na[j, 3] = e3
        for j in range(n):
            for s in range(4):
                xd[j, s] = nd[j, s]
                xi[j, s] = ni[j, s]
                xa[j, s] = na[j, s]
    for j in range(n):
        for s in range(4):
            x[0, b, j, s] = xd[j, s]
            x[1, b, j, s] = xi[j, s]
            x[2, b, j, s] = xa[j, s]


def run_kernel(arrays: dict[str, np.ndarray], C: np.ndarray, cfg: np.ndarray,
               tables: tuple[np.ndarray, ...], variant: str, J: float, J_IS: float,
               from_detector: bool, state: KernelState, series: bool, last_chunk: bool = True,
               out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Advance the bank over one chunk of samples.

    Args:
        arrays: ``h, v, a, u_own, present, restart, v_prev, a_prev, u_rec, u_iso`` and
            optionally ``u_alt``, ``truth``, each (B, K, n) (``truth`` (B, K, n+1)).
        C: (q, 4) output matrix.
        cfg: (B, K, n) int table index of each step and follower (the last sample unused
            when ``last_chunk``); a broadcast view is used as it is (not copied).
        tables: ``(Pd, G0d, G1d, Pi, G0i, G1i)``.
        state: carried state, updated in place; ``offset`` is advanced by the caller.
        series: return ``(r_m, r_c, psi_m)`` (B, K, n), else None.
        last_chunk: False: the chunk's last sample is a look-ahead (the first sample of the
            next chunk): the state is advanced to it, its residuals are left to the next call.
        out: when ``series``, C-contiguous float arrays (B, K or K-1, n) to write the
            series into (e.g. a block's rows of a batch's outputs); new arrays if None.

    Returns:
        The residual series of the chunk's evaluated samples (B, K or K-1, n), or None.
    """
    h = arrays["h"]
    B, K, n = h.shape
    alt = arrays.get("u_alt")
    truth = arrays.get("truth")
    K_eval = K if last_chunk else K - 1
    shape = (B, K_eval, n) if series else (0, 0, 0)
    if out is None or not series:
        out = (np.empty(shape), np.empty(shape), np.empty(shape))
    elif any(x.shape != shape or x.dtype != np.float64 or not x.flags.c_contiguous for x in out):
        raise ValueError(f"the series outputs must be C-contiguous float64 arrays of shape {shape}")
    _compiled()(h, arrays["v"], arrays["a"], arrays["u_own"], arrays["present"], arrays["restart"],
                arrays["v_prev"], arrays["a_prev"], arrays["u_rec"], arrays["u_iso"],
                alt if alt is not None else arrays["u_iso"],
                truth if truth is not None else np.zeros((1, 1, 1)),
                np.ascontiguousarray(C, dtype=float), np.asarray(cfg, dtype=np.int64),
                *(np.ascontiguousarray(np.swapaxes(x, 1, 2)) for x in tables),
                VARIANT_CODES[variant], float(J), float(J_IS), bool(from_detector), alt is not None,
                bool(series), state.x, state.active, state.detected, state.isolated, state.peak_rc,
                state.peak_psi, int(state.offset), bool(last_chunk), *out)
    return out if series else None


_SVF: Any = None


def _svf_kernel(w, dt_index, Phi, g0, g1, restart, out):  # pragma: no cover - compiled
    """State-variable filter along time, one column at a time: ``w`` (K, N), ``dt_index``
    (K,) table row of step k -> k+1, tables (D, 3, 3), (D, 3), (D, 3), ``restart`` (K, N),
    ``out`` (K, 3, N) written."""
    K, N = w.shape
    x0 = np.zeros(N)
    x1 = np.zeros(N)
    x2 = np.zeros(N)
    for k in range(K):
        for c in range(N):
            if restart[k, c]:
                x0[c] = w[k, c]
                x1[c] = 0.0
                x2[c] = 0.0
            out[k, 0, c] = x0[c]
            out[k, 1, c] = x1[c]
            out[k, 2, c] = x2[c]
        if k == K - 1:
            break
        d = dt_index[k]
        for c in range(N):
            a0, a1, a2 = x0[c], x1[c], x2[c]
            u0, u1 = w[k, c], w[k + 1, c]
            x0[c] = Phi[d, 0, 0] * a0 + Phi[d, 0, 1] * a1 + Phi[d, 0, 2] * a2 + g0[d, 0] * u0 + g1[d, 0] * u1
            x1[c] = Phi[d, 1, 0] * a0 + Phi[d, 1, 1] * a1 + Phi[d, 1, 2] * a2 + g0[d, 1] * u0 + g1[d, 1] * u1
            x2[c] = Phi[d, 2, 0] * a0 + Phi[d, 2, 1] * a1 + Phi[d, 2, 2] * a2 + g0[d, 2] * u0 + g1[d, 2] * u1


def svf_run(w: np.ndarray, dt_index: np.ndarray, tables: tuple[np.ndarray, np.ndarray, np.ndarray],
            restart: np.ndarray) -> np.ndarray:
    """Run a state-variable filter over columns of ``w`` (K, N), restarting where
    ``restart`` (K, N); ``tables`` ``(Phi (D, 3, 3), g0 (D, 3), g1 (D, 3))`` per step length,
    ``dt_index`` (K,) (last entry unused). Returns (K, 3, N) states."""
    global _SVF
    if _SVF is None:
        with _COMPILE_LOCK:
            if _SVF is None:
                import numba

                _SVF = numba.njit(cache=True, nogil=True, fastmath={"contract"})(_svf_kernel)
    K, N = w.shape
    out = np.empty((K, 3, N))
    _SVF(np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(dt_index, dtype=np.int64),
         *(np.ascontiguousarray(x, dtype=float) for x in tables), np.ascontiguousarray(restart, dtype=np.bool_), out)
    return out


def _hold_kernel(values, out):  # pragma: no cover - compiled
    B, K, n = values.shape
    last = np.empty(n)
    for b in range(B):
        last[:] = np.nan
        for k in range(K):
            for j in range(n):
                x = values[b, k, j]
                if not np.isnan(x):
                    last[j] = x
                out[b, k, j] = last[j]


_HOLD: Callable[..., None] | None = None


def _hold() -> Callable[..., None]:
    global _HOLD
    if _HOLD is None:
        with _COMPILE_LOCK:
            if _HOLD is None:
                import numba

                _HOLD = numba.njit(cache=True, nogil=True)(_hold_kernel)
    return _HOLD


def hold_last_runs(values: np.ndarray) -> np.ndarray:
    """Forward fill of NaN along axis 1 of a (B, K, n) float array with the last non-NaN
    value (NaN before the first), compiled: values are copied, never computed, so the
    result is :func:`forensic.observer.hold_last`'s bit for bit (tested)."""
    out = np.empty(values.shape)
    _hold()(values, out)
    return out
