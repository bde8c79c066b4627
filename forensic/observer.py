"""The bank of switched-mode V2X detectors and V2I isolators (paper eqs. chihat, chihat2).

One detector and one isolator per follower, all switched by the infrastructure's mode.
Each observer is a 4-state system ``hat zeta = [h, v, a, u]`` of follower ``i``::

    d/dt hat zeta = (A_a - L_a C) hat zeta + D_a[:, 1] v_p + D_a[:, 2] a_p + D_a[:, 3] u_p
                    - H_a s + L_a y,        y = C [h, v, a, u]_measured

where ``(v_p, a_p, u_p)`` is what the variant feeds for the predecessor (see
:data:`VARIANTS`). The bank advances every follower of every run of a batch at once: the
inputs are arrays of shape (B runs, K samples, n+1 vehicles); the hot path is one
(B*n, 4) x (4, 4) product per sample. Discretisation is exact for the hold assumed on each
input: first-order hold (linear between samples) for measured kinematics, zero-order hold
for the V2V control (a controller holds the last message) and the estimates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import expm

from forensic import paper
from forensic.errors import ConfigError, ModelError
from forensic.model import PlatoonModel, matrices_for

#: The variants of the scheme (docs/observer-bank.md has the measurements behind the default).
VARIANTS: dict[str, str] = {
    "paper": "as printed: detector i is driven by detector i-1's estimate (leader measured); "
    "r_c = max(0, r^2 - ||e_{i-1}||^2) with the measured part of e_{i-1} (h, v, a); "
    "isolator i by isolator i-1's estimate (or detector i-1's while inactive) and the received u",
    "paper-truth": "as 'paper' but ||e_{i-1}||^2 includes the true control error (simulated traces only)",
    "measured-inputs": "detector driven by the predecessor's measured v, a and its estimated u "
    "(PAPER_NOTES item 6, 'a first idea'); r_c = r^2",
    "recovered-control": "detector driven by the predecessor's measured v, a and the control it "
    "really applied, recovered from its measured acceleration through the engine lag "
    "(u = a + Sigma da/dt); isolator by the same kinematics and the received u; r_c = r^2",
}
DEFAULT_VARIANT = "recovered-control"

# Input columns of an observer: v_p, a_p (first-order hold), u_p (zero-order hold), y
# (first-order hold, q columns), standstill constant.
_IN_VP, _IN_AP, _IN_UP = 0, 1, 2


@dataclass(frozen=True)
class BankConfig:
    """Configuration of the observer bank.

    Attributes:
        variant: one of :data:`VARIANTS`.
        C: (q, 4) output matrix; the last column (u) must be zero (u is not measured).
        detector_gains: mode index -> L (4, q).
        isolator_gains: mode index -> M (4, q).
        J_DS: V2X detection threshold on ``r_c`` (m^2).
        J_IS: V2I isolation threshold on ``|psi|`` (m).
        model: the platoon model (mode table, Sigma, standstill distance).
        gap_s: a step between samples longer than this is a data gap (re-initialise).
    """

    variant: str = DEFAULT_VARIANT
    C: np.ndarray = field(default_factory=lambda: paper.DEFAULT_C.copy())
    detector_gains: dict[int, np.ndarray] = field(default_factory=lambda: dict(paper.PAPER_GAINS))
    isolator_gains: dict[int, np.ndarray] = field(default_factory=lambda: dict(paper.PAPER_GAINS))
    J_DS: float = paper.J_DS
    J_IS: float = paper.J_IS
    model: PlatoonModel = field(default_factory=PlatoonModel)
    gap_s: float = 1.0

    def validate(self) -> None:
        """Check shapes, thresholds and stability of every observer in every mode.

        Raises:
            ConfigError: unknown variant, bad shapes or thresholds, a mode without gains.
            ModelError: ``A_a - L_a C`` (or ``- M_a C``) not Hurwitz in some mode.
        """
        if self.variant not in VARIANTS:
            raise ConfigError(f"unknown variant {self.variant!r}; known: {', '.join(VARIANTS)}")
        C = np.asarray(self.C, dtype=float)
        if C.ndim != 2 or C.shape[1] != 4 or not 1 <= C.shape[0] <= 3:
            raise ConfigError(f"C must be q x 4 with 1 <= q <= 3, got shape {C.shape}")
        if np.any(C[:, 3] != 0):
            raise ConfigError("C: the last column (the control u) must be zero: u is not measured")
        if not self.J_DS > 0 or not self.J_IS > 0:
            raise ConfigError(f"thresholds must be > 0, got J_DS={self.J_DS}, J_IS={self.J_IS}")
        if not self.gap_s > 0:
            raise ConfigError(f"gap_s must be > 0, got {self.gap_s}")
        for label, gains in (("detector", self.detector_gains), ("isolator", self.isolator_gains)):
            for mode in self.model.modes:
                if mode not in gains:
                    raise ConfigError(f"{label} gains: no gain for mode {mode}")
                Lg = np.asarray(gains[mode], dtype=float)
                if Lg.shape != (4, C.shape[0]):
                    raise ConfigError(
                        f"{label} gain of mode {mode}: shape {Lg.shape}, expected (4, {C.shape[0]})"
                    )
                eig = np.linalg.eigvals(matrices_for(self.model, mode).A - Lg @ C)
                if np.max(eig.real) >= 0:
                    raise ModelError(
                        f"{label} of mode {mode} ({self.model.mode(mode).name}) is not stable with "
                        f"C={C.tolist()}: largest real part of eig(A - L C) is {np.max(eig.real):+.3f}"
                    )

    def to_json(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "C": np.asarray(self.C).tolist(),
            "gains": {
                str(m): {"L": np.asarray(self.detector_gains[m]).tolist(),
                         "M": np.asarray(self.isolator_gains[m]).tolist()}
                for m in sorted(self.model.modes)
            },
            "thresholds": {"J_DS": self.J_DS, "J_IS": self.J_IS},
            "model": self.model.to_json(),
            "gap_s": self.gap_s,
            "input_hold": {"v_p, a_p, y": "first-order", "u_p": "zero-order"},
        }


@dataclass
class BankInputs:
    """Measured signals of a batch of platoon runs on a common time grid.

    Attributes:
        t_s: (K,) sample times in s (strictly increasing).
        gap_m: (B, K, n+1) headway of each vehicle (column 0, the leader, unused).
        speed_mps: (B, K, n+1).
        accel_mps2: (B, K, n+1).
        u_rx_mps2: (B, K, n+1) V2V control received (NaN: no message).
        mode: (B, K) the infrastructure's mode index.
        valid: (B, K, n+1) a sample of this vehicle exists at this time.
        truth_u_mps2: (B, K, n+1) true applied control, only for ``paper-truth``.
    """

    t_s: np.ndarray
    gap_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    u_rx_mps2: np.ndarray
    mode: np.ndarray
    valid: np.ndarray
    truth_u_mps2: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        B, K, n1 = self.speed_mps.shape
        return B, K, n1 - 1


@dataclass
class BankOutputs:
    """Residuals and flags, each (B, K, n) for followers 1..n (NaN where not evaluated).

    Attributes:
        r_m: ``h - hat h`` of the detectors, m.
        r_c: V2X DS residual, m^2.
        psi_m: ``h - hat H`` of the isolators, m (NaN before activation).
        valid: (B, K, n) residuals evaluated (own and predecessor data present, no gap).
        detected_k: (B, n) first sample index with ``r_c > J_DS`` (-1: never).
        isolated_k: (B, n) first sample index with ``|psi| > J_IS`` (-1: never).
        gap_starts: (B, K, n) a data gap ends at this sample (observer re-initialised).
    """

    r_m: np.ndarray
    r_c: np.ndarray
    psi_m: np.ndarray
    valid: np.ndarray
    detected_k: np.ndarray
    isolated_k: np.ndarray
    gap_starts: np.ndarray


class _Discretizer:
    """Cached exact discretisation of one observer per (mode, gain kind, step length)."""

    def __init__(self, config: BankConfig) -> None:
        self.config = config
        self.C = np.asarray(config.C, dtype=float)
        self.q = self.C.shape[0]
        self._cache: dict[tuple[int, str, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def continuous(self, mode: int, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A_obs, B_foh, B_zoh)``: (4,4), (4, 2+q) for [v_p, a_p, y], (4, 2) for [u_p, 1]."""
        cfg = self.config
        M = matrices_for(cfg.model, mode)
        gains = cfg.detector_gains if kind == "detector" else cfg.isolator_gains
        Lg = np.asarray(gains[mode], dtype=float)
        A_obs = M.A - Lg @ self.C
        B_foh = np.column_stack([M.D[:, 1], M.D[:, 2], Lg])
        B_zoh = np.column_stack([M.D[:, 3], -M.H * cfg.model.standstill_m])
        return A_obs, B_foh, B_zoh

    def get(self, mode: int, kind: str, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Phi, G_now, G_next)`` with ``x+ = Phi x + G_now w_k + G_next w_{k+1}``.

        ``w = [v_p, a_p, y..., u_p, 1]``; FOH columns use both samples, ZOH only ``w_k``.
        Shapes (4, 4), (4, m), (4, m) with m = 4 + q.
        """
        key = (int(mode), kind, int(round(dt_s * 1e9)))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        A, Bf, Bz = self.continuous(mode, kind)
        nf, nz = Bf.shape[1], Bz.shape[1]
        size = 4 + 2 * nf + nz
        big = np.zeros((size, size))
        big[:4, :4] = A * dt_s
        big[:4, 4:4 + nf] = Bf * dt_s
        big[:4, 4 + nf:4 + 2 * nf] = 0.0
        big[4:4 + nf, 4 + nf:4 + 2 * nf] = np.eye(nf)  # ramp: w(t) = w_k + (t/dt)(w_{k+1} - w_k)
        big[:4, 4 + 2 * nf:] = Bz * dt_s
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
        return hit


def recovered_control(accel_mps2: np.ndarray, t_s: np.ndarray, sigma_s: float,
                      valid: np.ndarray | None = None) -> np.ndarray:
    """The control a vehicle applied, from its measured acceleration: ``u = a + Sigma da/dt``.

    Args:
        accel_mps2: (B, K, V) accelerations on the grid ``t_s`` (K,); NaN where absent.
        t_s: (K,) sample times in s.
        sigma_s: engine time constant in s.
        valid: (B, K, V) where samples exist (default: where ``accel_mps2`` is finite).

    Returns:
        (B, K, V) control in m/s^2 (0 where absent). ``da/dt`` by central differences
        (non-uniform steps), one-sided next to a missing neighbour, 0 when both are missing.
    """
    a = np.nan_to_num(accel_mps2)
    ok = np.isfinite(accel_mps2) if valid is None else valid & np.isfinite(accel_mps2)
    K = t_s.size
    if K < 2:
        return np.where(ok, a, 0.0)
    dt = np.diff(t_s)[None, :, None]
    slope = (a[:, 1:] - a[:, :-1]) / dt  # (B, K-1, V): slope of step k -> k+1
    slope_ok = ok[:, 1:] & ok[:, :-1]
    fwd = np.zeros_like(a)
    bwd = np.zeros_like(a)
    fwd_ok = np.zeros_like(ok)
    bwd_ok = np.zeros_like(ok)
    fwd[:, :-1], fwd_ok[:, :-1] = slope, slope_ok
    bwd[:, 1:], bwd_ok[:, 1:] = slope, slope_ok
    # Central difference on a non-uniform grid = step-length weighted mean of the slopes.
    h_b = np.zeros((1, K, 1))
    h_f = np.zeros((1, K, 1))
    h_b[:, 1:] = dt
    h_f[:, :-1] = dt
    both = fwd_ok & bwd_ok
    with np.errstate(invalid="ignore", divide="ignore"):
        central = (bwd * h_f + fwd * h_b) / (h_b + h_f)
    grad = np.where(both, central, np.where(fwd_ok, fwd, np.where(bwd_ok, bwd, 0.0)))
    return np.where(ok, a + sigma_s * grad, 0.0)


def hold_last(values: np.ndarray, axis: int = 1) -> np.ndarray:
    """Forward-fill NaN along ``axis`` with the last non-NaN value (NaN before the first)."""
    v = np.moveaxis(values, axis, -1)
    mask = ~np.isnan(v)
    idx = np.where(mask, np.arange(v.shape[-1]), 0)
    np.maximum.accumulate(idx, axis=-1, out=idx)
    out = np.take_along_axis(v, idx, axis=-1)
    out[~np.maximum.accumulate(mask, axis=-1)] = np.nan
    return np.moveaxis(out, -1, axis)


@dataclass
class _Prepared:
    """Signals shared by both bank paths (all (B, K, n) unless said)."""

    h: np.ndarray  # own headway, m
    y: np.ndarray  # (B, K, n, q) outputs
    present: np.ndarray  # own and predecessor data
    restart: np.ndarray  # re-initialise at this sample
    v_prev: np.ndarray
    a_prev: np.ndarray
    u_rec: np.ndarray  # predecessor's recovered control (leader: a_0)
    u_iso: np.ndarray  # V2V control received (held), else recovered
    init: np.ndarray  # (B, K, n, 4) re-initialisation state [h, v, a, u_own]


def _prepare(inputs: BankInputs, config: BankConfig, C: np.ndarray) -> _Prepared:
    B, K, n = inputs.shape
    t = np.asarray(inputs.t_s, dtype=float)
    sigma = config.model.engine_time_constant_s
    h, v, a = inputs.gap_m, inputs.speed_mps, inputs.accel_mps2
    valid = inputs.valid & np.isfinite(v) & np.isfinite(a)
    own = np.stack([h[:, :, 1:], v[:, :, 1:], a[:, :, 1:], np.zeros_like(h[:, :, 1:])], axis=-1)
    y = np.nan_to_num(own @ C.T)
    present = valid[:, :, 1:] & valid[:, :, :-1] & np.isfinite(h[:, :, 1:])
    long_step = np.concatenate([[False], np.diff(t) > config.gap_s])
    restart = present & ~np.concatenate([np.zeros((B, 1, n), bool), present[:, :-1]], axis=1)
    restart |= present & long_step[None, :, None]
    restart[:, 0] = False
    u_all = recovered_control(a, t, sigma, valid)
    a0 = np.nan_to_num(a)
    u_rec = u_all[:, :, :-1].copy()
    u_rec[:, :, 0] = a0[:, :, 0]  # the leader's u_0 = a_0 (paper)
    u_rx = hold_last(inputs.u_rx_mps2[:, :, 1:], axis=1)
    u_iso = np.where(np.isnan(u_rx), u_rec, u_rx)
    init = np.nan_to_num(np.stack([h[:, :, 1:], v[:, :, 1:], a[:, :, 1:], u_all[:, :, 1:]], axis=-1))
    return _Prepared(np.nan_to_num(h[:, :, 1:]), y, present, restart, np.nan_to_num(v[:, :, :-1]),
                     a0[:, :, :-1], u_rec, u_iso, init)


def run_bank(inputs: BankInputs, config: BankConfig) -> BankOutputs:
    """Run the detector and isolator bank over a batch of runs.

    Args:
        inputs: measured signals, (B, K, n+1) arrays on a common grid.
        config: the bank configuration (validated here).

    Returns:
        Residuals and flags of every follower of every run.

    Raises:
        ConfigError, ModelError: invalid configuration; ``paper-truth`` without truth.
    """
    config.validate()
    if config.variant == "paper-truth" and inputs.truth_u_mps2 is None:
        raise ConfigError("variant 'paper-truth' needs the true control (a simulated trace with truth_u_mps2)")
    modes = np.asarray(inputs.mode)
    if np.any(~np.isin(modes, list(config.model.modes))):
        bad = sorted(set(np.unique(modes).tolist()) - set(config.model.modes))
        raise ConfigError(f"mode_ref holds modes {bad} that are not in the mode table {sorted(config.model.modes)}")
    disc = _Discretizer(config)
    prep = _prepare(inputs, config, disc.C)
    run = _run_linear if config.variant == "recovered-control" else _run_coupled
    h_det, h_iso, detected_k, e_prev_sq = run(inputs, config, disc, prep)
    return _residuals(config, prep, h_det, h_iso, detected_k, e_prev_sq)


def _residuals(config: BankConfig, prep: _Prepared, h_det: np.ndarray, h_iso: np.ndarray,
               detected_k: np.ndarray, e_prev_sq: np.ndarray | None) -> BankOutputs:
    """Residuals from the estimated headways (B, K, n), the detection samples (B, n) and,
    for the literal scheme, ``||e_{i-1}||^2`` (B, K, n)."""
    B, K, n = prep.h.shape
    ok = prep.present
    r = prep.h - h_det
    if e_prev_sq is not None:
        rc = np.maximum(0.0, r**2 - e_prev_sq)
    else:
        rc = r**2
    r_m = np.where(ok, r, np.nan)
    r_c = np.where(ok, rc, np.nan)
    k_idx = np.arange(K)[None, :, None]
    active = ok & (k_idx >= np.where(detected_k < 0, K, detected_k)[:, None, :])
    psi = np.where(active, prep.h - h_iso, np.nan)
    over = np.nan_to_num(np.abs(psi), nan=-1.0) > config.J_IS
    isolated_k = np.where(over.any(axis=1), over.argmax(axis=1), -1)
    return BankOutputs(r_m, r_c, psi, ok, detected_k, isolated_k, prep.restart.copy())


def _matrix_tables(disc: _Discretizer, config: BankConfig, t_s: np.ndarray, kind: str):
    """Per (mode, step length) discretisations, batched.

    Returns:
        ``(mode_list, dt_index (K-1,), Phi (M, D, 4, 4), G0 (M, D, 4, m), G1 (M, D, 4, m))``.
    """
    mode_list = sorted(config.model.modes)
    dt_ns = np.round(np.diff(t_s) * 1e9).astype(np.int64)
    uniq, dt_index = np.unique(dt_ns, return_inverse=True)
    mats = [[disc.get(m, kind, d / 1e9) for d in uniq] for m in mode_list]
    Phi = np.array([[x[0] for x in row] for row in mats])
    G0 = np.array([[x[1] for x in row] for row in mats])
    G1 = np.array([[x[2] for x in row] for row in mats])
    return mode_list, dt_index, Phi, G0, G1


def _run_linear(inputs: BankInputs, config: BankConfig, disc: _Discretizer, prep: _Prepared):
    """The fast path: observers whose inputs are all measured (no coupling between them).

    The input contributions of a block of samples are computed at once; the recursion is
    one (B*n, 4) x (4, 4) product per sample for each of the detector and the isolator.
    """
    B, K, n = prep.h.shape
    t = np.asarray(inputs.t_s, dtype=float)
    mode_list, dt_index, Pd, G0d, G1d = _matrix_tables(disc, config, t, "detector")
    _, _, Pi, G0i, G1i = _matrix_tables(disc, config, t, "isolator")
    mode_pos = np.searchsorted(mode_list, np.asarray(inputs.mode))  # (B, K)
    ones = np.ones((B, K, n, 1))
    feat_common = [prep.v_prev[..., None], prep.a_prev[..., None], prep.y]
    w_det = np.concatenate(feat_common + [prep.u_rec[..., None], ones], axis=-1)  # (B, K, n, m)
    w_iso = np.concatenate(feat_common + [prep.u_iso[..., None], ones], axis=-1)
    x_det = prep.init[:, 0].copy()
    x_iso = x_det.copy()
    h_det = np.empty((B, K, n))
    h_iso = np.empty((B, K, n))
    detected_k = np.full((B, n), -1, dtype=np.int64)
    active = np.zeros((B, n), dtype=bool)
    J = config.J_DS
    any_restart = prep.restart.any(axis=(0, 2))
    D = Pd.shape[1]
    cfg_id = mode_pos[:, :-1] * D + dt_index[None, :]  # (B, K-1) configuration of each step
    block = 256
    for k0 in range(0, K, block):
        k1 = min(k0 + block, K - 1)
        ids = cfg_id[:, k0:k1]
        uniform = k1 > k0 and bool(np.all(ids == ids[0, 0]))
        if uniform:  # one configuration for the whole block: plain matrix products
            mi, di0 = divmod(int(ids[0, 0]), D)
            P_d, P_i = Pd[mi, di0].T, Pi[mi, di0].T
            u_det = w_det[:, k0:k1] @ G0d[mi, di0].T + w_det[:, k0 + 1:k1 + 1] @ G1d[mi, di0].T
            u_iso = w_iso[:, k0:k1] @ G0i[mi, di0].T + w_iso[:, k0 + 1:k1 + 1] @ G1i[mi, di0].T
        elif k1 > k0:
            mp, di = mode_pos[:, k0:k1], dt_index[None, k0:k1]
            u_det = (np.einsum("bknm,bkjm->bknj", w_det[:, k0:k1], G0d[mp, di])
                     + np.einsum("bknm,bkjm->bknj", w_det[:, k0 + 1:k1 + 1], G1d[mp, di]))
            u_iso = (np.einsum("bknm,bkjm->bknj", w_iso[:, k0:k1], G0i[mp, di])
                     + np.einsum("bknm,bkjm->bknj", w_iso[:, k0 + 1:k1 + 1], G1i[mp, di]))
        for k in range(k0, min(k0 + block, K)):
            if any_restart[k]:
                rs = prep.restart[:, k]
                x_det[rs] = prep.init[:, k][rs]
                x_iso[rs] = prep.init[:, k][rs]
            h_det[:, k] = x_det[..., 0]
            r = prep.h[:, k] - x_det[..., 0]
            newly = (r * r > J) & prep.present[:, k] & ~active
            if newly.any():
                detected_k[newly] = k
                active |= newly
                x_iso[newly] = x_det[newly]
            h_iso[:, k] = x_iso[..., 0]
            if k == K - 1:
                break
            j = k - k0
            if uniform:
                x_det = x_det @ P_d + u_det[:, j]
                x_iso = x_iso @ P_i + u_iso[:, j]
            else:
                mp_k, di_k = mode_pos[:, k], dt_index[k]
                x_det = np.einsum("bni,bji->bnj", x_det, Pd[mp_k, di_k]) + u_det[:, j]
                x_iso = np.einsum("bni,bji->bnj", x_iso, Pi[mp_k, di_k]) + u_iso[:, j]
    return h_det, h_iso, detected_k, None


def _run_coupled(inputs: BankInputs, config: BankConfig, disc: _Discretizer, prep: _Prepared):
    """The general path: observers fed with other observers' estimates (paper variants,
    measured-inputs). One step at a time; estimates enter with a zero-order hold. It also
    runs ``recovered-control`` step by step, as the reference for :func:`_run_linear`."""
    B, K, n = prep.h.shape
    t = np.asarray(inputs.t_s, dtype=float)
    dt = np.diff(t)
    h, v, a = inputs.gap_m, inputs.speed_mps, inputs.accel_mps2
    coupled = config.variant in ("paper", "paper-truth")
    x_det = prep.init[:, 0].copy()
    x_iso = x_det.copy()
    active = np.zeros((B, n), dtype=bool)
    detected_k = np.full((B, n), -1, dtype=np.int64)
    h_det = np.empty((B, K, n))
    h_iso = np.empty((B, K, n))
    e_prev = np.zeros((B, K, n))
    ones = np.ones((B, n, 1))
    groups = _mode_groups(np.asarray(inputs.mode))
    for k in range(K):
        rs = prep.restart[:, k]
        if rs.any():
            x_det[rs] = prep.init[:, k][rs]
            x_iso[rs] = prep.init[:, k][rs]
        h_det[:, k] = x_det[..., 0]
        r_k = prep.h[:, k] - x_det[..., 0]
        if coupled:
            meas_prev = np.stack([h[:, k, 1:-1], v[:, k, 1:-1], a[:, k, 1:-1]], axis=-1)
            e_prev[:, k, 1:] = np.nansum((meas_prev - x_det[:, :-1, :3]) ** 2, axis=-1)
            if config.variant == "paper-truth":
                u_err = inputs.truth_u_mps2[:, k, 1:-1] - x_det[:, :-1, 3]
                e_prev[:, k, 1:] += np.nan_to_num(u_err**2)
            rc_k = np.maximum(0.0, r_k**2 - e_prev[:, k])
        else:
            rc_k = r_k**2
        newly = prep.present[:, k] & (rc_k > config.J_DS) & ~active
        if newly.any():
            detected_k[newly] = k
            active |= newly
            x_iso[newly] = x_det[newly]
        h_iso[:, k] = x_iso[..., 0]
        if k == K - 1:
            break
        lead_v, lead_a = prep.v_prev[:, k, :1], prep.a_prev[:, k, :1]
        if coupled:
            src = x_det
            vp_d = np.concatenate([lead_v, src[:, :-1, 1]], axis=1)
            ap_d = np.concatenate([lead_a, src[:, :-1, 2]], axis=1)
            up_d = np.concatenate([lead_a, src[:, :-1, 3]], axis=1)
            iso_src = np.where(active[..., None], x_iso, x_det)
            vp_i = np.concatenate([lead_v, iso_src[:, :-1, 1]], axis=1)
            ap_i = np.concatenate([lead_a, iso_src[:, :-1, 2]], axis=1)
            vp_d1, ap_d1, vp_i1, ap_i1 = vp_d, ap_d, vp_i, ap_i  # estimates: zero-order hold
        else:  # measured kinematics (measured-inputs; recovered-control as a reference path)
            vp_d, ap_d = prep.v_prev[:, k], prep.a_prev[:, k]
            vp_d1, ap_d1 = prep.v_prev[:, k + 1], prep.a_prev[:, k + 1]
            vp_i, ap_i, vp_i1, ap_i1 = vp_d, ap_d, vp_d1, ap_d1
            if config.variant == "recovered-control":
                up_d = prep.u_rec[:, k]
            else:
                up_d = np.concatenate([lead_a, x_det[:, :-1, 3]], axis=1)
        up_i = prep.u_iso[:, k]
        w_det = np.concatenate([vp_d[..., None], ap_d[..., None], prep.y[:, k], up_d[..., None], ones], axis=-1)
        w_det1 = np.concatenate([vp_d1[..., None], ap_d1[..., None], prep.y[:, k + 1], up_d[..., None], ones], axis=-1)
        w_iso = np.concatenate([vp_i[..., None], ap_i[..., None], prep.y[:, k], up_i[..., None], ones], axis=-1)
        w_iso1 = np.concatenate([vp_i1[..., None], ap_i1[..., None], prep.y[:, k + 1], up_i[..., None], ones], axis=-1)
        for mode, rows in groups(k):
            Pd, G0d, G1d = disc.get(mode, "detector", dt[k])
            Pi, G0i, G1i = disc.get(mode, "isolator", dt[k])
            if rows is None:
                x_det = x_det @ Pd.T + w_det @ G0d.T + w_det1 @ G1d.T
                x_iso = x_iso @ Pi.T + w_iso @ G0i.T + w_iso1 @ G1i.T
            else:
                x_det[rows] = x_det[rows] @ Pd.T + w_det[rows] @ G0d.T + w_det1[rows] @ G1d.T
                x_iso[rows] = x_iso[rows] @ Pi.T + w_iso[rows] @ G0i.T + w_iso1[rows] @ G1i.T
    return h_det, h_iso, detected_k, (e_prev if coupled else None)


def _mode_groups(modes: np.ndarray):
    """Per sample k, the (mode, rows) groups of runs: rows None when all runs share the mode."""
    uniform = np.all(modes == modes[:1], axis=0)

    def groups(k: int):
        if uniform[k]:
            return ((int(modes[0, k]), None),)
        col = modes[:, k]
        return tuple((int(m), col == m) for m in np.unique(col))

    return groups
