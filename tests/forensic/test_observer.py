"""The observer bank: an analytic case, the paper's case studies, nominal runs, data gaps,
variants, configuration checks and the fast path against the step-by-step reference."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import polars as pl
import pytest
from scipy.linalg import expm

from forensic import observer as ob
from forensic.attacks import Attack
from forensic.errors import ConfigError, ModelError
from forensic.model import PlatoonModel, matrices_for
from forensic.paper import DEFAULT_C, PAPER_GAINS
from forensic.profiles import LeaderProfile, builtin_profile
from forensic.replay import replay, trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS, Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import Trace

# The paper's claims (PAPER_NOTES table): detection delay bound (s) from the attack start,
# isolation delay bound (s) from the detection (the isolator's activation).
CLAIMS = {
    "paper-v2v-replay": {"attacked": {3}, "v2i": set(), "start": 25.0, "detect_within": 5.0},
    "paper-v2i-fdi": {"attacked": {8}, "v2i": {8}, "start": 20.0, "detect_within": 2.0, "isolate_within": 2.0},
    "paper-v2x-mixed": {"attacked": {5, 6, 7}, "v2i": {6}, "start": 25.0, "detect_within": 4.0, "isolate_within": 2.0},
}


def _replay(trace: Trace, variant: str = ob.REFERENCE_VARIANT):
    return replay(trace, ob.BankConfig(variant=variant))


def _flags(result) -> tuple[dict[int, float], dict[int, float]]:
    t = result.inputs.t_s
    o = result.outputs
    det = {j + 1: float(t[k]) for j, k in enumerate(o.detected_k[0]) if k >= 0}
    iso = {j + 1: float(t[k]) for j, k in enumerate(o.isolated_k[0]) if k >= 0}
    return det, iso


def _assert_same(fast: ob.BankOutputs, ref: ob.BankOutputs, atol: float = 1e-9) -> None:
    """The compiled path's outputs equal the reference path's (series, flags, peaks)."""
    for name in ("r_m", "r_c", "psi_m"):
        got, want = getattr(fast, name), getattr(ref, name)
        if got is None or want is None:
            continue
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=name)
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, equal_nan=True, err_msg=name)
    np.testing.assert_array_equal(fast.detected_k, ref.detected_k)
    np.testing.assert_array_equal(fast.isolated_k, ref.isolated_k)
    np.testing.assert_allclose(fast.peak_r_c, ref.peak_r_c, rtol=0, atol=atol)
    np.testing.assert_allclose(fast.peak_psi, ref.peak_psi, rtol=0, atol=atol)
    np.testing.assert_array_equal(fast.valid, ref.valid)
    np.testing.assert_array_equal(fast.gap_starts, ref.gap_starts)


def test_analytic_single_observer_under_constant_v2v_offset() -> None:
    """One follower behind a constant-speed leader; from t0 it receives u_0 + delta.

    With exact inputs the detector error obeys de/dt = (A - L C) e + D[:, 3] delta, so
    r(t) = N (A - L C)^-1 (expm((A - L C)(t - t0)) - I) D[:, 3] delta in closed form."""
    model = PlatoonModel()
    delta, t0 = 0.6, 5.0
    scenario = Scenario(
        "analytic", "", n_vehicles=2, mode=1, duration_s=20.0, rate_hz=100.0,
        attacks=(Attack("v2v", "fdi-offset", (1,), t0, value=delta),),
        uncertainty=Uncertainty(std=0.0),
    )
    leader = LeaderProfile("constant", np.array([0.0, 30.0]), np.array([22.0, 22.0]))
    result = _replay(simulate(scenario, leader))
    M = matrices_for(model, 1)
    F = M.A - PAPER_GAINS[1] @ DEFAULT_C
    t = result.inputs.t_s
    expected = np.zeros_like(t)
    for k, tk in enumerate(t):
        if tk > t0:
            e = np.linalg.solve(F, (expm(F * (tk - t0)) - np.eye(4)) @ M.D[:, 3] * delta)
            expected[k] = e[0]
    got = result.outputs.r_m[0, :, 0]
    scale = np.max(np.abs(expected))
    assert scale > 0.5  # the offset is visible
    np.testing.assert_allclose(got, expected, atol=2e-3 * scale)
    # Residual r_c = r^2 for the default variant.
    np.testing.assert_allclose(result.outputs.r_c[0, :, 0], got**2)


@pytest.mark.parametrize("name", sorted(CLAIMS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_case_studies_default_variant(name: str, seed: int) -> None:
    """Flags on exactly the attacked vehicles, within the paper's times; isolation only
    where V2I is attacked, within 2 s of the isolator's activation."""
    claim = CLAIMS[name]
    sc = BUILTIN_SCENARIOS[name]
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=seed)
    det, iso = _flags(_replay(trace))
    assert set(det) == claim["attacked"]
    assert set(iso) == claim["v2i"]
    for vehicle, t_det in det.items():
        assert claim["start"] <= t_det <= claim["start"] + claim["detect_within"], (vehicle, t_det)
    for vehicle, t_iso in iso.items():
        assert 0.0 <= t_iso - det[vehicle] <= claim["isolate_within"], (vehicle, t_iso)


