"""Platoon simulator: leader drive + platoon model + attacks -> trace with ground truth.

The whole platoon is one linear system per *configuration* (the mode each follower runs
and whether its V2V link feeds the true predecessor control), discretised exactly with a
zero-order hold on the inputs (leader acceleration, exogenous V2V values, disturbance).
Configurations are cached, so a run costs one small matrix-vector product per step.

State ``X = [x_0, v_0, zeta_1, ..., zeta_n]`` (2 + 4n); inputs
``W = [a_0, 1, ext_1..ext_n, wv_1..wv_n, wa_1..wa_n]`` (2 + 3n), where ``ext_i`` is the
V2V value vehicle ``i`` uses in place of (or on top of) ``u_{i-1}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl

from forensic import __version__
from forensic.attacks import TIME_TOL_S, Attack
from forensic.errors import ConfigError
from forensic.impairment_draws import (
    ImpairmentDraws,
    control_error_matrix,
    control_errors,
    draw_impairments,
    jittered_stamps,
)
from forensic.model import PlatoonModel, discretize, matrices_for
from forensic.profiles import LeaderProfile
from forensic.scenarios import MAX_STEPS, Scenario
from forensic.trace import Trace, new_metadata
from forensic.trace_values import NS_PER_S, s_to_ns


@dataclass
class _StepConfig:
    Ad: np.ndarray
    Bd: np.ndarray
    Ed: np.ndarray | None = None  # measurement errors (impaired runs only)


def vehicle_ids(n_vehicles: int) -> list[str]:
    """Default vehicle ids of simulated platoons: ``cav-00`` (leader) .. ``cav-NN``."""
    return [f"cav-{i:02d}" for i in range(n_vehicles)]


def follower_lags(model: PlatoonModel, n: int) -> np.ndarray:
    """(n,) the engine lag ``Sigma_i`` of each follower, s."""
    return np.array([model.for_follower(i).engine_time_constant_s for i in range(1, n + 1)])


def _system(model: PlatoonModel, modes: tuple[int, ...], links: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time platoon matrices for one configuration.

    Args:
        modes: (n,) mode index run by each follower.
        links: (n,) 1 where follower i's V2V term uses the true ``u_{i-1}``, else 0.

    Returns:
        ``(A, B)`` of shapes (2+4n, 2+4n) and (2+4n, 2+3n).
    """
    n = len(modes)
    nx, nw = 2 + 4 * n, 2 + 3 * n
    A = np.zeros((nx, nx))
    B = np.zeros((nx, nw))
    A[0, 1] = 1.0  # dx0/dt = v0
    B[1, 0] = 1.0  # dv0/dt = a0
    for i in range(1, n + 1):
        o = 2 + 4 * (i - 1)
        own = model.for_follower(i)  # each follower runs its own law
        s = own.standstill_m
        M = matrices_for(own, modes[i - 1])
        A[o:o + 4, o:o + 4] = M.A
        # Predecessor kinematics z_{i-1} = [h, v, a].
        if i == 1:
            A[o:o + 4, 1] += M.D[:, 1]  # v0
            B[o:o + 4, 0] += M.D[:, 2]  # a0 is an input
            if links[0]:
                B[o:o + 4, 0] += M.D[:, 3]  # u0 = a0
        else:
            p = 2 + 4 * (i - 2)
            A[o:o + 4, p:p + 3] += M.D[:, :3]
            if links[i - 1]:
                A[o:o + 4, p + 3] += M.D[:, 3]
        B[o:o + 4, 2 + (i - 1)] = M.D[:, 3]  # exogenous V2V value
        B[o:o + 4, 1] = -M.H * s  # standstill term
        B[o + 1, 2 + n + (i - 1)] = 1.0  # speed-channel disturbance
        B[o + 2, 2 + 2 * n + (i - 1)] = 1.0  # acceleration-channel disturbance
    return A, B


