"""The platoon model of the paper: CACC followers with switched driving modes.

Follower ``i`` has the state ``z_i = [h_i, v_i, a_i]`` (headway to ``i-1`` in m, speed in
m/s, acceleration in m/s^2) and the control ``u_i`` (desired acceleration, m/s^2). The
augmented state ``zeta_i = [z_i; u_i]`` obeys eq. (single_aug) of the paper::

    d/dt zeta_i = A_alpha zeta_i + D_{theta alpha} zeta_{i-1} - H_alpha s_i + w_i

The leader is ``z_0 = [0, v_0, a_0]`` with ``u_0 = a_0``. Matrices follow eqs. (xi), (ui)
exactly; :func:`cacc_control_rate` is the hand derivation (Ploeg's CACC law) that the tests
check them against. Discretisation is exact (matrix exponential, zero-order hold), so a
result does not depend on the step, and any step length can be used (non-uniform samples).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.linalg import expm

from forensic.errors import ConfigError


def _three(values: Iterable[float]) -> tuple[float, float, float]:
    """Exactly three gains ``(k_p, k_d, k_dd)``.

    Raises:
        ValueError: not three values.
    """
    a, b, c = values
    return (a, b, c)


@dataclass(frozen=True)
class DrivingMode:
    """One operating mode of the platoon.

    Attributes:
        index: the mode number ``alpha`` broadcast by the infrastructure (1-based, as in
            the paper).
        name: a short name (``highway``, ``urban``).
        gains: controller gains ``k_alpha = [k_p, k_d, k_dd]`` (1/s^2, 1/s, dimensionless).
        time_headway_s: desired time headway ``T_alpha`` in s.
    """

    index: int
    name: str
    gains: tuple[float, float, float]
    time_headway_s: float

    def __post_init__(self) -> None:
        if self.index < 1:
            raise ConfigError(f"mode {self.name!r}: index must be >= 1, got {self.index}")
        if len(self.gains) != 3:
            raise ConfigError(f"mode {self.name!r}: gains must have 3 entries [kp, kd, kdd]")
        if not self.time_headway_s > 0:
            raise ConfigError(f"mode {self.name!r}: time_headway_s must be > 0")

    def to_json(self) -> dict:
        return {
            "index": self.index,
            "name": self.name,
            "gains": list(self.gains),
            "time_headway_s": self.time_headway_s,
        }


HIGHWAY = DrivingMode(1, "highway", (0.2, 1.0, 2.0), 0.5)
URBAN = DrivingMode(2, "urban", (0.2, 2.0, -0.6), 1.2)


@dataclass(frozen=True)
class PlatoonModel:
    """Parameters of a homogeneous platoon.

    Attributes:
        modes: the mode table, keyed by mode index (defaults: the paper's highway, urban).
        engine_time_constant_s: ``Sigma`` in s (paper: 0.1 s).
        standstill_m: standstill distance ``s_i`` in m (paper: silent; default 5 m).
        vehicle_length_m: vehicle length in m, used only to place positions
            (``gap_m`` is bumper to bumper).
    """

    modes: dict[int, DrivingMode] = field(default_factory=lambda: {1: HIGHWAY, 2: URBAN})
    engine_time_constant_s: float = 0.1
    standstill_m: float = 5.0
    vehicle_length_m: float = 4.5

    def __post_init__(self) -> None:
        if not self.modes:
            raise ConfigError("platoon model: the mode table is empty")
        for key, mode in self.modes.items():
            if key != mode.index:
                raise ConfigError(f"platoon model: mode key {key} != mode index {mode.index}")
        if not self.engine_time_constant_s > 0:
            raise ConfigError("platoon model: engine_time_constant_s must be > 0")
        if self.standstill_m < 0 or self.vehicle_length_m < 0:
            raise ConfigError("platoon model: standstill_m and vehicle_length_m must be >= 0")

    def mode(self, index: int) -> DrivingMode:
        """Return the mode with this index.

        Raises:
            ConfigError: the index is not in the mode table.
        """
        try:
            return self.modes[int(index)]
        except KeyError:
            raise ConfigError(
                f"mode {index} is not in the mode table {sorted(self.modes)}"
            ) from None

    def mode_by_name(self, name: str) -> DrivingMode:
        """Return the mode with this name (or numeric index as a string).

        Raises:
            ConfigError: no such mode.
        """
        for mode in self.modes.values():
            if mode.name == name or str(mode.index) == str(name):
                return mode
        names = ", ".join(m.name for m in self.modes.values())
        raise ConfigError(f"unknown mode {name!r}; known modes: {names}")

    def equilibrium_gap_m(self, speed_mps: float | np.ndarray, mode: int) -> float | np.ndarray:
        """Desired headway ``h_d = s + T_alpha v`` in m."""
        return self.standstill_m + self.mode(mode).time_headway_s * speed_mps

    def to_json(self) -> dict:
        return {
            "modes": [m.to_json() for m in self.modes.values()],
            "engine_time_constant_s": self.engine_time_constant_s,
            "standstill_m": self.standstill_m,
            "vehicle_length_m": self.vehicle_length_m,
        }

    @classmethod
    def from_json(cls, data: dict) -> PlatoonModel:
        """Build from :meth:`to_json` output.

        Raises:
            ConfigError: a field is missing or invalid.
        """
        try:
            modes = {
                int(m["index"]): DrivingMode(
                    int(m["index"]), str(m["name"]), _three(float(g) for g in m["gains"]),
                    float(m["time_headway_s"]),
                )
                for m in data["modes"]
            }
            return cls(
                modes=modes,
                engine_time_constant_s=float(data["engine_time_constant_s"]),
                standstill_m=float(data["standstill_m"]),
                vehicle_length_m=float(data.get("vehicle_length_m", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"platoon model: invalid or missing field ({err})") from None


@dataclass(frozen=True)
class FollowerMatrices:
    """Continuous-time matrices of one follower in one mode (eq. single_aug).

    Attributes:
        A: ``A_alpha`` (4, 4).
        D: ``D_{theta alpha}`` with ``theta = 1`` (4, 4); its last column carries
            ``u_{i-1} / T_alpha``.
        H: ``H_alpha`` (4,), multiplies the standstill distance ``s_i`` (with a minus sign).
    """

    A: np.ndarray
    D: np.ndarray
    H: np.ndarray


def follower_matrices(mode: DrivingMode, engine_time_constant_s: float) -> FollowerMatrices:
    """Build ``A_alpha``, ``D_{theta alpha}`` (theta = 1) and ``H_alpha`` of the paper."""
    kp, kd, kdd = mode.gains
    T = mode.time_headway_s
    sigma = engine_time_constant_s
    k = np.array([kp, kd, kdd])
    A3 = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / sigma]])
    B3 = np.array([0.0, 0.0, 1.0 / sigma])
    D3 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    Ac = (k / T) @ np.array([[1.0, -T, 0.0], [0.0, -1.0, -T], [0.0, 0.0, T / sigma - 1.0]])
    Dc = (k / T) @ np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    ku = 1.0 / T + kdd / sigma
    A = np.zeros((4, 4))
    A[:3, :3] = A3
    A[:3, 3] = B3
    A[3, :3] = Ac
    A[3, 3] = -ku
    D = np.zeros((4, 4))
    D[:3, :3] = D3
    D[3, :3] = Dc
    D[3, 3] = 1.0 / T
    H = np.array([0.0, 0.0, 0.0, kp / T])
    return FollowerMatrices(A, D, H)


def cacc_control_rate(
    mode: DrivingMode,
    engine_time_constant_s: float,
    standstill_m: float,
    z: np.ndarray,
    u: float,
    z_prev: np.ndarray,
    u_prev: float,
) -> float:
    """du_i/dt of Ploeg's CACC law, written out by hand (reference for tests).

    ``T du/dt = -u + kp e + kd de/dt + kdd d2e/dt2 + u_prev`` with the spacing error
    ``e = h - s - T v``, ``de/dt = v_prev - v - T a``, ``d2e/dt2 = a_prev - a - T da/dt``
    and the engine lag ``da/dt = (u - a) / Sigma``.
    """
    kp, kd, kdd = mode.gains
    T = mode.time_headway_s
    h, v, a = z
    _, v_prev, a_prev = z_prev
    da = (u - a) / engine_time_constant_s
    e = h - standstill_m - T * v
    de = v_prev - v - T * a
    dde = a_prev - a - T * da
    return (-u + kp * e + kd * de + kdd * dde + u_prev) / T


def discretize(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``dx/dt = A x + B w``.

    Args:
        A: (n, n) state matrix.
        B: (n, m) input matrix; inputs are held constant over the step.
        dt_s: step length in s (> 0).

    Returns:
        ``(Ad, Bd)`` of shapes (n, n) and (n, m): ``x[k+1] = Ad x[k] + Bd w[k]``.
    """
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt_s)
    return E[:n, :n], E[:n, n:]


@lru_cache(maxsize=256)
def _matrices_cached(mode: DrivingMode, sigma: float) -> FollowerMatrices:
    return follower_matrices(mode, sigma)


def matrices_for(model: PlatoonModel, mode_index: int) -> FollowerMatrices:
    """Cached :func:`follower_matrices` for a mode of ``model``."""
    return _matrices_cached(model.mode(mode_index), model.engine_time_constant_s)