@pytest.mark.parametrize("rate_hz", [10.0, 100.0])
def test_paper_case_studies_do_not_depend_on_the_rate(rate_hz: float) -> None:
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(rate_hz=rate_hz)
    det, iso = _flags(_replay(simulate(sc, builtin_profile(sc.profile, sc.duration_s))))
    assert set(det) == {5, 6, 7} and set(iso) == {6}


def _batch_of_seeds(name: str, seeds: range, duration_s: float | None = None) -> ob.BankInputs:
    sc = BUILTIN_SCENARIOS[name].with_options(duration_s=duration_s)
    profile = builtin_profile(sc.profile, sc.duration_s)
    parts = [trace_to_inputs(simulate(sc, profile, seed=s), 1.0)[1] for s in seeds]
    stack = lambda name: np.concatenate([getattr(p, name) for p in parts], axis=0)  # noqa: E731
    return ob.BankInputs(parts[0].t_s, stack("gap_m"), stack("speed_mps"), stack("accel_mps2"),
                         stack("u_rx_mps2"), stack("mode"), stack("valid"))


@pytest.mark.parametrize("name", ["nominal-highway", "nominal-urban"])
def test_no_flag_on_nominal_runs_over_20_seeds_full_udds_duration(name: str) -> None:
    """The paper's noise, 20 seeds, the full UDDS duration (1369 s): no V2X flag at all."""
    inputs = _batch_of_seeds(name, range(20), duration_s=1369.0)
    out = ob.run_bank(inputs, ob.BankConfig())
    assert inputs.t_s[-1] == pytest.approx(1369.0)
    assert (out.detected_k < 0).all()
    assert (out.isolated_k < 0).all()
    # And a margin: the largest nominal r_c stays well under J_DS.
    assert np.nanmax(out.r_c) < 0.6 * ob.BankConfig().j_ds


def test_batch_equals_one_run_at_a_time() -> None:
    inputs = _batch_of_seeds("paper-v2i-fdi", range(3))
    batch = ob.run_bank(inputs, ob.BankConfig())
    for b in range(3):
        one = ob.BankInputs(inputs.t_s, *(getattr(inputs, f)[b:b + 1] for f in
                                          ("gap_m", "speed_mps", "accel_mps2", "u_rx_mps2", "mode", "valid")))
        single = ob.run_bank(one, ob.BankConfig())
        np.testing.assert_allclose(single.r_c[0], batch.r_c[b], rtol=0, atol=1e-12, equal_nan=True)
        assert (single.detected_k[0] == batch.detected_k[b]).all()


@pytest.mark.parametrize("name", sorted(CLAIMS) + ["nominal-highway"])
def test_fast_path_equals_step_by_step_reference(name: str) -> None:
    sc = BUILTIN_SCENARIOS[name].with_options(duration_s=60.0)
    _, inputs = trace_to_inputs(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), 1.0)
    _assert_same(ob.run_bank(inputs, ob.BankConfig()), ob.run_bank_reference(inputs, ob.BankConfig()))


def test_literal_variant_masks_and_propagates_in_the_mixed_case() -> None:
    """PAPER_NOTES item 4, measured: the literal scheme misses vehicle 7 and falsely flags
    and isolates vehicle 8, behind the attacked ones; the default variant does not."""
    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"]
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    det, iso = _flags(_replay(trace, "paper"))
    assert 7 not in det and 8 in det and 8 in iso
    det_default, _ = _flags(_replay(trace))
    assert set(det_default) == {5, 6, 7}


