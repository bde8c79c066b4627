"""LMI building blocks shared by the gain synthesis, the gain analysis and Theorem 1's check.

Each builder takes either numpy arrays (to re-check a solution) or cvxpy expressions (to
solve), so the matrix that is checked after solving is assembled by the same code as the
one that was solved. State ``e = zeta - hat zeta`` (4,), residual ``r = N e`` (m).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import cvxpy as cp
import numpy as np

#: Residual row ``N = [1 0 0 0]`` (1, 4): ``r = h - hat h`` in m.
N_RESIDUAL: np.ndarray = np.array([[1.0, 0.0, 0.0, 0.0]])
N_RESIDUAL.setflags(write=False)

#: Statuses accepted as a solution; ``*_inaccurate`` and everything else count as failure.
SOLVED = "optimal"


def uncertainty_input() -> np.ndarray:
    """Input matrix (4, 3) of the uncertainty ``w``: ``[I3; 0]`` (eq. single_aug).

    ``w = [w_h (m/s), w_v (m/s^2), w_a (m/s^3)]`` enters the first three state equations.
    """
    return np.vstack([np.eye(3), np.zeros((1, 3))])


def sym(M: Any) -> Any:
    """``(M + M^T) / 2`` for numpy arrays and cvxpy expressions."""
    return (M + M.T) / 2


def lyapunov_lmi(PAL: Any, P: Any, decay_rate_per_s: float) -> Any:
    """``He(P A_L) + 2 lambda P`` (4, 4); ``< 0`` with ``P > 0`` gives decay rate lambda.

    Args:
        PAL: ``P (A - L C)`` (4, 4), or ``P A - Y C`` with ``Y = P L``.
        P: Lyapunov matrix (4, 4).
        decay_rate_per_s: lambda in 1/s.
    """
    return sym(PAL + PAL.T + 2.0 * decay_rate_per_s * P)


def brl_lmi(PAL: Any, P: Any, B: np.ndarray, gamma: Any, bmat: Callable[[list[list[Any]]], Any]) -> Any:
    """Bounded-real-lemma matrix (n + m + 1, n + m + 1) for ``(A_L, B, N)``.

    ``[[He(P A_L), P B, N^T], [B^T P, -gamma I_m, 0], [N, 0, -gamma]] < 0`` with ``P > 0``
    certifies ``||N (sI - A_L)^-1 B||_inf < gamma``, i.e.
    ``int r^2 dt <= gamma^2 int |input|^2 dt`` from rest.

    Args:
        PAL: ``P A_L`` (4, 4) (numpy or cvxpy).
        P: (4, 4).
        B: input matrix (4, m).
        gamma: the bound (scalar, numpy or cvxpy).
        bmat: ``np.block`` or ``cvxpy.bmat``.
    """
    m = B.shape[1]
    return sym(
        bmat(
            [
                [PAL + PAL.T, P @ B, N_RESIDUAL.T],
                [B.T @ P, -gamma * np.eye(m), np.zeros((m, 1))],
                [N_RESIDUAL, np.zeros((1, m)), -gamma * np.eye(1)],
            ]
        )
    )


def gkyp_lowband_lmi(
    AL: np.ndarray, b: np.ndarray, Q: Any, Pg: Any, beta: Any, band_rad_s: float,
    bmat: Callable[[list[list[Any]]], Any],
) -> Any:
    """Generalized KYP matrix (5, 5) of a low-frequency lower bound (Iwasaki and Hara).

    ``[A_L b; I 0]^T [[-Q, Pg], [Pg, varpi^2 Q]] [A_L b; I 0] + diag(-N^T N, beta) <= 0``
    with ``Q >= 0`` holds iff ``|N (j w I - A_L)^-1 b|^2 >= beta`` for all ``|w| <= varpi``
    (exact, for a fixed gain).

    Args:
        AL: ``A - L C`` (4, 4), numeric.
        b: one attack input column (4, 1).
        Q, Pg: multipliers (4, 4), symmetric (``Pg`` need not be definite).
        beta: the lower bound on ``|G|^2``.
        band_rad_s: varpi in rad/s.
        bmat: ``np.block`` or ``cvxpy.bmat``.
    """
    Mx = np.block([[AL, b], [np.eye(4), np.zeros((4, 1))]])
    Pi = bmat([[-Q, Pg], [Pg, band_rad_s**2 * Q]])
    Theta = bmat([[-N_RESIDUAL.T @ N_RESIDUAL, np.zeros((4, 1))], [np.zeros((1, 4)), beta * np.eye(1)]])
    return sym(Mx.T @ Pi @ Mx + Theta)


def scalar_value(expr: Any) -> float:
    """The solved value of a scalar cvxpy variable or expression.

    Raises:
        ValueError: the problem has no solution (the value is None).
    """
    if expr.value is None:
        raise ValueError("no solved value (the problem was not solved)")
    return float(expr.value)


def max_eig(M: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric part of ``M``."""
    return float(np.linalg.eigvalsh(sym(np.asarray(M, dtype=float))).max())


def min_eig(M: np.ndarray) -> float:
    """Smallest eigenvalue of the symmetric part of ``M``."""
    return float(np.linalg.eigvalsh(sym(np.asarray(M, dtype=float))).min())


def solve(problem: cp.Problem, solver: str) -> tuple[str, float]:
    """Solve; returns ``(status, seconds)``. A solver exception becomes ``solver_error``.

    cvxpy's "may be inaccurate" warning is silenced: the status carries it (callers accept
    only ``optimal``), and library code keeps stderr clean.
    """
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=solver)
        status = str(problem.status)
    except cp.error.SolverError:
        status = "solver_error"
    return status, time.perf_counter() - start


def eigen_json(values: np.ndarray) -> list[list[float]]:
    """Eigenvalues as ``[[re, im], ...]`` sorted by real then imaginary part (deterministic)."""
    pairs = sorted((float(v.real), float(v.imag)) for v in np.asarray(values, dtype=complex))
    return [[re, 0.0 if im == 0 else im] for re, im in pairs]


def frequency_response(AL: np.ndarray, B: np.ndarray, omegas_rad_s: np.ndarray) -> np.ndarray:
    """``N (j w I - A_L)^-1 B`` on a grid: (len(omegas), m), complex."""
    eye = np.eye(AL.shape[0])
    return np.array([(N_RESIDUAL @ np.linalg.solve(1j * w * eye - AL, B))[0] for w in omegas_rad_s])