def simulate(
    scenario: Scenario,
    profile: LeaderProfile,
    seed: int | None = None,
    provenance: list[dict] | None = None,
) -> Trace:
    """Simulate a scenario over a leader profile.

    Args:
        scenario: platoon, attacks, uncertainty, duration and rate.
        profile: the leader's drive (shorter profiles hold their last speed).
        seed: random seed of the uncertainty (default: the scenario's).
        provenance: provenance records of the profile's inputs, if any.

    Returns:
        A trace with the contract columns and the truth columns ``truth_v2v``,
        ``truth_v2i``, ``truth_u_mps2``, ``truth_mode``, ``truth_v2v_u_used_mps2``; with
        impairments (:mod:`forensic.impairments`) also ``v2v_rx_t_ns`` and ``v2i_rx_t_ns``,
        the arrival stamps of the messages received.

    Raises:
        ConfigError: too many samples.
    """
    if seed is not None:
        scenario = scenario.with_options(seed=seed)
    model = scenario.model
    n = scenario.n_vehicles - 1
    if not (math.isfinite(scenario.duration_s) and math.isfinite(scenario.rate_hz)) or \
            scenario.duration_s * scenario.rate_hz > MAX_STEPS:
        raise ConfigError(f"scenario {scenario.name!r}: {scenario.duration_s:g} s at {scenario.rate_hz:g} Hz "
                          f"exceeds {MAX_STEPS:g} samples per vehicle")
    dt = 1.0 / scenario.rate_hz
    steps = int(round(scenario.duration_s * scenario.rate_hz)) + 1
    t = np.arange(steps) * dt
    rng = np.random.default_rng(scenario.seed)
    unc = scenario.uncertainty
    imp = scenario.impairments
    draws: ImpairmentDraws | None = None
    if not imp.is_clean:
        draws = draw_impairments(imp, scenario.seed, steps, n, dt)
        m_err = control_errors(draws.meas_err)  # (K, 2+3n)

    v0 = profile.speed_at(t)
    a0 = np.empty(steps)
    a0[:-1] = np.diff(v0) / dt
    a0[-1] = 0.0

    v2v = [a for a in scenario.attacks if a.channel == "v2v"]
    mode_ref, mode_rx, mode_msg, truth_v2i = mode_plan(scenario, t, n, draws.v2i_lag if draws else 0)

    truth_v2v = np.zeros((steps, n), dtype=bool)
    for atk in v2v:
        act = _active_mask(atk, t)
        for i in atk.vehicles:
            truth_v2v[act, i - 1] = True

    # Simulation.
    x = np.zeros(2 + 4 * n)
    x[1] = v0[0]
    for i in range(1, n + 1):
        o = 2 + 4 * (i - 1)
        x[o:o + 4] = (model.for_follower(i).equilibrium_gap_m(v0[0], int(mode_rx[0, i - 1])), v0[0], 0.0, 0.0)
    states = np.empty((steps, x.size))
    u_true = np.empty((steps, n + 1))  # column 0: leader's u0 = a0
    u_used = np.full((steps, n), np.nan)  # V2V value each follower uses
    u_rx = np.full((steps, n), np.nan)  # V2V value in the message received (NaN: none)
    seq_rx = np.full((steps, n), -1, dtype=np.int64)
    cache: dict[tuple, _StepConfig] = {}
    hold_steps = max(int(round(unc.hold_s / dt)), 1)
    noise_v = np.zeros(n)
    noise_a = np.zeros(n)
    # Activity of each V2V attack per step, from the same mask as the truth columns (a
    # per-step ``Attack.active`` test could disagree with it by one sample at rates whose
    # step is not exact in binary, e.g. 30 Hz), and its first active step k0.
    by_vehicle: dict[int, list[tuple[Attack, np.ndarray, int]]] = {}
    for atk in v2v:
        act = _active_mask(atk, t)
        if not act.any():
            continue
        k0 = int(np.argmax(act))
        for i in atk.vehicles:
            by_vehicle.setdefault(i, []).append((atk, act, k0))

    rx_from = np.zeros((steps, n), dtype=bool)  # the message of sample k is the sender's (not injected)
    for k in range(steps):
        states[k] = x
        u_true[k, 0] = a0[k]
        u_true[k, 1:] = x[5::4]
        links = []
        ext = np.zeros(n)
        for i in range(1, n + 1):
            if draws is not None:
                link, e, msg, seq = _impaired_v2v(draws, imp.v2v_loss_policy, u_true, k, i, dt,
                                                  by_vehicle.get(i, ()))
                rx_from[k, i - 1] = not any(act[k] and atk.kind in ("fdi", "replay")
                                            for atk, act, _ in by_vehicle.get(i, ()))
                links.append(link)
                ext[i - 1] = e
                u_used[k, i - 1] = e
                u_rx[k, i - 1] = msg
                seq_rx[k, i - 1] = seq
                continue
            true_prev = u_true[k, i - 1]
            link, e, msg, seq = 1, 0.0, true_prev, k
            for atk, act, k0 in by_vehicle.get(i, ()):
                if not act[k]:
                    continue
                if atk.kind == "dos":
                    link, e, msg, seq = 0, u_true[max(k0 - 1, 0), i - 1], np.nan, -1
                elif atk.kind == "dos-cut":
                    link, e, msg, seq = 0, 0.0, np.nan, -1
                elif atk.kind == "fdi":
                    link, e, msg = 0, float(atk.value), float(atk.value)
                elif atk.kind == "fdi-offset":
                    link, e, msg = 1, float(atk.value), true_prev + float(atk.value)
                elif atk.kind == "replay":
                    w = max(int(round(atk.window_s / dt)), 1)
                    src = k0 - w + (k - k0) % w
                    link, e, msg, seq = 0, u_true[src, i - 1], u_true[src, i - 1], src
            links.append(link)
            ext[i - 1] = e
            u_used[k, i - 1] = (true_prev if link else 0.0) + e
            u_rx[k, i - 1] = msg
            seq_rx[k, i - 1] = seq
        if k == steps - 1:
            break
        if unc.std > 0 and k % hold_steps == 0:
            cap = unc.cap_fraction * np.abs(x[3::4])
            noise_v = np.clip(rng.normal(0.0, unc.std, n), -cap, cap)
            noise_a = np.clip(rng.normal(0.0, unc.std, n), -cap, cap)
        key = (tuple(int(m) for m in mode_rx[k]), tuple(links))
        cfg = cache.get(key)
        if cfg is None:
            A, B = _system(model, key[0], key[1])
            Ad, Bd = discretize(A, B, dt)
            Ed = discretize(A, control_error_matrix(model, key[0]), dt)[1] if draws is not None else None
            cfg = cache[key] = _StepConfig(Ad, Bd, Ed)
        if draws is None:
            w = np.concatenate(([a0[k], 1.0], ext, noise_v, noise_a))
            x = cfg.Ad @ x + cfg.Bd @ w
        else:
            # The disturbance d enters the engine lag: da/dt = (u + d - a) / Sigma.
            dist_a = draws.disturbance[k] / follower_lags(model, n)
            w = np.concatenate(([a0[k], 1.0], ext, noise_v, noise_a + dist_a))
            x = cfg.Ad @ x + cfg.Bd @ w + cfg.Ed @ m_err[k]

    trace = _to_trace(scenario, profile, t, states, u_true, u_used, u_rx, seq_rx, mode_ref,
                      mode_rx, mode_msg, truth_v2v, truth_v2i, a0, rng, provenance or [], draws)
    if draws is not None:
        t_nom = profile.t0_ns + np.round(t * NS_PER_S).astype(np.int64)
        trace = _stamp_receptions(trace, scenario, draws, rx_from, truth_v2i, mode_msg, t_nom)
    return trace


