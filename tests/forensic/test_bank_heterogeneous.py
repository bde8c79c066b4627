"""The per-follower bank: each follower's own law (gains, engine lag, standstill, V2V
feed-forward) in the model, the simulator, the compiled kernel and its reference."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import polars as pl
import pytest

from forensic import observer as ob
from forensic.errors import ConfigError
from forensic.model import (
    HIGHWAY,
    URBAN,
    DrivingMode,
    FollowerModel,
    PlatoonModel,
    cacc_control_rate,
    follower_matrices,
    matrices_for,
)
from forensic.profiles import LeaderProfile, builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import BUILTIN_SCENARIOS, Scenario, Uncertainty
from forensic.simulator import simulate
from tests.forensic.test_observer import _assert_same, thinned_batch

#: The paper's JSON of the default model, as it was before followers existed.
OLD_DEFAULT_JSON = {
    "modes": [
        {"index": 1, "name": "highway", "gains": [0.2, 1.0, 2.0], "time_headway_s": 0.5},
        {"index": 2, "name": "urban", "gains": [0.2, 2.0, -0.6], "time_headway_s": 1.2},
    ],
    "engine_time_constant_s": 0.1, "standstill_m": 5.0, "vehicle_length_m": 4.5,
}


def heterogeneous_model() -> PlatoonModel:
    """Follower 2: other gains and engine lag; 4: an ACC (no V2V); 5: a CACC feeding
    forward the predecessor's acceleration; the others: the paper's law."""
    other = FollowerModel({1: replace(HIGHWAY, gains=(0.3, 0.8, 1.5), time_headway_s=0.6),
                           2: replace(URBAN, gains=(0.25, 1.8, -0.4), time_headway_s=1.1)}, 0.25, 3.5)
    acc = FollowerModel({1: replace(HIGHWAY, gains=(0.3, 1.2, 0.0), time_headway_s=1.0, ff_u=0.0,
                                    law_time_constant_s=0.6),
                         2: replace(URBAN, gains=(0.3, 1.5, 0.0), time_headway_s=1.4, ff_u=0.0,
                                    law_time_constant_s=0.8)}, 0.3, 4.0)
    cacc_a = FollowerModel({1: replace(HIGHWAY, ff_u=0.0, ff_a=0.8),
                            2: replace(URBAN, ff_u=0.0, ff_a=0.7)}, 0.15, 5.0)
    return PlatoonModel(followers={2: other, 4: acc, 5: cacc_a})


def test_default_model_json_is_unchanged_and_round_trips() -> None:
    assert PlatoonModel().to_json() == OLD_DEFAULT_JSON
    assert PlatoonModel.from_json(json.loads(json.dumps(OLD_DEFAULT_JSON))) == PlatoonModel()
    het = heterogeneous_model()
    back = PlatoonModel.from_json(json.loads(json.dumps(het.to_json())))
    assert back == het
    assert back.for_follower(4).mode(1).ff_u == 0.0 and back.for_follower(4).mode(1).law_tau_s == 0.6
    assert back.for_follower(3) == PlatoonModel()
    assert not het.is_homogeneous and PlatoonModel().is_homogeneous


@pytest.mark.parametrize(("change", "message"), [
    (lambda d: d["followers"]["2"].pop("engine_time_constant_s"), "followers.2: invalid or missing field"),
    (lambda d: d["followers"].update({"x": d["followers"]["2"]}), "followers.x: the follower index"),
    (lambda d: d["followers"]["2"]["modes"].pop(), "follower 2 has modes [1], the platoon [1, 2]"),
    (lambda d: d["followers"]["4"]["modes"][0].update({"law_time_constant_s": -1}), "law_time_constant_s must be > 0"),
    (lambda d: d.update({"followers": [1]}), "followers must be an object"),
])
def test_bad_follower_entries_are_refused_with_their_place(change, message: str) -> None:
    data = json.loads(json.dumps(heterogeneous_model().to_json()))
    change(data)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        PlatoonModel.from_json(data)


def test_paper_law_matrices_are_the_papers_bit_for_bit() -> None:
    """With ff_u = 1, ff_a = 0 and no law time constant, the matrices are the paper's
    formula (as written before the extension), bit for bit."""
    for mode in (HIGHWAY, URBAN):
        kp, kd, kdd = mode.gains
        T, sigma = mode.time_headway_s, 0.1
        k = np.array([kp, kd, kdd])
        Ac = (k / T) @ np.array([[1.0, -T, 0.0], [0.0, -1.0, -T], [0.0, 0.0, T / sigma - 1.0]])
        M = follower_matrices(mode, sigma)
        assert np.array_equal(M.A[3, :3], Ac) and M.A[3, 3] == -(1.0 / T + kdd / sigma)
        assert M.D[3, 3] == 1.0 / T and M.H[3] == kp / T


@pytest.mark.parametrize("follower", [2, 4, 5])
def test_extended_law_matrices_equal_the_hand_law(follower: int) -> None:
    """Row u of A and D against :func:`cacc_control_rate` at random states."""
    rng = np.random.default_rng(follower)
    own = heterogeneous_model().for_follower(follower)
    for index in own.modes:
        mode = own.mode(index)
        M = matrices_for(own, index)
        for _ in range(5):
            z, z_prev = rng.normal(size=3), rng.normal(size=3)
            u, u_prev = rng.normal(), rng.normal()
            want = cacc_control_rate(mode, own.engine_time_constant_s, own.standstill_m, z, u, z_prev, u_prev)
            got = M.A[3] @ np.r_[z, u] + M.D[3] @ np.r_[z_prev, u_prev] - M.H[3] * own.standstill_m
            assert got == pytest.approx(want, abs=1e-12)


def _het_scenario(**kw) -> Scenario:
    base = replace(BUILTIN_SCENARIOS["paper-v2x-mixed"], duration_s=40.0, rate_hz=20.0)
    return replace(base, model=heterogeneous_model(), **kw)


def test_simulator_drives_each_follower_with_its_own_law() -> None:
    """At a constant speed each follower settles at its own spacing ``s_i + T_i v``."""
    sc = Scenario("het", "", n_vehicles=7, mode=1, duration_s=120.0, rate_hz=10.0,
                  uncertainty=Uncertainty(std=0.0), model=heterogeneous_model())
    leader = LeaderProfile("ramp", np.array([0.0, 20.0, 120.0]), np.array([15.0, 22.0, 22.0]))
    tr = simulate(sc, leader)
    last = tr.frame.filter(pl.col("t_ns") == tr.frame["t_ns"].max()).sort("vehicle")
    for i in range(1, 7):
        own = sc.model.for_follower(i)
        row = last.filter(pl.col("vehicle") == i)
        assert row["gap_m"][0] == pytest.approx(own.equilibrium_gap_m(22.0, 1), abs=1e-3)
    assert json.loads(json.dumps(tr.meta["platoon"]["model"])) == sc.model.to_json()


def _het_inputs() -> ob.BankInputs:
    """Two runs of the heterogeneous platoon with jittered steps, a mode switch in one run,
    V2V losses and attacks: everything the recursion must follow."""
    rng = np.random.default_rng(5)
    sc = _het_scenario()
    parts = [simulate(replace(sc, mode_schedule=schedule), builtin_profile(sc.profile, sc.duration_s), seed=seed)
             for seed, schedule in ((0, ((25.0, 2),)), (1, ()))]
    inputs = thinned_batch(parts, rng)
    inputs.u_rx_mps2[rng.random(inputs.u_rx_mps2.shape) < 0.3] = np.nan
    return inputs


@pytest.mark.parametrize("variant", ["recovered-control", "measured-inputs", "paper", "paper-truth"])
def test_kernel_equals_reference_on_a_heterogeneous_platoon(variant: str) -> None:
    inputs = _het_inputs()
    cfg = ob.BankConfig(variant=variant, model=heterogeneous_model())
    disc = ob._Discretizer(cfg)
    table, _ = ob._step_tables(disc, cfg, inputs.t_s, np.asarray(inputs.mode), inputs.shape[2])
    assert len(np.unique(table[0, 0])) == 4  # four follower laws in the first step
    ref = ob.run_bank_reference(inputs, cfg)
    assert (ref.detected_k >= 0).any()
    _assert_same(ob.run_bank(inputs, cfg), ref)
    _assert_same(ob.run_bank(inputs, cfg, series=False), ref)


def test_homogeneous_followers_entries_change_nothing() -> None:
    """Followers listed with the platoon's own law give bit-identical outputs."""
    inputs = _het_inputs()
    same = PlatoonModel(followers={i: FollowerModel(dict(PlatoonModel().modes), 0.1, 5.0) for i in (1, 3)})
    assert same.is_homogeneous
    a = ob.run_bank(inputs, ob.BankConfig(model=same))
    b = ob.run_bank(inputs, ob.BankConfig())
    for name in ("r_m", "r_c", "psi_m", "detected_k", "isolated_k", "peak_r_c", "peak_psi"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


def test_bank_with_the_true_law_is_quiet_where_the_papers_law_is_not() -> None:
    """A nominal heterogeneous platoon: the bank with each follower's own law flags no one;
    with the paper's law it flags the followers whose law differs."""
    sc = replace(_het_scenario(), attacks=(), mode_schedule=(), uncertainty=Uncertainty(std=0.0))
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=0)
    inputs = trace_to_inputs(tr, 1.0)[1]
    true = ob.run_bank(inputs, ob.BankConfig(model=heterogeneous_model()))
    paper = ob.run_bank(inputs, ob.BankConfig())
    assert (true.detected_k < 0).all()
    assert set(np.flatnonzero(paper.detected_k[0] >= 0) + 1) & {2, 4, 5}


def test_unstable_observer_for_one_follower_names_it() -> None:
    bad = FollowerModel({1: replace(HIGHWAY, gains=(-5.0, -5.0, 0.0)), 2: URBAN}, 0.1, 5.0)
    with pytest.raises(Exception, match="for follower 3"):
        ob.BankConfig(model=PlatoonModel(followers={3: bad})).validate()


def test_driving_mode_defaults_are_the_papers_law() -> None:
    m = DrivingMode(1, "x", (0.1, 0.2, 0.3), 0.7)
    assert m.is_paper_law and m.law_tau_s == 0.7 and m.to_json() == {
        "index": 1, "name": "x", "gains": [0.1, 0.2, 0.3], "time_headway_s": 0.7}