def test_measured_inputs_variant_propagates_v2i_attack_downstream() -> None:
    """PAPER_NOTES item 6: with the predecessor's *estimated* control, vehicle 9 behind the
    V2I-attacked vehicle 8 is flagged too."""
    sc = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    det, _ = _flags(_replay(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), "measured-inputs"))
    assert {8, 9} <= set(det)


def test_paper_truth_needs_truth() -> None:
    sc = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    _, inputs = trace_to_inputs(trace, 1.0)
    inputs.truth_u_mps2 = None
    with pytest.raises(ConfigError, match="paper-truth"):
        ob.run_bank(inputs, ob.BankConfig(variant="paper-truth"))


@pytest.mark.parametrize("order", [[0, 1], [0, 2], [2, 1]], ids=["h,v", "h,a", "a,v"])
def test_unstable_output_orderings_are_refused(order: list[int]) -> None:
    """PAPER_NOTES item 1: y = [h; v], [h; a], [a; v] make the highway observer unstable."""
    C = np.zeros((2, 4))
    C[0, order[0]] = 1.0
    C[1, order[1]] = 1.0
    with pytest.raises(ModelError, match="not stable"):
        ob.BankConfig(C=C).validate()


@pytest.mark.parametrize("order", [[1, 2], [1, 0], [2, 0]], ids=["v,a", "v,h", "a,h"])
def test_stable_output_orderings_are_accepted(order: list[int]) -> None:
    C = np.zeros((2, 4))
    C[0, order[0]] = 1.0
    C[1, order[1]] = 1.0
    ob.BankConfig(C=C).validate()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"variant": "nope"}, "unknown variant"),
        ({"C": np.zeros((2, 3))}, "q x 4"),
        ({"C": np.array([[0.0, 1.0, 0.0, 1.0]])}, "last column"),
        ({"J_DS": 0.0}, "thresholds"),
        ({"gap_s": -1.0}, "gap_s"),
        ({"detector_gains": {1: PAPER_GAINS[1]}}, "no gain for mode 2"),
        ({"isolator_gains": {1: PAPER_GAINS[1], 2: np.zeros((4, 3))}}, "shape"),
    ],
)
def test_invalid_configurations(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ob.BankConfig(**kwargs).validate()


def _drop(trace: Trace, vehicle: int, t_from: float, t_to: float) -> Trace:
    t0 = trace.t0_ns
    keep = ~((pl.col("vehicle") == vehicle) & (pl.col("t_ns") >= t0 + int(t_from * 1e9))
             & (pl.col("t_ns") < t0 + int(t_to * 1e9)))
    return Trace(trace.frame.filter(keep), trace.meta)


def test_data_gap_reinitialises_and_is_not_an_attack() -> None:
    sc = BUILTIN_SCENARIOS["nominal-highway"].with_options(duration_s=120.0)
    trace = _drop(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), 4, 40.0, 47.0)
    result = _replay(trace)
    det, _ = _flags(result)
    assert det == {}
    restarts = np.nonzero(result.outputs.gap_starts[0, :, 3])[0]  # follower 4
    assert restarts.size == 1 and result.inputs.t_s[restarts[0]] == pytest.approx(47.0)
    # Vehicle 5 loses its predecessor's data over the same window: re-initialised too.
    assert result.outputs.gap_starts[0, :, 4].sum() == 1
    assert np.isnan(result.outputs.r_c[0, 410:470, 3]).all()


