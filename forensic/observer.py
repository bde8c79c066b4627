"""The bank of switched-mode V2X detectors and V2I isolators (paper eqs. chihat, chihat2).

One detector and one isolator per follower, all switched by the infrastructure's mode.
Each observer is a 4-state system ``hat zeta = [h, v, a, u]`` of follower ``i``::

    d/dt hat zeta = (A_a - L_a C) hat zeta + D_a[:, 1] v_p + D_a[:, 2] a_p + D_a[:, 3] u_p
                    - H_a s + L_a y,        y = C [h, v, a, u]_measured

where ``(v_p, a_p, u_p)`` is what the variant feeds for the predecessor (see
:data:`VARIANTS`). The bank advances every follower of every run of a batch: the inputs are arrays of shape
(B runs, K samples, n+1 vehicles); the recursion along time is compiled
(:mod:`forensic.bank_kernel`), with the step-by-step :func:`_run_coupled` as its reference.
Discretisation is exact for the hold assumed on each
input: first-order hold (linear between samples) for measured kinematics, zero-order hold
for the V2V control (a controller holds the last message) and the estimates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forensic.bank_types import (  # noqa: F401 - re-exported: the bank's public values
    DEFAULT_VARIANT,
    NOISE_AWARE_VARIANTS,
    REFERENCE_VARIANT,
    VARIANTS,
    BankConfig,
    BankInputs,
    BankOutputs,
)
from forensic.errors import ConfigError
from forensic.observer_steps import _SHARED_STEPS, _Discretizer, _step_tables  # noqa: F401 - re-exported


@dataclass(frozen=True)
class WholeLog:
    """What the whole log decides for a chunk of it (a streamed replay, :mod:`forensic.replay_stream`),
    so that the chunk's signals are the whole log's bit for bit.

    Attributes:
        uniform, step0: the grid's steps are uniform (to 1e-9), and its first step, s.
        all_present: every vehicle's kinematics are present at every grid time.
        any_missing: some follower misses a V2V message somewhere.
        held: (n,) the held V2V message of each follower at the chunk's first sample (its
            last sample of the previous chunk; NaN before the first message).
    """

    uniform: bool
    step0: float
    all_present: bool
    any_missing: bool
    held: np.ndarray | None = None


def _uniform_steps(t_s: np.ndarray, whole: WholeLog | None) -> tuple[bool, float]:
    """Whether the grid's steps are uniform (to 1e-9 of the first) and its first step, s;
    the whole log's when a chunk is given ``whole``. ``t_s``: (K,), K >= 2."""
    if whole is not None:
        return whole.uniform, whole.step0
    steps = np.diff(t_s)
    return bool(np.max(np.abs(steps - steps[0])) <= 1e-9 * steps[0]), float(steps[0])


