"""The platoon model of the paper: CACC followers with switched driving modes.

Follower ``i`` has the state ``z_i = [h_i, v_i, a_i]`` (headway to ``i-1`` in m, speed in
m/s, acceleration in m/s^2) and the control ``u_i`` (desired acceleration, m/s^2). The
augmented state ``zeta_i = [z_i; u_i]`` obeys eq. (single_aug) of the paper::

    d/dt zeta_i = A_alpha zeta_i + D_{theta alpha} zeta_{i-1} - H_alpha s_i + w_i

The leader is ``z_0 = [0, v_0, a_0]`` with ``u_0 = a_0``. Matrices follow eqs. (xi), (ui)
exactly; :func:`cacc_control_rate` is the hand derivation (Ploeg's CACC law) that the tests
check them against.

Beyond the paper, each mode may carry the V2V feed-forward coefficients of an identified
law (``ff_u`` on the predecessor's control, ``ff_a`` on its acceleration) and its own law
time constant ``tau``::

    tau du/dt = -u + kp e + kd de/dt + kdd d2e/dt2 + ff_u u_prev + ff_a a_prev

(the paper: ``ff_u = 1``, ``ff_a = 0``, ``tau = T``; an ACC without V2V: ``ff_u = ff_a = 0``),
and a platoon may be heterogeneous: :attr:`PlatoonModel.followers` gives a follower its own
modes, engine lag and standstill distance (:meth:`PlatoonModel.for_follower`). Discretisation is exact (matrix exponential, zero-order hold), so a
result does not depend on the step, and any step length can be used (non-uniform samples).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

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
        ff_u: coefficient of the predecessor's control ``u_{i-1}`` (V2V) in the law (paper: 1).
        ff_a: coefficient of the predecessor's acceleration ``a_{i-1}`` fed forward on top
            of the ``k_dd`` term (paper: 0).
        law_time_constant_s: the law's time constant ``tau`` in s (None: ``T_alpha``, the
            paper's law).
    """

    index: int
    name: str
    gains: tuple[float, float, float]
    time_headway_s: float
    ff_u: float = 1.0
    ff_a: float = 0.0
    law_time_constant_s: float | None = None

    def __post_init__(self) -> None:
        if self.index < 1:
            raise ConfigError(f"mode {self.name!r}: index must be >= 1, got {self.index}")
        if len(self.gains) != 3:
            raise ConfigError(f"mode {self.name!r}: gains must have 3 entries [kp, kd, kdd]")
        if not self.time_headway_s > 0:
            raise ConfigError(f"mode {self.name!r}: time_headway_s must be > 0")
        values = (*self.gains, self.time_headway_s, self.ff_u, self.ff_a)
        if not all(np.isfinite(x) for x in values):
            raise ConfigError(f"mode {self.name!r}: gains, time_headway_s, ff_u and ff_a must be finite")
        tau = self.law_time_constant_s
        if tau is not None and not (np.isfinite(tau) and tau > 0):
            raise ConfigError(f"mode {self.name!r}: law_time_constant_s must be > 0 (or absent)")

    @property
    def law_tau_s(self) -> float:
        """The law's time constant ``tau`` in s (``T_alpha`` unless set)."""
        return self.time_headway_s if self.law_time_constant_s is None else self.law_time_constant_s

    @property
    def is_paper_law(self) -> bool:
        """The paper's CACC law: ``ff_u = 1``, ``ff_a = 0``, ``tau = T_alpha``."""
        return self.ff_u == 1.0 and self.ff_a == 0.0 and self.law_time_constant_s is None

    def to_json(self) -> dict:
        out: dict = {
            "index": self.index,
            "name": self.name,
            "gains": list(self.gains),
            "time_headway_s": self.time_headway_s,
        }
        # The paper's law writes the JSON it always wrote; the extensions only when used.
        if self.ff_u != 1.0:
            out["ff_u"] = self.ff_u
        if self.ff_a != 0.0:
            out["ff_a"] = self.ff_a
        if self.law_time_constant_s is not None:
            out["law_time_constant_s"] = self.law_time_constant_s
        return out

    @classmethod
    def from_json(cls, m: dict) -> DrivingMode:
        """Build from :meth:`to_json` output (KeyError, TypeError, ValueError on bad fields)."""
        tau = m.get("law_time_constant_s")
        return cls(int(m["index"]), str(m["name"]), _three(float(g) for g in m["gains"]),
                   float(m["time_headway_s"]), float(m.get("ff_u", 1.0)), float(m.get("ff_a", 0.0)),
                   None if tau is None else float(tau))


HIGHWAY = DrivingMode(1, "highway", (0.2, 1.0, 2.0), 0.5)
URBAN = DrivingMode(2, "urban", (0.2, 2.0, -0.6), 1.2)