def test_short_missing_samples_are_interpolated_not_gaps() -> None:
    """Samples missing for less than gap_s are bridged: no restart, no flag."""
    sc = BUILTIN_SCENARIOS["nominal-highway"].with_options(duration_s=60.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    frame = trace.frame.with_row_index().filter((pl.col("index") % 7 != 3) | (pl.col("vehicle") == 0))
    result = _replay(Trace(frame.drop("index"), trace.meta))
    assert not result.outputs.gap_starts.any()
    assert _flags(result) == ({}, {})


def test_non_uniform_steps_still_detect_and_stay_quiet() -> None:
    """A jittered 20 Hz grid with random drops: same verdicts as the regular grid."""
    rng = np.random.default_rng(7)
    sc = BUILTIN_SCENARIOS["paper-v2i-fdi"].with_options(rate_hz=20.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    times = trace.frame.filter(pl.col("vehicle") == 0)["t_ns"].to_numpy()
    keep = times[(rng.random(times.size) > 0.3) | (np.arange(times.size) == 0)]
    frame = trace.frame.filter(pl.col("t_ns").is_in(keep.tolist()))
    result = _replay(Trace(frame, trace.meta))
    assert np.unique(np.diff(result.t_ns)).size > 3  # really non-uniform
    det, iso = _flags(result)
    assert set(det) == {8} and set(iso) == {8}
    assert 20.0 <= det[8] <= 22.0


def test_vehicle_leaving_the_platoon() -> None:
    sc = BUILTIN_SCENARIOS["nominal-highway"].with_options(duration_s=60.0)
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    trace = _drop(trace, 11, 30.0, 61.0)
    result = _replay(trace)
    assert _flags(result) == ({}, {})
    assert np.isnan(result.outputs.r_c[0, 301:, 10]).all()
    assert np.isfinite(result.outputs.r_c[0, :300, 10]).all()


def test_recovered_control_is_exact_for_a_quadratic_acceleration() -> None:
    t = np.array([0.0, 0.1, 0.25, 0.3, 0.5])
    a = 1.0 + 2.0 * t  # linear: central differences are exact on any grid
    u = ob.recovered_control(a[:, None], t, 0.1)
    np.testing.assert_allclose(u[:, 0], a + 0.1 * 2.0)
    missing = a.copy()
    missing[2] = np.nan
    u2 = ob.recovered_control(missing[:, None], t, 0.1)
    assert u2[2, 0] == 0.0
    np.testing.assert_allclose(u2[[0, 1, 3, 4], 0], a[[0, 1, 3, 4]] + 0.2)


def test_hold_last() -> None:
    x = np.array([np.nan, 1.0, np.nan, np.nan, 3.0, np.nan])
    np.testing.assert_array_equal(ob.hold_last(x[:, None], axis=0)[:, 0], [np.nan, 1, 1, 1, 3, 3])
    # The bank's (B, K, n) messages take the compiled pass: the numpy pass's values bit for bit,
    # on a strided view too (the followers' column of the inputs).
    rng = np.random.default_rng(3)
    rx = rng.normal(size=(4, 40, 6))
    rx[rng.random(rx.shape) < 0.6] = np.nan
    rx[0, 5, 2] = -0.0
    view = rx[:, :, 1:]
    fast = ob.hold_last(view, axis=1)
    slow = np.swapaxes(ob.hold_last(np.swapaxes(view, 0, 1), axis=0), 0, 1)  # the numpy pass
    assert np.array_equal(np.isnan(fast), np.isnan(slow))
    assert np.array_equal(np.nan_to_num(fast).view(np.int64), np.nan_to_num(slow).view(np.int64))


def test_mode_switch_during_a_run_is_followed() -> None:
    """The infrastructure switches highway -> urban at 30 s: the bank switches with it."""
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=60.0, mode_schedule=((30.0, 2),))
    result = _replay(simulate(sc, builtin_profile(sc.profile, sc.duration_s)))
    assert set(np.unique(result.inputs.mode).tolist()) == {1, 2}
    assert _flags(result) == ({}, {})


@pytest.mark.parametrize("name", sorted(CLAIMS))
def test_flags_only_mode_equals_series_mode(name: str) -> None:
    """series=False (Monte Carlo) gives the same flags and peaks as the full series."""
    sc = BUILTIN_SCENARIOS[name]
    _, inputs = trace_to_inputs(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), 1.0)
    full = ob.run_bank(inputs, ob.BankConfig())
    flags = ob.run_bank(inputs, ob.BankConfig(), series=False)
    assert flags.r_c is None and flags.psi_m is None
    np.testing.assert_array_equal(full.detected_k, flags.detected_k)
    np.testing.assert_array_equal(full.isolated_k, flags.isolated_k)
    np.testing.assert_allclose(full.peak_r_c, flags.peak_r_c, atol=1e-12)
    np.testing.assert_allclose(full.peak_psi, flags.peak_psi, atol=1e-12)
    np.testing.assert_allclose(np.nanmax(full.r_c, axis=1), full.peak_r_c)


