"""The batched simulator against the single-run path (simulate + trace_to_inputs), and the
chunked bank driver."""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from forensic.attacks import Attack
from forensic.batch import _MAX_GROUPS, map_chunks, simulate_batch
from forensic.calibration import _nominal_maxima
from forensic.errors import ConfigError
from forensic.observer import BankConfig, run_bank
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS, Scenario, Uncertainty
from forensic.simulator import simulate

FIELDS = ("gap_m", "speed_mps", "accel_mps2", "u_rx_mps2", "mode", "valid", "truth_u_mps2")


def _every_kind(duration_s: float = 40.0) -> list[Scenario]:
    """Runs covering every attack kind, attack ends, several attacks on one vehicle and a
    mode switch, all different (so some steps have many configurations)."""
    base = Scenario("k", "", n_vehicles=7, profile="highway", mode=1, duration_s=duration_s, rate_hz=20.0,
                    uncertainty=Uncertainty(measurement_std_mps=0.05))
    sets = [
        (Attack("v2v", "dos", (2,), 8.0),),
        (Attack("v2v", "dos-cut", (3, 4), 8.0, 20.0),),
        (Attack("v2v", "fdi", (1,), 9.0, value=1.5),),
        (Attack("v2v", "fdi-offset", (5,), 7.5, 25.0, value=-0.4),),
        (Attack("v2v", "replay", (6,), 10.0, window_s=4.0), Attack("v2v", "fdi", (6,), 15.0, 18.0, value=0.0)),
        (Attack("v2i", "fdi", (4,), 6.0, mode=2),),
        (Attack("v2i", "dos", (2,), 6.0),),
        (Attack("v2i", "replay", (3,), 14.0, window_s=6.0), Attack("v2v", "dos", (3, 4), 14.0)),
    ]
    return [replace(base, name=f"k{j}", seed=100 + j, attacks=a, mode_schedule=((11.0, 2),) if j >= 6 else ())
            for j, a in enumerate(sets)]


def _assert_same(scenarios: list[Scenario]) -> None:
    profiles = [builtin_profile(sc.profile, sc.duration_s) for sc in scenarios]
    sim = simulate_batch(scenarios, profiles)
    for b, (sc, prof) in enumerate(zip(scenarios, profiles, strict=True)):
        t_ns, single = trace_to_inputs(simulate(sc, prof), gap_s=1.0)
        np.testing.assert_array_equal(sim.t_ns, t_ns - t_ns[0])
        np.testing.assert_allclose(sim.inputs.t_s, single.t_s, rtol=0, atol=1e-12)
        for name in FIELDS:
            got = getattr(sim.inputs, name)[b:b + 1]
            want = getattr(single, name)
            assert got.shape == want.shape, name
            if want.dtype.kind == "f":
                np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=f"{sc.name} {name} NaN")
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, equal_nan=True, err_msg=f"{sc.name} {name}")
    return sim


def test_paper_scenarios_equal_the_single_run_path() -> None:
    scenarios = [BUILTIN_SCENARIOS[n].with_options(seed=7 + j) for j, n in
                 enumerate(("paper-v2v-replay", "paper-v2i-fdi", "paper-v2x-mixed"))]
    _assert_same(scenarios)


def test_every_attack_kind_equals_the_single_run_path() -> None:
    scenarios = _every_kind()
    sim = _assert_same(scenarios)
    # The truth columns too, and enough distinct configurations to use the stacked product.
    for b, sc in enumerate(scenarios):
        frame = simulate(sc, builtin_profile(sc.profile, sc.duration_s)).frame.sort(["vehicle", "t_ns"])
        n = sc.n_vehicles - 1
        for col, arr in (("truth_v2v", sim.truth_v2v), ("truth_v2i", sim.truth_v2i)):
            want = frame[col].to_numpy().reshape(n + 1, -1)[1:].T
            np.testing.assert_array_equal(arr[b], want, err_msg=f"{sc.name} {col}")
    k = int(round(16.0 * 20.0))
    keys = {(tuple(sim.truth_mode[b, k]), tuple(sim.truth_v2v[b, k])) for b in range(len(scenarios))}
    assert len(keys) > _MAX_GROUPS


