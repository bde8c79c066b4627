"""One run's realisation of its :class:`forensic.impairments.Impairments` and the algebra of
the measurement errors (what the single-run and the batched simulator share).

:func:`draw_impairments` draws from the run's seed: each component has its own random stream
(``SeedSequence([seed, STREAM, component])``), so switching one on or off does not change the
others' draws. :func:`control_error_matrix` and :func:`control_errors` put the measurement
errors into the platoon's dynamics (the controller acts on measured values);
:func:`jittered_stamps` and :func:`jitter_shift` are the stamp jitter's two sides (the
recorded stamps, and what a common grid reads from them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

from forensic.impairments import Impairments
from forensic.trace_values import NS_PER_S

#: Entropy word separating the impairment streams from the uncertainty's.
STREAM = 0x1A9E
#: Measurement channels in the order of the error arrays' last axis.
CHANNELS = ("gap", "speed", "accel", "pos")
_COMPONENT = {"noise_gap": 1, "noise_speed": 2, "noise_accel": 3, "noise_pos": 4,
              "disturbance": 5, "loss": 6, "jitter_state": 7, "jitter_v2v": 8, "jitter_v2i": 9}


@dataclass
class ImpairmentDraws:
    """One run's realisation on the grid ``t_k = k dt``, k = 0..K-1, n followers.

    Attributes:
        meas_err: (K, n+1, 4) measurement error (noise + bias) of gap, speed, accel, pos
            per vehicle (column 0 the leader; its gap error unused).
        disturbance: (K, n) acceleration disturbance of each follower, m/s^2.
        v2v_sent: (K, n) index of the V2V message (the sender's sample) that arrives in
            sample k at follower i (column i-1), -1: none (lost, or not arrived yet).
        v2v_held: (K, n) index of the last message received at or before sample k, -1: none.
        v2v_lag: samples between sending and the first sample that can use a message.
        v2i_lag: the same for mode commands.
        jitter_state_ns, jitter_v2v_ns, jitter_v2i_ns: (K, n+1), (K, n), (K, n) stamp errors, ns.
    """

    meas_err: np.ndarray
    disturbance: np.ndarray
    v2v_sent: np.ndarray
    v2v_held: np.ndarray
    v2v_lag: int
    v2i_lag: int
    jitter_state_ns: np.ndarray
    jitter_v2v_ns: np.ndarray
    jitter_v2i_ns: np.ndarray


def _rng(seed: int, component: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), STREAM, _COMPONENT[component]]))


def lag_steps(latency_s: float, dt_s: float) -> int:
    """Samples from sending at ``t_j`` to the first sample ``t_k >= t_j + latency``."""
    return int(math.ceil(latency_s / dt_s - 1e-9)) if latency_s > 0 else 0


def gauss_markov(rng: np.random.Generator, std: float, tau_s: float, dt_s: float, shape: tuple[int, int]) -> np.ndarray:
    """First-order Gauss-Markov process, exact discretisation, started stationary.

    ``d_{k+1} = phi d_k + std sqrt(1 - phi^2) eta_k``, ``phi = exp(-dt / tau)``.

    Args:
        shape: (K, m) samples by independent processes.

    Returns:
        (K, m) array with stationary std ``std``.
    """
    K, m = shape
    phi = math.exp(-dt_s / tau_s)
    eta = rng.standard_normal((K, m))
    eta[1:] *= std * math.sqrt(1.0 - phi * phi)
    eta[0] *= std
    # d_k = phi d_{k-1} + eta_k as a linear filter, vectorised over processes.
    return lfilter([1.0], [1.0, -phi], eta, axis=0)


def loss_mask(rng: np.random.Generator, rate: float, model: str, burst_s: float, dt_s: float,
              shape: tuple[int, int]) -> np.ndarray:
    """Lost messages, (K, m) bool.

    ``iid``: each message is lost with probability ``rate``. ``gilbert-elliott``: a two-state
    Markov chain per link, every message lost in the bad state and none in the good one;
    bad sojourns are geometric with mean ``max(burst_s / dt, 1)`` messages and the good ones
    are set so that the stationary lost fraction is ``rate``; the chain starts stationary.
    """
    K, m = shape
    if rate <= 0:
        return np.zeros(shape, dtype=bool)
    if model == "iid":
        return rng.random(shape) < rate
    mean_bad = max(burst_s / dt_s, 1.0)
    p_bg = 1.0 / mean_bad
    p_gb = min(rate / (1.0 - rate) * p_bg, 1.0)
    out = np.zeros(shape, dtype=bool)
    for col in range(m):
        bad = bool(rng.random() < rate)
        k = 0
        while k < K:
            # Enough sojourns for the rest of the run in one draw, then more if needed.
            n_pairs = max(8, int(2 * (K - k) * p_gb * p_bg / (p_gb + p_bg)) + 8)
            g = rng.geometric(p_gb, n_pairs)
            b = rng.geometric(p_bg, n_pairs)
            seq = np.empty(2 * n_pairs, dtype=np.int64)
            if bad:
                seq[0::2], seq[1::2] = b, g
            else:
                seq[0::2], seq[1::2] = g, b
            ends = k + np.cumsum(seq)
            starts = ends - seq
            flags = np.zeros(2 * n_pairs, dtype=bool)
            flags[(0 if bad else 1)::2] = True
            for s, e in zip(starts[flags], ends[flags], strict=True):
                if s >= K:
                    break
                out[s:min(e, K), col] = True
            k = int(ends[-1])
    return out


def draw_impairments(imp: Impairments, seed: int, steps: int, n: int, dt_s: float) -> ImpairmentDraws:
    """Draw one run's impairments (module docstring; deterministic per seed).

    Args:
        imp: the impairments.
        seed: the run's seed.
        steps: K samples.
        n: followers.
        dt_s: sample step, s.
    """
    K = steps
    err = np.zeros((K, n + 1, 4))
    for c, ch in enumerate(CHANNELS):
        std = getattr(imp, f"noise_{ch}_{_UNIT[ch]}")
        if std > 0:
            err[:, :, c] = std * _rng(seed, f"noise_{ch}").standard_normal((K, n + 1))
        bias = getattr(imp, f"bias_{ch}_{_UNIT[ch]}")
        if bias != 0:
            err[:, :, c] += bias
    err[:, 0, 0] = 0.0  # the leader has no gap
    dist = np.zeros((K, n))
    if imp.disturbance_mps2 > 0:
        dist = gauss_markov(_rng(seed, "disturbance"), imp.disturbance_mps2, imp.disturbance_tau_s, dt_s, (K, n))
    lost = loss_mask(_rng(seed, "loss"), imp.v2v_loss, imp.v2v_loss_model, imp.v2v_burst_s, dt_s, (K, n))
    lag = lag_steps(imp.v2v_latency_s, dt_s)
    j = np.arange(K)[:, None] - lag  # message arriving in sample k
    sent = np.where(j >= 0, np.broadcast_to(j, (K, n)), -1)
    ok = sent >= 0
    ok[ok] = ~lost[sent[ok], np.nonzero(ok)[1]]
    sent = np.where(ok, sent, -1)
    held = np.maximum.accumulate(sent, axis=0)
    jit = []
    for name, shape in (("jitter_state", (K, n + 1)), ("jitter_v2v", (K, n)), ("jitter_v2i", (K, n))):
        if imp.jitter_s > 0:
            jit.append(np.round(_rng(seed, name).uniform(-imp.jitter_s, imp.jitter_s, shape) * NS_PER_S).astype(np.int64))
        else:
            jit.append(np.zeros(shape, dtype=np.int64))
    return ImpairmentDraws(err, dist, sent, held, lag, lag_steps(imp.v2i_latency_s, dt_s), *jit)


_UNIT = {"gap": "m", "speed": "mps", "accel": "mps2", "pos": "m"}


def jittered_stamps(t_ns: np.ndarray, jitter_ns: np.ndarray) -> np.ndarray:
    """Recorded stamps of K samples: ``t_k + jitter``, never before ``t_0`` and strictly
    increasing per column (a recorder's clock does not go backwards: a stamp that would
    fall at or before the previous one is 1 ns after it).

    Args:
        t_ns: (K,) nominal sample times, ns.
        jitter_ns: (K, m) stamp errors, ns.

    Returns:
        (K, m) int64 stamps within ``[t_k - jitter, t_k + jitter]``.
    """
    k = np.arange(t_ns.size, dtype=np.int64)[:, None]
    raw = np.maximum(t_ns[:, None] + jitter_ns, t_ns[0])
    return k + np.maximum.accumulate(raw - k, axis=0)


def control_error_matrix(model: Any, modes: tuple[int, ...]) -> np.ndarray:
    """How measurement errors enter the platoon's dynamics (only the CACC law's row).

    The error vector is ``m = [e_v0, e_a0, e_h1, e_v1, e_a1, ..., e_hn, e_vn, e_an]``
    (2 + 3n): follower i's law sees its own ``(h, v, a)`` with their errors (row 3 of
    ``A_alpha``) and its predecessor's ``(v, a)`` with theirs (row 3 of ``D``).

    Args:
        model: the :class:`forensic.model.PlatoonModel`.
        modes: (n,) the mode each follower runs.

    Returns:
        E of shape (2+4n, 2+3n), to be used as ``dX/dt = A X + B w + E m``.
    """
    from forensic.model import matrices_for

    n = len(modes)
    E = np.zeros((2 + 4 * n, 2 + 3 * n))
    for i in range(1, n + 1):
        o = 2 + 4 * (i - 1)
        M = matrices_for(model, modes[i - 1], i)
        own = 2 + 3 * (i - 1)
        E[o + 3, own:own + 3] = M.A[3, :3]
        prev = (0, 1) if i == 1 else (2 + 3 * (i - 2) + 1, 2 + 3 * (i - 2) + 2)
        E[o + 3, prev[0]] += M.D[3, 1]
        E[o + 3, prev[1]] += M.D[3, 2]
    return E


def control_errors(meas_err: np.ndarray) -> np.ndarray:
    """(..., K, n+1, 4) measurement errors -> (..., K, 2+3n) error vectors ``m`` of
    :func:`control_error_matrix`."""
    lead = meas_err[..., 0, 1:3]
    fol = meas_err[..., 1:, :3]
    return np.concatenate([lead, fol.reshape(*fol.shape[:-2], -1)], axis=-1)


def jitter_shift(x: np.ndarray, delta_s: np.ndarray, dt_s: float) -> np.ndarray:
    """What a common-grid resampling of jittered stamps reads at ``t_k``, to first order.

    A value measured at ``t_k`` but stamped ``t_k + delta`` reads, at ``t_k``, about
    ``x_k - delta dx/dt`` (central difference; one-sided at the ends).

    Args:
        x: (..., K, m) series along axis -2.
        delta_s: stamp errors, broadcastable to ``x``, s.
    """
    slope = np.gradient(x, dt_s, axis=-2)
    return x - delta_s * slope