def _modes_from_json(items: Iterable[dict]) -> dict[int, DrivingMode]:
    return {int(m["index"]): DrivingMode.from_json(m) for m in items}


def _check_modes(modes: dict[int, DrivingMode], where: str) -> None:
    if not modes:
        raise ConfigError(f"{where}: the mode table is empty")
    for key, mode in modes.items():
        if key != mode.index:
            raise ConfigError(f"{where}: mode key {key} != mode index {mode.index}")


@dataclass(frozen=True)
class FollowerModel:
    """One follower's own law in a heterogeneous platoon.

    Attributes:
        modes: its mode table (the same mode indices as the platoon's).
        engine_time_constant_s: its engine lag ``Sigma_i`` in s.
        standstill_m: its standstill distance ``s_i`` in m.
        model_error_mps2: the standard deviation of the law's equation error on the
            segment it was identified on, beyond the log's noise, m/s^2 (what the law does
            not explain, as the noise-aware detector sees it, :mod:`forensic.model_uncertainty`);
            the detector takes it as model uncertainty in its thresholds. None: none stated
            (0: stated, and the noise explains the whole error).
        model_error_lag1: its lag-one correlation per grid sample (in [0, 1)).
    """

    modes: dict[int, DrivingMode]
    engine_time_constant_s: float
    standstill_m: float
    model_error_mps2: float | None = None
    model_error_lag1: float = 0.0

    def __post_init__(self) -> None:
        _check_modes(self.modes, "follower model")
        if not (np.isfinite(self.engine_time_constant_s) and self.engine_time_constant_s > 0):
            raise ConfigError("follower model: engine_time_constant_s must be > 0")
        if not (np.isfinite(self.standstill_m) and self.standstill_m >= 0):
            raise ConfigError("follower model: standstill_m must be >= 0")
        if self.model_error_mps2 is not None and not (np.isfinite(self.model_error_mps2) and self.model_error_mps2 >= 0):
            raise ConfigError("follower model: model_error.std_mps2 must be >= 0")
        if not (np.isfinite(self.model_error_lag1) and 0 <= self.model_error_lag1 < 1):
            raise ConfigError("follower model: model_error.lag1 must be in [0, 1)")

    def to_json(self) -> dict:
        out: dict = {
            "modes": [m.to_json() for m in self.modes.values()],
            "engine_time_constant_s": self.engine_time_constant_s,
            "standstill_m": self.standstill_m,
        }
        if self.model_error_mps2 is not None:  # written only when stated: older files keep their bytes
            out["model_error"] = {"std_mps2": self.model_error_mps2, "lag1": self.model_error_lag1}
        return out


