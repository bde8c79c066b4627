"""The simulator: steady state, an independent reference integration, step independence,
determinism and the shape of the trace it produces."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import polars as pl
import pytest

from forensic.attacks import Attack
from forensic.model import HIGHWAY, URBAN, PlatoonModel, cacc_control_rate
from forensic.profiles import LeaderProfile, builtin_profile, highway_profile
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate, vehicle_ids
from forensic.trace import CONTRACT_COLUMNS, OPTIONAL_COLUMNS, validate_frame

NO_NOISE = Uncertainty(std=0.0)


def _piecewise_linear_profile(seed: int, duration_s: float, knot_s: float = 1.0) -> LeaderProfile:
    """A random leader drive, linear between knots on a grid every sample grid contains,
    so the leader acceleration is constant over each step and ZOH is exact."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s + knot_s, knot_s)
    v = np.clip(22.0 + np.cumsum(rng.normal(0.0, 0.8, t.size)), 12.0, 32.0)
    return LeaderProfile("piecewise-linear", t, v)


def _by_vehicle(frame: pl.DataFrame, column: str) -> np.ndarray:
    """(n_vehicles, steps) array of one column."""
    n = frame["vehicle"].n_unique()
    return frame.sort(["vehicle", "t_ns"])[column].to_numpy().reshape(n, -1)


