"""Identification of one follower's closed-loop control law from its log.

The follower's law (:mod:`forensic.model`): its engine lag ``Sigma`` (``Sigma da/dt = u -
a``) and ``tau du/dt = -u + kp e + kd de/dt + kdd d2e/dt2 + ff_u u_p + ff_a a_p`` with
``e = h - s - T v``. The predecessor does not depend on its follower, so its measured
speed and acceleration and its control (the V2V payload, else recovered) are exogenous
inputs: the fit is an output-error (simulation-error) least squares, which stays
consistent when noise drives the follower. The log is cut into short windows
(:data:`WINDOW_S`); in each, the follower's law is simulated (exact discretisation, the
bank's hold assumptions) from the window's start, driven by the measured predecessor, and
compared with the measured ``[h, v, a]`` (each channel divided by its residual scale; Huber
loss). Short windows keep the simulation from drifting. The start is a local quadratic fit
of the measurements (:data:`SMOOTH_S`): a raw sample's sensor noise, and the noise of its
slope in ``u = a + Sigma da/dt``, would bias the fit (errors in variables; ``Sigma`` to
zero). A shared ``accel_bias_mps2`` is the accelerometers' common offset (a road grade, a
sensor bias), which the law reads in its own and its predecessor's acceleration: without it
the offset shows as a wrong standstill distance.

Candidate structures (:data:`STRUCTURES`): ``cacc-u`` (the paper's CACC, feed-forward of the
predecessor's control ``u_p``, ``tau = T``), ``cacc-a`` (feed-forward of its acceleration,
``tau = T``), ``acc`` (no V2V term, ``kdd = 0``, ``tau = T``) and ``human`` (linear
car-following: a static law ``kp e + kd de/dt`` through the driver's lag ``Sigma``;
``tau`` = :data:`HUMAN_TAU_S`). The structure is chosen by BIC on held-out blocks (two-fold:
fit on even blocks, evaluate on odd ones and back); intervals come from a sandwich
covariance clustered by block (:data:`CLUSTER`) with Student's t, and a parameter the data
do not pin down is reported as not identified (:meth:`Fit.interval`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares
from scipy.stats import chi2
from scipy.stats import t as student_t

from forensic.errors import ModelError
from forensic.model import URBAN, DrivingMode, FollowerModel, follower_matrices

STRUCTURES = ("cacc-u", "cacc-a", "acc", "human")
#: The law time constant of the ``human`` structure (a static law, to the bank: 50 ms).
HUMAN_TAU_S = 0.05
#: Length of a simulation window, s (shorter on a short log, down to :data:`MIN_WINDOW_S`).
WINDOW_S = 2.0
MIN_WINDOW_S = 1.0
#: Half-width of the local fit of a window's start, s; the longest a V2V payload is held, s.
SMOOTH_S = 0.5
HOLD_S = 1.0
#: White acceleration noise (m/s^2) above which a window's start is smoothed.
NOISY_ACCEL_MPS2 = 0.02
#: What the covariance is clustered by: ``block`` (errors correlated within a block of
#: :data:`BLOCK_S`: slow disturbances, sensor drift) or ``window``.
CLUSTER = "block"
#: A parameter is reported identified when its 95 % interval is within +- this fraction of
#: its estimate, or within this fraction of its search range (a parameter near zero).
IDENTIFIED_REL = 0.5
IDENTIFIED_RANGE = 0.05
#: Systematic allowance of an interval, a fraction of the estimate added in quadrature to
#: the statistical half-width: the discretisation's hold assumptions and the sampling leave
#: errors of about 0.1 % on clean simulations, which the sandwich does not see.
SYSTEMATIC_REL = 0.01
#: Length of a block (cross-validation, rejection), s.
BLOCK_S = 30.0
#: Robust z-score of a block's residual RMS above which it is rejected.
REJECT_Z = 5.0
#: Channels of the simulation error.
CHANNELS = ("gap_m", "speed_mps", "accel_mps2")

#: Parameters of each mode, per structure; then the follower's shared ``s``, ``Sigma``.
MODE_PARAMS = {"cacc-u": ("kp", "kd", "kdd", "T", "ff_u"), "cacc-a": ("kp", "kd", "kdd", "T", "ff_a"),
               "acc": ("kp", "kd", "T"), "human": ("kp", "kd", "T")}
SHARED = ("standstill_m", "engine_time_constant_s", "accel_bias_mps2")
BOUNDS = {"kp": (1e-4, 20.0), "kd": (-20.0, 20.0), "kdd": (-20.0, 20.0), "T": (0.05, 6.0),
          "ff_u": (-3.0, 3.0), "ff_a": (-3.0, 3.0), "standstill_m": (0.0, 40.0),
          "engine_time_constant_s": (0.02, 3.0), "accel_bias_mps2": (-0.5, 0.5),
          "innovation_gain": (0.0, 1.0)}  # the noise model of forensic.identification_law
STARTS = ({"kp": 0.2, "kd": 0.7, "kdd": 0.3, "T": 0.8, "ff_u": 0.8, "ff_a": 0.5, "standstill_m": 4.0,
           "engine_time_constant_s": 0.2, "accel_bias_mps2": 0.0},
          {"kp": 0.1, "kd": 0.4, "kdd": 0.0, "T": 1.6, "ff_u": 0.3, "ff_a": 0.2, "standstill_m": 2.0,
           "engine_time_constant_s": 0.5, "accel_bias_mps2": 0.0})


@dataclass
class FitData:
    """One follower's data cut into short windows of ``L`` samples, each in one mode.

    Attributes:
        y: (Nw, L, 3) measured ``[h, v, a]``.
        w: (Nw, L, 4) inputs ``[v_p, a_p, u_p, 1]``.
        start: (Nw, 4) ``[h, v, a, da/dt]`` at each window's start, from a local fit (the
            simulation's initial state, with ``u = a + Sigma da/dt``).
        dt_index: (Nw, L-1) step-length row of each step; ``dt_s`` (D,) the step lengths.
        mode: (Nw,) mode index; block: (Nw,) block number; t0_s, t1_s: (Nw,) window times;
        log: (Nw,) index of the log.
    """

    y: np.ndarray
    w: np.ndarray
    start: np.ndarray
    dt_index: np.ndarray
    dt_s: np.ndarray
    mode: np.ndarray
    block: np.ndarray
    t0_s: np.ndarray
    t1_s: np.ndarray
    log: np.ndarray

    def subset(self, keep: np.ndarray) -> FitData:
        return FitData(self.y[keep], self.w[keep], self.start[keep], self.dt_index[keep], self.dt_s,
                       self.mode[keep], self.block[keep], self.t0_s[keep], self.t1_s[keep], self.log[keep])

    @property
    def n_windows(self) -> int:
        return int(self.y.shape[0])


@dataclass
class _Layout:
    """Where each (mode, parameter) and shared parameter sits in the parameter vector."""

    structure: str
    modes: tuple[int, ...]

    @property
    def names(self) -> list[tuple[int | None, str]]:
        return [(m, n) for m in self.modes for n in MODE_PARAMS[self.structure]] + [(None, n) for n in SHARED]

    def unpack(self, x: np.ndarray) -> dict[int, dict[str, float]]:
        per = MODE_PARAMS[self.structure]
        shared = dict(zip(SHARED, (float(v) for v in x[len(per) * len(self.modes):]), strict=True))
        return {m: {**dict(zip(per, (float(v) for v in x[k * len(per):(k + 1) * len(per)]), strict=True)), **shared}
                for k, m in enumerate(self.modes)}

    def start(self, k: int) -> np.ndarray:
        return np.array([STARTS[k][n] for _, n in self.names])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = zip(*(BOUNDS[n] for _, n in self.names), strict=True)
        return np.array(lo), np.array(hi)


def driving_mode(structure: str, index: int, p: dict[str, float], name: str = "identified") -> DrivingMode:
    """The :class:`DrivingMode` of one mode's parameters under a structure."""
    return DrivingMode(index, name, (p["kp"], p["kd"], p.get("kdd", 0.0)), p["T"],
                       ff_u=p.get("ff_u", 0.0), ff_a=p.get("ff_a", 0.0),
                       law_time_constant_s=HUMAN_TAU_S if structure == "human" else None)


