"""Theorem 1 of the paper, solved as printed, and the reasons it has no solution.

Reading of the printed dimensions (Table tab:th1_var): ``r_i = N e_i`` is a scalar, so the
Lyapunov function ``Gamma = r^T P_alpha r`` makes ``P_alpha`` a 1 x 1 matrix ``p > 0`` and
``frak N = N^T P_alpha N = p e1 e1^T`` (4 x 4, rank one; a 4 x 4 P would not even compose
with the 1 x 4 N). Then:

* ``Lambda_1 = (A - L C)^T frak N + frak N (A - L C) = p (A^T E11 + E11 A)
  - (C^T z e1^T + e1 z^T C)`` with ``z = p L[0, :]^T``: only the first row of L appears,
  and with this change of variables (the one the printed form allows) Lambda_1 is linear.
* every ``(1/beta_j) frak N X X^T frak N`` term equals ``c_j E11`` with
  ``c_j = p^2 |X^T e1|^2 / beta_j`` free in ``(0, inf)``, so
  ``Lambda_2 = Lambda_1 + c E11`` with ``c > 0`` arbitrary.
* every term of Lambda_2 is of the form ``e1 a^T + a e1^T``: for ``v`` in the null space of
  N (``v_1 = 0``, three dimensions) ``v^T Lambda_2 v = 0`` for every gain, so
  ``Lambda_2 < 0`` (DSS) is infeasible. ``Z = V V^T`` (V a basis of that null space) is a
  Farkas certificate: ``trace(Z F_i) = 0`` for every coefficient matrix of the affine map.
* ``gamma_1`` divides by ``lambda_min(N^T N) = 0`` and ``gamma_2`` by
  ``lambda_min(frak N) = 0``: both are undefined.
* ``G_2 - B_2 >= 0`` (sensitivity) has diagonal entries ``-rho_3`` and ``-rho_4`` (the
  ``e_{i-1}`` and attack blocks of G_2 minus the zero block of B_2), negative for every
  ``rho_3, rho_4 > 0``: infeasible by inspection.
* ``G_1 + B_1 <= 0`` (robustness) does not contain L at all; with ``gamma_1`` treated as a
  free constant it holds for every ``rho_1 > 0`` once
  ``gamma_1 >= 1 + p^2 (1 + 1/rho_1)``, so ``rho_1`` has infimum 0 and says nothing.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np

from forensic.design_config import DesignConfig
from forensic.lmi import N_RESIDUAL, SOLVED, max_eig, scalar_value, solve, sym
from forensic.model import matrices_for
from forensic.paper import PAPER_GAINS

#: Scale bound on the scalar P_alpha (the analogue of trace(P) <= 100) and its floor.
P_BOUNDS = (1e-3, 100.0)
#: Bound on |z| (entries of p L[0, :]) so that the margin problem is bounded.
Z_BOUND = 1e3


def lambda2_literal(A: np.ndarray, C: np.ndarray, p: Any, z: Any, c: Any) -> Any:
    """Lambda_2 of Table tab:th1_var in the variables ``p``, ``z = p L[0,:]^T`` (q,), ``c``.

    Args:
        A: ``A_alpha`` (4, 4).
        C: output matrix (q, 4).
        p: the scalar ``P_alpha``.
        z: (q,) or (q, 1), ``p`` times the first row of L.
        c: ``sum_j p^2 |X_j^T e1|^2 / beta_j >= 0`` (the beta terms, all multiples of E11).

    Returns:
        (4, 4), numpy or cvxpy.
    """
    e1 = np.eye(4)[:, :1]
    E11 = e1 @ e1.T
    zc = z if not isinstance(z, np.ndarray) else z.reshape(-1, 1)
    if isinstance(zc, cp.Expression) and len(zc.shape) == 1:
        zc = cp.reshape(zc, (zc.shape[0], 1), order="C")
    return sym(p * (A.T @ E11 + E11 @ A) - (C.T @ zc @ e1.T + e1 @ zc.T @ C) + c * E11)


def check_theorem1_literal(config: DesignConfig) -> dict[str, Any]:
    """Solve Theorem 1's LMIs as printed for every mode; return a structured verdict.

    Returns:
        JSON-ready dict with ``feasible`` (False), ``reading``, ``constants``,
        ``reasons`` and per mode ``dss``, ``robustness``, ``sensitivity`` with the solver
        statuses and the numeric evidence.
    """
    NtN = N_RESIDUAL.T @ N_RESIDUAL
    modes = {str(k): _check_mode(config, k) for k in sorted(config.model.modes)}
    feasible = all(m["dss"]["feasible"] and m["sensitivity"]["feasible"] for m in modes.values())
    return {
        "feasible": bool(feasible),
        "reading": (
            "r = N e is scalar, so P_alpha is 1 x 1 (p > 0) and frak N = N^T P_alpha N = p e1 e1^T; "
            "z = p L[0,:]^T makes Lambda_1 linear; every beta term of Lambda_2 is c E11 with c > 0 free; "
            "G_1 = diag[I, -I, -rho_1 I_4]; the attack inputs E_alpha, E_theta, E_theta_alpha are taken "
            "as I_4 to match the printed I_4 blocks of G_2 (the verdict does not depend on them)"
        ),
        "constants": {
            "lambda_min_NtN": float(np.linalg.eigvalsh(NtN).min()),
            "rank_frak_N": int(np.linalg.matrix_rank(NtN)),
            "gamma_1": None,
            "gamma_2": None,
            "why_undefined": "gamma_1 divides by lambda_min(N^T N) = 0 and gamma_2 by lambda_min(frak N) = 0",
        },
        "reasons": [
            "DSS: every term of Lambda_2 vanishes on the 3-dimensional null space of N, so Lambda_2 < 0 "
            "cannot hold for any gain (v^T Lambda_2 v = 0 for v = e2, e3, e4)",
            "sensitivity: G_2 - B_2 has diagonal entries -rho_3 and -rho_4, so G_2 - B_2 >= 0 is "
            "infeasible for every rho_3, rho_4 > 0",
            "robustness: G_1 + B_1 does not contain L; rho_1 can be made arbitrarily small by raising gamma_1",
            "constants: gamma_1 and gamma_2 divide by zero eigenvalues",
        ],
        "modes": modes,
    }


def _check_mode(config: DesignConfig, index: int) -> dict[str, Any]:
    F = matrices_for(config.model, index)
    out = {
        "dss": _check_dss(F.A, config.C, config.settings.lmi_margin, config.settings.solver),
        "robustness": _check_robustness(F.D, config.settings.solver),
        "sensitivity": _check_sensitivity(F.D, config.settings.lmi_margin, config.settings.solver),
    }
    if index in PAPER_GAINS and PAPER_GAINS[index].shape[1] == config.C.shape[0]:
        z = PAPER_GAINS[index][0, :]
        lam1 = lambda2_literal(F.A, config.C, 1.0, np.array(z), 0.0)
        out["dss"]["paper_gain_lambda1_eigenvalues_p1"] = sorted(float(x) for x in np.linalg.eigvalsh(lam1))
    return out


def _coefficients(A: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """The affine map x = (p, z, c) -> Lambda_2 as F0 + sum x_i F_i, evaluated with numpy."""
    q = C.shape[0]
    F0 = lambda2_literal(A, C, 0.0, np.zeros(q), 0.0)
    Fi = [lambda2_literal(A, C, 1.0, np.zeros(q), 0.0) - F0]
    for j in range(q):
        Fi.append(lambda2_literal(A, C, 0.0, np.eye(q)[j], 0.0) - F0)
    Fi.append(lambda2_literal(A, C, 0.0, np.zeros(q), 1.0) - F0)
    return F0, Fi


def _check_dss(A: np.ndarray, C: np.ndarray, margin: float, solver: str) -> dict[str, Any]:
    q = C.shape[0]
    p, c, t = cp.Variable(), cp.Variable(), cp.Variable()
    z = cp.Variable(q)
    lam2 = lambda2_literal(A, C, p, z, c)
    bounds = [p >= P_BOUNDS[0], p <= P_BOUNDS[1], c >= 0, cp.abs(z) <= Z_BOUND]
    best = cp.Problem(cp.Maximize(t), [lam2 << -t * np.eye(4), *bounds])
    best_status, _ = solve(best, solver)
    V = np.eye(4)[:, 1:]  # orthonormal basis of the null space of N = [1 0 0 0]
    out: dict[str, Any] = {
        "criterion": "Lambda_2 < 0",
        "feasible": False,
        "solver": solver,
        "strict_status": None,
        "strict_margin": margin,
        "best_margin_status": best_status,
        "best_margin": None,
        "null_space_basis": V.T.tolist(),
    }
    if best_status == SOLVED:
        pv, cv, zv = scalar_value(p), scalar_value(c), np.asarray(z.value, dtype=float)
        L2 = lambda2_literal(A, C, pv, zv, cv)
        out.update({
            "best_margin": scalar_value(t),
            "best_solution": {"p": pv, "c": cv, "z": zv.tolist()},
            "best_lambda2_max_eig": max_eig(L2),
            "best_vT_lambda2_v": [float(v @ L2 @ v) for v in V.T],
        })
    # a second solve reuses the variables, so it runs after the best solution is read
    strict = cp.Problem(cp.Minimize(0), [lambda2_literal(A, C, p, z, c) << -margin * np.eye(4), *bounds])
    strict_status, _ = solve(strict, solver)
    out["strict_status"] = strict_status
    F0, Fi = _coefficients(A, C)
    Z = V @ V.T
    out["farkas_certificate"] = {
        "Z": "V V^T (projector onto the null space of N)",
        "Z_min_eig": float(np.linalg.eigvalsh(Z).min()),
        "max_abs_trace_Z_Fi": float(max(abs(np.trace(Z @ Fk)) for Fk in Fi)),
        "trace_Z_F0": float(np.trace(Z @ F0)),
        "trace_Z_margin": float(np.trace(Z @ (margin * np.eye(4)))),
        "meaning": "trace(Z Lambda_2) = 0 for every p, L, beta, but Lambda_2 <= -margin I needs "
                   "trace(Z Lambda_2) <= -margin trace(Z) < 0",
    }
    return out


def _check_robustness(D: np.ndarray, solver: str) -> dict[str, Any]:
    """G_1 + B_1 <= 0 with gamma_1 free (capped) and p = 1: minimise rho_1; L does not appear.

    With p = 1, ``|p N D| = |p N| = 1`` and the minimum is ``rho_1 = 1 / (cap - 2)``. The
    explicit points ``gamma_1 = 3 + 1/rho_1`` (strictly inside) are also checked with numpy for small rho_1.
    """
    ND = (N_RESIDUAL @ D)[0]
    W = np.concatenate([ND, N_RESIDUAL[0]]).reshape(1, 8)

    def g1_plus_b1(g1: Any, rho1: Any, bmat: Any) -> Any:
        lower = bmat([[-np.eye(4), np.zeros((4, 4))], [np.zeros((4, 4)), -rho1 * np.eye(4)]])
        return sym(bmat([[(1 - g1) * np.eye(1), W], [W.T, lower]]))

    solved = []
    for cap in (1e1, 1e2, 1e3):
        g1, rho1 = cp.Variable(), cp.Variable()
        cons = [g1_plus_b1(g1, rho1, cp.bmat) << 0, g1 <= cap, rho1 >= 0]
        status, _ = solve(cp.Problem(cp.Minimize(rho1), cons), solver)
        solved.append({
            "gamma_1_cap": cap, "status": status,
            "rho_1": scalar_value(rho1) if status == SOLVED else None,
            "rho_1_expected": 1.0 / (cap - 2.0),
        })
    points = [
        {"rho_1": r, "gamma_1": 3.0 + 1.0 / r, "max_eig": max_eig(g1_plus_b1(3.0 + 1.0 / r, r, np.block))}
        for r in (1e-2, 1e-4, 1e-6)
    ]
    return {
        "criterion": "G_1 + B_1 <= 0",
        "feasible": True,
        "depends_on_L": False,
        "solver": solver,
        "p": 1.0,
        "min_rho_1_by_gamma_1_cap": solved,
        "feasible_points": points,
        "meaning": "feasible iff gamma_1 >= 1 + p^2 (1 + 1/rho_1): rho_1 -> 0 as gamma_1 grows, for any gain",
    }


def _check_sensitivity(D: np.ndarray, margin: float, solver: str) -> dict[str, Any]:
    """G_2 - B_2 >= 0 with rho_3, rho_4 >= margin and gamma_1 free."""
    ND = (N_RESIDUAL @ D)[0]
    n1 = N_RESIDUAL[0]
    p, g1, rho3, rho4 = cp.Variable(), cp.Variable(), cp.Variable(), cp.Variable()
    Frow = cp.reshape(cp.hstack([p * ND, p * n1, p * n1, p * n1]), (1, 16), order="C")
    lower = cp.bmat([
        [-rho3 * np.eye(4), np.zeros((4, 12))],
        [np.zeros((12, 4)), -rho4 * np.eye(12)],
    ])
    M = cp.bmat([[cp.reshape(rho3 - g1, (1, 1), order="C"), -Frow], [-Frow.T, lower]])
    cons = [sym(M) >> 0, rho3 >= margin, rho4 >= margin, p >= P_BOUNDS[0], p <= P_BOUNDS[1], g1 >= 0]
    status, _ = solve(cp.Problem(cp.Minimize(0), cons), solver)
    return {
        "criterion": "G_2 - B_2 >= 0",
        "feasible": False,
        "depends_on_L": False,
        "solver": solver,
        "status": status,
        "diagonal_entries": {"e_prev_block": "-rho_3", "attack_blocks": "-rho_4"},
        "evidence": "for the unit vector of the e_{i-1} slot, u^T (G_2 - B_2) u = -rho_3 < 0 for every rho_3 > 0",
    }
