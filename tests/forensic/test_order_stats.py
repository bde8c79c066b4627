"""forensic/order_stats.py: the median in place, np.median's value bit for bit (a zero: its value)."""

from __future__ import annotations

import numpy as np
import pytest

from forensic.order_stats import median_in_place


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 1000, 1001, 864_000, 863_999])
def test_the_median_is_numpys_bit_for_bit(n: int) -> None:
    rng = np.random.default_rng(n)
    for x in (rng.normal(size=n), np.round(rng.normal(size=n), 1), np.cumsum(rng.normal(size=n)) * 1e-3,
              np.full(n, 0.1), rng.integers(0, 3, n).astype(float)):
        expected = np.median(x)
        y = x.copy()
        got = median_in_place(y)
        assert got == expected
        if expected != 0:  # bit for bit (a zero median may carry the other sign: the selections differ)
            assert np.float64(got).tobytes() == np.float64(expected).tobytes()
        np.testing.assert_array_equal(np.sort(y), np.sort(x))  # reordered, not changed


def test_nan_and_empty() -> None:
    assert np.isnan(median_in_place(np.array([1.0, np.nan, 2.0])))
    with pytest.raises(ValueError, match="empty"):
        median_in_place(np.zeros(0))