@pytest.mark.parametrize("mode", [HIGHWAY, URBAN], ids=lambda m: m.name)
def test_steady_state_is_the_spacing_policy(mode) -> None:
    """A leader that changes speed and then holds it: every follower settles at h = s + T v."""
    v_end = 25.0
    profile = LeaderProfile("ramp", np.array([0.0, 2.0, 6.0, 400.0]), np.array([20.0, 20.0, v_end, v_end]))
    sc = Scenario("ss", "", n_vehicles=4, profile="highway", mode=mode.index, duration_s=300.0,
                  rate_hz=5.0, uncertainty=NO_NOISE)
    frame = simulate(sc, profile).frame
    last = frame.filter(pl.col("t_ns") == frame["t_ns"].max()).sort("vehicle")
    followers = last.filter(pl.col("vehicle") > 0)
    h_eq = sc.model.standstill_m + mode.time_headway_s * v_end
    np.testing.assert_allclose(followers["gap_m"].to_numpy(), h_eq, atol=1e-5)
    np.testing.assert_allclose(followers["speed_mps"].to_numpy(), v_end, atol=1e-6)
    np.testing.assert_allclose(followers["accel_mps2"].to_numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(followers["truth_u_mps2"].to_numpy(), 0.0, atol=1e-6)
    # Mid-ramp the platoon is not at the equilibrium of the leader's final speed.
    mid = frame.filter((pl.col("t_ns") == 6_000_000_000) & (pl.col("vehicle") == 3))
    assert abs(mid["gap_m"][0] - h_eq) > 0.5


def test_constant_leader_keeps_the_equilibrium_exactly() -> None:
    profile = LeaderProfile("const", np.array([0.0, 100.0]), np.array([18.0, 18.0]))
    sc = Scenario("c", "", n_vehicles=6, mode=2, duration_s=20.0, uncertainty=NO_NOISE)
    frame = simulate(sc, profile).frame
    followers = frame.filter(pl.col("vehicle") > 0)
    np.testing.assert_allclose(followers["gap_m"].to_numpy(), 5.0 + 1.2 * 18.0, atol=1e-9)
    np.testing.assert_allclose(followers["speed_mps"].to_numpy(), 18.0, atol=1e-9)
    np.testing.assert_allclose(followers["accel_mps2"].to_numpy(), 0.0, atol=1e-9)


def _reference_platoon(sc: Scenario, profile: LeaderProfile, used_value, mode_of) -> dict[str, np.ndarray]:
    """Fine RK4 of the platoon written from the hand-derived CACC law, independent of
    forensic.model's matrices and forensic.simulator's assembly.

    Args:
        used_value: (i, t, true u_{i-1}) -> the V2V value follower i's controller uses.
        mode_of: (i, t) -> the mode follower i runs.
    """
    model = sc.model
    sigma, s = model.engine_time_constant_s, model.standstill_m
    n = sc.n_vehicles - 1
    dt = 1.0 / sc.rate_hz
    steps = int(round(sc.duration_s * sc.rate_hz)) + 1
    sub = 40
    h = dt / sub
    t = np.arange(steps) * dt
    v_knots = profile.speed_at(t)
    a0 = np.append(np.diff(v_knots) / dt, 0.0)  # exact slope: knots are on the grid

    def deriv(X: np.ndarray, a_lead: float, tk: float) -> np.ndarray:
        dX = np.empty_like(X)
        dX[0] = X[1]
        dX[1] = a_lead
        prev_z = np.array([0.0, X[1], a_lead])
        prev_u = a_lead
        for i in range(1, n + 1):
            o = 2 + 4 * (i - 1)
            hh, v, a, u = X[o:o + 4]
            mode = model.mode(mode_of(i, tk))
            dX[o] = prev_z[1] - v
            dX[o + 1] = a
            dX[o + 2] = (u - a) / sigma
            dX[o + 3] = cacc_control_rate(mode, sigma, s, np.array([hh, v, a]), u, prev_z,
                                          used_value(i, tk, prev_u))
            prev_z, prev_u = np.array([hh, v, a]), u
        return dX

    X = np.zeros(2 + 4 * n)
    X[1] = v_knots[0]
    for i in range(1, n + 1):
        o = 2 + 4 * (i - 1)
        X[o:o + 4] = (s + model.mode(mode_of(i, 0.0)).time_headway_s * v_knots[0], v_knots[0], 0, 0)
    out = np.empty((steps, X.size))
    for k in range(steps):
        out[k] = X
        if k == steps - 1:
            break
        for _ in range(sub):
            k1 = deriv(X, a0[k], t[k])
            k2 = deriv(X + h / 2 * k1, a0[k], t[k])
            k3 = deriv(X + h / 2 * k2, a0[k], t[k])
            k4 = deriv(X + h * k3, a0[k], t[k])
            X = X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return {"gap": out[:, 2::4].T, "speed": out[:, 3::4].T, "accel": out[:, 4::4].T,
            "u": out[:, 5::4].T, "x0": out[:, 0], "v0": out[:, 1]}


def test_simulator_matches_reference_integration_with_attacks() -> None:
    """Exact ZOH platoon vs a fine RK4 of the hand-written law, with a V2I FDI, a V2V
    fdi-offset that ends and a link cut."""
    attacks = (
        Attack("v2i", "fdi", (2,), 3.0, mode=2),
        Attack("v2v", "fdi-offset", (3,), 2.0, end_s=5.0, value=0.8),
        Attack("v2v", "dos-cut", (1,), 4.0, end_s=6.0),
    )
    sc = Scenario("ref", "", n_vehicles=4, mode=1, duration_s=8.0, rate_hz=10.0,
                  attacks=attacks, uncertainty=NO_NOISE)
    profile = _piecewise_linear_profile(5, 10.0)

    def used_value(i: int, t: float, u_prev: float) -> float:
        if i == 3 and 2.0 - 1e-9 <= t < 5.0 - 1e-9:
            return u_prev + 0.8
        if i == 1 and 4.0 - 1e-9 <= t < 6.0 - 1e-9:
            return 0.0
        return u_prev

    def mode_of(i: int, t: float) -> int:
        return 2 if i == 2 and t >= 3.0 - 1e-9 else 1

    ref = _reference_platoon(sc, profile, used_value, mode_of)
    frame = simulate(sc, profile).frame
    fol = frame.filter(pl.col("vehicle") > 0)
    np.testing.assert_allclose(_by_vehicle(fol, "gap_m"), ref["gap"], atol=1e-8)
    np.testing.assert_allclose(_by_vehicle(fol, "speed_mps"), ref["speed"], atol=1e-8)
    np.testing.assert_allclose(_by_vehicle(fol, "accel_mps2"), ref["accel"], atol=1e-8)
    np.testing.assert_allclose(_by_vehicle(fol, "truth_u_mps2"), ref["u"], atol=1e-8)
    lead = frame.filter(pl.col("vehicle") == 0)
    np.testing.assert_allclose(lead["pos_m"].to_numpy(), ref["x0"], atol=1e-8)
    np.testing.assert_allclose(lead["speed_mps"].to_numpy(), ref["v0"], atol=1e-12)
    # The attacks do something: vehicle 2 ends up near the urban spacing, not the highway one.
    assert _by_vehicle(fol, "gap_m")[1, -1] - ref["gap"][0, -1] > 3.0


@pytest.mark.parametrize("noise", [NO_NOISE, Uncertainty(std=1.0, hold_s=0.1)], ids=["no-noise", "held-noise"])
def test_result_does_not_depend_on_the_step(noise: Uncertainty) -> None:
    """10 Hz vs 50 Hz at the common times (ZOH exact: leader linear between 10 Hz samples,
    step-independent attacks, and a disturbance held 0.1 s)."""
    attacks = (
        Attack("v2i", "fdi", (4,), 3.0, mode=2),
        Attack("v2v", "fdi", (2,), 2.0, end_s=4.0, value=-1.0),
        Attack("v2v", "fdi-offset", (5,), 1.5, value=0.5),
        Attack("v2v", "dos-cut", (3,), 5.0),
    )
    sc = Scenario("step", "", n_vehicles=6, mode=1, duration_s=8.0, attacks=attacks,
                  uncertainty=noise, seed=4)
    profile = _piecewise_linear_profile(9, 10.0, knot_s=0.1)
    slow = simulate(sc.with_options(rate_hz=10.0), profile).frame
    fast = simulate(sc.with_options(rate_hz=50.0), profile).frame
    common = fast.filter(pl.col("t_ns").is_in(slow["t_ns"].unique().implode()))
    assert common.height == slow.height
    for col in ("pos_m", "speed_mps", "accel_mps2", "gap_m", "truth_u_mps2", "truth_v2v_u_used_mps2"):
        a = slow[col].to_numpy().astype(float)
        b = common[col].to_numpy().astype(float)
        np.testing.assert_allclose(b, a, atol=1e-6, err_msg=col)
    for col in ("truth_v2v", "truth_v2i", "truth_mode", "v2i_mode_rx"):
        assert common[col].equals(slow[col]), col


def test_same_seed_same_frame_different_seed_different() -> None:
    sc = Scenario("det", "", n_vehicles=5, duration_s=5.0,
                  uncertainty=Uncertainty(std=1.0, measurement_std_mps=0.05), seed=42,
                  attacks=(Attack("v2v", "replay", (2,), 3.0, window_s=2.0),))
    profile = highway_profile(10.0)
    a = simulate(sc, profile)
    b = simulate(sc, profile)
    assert a.frame.equals(b.frame)
    assert a.meta == b.meta
    c = simulate(sc, profile, seed=43)
    assert not c.frame.equals(a.frame)
    assert c.meta["provenance"][-1]["options"]["seed"] == 43
    diff = np.abs(a.frame["speed_mps"].to_numpy() - c.frame["speed_mps"].to_numpy())
    assert diff.max() > 1e-3
    # The leader's drive is not random.
    lead = pl.col("vehicle") == 0
    np.testing.assert_array_equal(a.frame.filter(lead)["pos_m"], c.frame.filter(lead)["pos_m"])


def test_uncertainty_is_clipped_to_a_fraction_of_speed() -> None:
    """A huge std is clipped at 5 % of speed per draw: the run stays close to nominal."""
    profile = LeaderProfile("const", np.array([0.0, 100.0]), np.array([20.0, 20.0]))
    base = Scenario("u", "", n_vehicles=3, duration_s=10.0, uncertainty=NO_NOISE)
    nominal = simulate(base, profile).frame
    wild = simulate(replace(base, uncertainty=Uncertainty(std=1e6), seed=1), profile).frame
    dv = np.abs(wild["speed_mps"].to_numpy() - nominal["speed_mps"].to_numpy())
    assert 0 < dv.max() < 0.05 * 20.0 * 10.0  # at most 1 m/s^2 integrated over 10 s
    assert np.isfinite(wild["gap_m"].drop_nulls().to_numpy()).all()


def test_trace_shape_and_kinematics() -> None:
    sc = Scenario("shape", "", n_vehicles=5, profile="urban", mode=2, duration_s=3.0, rate_hz=10.0)
    profile = builtin_profile("urban", sc.duration_s)
    trace = simulate(sc, profile, seed=3)
    frame = trace.frame
    validate_frame(frame, "simulated")
    # A simulation's payload is the control: none of the version-2 payload columns.
    simulated = [c for c in OPTIONAL_COLUMNS if c in ("v2v_seq", "v2v_sender") or c.startswith("truth_")]
    assert frame.columns == list(CONTRACT_COLUMNS) + simulated
    for name in list(CONTRACT_COLUMNS) + simulated:
        assert frame.schema[name] == {**CONTRACT_COLUMNS, **OPTIONAL_COLUMNS}[name], name
    assert frame.height == 5 * 31
    assert frame.equals(frame.sort(["vehicle", "t_ns"]))
    assert trace.vehicle_ids == vehicle_ids(5) == ["cav-00", "cav-01", "cav-02", "cav-03", "cav-04"]
    t = _by_vehicle(frame, "t_ns")
    np.testing.assert_array_equal(t[0], np.arange(31) * 100_000_000)
    # Bumper-to-bumper gaps: pos_{i-1} - pos_i - length.
    pos = _by_vehicle(frame, "pos_m")
    gap = _by_vehicle(frame.filter(pl.col("vehicle") > 0), "gap_m")
    np.testing.assert_allclose(pos[:-1] - pos[1:] - sc.model.vehicle_length_m, gap, atol=1e-9)
    # Leader: no gap, no V2V, no mode message; u_0 = a_0.
    lead = frame.filter(pl.col("vehicle") == 0)
    for col in ("gap_m", "v2v_u_rx_mps2", "v2i_mode_rx", "v2v_seq", "v2v_sender", "truth_mode",
                "truth_v2v_u_used_mps2"):
        assert lead[col].null_count() == lead.height, col
    np.testing.assert_array_equal(lead["truth_u_mps2"], lead["accel_mps2"])
    # Nominal V2V: each follower receives its predecessor's true control, with the sender's
    # sample counter as sequence number.
    u = _by_vehicle(frame, "truth_u_mps2")
    rx = _by_vehicle(frame, "v2v_u_rx_mps2")
    np.testing.assert_array_equal(rx[1:], u[:-1])
    np.testing.assert_array_equal(_by_vehicle(frame, "v2v_seq")[1:], np.tile(np.arange(31), (4, 1)))
    np.testing.assert_array_equal(_by_vehicle(frame, "v2v_sender")[1:, 0], [0, 1, 2, 3])
    assert frame.filter(pl.col("vehicle") > 0)["v2i_mode_rx"].to_list() == [2] * (4 * 31)
    assert not frame["truth_v2v"].any() and not frame["truth_v2i"].any()
    sim = trace.meta["simulation"]
    assert sim["scenario"] == "shape" and sim["rate_hz"] == 10.0
    assert trace.meta["platoon"]["model"] == PlatoonModel().to_json()
    assert trace.meta["attacks"] == []