def _impaired_v2v(draws: ImpairmentDraws, policy: str, u_true: np.ndarray, k: int, i: int, dt: float,
                  attacks: Any) -> tuple[int, float, float, int]:
    """V2V of follower ``i`` at sample ``k`` with impairments: ``(link, value used, value in
    the message received (NaN: none), seq)``. The value used is always exogenous (held over
    the step): the last message received (``hold``) or the fresh one, else 0 (``drop``);
    attacks act on what arrives (a DoS holds the last value received before it)."""
    col = i - 1
    sent = int(draws.v2v_sent[k, col])
    held = int(draws.v2v_held[k, col])
    fresh = u_true[sent, col] if sent >= 0 else np.nan
    src = held if policy == "hold" else sent
    e = u_true[src, col] if src >= 0 else 0.0
    msg, seq = fresh, sent
    for atk, act, k0 in attacks:
        if not act[k]:
            continue
        if atk.kind == "dos":
            h0 = int(draws.v2v_held[k0 - 1, col]) if k0 > 0 else -1
            e, msg, seq = (u_true[h0, col] if h0 >= 0 else 0.0), np.nan, -1
        elif atk.kind == "dos-cut":
            e, msg, seq = 0.0, np.nan, -1
        elif atk.kind == "fdi":
            e, msg, seq = float(atk.value), float(atk.value), k
        elif atk.kind == "fdi-offset":
            base = u_true[src, col] if src >= 0 else 0.0
            e, msg = base + float(atk.value), fresh + float(atk.value)
        elif atk.kind == "replay":
            w = max(int(round(atk.window_s / dt)), 1)
            r = k0 - w + (k - k0) % w
            e, msg, seq = u_true[r, col], u_true[r, col], r
    return 0, float(e), float(msg), int(seq)


