"""Identification with the law driven by the logged signals (the default method).

A vehicle's controller acts on what its sensors read, and a log made on the vehicle
records those readings: its own gap, speed and acceleration, its predecessor's speed and
acceleration, and the V2V payload it held. Driven by those logged signals, the law
``tau du/dt = -u + kp e + kd de/dt + kdd d2e/dt2 + ff_u u_p + ff_a a_p`` (``e = h - s - T
v``; :mod:`forensic.model`) gives the control ``u`` the controller computed, with no
errors in variables: the sensor noise is part of the input, and it excites the law. The
only thing to predict is the plant's answer, the engine lag ``Sigma da/dt = u - a``: the
residual is the measured acceleration minus the lagged control (the accelerometer's noise,
its offset ``accel_bias_mps2`` and the unmodelled disturbances).

Within a sample step the controller reads its held measurement plus the step's change of
the true signal; that change is the lag's own state for ``a``, and for the others what is
known at the step's start (:func:`step_changes`). The payload ``u_p`` is held over the
step, as a controller holds a message. A noise model (:data:`GAIN`) corrects the lag's
state by the measured error; intervals add a slow-disturbance allowance
(:func:`_slow_allowance`).

The accelerometer offset and the standstill distance are both constants of the predicted
acceleration and cannot be told apart by it; the offset is pinned by the kinematics, per
block: the mean measured acceleration minus the block's change of speed over its length
(:func:`kinematic_bias`), pseudo-residuals fitted with the rest.

Each run (contiguous samples in one mode) starts from a local fit of ``a`` and ``da/dt``
(``u = a + Sigma da/dt``); its first :data:`BURN_S` are not counted (the start's error
decays with the law's and the lag's time constants).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares

from forensic import identification as idf
from forensic.errors import ModelError
from forensic.model import follower_matrices

#: Seconds at a run's start whose residuals are not counted (the start's error decays).
BURN_S = 5.0
#: The held inputs are ``[h, v, a, v_p, a_p, u_p, 1]``; the first ``RAMPED`` also change
#: within a step (:func:`step_changes`).
RAMPED = 5
#: Multi-start: starts run briefly (this many evaluations) when there are more than
#: ``SCREEN_KEEP``, and the best ``SCREEN_KEEP`` are polished.
SCREEN_NFEV = 20
SCREEN_KEEP = 2
#: Lag over which the block scores are taken as correlated (Bartlett weights): a slow
#: disturbance correlates neighbouring blocks.
BLOCK_LAGS = 1


#: The noise model's parameter: the gain with which each measured acceleration corrects the
#: lag's predicted state (a first-order Kalman update; 0: output error, 1: the plant's
#: state read from the accelerometer).
GAIN = "innovation_gain"
GAIN_BOUNDS = (0.0, 1.0)
GAIN_START = 0.1


class _Layout(idf._Layout):
    """:class:`forensic.identification._Layout` with the noise model's gain last."""

    @property
    def names(self) -> list[tuple[int | None, str]]:
        return [*super().names, (None, GAIN)]

    def unpack(self, x: np.ndarray) -> dict[int, dict[str, float]]:
        out = super().unpack(x[:-1])
        for p in out.values():
            p[GAIN] = float(x[-1])
        return out

    def start(self, k: int) -> np.ndarray:
        return np.array([GAIN_START if n == GAIN else idf.STARTS[k][n] for _, n in self.names])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = zip(*(idf.BOUNDS[n] for _, n in self.names), strict=True)
        return np.array(lo), np.array(hi)

    @property
    def bias_index(self) -> int:
        return len(self.names) - 2


