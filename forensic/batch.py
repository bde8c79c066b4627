"""Batched simulation: B platoon runs on one common grid, straight into :class:`BankInputs`.

:func:`simulate_batch` is the vectorised twin of :func:`forensic.simulator.simulate`
followed by :func:`forensic.replay.trace_to_inputs`: the same exact zero-order-hold
discretisation of the whole platoon per *configuration* (the mode each follower runs and
whether its V2V term uses the true ``u_{i-1}``), the same random streams, the same attack
semantics, so a run of a batch equals the single-run path to rounding (tests check 1e-9).
Runs share the platoon model, size, duration, rate and uncertainty; they differ in seed,
leader profile, mode schedule and attacks.

The state is (B, 2+4n). Configurations only change at attack starts and ends and at mode
switches; each distinct one is discretised once. At each step the runs are grouped by
configuration: with few groups each is advanced with one product by its cached
``(Ad, Bd)``; with many (a chunk of runs with different attacks) every run is advanced by a
stacked product with its own matrices, refreshed only where its configuration changed. Exogenous V2V values (the DoS hold value,
the replayed control, FDI values) are gathered from the recorded control history in one
indexed read per step. The configurations are numbered and discretised in
:mod:`forensic.batch_systems`.

:func:`map_chunks` runs simulation + observer bank(s) + a reducer over a long list of runs in
chunks (bounding memory) and optionally in worker processes.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from forensic import progress
from forensic.bank_blocks import bank_threads, set_bank_threads
from forensic.batch_systems import _MAX_GROUPS, _config_modes, _configurations, _error_step, _error_system
from forensic.errors import ConfigError
from forensic.impairment_draws import ImpairmentDraws, control_errors, draw_impairments, jitter_shift
from forensic.observer import BankConfig, BankInputs, BankOutputs, run_bank
from forensic.profiles import LeaderProfile
from forensic.scenarios import Scenario
from forensic.simulator import _active_mask, follower_lags, mode_plan
from forensic.trace_values import NS_PER_S

#: Codes of the V2V attack kinds in the per-step plan (0: channel intact).
_V2V_CODE = {"dos": 1, "dos-cut": 2, "fdi": 3, "fdi-offset": 4, "replay": 5}

R = TypeVar("R")


@dataclass
class BatchSimulation:
    """A simulated batch on one grid.

    Attributes:
        t_ns: (K,) sample times in ns from the start of the runs.
        inputs: bank inputs, arrays (B, K, n+1) (``truth_u_mps2`` filled).
        truth_v2v: (B, K, n) a V2V attack acts on follower i (column i-1) at sample k.
        truth_v2i: (B, K, n) a V2I attack acts on follower i at sample k.
        truth_mode: (B, K, n) mode each follower ran.
    """

    t_ns: np.ndarray
    inputs: BankInputs
    truth_v2v: np.ndarray
    truth_v2i: np.ndarray
    truth_mode: np.ndarray

    @property
    def n_runs(self) -> int:
        return int(self.inputs.speed_mps.shape[0])


def _check_common(scenarios: Sequence[Scenario], profiles: Sequence[LeaderProfile]) -> Scenario:
    """The first scenario, after checking that every run shares its grid and platoon.

    Raises:
        ConfigError: empty batch, length mismatch, or runs that differ in a shared field.
    """
    if not scenarios:
        raise ConfigError("simulate_batch: the batch is empty")
    if len(profiles) != len(scenarios):
        raise ConfigError(f"simulate_batch: {len(scenarios)} scenarios but {len(profiles)} profiles")
    ref = scenarios[0]
    for j, sc in enumerate(scenarios):
        for name in ("n_vehicles", "duration_s", "rate_hz", "uncertainty", "model", "impairments"):
            if getattr(sc, name) != getattr(ref, name):
                raise ConfigError(
                    f"simulate_batch: run {j} differs from run 0 in {name!r} "
                    f"({getattr(sc, name)!r} != {getattr(ref, name)!r}); runs share the grid and platoon"
                )
    return ref


def _mode_plan(sc: Scenario, t: np.ndarray, n: int, v2i_lag: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Infrastructure mode (K,), received/run mode (K, n) and V2I truth (K, n) of one run
    (:func:`forensic.simulator.mode_plan`, the single-run simulator's own rules)."""
    mode_ref, mode_rx, _, truth_v2i = mode_plan(sc, t, n, v2i_lag)
    return mode_ref, mode_rx, truth_v2i