def mode_plan(scenario: Scenario, t: np.ndarray, n: int, v2i_lag: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The V2I side of a run: who receives and runs which mode, and when.

    Args:
        scenario: the run's mode schedule and V2I attacks.
        t: (K,) sample times in s.
        n: number of followers.
        v2i_lag: samples a mode command takes to arrive (V2I latency): a vehicle runs the
            command of ``k - v2i_lag`` (the initial mode before the first arrives).

    Returns:
        ``(mode_ref (K,), mode_rx (K, n), mode_msg (K, n), truth_v2i (K, n))``: the
        infrastructure's mode, the mode each follower receives and runs, whether a mode
        command reaches it, and where a V2I attack acts.
    """
    steps = t.size
    dt = 1.0 / scenario.rate_hz
    mode_ref = np.full(steps, scenario.mode, dtype=np.int8)
    for at_s, m in scenario.mode_schedule:
        mode_ref[t >= at_s - 1e-9] = m
    delayed = mode_ref[np.maximum(np.arange(steps) - v2i_lag, 0)] if v2i_lag else mode_ref
    mode_rx = np.tile(delayed[:, None], (1, n)).astype(np.int8)
    mode_msg = np.ones((steps, n), dtype=bool)
    mode_msg[:v2i_lag] = False
    truth_v2i = np.zeros((steps, n), dtype=bool)
    for atk in (a for a in scenario.attacks if a.channel == "v2i"):
        act = _active_mask(atk, t)
        k0 = int(np.argmax(act)) if act.any() else steps
        for i in atk.vehicles:
            col = i - 1
            truth_v2i[act, col] = True
            if atk.kind == "fdi":
                mode_rx[act, col] = atk.mode
            elif atk.kind == "dos":
                mode_rx[act, col] = mode_rx[max(k0 - 1, 0), col]
                mode_msg[act, col] = False
            elif atk.kind == "replay":
                w = max(int(round(atk.window_s / dt)), 1)
                idx = np.nonzero(act)[0]
                mode_rx[idx, col] = mode_rx[k0 - w + np.mod(idx - k0, w), col]
    return mode_ref, mode_rx, mode_msg, truth_v2i


def _active_mask(atk: Attack, t: np.ndarray) -> np.ndarray:
    """Steps where ``atk`` acts: the vectorised :meth:`Attack.active`."""
    end = np.inf if atk.end_s is None else atk.end_s
    return (t >= atk.start_s - TIME_TOL_S) & (t < end - TIME_TOL_S)


def _to_trace(scenario: Scenario, profile: LeaderProfile, t: np.ndarray, states: np.ndarray,
              u_true: np.ndarray, u_used: np.ndarray, u_rx: np.ndarray, seq_rx: np.ndarray,
              mode_ref: np.ndarray, mode_rx: np.ndarray, mode_msg: np.ndarray,
              truth_v2v: np.ndarray, truth_v2i: np.ndarray, a0: np.ndarray,
              rng: np.random.Generator, provenance: list[dict], draws: ImpairmentDraws | None = None) -> Trace:
    model = scenario.model
    n = scenario.n_vehicles - 1
    steps = t.size
    t_ns = profile.t0_ns + np.round(t * NS_PER_S).astype(np.int64)
    gaps = states[:, 2::4]  # (steps, n)
    pos = np.empty((steps, n + 1))
    pos[:, 0] = states[:, 0]
    pos[:, 1:] = states[:, [0]] - np.cumsum(gaps + model.vehicle_length_m, axis=1)
    speed = np.column_stack([states[:, 1], states[:, 3::4]])
    accel = np.column_stack([a0, states[:, 4::4]])
    row_t_ns = np.tile(t_ns[:, None], (1, n + 1))
    if draws is not None:
        # What the sensors measured (and the controllers used); truth columns stay true.
        err = draws.meas_err
        gaps = gaps + err[:, 1:, 0]
        speed = speed + err[:, :, 1]
        accel = accel + err[:, :, 2]
        pos = pos + err[:, :, 3]
        row_t_ns = jittered_stamps(t_ns, draws.jitter_state_ns)
    if scenario.uncertainty.measurement_std_mps > 0:
        speed = speed + rng.normal(0.0, scenario.uncertainty.measurement_std_mps, speed.shape)
    ids = vehicle_ids(n + 1)
    nan_col = np.full((steps, 1), np.nan)
    false_col = np.zeros((steps, 1), dtype=bool)
    rx = np.column_stack([nan_col, u_rx])
    seq = np.column_stack([np.full((steps, 1), -1), seq_rx])
    # Sender of the message received: the predecessor, none for the leader or without a message.
    sender = np.tile(np.arange(-1, n, dtype=np.int16), (steps, 1))
    sender[:, 1:][np.isnan(u_rx)] = -1
    mrx = np.column_stack([np.full((steps, 1), -1), np.where(mode_msg, mode_rx, -1)])
    truth_mode = np.column_stack([np.full((steps, 1), -1), mode_rx])
    frame = pl.DataFrame(
        {
            "t_ns": row_t_ns.T.ravel(),
            "vehicle": np.repeat(np.arange(n + 1, dtype=np.int16), steps),
            "vehicle_id": np.repeat(np.array(ids), steps),
            "pos_m": pos.T.ravel(),
            "speed_mps": speed.T.ravel(),
            "accel_mps2": accel.T.ravel(),
            "gap_m": np.column_stack([nan_col, gaps]).T.ravel(),
            "v2v_u_rx_mps2": rx.T.ravel(),
            "v2i_mode_rx": mrx.T.ravel(),
            "mode_ref": np.tile(mode_ref, n + 1),
            "v2v_seq": seq.T.ravel(),
            "v2v_sender": sender.T.ravel(),
            "truth_v2v": np.column_stack([false_col, truth_v2v]).T.ravel(),
            "truth_v2i": np.column_stack([false_col, truth_v2i]).T.ravel(),
            "truth_u_mps2": u_true.T.ravel(),
            "truth_mode": truth_mode.T.ravel(),
            "truth_v2v_u_used_mps2": np.column_stack([nan_col, u_used]).T.ravel(),
        }
    ).with_columns(
        pl.col("gap_m").fill_nan(None),
        pl.col("v2v_u_rx_mps2").fill_nan(None),
        pl.col("truth_v2v_u_used_mps2").fill_nan(None),
        pl.when(pl.col("v2i_mode_rx") < 0).then(None).otherwise(pl.col("v2i_mode_rx"))
        .cast(pl.Int8).alias("v2i_mode_rx"),
        pl.when(pl.col("v2v_seq") < 0).then(None).otherwise(pl.col("v2v_seq"))
        .cast(pl.Int64).alias("v2v_seq"),
        pl.when(pl.col("v2v_sender") < 0).then(None).otherwise(pl.col("v2v_sender"))
        .cast(pl.Int16).alias("v2v_sender"),
        pl.when(pl.col("truth_mode") < 0).then(None).otherwise(pl.col("truth_mode"))
        .cast(pl.Int8).alias("truth_mode"),
    )
    sim_record = {
        "path": None,
        "producer": "forensic.simulator",
        "producer_version": __version__,
        "options": {
            "scenario": scenario.to_json(),
            "profile": profile.name,
            "seed": int(scenario.seed),
        },
        "rows": {"read": frame.height, "kept": frame.height, "rejected": {}},
        "integrity": ["simulated: no external evidence"],
    }
    end_s = float(t[-1])
    warnings = [
        {"source": f"scenario {scenario.name}", "location": f"attacks[{k}]", "count": 1,
         "message": f"the {a.channel}/{a.kind} attack starts at {a.start_s:g} s, after the end of the "
                    f"drive ({end_s:g} s): it never acts"}
        for k, a in enumerate(scenario.attacks) if a.start_s > end_s
    ]
    meta = new_metadata(
        ids,
        model.to_json(),
        provenance + [sim_record],
        warnings=warnings,
        attacks=[a.to_json() for a in scenario.attacks],
        extra={"simulation": _simulation_meta(scenario)},
    )
    if not scenario.impairments.is_clean:
        meta["platoon"]["v2v_loss_policy"] = scenario.impairments.v2v_loss_policy
    return Trace(frame, meta)


def _simulation_meta(scenario: Scenario) -> dict[str, Any]:
    """The metadata's ``simulation`` record (impairments only when some are active)."""
    out: dict[str, Any] = {"scenario": scenario.name, "rate_hz": scenario.rate_hz,
                           "paper_claim": scenario.paper_claim}
    if not scenario.impairments.is_clean:
        out["impairments"] = scenario.impairments.to_json()
    return out


def _stamp_receptions(trace: Trace, scenario: Scenario, draws: ImpairmentDraws, rx_from: np.ndarray,
                      truth_v2i: np.ndarray, mode_msg: np.ndarray, t_nom: np.ndarray) -> Trace:
    """Add the arrival stamps ``v2v_rx_t_ns``, ``v2i_rx_t_ns`` (int64, null without a message).

    A sender's message of sample ``j`` arrives at ``t_j + latency``; an injected one (FDI,
    replay, a forged mode command) at the sample that uses it. Each stamp carries its
    jitter and is kept in ``(t_{k-1}, t_k]`` of the receiver's own (jittered) state stamps:
    the controller of sample k had the message before that sample.
    """
    imp = scenario.impairments
    frame = trace.frame  # sorted by (vehicle, t_ns): rows vehicle * K + k
    n1 = scenario.n_vehicles
    K = frame.height // n1
    t_state = frame["t_ns"].to_numpy().reshape(n1, K).T[:, 1:]  # (K, n) followers' state stamps
    prev = np.vstack([np.full((1, n1 - 1), t_nom[0] - 1), t_state[:-1]])

    def stamps(sent: np.ndarray, latency_s: float, own: np.ndarray, jitter: np.ndarray, present: np.ndarray) -> np.ndarray:
        base = np.where(own, t_nom[np.maximum(sent, 0)] + s_to_ns(latency_s), t_nom[:, None])
        st = np.clip(base + jitter, prev + 1, t_state)
        return np.where(present, st, -1)

    u = frame["v2v_u_rx_mps2"].to_numpy().reshape(n1, K).T[:, 1:]
    v2v = stamps(draws.v2v_sent, imp.v2v_latency_s, rx_from & (draws.v2v_sent >= 0), draws.jitter_v2v_ns,
                 ~np.isnan(u))
    lag = draws.v2i_lag
    sent_i = np.broadcast_to((np.arange(K) - lag)[:, None], mode_msg.shape)
    v2i = stamps(sent_i, imp.v2i_latency_s, ~truth_v2i & (sent_i >= 0), draws.jitter_v2i_ns, mode_msg)
    none = np.full((K, 1), -1, dtype=np.int64)
    cols = {"v2v_rx_t_ns": np.hstack([none, v2v]), "v2i_rx_t_ns": np.hstack([none, v2i])}
    frame = frame.with_columns(
        *[pl.Series(name, arr.T.ravel()).cast(pl.Int64) for name, arr in cols.items()]
    ).with_columns(*[pl.when(pl.col(c) < 0).then(None).otherwise(pl.col(c)).alias(c) for c in cols])
    return Trace(frame, trace.meta)