@dataclass
class LawData:
    """One follower's logged signals, runs concatenated.

    Attributes:
        q: (K, 7) held inputs ``[h, v, a, v_p, a_p, u_p, 1]`` at each sample.
        rho: (K, 5) change of ``[h, v, a, v_p, a_p]`` over the step to the next sample
            (0 at a run's last sample); the ``a`` column is replaced by the lag's prediction.
        dt_index: (K,) row of the step's length in ``dt_s`` (D,).
        run0: (R,) first sample of each run; start: (R, 2) ``[a, da/dt]`` there (local fit).
        a: (K,) measured acceleration, the fitted output.
        use: (K,) samples whose residual counts (after the burn-in, blocks kept).
        mode: (K,) mode; block: (K,) block label; t_s: (K,) time; log: (K,) log index.
        kin: (G, 3) per block ``[block label, kinematic offset estimate, its weight]``.
    """

    q: np.ndarray
    rho: np.ndarray
    dt_index: np.ndarray
    dt_s: np.ndarray
    run0: np.ndarray
    start: np.ndarray
    a: np.ndarray
    use: np.ndarray
    mode: np.ndarray
    block: np.ndarray
    t_s: np.ndarray
    log: np.ndarray
    kin: np.ndarray

    def subset(self, keep: np.ndarray) -> LawData:
        """The same signals with only ``keep`` samples counted (the recursion runs through all)."""
        kept_blocks = np.unique(self.block[keep & self.use])
        return replace(self, use=self.use & keep, kin=self.kin[np.isin(self.kin[:, 0], kept_blocks)])

    @property
    def n_windows(self) -> int:
        """Samples counted (the units of the criterion)."""
        return int(self.use.sum())

    @property
    def t0_s(self) -> np.ndarray:
        return self.t_s

    @property
    def t1_s(self) -> np.ndarray:
        return self.t_s


