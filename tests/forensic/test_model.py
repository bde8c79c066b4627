"""Closed-form checks of the platoon model (eqs. xi, ui, single_aug) and its discretisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from forensic.errors import ConfigError
from forensic.model import (
    HIGHWAY,
    URBAN,
    DrivingMode,
    PlatoonModel,
    cacc_control_rate,
    discretize,
    follower_matrices,
    matrices_for,
)

SIGMA = 0.1
MODES = [HIGHWAY, URBAN]


def _ids(mode: DrivingMode) -> str:
    return mode.name


def _rate(mode: DrivingMode, s: float, zeta: np.ndarray, zeta_prev: np.ndarray) -> np.ndarray:
    """d zeta / dt from eq. (single_aug) with theta = 1 and no uncertainty."""
    M = follower_matrices(mode, SIGMA)
    return M.A @ zeta + M.D @ zeta_prev - M.H * s


def test_paper_parameters() -> None:
    assert HIGHWAY.index == 1 and HIGHWAY.gains == (0.2, 1.0, 2.0) and HIGHWAY.time_headway_s == 0.5
    assert URBAN.index == 2 and URBAN.gains == (0.2, 2.0, -0.6) and URBAN.time_headway_s == 1.2
    model = PlatoonModel()
    assert model.engine_time_constant_s == SIGMA
    assert model.mode(1) is HIGHWAY and model.mode_by_name("urban") is URBAN
    assert model.mode_by_name("2") is URBAN


@pytest.mark.parametrize("mode", MODES, ids=_ids)
@pytest.mark.parametrize("speed", [0.0, 7.5, 25.0, 33.3])
def test_equilibrium_is_a_fixed_point(mode: DrivingMode, speed: float) -> None:
    s = 5.0
    h = s + mode.time_headway_s * speed
    zeta = np.array([h, speed, 0.0, 0.0])
    for zeta_prev in (np.array([0.0, speed, 0.0, 0.0]), np.array([17.0, speed, 0.0, 0.0])):
        # The predecessor's own headway does not enter follower i's dynamics.
        np.testing.assert_allclose(_rate(mode, s, zeta, zeta_prev), 0.0, atol=1e-12)
    model = PlatoonModel(standstill_m=s)
    assert model.equilibrium_gap_m(speed, mode.index) == pytest.approx(h)


@pytest.mark.parametrize("mode", MODES, ids=_ids)
def test_equilibrium_of_the_wrong_headway_is_not_a_fixed_point(mode: DrivingMode) -> None:
    zeta = np.array([5.0 + mode.time_headway_s * 20.0 + 1.0, 20.0, 0.0, 0.0])
    rate = _rate(mode, 5.0, zeta, np.array([0.0, 20.0, 0.0, 0.0]))
    # One metre too far: only du/dt reacts, by kp / T per metre.
    np.testing.assert_allclose(rate[:3], 0.0, atol=1e-12)
    assert rate[3] == pytest.approx(mode.gains[0] / mode.time_headway_s)


@pytest.mark.parametrize("mode", MODES, ids=_ids)
def test_matrices_match_hand_derived_cacc_law(mode: DrivingMode) -> None:
    rng = np.random.default_rng(20240611)
    for _ in range(50):
        s = rng.uniform(0.0, 10.0)
        zeta = rng.normal(0.0, 5.0, 4)
        zeta_prev = rng.normal(0.0, 5.0, 4)
        h, v, a, u = zeta
        _, v_p, a_p, u_p = zeta_prev
        expected = np.array([
            v_p - v,  # dh/dt
            a,  # dv/dt
            (u - a) / SIGMA,  # da/dt: engine lag
            cacc_control_rate(mode, SIGMA, s, zeta[:3], u, zeta_prev[:3], u_p),
        ])
        np.testing.assert_allclose(_rate(mode, s, zeta, zeta_prev), expected, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("mode", MODES, ids=_ids)
def test_matrix_entries_of_the_paper(mode: DrivingMode) -> None:
    kp, kd, kdd = mode.gains
    T = mode.time_headway_s
    M = follower_matrices(mode, SIGMA)
    ku = 1.0 / T + kdd / SIGMA
    np.testing.assert_allclose(M.A[:3, :3], [[0, -1, 0], [0, 0, 1], [0, 0, -1 / SIGMA]])
    np.testing.assert_allclose(M.A[:3, 3], [0, 0, 1 / SIGMA])
    np.testing.assert_allclose(
        M.A[3], [kp / T, -kp - kd / T, -kd + kdd * (1 / SIGMA - 1 / T), -ku], rtol=1e-12
    )
    np.testing.assert_allclose(M.D[0], [0, 1, 0, 0])
    np.testing.assert_allclose(M.D[1:3], 0.0)
    np.testing.assert_allclose(M.D[3], [0, kd / T, kdd / T, 1 / T], rtol=1e-12)
    np.testing.assert_allclose(M.H, [0, 0, 0, kp / T], rtol=1e-12)


@pytest.mark.parametrize("mode", MODES, ids=_ids)
def test_closed_loop_eigenvalues(mode: DrivingMode) -> None:
    """det(sI - A_alpha) = (T s + 1)(Sigma s^3 + (1 + kdd) s^2 + kd s + kp) / (T Sigma).

    Derived by hand from the CACC law with the predecessor at rest: the spacing policy
    contributes the pole -1/T, the engine lag and PD(D) gains the cubic.
    """
    kp, kd, kdd = mode.gains
    T = mode.time_headway_s
    eig = np.sort_complex(np.linalg.eigvals(follower_matrices(mode, SIGMA).A))
    expected = np.sort_complex(np.concatenate(([-1.0 / T], np.roots([SIGMA, 1.0 + kdd, kd, kp]))))
    np.testing.assert_allclose(eig, expected, rtol=1e-9, atol=1e-12)
    assert eig.real.max() < 0  # Hurwitz in both modes
    # The characteristic polynomial itself.
    np.testing.assert_allclose(
        np.poly(follower_matrices(mode, SIGMA).A),
        np.polymul([T, 1.0], [SIGMA, 1.0 + kdd, kd, kp]) / (T * SIGMA),
        rtol=1e-9,
        atol=1e-12,
    )


def test_matrices_for_is_cached_and_equal() -> None:
    model = PlatoonModel()
    a = matrices_for(model, 2)
    assert a is matrices_for(model, 2)
    np.testing.assert_array_equal(a.A, follower_matrices(URBAN, SIGMA).A)
    with pytest.raises(ConfigError, match="mode 3"):
        matrices_for(model, 3)


def _random_stable_system(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    A = rng.normal(0.0, 1.0, (n, n))
    A -= (np.linalg.eigvals(A).real.max() + 0.5) * np.eye(n)
    return A, rng.normal(0.0, 1.0, (n, m))


def test_discretize_matches_solve_ivp() -> None:
    rng = np.random.default_rng(7)
    A, B = _random_stable_system(rng, 5, 2)
    x0 = rng.normal(0.0, 1.0, 5)
    w = rng.normal(0.0, 1.0, 2)
    for dt in (0.01, 0.1, 0.7):
        Ad, Bd = discretize(A, B, dt)
        ref = solve_ivp(lambda _t, x: A @ x + B @ w, (0.0, dt), x0, method="DOP853",
                        rtol=1e-12, atol=1e-14).y[:, -1]
        np.testing.assert_allclose(Ad @ x0 + Bd @ w, ref, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(Ad, expm(A * dt), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("mode", MODES, ids=_ids)
def test_discretize_follower_matches_rk4(mode: DrivingMode) -> None:
    """One 0.1 s step of a follower behind a predecessor with constant inputs vs fine RK4."""
    rng = np.random.default_rng(11)
    M = follower_matrices(mode, SIGMA)
    s = 5.0
    zeta = np.array([12.0, 20.0, 0.3, -0.2]) + rng.normal(0.0, 0.5, 4)
    zeta_prev = np.array([0.0, 21.0, 0.5, 0.4])  # held over the step (ZOH input)
    Ad, Bd = discretize(M.A, np.column_stack([M.D @ zeta_prev - M.H * s]), 0.1)
    exact = Ad @ zeta + Bd[:, 0]

    def f(z: np.ndarray) -> np.ndarray:
        return M.A @ z + M.D @ zeta_prev - M.H * s

    z = zeta.copy()
    h = 0.1 / 400
    for _ in range(400):
        k1 = f(z)
        k2 = f(z + h / 2 * k1)
        k3 = f(z + h / 2 * k2)
        k4 = f(z + h * k3)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(exact, z, rtol=1e-10, atol=1e-10)


def test_discretize_non_uniform_steps_compose() -> None:
    rng = np.random.default_rng(3)
    A, B = _random_stable_system(rng, 4, 3)
    Ad, Bd = discretize(A, B, 0.2)
    # Two half steps equal one full step.
    Ah, Bh = discretize(A, B, 0.1)
    np.testing.assert_allclose(Ah @ Ah, Ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Ah @ Bh + Bh, Bd, rtol=1e-12, atol=1e-14)
    # Two unequal steps with the same held input equal their sum.
    A1, B1 = discretize(A, B, 0.07)
    A2, B2 = discretize(A, B, 0.13)
    np.testing.assert_allclose(A2 @ A1, Ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(A2 @ B1 + B2, Bd, rtol=1e-12, atol=1e-14)


def test_discretize_shapes_and_zero_step() -> None:
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    Ad, Bd = discretize(A, B, 0.5)
    # Double integrator: closed form.
    np.testing.assert_allclose(Ad, [[1.0, 0.5], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(Bd, [[0.125], [0.5]], atol=1e-15)
    Ad0, Bd0 = discretize(A, B, 0.0)
    np.testing.assert_array_equal(Ad0, np.eye(2))
    np.testing.assert_array_equal(Bd0, np.zeros((2, 1)))


def test_model_json_round_trip_and_validation() -> None:
    model = PlatoonModel(standstill_m=3.0, vehicle_length_m=4.0)
    again = PlatoonModel.from_json(model.to_json())
    assert again == model
    data = model.to_json()
    del data["engine_time_constant_s"]
    with pytest.raises(ConfigError, match="invalid or missing field"):
        PlatoonModel.from_json(data)
    with pytest.raises(ConfigError, match="mode table is empty"):
        PlatoonModel.from_json(model.to_json() | {"modes": []})
    with pytest.raises(ConfigError, match="time_headway_s"):
        DrivingMode(1, "bad", (0.2, 1.0, 2.0), 0.0)
    with pytest.raises(ConfigError, match="mode key"):
        PlatoonModel(modes={2: HIGHWAY})
    with pytest.raises(ConfigError, match="unknown mode 'rural'"):
        PlatoonModel().mode_by_name("rural")
