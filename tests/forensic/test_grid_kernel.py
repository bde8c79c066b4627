"""The compiled placement of a vehicle's samples on the grid and of the modes
(forensic/grid_kernel.py) against the numpy code they replace, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from forensic.grid_kernel import modes_on_grid, on_grid
from forensic.replay import modes_at
from forensic.replay_grid import (
    _merge_first,
    _sample_at,
    _supported,
    grid_of,
    grid_step,
    union_of,
    vehicle_period,
)


def _jittered(rng: np.random.Generator, n: int, t0: int, period: int, jitter: int, drop: float) -> np.ndarray:
    t = t0 + np.arange(n, dtype=np.int64) * period + rng.integers(-jitter, jitter + 1, n)
    keep = rng.random(n) >= drop
    keep[0] = True
    return np.unique(t[keep])


@pytest.mark.parametrize("t0", [0, 1_734_000_000_123_456_789])  # epoch stamps: floats round them
@pytest.mark.parametrize("case", ["regular", "union", "gaps"])
def test_on_grid_equals_the_numpy_placement_and_interpolation(t0: int, case: str) -> None:
    rng = np.random.default_rng(7)
    period = 100_000_000
    if case == "regular":  # jittered clocks: the regular grid, samples to their nearest point
        tv = _jittered(rng, 600, t0, period, 5_000_000, 0.0)
        grid = t0 - 3_000_000 + np.round(np.arange(603) * 99_999_999.5).astype(np.int64)
    elif case == "union":  # a vehicle sampled at some of the union's times, exactly
        grid = t0 + np.arange(800, dtype=np.int64) * period
        tv = grid[np.sort(rng.choice(800, 500, replace=False))]
    else:  # long holes (gaps) and a grid past both ends
        tv = _jittered(rng, 700, t0, period, 20_000_000, 0.4)
        tv = tv[(tv < t0 + 20 * period) | (tv > t0 + 40 * period)]
        grid = t0 - 5 * period + np.arange(760, dtype=np.int64) * period + 1
    gap_ns = 2 * period
    cols = [rng.normal(size=tv.size) * 10 ** s for s in range(3)]
    cols[1][5] = cols[1][6]  # equal neighbours
    grid_f = grid.astype(float)
    pos, exact, supported, values = on_grid(tv, grid, grid_f, gap_ns, cols, grid_step(grid))
    want_pos, want_exact = _sample_at(tv, grid)
    np.testing.assert_array_equal(exact, want_exact)
    np.testing.assert_array_equal(pos[exact], want_pos[want_exact])
    if case == "union":
        np.testing.assert_array_equal(pos, want_pos)
    np.testing.assert_array_equal(supported, _supported(tv, grid, gap_ns))
    for col, got in zip(cols, values, strict=True):
        np.testing.assert_array_equal(got, np.interp(grid_f, tv.astype(float), col))
    assert supported.any() and (~supported).any()


def test_on_grid_edge_sizes() -> None:
    tv = np.array([5, 15], dtype=np.int64)
    for grid in (np.array([10], dtype=np.int64), np.array([0, 5, 10, 15, 20], dtype=np.int64)):
        pos, exact, supported, values = on_grid(tv, grid, grid.astype(float), 20, [np.array([1.0, 3.0])])
        want_pos, want_exact = _sample_at(tv, grid)
        np.testing.assert_array_equal(exact, want_exact)
        np.testing.assert_array_equal(pos[exact], want_pos[want_exact])
        np.testing.assert_array_equal(supported, _supported(tv, grid, 20))
        np.testing.assert_array_equal(values[0], np.interp(grid.astype(float), tv.astype(float), [1.0, 3.0]))
    one = np.array([7], dtype=np.int64)
    _, _, supported, values = on_grid(one, np.array([3, 7, 9], dtype=np.int64), np.array([3.0, 7.0, 9.0]), 5,
                                      [np.array([2.5])])
    np.testing.assert_array_equal(supported, [False, True, False])
    np.testing.assert_array_equal(values[0], [2.5, 2.5, 2.5])
    _, _, _, none = on_grid(one, np.array([7], dtype=np.int64), np.array([7.0]), 5, [])
    assert none.shape == (0, 1)


def test_modes_on_grid_equals_modes_at_of_the_merge() -> None:
    rng = np.random.default_rng(3)
    base = np.arange(0, 1000, 10, dtype=np.int64)
    parts = []
    for p in range(6):
        t = np.unique(np.concatenate([base[rng.random(base.size) < 0.5] + (p % 3), [5 + p]]))
        parts.append((t, rng.integers(-1, 4, t.size)))  # ties between parts, a negative value
    parts.append((np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)))  # a vehicle without records
    grid = np.arange(-20, 1020, 3, dtype=np.int64)
    mt, mv = _merge_first(parts)
    for default in (None, 9):
        mode, has, first = modes_on_grid(parts, grid)
        fill = default if default is not None else first
        np.testing.assert_array_equal(np.where(has, mode, fill), modes_at(mt, mv, grid, default, "x"))
    assert first == mv[0]
    assert (~has).any() and has.any()
    mode, has, first = modes_on_grid([(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))], grid)
    assert first is None and not has.any()


def test_union_of_equals_the_first_merge() -> None:
    rng = np.random.default_rng(5)
    same = np.arange(0, 500, 5, dtype=np.int64)
    assert np.array_equal(union_of([same, same.copy(), same.copy()]), same)
    parts = [_jittered(rng, 300, 0, 100, 10, 0.1) for _ in range(5)] + [same, np.zeros(0, dtype=np.int64)]
    np.testing.assert_array_equal(union_of(parts), _merge_first([(t, t) for t in parts])[0])
    assert union_of([]).size == 0


def test_regular_grid_of_jittered_clocks() -> None:
    rng = np.random.default_rng(9)
    clocks = [_jittered(rng, 600, 1_000 * v, 100_000_000, 5_000_000, 0.0) for v in range(12)]
    grid, choice = grid_of(union_of(clocks), [vehicle_period(t) for t in clocks])
    assert choice["kind"] == "regular" and choice["union_points"] > 7000 and grid.size == choice["points"]