def kinematic_offsets(t: np.ndarray, v: np.ndarray, a: np.ndarray, block: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A run's accelerometer offset per block from its kinematics: ``mean(a) - (v(t1) - v(t0))
    / (t1 - t0)`` between the block's boundaries (trapezoid mean of ``a``; the speed at each
    boundary from a linear fit over 0.5 s, shared by the two blocks it bounds, so the
    blocks' changes of speed add up to the run's), with standard errors from the
    acceleration noise over the block and the speed noise at its ends (third differences).

    Returns ``(block labels, estimates, standard errors)`` of the blocks of 10 samples or more.
    """
    step = max(float(np.median(np.diff(t))), 1e-9)
    near = min(max(int(round(0.5 / step)), 1), max(t.size // 2 - 1, 1))
    noise_v, noise_a = ((idf.robust_scale(np.diff(x, 3)) / math.sqrt(20.0)) if x.size > 8 else 0.0 for x in (v, a))
    labels = np.unique(block)
    edges = np.append(np.searchsorted(block, labels), t.size - 1)  # blocks are in time order within a run

    def speed_at(k: int) -> float:
        sl = slice(max(k - near, 0), min(k + near + 1, t.size))
        tt, vv = t[sl] - t[k], v[sl]
        return float(np.polyfit(tt, vv, 1)[1]) if tt.size >= 3 else float(v[k])

    vs = np.array([speed_at(int(k)) for k in edges])
    out_l, out_e, out_s = [], [], []
    for j, lab in enumerate(labels):
        k0, k1 = int(edges[j]), int(edges[j + 1])
        if k1 - k0 < 9:
            continue
        span = float(t[k1] - t[k0])
        seg_t, seg_a = t[k0:k1 + 1], a[k0:k1 + 1]
        mean_a = float(np.sum((seg_a[1:] + seg_a[:-1]) * np.diff(seg_t)) / 2.0 / span)
        se = math.hypot(noise_a / math.sqrt(k1 - k0 + 1), math.sqrt(2.0) * noise_v / math.sqrt(near + 1) / span)
        out_l.append(lab)
        out_e.append(mean_a - (vs[j + 1] - vs[j]) / span)
        out_s.append(max(se, 1e-4))
    return np.array(out_l, dtype=np.int64), np.array(out_e), np.array(out_s)


def step_changes(t: np.ndarray, q: np.ndarray, noisy: bool) -> np.ndarray:
    """(K, 5) the change of ``[h, v, a, v_p, a_p]`` over each step of a run, as the law's
    readings ramp within it (0 for ``a``, whose change is the lag's own, and at the run's
    last sample).

    Clean log: the next sample minus this one. Noisy log: a later sample's sensor noise
    must not enter: the controller had not read it, and it drives the follower's later
    acceleration, which the fit would then explain by it. So each change is taken from what
    is known at the step's start: ``h`` by ``(v_p - v) dt``, ``v`` by ``a dt``, ``v_p`` by
    ``a_p dt``, and ``a_p`` by its last change (the readings of this sample and the one before)."""
    rho = np.zeros((q.shape[0], RAMPED))
    dt = np.diff(t)
    if not noisy:
        rho[:-1] = np.diff(q[:, :RAMPED], axis=0)
    else:
        rho[:-1, 0] = (q[:-1, 3] - q[:-1, 1]) * dt
        rho[:-1, 1] = q[:-1, 2] * dt
        rho[:-1, 3] = q[:-1, 4] * dt
        back = np.zeros(q.shape[0])
        back[1:] = np.diff(q[:, 4])
        rho[:-1, 4] = back[:-1] * dt / np.append(dt[:1], dt[:-1])[: dt.size]
    rho[:, 2] = 0.0
    return rho


def _tables(layout: _Layout, x: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation of ``z = [u, a]`` per (mode, step length).

    Over a step the law reads its held measurement plus the step's change of the true
    signal: for its own ``a``, the lag's state, ``a_k^meas + a(t) - a_k`` (so the state
    enters the law's row, and the held input ``a_k^meas - a_k`` is folded into ``Phi``); for
    ``h, v, v_p, a_p`` a ramp by ``rho``; ``u_p`` and the constant are held.

    Returns ``Phi (M, D, 2, 2)`` (the held ``-a_k`` folded in), ``G (M, D, 2, 7)`` and
    ``Lam (M, D, 2, 5)`` with ``z_{k+1} = Phi z_k + G q_k + Lam rho_k``."""
    params = layout.unpack(x)
    M, D = len(layout.modes), dt_s.size
    Phi = np.empty((M, D, 2, 2))
    G = np.empty((M, D, 2, 7))
    Lam = np.empty((M, D, 2, RAMPED))
    n, mh, r = 2, 7, RAMPED
    for mi, m in enumerate(layout.modes):
        p = params[m]
        sig = p["engine_time_constant_s"]
        F = follower_matrices(idf.driving_mode(layout.structure, m, p), sig)
        A = np.array([[F.A[3, 3], F.A[3, 2]], [1.0 / sig, -1.0 / sig]])
        B = np.zeros((2, mh))
        B[0, :3] = F.A[3, :3]  # own h, v, a readings
        B[0, 3:5] = F.D[3, 1:3]  # the predecessor's v_p, a_p
        B[0, 5] = F.D[3, 3]  # the V2V payload u_p
        B[0, 6] = -F.H[3] * p["standstill_m"]
        for di, dt in enumerate(dt_s):
            big = np.zeros((n + mh + 2 * r, n + mh + 2 * r))
            big[:n, :n] = A * dt
            big[:n, n:n + mh] = B * dt
            big[:n, n + mh:n + mh + r] = B[:, :r] * dt
            big[n + mh:n + mh + r, n + mh + r:] = np.eye(r)
            E = expm(big)
            G[mi, di] = E[:n, n:n + mh]
            Phi[mi, di] = E[:n, :n]
            Phi[mi, di, :, 1] -= G[mi, di, :, 2]  # the held a reading is a_k^meas - a_k (+ a(t))
            Lam[mi, di] = E[:n, n + mh + r:]
            Lam[mi, di, :, 2] = 0.0  # the a reading's change is the state's own
    return Phi, G, Lam


def _recursion(Phi: np.ndarray, drive: np.ndarray, idx: np.ndarray, first: np.ndarray,
               z0: np.ndarray, measured: np.ndarray, gain: float) -> np.ndarray:
    """``z_{k+1} = Phi[idx_k] z_k + drive_k``, restarting at each run's first sample from
    ``z0``; after its prediction, the state ``a`` moves by ``gain`` times the measured
    error (``measured``: the acceleration less the offset). Returns (K,) the predictions."""
    K = drive.shape[0]
    out = np.empty(K)
    u, a = 0.0, 0.0
    r = 0
    for k in range(K):
        if first[k]:
            u, a = z0[r, 0], z0[r, 1]
            r += 1
        out[k] = a
        a += gain * (measured[k] - a)
        P = Phi[idx[k]]
        u, a = P[0, 0] * u + P[0, 1] * a + drive[k, 0], P[1, 0] * u + P[1, 1] * a + drive[k, 1]
    return out