def test_bank_flags_equal_on_batch_and_single_runs() -> None:
    scenarios = [BUILTIN_SCENARIOS[n].with_options(seed=3) for n in ("paper-v2i-fdi", "paper-v2x-mixed")]
    profiles = [builtin_profile(sc.profile, sc.duration_s) for sc in scenarios]
    batch = run_bank(simulate_batch(scenarios, profiles).inputs, BankConfig())
    for b, (sc, prof) in enumerate(zip(scenarios, profiles, strict=True)):
        single = run_bank(trace_to_inputs(simulate(sc, prof), 1.0)[1], BankConfig())
        np.testing.assert_array_equal(batch.detected_k[b], single.detected_k[0])
        np.testing.assert_array_equal(batch.isolated_k[b], single.isolated_k[0])
        np.testing.assert_allclose(batch.r_c[b], single.r_c[0], atol=1e-9, equal_nan=True)


def test_runs_must_share_the_grid() -> None:
    a = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    prof = builtin_profile("highway", 60.0)
    with pytest.raises(ConfigError, match="rate_hz"):
        simulate_batch([a, a.with_options(rate_hz=20.0)], [prof, prof])
    with pytest.raises(ConfigError, match="empty"):
        simulate_batch([], [])
    with pytest.raises(ConfigError, match="profiles"):
        simulate_batch([a], [prof, prof])


def test_map_chunks_is_independent_of_chunking_and_workers() -> None:
    scenarios = [replace(s, duration_s=20.0, rate_hz=10.0) for s in _every_kind()]
    scenarios = [replace(s, attacks=tuple(a for a in s.attacks if a.start_s < 15.0 and (a.window_s or 0) < 8))
                 for s in scenarios]
    profiles = [builtin_profile(sc.profile, sc.duration_s) for sc in scenarios]
    configs = {"recovered-control": BankConfig()}
    reducer = functools.partial(_nominal_maxima, cusum_drift_m=0.25, cusum_source="recovered-control")
    whole = map_chunks(scenarios, profiles, configs, reducer, chunk_runs=len(scenarios))[0]
    parts = map_chunks(scenarios, profiles, configs, reducer, chunk_runs=3, workers=2)
    assert len(parts) == 3
    for key in ("r_c", "psi", "cusum", "activation_k"):
        np.testing.assert_allclose(np.concatenate([p[key] for p in parts]), whole[key], rtol=0, atol=1e-9)
    with pytest.raises(ConfigError, match="chunk"):
        map_chunks(scenarios, profiles, configs, reducer, chunk_runs=0)


def _bank_threads_of_worker(sim, outputs) -> int:  # noqa: ANN001 - a map_chunks reducer
    from forensic.bank_blocks import bank_threads

    return bank_threads()


def test_worker_processes_share_the_cores_between_their_banks() -> None:
    from forensic.bank_blocks import bank_threads, set_bank_threads

    sc = replace(BUILTIN_SCENARIOS["paper-v2i-fdi"], duration_s=5.0, rate_hz=10.0)
    prof = builtin_profile(sc.profile, sc.duration_s)
    try:
        set_bank_threads(4)
        got = map_chunks([sc] * 4, [prof] * 4, {"r": BankConfig()}, _bank_threads_of_worker, chunk_runs=1, workers=2)
        assert got == [2, 2, 2, 2]
        set_bank_threads(1)
        got = map_chunks([sc] * 2, [prof] * 2, {"r": BankConfig()}, _bank_threads_of_worker, chunk_runs=1, workers=2)
        assert got == [1, 1]
    finally:
        set_bank_threads(None)
    assert bank_threads() >= 1