def test_isolator_start_from_measurements_widens_the_v2v_margin() -> None:
    """Starting the isolator from the measurements at the flag (default of the measured
    variants) leaves the V2V-only isolator residual far under J_IS; starting it from the
    detector's state (as printed) brings it close to J_IS."""
    sc = BUILTIN_SCENARIOS["paper-v2v-replay"]
    _, inputs = trace_to_inputs(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), 1.0)
    measured = ob.run_bank(inputs, ob.BankConfig())
    printed = ob.run_bank(inputs, ob.BankConfig(isolator_start="detector"))
    assert ob.BankConfig().isolator_start_resolved == "measured"
    assert ob.BankConfig(variant="paper").isolator_start_resolved == "detector"
    assert measured.peak_psi[0, 2] < 0.3 * ob.BankConfig().j_is < printed.peak_psi[0, 2]
    assert (measured.isolated_k < 0).all() and (printed.isolated_k < 0).all()
    with pytest.raises(ConfigError, match="isolator_start"):
        ob.BankConfig(isolator_start="nope").validate()


def test_link_cut_dos_is_not_isolated_as_v2i_with_either_loss_policy() -> None:
    """Under v2v/dos-cut the vehicle drops the feed-forward; an isolator that only holds the
    last message mismatches and isolates it as V2I. With v2v_loss='either' (default of the
    measured variants) a V2I flag needs both hypotheses to miss."""
    sc = replace(BUILTIN_SCENARIOS["nominal-highway"], duration_s=60.0,
                 attacks=(Attack("v2v", "dos-cut", (4,), 20.0),))
    _, inputs = trace_to_inputs(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), 1.0)
    hold = ob.run_bank(inputs, ob.BankConfig(v2v_loss="hold"))
    either = ob.run_bank(inputs, ob.BankConfig())
    assert ob.BankConfig().v2v_loss_resolved == "either"
    assert ob.BankConfig(variant="paper").v2v_loss_resolved == "hold"
    assert hold.detected_k[0, 3] >= 0 and hold.isolated_k[0, 3] >= 0
    assert either.detected_k[0, 3] >= 0 and either.isolated_k[0, 3] < 0
    flags = ob.run_bank(inputs, ob.BankConfig(), series=False)
    np.testing.assert_allclose(flags.peak_psi, either.peak_psi, atol=1e-12)
    _assert_same(either, ob.run_bank_reference(inputs, ob.BankConfig()))
    with pytest.raises(ConfigError, match="v2v_loss"):
        ob.BankConfig(v2v_loss="nope").validate()


def test_fast_path_equals_reference_on_non_uniform_steps_with_a_mode_switch() -> None:
    """The per-sample-configuration branch of the fast path (jittered steps, a mode switch,
    a DoS that brings in the second loss hypothesis) against the step-by-step reference."""
    rng = np.random.default_rng(3)
    sc = replace(BUILTIN_SCENARIOS["paper-v2x-mixed"], duration_s=40.0, rate_hz=20.0, mode_schedule=((30.0, 1),))
    trace = simulate(sc, builtin_profile(sc.profile, sc.duration_s))
    times = trace.frame.filter(pl.col("vehicle") == 0)["t_ns"].to_numpy()
    keep = times[(rng.random(times.size) > 0.25) | (np.arange(times.size) == 0)]
    _, inputs = trace_to_inputs(Trace(trace.frame.filter(pl.col("t_ns").is_in(keep.tolist())), trace.meta), 1.0)
    assert np.unique(np.diff(inputs.t_s).round(6)).size > 2 and len(np.unique(inputs.mode)) == 2
    cfg = ob.BankConfig()
    disc = ob._Discretizer(cfg)
    assert ob._prepare(inputs, cfg, disc.C).u_iso_alt is not None
    _assert_same(ob.run_bank(inputs, cfg), ob.run_bank_reference(inputs, cfg))


def thinned_batch(parts: list[Trace], rng: np.random.Generator) -> ob.BankInputs:
    """Simulated runs of one grid as one batch, with about 20 % of the grid times dropped
    (the first kept): non-uniform steps for every run, the truth included."""
    times = parts[0].frame.filter(pl.col("vehicle") == 0)["t_ns"].to_numpy()
    keep = times[(rng.random(times.size) > 0.2) | (np.arange(times.size) == 0)]
    ins = [trace_to_inputs(Trace(p.frame.filter(pl.col("t_ns").is_in(keep.tolist())), p.meta), 1.0)[1]
           for p in parts]

    def stack(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in ins], axis=0)

    return ob.BankInputs(ins[0].t_s, stack("gap_m"), stack("speed_mps"), stack("accel_mps2"),
                         stack("u_rx_mps2"), stack("mode"), stack("valid"), stack("truth_u_mps2"))


