"""The observer bank's exact discretisation, per (follower model, mode, gain kind, step).

:class:`_Discretizer` caches the matrix exponential of each observer's augmented system for
every step length that occurs (first-order hold on measured kinematics, zero-order hold on
controls); :func:`_step_tables` tabulates the configurations of a batch for the compiled
kernel and the reference path (:mod:`forensic.observer` re-exports both).
"""

from __future__ import annotations

import numpy as np

from forensic.bank_types import BankConfig
from forensic.model import matrices_for
from forensic.trace_values import NS_PER_S, s_to_ns

#: Discretisations shared by every bank of the process, keyed by the continuous matrices
#: and the step length (exact float): the first-seen step of each configuration decides.
_SHARED_STEPS: dict[tuple[bytes, bytes, bytes, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


class _Discretizer:
    """Cached exact discretisation of one observer per (follower model, mode, gain kind,
    step length).

    Followers are grouped by their model (:meth:`PlatoonModel.for_follower`): group 0 is the
    platoon's own law, one group per distinct law of :attr:`PlatoonModel.followers`.
    """

    def __init__(self, config: BankConfig) -> None:
        self.config = config
        self.C = np.asarray(config.C, dtype=float)
        self.q = self.C.shape[0]
        self._cache: dict[tuple[int, int, str, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        model = config.model
        self.models = [model.for_follower(0)]
        self._group: dict[int, int] = {}
        for i in sorted(model.followers):
            fm = model.for_follower(i)
            if fm not in self.models:
                self.models.append(fm)
            self._group[i] = self.models.index(fm)

    def groups(self, n: int) -> np.ndarray:
        """(n,) the model group of each follower column ``j`` (follower ``j + 1``)."""
        return np.array([self._group.get(j + 1, 0) for j in range(n)], dtype=np.int64)

    def sigmas(self, n: int) -> float | np.ndarray:
        """The engine lag of every vehicle (leader first, (n+1,)), or one float when all
        followers share it."""
        lags = [self.models[g].engine_time_constant_s for g in self.groups(n)]
        base = self.config.model.engine_time_constant_s
        if all(x == base for x in lags):
            return base
        return np.array([base, *lags])

    def continuous(self, mode: int, kind: str, group: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A_obs, B_foh, B_zoh)``: (4,4), (4, 2+q) for [v_p, a_p, y], (4, 2) for [u_p, 1]."""
        cfg = self.config
        model = self.models[group]
        M = matrices_for(model, mode)
        gains = cfg.detector_gains if kind == "detector" else cfg.isolator_gains
        Lg = np.asarray(gains[mode], dtype=float)
        A_obs = M.A - Lg @ self.C
        B_foh = np.column_stack([M.D[:, 1], M.D[:, 2], Lg])
        B_zoh = np.column_stack([M.D[:, 3], -M.H * model.standstill_m])
        return A_obs, B_foh, B_zoh

    def get(self, mode: int, kind: str, dt_s: float, group: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Phi, G_now, G_next)`` with ``x+ = Phi x + G_now w_k + G_next w_{k+1}``.

        ``w = [v_p, a_p, y..., u_p, 1]``; FOH columns use both samples, ZOH only ``w_k``.
        Shapes (4, 4), (4, m), (4, m) with m = 4 + q.
        """
        key = (int(group), int(mode), kind, s_to_ns(dt_s))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        A, Bf, Bz = self.continuous(mode, kind, group)
        # Across banks of one process (chunks of a campaign, logs of an audit), the same
        # matrices and the same step (bit for bit) give the same result: computed once.
        shared_key = (A.tobytes(), Bf.tobytes(), Bz.tobytes(), float(dt_s))
        hit = _SHARED_STEPS.get(shared_key)
        if hit is not None:
            self._cache[key] = hit
            return hit
        nf, nz = Bf.shape[1], Bz.shape[1]
        size = 4 + 2 * nf + nz
        big = np.zeros((size, size))
        big[:4, :4] = A * dt_s
        big[:4, 4:4 + nf] = Bf * dt_s
        big[:4, 4 + nf:4 + 2 * nf] = 0.0
        big[4:4 + nf, 4 + nf:4 + 2 * nf] = np.eye(nf)  # ramp: w(t) = w_k + (t/dt)(w_{k+1} - w_k)
        big[:4, 4 + 2 * nf:] = Bz * dt_s
        from scipy.linalg import expm  # imported at first use (a replay: on a thread, forensic.kernel_warmup)

        E = expm(big)
        Phi = E[:4, :4]
        G1 = E[:4, 4:4 + nf]  # integral of e^{A s} B over the step (constant part)
        G2 = E[:4, 4 + nf:4 + 2 * nf]  # ramp part
        Gz = E[:4, 4 + 2 * nf:]
        # Reorder to w = [v_p, a_p, y..., u_p, 1]: FOH block then ZOH block.
        G_now = np.concatenate([G1 - G2, Gz], axis=1)
        G_next = np.concatenate([G2, np.zeros_like(Gz)], axis=1)
        hit = (Phi, G_now, G_next)
        self._cache[key] = hit
        if len(_SHARED_STEPS) > 4096:
            _SHARED_STEPS.clear()
        _SHARED_STEPS[shared_key] = hit
        return hit


def _step_tables(disc: _Discretizer, config: BankConfig, t_s: np.ndarray, modes: np.ndarray, n: int):
    """Discretisations of the (follower model, mode, step length) configurations that occur.

    Args:
        t_s: (K,) sample times, s.
        modes: (B, K) mode index of each run and sample.
        n: number of followers.

    Returns:
        ``(cfg (B, K, n) int64, (Pd, G0d, G1d, Pi, G0i, G1i))``: ``cfg[b, k, j]`` is the
        table row of step ``k -> k+1`` of follower ``j`` (the last column repeats its
        neighbour); tables (T, 4, 4) and (T, 4, m). With one follower model, ``cfg`` is a
        read-only broadcast view of one (B, K) table (no copy per follower).
    """
    B, K = modes.shape
    mode_list = np.array(sorted(config.model.modes))
    M = mode_list.size
    dt_ns = np.round(np.diff(t_s) * NS_PER_S).astype(np.int64)
    uniq, dt_index = np.unique(dt_ns, return_inverse=True)
    D = max(uniq.size, 1)
    group = disc.groups(n)
    G = int(group.max()) + 1 if n else 1
    mode_combo = np.searchsorted(mode_list, modes[:, :-1]) * D + dt_index.reshape(1, -1)  # (B, K-1)
    used = np.zeros(G * M * D, dtype=bool)
    for g in np.unique(group) if n else np.array([0]):
        used[g * M * D + np.unique(mode_combo)] = True
    row = np.cumsum(used) - 1
    if G == 1:  # one follower model: one (B, K) table, broadcast over the followers
        flat = np.zeros((B, K), dtype=np.int64)
        flat[:, :-1] = row[mode_combo]
        if K > 1:
            flat[:, -1] = flat[:, -2]
        cfg = np.broadcast_to(flat[:, :, None], (B, K, n))
    else:
        cfg = np.zeros((B, K, n), dtype=np.int64)
        cfg[:, :-1, :] = row[group[None, None, :] * (M * D) + mode_combo[:, :, None]]
        if K > 1:
            cfg[:, -1] = cfg[:, -2]
    configs = [(c // (M * D), int(mode_list[(c // D) % M]), uniq[c % D] / NS_PER_S) for c in np.flatnonzero(used)]
    mats = {kind: [disc.get(m, kind, dt, int(g)) for g, m, dt in configs] for kind in ("detector", "isolator")}
    if not mats["detector"]:  # a single sample: no step, one unused configuration
        mats = {kind: [disc.get(int(mode_list[0]), kind, 0.1)] for kind in ("detector", "isolator")}
    tables = tuple(np.ascontiguousarray(np.array([x[i] for x in mats[kind]]))
                   for kind in ("detector", "isolator") for i in range(3))
    return cfg, tables
