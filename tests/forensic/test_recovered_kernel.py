"""The compiled recovered control (forensic/recovered_kernel.py) against numpy's passes of
forensic.observer.recovered_control, bit for bit, on every path."""

from __future__ import annotations

import numpy as np
import pytest

from forensic.observer import WholeLog, recovered_control


@pytest.mark.parametrize("uneven", [False, True])
@pytest.mark.parametrize("holes", [False, True])
@pytest.mark.parametrize("lags", [False, True])
def test_compiled_recovered_control_is_numpys(uneven: bool, holes: bool, lags: bool) -> None:
    rng = np.random.default_rng(2)
    B, K, n1 = 3, 400, 6
    step = np.full(K - 1, 0.1)
    if uneven:
        step += rng.uniform(-0.01, 0.01, K - 1)
    t = np.concatenate([[0.0], np.cumsum(step)])
    a = rng.normal(size=(B, K, n1))
    valid = np.ones((B, K, n1), dtype=bool)
    if holes:
        valid[rng.random(valid.shape) < 0.15] = False
        a[0, 5:9, 2] = np.nan  # NaN where valid: not ok either
        valid[1, :, 3] = False  # a vehicle without any sample
        valid[2, 1::2, 4] = False  # isolated samples: no slope on either side
    sigma = np.linspace(0.3, 0.8, n1) if lags else 0.5
    got = recovered_control(a, t, sigma, valid, axis=1)
    want = recovered_control(a, t, sigma, valid, axis=1, compiled=False)
    np.testing.assert_array_equal(got, want)
    assert np.isfinite(got).all()
    # A chunk given the whole log's decisions takes the whole log's formulas.
    whole = WholeLog(uniform=not uneven, step0=float(t[1] - t[0]), all_present=not holes, any_missing=False)
    np.testing.assert_array_equal(recovered_control(a, t, sigma, valid, axis=1, whole=whole),
                                  recovered_control(a, t, sigma, valid, axis=1, whole=whole, compiled=False))


def test_two_samples_and_other_layouts_keep_numpy() -> None:
    a = np.array([[[0.0, 1.0], [2.0, 5.0]]])
    t = np.array([0.0, 0.5])
    np.testing.assert_array_equal(recovered_control(a, t, 0.4, axis=1),
                                  recovered_control(a, t, 0.4, axis=1, compiled=False))
    np.testing.assert_array_equal(recovered_control(a[0], t, 0.4), a[0] + 0.4 * np.array([[4.0, 8.0], [4.0, 8.0]]))