def _v2v_plan(sc: Scenario, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-step V2V plan of one run, each (K, n) for followers 1..n.

    Returns:
        ``(code, src, const, truth)``: the kind acting (0 none, see :data:`_V2V_CODE`; the
        last active attack in scenario order wins, as in the simulator), the sample whose
        recorded predecessor control is the exogenous value (-1: use ``const``), the constant
        exogenous value in m/s^2, and the V2V truth.
    """
    steps = t.size
    dt = 1.0 / sc.rate_hz
    code = np.zeros((steps, n), dtype=np.int8)
    src = np.full((steps, n), -1, dtype=np.int64)
    const = np.zeros((steps, n))
    truth = np.zeros((steps, n), dtype=bool)
    ks = np.arange(steps)
    for atk in (a for a in sc.attacks if a.channel == "v2v"):
        act = _active_mask(atk, t)
        if not act.any():
            continue
        k0 = int(np.argmax(act))
        for i in atk.vehicles:
            col = i - 1
            truth[act, col] = True
            code[act, col] = _V2V_CODE[atk.kind]
            const[act, col] = float(atk.value) if atk.kind in ("fdi", "fdi-offset") else 0.0
            if atk.kind == "dos":
                src[act, col] = max(k0 - 1, 0)
            elif atk.kind == "replay":
                w = max(int(round(atk.window_s / dt)), 1)
                src[act, col] = k0 - w + np.mod(ks[act] - k0, w)
            else:
                src[act, col] = -1
    return code, src, const, truth


def _impaired_v2v_plan(sc: Scenario, t: np.ndarray, code: np.ndarray, src: np.ndarray, const: np.ndarray,
                       draws: ImpairmentDraws, policy: str) -> tuple[np.ndarray, np.ndarray]:
    """The V2V plan of one run under impairments (the simulator's ``_impaired_v2v``).

    Every follower's feed-forward is exogenous: ``u_used = u_hist[src] (0 if src < 0) + const``.

    Args:
        code, src, const: (K, n) the clean plan of :func:`_v2v_plan`.
        draws: the run's impairments.
        policy: ``hold`` or ``drop``.

    Returns:
        ``(src, msg_src)``: (K, n) sample of the control used and of the control in the
        message received (-1: none, or an FDI value only).
    """
    base = draws.v2v_held if policy == "hold" else draws.v2v_sent
    s = np.where((code == 0) | (code == 4), base, np.where(code == 5, src, -1))
    msg = np.where((code == 0) | (code == 4), draws.v2v_sent, np.where(code == 5, src, -1))
    for atk in (a for a in sc.attacks if a.channel == "v2v" and a.kind == "dos"):
        act = _active_mask(atk, t)
        if not act.any():
            continue
        k0 = int(np.argmax(act))
        for i in atk.vehicles:
            cells = act & (code[:, i - 1] == 1)
            s[cells, i - 1] = draws.v2v_held[k0 - 1, i - 1] if k0 > 0 else -1
    return s, msg


def simulate_batch(scenarios: Sequence[Scenario], profiles: Sequence[LeaderProfile]) -> BatchSimulation:
    """Simulate B runs at once, each as :func:`forensic.simulator.simulate` would.

    Args:
        scenarios: (B,) runs; they must share ``n_vehicles``, ``duration_s``, ``rate_hz``,
            ``uncertainty`` and ``model``; each uses its own ``seed``, ``mode``,
            ``mode_schedule`` and ``attacks``.
        profiles: (B,) leader drive of each run.

    Returns:
        The batch on the grid ``t = k / rate_hz``, k = 0..round(duration * rate), as
        :func:`forensic.replay.trace_to_inputs` would put each simulated trace (speeds carry
        the measurement noise, the leader's headway is NaN, no V2V message is NaN).

    Raises:
        ConfigError: an empty batch or runs that do not share the grid and platoon.
    """
    ref = _check_common(scenarios, profiles)
    B = len(scenarios)
    model = ref.model
    n = ref.n_vehicles - 1
    dt = 1.0 / ref.rate_hz
    steps = int(round(ref.duration_s * ref.rate_hz)) + 1
    t = np.arange(steps) * dt
    unc = ref.uncertainty
    hold_steps = max(int(round(unc.hold_s / dt)), 1)
    n_holds = len(range(0, steps - 1, hold_steps))

    a0 = np.zeros((B, steps))
    v0 = np.empty((B, steps))
    mode_ref = np.empty((B, steps), dtype=np.int64)
    mode_rx = np.empty((B, steps, n), dtype=np.int8)
    truth_v2i = np.empty((B, steps, n), dtype=bool)
    code = np.empty((B, steps, n), dtype=np.int8)
    src = np.empty((B, steps, n), dtype=np.int64)
    const = np.empty((B, steps, n))
    truth_v2v = np.empty((B, steps, n), dtype=bool)
    noise = np.zeros((B, n_holds, 2, n))
    meas = np.zeros((B, steps, n + 1))
    imp = ref.impairments
    impaired = not imp.is_clean
    if impaired:
        m_err = np.empty((B, steps, 2 + 3 * n))  # control errors, then the recorded ones
        dist = np.empty((B, steps, n))
        msg_src = np.empty((B, steps, n), dtype=np.int64)
        jit = np.empty((B, steps, n + 1))
    for b, (sc, prof) in enumerate(zip(scenarios, profiles, strict=True)):
        v0[b] = prof.speed_at(t)
        a0[b, :-1] = np.diff(v0[b]) / dt
        if impaired:
            d = draw_impairments(imp, sc.seed, steps, n, dt)
            mode_ref[b], mode_rx[b], truth_v2i[b] = _mode_plan(sc, t, n, d.v2i_lag)
            code[b], src[b], const[b], truth_v2v[b] = _v2v_plan(sc, t, n)
            src[b], msg_src[b] = _impaired_v2v_plan(sc, t, code[b], src[b], const[b], d, imp.v2v_loss_policy)
            m_err[b] = control_errors(d.meas_err)
            dist[b] = d.disturbance / follower_lags(model, n)
            jit[b] = d.jitter_state_ns / NS_PER_S
            del d
        else:
            mode_ref[b], mode_rx[b], truth_v2i[b] = _mode_plan(sc, t, n)
            code[b], src[b], const[b], truth_v2v[b] = _v2v_plan(sc, t, n)
        # The simulator's stream: two draws of n per hold, then the measurement noise.
        rng = np.random.default_rng(sc.seed)
        if unc.std > 0:
            noise[b] = rng.normal(0.0, unc.std, (n_holds, 2, n))
        if unc.measurement_std_mps > 0:
            meas[b] = rng.normal(0.0, unc.measurement_std_mps, (steps, n + 1))
    link = (code == 0) | (code == 4)  # fdi-offset keeps the true term and adds to it
    if impaired:
        link = np.zeros_like(link)  # the feed-forward is the message received, held (exogenous)
    cfg_id, systems = _configurations(model, mode_rx, link, dt)
    if impaired:
        E_all = np.stack([_error_system(model, key, dt) for key in _config_modes(mode_rx, cfg_id, len(systems))])

    x = np.zeros((B, 2 + 4 * n))
    x[:, 1] = v0[:, 0]
    own = [model.for_follower(i + 1) for i in range(n)]  # each follower's own law
    headway_s = np.array([[own[i].mode(int(m)).time_headway_s for i, m in enumerate(row)] for row in mode_rx[:, 0]])
    standstill = np.array([f.standstill_m for f in own])
    x[:, 2::4] = standstill + headway_s * v0[:, :1]  # equilibrium spacing s + T v0
    x[:, 3::4] = v0[:, :1]
    # Time-major history (contiguous per step), rearranged to (B, K, .) once at the end.
    X = np.empty((steps, B, x.shape[1]))
    u_hist = np.empty((steps, B, n + 1))  # control of every vehicle (leader: u_0 = a_0)
    u_hist[:, :, 0] = a0.T
    rows = np.arange(B)[:, None]
    cols = np.arange(n)[None, :]
    noise_v = np.zeros((B, n))
    noise_a = np.zeros((B, n))
    w = np.zeros((B, 2 + 3 * n))
    w[:, 1] = 1.0
    A_all = np.stack([sd[0] for sd in systems])
    B_all = np.stack([sd[1] for sd in systems])
    stack_ids = cfg_id[:, 0].copy()
    A_run = A_all[stack_ids]
    B_run = B_all[stack_ids]
    for k in range(steps):
        X[k] = x
        u_hist[k, :, 1:] = x[:, 5::4]
        if k == steps - 1:
            break
        s_k = src[:, k]
        if impaired:
            ext = np.where(s_k >= 0, u_hist[np.maximum(s_k, 0), rows, cols], 0.0) + const[:, k]
        else:
            ext = np.where(s_k >= 0, u_hist[np.maximum(s_k, 0), rows, cols], const[:, k])
        if unc.std > 0 and k % hold_steps == 0:
            cap = unc.cap_fraction * np.abs(x[:, 3::4])
            h = k // hold_steps
            noise_v = np.clip(noise[:, h, 0], -cap, cap)
            noise_a = np.clip(noise[:, h, 1], -cap, cap)
        w[:, 0] = a0[:, k]
        w[:, 2:2 + n] = ext
        w[:, 2 + n:2 + 2 * n] = noise_v
        w[:, 2 + 2 * n:] = noise_a
        ids = cfg_id[:, k]
        if impaired:
            w[:, 2 + 2 * n:] += dist[:, k]  # the disturbance through the engine lag
            x_err = _error_step(E_all, ids, m_err[:, k])
        uniq = np.unique(ids)
        if uniq.size <= _MAX_GROUPS:
            # Few configurations: one matrix product per group.
            if uniq.size == 1:
                Ad, Bd = systems[int(uniq[0])]
                x = x @ Ad.T + w @ Bd.T
            else:
                x_new = np.empty_like(x)
                for g in uniq:
                    sel = ids == g
                    Ad, Bd = systems[int(g)]
                    x_new[sel] = x[sel] @ Ad.T + w[sel] @ Bd.T
                x = x_new
        else:
            # Many: a stacked product with each run's own matrices, refreshed where its
            # configuration changed.
            changed = ids != stack_ids
            if changed.any():
                A_run[changed] = A_all[ids[changed]]
                B_run[changed] = B_all[ids[changed]]
                stack_ids = ids.copy()
            x = (A_run @ x[:, :, None])[:, :, 0] + (B_run @ w[:, :, None])[:, :, 0]
        if impaired:
            x = x + x_err

    gap = np.full((B, steps, n + 1), np.nan)
    gap[:, :, 1:] = X[:, :, 2::4].transpose(1, 0, 2)
    speed = np.empty((B, steps, n + 1))
    speed[:, :, 0] = X[:, :, 1].T
    speed[:, :, 1:] = X[:, :, 3::4].transpose(1, 0, 2)
    accel = np.empty((B, steps, n + 1))
    accel[:, :, 0] = a0
    accel[:, :, 1:] = X[:, :, 4::4].transpose(1, 0, 2)
    u_true = np.ascontiguousarray(u_hist.transpose(1, 0, 2))
    del X, u_hist
    # V2V messages received: none under DoS, else the (possibly forged) value used.
    true_prev = u_true[:, :, :-1]
    ext_all = np.where(src >= 0, np.take_along_axis(true_prev, np.maximum(src, 0), axis=1), const)
    used = np.where(link, true_prev, 0.0) + ext_all
    u_rx = np.full((B, steps, n + 1), np.nan)
    u_rx[:, :, 1:] = np.where((code == 1) | (code == 2), np.nan, used)
    if impaired:
        # The message received: the sender's (held or fresh) control, plus an FDI offset or
        # value; none when lost, not yet arrived, or under DoS.
        got = np.take_along_axis(true_prev, np.maximum(msg_src, 0), axis=1)
        u_rx[:, :, 1:] = np.where(msg_src >= 0, got, np.nan) + const
        u_rx[:, :, 1:] = np.where(code == 3, const, u_rx[:, :, 1:])
        u_rx[:, :, 1:] = np.where((code == 1) | (code == 2), np.nan, u_rx[:, :, 1:])
        # Recorded values: true + error (the controllers used the same), read on the grid.
        fol = m_err[:, :, 2:].reshape(B, steps, n, 3)
        gap[:, :, 1:] += fol[..., 0]
        speed[:, :, 0] += m_err[:, :, 0]
        speed[:, :, 1:] += fol[..., 1]
        accel[:, :, 0] += m_err[:, :, 1]
        accel[:, :, 1:] += fol[..., 2]
        del fol, m_err
        if imp.jitter_s > 0:
            gap[:, :, 1:] = jitter_shift(gap[:, :, 1:], jit[:, :, 1:], dt)
            speed = jitter_shift(speed, jit, dt)
            accel = jitter_shift(accel, jit, dt)
    speed = speed + meas
    t_ns = np.round(t * NS_PER_S).astype(np.int64)
    inputs = BankInputs(
        t_s=t_ns / NS_PER_S, gap_m=gap, speed_mps=speed, accel_mps2=accel, u_rx_mps2=u_rx,
        mode=mode_ref, valid=np.ones((B, steps, n + 1), dtype=bool), truth_u_mps2=u_true,
    )
    return BatchSimulation(t_ns, inputs, truth_v2v, truth_v2i, mode_rx)


def _run_chunk(scenarios: Sequence[Scenario], profiles: Sequence[LeaderProfile],
               configs: dict[str, BankConfig],
               reducer: Callable[[BatchSimulation, dict[str, BankOutputs]], R]) -> R:
    """Simulate one chunk, run every bank configuration on it and reduce."""
    sim = simulate_batch(scenarios, profiles)
    outputs = {name: run_bank(sim.inputs, cfg) for name, cfg in configs.items()}
    return reducer(sim, outputs)


def map_chunks(
    scenarios: Sequence[Scenario],
    profiles: Sequence[LeaderProfile],
    configs: dict[str, BankConfig],
    reducer: Callable[[BatchSimulation, dict[str, BankOutputs]], R],
    chunk_runs: int = 120,
    workers: int = 1,
) -> list[R]:
    """Simulate and run the observer bank over many runs, chunk by chunk.

    Memory is bounded by the chunk: a chunk of C runs of K samples and n followers holds
    about ``C * K * (n+1) * 8 * 14`` bytes in the bank (about 1 GB for C = 120, K = 6001,
    n = 11), so only the reducer's small per-run results are kept.

    Args:
        scenarios: (B,) runs sharing the grid and platoon (see :func:`simulate_batch`).
        profiles: (B,) leader drives.
        configs: bank configurations by name; each is run on every chunk.
        reducer: ``reducer(sim, {name: outputs}) -> R``, a picklable top-level function
            when ``workers > 1``.
        chunk_runs: runs per chunk (> 0).
        workers: processes (1: in this process; otherwise a spawned pool of that size).

    Returns:
        One reducer result per chunk, in run order.

    Raises:
        ConfigError: bad chunk size or worker count, or an invalid batch or configuration.
    """
    if chunk_runs < 1:
        raise ConfigError(f"chunk size must be >= 1 run, got {chunk_runs}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    _check_common(scenarios, profiles)
    for cfg in configs.values():
        cfg.validate()
    bounds = [(s, min(s + chunk_runs, len(scenarios))) for s in range(0, len(scenarios), chunk_runs)]
    jobs = [(list(scenarios[a:b]), list(profiles[a:b])) for a, b in bounds]
    progress.start(len(scenarios))
    if workers == 1 or len(jobs) == 1:
        out = []
        for sc, pr in jobs:
            out.append(_run_chunk(sc, pr, configs, reducer))
            progress.advance(len(sc))
        return out
    ctx = multiprocessing.get_context("spawn")
    procs = min(workers, len(jobs))
    # The cores are shared between the worker processes: each bank runs its blocks of runs
    # on its share of them (forensic/bank_blocks.py).
    share = max(1, bank_threads() // procs)
    with ProcessPoolExecutor(max_workers=procs, mp_context=ctx, initializer=set_bank_threads,
                             initargs=(share,)) as pool:
        futures = [pool.submit(_run_chunk, sc, pr, configs, reducer) for sc, pr in jobs]
        sizes = {f: len(sc) for f, (sc, _) in zip(futures, jobs, strict=True)}
        for f in as_completed(futures):
            progress.advance(sizes[f])
        return [f.result() for f in futures]
