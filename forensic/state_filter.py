"""The third-order state-variable filter ``1 / (tau s + 1)^3``: a signal and its first two
derivatives without numeric differentiation, discretised exactly per step."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import signal as sps
from scipy.linalg import expm, solve_discrete_lyapunov

from forensic.link_kernel import nan_to_num
from forensic.trace_values import NS_PER_S, ns_to_s, s_to_ns

# --------------------------------------------------------------------------------------
# The state-variable filter
# --------------------------------------------------------------------------------------

#: Steps discretised (matrix exponential) and their transfer functions, shared by every
#: filter of the process: (tau, step, hold) -> step; (Phi, Bd, g1) -> the three filters'
#: (b, a). The same values as computed anew; at most ``_CACHED`` of each.
_STEPS: dict[tuple[float, float, bool], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
_TRANSFER: dict[tuple[bytes, bytes, bytes], list[tuple[np.ndarray, np.ndarray]]] = {}
_CACHED = 4096


class StateVariableFilter:
    """``F(s) = 1 / (tau s + 1)^3`` with states ``[x_f, x_f', x_f'']``, discretised exactly.

    A measured signal is held first-order (linear between samples), a received message
    zero-order; each step length is discretised once (matrix exponential) and cached.
    """

    def __init__(self, tau_s: float) -> None:
        self.tau_s = float(tau_s)
        t = self.tau_s
        self.A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1 / t**3, -3 / t**2, -3 / t]])
        self.B = np.array([0.0, 0.0, 1 / t**3])
        self._cache: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def step(self, dt_s: float, first_order: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Phi (3,3), g_now (3,), g_next (3,))`` with ``x+ = Phi x + g_now w_k + g_next w_{k+1}``."""
        key = (s_to_ns(dt_s), first_order)
        hit = self._cache.get(key)
        if hit is None:
            exact = (self.tau_s, float(dt_s), first_order)  # the same step of every filter of this tau
            hit = _STEPS.get(exact)
            if hit is None:
                big = np.zeros((5, 5))
                big[:3, :3] = self.A * dt_s
                big[:3, 3] = self.B * dt_s
                big[3, 4] = 1.0
                E = expm(big)
                Phi, g_const, g_ramp = E[:3, :3], E[:3, 3], E[:3, 4]
                hit = (Phi, g_const - g_ramp, g_ramp) if first_order else (Phi, g_const, np.zeros(3))
                if len(_STEPS) < _CACHED:
                    _STEPS[exact] = hit
            self._cache[key] = hit
        return hit

    def run(self, w: np.ndarray, t_s: np.ndarray, restart: np.ndarray, first_order: bool) -> np.ndarray:
        """Filter columns of ``w`` along time (the reference path: one step at a time).

        Args:
            w: (K, N) input signals (finite where ``restart`` or running).
            t_s: (K,) sample times, s.
            restart: (K, N) start from steady state at this sample (``[w_k, 0, 0]``).
            first_order: first-order hold of the input (measurements), else zero-order.

        Returns:
            (K, 3, N) filter states: filtered signal, its first and second derivative.
        """
        K, N = w.shape
        out = np.empty((K, 3, N))
        x = np.zeros((3, N))
        dt = np.diff(t_s)
        for k in range(K):
            rs = restart[k]
            if rs.any():
                x[:, rs] = 0.0
                x[0, rs] = w[k, rs]
            out[k] = x
            if k == K - 1:
                break
            Phi, g0, g1 = self.step(float(dt[k]), first_order)
            x = Phi @ x + np.outer(g0, w[k]) + np.outer(g1, w[k + 1])
        return out

    def run_compiled(self, w: np.ndarray, t_s: np.ndarray, restart: np.ndarray, first_order: bool) -> np.ndarray:
        """:meth:`run` compiled (:func:`forensic.bank_kernel.svf_run`): any steps, restarts
        at data gaps; the same arguments and result (to rounding)."""
        from forensic.bank_kernel import svf_run

        K = w.shape[0]
        dt_ns = np.round(np.diff(np.asarray(t_s, dtype=float)) * NS_PER_S).astype(np.int64)
        uniq, idx = np.unique(dt_ns, return_inverse=True)
        steps = [self.step(ns_to_s(d), first_order) for d in uniq] or [self.step(0.1, first_order)]
        tables = tuple(np.array([s[i] for s in steps]) for i in range(3))
        dt_index = np.zeros(K, dtype=np.int64)
        dt_index[:K - 1] = idx
        return svf_run(w, dt_index, tables, restart)

    def run_uniform(self, w: np.ndarray, dt_s: float, first_order: bool) -> np.ndarray:
        """The same on a uniform grid from steady state at the first sample, with
        :func:`scipy.signal.lfilter` (compiled, no per-sample Python).

        Args:
            w: (K, N) input signals, all finite.

        Returns:
            (K, 3, N), equal to :meth:`run` with a restart at sample 0 only (to rounding).
        """
        Phi, g0, g1 = self.step(dt_s, first_order)
        # xi_{k+1} = Phi xi_k + (Phi g1 + g0) w_k,  x_k = xi_k + g1 w_k.
        Bd = (Phi @ g1 + g0)[:, None]
        key = (Phi.tobytes(), Bd.tobytes(), g1.tobytes())
        tf = _TRANSFER.get(key)
        if tf is None:
            tf = []
            for j in range(3):
                b, a = sps.ss2tf(Phi, Bd, np.eye(3)[j:j + 1], np.array([[g1[j]]]))
                b = np.atleast_1d(np.squeeze(b))
                tf.append((np.concatenate([b, np.zeros(len(a) - len(b))]) if len(b) < len(a) else b, a))
            if len(_TRANSFER) < _CACHED:
                _TRANSFER[key] = tf
        nums, dens, inits = [], [], []
        for b, a in tf:
            inits.append(_zi_for_constant(b, a, w[0]))  # steady state at the first value: [w_0, 0, 0]
            nums.append(b / a[0])  # normalised as lfilter does
            dens.append(a / a[0])
        return lfilter_states(np.array(nums), np.array(dens), np.array(inits), w)

    def stationary(self, dt_s: float, first_order: bool) -> tuple[np.ndarray, np.ndarray]:
        """Covariance of the states for unit-variance white samples, and the lag-one
        covariance ``Cov(x_{k+1}, x_k)``: (3, 3) each."""
        Phi, g0, g1 = self.step(dt_s, first_order)
        Bd = Phi @ g1 + g0
        P_xi = solve_discrete_lyapunov(Phi, np.outer(Bd, Bd))
        P = P_xi + np.outer(g1, g1)
        lag1 = Phi @ P_xi + np.outer(Bd, g1)
        return P, lag1

    def hold_mismatch(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Covariance of the difference between the states of a held (zero-order) and an
        interpolated (first-order) reading of the same unit-variance white samples, and its
        lag-one covariance: (3, 3) each. What a residual combining interpolated readings
        misses of a controller that held its noisy readings between samples."""
        Phi, g0f, g1f = self.step(dt_s, True)
        _, g0z, g1z = self.step(dt_s, False)
        d0 = g1f - g1z
        dB = (Phi @ g1f + g0f) - (Phi @ g1z + g0z)
        Q = solve_discrete_lyapunov(Phi, np.outer(dB, dB))
        return np.outer(d0, d0) + Q, np.outer(dB, d0) + Phi @ Q


# --------------------------------------------------------------------------------------
# The noise-aware detector's signals, filtered (forensic.control_residual)
# --------------------------------------------------------------------------------------

@dataclass
class FilteredSignals:
    """Filtered signals of every follower, (K, 3, B, n) each: ``[x_f, x_f', x_f'']``."""

    gap: np.ndarray
    speed: np.ndarray
    pred_speed: np.ndarray
    accel: np.ndarray
    pred_accel: np.ndarray
    true_accel: np.ndarray  # bias removed: the estimate of what the engine did
    true_pred_accel: np.ndarray
    received: list[np.ndarray]  # one per loss hypothesis of the isolator


def filter_signals(svf: StateVariableFilter, own: list[np.ndarray], vehicles: list[np.ndarray],
                   zoh: list[np.ndarray], lead: list[np.ndarray], t: np.ndarray, restart: np.ndarray,
                   simple: bool) -> FilteredSignals:
    """Filter the signals of :class:`FilteredSignals`.

    Args:
        own: (B, K, n) ``gap``, ``speed``, ``pred_speed`` (first-order hold).
        vehicles: (B, K, n+1) accelerations of every vehicle, measured and bias removed:
            their columns ``1:`` are ``accel``, ``true_accel``, their columns ``:-1``
            ``pred_accel``, ``true_pred_accel`` (first-order hold).
        zoh: (B, K, n) the received controls (zero-order hold).
        lead: (B, K) the leader's accelerations, measured and bias removed: follower 1's
            predecessor control, held like a message (zero-order hold), in column 0 of
            ``pred_accel`` and ``true_pred_accel``.
        restart: (B, K, n) where each follower's filters restart.
        simple: a uniform grid with every sample present (no restart): each vehicle's
            acceleration is filtered once, for itself and for its follower, and the leader's
            signals on their own columns (each column is filtered alone: the same values).
    """
    B, K, n = own[0].shape
    N = B * n

    def cols(x: np.ndarray) -> np.ndarray:
        return nan_to_num(np.swapaxes(x, 0, 1)).reshape(K, -1)

    if simple:
        dt = float(t[1] - t[0])
        nv = B * (n + 1)
        XU = svf.run_uniform(np.concatenate([cols(x) for x in (*own, *vehicles)], axis=1), dt, first_order=True)
        # Views of the filtered columns (no copies): a vehicle's acceleration is its own
        # (columns 1:) and its follower's predecessor's (columns :-1); the leader's column
        # 0 of the latter is only the predecessor's, replaced by its held control below.
        parts = [XU[:, :, c * N:(c + 1) * N].reshape(K, 3, B, n) for c in range(len(own))]
        for c in range(len(vehicles)):
            V = XU[:, :, len(own) * N + c * nv:len(own) * N + (c + 1) * nv].reshape(K, 3, B, n + 1)
            parts += [V[..., 1:], V[..., :-1]]
        ZU = svf.run_uniform(np.concatenate([cols(x) for x in zoh] + [nan_to_num(x.T) for x in lead], axis=1), dt,
                             first_order=False)
        XZ = ZU[:, :, :len(zoh) * N].reshape(K, 3, len(zoh), B, n)
        L = ZU[:, :, len(zoh) * N:].reshape(K, 3, len(lead), B)
        for c in range(len(lead)):  # follower 1's predecessor control: the leader's, held
            parts[len(own) + 2 * c + 1][:, :, :, 0] = L[:, :, c]
        return FilteredSignals(*parts, received=[XZ[:, :, c] for c in range(len(zoh))])
    else:
        foh = [*own, *(v for x in vehicles for v in (x[:, :, 1:], x[:, :, :-1]))]
        leaders = []
        for x in lead:
            col0 = np.zeros((B, K, n))
            col0[:, :, 0] = np.nan_to_num(x)
            leaders.append(col0)
        rs = np.swapaxes(restart, 0, 1).reshape(K, N)
        XF = svf.run_compiled(np.concatenate([cols(x) for x in foh], axis=1), t, np.tile(rs, (1, len(foh))),
                              first_order=True).reshape(K, 3, len(foh), B, n)
        Z = np.concatenate([cols(x) for x in (*zoh, *leaders)], axis=1)
        XZ = svf.run_compiled(Z, t, np.tile(rs, (1, len(zoh) + len(lead))), first_order=False)
        XZ = XZ.reshape(K, 3, len(zoh) + len(lead), B, n)
        L = XZ[:, :, len(zoh):, :, 0]
    for c in range(len(lead)):  # follower 1's predecessor control: the leader's, held
        XF[:, :, len(own) + 2 * c + 1, :, 0] = L[:, :, c]
    return FilteredSignals(*(XF[:, :, c] for c in range(XF.shape[2])), received=[XZ[:, :, c] for c in range(len(zoh))])


def _lfilter_kernel(b, a, zi, w, out):  # pragma: no cover - compiled
    """Three filters of :func:`scipy.signal.lfilter` (transposed direct form II, its
    operations in its order) on the columns of ``w`` (K, N) in one pass: ``b``, ``a`` (3, L)
    normalised, ``zi`` (3, L - 1, N) initial delays, ``out`` (K, 3, N) written."""
    K, N = w.shape
    L = b.shape[1]
    z = zi.copy()
    for k in range(K):  # the columns innermost (in SIMD lanes): each column's operations unchanged
        x = w[k]
        for j in range(3):
            y = out[k, j]
            zj = z[j]
            b0 = b[j, 0]
            for c in range(N):
                y[c] = zj[0, c] + b0 * x[c]
            for m in range(L - 2):
                bm, am = b[j, m + 1], a[j, m + 1]
                for c in range(N):
                    zj[m, c] = zj[m + 1, c] + x[c] * bm - y[c] * am
            bl, al = b[j, L - 1], a[j, L - 1]
            for c in range(N):
                zj[L - 2, c] = x[c] * bl - y[c] * al


_LFILTER: Callable[..., None] | None = None


def lfilter_states(b: np.ndarray, a: np.ndarray, zi: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``scipy.signal.lfilter(b[j], a[j], w, axis=0, zi=zi[j])`` for j = 0, 1, 2 as one
    compiled pass (numba, no fast-math: the same operations in the same order, so the same
    values bit for bit, tested), stacked (K, 3, N).

    Args:
        b, a: (3, L) numerators and denominators, normalised (``a[:, 0] == 1``), of one length.
        zi: (3, L - 1, N) initial delays; ``w``: (K, N) the inputs.
    """
    global _LFILTER
    if _LFILTER is None:
        import numba

        _LFILTER = numba.njit(cache=True, nogil=True)(_lfilter_kernel)
    out = np.empty((w.shape[0], 3, w.shape[1]))
    _LFILTER(np.ascontiguousarray(b, dtype=float), np.ascontiguousarray(a, dtype=float),
             np.ascontiguousarray(zi, dtype=float), np.ascontiguousarray(w, dtype=float), out)
    return out


def _zi_for_constant(b: np.ndarray, a: np.ndarray, w0: np.ndarray) -> np.ndarray:
    """Initial conditions of :func:`scipy.signal.lfilter` (transposed direct form II) for
    the steady state of a constant input ``w0`` (N,): (len(a) - 1, N)."""
    n = len(a) - 1
    b = np.concatenate([b, np.zeros(n + 1 - len(b))]) if len(b) < n + 1 else b
    # Steady state y = G w0, G = sum(b) / sum(a); z_i = sum_{j>i} (b_j w0 - a_j y).
    gain = np.sum(b) / np.sum(a)
    z = np.empty((n, w0.size))
    for i in range(n):
        z[i] = np.sum(b[i + 1:]) * w0 - np.sum(a[i + 1:]) * gain * w0
    return z