_RECURSION: Any = None


def _compiled() -> Any:
    """The recursion, compiled (or loaded from numba's cache) on first use."""
    global _RECURSION
    if _RECURSION is None:
        import numba

        _RECURSION = numba.njit(cache=True, nogil=True)(_recursion)
    return _RECURSION


def predict(layout: _Layout, x: np.ndarray, data: LawData) -> np.ndarray:
    """(K,) the measured acceleration the law predicts: the lag's state plus the offset."""
    Phi, G, Lam = _tables(layout, x, data.dt_s)
    mi = np.searchsorted(np.array(layout.modes), data.mode)
    shared = layout.unpack(x)[layout.modes[0]]
    sigma, bias = shared["engine_time_constant_s"], shared["accel_bias_mps2"]
    drive = (np.einsum("kij,kj->ki", G[mi, data.dt_index], data.q)
             + np.einsum("kij,kj->ki", Lam[mi, data.dt_index], data.rho))
    flat = (mi * data.dt_s.size + data.dt_index).astype(np.int64)
    first = np.zeros(data.a.size, dtype=np.bool_)
    first[data.run0] = True
    a0 = data.start[:, 0] - bias
    z0 = np.column_stack([a0 + sigma * data.start[:, 1], a0])
    return _compiled()(Phi.reshape(-1, 2, 2), drive, flat, first, z0, data.a - bias, shared[GAIN]) + bias


def free_run_error(fit: LawFit, data: LawData, window_s: float = idf.WINDOW_S) -> np.ndarray:
    """(n,) measured minus predicted acceleration on the samples counted, m/s^2: the fitted
    law's answer through the engine lag with its noise model's gain set to 0 (never
    corrected by the accelerometer), restarted from the measured acceleration (and its
    local slope, a line over +-0.5 s) every ``window_s`` seconds, as the output-error fit's
    windows were. This is the law's own prediction error, which the fit's one-step residual
    hides when its gain is near 1; the judgement compares it (forensic.model_judgement)."""
    layout = _Layout(fit.structure, tuple(sorted(fit.params)))
    x = fit.x.copy()
    x[-1] = 0.0
    t = data.t_s
    k = data.a.size
    run_of = np.zeros(k, dtype=np.int64)
    run_of[data.run0[1:]] = 1
    run_of = np.cumsum(run_of)
    since = t - t[data.run0][run_of]
    window = np.floor(since / window_s).astype(np.int64)
    new = np.flatnonzero((np.diff(window, prepend=-1) != 0) | (np.diff(run_of, prepend=-1) != 0))
    old = {int(i): j for j, i in enumerate(data.run0)}
    steps = np.diff(t)[np.diff(run_of) == 0]
    shortest = float(steps[steps > 0].min()) if np.any(steps > 0) else 0.5
    reach = int(np.ceil(0.5 / shortest)) + 1  # samples within +-0.5 s of a restart lie this close
    start = np.empty((new.size, 2))
    for j, i in enumerate(new):
        if int(i) in old:
            start[j] = data.start[old[int(i)]]
            continue
        lo, hi = max(int(i) - reach, 0), min(int(i) + reach + 1, k)  # a run's samples are consecutive
        near = (np.abs(t[lo:hi] - t[i]) <= 0.5) & (run_of[lo:hi] == run_of[i])
        slope = np.polyfit(t[lo:hi][near] - t[i], data.a[lo:hi][near], 1)[0] if near.sum() >= 3 else 0.0
        start[j] = (data.a[i], slope)
    windows = replace(data, run0=new, start=start)
    return (data.a - predict(layout, x, windows))[data.use]


def _kin_residual(data: LawData, bias: float) -> np.ndarray:
    return (data.kin[:, 1] - bias) * data.kin[:, 2]


def _residual(layout: _Layout, data: LawData, x: np.ndarray, scale: float) -> np.ndarray:
    r = (predict(layout, x, data) - data.a)[data.use] / scale
    bias = float(x[layout.bias_index])
    return np.concatenate([r, _kin_residual(data, bias)])