def recovered_control(accel_mps2: np.ndarray, t_s: np.ndarray, sigma_s: float,
                      valid: np.ndarray | None = None, axis: int = 0,
                      whole: WholeLog | None = None, compiled: bool = True) -> np.ndarray:
    """The control a vehicle applied, from its measured acceleration: ``u = a + Sigma da/dt``.

    Args:
        accel_mps2: accelerations, m/s^2, with time along ``axis`` (length K); NaN where absent.
        t_s: (K,) sample times in s.
        sigma_s: engine time constant in s.
        valid: where samples exist, same shape (default: where ``accel_mps2`` is finite).
        axis: the time axis.
        whole: for a chunk of a longer log (a streamed replay), what the whole log decides:
            whether its steps are uniform (then its first step), and whether every sample
            is present; the chunk is then computed with the whole log's formulas.
        compiled: (B, K, n+1) arrays with time on axis 1 take the compiled pass of
            :mod:`forensic.recovered_kernel` (the same values); False: numpy's passes.

    Returns:
        Control in m/s^2, same shape (0 where absent). ``da/dt`` by central differences
        (non-uniform steps), one-sided next to a missing neighbour, 0 when both are missing.
    """
    def along(sl: slice) -> tuple[slice, ...]:
        return (slice(None),) * axis + (sl,)

    ok = np.isfinite(accel_mps2) if valid is None else valid & np.isfinite(accel_mps2)
    all_ok = bool(ok.all()) if whole is None else whole.all_present
    K = t_s.size
    if (compiled and K >= 2 and accel_mps2.ndim == 3 and axis == 1 and accel_mps2.dtype == np.float64
            and np.shape(sigma_s) in ((), (accel_mps2.shape[2],))):
        # The bank's (B, K, n+1) arrays: the same formulas in one compiled pass.
        from forensic.recovered_kernel import recovered_runs

        flat, first_step = _uniform_steps(t_s, whole)
        return recovered_runs(np.ascontiguousarray(accel_mps2), np.ascontiguousarray(ok), np.asarray(t_s, dtype=float),
                              sigma_s, flat, first_step, all_ok)
    a = accel_mps2 if all_ok else _select(ok, accel_mps2, 0.0)
    if K < 2:
        return np.copy(a)
    shape = [1] * a.ndim
    shape[axis] = K - 1
    dt = np.diff(t_s).reshape(shape)
    first, last = along(slice(0, 1)), along(slice(-1, None))
    inner, head, tail = along(slice(1, -1)), along(slice(None, -1)), along(slice(1, None))
    uniform, step0 = _uniform_steps(t_s, whole)
    # On a uniform grid (to rounding) the step is a scalar: no broadcast operand, which is
    # slow with a short inner axis.
    slope = np.subtract(a[tail], a[head])  # slope of step k -> k+1 (in place from here on)
    if uniform:
        slope *= 1.0 / step0
    else:
        slope /= dt
    w_b, w_f = dt[tail], dt[head]  # the backward slope is weighted by the forward step
    if all_ok:  # the common case: no missing sample, fewer passes over the data
        out = np.copy(a)
        if uniform:  # plain central differences
            central = np.add(slope[head], slope[tail])
            central *= 0.5 * sigma_s
            out[inner] += central
        else:
            out[inner] += sigma_s * (slope[head] * (w_b / (w_b + w_f)) + slope[tail] * (w_f / (w_b + w_f)))
        out[first] += sigma_s * slope[first]
        out[last] += sigma_s * slope[last]
        return out
    slope_ok = ok[tail] & ok[head]
    grad = np.zeros_like(a)
    both = slope_ok[tail] & slope_ok[head]
    central = (slope[head] * w_b + slope[tail] * w_f) / (w_b + w_f)
    grad[inner] = np.where(both, central, np.where(slope_ok[tail], slope[tail],
                                                   np.where(slope_ok[head], slope[head], 0.0)))
    grad[first] = np.where(slope_ok[first], slope[first], 0.0)
    grad[last] = np.where(slope_ok[last], slope[last], 0.0)
    return _select(ok, a + sigma_s * grad, 0.0)


def _select(cond: np.ndarray, x: np.ndarray, fill: float) -> np.ndarray:
    """``where(cond, x, fill)`` keeping the memory layout of ``x`` (np.where makes it C order)."""
    out = np.full_like(x, fill, dtype=float)
    np.copyto(out, x, where=cond)
    return out


