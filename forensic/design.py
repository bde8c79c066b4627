"""``forensic design``: certified detector/isolator gains per driving mode.

Two parts (``docs/design-and-calibration.md`` gives the derivations and measured numbers):

* :func:`forensic.theorem1.check_theorem1_literal` solves Theorem 1 of the paper as
  printed and reports why it is infeasible, with numeric evidence.
* :func:`design_gains` solves a sound convex formulation per mode with cvxpy:

  - a full 4 x 4 Lyapunov matrix ``P > 0`` and ``Y = P L``, so that
    ``He(P A - Y C) + 2 lambda P < 0`` (decay rate lambda) is linear;
  - robustness: the bounded-real lemma from the uncertainty ``w`` (input ``[I3; 0]``)
    to ``r = N e`` gives ``gamma_w``; ``rho_1 = gamma_w^2`` bounds
    ``int r^2 <= rho_1 int |w|^2``;
  - sensitivity: when C does not measure the headway (``C[:, 0] = 0``) the attack
    channels satisfy the exact identity
    ``G_f(s) = g0 (1 - s T_w1(s))`` with the fixed DC gain ``g0`` (-1/k_p for V2V,
    -T/k_p for V2I) and ``T_w1 = N (sI - A_L)^-1 e1``; a second bounded-real bound
    ``gamma_s > ||T_w1||_inf`` gives ``|G_f(jw)| >= |g0| (1 - varpi gamma_s)`` on
    ``|w| <= varpi``, i.e. ``rho_2 = g0^2 (1 - varpi gamma_s)_+^2`` bounds
    ``int r^2 >= rho_2 int f^2`` for attacks in that band;
  - conditioning: ``P >= p_min I`` and ``[[P, Y], [Y^T, g^2 p_min I]] >= 0``, which gives
    ``L^T P L <= g^2 p_min I`` and so ``||L||_2 <= g`` (``gain_bound``); without it the
    optimiser drives P towards singular and L towards 1e9;
  - objective ``mu gamma_w + (1 - mu) gamma_s`` (the documented equivalent of
    ``mu rho_1 - (1 - mu) rho_2``: each term is a monotone map of one factor, and the sum
    stays convex), ``trace(P) <= trace_bound``.

  Afterwards every LMI is re-assembled with numpy from the solved ``P`` and the final
  ``L = P^-1 Y`` and its eigenvalues are checked; the gain is also analysed on its own
  (per-specification Lyapunov matrices, the exact generalized-KYP band sensitivity, a
  frequency grid), and the paper's printed gains get the same analysis.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np

from forensic.design_config import DesignConfig
from forensic.errors import ModelError
from forensic.gains import gains_document, load_gains  # noqa: F401  (re-exported)
from forensic.lmi import (
    SOLVED,
    brl_lmi,
    eigen_json,
    frequency_response,
    gkyp_lowband_lmi,
    lyapunov_lmi,
    max_eig,
    min_eig,
    scalar_value,
    solve,
    sym,
    uncertainty_input,
)
from forensic.model import PlatoonModel, matrices_for
from forensic.paper import PAPER_GAINS
from forensic.theorem1 import check_theorem1_literal

__all__ = [
    "DesignResult",
    "ModeDesign",
    "analyse_gain",
    "attack_inputs",
    "design_gains",
    "design_mode",
    "load_gains",
    "sensitivity_dc_gains",
]

#: Frequency grid (rad/s) of the measured norms in the certificates.
OMEGA_GRID_RAD_S: np.ndarray = np.logspace(-4, 4, 1601)


def attack_inputs(config: DesignConfig, index: int) -> dict[str, np.ndarray]:
    """Attack input columns (4, 1) of mode ``index``.

    ``v2v``: a wrong received ``u_{i-1}`` (m/s^2) enters through the last column of
    ``D_{theta alpha}``, i.e. ``e4 / T_alpha``. ``v2i``: a wrong mode changes the last
    rows of ``A``, ``D`` and ``H`` only, so the anomaly is additive on ``du_i/dt`` (m/s^3)
    through ``e4``.
    """
    D = matrices_for(config.model, index).D
    return {"v2v": D[:, 3:4].copy(), "v2i": np.eye(4)[:, 3:4]}


def sensitivity_dc_gains(config: DesignConfig, index: int) -> dict[str, float]:
    """DC gains ``g0`` of the attack channels to ``r`` (independent of L when C[:, 0] = 0).

    ``A_L e1 = (k_p / T) e4`` for every L, so ``N (-A_L)^-1 e4 = -T / k_p``:
    V2V ``-1 / k_p`` (m per m/s^2), V2I ``-T / k_p`` (m per m/s^3).
    """
    mode = config.model.mode(index)
    kp, T = mode.gains[0], mode.time_headway_s
    return {"v2v": -1.0 / kp, "v2i": -T / kp}


def _require_identity_structure(config: DesignConfig, index: int) -> None:
    if np.any(config.C[:, 0] != 0.0):
        raise ModelError(
            "observer.C: the sensitivity bound needs an output matrix that does not measure the "
            "headway (column 0 of C must be zero); see docs/design-and-calibration.md"
        )
    if config.model.mode(index).gains[0] == 0.0:
        raise ModelError(f"model.modes: mode {index} has k_p = 0: the attack DC gain is undefined")


@dataclass(frozen=True)
class ModeDesign:
    """The certified gain of one mode.

    Attributes:
        index, name: the mode.
        L: detector gain (4, q); the isolator gain M is the same (as in the paper).
        certificate: JSON-ready evidence (solver, status, eigenvalues, rho_1, rho_2, LMI
            re-checks, analysis, the paper's gains under the same conditions).
        solve_time_s: wall time of the synthesis solve (not part of the certificate,
            which is deterministic).
    """

    index: int
    name: str
    L: np.ndarray
    certificate: dict[str, Any]
    solve_time_s: float


@dataclass(frozen=True)
class DesignResult:
    """Gains of every mode plus the verdict on Theorem 1 as printed."""

    config: DesignConfig
    modes: dict[int, ModeDesign]
    literal_theorem1: dict[str, Any]
    solve_times_s: dict[int, float] = field(default_factory=dict)

    def gains_document(self) -> dict[str, Any]:
        """The ``forensic.gains/1`` document (L = M per mode)."""
        modes = {
            k: {"name": d.name, "L": d.L, "M": d.L, "certificate": d.certificate}
            for k, d in self.modes.items()
        }
        extra = {"design": self.config.settings.to_json(), "model": self.config.model.to_json(),
                 **({"mode_settings": {str(k): v.to_json() for k, v in sorted(self.config.mode_settings.items())}}
                    if self.config.mode_settings else {})}
        return gains_document(self.config.C, modes, extra)

    def to_json(self) -> dict[str, Any]:
        """Machine output of ``forensic design --json`` (deterministic)."""
        return {"gains": self.gains_document(), "literal_theorem1": self.literal_theorem1}


def design_gains(config: DesignConfig) -> DesignResult:
    """Design, certify and analyse the gains of every mode, and check Theorem 1 literally.

    Raises:
        ModelError: a mode has no certified solution (solver status other than optimal,
            or the numeric re-check failed), or C measures the headway.
    """
    modes = {k: design_mode(config, k) for k in sorted(config.model.modes)}
    literal = check_theorem1_literal(config)
    return DesignResult(config, modes, literal, {k: d.solve_time_s for k, d in modes.items()})


def design_mode(config: DesignConfig, index: int) -> ModeDesign:
    """Solve the sound formulation for one mode and certify the result.

    Raises:
        ModelError: as :func:`design_gains`.
    """
    _require_identity_structure(config, index)
    s = config.settings_for(index)
    A = matrices_for(config.model, index).A
    C, q = config.C, config.C.shape[0]
    Bw, e1 = uncertainty_input(), np.eye(4)[:, :1]
    eps = s.lmi_margin
    P = cp.Variable((4, 4), symmetric=True)
    Y = cp.Variable((4, q))
    gamma_w = cp.Variable()
    gamma_s = cp.Variable()
    pmin, gmax = s.lyapunov_min_eig, s.gain_bound
    constraints = [
        P >> pmin * np.eye(4),
        cp.trace(P) <= s.trace_bound,
        sym(cp.bmat([[P, Y], [Y.T, gmax**2 * pmin * np.eye(q)]])) >> 0,
    ]
    # One gain per mode for every follower law of a heterogeneous platoon: the
    # specifications hold for each follower's A with a common Lyapunov matrix.
    laws = certified_laws(config.model, index, config.n_followers)
    for A_i in laws.values():
        PAL = P @ A_i - Y @ C
        constraints += [
            lyapunov_lmi(PAL, P, s.decay_rate_per_s) << -eps * np.eye(4),
            brl_lmi(PAL, P, Bw, gamma_w, cp.bmat) << -eps * np.eye(8),
            brl_lmi(PAL, P, e1, gamma_s, cp.bmat) << -eps * np.eye(6),
        ]
    problem = cp.Problem(cp.Minimize(s.mu * gamma_w + (1.0 - s.mu) * gamma_s), constraints)
    status, seconds = solve(problem, s.solver)
    name = config.model.mode(index).name
    if status != SOLVED:
        raise ModelError(
            f"mode {index} ({name}): solver {s.solver} returned {status!r}: no certified gain "
            "(inaccurate statuses are not accepted; try a smaller design.decay_rate_per_s)"
        )
    Pv = _sym_value(P)
    L = np.linalg.solve(Pv, np.asarray(Y.value, dtype=float))
    gw, gs = scalar_value(gamma_w), scalar_value(gamma_s)
    checks = [_recheck_synthesis(config, A_i, L, Pv, gw, gs, index) for A_i in laws.values()]
    recheck = checks[0] if len(checks) == 1 else {**checks[0], "followers": checks[1:],
                                                   "passed": all(c["passed"] for c in checks)}
    if not recheck["passed"]:
        raise ModelError(
            f"mode {index} ({name}): solver {s.solver} reported optimal but the numeric re-check "
            f"failed: {recheck}"
        )
    g0 = sensitivity_dc_gains(config, index)
    loss = max(0.0, 1.0 - s.sensitivity_band_rad_s * gs)
    AL = A - L @ C
    eig = np.linalg.eigvals(AL)
    slowest = max(float(np.linalg.eigvals(A_i - L @ C).real.max()) for A_i in laws.values())
    certificate: dict[str, Any] = {
        "laws": list(laws),
        "max_real_eig_over_laws": slowest,
        "solver": s.solver,
        "status": status,
        "objective": float(problem.value),
        "eigenvalues": eigen_json(eig),
        "max_real_eig": float(eig.real.max()),
        "rho1": gw**2,
        "rho2": (g0["v2v"] * loss) ** 2,
        "rho2_v2i": (g0["v2i"] * loss) ** 2,
        "gamma_w": gw,
        "gamma_s": gs,
        "P": Pv.tolist(),
        "lmi_recheck": recheck,
        "analysis": analyse_gain(config, index, L),
        "paper_gains": evaluate_paper_gains(config, index),
    }
    return ModeDesign(index, name, L, certificate, seconds)


def follower_As(model: PlatoonModel, index: int, n_followers: int | None = None) -> list[np.ndarray]:
    """The distinct ``A_alpha`` of mode ``index`` over the platoon's follower laws (the
    platoon's own first, unless no follower runs it: :func:`certified_laws`)."""
    return list(certified_laws(model, index, n_followers).values())


def certified_laws(model: PlatoonModel, index: int, n_followers: int | None = None) -> dict[str, np.ndarray]:
    """The distinct ``A_alpha`` of mode ``index`` the gain is certified for, by whose law
    (``platoon``: the platoon's own; ``follower i``), the platoon's own first.

    The platoon's own law is left out when ``n_followers`` is known and every follower
    ``1..n_followers`` has its own law: no follower runs it, and requiring one gain for it
    too can make the design infeasible (the OpenACC platoon, docs/identification.md). The
    bank still checks at replay that the gain keeps every law it uses stable.
    """
    owners: list[int | None] = [None]
    if n_followers is not None and all(i in model.followers for i in range(1, n_followers + 1)):
        owners = []
    out: dict[str, np.ndarray] = {}
    for who in (*owners, *sorted(model.followers)):
        A_i = matrices_for(model, index, who).A
        if not any(np.array_equal(A_i, x) for x in out.values()):
            out["platoon" if who is None else f"follower {who}"] = A_i
    return out


def _sym_value(var: cp.Variable) -> np.ndarray:
    value = np.asarray(var.value, dtype=float)
    return (value + value.T) / 2


def _recheck_synthesis(
    config: DesignConfig, A: np.ndarray, L: np.ndarray, P: np.ndarray, gamma_w: float, gamma_s: float,
    index: int,
) -> dict[str, Any]:
    """Re-assemble the synthesis LMIs with numpy from ``P`` and the final ``L``."""
    s = config.settings_for(index)
    PAL = P @ (A - L @ config.C)
    Bw, e1 = uncertainty_input(), np.eye(4)[:, :1]
    out: dict[str, Any] = {
        "P_min_eig": min_eig(P),
        "trace_P": float(np.trace(P)),
        "L_norm2": float(np.linalg.norm(L, 2)),
        "lyapunov_decay_max_eig": max_eig(lyapunov_lmi(PAL, P, s.decay_rate_per_s)),
        "brl_w_max_eig": max_eig(brl_lmi(PAL, P, Bw, gamma_w, np.block)),
        "brl_w1_max_eig": max_eig(brl_lmi(PAL, P, e1, gamma_s, np.block)),
    }
    tol = 1e-6
    out["passed"] = bool(
        out["P_min_eig"] >= s.lyapunov_min_eig * (1 - tol)
        and out["trace_P"] <= s.trace_bound * (1 + tol)
        and out["L_norm2"] <= s.gain_bound * (1 + tol)
        and out["lyapunov_decay_max_eig"] < 0
        and out["brl_w_max_eig"] < 0
        and out["brl_w1_max_eig"] < 0
    )
    return out


def evaluate_paper_gains(config: DesignConfig, index: int) -> dict[str, Any]:
    """The paper's printed gain of this mode, analysed under the same conditions."""
    if index not in PAPER_GAINS:
        return {"applicable": False, "reason": f"the paper prints no gain for mode {index}"}
    if config.C.shape[0] != PAPER_GAINS[index].shape[1]:
        return {"applicable": False, "reason": f"the paper's gains are 4 x 2 but C has q = {config.C.shape[0]}"}
    out = analyse_gain(config, index, np.array(PAPER_GAINS[index]))
    out["applicable"] = True
    out["L"] = np.array(PAPER_GAINS[index]).tolist()
    return out


def analyse_gain(config: DesignConfig, index: int, L: np.ndarray) -> dict[str, Any]:
    """Analyse a fixed gain L (4, q): eigenvalues, per-specification LMIs, measured norms.

    Each LMI gets its own Lyapunov matrix (the gain is fixed, so this is tight, unlike the
    common P of the synthesis) and is re-checked with numpy. The band sensitivity uses the
    exact generalized KYP lemma; a 1601-point grid on [1e-4, 1e4] rad/s measures the norms.

    Returns:
        JSON-ready dict: ``eigenvalues``, ``max_real_eig``, ``stable``, ``decay``,
        ``robustness`` (rho1), ``sensitivity_identity`` (rho2 by the identity bound),
        ``sensitivity_gkyp`` (rho2 exact on the band), ``measured``.
    """
    s = config.settings_for(index)
    A = matrices_for(config.model, index).A
    AL = A - L @ config.C
    eig = np.linalg.eigvals(AL)
    out: dict[str, Any] = {
        "eigenvalues": eigen_json(eig),
        "max_real_eig": float(eig.real.max()),
        "stable": bool(eig.real.max() < 0),
    }
    if not out["stable"]:
        out["reason"] = "A - L C is not Hurwitz: no robustness or sensitivity bound exists"
        return out
    b = attack_inputs(config, index)
    Bw, e1 = uncertainty_input(), np.eye(4)[:, :1]
    out["decay"] = _analyse_decay(AL, s.decay_rate_per_s, s)
    out["decay"]["exact_condition"] = (
        f"a P exists iff decay_rate_per_s < -max_real_eig = {-float(eig.real.max()):.6g}"
    )
    out["robustness"] = _analyse_brl(AL, Bw, s)
    if out["robustness"].get("gamma") is not None:
        out["robustness"]["rho1"] = out["robustness"]["gamma"] ** 2
    ident = _analyse_brl(AL, e1, s)
    if ident.get("gamma") is not None and not np.any(config.C[:, 0] != 0.0):
        loss = max(0.0, 1.0 - s.sensitivity_band_rad_s * ident["gamma"])
        g0 = sensitivity_dc_gains(config, index)
        ident["rho2"] = (g0["v2v"] * loss) ** 2
        ident["rho2_v2i"] = (g0["v2i"] * loss) ** 2
    out["sensitivity_identity"] = ident
    out["sensitivity_gkyp"] = _analyse_gkyp(AL, b["v2v"], s)
    T = config.model.mode(index).time_headway_s
    if out["sensitivity_gkyp"].get("beta") is not None:
        out["sensitivity_gkyp"]["rho2"] = out["sensitivity_gkyp"]["beta"]
        out["sensitivity_gkyp"]["rho2_v2i"] = out["sensitivity_gkyp"]["beta"] * T**2
    omegas = OMEGA_GRID_RAD_S
    G = frequency_response(AL, np.hstack([Bw, b["v2v"]]), omegas)
    band = omegas <= s.sensitivity_band_rad_s
    out["measured"] = {
        "hinf2_w_to_r": float((np.linalg.norm(G[:, :3], axis=1) ** 2).max()),
        "hinf_w1_to_r": float(np.abs(G[:, 0]).max()),
        "band_min_gain2_v2v": float((np.abs(G[band, 3]) ** 2).min()),
        "dc_gain_v2v": float(G[0, 3].real),
        "decay_rate_per_s": float(-eig.real.max()),
    }
    return out


def _analyse_decay(AL: np.ndarray, lam: float, s: Any) -> dict[str, Any]:
    P = cp.Variable((4, 4), symmetric=True)
    eps = s.lmi_margin
    cons = [P >> eps * np.eye(4), cp.trace(P) <= s.trace_bound,
            lyapunov_lmi(P @ AL, P, lam) << -eps * np.eye(4)]
    status, _ = solve(cp.Problem(cp.Minimize(0), cons), s.solver)
    out: dict[str, Any] = {"decay_rate_per_s": lam, "status": status, "feasible": False}
    if status == SOLVED:
        Pv = _sym_value(P)
        out["P_min_eig"] = min_eig(Pv)
        out["lmi_max_eig"] = max_eig(lyapunov_lmi(Pv @ AL, Pv, lam))
        out["feasible"] = bool(out["P_min_eig"] > 0 and out["lmi_max_eig"] < 0)
    return out


def _analyse_brl(AL: np.ndarray, B: np.ndarray, s: Any) -> dict[str, Any]:
    P = cp.Variable((4, 4), symmetric=True)
    gamma = cp.Variable()
    eps = s.lmi_margin
    n = 5 + B.shape[1]
    cons = [P >> eps * np.eye(4), brl_lmi(P @ AL, P, B, gamma, cp.bmat) << -eps * np.eye(n)]
    status, _ = solve(cp.Problem(cp.Minimize(gamma), cons), s.solver)
    out: dict[str, Any] = {"status": status, "gamma": None}
    if status == SOLVED:
        Pv, g = _sym_value(P), scalar_value(gamma)
        out.update({"gamma": g, "P_min_eig": min_eig(Pv), "trace_P": float(np.trace(Pv)),
                    "lmi_max_eig": max_eig(brl_lmi(Pv @ AL, Pv, B, g, np.block))})
        out["verified"] = bool(out["P_min_eig"] > 0 and out["lmi_max_eig"] < 0)
        if not out["verified"]:
            out["gamma"] = None
    return out


def _analyse_gkyp(AL: np.ndarray, b: np.ndarray, s: Any) -> dict[str, Any]:
    Q = cp.Variable((4, 4), symmetric=True)
    Pg = cp.Variable((4, 4), symmetric=True)
    beta = cp.Variable()
    eps = s.lmi_margin
    w = s.sensitivity_band_rad_s
    cons = [Q >> eps * np.eye(4), gkyp_lowband_lmi(AL, b, Q, Pg, beta, w, cp.bmat) << -eps * np.eye(5)]
    status, _ = solve(cp.Problem(cp.Maximize(beta), cons), s.solver)
    out: dict[str, Any] = {"status": status, "band_rad_s": w, "beta": None}
    if status == SOLVED:
        Qv, Pgv, bv = _sym_value(Q), _sym_value(Pg), scalar_value(beta)
        out.update({"beta": bv, "Q_min_eig": min_eig(Qv),
                    "lmi_max_eig": max_eig(gkyp_lowband_lmi(AL, b, Qv, Pgv, bv, w, np.block))})
        out["verified"] = bool(out["Q_min_eig"] > 0 and out["lmi_max_eig"] < 0)
        if not out["verified"]:
            out["beta"] = None
    return out
