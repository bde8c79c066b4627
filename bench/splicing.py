"""Attacks spliced into a logged drive through the followers' identified laws (used by
bench/real_drives.py and bench/real_drives_sensitivity.py; docs/identification.md, section 3).

From the onset, the attacked follower and every follower behind it are re-simulated through
their identified laws (exact discretisation, first-order hold on the predecessor's speed and
acceleration, zero-order hold on the V2V control), from the log's state there, driven by the
logged follower ahead of them. The attacks (``kind``, with ``magnitude``):

- ``v2i``: the follower runs its urban law (mode 2) while the infrastructure says highway.
- ``v2v``: it receives ``u_p + magnitude`` (a V2V FDI, m/s^2; the message logged is the
  forged one). Only a law that reads ``u_p`` (``ff_u != 0``) responds.
- ``replay``: it receives the control its predecessor sent ``magnitude`` seconds earlier
  (a V2V replay attack; logged as received).
- ``bias``: its law's right-hand side gains ``magnitude`` m/s^2, the control deviation the
  noise-aware detector measures (``rho`` shifts by exactly that): what an FDI of
  ``magnitude / ff_u`` on ``u_p`` does to a CACC law, applied to any law; the V2V message is
  left honest.
"""

from __future__ import annotations

import json

import numpy as np
import polars as pl
from scipy.linalg import expm

from forensic.model import PlatoonModel, follower_matrices
from forensic.observer import recovered_control
from forensic.replay import trace_to_inputs
from forensic.trace import Trace

KINDS = ("v2i", "v2v", "replay", "bias")


def _law_step(fm: PlatoonModel, mode: int, dt: float) -> tuple[np.ndarray, ...]:
    """``(P, G0, G1, Gz)``: state transition, the predecessor's ``[v, a]`` at both ends of the
    step (first-order hold), and ``[u_p, 1, bias]`` held over it."""
    law = fm.mode(mode)
    F = follower_matrices(law, fm.engine_time_constant_s)
    big = np.zeros((11, 11))
    big[:4, :4] = F.A * dt
    big[:4, 4:6] = F.D[:, 1:3] * dt
    big[4:6, 6:8] = np.eye(2)
    big[:4, 8] = F.D[:, 3] * dt
    big[:4, 9] = -F.H * fm.standstill_m * dt
    big[3, 10] = dt / law.law_tau_s  # a bias on the law's right-hand side: tau du/dt = ... + b
    E = expm(big)
    return E[:4, :4], E[:4, 4:6] - E[:4, 6:8], E[:4, 6:8], E[:4, 8:11]


def _resimulate(model: PlatoonModel, j: int, k_a: int, t: np.ndarray, log: tuple[np.ndarray, ...],
                kind: str | None, magnitude: float = 1.0) -> tuple[np.ndarray, ...]:
    """Followers ``j..n`` re-simulated from sample ``k_a`` through their identified laws,
    from the log's state there, driven by the log's follower ``j - 1``; follower ``j``
    attacked by ``kind`` (None: nominal). Returns ``(h, v, a, u_rx)`` (copies of the log's
    before ``k_a`` and for the followers ahead of ``j``)."""
    h, v, a, u, u_rx = (np.copy(x) for x in log)
    K, n = t.size, h.shape[1] - 1
    lag = int(round(magnitude / float(np.median(np.diff(t))))) if kind == "replay" else 0
    for i in range(j, n + 1):
        fm = model.for_follower(i)
        mode = 2 if (kind == "v2i" and i == j) else 1
        state = np.array([h[k_a, i], v[k_a, i], a[k_a, i], u[k_a, i]])
        for k in range(k_a, K - 1):
            P, G0, G1, Gz = _law_step(fm, mode, float(t[k + 1] - t[k]))
            up = u_rx[k, i] if np.isfinite(u_rx[k, i]) else u[k, i - 1]
            if kind == "v2v" and i == j:
                up = u[k, i - 1] + magnitude
                u_rx[k, i] = up
            elif kind == "replay" and i == j:
                up = u[max(k - lag, 0), i - 1]
                u_rx[k, i] = up
            bias = magnitude if (kind == "bias" and i == j) else 0.0
            w0 = np.array([v[k, i - 1], a[k, i - 1]])
            w1 = np.array([v[k + 1, i - 1], a[k + 1, i - 1]])
            state = P @ state + G0 @ w0 + G1 @ w1 + Gz @ np.array([up, 1.0, bias])
            h[k + 1, i], v[k + 1, i], a[k + 1, i], u[k + 1, i] = state
    return h, v, a, u_rx