@dataclass
class LawFit:
    """A fit of one structure (the fields :class:`forensic.identification.Fit` has)."""

    structure: str
    params: dict[int, dict[str, float]]
    se: dict[int, dict[str, float]]
    residual: np.ndarray  # (n,) acceleration errors on the samples counted, m/s^2
    scale: float
    k: int
    x: np.ndarray
    clusters: int = 0
    slow: dict[int, dict[str, float]] | None = None  # the slow-disturbance allowance per parameter

    def interval(self, mode: int, name: str) -> dict[str, Any]:
        """:meth:`forensic.identification.Fit.interval`, with the slow-disturbance
        allowance (:func:`fit_structure`) in quadrature too."""
        row = idf.Fit.interval(self, mode, name)  # type: ignore[arg-type]
        extra = self.slow[mode][name] if self.slow else 0.0
        if extra:
            v = row["estimate"]
            lo, hi = idf.BOUNDS[name]
            half = math.hypot(row["half_width"], extra)
            at = min(abs(v - lo), abs(v - hi)) <= 1e-6 * max(1.0, hi - lo)
            ok = not at and math.isfinite(half) and half <= max(idf.IDENTIFIED_REL * abs(v),
                                                                 idf.IDENTIFIED_RANGE * (hi - lo))
            row.update(ci95=[max(v - half, lo), min(v + half, hi)], half_width=half, identified=bool(ok))
        return row


def fit_structure(data: LawData, structure: str, scale: float, huber: float | None = None,
                  starts: int = 1, x0: np.ndarray | None = None) -> LawFit:
    """Fit one structure: the acceleration errors over ``scale`` (Huber loss at ``huber``)
    and the blocks' kinematic offsets; intervals from a sandwich clustered by block, with
    neighbouring blocks' scores correlated (Bartlett, :data:`BLOCK_LAGS`).

    Raises:
        ModelError: too few samples for the structure's parameters.
    """
    modes = tuple(int(m) for m in np.unique(data.mode[data.use]))
    layout = _Layout(structure, modes)
    k = len(layout.names)
    if data.n_windows < 10 * (k + 2) or not modes:
        raise ModelError(f"{data.n_windows} usable samples, too few to fit {k} parameters of {structure!r}")
    lo, hi = layout.bounds()
    kw = {"loss": "huber", "f_scale": huber} if huber else {}
    points = [layout.start(j) for j in range(min(starts, len(idf.STARTS)))]
    if x0 is not None and x0.size == k:
        points.append(np.clip(x0, lo, hi))
    if structure in ("cacc-u", "cacc-a") and starts > 1:
        points += _cacc_starts(data, layout, scale, huber)
    b = layout.bias_index
    bias0 = float(np.clip(np.average(data.kin[:, 1], weights=data.kin[:, 2] ** 2), lo[b], hi[b])) \
        if data.kin.size else 0.0

    def solve(point: np.ndarray, nfev: int) -> Any:
        point = point.copy()
        point[b] = bias0
        return least_squares(lambda x: _residual(layout, data, x, scale), point, bounds=(lo, hi),
                             x_scale="jac", max_nfev=nfev, **kw)

    if len(points) > SCREEN_KEEP:  # screen many starts briefly, polish the best
        screened = sorted((solve(p, SCREEN_NFEV) for p in points), key=lambda sol: sol.cost)
        points = [sol.x for sol in screened[:SCREEN_KEEP]]
    best = None
    for point in points:
        sol = solve(point, 200)
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    r = _residual(layout, data, best.x, scale)
    groups = np.concatenate([data.block[data.use], data.kin[:, 0].astype(np.int64)])
    cov = _covariance(best.jac, r, groups, huber)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    n = data.n_windows
    slow = _slow_allowance(best.jac, r, n, data.block[data.use], scale, huber)
    return LawFit(structure, layout.unpack(best.x), layout.unpack(se), r[:n] * scale, scale, k, best.x,
                  int(np.unique(groups).size), layout.unpack(slow))


