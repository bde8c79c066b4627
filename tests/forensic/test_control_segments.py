"""Long logs for the noise-aware detector: segments, each with its own noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from forensic.attacks import Attack
from forensic.control_law import NoiseOptions
from forensic.control_residual import control_residuals
from forensic.control_segments import residuals_by_segment, run_noise_aware, segment_bounds
from forensic.errors import ConfigError
from forensic.impairments import GRADES
from forensic.observer import BankConfig, run_bank
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate


def test_segment_bounds() -> None:
    t = np.arange(0, 3600 * 2.2, 0.1)
    assert segment_bounds(t[: int(5400 / 0.1) + 1], 3600.0, 120.0) == [(0, 0, 54001)]
    assert segment_bounds(t, None, 120.0) == [(0, 0, t.size)]
    two = segment_bounds(t, 3600.0, 120.0)  # 2.2 h: the short rest joins the last segment
    assert [(a, b) for _, a, b in two] == [(0, 36000), (36000, t.size)]
    assert two[1][0] == 36000 - 1200
    three = segment_bounds(np.arange(0, 3600 * 2.6, 0.1), 3600.0, 120.0)
    assert len(three) == 3 and three[-1][1] == 72000


@pytest.fixture(scope="module")
def long_log():
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=800.0, impairments=GRADES["mid"],
                 attacks=(Attack("v2v", "fdi-offset", (4,), 500.0, value=0.2),))
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=4)
    return trace_to_inputs(tr, 1.0)[1]


def test_each_segment_is_the_detector_on_its_own_stretch(long_log) -> None:
    cfg = BankConfig(variant="control-residual", noise=NoiseOptions(segment_s=300.0, segment_overlap_s=120.0))
    seg = residuals_by_segment(long_log, cfg)
    bounds = segment_bounds(long_log.t_s, 300.0, 120.0)
    assert len(bounds) == 3  # 800 s: 300 s, 300 s and the 200 s rest
    warm, a, b = bounds[1]
    own = control_residuals(long_log.window(warm, b), cfg)
    assert np.array_equal(seg.statistic[a:b], own.statistic[a - warm:], equal_nan=True)
    assert np.array_equal(seg.j_det_mps2[a:b], own.j_det_mps2[a - warm:], equal_nan=True)
    noise = seg.noise[0]
    assert [s["start_s"] for s in noise["segments"]] == [0.0, pytest.approx(300.0, abs=0.2), pytest.approx(600.0, abs=0.2)]
    assert noise["segments"][1]["processed_from_s"] == pytest.approx(180.0, abs=0.2)
    assert noise["segment_reported"] in (0, 1, 2)
    assert noise["vehicles"] == noise["segments"][noise["segment_reported"]]["vehicles"]


def test_a_long_log_keeps_its_verdicts_when_segmented(long_log) -> None:
    """Segments of 300 s against the whole 800 s log at once: the same vehicles flagged (the
    attacked one after its start), and none isolated."""
    t = long_log.t_s
    verdicts = []
    for segment_s in (300.0, None):
        out = run_bank(long_log, BankConfig(variant="control-residual", noise=NoiseOptions(segment_s=segment_s)))
        verdicts.append([i + 1 for i, k in enumerate(out.detected_k[0]) if k >= 0])
        assert 4 in verdicts[-1] and 500.0 <= t[out.detected_k[0][3]] <= 505.0
        assert (out.isolated_k < 0).all()
    assert verdicts[0] == verdicts[1]


def test_segment_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="segment_s"):
        BankConfig(variant="control-residual", noise=NoiseOptions(segment_s=0.0)).validate()
    with pytest.raises(ConfigError, match="segment_overlap_s"):
        BankConfig(variant="control-residual", noise=NoiseOptions(segment_overlap_s=-1.0)).validate()
    assert NoiseOptions().to_json()["segment_s"] == 3600.0


@pytest.fixture(scope="module")
def mixed_batch():
    """Three 40 s runs on one grid: clean; a V2V DoS (messages missing); a data gap."""
    base = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=40.0)
    runs = [base, replace(base, attacks=(Attack("v2v", "dos", (3,), 15.0),)),
            replace(base, attacks=(Attack("v2v", "fdi-offset", (5,), 20.0, value=0.3),))]
    parts = [trace_to_inputs(simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=s), 1.0)[1]
             for s, sc in enumerate(runs)]
    K = min(p.shape[1] for p in parts)
    parts = [p.window(0, K) for p in parts]

    def stack(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts], axis=0)

    inp = replace(parts[0], **{f: stack(f) for f in ("gap_m", "speed_mps", "accel_mps2", "u_rx_mps2", "mode", "valid")},
                  truth_u_mps2=None)
    inp.valid[2, 900:950, 4] = False  # a data gap in the last run only
    return inp


def test_blocks_of_runs_give_the_whole_batch_bit_for_bit(mixed_batch) -> None:
    """The batch processed run by run (each block with the whole batch's decisions) against
    one pass: every output and every noise report the same."""
    assert np.isnan(mixed_batch.u_rx_mps2[1, :, 1:]).any() and not np.isnan(mixed_batch.u_rx_mps2[0, :, 1:]).any()
    cfg = BankConfig(variant="control-residual")
    whole = run_noise_aware(mixed_batch, cfg, block_runs=3)
    for block in (1, 2):
        part = run_noise_aware(mixed_batch, cfg, block_runs=block)
        for name in ("r_c", "psi_m", "deviation_mps2", "peak_r_c", "peak_psi"):
            assert np.array_equal(getattr(part, name), getattr(whole, name), equal_nan=True), name
        for name in ("valid", "gap_starts", "detected_k", "isolated_k"):
            assert np.array_equal(getattr(part, name), getattr(whole, name)), name
        assert part.noise == whole.noise
    assert (whole.detected_k[2] >= 0).any()  # the attacked follower is flagged
    lean = run_noise_aware(mixed_batch, cfg, series=False, block_runs=1)
    assert lean.r_c is None and lean.deviation_mps2 is None
    assert np.array_equal(lean.detected_k, whole.detected_k)
    with pytest.raises(ValueError, match="at least one run"):
        run_noise_aware(mixed_batch, cfg, block_runs=0)


def test_run_bank_is_the_blocked_detector(mixed_batch) -> None:
    cfg = BankConfig(variant="control-residual")
    out = run_bank(mixed_batch, cfg)
    ref = run_noise_aware(mixed_batch, cfg, block_runs=3)
    assert np.array_equal(out.r_c, ref.r_c, equal_nan=True) and out.noise == ref.noise
