"""The replay grid's fast paths (vehicle by vehicle over a grouped frame) against the
whole-frame polars reference, on frames where vehicles sample at different times and
disagree about the mode."""

from __future__ import annotations

import numpy as np
import polars as pl

from forensic.replay import _first_modes, _union_of_times


def _frame(seed: int) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    parts = []
    for v in range(4):
        t = np.unique(rng.choice(np.arange(0, 2000, 10), size=120, replace=False)) * 1_000_000
        mode = rng.integers(1, 4, t.size).astype(float)
        mode[rng.random(t.size) < 0.3] = np.nan  # null before a broadcast, between messages
        parts.append(pl.DataFrame({"t_ns": t.astype(np.int64), "vehicle": np.full(t.size, v, dtype=np.int16),
                                   "mode_ref": pl.Series(mode).fill_nan(None).cast(pl.Int8)}))
    return pl.concat(parts)


def _reference(frame: pl.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    modes = (frame.filter(pl.col("mode_ref").is_not_null()).group_by("t_ns")
             .agg(pl.col("mode_ref").first()).sort("t_ns"))
    return (frame["t_ns"].unique().sort().to_numpy(), modes["t_ns"].to_numpy(),
            modes["mode_ref"].to_numpy().astype(np.int64))


def test_union_and_first_modes_match_the_whole_frame_reference() -> None:
    for seed in range(5):
        frame = _frame(seed)
        union, mt, mv = _reference(frame)
        assert np.array_equal(_union_of_times(frame), union)
        got_t, got_m = _first_modes(frame)
        assert np.array_equal(got_t, mt) and np.array_equal(got_m, mv)
        # Not grouped by vehicle: the reference path itself, the same answer.
        shuffled = frame.sample(fraction=1.0, shuffle=True, seed=seed)
        ref = _reference(shuffled)
        assert np.array_equal(_union_of_times(shuffled), ref[0])
        got_t, got_m = _first_modes(shuffled)
        assert np.array_equal(got_t, ref[1]) and np.array_equal(got_m, ref[2])


def test_vehicles_on_one_clock_share_the_first_vehicles_times() -> None:
    t = np.arange(0, 50, dtype=np.int64) * 100_000_000
    frame = pl.concat([pl.DataFrame({"t_ns": t, "vehicle": np.full(t.size, v, dtype=np.int16),
                                     "mode_ref": pl.Series(np.full(t.size, v + 1), dtype=pl.Int8)})
                       for v in range(3)])
    assert np.array_equal(_union_of_times(frame), t)
    got_t, got_m = _first_modes(frame)
    assert np.array_equal(got_t, t) and np.all(got_m == 1)  # the first row in frame order: vehicle 0
