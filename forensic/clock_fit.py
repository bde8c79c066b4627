"""A vehicle's clock against its regular sequence of one nominal period: the step between
stamps, and the deviation of each stamp from the least-squares line through them.

Both the replay grid (:func:`forensic.replay_grid.vehicle_period`: whether a jittered log
goes on a regular grid) and the impairment estimate
(:func:`forensic.self_calibration.vehicle_estimate`: the stamp jitter) fit each vehicle's
clock. The fit is the closed form of the least-squares line on centred values, one pass
over the stamps for each sum (no ``polyfit``: its scaled least-squares solve cost 30 ms of
a 24-hour vehicle's 864,001 stamps, 24 fits a replay). A clock whose steps are all equal
lies on its line exactly: its deviations are zero, not the rounding noise of a solve
(docs/observer-bank.md, "Whole-process path, session 7").
"""

from __future__ import annotations

import numpy as np


def equal_steps(t_ns: np.ndarray) -> bool:
    """Whether every step between consecutive stamps is the same (integer ns; at least one step)."""
    if t_ns.size < 2:
        return False
    d = np.diff(t_ns)
    return bool(d.min() == d.max())


def sample_numbers(steps: np.ndarray, period: float) -> np.ndarray:
    """Each stamp's number in the regular sequence of ``period``: 0 for the first, then
    the steps in whole periods (at least one: a missing sample skips a number). ``steps``
    and ``period`` in one unit; returns (len(steps) + 1,) floats."""
    return np.concatenate([[0.0], np.cumsum(np.maximum(np.round(steps / period), 1.0))])


def line_deviation(k: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y`` minus the least-squares line through ``(k, y)``: (n,) floats, n >= 2.

    Closed form on centred values: ``b = sum(kc yc) / sum(kc^2)``, deviation ``yc - b kc``
    with ``kc = k - mean(k)``, ``yc = y - mean(y)`` (the intercept is the means').
    """
    kc = k - k.mean()
    yc = y - y.mean()
    denom = float(np.dot(kc, kc))
    slope = float(np.dot(kc, yc)) / denom if denom > 0 else 0.0
    yc -= slope * kc
    return yc
