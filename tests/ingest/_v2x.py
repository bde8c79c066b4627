"""Shared helpers of the V2X log tests: simulated traces, comparisons, timeouts."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from polars.testing import assert_frame_equal

from forensic.profiles import builtin_profile
from forensic.scenarios import get_scenario, scenario_from_dict
from forensic.simulator import simulate
from forensic.trace import Trace

#: Contract columns compared between a simulated trace and its recording, ingested.
CONTRACT = ["t_ns", "vehicle", "vehicle_id", "pos_m", "speed_mps", "accel_mps2", "gap_m",
            "v2v_u_rx_mps2", "v2i_mode_rx", "mode_ref"]


@lru_cache(maxsize=8)
def paper_trace(name: str, duration_s: float = 30.0) -> Trace:
    """A built-in scenario simulated over ``duration_s`` (cached; do not mutate)."""
    sc = get_scenario(name).with_options(duration_s=duration_s)
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s))


@lru_cache(maxsize=2)
def tiny_trace() -> Trace:
    """Three vehicles over 2 s, V2V DoS on vehicle 2 from 1 s: small files for fuzzing."""
    sc = scenario_from_dict({"name": "tiny", "vehicles": 3, "duration_s": 2.0,
                             "attacks": [{"channel": "v2v", "kind": "dos", "vehicles": [2], "start_s": 1.0}]})
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s))


def assert_contract_equal(got: Trace, want: Trace) -> None:
    """Contract columns equal exactly (floats included), plus V2V seq and sender where received."""
    assert_frame_equal(got.frame.select(CONTRACT), want.frame.select(CONTRACT), check_exact=True)
    have = pl.col("v2v_u_rx_mps2").is_not_null()
    assert_frame_equal(got.frame.filter(have).select("v2v_seq", "v2v_sender"),
                       want.frame.filter(have).select("v2v_seq", "v2v_sender"), check_exact=True)
    assert got.frame.filter(~have)["v2v_seq"].null_count() == got.frame.filter(~have).height


def assert_contract_close(got: Trace, want: Trace, rtol: float = 1e-9) -> None:
    """As :func:`assert_contract_equal`, floats to ``rtol``: for a committed recording against
    a fresh simulation (a simulation's last bits depend on the machine's linear algebra)."""
    assert_floats_close(got.frame.select(CONTRACT), want.frame.select(CONTRACT), rtol)
    have = pl.col("v2v_u_rx_mps2").is_not_null()
    assert_frame_equal(got.frame.filter(have).select("v2v_seq", "v2v_sender"),
                       want.frame.filter(have).select("v2v_seq", "v2v_sender"), check_exact=True)


def assert_floats_close(got: pl.DataFrame, want: pl.DataFrame, rtol: float = 1e-9) -> None:
    """Same columns and rows; non-float columns equal, float columns to ``rtol`` (and as
    much absolute), nulls and NaN in the same places."""
    assert got.columns == want.columns and got.height == want.height
    floats = [c for c, t in got.schema.items() if t in (pl.Float64, pl.Float32)]
    assert_frame_equal(got.drop(floats), want.drop(floats))
    for c in floats:
        a, b = got[c].to_numpy(), want[c].to_numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)), c
        ok = ~np.isnan(a)
        assert np.allclose(a[ok], b[ok], rtol=rtol, atol=rtol), c


def message_count(trace: Trace) -> int:
    """Messages a recording of ``trace`` holds (meta + modes + states + receptions)."""
    f = trace.frame
    return (1 + f["t_ns"].n_unique() + f.height + int(f["v2v_u_rx_mps2"].is_not_null().sum())
            + int(f["v2i_mode_rx"].is_not_null().sum()))


def tree(path: Path) -> dict[str, bytes]:
    """Every file under a folder (or the file) with its bytes: to prove nothing changed."""
    if path.is_file():
        return {path.name: path.read_bytes()}
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    """Fail with TimeoutError when the block runs longer than ``seconds`` (a hang)."""
    def _alarm(_sig: int, _frame: Any) -> None:
        raise TimeoutError(f"no result within {seconds} s: the ingester hangs")

    previous: Callable[..., Any] | int | None = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
