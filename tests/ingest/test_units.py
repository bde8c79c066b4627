"""Unit conversion: exact legal factors, alike on numbers, arrays and polars expressions."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from ingest import units


def test_exact_factors() -> None:
    assert units.ft_to_m(1.0) == 0.3048
    assert units.ftps_to_mps(10.0) == pytest.approx(3.048, abs=1e-15)
    assert units.ftps2_to_mps2(1.0) == 0.3048
    assert units.mph_to_mps(1.0) == pytest.approx(0.44704, abs=1e-15)
    assert units.kph_to_mps(36.0) == pytest.approx(10.0, abs=1e-12)
    assert units.m_to_mi(1609.344) == 1.0
    assert units.mps_to_mph(units.mph_to_mps(56.7)) == pytest.approx(56.7, abs=1e-12)


def test_time_stays_integer() -> None:
    assert units.ms_to_ns(1_118_846_980_200) == 1_118_846_980_200_000_000
    assert isinstance(units.ms_to_ns(5), int)
    assert units.s_to_ns(1.5) == 1_500_000_000
    assert units.s_to_ns(0.1 + 0.2) == 300_000_000
    assert units.ns_to_s(2_500_000_000) == 2.5


def test_numpy_and_polars() -> None:
    np.testing.assert_allclose(units.ft_to_m(np.array([0.0, 10.0])), [0.0, 3.048])
    df = pl.DataFrame({"ft": [100.0], "ms": [1_000]}).select(
        units.ft_to_m(pl.col("ft")).alias("m"), units.ms_to_ns(pl.col("ms")).alias("ns"))
    assert df.row(0) == (pytest.approx(30.48), 1_000_000_000)
    assert df.schema["ns"] == pl.Int64
