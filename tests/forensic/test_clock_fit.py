"""The clock fit (forensic/clock_fit.py): the least-squares line's deviations in closed form."""

from __future__ import annotations

import numpy as np
import polars as pl

from forensic.clock_fit import equal_steps, line_deviation, sample_numbers
from forensic.replay_grid import vehicle_period
from forensic.self_calibration import vehicle_estimate


def _jittered(n: int, period_ns: int, jitter_ns: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * period_ns
    return t + rng.integers(-jitter_ns, jitter_ns + 1, n)


def test_line_deviation_is_the_least_squares_residual() -> None:
    rng = np.random.default_rng(1)
    k = np.cumsum(rng.integers(1, 3, 5000)).astype(float)
    y = 12.5 + 0.1 * k + rng.normal(0.0, 1e-3, k.size)
    reference = y - np.polyval(np.polyfit(k, y, 1), k)
    np.testing.assert_allclose(line_deviation(k, y.copy()), reference, rtol=0, atol=1e-12)
    # The residual is orthogonal to the line's two columns.
    dev = line_deviation(k, y.copy())
    assert abs(dev.sum()) < 1e-9 and abs(np.dot(dev, k)) < 1e-6


def test_a_clock_of_equal_steps_has_no_deviation() -> None:
    t = 1_700_000_000_000_000_000 + np.arange(864_001, dtype=np.int64) * 100_000_000
    assert equal_steps(t) and not equal_steps(t[:1])
    assert vehicle_period(t) == (1e8, 0.0)
    rows = pl.DataFrame({"t_ns": t, "gap_m": np.ones(t.size), "speed_mps": np.ones(t.size),
                         "accel_mps2": np.zeros(t.size)})
    est = vehicle_estimate(rows)
    assert est is not None and est["jitter"] == 0.0 and est["period"] == 0.1


def test_jittered_clock_against_polyfit() -> None:
    t = _jittered(20_000, 100_000_000, 5_000_000)
    t = np.delete(t, [100, 101, 5000])  # missing samples skip numbers
    P, worst = vehicle_period(t) or (0.0, 0.0)
    d = np.diff(t).astype(float)
    k = sample_numbers(d, P)
    assert k[100] - k[99] == 3.0
    ref = (t - t[0]) - np.polyval(np.polyfit(k, t - t[0], 1), k)
    assert abs(worst - np.max(np.abs(ref)) / P) < 1e-9
    assert 0.04 < worst < 0.11  # +-5 ms of a 100 ms period, the fitted line near the nominal one
    rows = pl.DataFrame({"t_ns": t, "gap_m": np.ones(t.size), "speed_mps": np.ones(t.size),
                         "accel_mps2": np.zeros(t.size)})
    est = vehicle_estimate(rows)
    assert est is not None
    rel = (t - t[0]) / 1e9
    ref_s = rel - np.polyval(np.polyfit(k, rel, 1), k)
    assert abs(est["jitter"] - np.sqrt(3.0) * 1.4826 * np.median(np.abs(ref_s))) < 1e-12
    assert 0.006 < est["jitter"] < 0.007  # 1.28 times the half-width (the MAD of a uniform law, as a sigma)