def _hard_inputs() -> tuple[ob.BankInputs, np.ndarray]:
    """Two runs with everything the recursion must follow: jittered (non-uniform) steps,
    a mode switch in one run only, a data gap (restart) and a vehicle leaving and coming
    back, V2V messages lost (both loss hypotheses), V2X and V2I attacks; with the truth."""
    rng = np.random.default_rng(11)
    sc = replace(BUILTIN_SCENARIOS["paper-v2x-mixed"], duration_s=40.0, rate_hz=20.0)
    parts = []
    for seed, schedule in ((0, ((30.0, 2),)), (1, ())):
        trace = simulate(replace(sc, mode_schedule=schedule), builtin_profile(sc.profile, sc.duration_s), seed=seed)
        parts.append(trace)
    inputs = thinned_batch(parts, rng)
    t = inputs.t_s
    gap = (t > 12.0) & (t < 14.5)  # vehicle 4 has no data for 2.5 s: a restart
    inputs.valid[0, gap, 4] = False
    inputs.gap_m[1, (t > 20.0) & (t < 21.7), 7] = np.nan  # a headway sensor dropout
    inputs.valid[1, t > 35.0, 11] = False  # the last vehicle leaves
    drop = rng.random(inputs.u_rx_mps2.shape) < 0.3
    inputs.u_rx_mps2[drop] = np.nan
    return inputs, t


@pytest.mark.parametrize("variant", ["recovered-control", "measured-inputs", "paper", "paper-truth"])
@pytest.mark.parametrize("v2v_loss", ["hold", "drop", "either"])
def test_compiled_path_equals_reference_for_every_variant(variant: str, v2v_loss: str) -> None:
    """Every observer variant and loss hypothesis through the compiled recursion against the
    step-by-step reference, to 1e-9: non-uniform steps, mode switches, gaps, restarts."""
    inputs, t = _hard_inputs()
    assert np.unique(np.diff(t).round(6)).size > 2
    for start in ("detector", "measured"):
        cfg = ob.BankConfig(variant=variant, v2v_loss=v2v_loss, isolator_start=start)
        ref = ob.run_bank_reference(inputs, cfg)
        assert (ref.gap_starts.any(axis=1)).any() and (ref.detected_k >= 0).any()
        _assert_same(ob.run_bank(inputs, cfg), ref)
        flags = ob.run_bank(inputs, cfg, series=False)
        assert flags.r_c is None
        _assert_same(flags, ref)


def test_compiled_recursion_resumes_across_chunks_of_time() -> None:
    """The kernel carried across chunks of time (a tiny chunk of 7 samples, each with its
    one-sample look-ahead) gives exactly the single pass: series, flags and peaks."""
    from forensic.bank_kernel import KernelState, run_kernel

    inputs, t = _hard_inputs()
    cfg = ob.BankConfig(variant="paper")
    disc = ob._Discretizer(cfg)
    prep = ob._prepare(inputs, cfg, disc.C)
    cfg_idx, tables = ob._step_tables(disc, cfg, t, np.asarray(inputs.mode), inputs.shape[2])
    arrays = ob._kernel_arrays(prep, inputs, cfg)
    K, B, n = prep.h.shape
    whole = KernelState.empty(B, n)
    whole.x[:] = prep.init(0)[None]
    ref = run_kernel(arrays, disc.C, cfg_idx, tables, cfg.variant, cfg.j_ds, cfg.j_is, True, whole, True)
    state = KernelState.empty(B, n)
    state.x[:] = prep.init(0)[None]
    parts = []
    for k0 in range(0, K, 7):
        k1 = min(k0 + 8, K)  # one look-ahead sample, unless the last chunk
        last = k1 == K
        piece = {name: a[:, k0:k1] for name, a in arrays.items()}
        parts.append(run_kernel(piece, disc.C, cfg_idx[:, k0:k1], tables, cfg.variant, cfg.j_ds, cfg.j_is, True,
                                state, True, last_chunk=last))
        state.offset = k0 + 7
        if last:
            break
    for c in range(3):
        np.testing.assert_array_equal(np.concatenate([p[c] for p in parts], axis=1), ref[c])
    np.testing.assert_array_equal(state.detected, whole.detected)
    np.testing.assert_array_equal(state.isolated, whole.isolated)
    np.testing.assert_array_equal(state.peak_psi, whole.peak_psi)
    assert (whole.detected >= 0).any()
