"""The compiled bank in blocks of runs on threads (forensic/bank_blocks.py): every output
bit for bit the one pass over the whole batch, whatever the blocks and threads."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from forensic import bank_blocks
from forensic import observer as ob
from forensic.bank_kernel import KernelState, run_kernel
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS
from forensic.simulator import simulate


def _mixed_batch() -> ob.BankInputs:
    """Four runs that the batch's decisions treat differently from each run's own: run 0
    complete and without V2V loss, run 1 with a data gap, run 2 with lost V2V messages,
    run 3 a mode switch and a vehicle leaving."""
    sc = replace(BUILTIN_SCENARIOS["paper-v2x-mixed"], duration_s=30.0, rate_hz=20.0)
    parts = []
    for seed, schedule in ((0, ()), (1, ()), (2, ()), (3, ((20.0, 1),))):
        trace = simulate(replace(sc, mode_schedule=schedule), builtin_profile(sc.profile, sc.duration_s), seed=seed)
        parts.append(trace_to_inputs(trace, 1.0)[1])

    def stack(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts], axis=0)

    inputs = ob.BankInputs(parts[0].t_s, stack("gap_m"), stack("speed_mps"), stack("accel_mps2"),
                           stack("u_rx_mps2"), stack("mode"), stack("valid"), stack("truth_u_mps2"))
    t = inputs.t_s
    inputs.u_rx_mps2[[0, 1, 3]] = np.where(np.isnan(inputs.u_rx_mps2[[0, 1, 3]]), 0.0, inputs.u_rx_mps2[[0, 1, 3]])
    inputs.valid[1, (t > 8.0) & (t < 10.5), 3] = False
    drop = np.random.default_rng(5).random(inputs.u_rx_mps2.shape[1:]) < 0.3
    inputs.u_rx_mps2[2][drop] = np.nan
    inputs.valid[3, t > 25.0, 11] = False
    inputs.valid[3, :, 9] = False  # a vehicle never seen in one run
    return inputs


def _one_pass(inputs: ob.BankInputs, config: ob.BankConfig) -> ob.BankOutputs:
    """The bank in one pass over the whole batch (the path before blocks)."""
    disc = ob._Discretizer(config)
    prep = ob._prepare(inputs, config, disc.C)
    K, B, n = prep.h.shape
    cfg, tables = ob._step_tables(disc, config, inputs.t_s, np.asarray(inputs.mode), n)
    state = KernelState.empty(B, n)
    state.x[:] = prep.init(0)[None]
    out = run_kernel(ob._kernel_arrays(prep, inputs, config), disc.C, cfg, tables, config.variant, config.j_ds,
                     config.j_is, config.isolator_start_resolved == "detector", state, True)
    assert out is not None
    seen = np.zeros_like(prep.present)
    seen[1:] = np.logical_or.accumulate(prep.present[:-1], axis=0)
    return ob.BankOutputs(*out, ob._time_major(prep.present), state.detected, state.isolated,
                          ob._time_major(prep.restart & seen), state.peak_rc, state.peak_psi)


def _assert_identical(got: ob.BankOutputs, want: ob.BankOutputs, series: bool = True) -> None:
    for name in ("r_m", "r_c", "psi_m") if series else ():
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    for name in ("valid", "detected_k", "isolated_k", "gap_starts", "peak_r_c", "peak_psi"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


@pytest.mark.parametrize("variant", ["recovered-control", "measured-inputs", "paper", "paper-truth"])
@pytest.mark.parametrize("v2v_loss", ["hold", "either"])
def test_blocks_and_threads_give_the_one_pass_bit_for_bit(variant: str, v2v_loss: str) -> None:
    inputs = _mixed_batch()
    config = ob.BankConfig(variant=variant, v2v_loss=v2v_loss)
    want = _one_pass(inputs, config)
    assert (want.gap_starts.any(axis=1)).any() and (want.detected_k >= 0).any()
    for block_runs, threads in ((1, 2), (3, 2), (2, 1), (4, 1)):
        got = bank_blocks.run_compiled(inputs, config, True, block_runs=block_runs, threads=threads)
        _assert_identical(got, want)
        flags = bank_blocks.run_compiled(inputs, config, False, block_runs=block_runs, threads=threads)
        assert flags.r_c is None
        _assert_identical(flags, want, series=False)
    _assert_identical(ob.run_bank(inputs, config), want)


def test_the_batch_decides_for_every_block() -> None:
    """Each run alone would decide otherwise (complete, no V2V loss): the batch's decisions
    are the ones its blocks use."""
    inputs = _mixed_batch()
    whole = bank_blocks.batch_decisions(inputs)
    assert whole.uniform and whole.step0 == pytest.approx(0.05)
    assert not whole.all_present and whole.any_missing
    alone = bank_blocks.batch_decisions(bank_blocks._runs(inputs, 0, 1))
    assert alone.all_present and not alone.any_missing


def test_thread_setting() -> None:
    try:
        bank_blocks.set_bank_threads(3)
        assert bank_blocks.bank_threads() == 3
        bank_blocks.set_bank_threads(None)
        assert bank_blocks.bank_threads() >= 1
        with pytest.raises(ValueError, match="at least one thread"):
            bank_blocks.set_bank_threads(0)
    finally:
        bank_blocks.set_bank_threads(None)
    with pytest.raises(ValueError, match="at least one run"):
        bank_blocks.run_compiled(_mixed_batch(), ob.BankConfig(), block_runs=0)


def test_series_outputs_are_checked() -> None:
    inputs = _mixed_batch()
    config = ob.BankConfig()
    disc = ob._Discretizer(config)
    prep = ob._prepare(inputs, config, disc.C)
    K, B, n = prep.h.shape
    cfg, tables = ob._step_tables(disc, config, inputs.t_s, np.asarray(inputs.mode), n)
    with pytest.raises(ValueError, match="C-contiguous float64"):
        run_kernel(ob._kernel_arrays(prep, inputs, config), disc.C, cfg, tables, config.variant, config.j_ds,
                   config.j_is, True, KernelState.empty(B, n), True,
                   out=(np.empty((B, K, n)), np.empty((B, K, n)), np.empty((B, K - 1, n))))