def _slow_allowance(J: np.ndarray, r: np.ndarray, n: int, blocks: np.ndarray, scale: float,
                    huber: float | None) -> np.ndarray:
    """Each parameter's shift under a constant acceleration offset of the size of the
    blocks' mean residual spread (their standard deviation around zero), the fit's linear
    answer ``(J'J)^-1 J' c``. A slow disturbance (a road grade, a drag error) adds such an
    offset; its level over one log cannot be told from the standstill distance and, through
    the speed, part of the time headway: the clustered covariance cannot see a level
    that the fit absorbed."""
    acc = r[:n] * scale
    means = np.array([float(np.mean(acc[blocks == b])) for b in np.unique(blocks)])
    level = math.sqrt(float(np.mean(means**2))) if means.size else 0.0
    d = np.ones_like(r) if not huber else (np.abs(r) <= huber).astype(float)
    c = np.zeros_like(r)
    c[:n] = 1.0 / scale
    shift = np.linalg.pinv((J * d[:, None]).T @ J) @ ((J * d[:, None]).T @ c)
    return np.abs(shift) * level


def _cacc_starts(data: LawData, layout: _Layout, scale: float, huber: float | None) -> list[np.ndarray]:
    """More starts for a CACC structure, whose cost surface has far valleys (``kp`` to zero,
    ``s`` to its bound) that a fixed start may fall into: the ACC fit it nests, and the
    first start with other second-derivative gains and feed-forwards."""
    acc = fit_structure(data, "acc", scale, huber, starts=1)
    lo, hi = layout.bounds()
    first = layout.modes[0]
    out = [np.clip(np.array([0.0 if n in ("ff_u", "ff_a") else acc.params[first if m is None else m].get(n, 0.0)
                             for m, n in layout.names]), lo, hi)]
    for kdd, ff in ((1.0, 0.5), (2.0, 0.8)):
        values = {**idf.STARTS[0], "kdd": kdd, "ff_u": ff, "ff_a": ff, GAIN: GAIN_START}
        out.append(np.clip(np.array([values[n] for _, n in layout.names]), lo, hi))
    return out


def _covariance(J: np.ndarray, r: np.ndarray, groups: np.ndarray, huber: float | None) -> np.ndarray:
    """Sandwich covariance: scores summed per block, neighbouring blocks (``BLOCK_LAGS``
    labels apart) correlated with Bartlett weights, small-sample factor ``G/(G-1)``; each
    variance at least the heteroskedastic-robust one (every sample its own cluster)."""
    psi = r if not huber else np.clip(r, -huber, huber)
    labels, index = np.unique(groups, return_inverse=True)
    g = np.zeros((labels.size, J.shape[1]))
    np.add.at(g, index, J * psi[:, None])
    G = labels.size
    S = g.T @ g
    for lag in range(1, BLOCK_LAGS + 1):
        w = 1.0 - lag / (BLOCK_LAGS + 1)
        cross = g[lag:].T @ g[:-lag]
        S += w * (cross + cross.T)
    S *= G / max(G - 1, 1)
    d = np.ones_like(r) if not huber else (np.abs(r) <= huber).astype(float)
    bread = np.linalg.pinv((J * d[:, None]).T @ J)
    clustered = bread @ S @ bread
    each = J * psi[:, None]
    independent = bread @ (each.T @ each) @ bread  # every sample its own cluster (heteroskedastic-robust)
    # The clustered variance from a handful of blocks is itself noisy and can fall far below
    # the white noise's own; each parameter takes the larger of the two.
    out = clustered.copy()
    diag = np.maximum(np.diag(clustered), np.diag(independent))
    np.fill_diagonal(out, diag)
    return out


def channel_scale(data: LawData) -> float:
    """The acceleration errors' robust scale under a first fit of the most general structure."""
    first = fit_structure(data, general_structure(data), 1.0)
    return idf.robust_scale(first.residual)


def general_structure(data: LawData) -> str:
    k = len(np.unique(data.mode[data.use])) * len(idf.MODE_PARAMS["cacc-u"]) + len(idf.SHARED)
    return "cacc-u" if data.n_windows >= 10 * (k + 2) else "acc"