@dataclass(frozen=True)
class PlatoonModel:
    """Parameters of a platoon: homogeneous unless :attr:`followers` says otherwise.

    Attributes:
        modes: the mode table, keyed by mode index (defaults: the paper's highway, urban).
        engine_time_constant_s: ``Sigma`` in s (paper: 0.1 s).
        standstill_m: standstill distance ``s_i`` in m (paper: silent; default 5 m).
        vehicle_length_m: vehicle length in m, used only to place positions
            (``gap_m`` is bumper to bumper).
        followers: follower index (1-based) -> that follower's own law; a follower not
            listed runs the platoon's (``modes``, ``engine_time_constant_s``, ``standstill_m``).
    """

    modes: dict[int, DrivingMode] = field(default_factory=lambda: {1: HIGHWAY, 2: URBAN})
    engine_time_constant_s: float = 0.1
    standstill_m: float = 5.0
    vehicle_length_m: float = 4.5
    followers: dict[int, FollowerModel] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_modes(self.modes, "platoon model")
        if not self.engine_time_constant_s > 0:
            raise ConfigError("platoon model: engine_time_constant_s must be > 0")
        if self.standstill_m < 0 or self.vehicle_length_m < 0:
            raise ConfigError("platoon model: standstill_m and vehicle_length_m must be >= 0")
        for i, f in self.followers.items():
            if not isinstance(i, int) or isinstance(i, bool) or i < 1:
                raise ConfigError(f"platoon model: follower index {i!r} must be an integer >= 1")
            if sorted(f.modes) != sorted(self.modes):
                raise ConfigError(f"platoon model: follower {i} has modes {sorted(f.modes)}, "
                                  f"the platoon {sorted(self.modes)}")

    @property
    def is_homogeneous(self) -> bool:
        """Every follower runs the platoon's law (no entry of :attr:`followers` differs)."""
        return all(self.for_follower(i) == self.for_follower(0) for i in self.followers)

    def for_follower(self, i: int) -> PlatoonModel:
        """The homogeneous model of follower ``i`` (1-based): its modes, engine lag and
        standstill distance (the platoon's when it has no entry)."""
        f = self.followers.get(int(i))
        if f is None:
            if not self.followers:
                return self
            return PlatoonModel(self.modes, self.engine_time_constant_s, self.standstill_m,
                                self.vehicle_length_m)
        return PlatoonModel(f.modes, f.engine_time_constant_s, f.standstill_m, self.vehicle_length_m)

    def model_error(self, i: int) -> tuple[float, float]:
        """Follower ``i``'s stated model uncertainty ``(std m/s^2, lag-one correlation)``
        (:attr:`FollowerModel.model_error_mps2`; ``(0, 0)`` when none is stated)."""
        f = self.followers.get(int(i))
        return (0.0, 0.0) if f is None or f.model_error_mps2 is None else (f.model_error_mps2, f.model_error_lag1)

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
        out: dict = {
            "modes": [m.to_json() for m in self.modes.values()],
            "engine_time_constant_s": self.engine_time_constant_s,
            "standstill_m": self.standstill_m,
            "vehicle_length_m": self.vehicle_length_m,
        }
        if self.followers:
            out["followers"] = {str(i): self.followers[i].to_json() for i in sorted(self.followers)}
        return out

    @classmethod
    def from_json(cls, data: dict) -> PlatoonModel:
        """Build from :meth:`to_json` output.

        Raises:
            ConfigError: a field is missing or invalid.
        """
        where = "platoon model"
        try:
            platoon_modes = _modes_from_json(data["modes"])
            followers = {}
            raw = data.get("followers") or {}
            if not isinstance(raw, dict):
                raise ConfigError("platoon model: followers must be an object {index: follower model}")
            for key, f in raw.items():
                where = f"platoon model: followers.{key}"
                if not str(key).isdigit():
                    raise ConfigError(f"{where}: the follower index must be an integer >= 1")
                me = f.get("model_error") or {}
                modes = _modes_from_json(f["modes"])
                try:
                    followers[int(key)] = FollowerModel(modes, float(f["engine_time_constant_s"]),
                                                        float(f["standstill_m"]),
                                                        None if "std_mps2" not in me else float(me["std_mps2"]),
                                                        float(me.get("lag1", 0.0)))
                except ConfigError as bad:
                    raise ConfigError(f"{where}: {bad}") from None
            where = "platoon model"
            return cls(
                modes=platoon_modes,
                engine_time_constant_s=float(data["engine_time_constant_s"]),
                standstill_m=float(data["standstill_m"]),
                vehicle_length_m=float(data.get("vehicle_length_m", 0.0)),
                followers=followers,
            )
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"{where}: invalid or missing field ({err})") from None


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
    """Build ``A_alpha``, ``D_{theta alpha}`` (theta = 1) and ``H_alpha`` of the paper.

    With the extensions of :class:`DrivingMode` (``ff_u``, ``ff_a``, ``tau``) the last row
    is the law ``tau du/dt = -u + kp e + kd de + kdd dde + ff_u u_prev + ff_a a_prev``; the
    paper's law gives exactly (bit for bit) the matrices it always gave.
    """
    kp, kd, kdd = mode.gains
    T = mode.time_headway_s
    tau = mode.law_tau_s
    sigma = engine_time_constant_s
    k = np.array([kp, kd, kdd])
    A3 = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / sigma]])
    B3 = np.array([0.0, 0.0, 1.0 / sigma])
    D3 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    Ac = (k / tau) @ np.array([[1.0, -T, 0.0], [0.0, -1.0, -T], [0.0, 0.0, T / sigma - 1.0]])
    Dc = (k / tau) @ np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    if mode.ff_a != 0.0:
        Dc[2] += mode.ff_a / tau
    ku = 1.0 / tau + kdd * (T / tau) / sigma if tau != T else 1.0 / T + kdd / sigma
    A = np.zeros((4, 4))
    A[:3, :3] = A3
    A[:3, 3] = B3
    A[3, :3] = Ac
    A[3, 3] = -ku
    D = np.zeros((4, 4))
    D[:3, :3] = D3
    D[3, :3] = Dc
    D[3, 3] = 1.0 / T if mode.is_paper_law else mode.ff_u / tau
    H = np.array([0.0, 0.0, 0.0, kp / tau])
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

    ``tau du/dt = -u + kp e + kd de/dt + kdd d2e/dt2 + ff_u u_prev + ff_a a_prev`` (the
    paper: ``tau = T``, ``ff_u = 1``, ``ff_a = 0``) with the spacing error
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
    return (-u + kp * e + kd * de + kdd * dde + mode.ff_u * u_prev + mode.ff_a * a_prev) / mode.law_tau_s