def hold_last(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Forward-fill NaN along ``axis`` with the last non-NaN value (NaN before the first)."""
    if values.ndim == 3 and axis == 1 and values.dtype == np.float64 and values.size:
        from forensic.bank_kernel import hold_last_runs

        return hold_last_runs(values)  # the bank's (B, K, n) messages: one compiled pass
    mask = ~np.isnan(values)
    shape = [1] * values.ndim
    shape[axis] = values.shape[axis]
    idx = np.where(mask, np.arange(values.shape[axis]).reshape(shape), 0)
    np.maximum.accumulate(idx, axis=axis, out=idx)
    out = np.take_along_axis(values, idx, axis=axis)
    out[~np.maximum.accumulate(mask, axis=axis)] = np.nan
    return out


@dataclass
class _Prepared:
    """Signals shared by both bank paths, indexed time first: (K, B, n) unless said.

    The arrays are views with the time axis first over run-major memory (the layout of
    :class:`BankInputs`), so no transposed copy of the inputs is ever made."""

    h: np.ndarray  # own headway, m (0 where absent)
    v: np.ndarray  # own speed, m/s
    a: np.ndarray  # own acceleration, m/s^2
    u_own: np.ndarray  # own recovered control (initial value of the u estimate), m/s^2
    y: list[np.ndarray]  # q outputs, each (K, B, n)
    present: np.ndarray  # own and predecessor data
    restart: np.ndarray  # re-initialise at this sample
    v_prev: np.ndarray
    a_prev: np.ndarray
    u_rec: np.ndarray  # predecessor's recovered control (leader: a_0)
    u_iso: np.ndarray  # V2V control received (held), else recovered
    u_iso_alt: np.ndarray | None = None  # second hypothesis ("either"): messages lost -> no term

    def init(self, k: int) -> np.ndarray:
        """(B, n, 4) observer state from the measurements at sample k: [h, v, a, u]."""
        return np.stack([self.h[k], self.v[k], self.a[k], self.u_own[k]], axis=-1)

    def hypotheses(self) -> list[np.ndarray]:
        """The V2V feed-forward of each loss hypothesis the isolators run, each (K, B, n):
        ``[u_iso]``, or ``[u_iso, u_iso_alt]`` under ``either``."""
        return [self.u_iso] if self.u_iso_alt is None else [self.u_iso, self.u_iso_alt]


def _time_major(x: np.ndarray) -> np.ndarray:
    """Swap the run and time axes (a view, no copy)."""
    return np.swapaxes(x, 0, 1)


def _prepare(inputs: BankInputs, config: BankConfig, C: np.ndarray, whole: WholeLog | None = None) -> _Prepared:
    """The bank's signals of ``inputs`` (time first).

    ``whole``: ``inputs`` are a chunk of a longer log starting one sample before the chunk
    (the previous chunk's last sample: its restarts and held message are the caller's to
    drop); its recovered controls and V2V holds follow the whole log (:class:`WholeLog`)."""
    B, K, n = inputs.shape
    t = np.asarray(inputs.t_s, dtype=float)
    sigma = _Discretizer(config).sigmas(n) if config.model.followers else config.model.engine_time_constant_s
    h = _time_major(inputs.gap_m)
    v = _time_major(inputs.speed_mps)
    a = _time_major(inputs.accel_mps2)
    # Elementwise work is done in the run-major memory order of the inputs (fast); the
    # results are viewed time first.
    valid_rm = inputs.valid & np.isfinite(inputs.speed_mps) & np.isfinite(inputs.accel_mps2)
    valid = _time_major(valid_rm)
    h_ok = np.isfinite(h[:, :, 1:])
    complete = bool(valid.all()) and bool(h_ok.all())
    # With complete data (the usual case) the measurements are used as they are, no copies.
    v0 = v if complete else _select(valid, v, 0.0)
    a0 = a if complete else _select(valid, a, 0.0)
    h_own = h[:, :, 1:] if complete else np.nan_to_num(h[:, :, 1:])
    own = (h_own, v0[:, :, 1:], a0[:, :, 1:])
    y = []
    for row in C:
        nonzero = [c for c in range(3) if row[c] != 0]
        if len(nonzero) == 1 and row[nonzero[0]] == 1.0:
            y.append(own[nonzero[0]])
            continue
        out = np.zeros((K, B, n))
        for c in nonzero:
            out += row[c] * own[c]
        y.append(out)
    present = valid[:, :, 1:] & valid[:, :, :-1] & h_ok
    long_step = np.concatenate([[False], np.diff(t) > config.gap_s])
    present_rm = _time_major(present)
    restart_rm = np.copy(present_rm)
    restart_rm[:, 1:] &= ~present_rm[:, :-1] | long_step[None, 1:, None]
    restart_rm[:, 0] = False
    restart = _time_major(restart_rm)
    u_all = _time_major(recovered_control(inputs.accel_mps2, t, sigma, valid_rm, axis=1, whole=whole))
    u_rec = np.copy(u_all[:, :, :-1])
    u_rec[:, :, 0] = a0[:, :, 0]  # the leader's u_0 = a_0 (paper)
    rx = inputs.u_rx_mps2[:, :, 1:]
    missing = np.isnan(rx)
    policy = config.v2v_loss_resolved
    u_alt = None
    if (missing.any() if whole is None else whole.any_missing):
        if whole is not None and whole.held is not None and K:
            carried = np.copy(rx)
            carried[:, 0] = whole.held  # the previous chunk's held message at its last sample
            held = _time_major(hold_last(carried, axis=1))
        else:
            held = _time_major(hold_last(rx, axis=1))
        before_first = np.isnan(held)
        # Before the first message ever, the vehicle's own feed-forward is unknown: recovered.
        np.copyto(held, u_rec, where=before_first)
        dropped = _select(~_time_major(missing), _time_major(rx), 0.0)
        np.copyto(dropped, u_rec, where=before_first)
        u_iso = dropped if policy == "drop" else held
        u_alt = dropped if policy == "either" else None
    else:
        u_iso = _time_major(rx)
    return _Prepared(h_own, v0[:, :, 1:], a0[:, :, 1:], u_all[:, :, 1:], y, present, restart,
                     v0[:, :, :-1], a0[:, :, :-1], u_rec, u_iso, u_alt)


def run_bank(inputs: BankInputs, config: BankConfig, series: bool = True) -> BankOutputs:
    """Run the detector and isolator bank over a batch of runs.

    Args:
        inputs: measured signals, (B, K, n+1) arrays on a common grid.
        config: the bank configuration (validated here).
        series: keep the residual series (what a report needs); ``False`` keeps only
            flags and peaks (what a Monte Carlo campaign needs), which is faster.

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
    if config.variant in NOISE_AWARE_VARIANTS:
        return _run_control_residual(inputs, config, series)
    if config.variant == "combined":
        from forensic.bank_combined import run_combined

        return run_combined(inputs, config, series)
    from forensic.bank_blocks import run_compiled

    return run_compiled(inputs, config, series)


def run_bank_reference(inputs: BankInputs, config: BankConfig) -> BankOutputs:
    """:func:`run_bank` through the step-by-step reference path (:func:`_run_coupled`),
    one Python step per sample: the oracle of the compiled path in the tests.

    Raises:
        ConfigError, ModelError: as :func:`run_bank`; a noise-aware variant.
    """
    config.validate()
    if config.variant in (*NOISE_AWARE_VARIANTS, "combined"):
        raise ConfigError(f"variant {config.variant!r} has no observer reference path")
    disc = _Discretizer(config)
    prep = _prepare(inputs, config, disc.C)
    h_det, h_iso, detected_k, e_prev_sq = _run_coupled(inputs, config, disc, prep)
    return _residuals(config, prep, h_det, h_iso, detected_k, e_prev_sq)


def _run_control_residual(inputs: BankInputs, config: BankConfig, series: bool) -> BankOutputs:
    """The noise-aware variant: equation errors over their derived thresholds
    (:func:`forensic.control_segments.run_noise_aware`, block by block of runs)."""
    from forensic.control_segments import run_noise_aware

    return run_noise_aware(inputs, config, series)


def _residuals(config: BankConfig, prep: _Prepared, h_det: np.ndarray, h_iso: np.ndarray,
               detected_k: np.ndarray, e_prev_sq: np.ndarray | None) -> BankOutputs:
    """Residuals from the estimated headways (K, B, n), the detection samples (B, n) and,
    for the literal scheme, ``||e_{i-1}||^2`` (K, B, n); outputs are (B, K, n)."""
    K = prep.h.shape[0]
    ok = prep.present
    r = prep.h - h_det
    rc = np.maximum(0.0, r**2 - e_prev_sq) if e_prev_sq is not None else r**2
    r_m = _select(ok, r, np.nan)
    r_c = _select(ok, rc, np.nan)
    start = np.where(detected_k < 0, K, detected_k)[:, None, :]  # (B, 1, n)
    active = _time_major(_time_major(ok) & (np.arange(K)[None, :, None] >= start))
    psi = _select(active, prep.h - h_iso, np.nan)
    abs_psi = np.abs(np.nan_to_num(psi))
    over = abs_psi > config.j_is
    isolated_k = np.where(over.any(axis=0), over.argmax(axis=0), -1)
    peak_r_c = np.nan_to_num(r_c).max(axis=0)
    peak_psi = abs_psi.max(axis=0)
    seen_before = np.zeros_like(ok)
    seen_before[1:] = np.logical_or.accumulate(ok[:-1], axis=0)
    gaps = prep.restart & seen_before  # a first appearance initialises, it is not a gap
    return BankOutputs(_time_major(r_m), _time_major(r_c), _time_major(psi), _time_major(ok),
                       detected_k, isolated_k, _time_major(gaps), peak_r_c, peak_psi)


def _closer(h: np.ndarray, h_a: np.ndarray, h_b: np.ndarray) -> np.ndarray:
    """Per sample, the isolator headway estimate closer to the measured headway."""
    out = np.copy(h_a)
    np.copyto(out, h_b, where=np.abs(h - h_b) < np.abs(h - h_a))
    return out


def _kernel_arrays(prep: _Prepared, inputs: BankInputs, config: BankConfig) -> dict[str, np.ndarray]:
    """The prepared signals as (B, K, n) views (run-major memory, as the inputs)."""
    arrays = {name: _time_major(getattr(prep, name)) for name in
              ("h", "v", "a", "u_own", "present", "restart", "v_prev", "a_prev", "u_rec", "u_iso")}
    if prep.u_iso_alt is not None:
        arrays["u_alt"] = _time_major(prep.u_iso_alt)
    if config.variant == "paper-truth":
        arrays["truth"] = np.asarray(inputs.truth_u_mps2, dtype=float)
    return arrays


def _run_coupled(inputs: BankInputs, config: BankConfig, disc: _Discretizer, prep: _Prepared):
    """The general path: observers fed with other observers' estimates (paper variants,
    measured-inputs). One step at a time; estimates enter with a zero-order hold. It runs
    every observer variant step by step: the reference (test oracle) of
    :func:`forensic.bank_blocks.run_compiled`."""
    K, B, n = prep.h.shape
    t = np.asarray(inputs.t_s, dtype=float)
    dt = np.diff(t)
    coupled = config.variant in ("paper", "paper-truth")
    truth_u = _time_major(inputs.truth_u_mps2) if config.variant == "paper-truth" else None
    x_det = prep.init(0)
    # The isolators of every loss hypothesis on a leading axis (H = 1, or 2 under "either"):
    # one state, one input and one estimate array each, advanced by the same products.
    u_hyp = prep.hypotheses()
    H = len(u_hyp)
    x_iso = np.repeat(x_det[None], H, axis=0)  # (H, B, n, 4)
    active = np.zeros((B, n), dtype=bool)
    detected_k = np.full((B, n), -1, dtype=np.int64)
    h_det = _time_major(np.empty((B, K, n)))
    h_iso = np.empty((H, K, B, n))
    e_prev = _time_major(np.zeros((B, K, n)))
    ones = np.ones((H, B, n, 1))
    groups = _mode_groups(np.asarray(inputs.mode))
    follower_group = disc.groups(n)
    col_groups = [(int(g), np.flatnonzero(follower_group == g)) for g in np.unique(follower_group)]
    for k in range(K):
        rs = prep.restart[k]
        if rs.any():
            init = prep.init(k)
            x_det[rs] = init[rs]
            x_iso[:, rs] = init[rs]
        h_det[k] = x_det[..., 0]
        r_k = prep.h[k] - x_det[..., 0]
        if coupled:
            meas_prev = np.stack([prep.h[k, :, :-1], prep.v[k, :, :-1], prep.a[k, :, :-1]], axis=-1)
            e_prev[k, :, 1:] = np.sum((meas_prev - x_det[:, :-1, :3]) ** 2, axis=-1)
            if truth_u is not None:
                u_err = truth_u[k, :, 1:-1] - x_det[:, :-1, 3]
                e_prev[k, :, 1:] += np.nan_to_num(u_err**2)
            rc_k = np.maximum(0.0, r_k**2 - e_prev[k])
        else:
            rc_k = r_k**2
        newly = prep.present[k] & (rc_k > config.j_ds) & ~active
        if newly.any():
            detected_k[newly] = k
            active |= newly
            start = (x_det if config.isolator_start_resolved == "detector" else prep.init(k))[newly]
            x_iso[:, newly] = start
        h_iso[:, k] = x_iso[..., 0]
        if k == K - 1:
            break
        lead_v, lead_a = prep.v_prev[k, :, :1], prep.a_prev[k, :, :1]
        if coupled:
            src = x_det
            vp_d = np.concatenate([lead_v, src[:, :-1, 1]], axis=1)
            ap_d = np.concatenate([lead_a, src[:, :-1, 2]], axis=1)
            up_d = np.concatenate([lead_a, src[:, :-1, 3]], axis=1)
            iso_src = np.where(active[..., None], x_iso[0], x_det)  # the first hypothesis feeds the next
            vp_i = np.concatenate([lead_v, iso_src[:, :-1, 1]], axis=1)
            ap_i = np.concatenate([lead_a, iso_src[:, :-1, 2]], axis=1)
            vp_d1, ap_d1, vp_i1, ap_i1 = vp_d, ap_d, vp_i, ap_i  # estimates: zero-order hold
        else:  # measured kinematics (measured-inputs; recovered-control as a reference path)
            vp_d, ap_d = prep.v_prev[k], prep.a_prev[k]
            vp_d1, ap_d1 = prep.v_prev[k + 1], prep.a_prev[k + 1]
            vp_i, ap_i, vp_i1, ap_i1 = vp_d, ap_d, vp_d1, ap_d1
            if config.variant == "recovered-control":
                up_d = prep.u_rec[k]
            else:
                up_d = np.concatenate([lead_a, x_det[:, :-1, 3]], axis=1)
        up_i = np.stack([u[k] for u in u_hyp])  # (H, B, n)
        y_k = np.stack([yy[k] for yy in prep.y], axis=-1)
        y_k1 = np.stack([yy[k + 1] for yy in prep.y], axis=-1)
        w_det = np.concatenate([vp_d[..., None], ap_d[..., None], y_k, up_d[..., None], ones[0]], axis=-1)
        w_det1 = np.concatenate([vp_d1[..., None], ap_d1[..., None], y_k1, up_d[..., None], ones[0]], axis=-1)

        def hyp(x: np.ndarray) -> np.ndarray:
            return np.broadcast_to(x, (H, *x.shape))

        w_iso = np.concatenate([hyp(vp_i[..., None]), hyp(ap_i[..., None]), hyp(y_k), up_i[..., None], ones],
                               axis=-1)
        w_iso1 = np.concatenate([hyp(vp_i1[..., None]), hyp(ap_i1[..., None]), hyp(y_k1), up_i[..., None], ones],
                                axis=-1)
        for mode, rows in groups(k):
            if len(col_groups) > 1:  # a heterogeneous platoon: one block per follower model
                r_idx = np.arange(B) if rows is None else np.flatnonzero(rows)
                for g, cols in col_groups:
                    Pd, G0d, G1d = disc.get(mode, "detector", dt[k], g)
                    Pi, G0i, G1i = disc.get(mode, "isolator", dt[k], g)
                    ix = np.ix_(r_idx, cols)
                    hx = (slice(None), *ix)
                    x_det[ix] = x_det[ix] @ Pd.T + w_det[ix] @ G0d.T + w_det1[ix] @ G1d.T
                    x_iso[hx] = x_iso[hx] @ Pi.T + w_iso[hx] @ G0i.T + w_iso1[hx] @ G1i.T
                continue
            Pd, G0d, G1d = disc.get(mode, "detector", dt[k])
            Pi, G0i, G1i = disc.get(mode, "isolator", dt[k])
            if rows is None:
                x_det = x_det @ Pd.T + w_det @ G0d.T + w_det1 @ G1d.T
                x_iso = x_iso @ Pi.T + w_iso @ G0i.T + w_iso1 @ G1i.T
            else:
                x_det[rows] = x_det[rows] @ Pd.T + w_det[rows] @ G0d.T + w_det1[rows] @ G1d.T
                x_iso[:, rows] = x_iso[:, rows] @ Pi.T + w_iso[:, rows] @ G0i.T + w_iso1[:, rows] @ G1i.T
    # Per sample, the hypothesis whose estimate is closer to the measured headway.
    h_best = h_iso[0] if H == 1 else _closer(prep.h, h_iso[0], h_iso[1])
    return h_det, h_best, detected_k, (e_prev if coupled else None)


def _mode_groups(modes: np.ndarray):
    """Per sample k, the (mode, rows) groups of runs: rows None when all runs share the mode."""
    uniform = np.all(modes == modes[:1], axis=0)

    def groups(k: int):
        if uniform[k]:
            return ((int(modes[0, k]), None),)
        col = modes[:, k]
        return tuple((int(m), col == m) for m in np.unique(col))

    return groups