def reject_blocks(data: LawData, scale: float, huber: float) -> tuple[np.ndarray, dict[int, float]]:
    """Blocks whose normalised residual RMS under a robust fit of the most general structure
    is an outlier (robust z > :data:`REJECT_Z <forensic.identification.REJECT_Z>`, over twice
    the median): ``(keep mask over samples, {block: rms})`` of the rejected."""
    fit = fit_structure(data, general_structure(data), scale, huber)
    norm = fit.residual / scale
    blocks_used = data.block[data.use]
    blocks = np.unique(blocks_used)
    rms = np.array([math.sqrt(float(np.mean(norm[blocks_used == b] ** 2))) for b in blocks])
    med = float(np.median(rms))
    mad = max(1.4826 * float(np.median(np.abs(rms - med))), 1e-9)
    bad = ((rms - med) / mad > idf.REJECT_Z) & (rms > 2 * med)
    rejected = {int(b): float(x) for b, x, out in zip(blocks, rms, bad, strict=True) if out}
    return ~np.isin(data.block, list(rejected)), rejected


def correlation_time(r: np.ndarray, max_lag: int = 50) -> float:
    """Integrated correlation time of a residual series, in samples: ``1 + 2 sum rho_j``
    over the lags before the autocorrelation first falls below zero (at most ``max_lag``),
    at least 1. ``n / it`` independent samples carry the information of ``n`` correlated ones."""
    x = r - r.mean() if r.size else r
    den = float(np.sum(x**2))
    if x.size < 3 or den <= 0:
        return 1.0
    total = 1.0
    for j in range(1, min(max_lag, x.size - 1) + 1):
        rho = float(np.sum(x[j:] * x[:-j])) / den
        if rho <= 0:
            break
        total += 2.0 * rho
    return total


def heldout_bic(data: LawData, structure: str, scale: float, huber: float,
                x0: np.ndarray | None = None, corr_samples: float = 1.0) -> dict[str, float]:
    """BIC on held-out blocks (two-fold, even and odd blocks): ``N log(RSS/n) + k log N``
    over the ``n`` held-out normalised acceleration errors, ``N = n / corr_samples`` (the
    errors' correlation time, :func:`correlation_time`, common to every structure: on a
    clean log the errors are the slow process noise, and counting each sample as
    independent lets extra parameters fit it)."""
    order = np.unique(data.block[data.use])
    even = np.isin(data.block, order[::2])
    rss, n_res, k = 0.0, 0, 0
    layout_modes = tuple(int(m) for m in np.unique(data.mode[data.use]))
    for train in (even, ~even):
        part = data.subset(train)
        held = data.subset(~train)
        if not part.n_windows or not held.n_windows:
            continue
        same = tuple(int(m) for m in np.unique(part.mode[part.use])) == layout_modes
        fit = fit_structure(part, structure, scale, huber, x0=x0 if same else None)
        held = held.subset(np.isin(held.mode, list(fit.params)))
        if not held.n_windows:
            continue
        layout = _Layout(structure, tuple(fit.params))
        r = (predict(layout, fit.x, held) - held.a)[held.use] / scale
        rss += float(np.sum(r**2))
        n_res += r.size
        k = fit.k
    if n_res == 0:
        raise ModelError("no held-out samples: the log has a single block")
    N = max(n_res / max(corr_samples, 1.0), 1.0)
    return {"bic": N * math.log(rss / n_res) + k * math.log(N), "rms": math.sqrt(rss / n_res),
            "windows": n_res, "k": k, "independent_samples": N}


def insample_bic(data: LawData, fit: LawFit) -> dict[str, float]:
    r = fit.residual / fit.scale
    rss = float(np.sum(r**2))
    n = r.size
    return {"bic": n * math.log(max(rss, 1e-300) / n) + fit.k * math.log(n), "rms": math.sqrt(rss / n),
            "windows": n, "k": fit.k, "in_sample": True}


def ljung_box(r: np.ndarray, lags: int = 10) -> dict[str, float]:
    """Ljung-Box Q of the acceleration errors (pooled over the runs)."""
    from scipy.stats import chi2

    x = r - r.mean() if r.size else r
    den = float(np.sum(x**2)) or 1e-300
    n = x.size
    if n <= lags + 1:
        return {"q": float("nan"), "lags": lags, "p_value": float("nan")}
    q = sum((float(np.sum(x[j:] * x[:-j])) / den) ** 2 / (n - j) for j in range(1, lags + 1)) * n * (n + 2)
    return {"q": q, "lags": lags, "p_value": float(chi2.sf(q, lags))}