def discretize(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``dx/dt = A x + B w``.

    Args:
        A: (n, n) state matrix.
        B: (n, m) input matrix; inputs are held constant over the step.
        dt_s: step length in s (> 0).

    Returns:
        ``(Ad, Bd)`` of shapes (n, n) and (n, m): ``x[k+1] = Ad x[k] + Bd w[k]``.
    """
    from scipy.linalg import expm  # imported at first use (a replay: on a thread)

    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt_s)
    return E[:n, :n], E[:n, n:]


@lru_cache(maxsize=256)
def _matrices_cached(mode: DrivingMode, sigma: float) -> FollowerMatrices:
    return follower_matrices(mode, sigma)


def matrices_for(model: PlatoonModel, mode_index: int, follower: int | None = None) -> FollowerMatrices:
    """Cached :func:`follower_matrices` for a mode of ``model`` (of follower ``follower``,
    1-based, in a heterogeneous platoon; None: the platoon's own law)."""
    if follower is not None:
        model = model.for_follower(follower)
    return _matrices_cached(model.mode(mode_index), model.engine_time_constant_s)


def load_model_file(path: str | os.PathLike[str]) -> tuple[PlatoonModel, dict]:
    """Read a platoon model file: a :meth:`PlatoonModel.to_json` document, optionally with
    an ``identification`` section (``forensic identify``'s output).

    Returns:
        ``(model, info)``; ``info``: ``path``, ``sha256``, ``identified`` and, for an
        identified model, each follower's structure.

    Raises:
        ConfigError: the file is missing, not JSON, or not a valid model (the message names
            the file and the place).
    """
    import hashlib
    import json

    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the model file ({err.strerror or err})") from None
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        where = f"line {err.lineno}, column {err.colno}" if isinstance(err, json.JSONDecodeError) else "encoding"
        raise ConfigError(f"{p}: not a JSON model file ({where}: {err.msg if hasattr(err, 'msg') else err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a model file holds a JSON object (modes, engine_time_constant_s, standstill_m, ...)")
    top = data
    if "modes" not in data and isinstance(data.get("model"), dict):
        data = {**data["model"], **({"identification": data["identification"]} if "identification" in data else {})}
    try:
        model = PlatoonModel.from_json(data)
    except ConfigError as err:
        raise ConfigError(f"{p}: {err}") from None
    ident = data.get("identification")
    info: dict = {"path": str(p), "sha256": hashlib.sha256(raw).hexdigest(), "identified": isinstance(ident, dict)}
    if isinstance(ident, dict):
        reports = {str(k): v for k, v in (ident.get("followers") or {}).items() if isinstance(v, dict)}
        info["structures"] = {k: v.get("structure") for k, v in reports.items()}
        info["followers"] = {k: _fit_summary(v) for k, v in reports.items()}
        from forensic.model_judgement import max_fit_error_ratio, max_smallest_detectable

        info["max_fit_error_ratio"] = max_fit_error_ratio(top, str(p))
        stated = {i: f for i, f in sorted(model.followers.items()) if f.model_error_mps2 is not None}
        for i, f in stated.items():  # the model uncertainty the noise-aware detector takes (model_uncertainty)
            info["followers"].setdefault(str(i), {})["model_error"] = {"std_mps2": f.model_error_mps2,
                                                                       "lag1": f.model_error_lag1}
        if stated:
            info["max_smallest_detectable_mps2"] = max_smallest_detectable(top, str(p))
        ids = ident.get("vehicle_ids")
        if isinstance(ids, list) and len(ids) > 1:
            info["n_followers"] = len(ids) - 1
    return model, info


def _fit_summary(report: dict) -> dict:
    """What a findings file states of one identified follower: its law (a CACC law or
    not), the fit's error per channel and whiteness, and the parameters left at a bound."""
    raw_fit = report.get("fit")
    fit: dict = raw_fit if isinstance(raw_fit, dict) else {}
    raw_white = fit.get("whiteness")
    white: dict = raw_white if isinstance(raw_white, dict) else {}
    structure = report.get("structure")
    v2v = report.get("v2v_term", structure in ("cacc-u", "cacc-a"))
    return {"structure": structure, "cacc_law": bool(v2v),
            "law": report.get("law"), "residual_std": fit.get("residual_std"),
            **({"free_run_std": fit["free_run_std"]} if "free_run_std" in fit else {}),
            "windows": fit.get("windows"), "whiteness_p": white.get("p_value"),
            "criterion": "in sample" if "in sample" in str(report.get("criterion", "")) else "held-out blocks",
            "at_bound": report.get("at_bound", [])}