def splice(trace: Trace, model: PlatoonModel, j: int, t_a: float, kind: str, how: str = "effect",
           magnitude: float = 1.0) -> Trace:
    """An attack on follower ``j`` from ``t_a`` (s from the log's start; ``kind`` and
    ``magnitude`` as in the module's docstring), through the identified laws of followers
    ``j..n``, spliced into the log.

    ``how``: ``replace`` writes the re-simulated followers over the log (after the onset
    they are then as smooth as the model: no driver noise, no model error); ``effect`` adds
    the attack's effect (re-simulated attacked minus re-simulated nominal, from the same
    state and inputs) to the logged followers, which keep their own deviations from the law
    and their sensor errors."""
    x = trace_to_inputs(trace, 1.0, 1)[1]
    t = x.t_s
    K, n = t.size, x.gap_m.shape[2] - 1
    k_a = int(np.searchsorted(t, t_a))
    h, v, a = (np.copy(arr[0]) for arr in (x.gap_m, x.speed_mps, x.accel_mps2))
    u_rx = np.copy(x.u_rx_mps2[0])
    u = np.zeros((K, n + 1))
    u[:, 0] = a[:, 0]
    for i in range(1, n + 1):
        u[:, i] = recovered_control(a[:, i], t, model.for_follower(i).engine_time_constant_s)
    log = (h, v, a, u, u_rx)
    att = _resimulate(model, j, k_a, t, log, kind, magnitude)
    if how == "replace":
        h, v, a, u_rx = att
    else:
        nom = _resimulate(model, j, k_a, t, log, None)
        h, v, a = (lg + at - nm for lg, at, nm in zip(log[:3], att[:3], nom[:3], strict=True))
        u_rx = att[3]
    # Each sample at its nearest point of the replay's grid (jittered stamps: a regular grid);
    # samples before the onset, and the followers ahead of the attacked one, as logged.
    grid = float(trace.frame["t_ns"].min()) + t * 1e9

    def filled(x: np.ndarray) -> np.ndarray:
        """A grid series with the points the log left empty filled between their neighbours."""
        out, gone = np.copy(x), ~np.isfinite(x)
        out[gone] = np.interp(t[gone], t[~gone], x[~gone])
        return out

    rows = []
    for i in range(n + 1):
        part = trace.frame.filter(pl.col("vehicle") == i).sort("t_ns")
        if i < j:
            rows.append(part)
            continue
        stamps = part["t_ns"].to_numpy().astype(float)
        idx = np.clip(np.searchsorted(grid, stamps), 1, K - 1)
        idx -= (stamps - grid[idx - 1]) < (grid[idx] - stamps)
        late = idx >= k_a
        vi = filled(v[:, i])
        d = np.concatenate([[0.0], np.cumsum(0.5 * (vi[1:] + vi[:-1]) * np.diff(t))])
        pos = part["pos_m"].to_numpy().copy()
        known = np.isfinite(pos) & ~late
        pos[late] = pos[known][-1] + (d[idx[late]] - d[idx[known][-1]])  # on from the last logged position
        cols = {"pos_m": pos, "speed_mps": vi, "accel_mps2": filled(a[:, i]), "gap_m": filled(h[:, i])}
        new = {k: np.where(late, c[idx], part[k].to_numpy()) if k != "pos_m" else c for k, c in cols.items()}
        new["v2v_u_rx_mps2"] = np.where(late, u_rx[idx, i], part["v2v_u_rx_mps2"].to_numpy().astype(float))
        rows.append(part.with_columns([pl.Series(k, c, nan_to_null=True) for k, c in new.items()]))
    meta = json.loads(json.dumps(trace.meta))
    meta["platoon"]["model"] = None
    return Trace(pl.concat(rows).sort(["vehicle", "t_ns"]), meta)