def random_follower_law(structure: str, rng: np.random.Generator) -> tuple[FollowerModel, dict[str, float]]:
    """A random follower law of ``structure`` (its highway mode; the paper's urban mode) and
    its true parameters: the draws of the recovery studies (tests, bench/real_drives.py)."""
    p = {"kp": rng.uniform(0.15, 0.4), "kd": rng.uniform(0.6, 1.4),
         "kdd": rng.uniform(0.5, 2.0) if structure.startswith("cacc") else 0.0,
         "T": rng.uniform(0.5, 1.2), "standstill_m": rng.uniform(2.0, 6.0),
         "engine_time_constant_s": rng.uniform(0.1, 0.4),
         "ff_u": rng.uniform(0.7, 1.0) if structure == "cacc-u" else 0.0,
         "ff_a": rng.uniform(0.5, 1.0) if structure == "cacc-a" else 0.0}
    mode = driving_mode(structure, 1, p, "highway")
    return FollowerModel({1: mode, 2: URBAN}, p["engine_time_constant_s"], p["standstill_m"]), p


def _tables(layout: _Layout, x: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation of the follower's 4-state law per (mode, step length):
    ``x+ = Phi x + G0 w_k + G1 w_{k+1}``, first-order hold on ``v_p, a_p``, zero-order on
    ``u_p, 1``. Shapes (M, D, 4, 4), (M, D, 4, 4), (M, D, 4, 4)."""
    params = layout.unpack(x)
    M, D = len(layout.modes), dt_s.size
    Phi = np.empty((M, D, 4, 4))
    G0 = np.empty((M, D, 4, 4))
    G1 = np.empty((M, D, 4, 4))
    for mi, m in enumerate(layout.modes):
        p = params[m]
        F = follower_matrices(driving_mode(layout.structure, m, p), p["engine_time_constant_s"])
        Bf = F.D[:, 1:3]
        # The law reads the accelerometers, offset by ``accel_bias_mps2``: its own and its
        # predecessor's (the inputs carry the offset taken off).
        const = -F.H * p["standstill_m"]
        const[3] += p["accel_bias_mps2"] * (F.A[3, 2] + F.D[3, 2])
        Bz = np.column_stack([F.D[:, 3], const])
        for di, dt in enumerate(dt_s):
            big = np.zeros((10, 10))
            big[:4, :4] = F.A * dt
            big[:4, 4:6] = Bf * dt
            big[4:6, 6:8] = np.eye(2)
            big[:4, 8:10] = Bz * dt
            E = expm(big)
            Phi[mi, di] = E[:4, :4]
            G0[mi, di, :, :2] = E[:4, 4:6] - E[:4, 6:8]
            G0[mi, di, :, 2:] = E[:4, 8:10]
            G1[mi, di, :, :2] = E[:4, 6:8]
            G1[mi, di, :, 2:] = 0.0
    return Phi, G0, G1


def simulate_windows(layout: _Layout, x: np.ndarray, data: FitData) -> np.ndarray:
    """(Nw, L, 3) ``[h, v, a]`` of the law from each window's start (a local fit of the
    measurements; the control there: ``a + Sigma da/dt``), driven by the measured
    predecessor. ``accel_bias_mps2`` is the accelerometers' common offset (a road grade, a
    sensor bias): taken off the measured accelerations (the follower's and its
    predecessor's), added to the simulated one."""
    Phi, G0, G1 = _tables(layout, x, data.dt_s)
    mi = np.searchsorted(np.array(layout.modes), data.mode)
    shared = layout.unpack(x)[layout.modes[0]]
    sigma, bias = shared["engine_time_constant_s"], shared["accel_bias_mps2"]
    Nw, L, _ = data.y.shape
    a0 = data.start[:, 2] - bias
    state = np.concatenate([data.start[:, :2], a0[:, None], (a0 + sigma * data.start[:, 3])[:, None]], axis=1)
    w = data.w.copy()
    w[..., 1] -= bias
    out = np.empty((Nw, L, 3))
    out[:, 0] = state[:, :3]
    for k in range(L - 1):
        di = data.dt_index[:, k]
        state = (np.einsum("nij,nj->ni", Phi[mi, di], state) + np.einsum("nij,nj->ni", G0[mi, di], w[:, k])
                 + np.einsum("nij,nj->ni", G1[mi, di], w[:, k + 1]))
        out[:, k + 1] = state[:, :3]
    out[..., 2] += bias
    return out


@dataclass
class Fit:
    """One least-squares fit of a structure.

    Attributes:
        structure: the structure fitted.
        params: mode -> parameter -> estimate (shared parameters repeated in every mode).
        se: mode -> parameter -> standard error (cluster-robust by window).
        residual: (Nw, L, 3) simulation errors ``[h, v, a]`` at the estimate (m, m/s, m/s^2).
        scale: (3,) the channel scales the residuals were divided by.
        k: number of parameters.
    """

    structure: str
    params: dict[int, dict[str, float]]
    se: dict[int, dict[str, float]]
    residual: np.ndarray
    scale: np.ndarray
    k: int
    x: np.ndarray
    clusters: int = 0

    def interval(self, mode: int, name: str) -> dict[str, Any]:
        """The 95 % interval of one parameter: ``estimate +- sqrt((t se)^2 + (r estimate)^2)``
        (``t`` the 97.5 % quantile of Student's t with ``clusters - 1`` degrees of freedom;
        ``r`` = :data:`SYSTEMATIC_REL`, the systematic allowance), clipped to the search
        bounds; ``identified`` is False for a parameter at a bound of the search or
        whose interval is wider than ``+-`` :data:`IDENTIFIED_REL` of its estimate (and
        than :data:`IDENTIFIED_RANGE` of its search range): the data do not pin it down,
        and the interval says so instead of a false precision."""
        v, se = float(self.params[mode][name]), float(self.se[mode][name])
        q = float(student_t.ppf(0.975, self.clusters - 1)) if self.clusters > 1 else 1.96
        lo, hi = BOUNDS[name]
        at = min(abs(v - lo), abs(v - hi)) <= 1e-6 * max(1.0, hi - lo)
        half = math.hypot(q * se, SYSTEMATIC_REL * abs(v))
        ok = not at and math.isfinite(half) and half <= max(IDENTIFIED_REL * abs(v), IDENTIFIED_RANGE * (hi - lo))
        return {"estimate": v, "se": se, "ci95": [max(v - half, lo), min(v + half, hi)], "half_width": half,
                "identified": bool(ok)}


def _residual(layout: _Layout, data: FitData, x: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return ((simulate_windows(layout, x, data) - data.y) / scale).ravel()


def fit_structure(data: FitData, structure: str, scale: np.ndarray, huber: float | None = None,
                  starts: int = 1, x0: np.ndarray | None = None) -> Fit:
    """Fit one structure (simulation error of ``[h, v, a]`` over every window, each channel
    divided by ``scale``; Huber loss at ``huber`` when given).

    ``starts``: how many of :data:`STARTS` to start from (the lowest cost wins); ``x0``: one
    more start (a previous estimate of the same layout).

    Raises:
        ModelError: too few windows for the structure's parameters.
    """
    modes = tuple(int(m) for m in np.unique(data.mode))
    layout = _Layout(structure, modes)
    k = len(layout.names)
    if data.n_windows < k + 2:
        raise ModelError(f"{data.n_windows} usable windows, too few to fit {k} parameters of {structure!r}")
    lo, hi = layout.bounds()
    kw = {"loss": "huber", "f_scale": huber} if huber else {}
    best = None
    points = [layout.start(k) for k in range(min(starts, len(STARTS)))]
    if x0 is not None and x0.size == k:
        points.append(np.clip(x0, lo, hi))
    for point in points:
        sol = least_squares(lambda x: _residual(layout, data, x, scale), point,
                            bounds=(lo, hi), x_scale="jac", max_nfev=100, **kw)
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    r = _residual(layout, data, best.x, scale)
    groups = data.block if CLUSTER == "block" else np.arange(data.n_windows)
    cov = _cluster_covariance(best.jac, r, groups, huber)
    se_vec = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return Fit(structure, layout.unpack(best.x), layout.unpack(se_vec), r.reshape(data.y.shape) * scale,
               scale, k, best.x, int(np.unique(groups).size))


def _cluster_covariance(J: np.ndarray, r: np.ndarray, groups: np.ndarray, huber: float | None) -> np.ndarray:
    """Sandwich covariance clustered by ``groups`` (one label per window: the errors of a
    group are taken as correlated, the groups as independent), with the small-sample
    factor ``G / (G - 1)``."""
    psi = r if not huber else np.clip(r, -huber, huber)
    per_window = (J * psi[:, None]).reshape(groups.size, -1, J.shape[1]).sum(axis=1)
    labels, index = np.unique(groups, return_inverse=True)
    g = np.zeros((labels.size, J.shape[1]))
    np.add.at(g, index, per_window)
    G = labels.size
    S = g.T @ g * G / max(G - 1, 1)
    d = np.ones_like(r) if not huber else (np.abs(r) <= huber).astype(float)
    bread = np.linalg.pinv((J * d[:, None]).T @ J)
    return bread @ S @ bread


def robust_scale(r: np.ndarray) -> float:
    """1.4826 MAD, at least 1e-9."""
    return max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-9)


def general_structure(data: FitData) -> str:
    """The most general structure the data has enough windows for (``cacc-u``, else
    ``acc``, the one with the fewest parameters)."""
    k = len(np.unique(data.mode)) * len(MODE_PARAMS["cacc-u"]) + len(SHARED)
    return "cacc-u" if data.n_windows >= k + 2 else "acc"


def channel_scales(data: FitData) -> np.ndarray:
    """(3,) residual scales of ``[h, v, a]``: the robust scale of each channel's simulation
    error under a first unweighted fit of the most general structure."""
    first = fit_structure(data, general_structure(data), np.ones(3))
    return np.array([robust_scale(first.residual[..., c].ravel()) for c in range(3)])


def reject_blocks(data: FitData, scale: np.ndarray, huber: float) -> tuple[np.ndarray, dict[int, float]]:
    """Blocks whose normalised residual RMS under a robust fit of the most general
    structure is an outlier (robust z > :data:`REJECT_Z`, and over twice the median):
    ``(keep mask over windows, {block: rms})`` of the rejected."""
    fit = fit_structure(data, general_structure(data), scale, huber)
    norm = fit.residual / scale
    blocks = np.unique(data.block)
    rms = np.array([math.sqrt(float(np.mean(norm[data.block == b] ** 2))) for b in blocks])
    med = float(np.median(rms))
    mad = max(1.4826 * float(np.median(np.abs(rms - med))), 1e-9)
    bad = ((rms - med) / mad > REJECT_Z) & (rms > 2 * med)
    rejected = {int(b): float(x) for b, x, out in zip(blocks, rms, bad, strict=True) if out}
    return ~np.isin(data.block, list(rejected)), rejected


def heldout_bic(data: FitData, structure: str, scale: np.ndarray, huber: float,
                x0: np.ndarray | None = None) -> dict[str, float]:
    """BIC of a structure on held-out blocks: fit on even blocks, simulation errors on odd
    ones, and back; ``N log(RSS / N) + k log N`` over the held-out normalised residuals,
    ``N`` counted in windows (the independent units). ``x0``: the full-data estimate, a
    start of each half's fit besides :data:`STARTS`."""
    order = np.unique(data.block)
    even = np.isin(data.block, order[::2])
    rss, n_res, n_win, k = 0.0, 0, 0, 0
    for train in (even, ~even):
        test = ~train
        if not train.any() or not test.any():
            continue
        part = data.subset(train)
        fit = fit_structure(part, structure, scale, huber,
                            x0=x0 if x0 is not None and np.array_equal(np.unique(part.mode), np.unique(data.mode)) else None)
        held = data.subset(test)
        held = held.subset(np.isin(held.mode, list(fit.params)))  # a mode never trained on: left out
        if not held.n_windows:
            continue
        layout = _Layout(structure, tuple(fit.params))
        r = _residual(layout, held, fit.x, scale)
        rss += float(np.sum(r**2))
        n_res += r.size
        n_win += held.n_windows
        k = fit.k
    if n_res == 0:
        raise ModelError("no held-out samples: the log has a single block")
    per = n_res / n_win
    return {"bic": n_win * math.log(rss / n_res) + k * math.log(n_win), "rms": math.sqrt(rss / n_res),
            "windows": n_win, "k": k, "residuals_per_window": per}


def insample_bic(data: FitData, fit: Fit) -> dict[str, float]:
    """BIC of a fit on its own data (a log too short for two halves): ``N log(RSS / n) +
    k log N`` over the normalised residuals, ``N`` in windows."""
    r = (fit.residual / fit.scale).ravel()
    rss = float(np.sum(r**2))
    n_win = data.n_windows
    return {"bic": n_win * math.log(max(rss, 1e-300) / r.size) + fit.k * math.log(n_win),
            "rms": math.sqrt(rss / r.size), "windows": n_win, "k": fit.k, "in_sample": True}


def ljung_box(r: np.ndarray, lags: int = 10) -> dict[str, float]:
    """Ljung-Box Q of the one-step increments of the acceleration error, pooled over the
    windows: (Nw, L) errors -> ``{q, lags, p_value}`` (a white innovation: p not small)."""
    x = np.diff(r, axis=1)
    x = x - x.mean()
    den = float(np.sum(x**2)) or 1e-300
    n = x.size
    if x.shape[1] <= lags + 1:
        return {"q": float("nan"), "lags": lags, "p_value": float("nan")}
    q = 0.0
    for j in range(1, lags + 1):
        rho = float(np.sum(x[:, j:] * x[:, :-j])) / den
        q += rho**2 / (n - j * x.shape[0])
    q *= n * (n + 2)
    return {"q": q, "lags": lags, "p_value": float(chi2.sf(q, lags))}
