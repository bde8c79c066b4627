"""The law driven by the logged signals (forensic/identification_law.py, the default method
of ``identify``): the pieces, and recovery on simulations at the clean and mid grades."""

from __future__ import annotations

import math

import numpy as np
import pytest

from forensic import identification as idf
from forensic import identification_law as law
from forensic.identification_run import LogSignals, identification_grid, identify, law_data
from forensic.impairments import GRADES
from forensic.model import PlatoonModel
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate
from forensic.trace import Trace


def _trace(model: PlatoonModel, seed: int, grade: str, duration_s: float = 150.0) -> Trace:
    sc = Scenario("id", "", n_vehicles=3, mode=1, duration_s=duration_s, rate_hz=10.0,
                  uncertainty=Uncertainty(std=0.02), model=model, impairments=GRADES[grade])
    return simulate(sc, builtin_profile("urban", duration_s), seed=seed)


def _logs(trace: Trace) -> list[LogSignals]:
    return [LogSignals("sim", trace_to_inputs(trace, 1.0, grid=identification_grid(trace))[1])]


def _truth_vector(layout: law._Layout, true: dict[str, float], bias: float, gain: float = 0.0) -> np.ndarray:
    values = {**true, "accel_bias_mps2": bias, law.GAIN: gain}
    return np.array([values[n] for _, n in layout.names])


def test_the_nominal_grid_is_the_sample_clock_of_a_jittered_log() -> None:
    """The replay's regular grid takes the median step of jittered stamps as its period and
    drifts across the samples (its values blend neighbouring readings); the identification
    grid is the fitted clock: within 1 ms of every nominal sample time, one point per sample."""
    law_model, _ = idf.random_follower_law("acc", np.random.default_rng(0))
    trace = _trace(PlatoonModel(followers={2: law_model}), 0, "mid", 60.0)
    grid = identification_grid(trace)
    assert grid is not None and grid.size == 601
    nominal = int(trace.frame["t_ns"].to_numpy().min()) + np.arange(601) * 100_000_000
    assert np.max(np.abs(grid - nominal)) < 1_000_000
    clean = _trace(PlatoonModel(followers={2: law_model}), 0, "clean", 20.0)
    stamps = np.unique(clean.frame["t_ns"].to_numpy())
    clean_grid = identification_grid(clean)
    assert clean_grid is not None and np.array_equal(clean_grid, stamps)
    # Irregular stamps (no common clock): None, the replay's grid.
    frame = clean.frame.with_columns((clean.frame["t_ns"] + (clean.frame["t_ns"] // 7) % 60_000_000).alias("t_ns"))
    assert identification_grid(Trace(frame, clean.meta)) is None


def test_the_law_driven_by_the_logged_signals_predicts_the_acceleration_to_its_sensor_noise() -> None:
    """At the true parameters the prediction's error is the accelerometer's noise (0.1 m/s^2
    at mid, white) and nearly nothing on a clean log: the sensor noise the controller read
    is an input, not an error in variables."""
    for structure in ("acc", "cacc-u"):
        lw, true = idf.random_follower_law(structure, np.random.default_rng(5))
        for grade, lo, hi in (("mid", 0.09, 0.11), ("clean", 0.0, 0.01)):
            data = law_data(_logs(_trace(PlatoonModel(followers={2: lw}), 1, grade)), 2, PlatoonModel())
            layout = law._Layout(structure, (1,))
            x = _truth_vector(layout, true, GRADES[grade].bias_accel_mps2)
            r = (law.predict(layout, x, data) - data.a)[data.use]
            assert lo <= float(np.std(r)) <= hi, (structure, grade, np.std(r))
            assert abs(float(np.mean(r))) < 0.01


def test_step_changes_use_nothing_after_the_step_on_a_noisy_log() -> None:
    """A later sample's noise must not reach the law's reading of an earlier step (it drives
    the follower's later acceleration, which the fit would then explain by it); a clean log
    takes the next sample's difference."""
    rng = np.random.default_rng(1)
    t = np.arange(50) * 0.1
    q = np.column_stack([rng.normal(size=(50, 6)), np.ones(50)])
    noisy = law.step_changes(t, q, True)
    changed = q.copy()
    changed[30:] += 5.0
    assert np.array_equal(law.step_changes(t, changed, True)[:30], noisy[:30])
    assert np.allclose(noisy[:-1, 1], q[:-1, 2] * 0.1) and np.all(noisy[:, 2] == 0.0)
    clean = law.step_changes(t, q, False)
    assert np.allclose(clean[:-1, 0], np.diff(q[:, 0])) and np.all(clean[-1] == 0.0)


def test_the_kinematic_offsets_add_up_and_find_the_accelerometer_offset() -> None:
    """Each block: mean acceleration less its change of speed over its length; the blocks
    share their boundary speeds, so their changes add up to the run's; on a noisy drive
    with a 0.02 m/s^2 offset the weighted mean is within 3 se of it."""
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 150.0, 0.1)
    v_true = 10.0 + 3.0 * np.sin(t / 9.0)
    a_true = 3.0 / 9.0 * np.cos(t / 9.0)
    v = v_true + rng.normal(0.0, 0.1, t.size)
    a = a_true + 0.02 + rng.normal(0.0, 0.1, t.size)
    block = (t // 25.0).astype(np.int64)
    labels, est, se = law.kinematic_offsets(t, v, a, block)
    assert list(labels) == list(range(6))
    w = 1.0 / se**2
    mean = float(np.sum(w * est) / np.sum(w))
    assert abs(mean - 0.02) <= 3.0 / math.sqrt(float(np.sum(w)))
    assert np.all((se > 0.003) & (se < 0.02))  # about 0.1 / sqrt(250) from the accelerometer


def test_correlation_time() -> None:
    rng = np.random.default_rng(3)
    white = rng.normal(size=20_000)
    assert law.correlation_time(white) == pytest.approx(1.0, abs=0.1)
    ar = np.zeros(20_000)
    for k in range(1, ar.size):
        ar[k] = 0.8 * ar[k - 1] + white[k]
    assert law.correlation_time(ar) == pytest.approx(9.0, rel=0.25)  # (1 + 0.8) / (1 - 0.8)


@pytest.mark.parametrize("structure", ["acc", "human"])
def test_at_the_mid_grade_the_parameters_are_inside_their_intervals_and_the_structure_is_right(structure: str) -> None:
    """Two draws, 150 s at mid (sensor noise and offsets, V2V loss, jitter, a slow
    disturbance): every law parameter and the accelerometer offset inside its 95 %
    interval, and held-out BIC picks the true structure among all four. (The old
    output-error fit pushed the engine lag out of its interval and took ACC followers for
    human drivers.) The noise model's gain stays small: the accelerometer's noise dominates."""
    rng = np.random.default_rng(50 + idf.STRUCTURES.index(structure))
    for draw in range(2):
        lw, true = idf.random_follower_law(structure, rng)
        _, section = identify(_logs(_trace(PlatoonModel(followers={2: lw}), draw, "mid")), PlatoonModel(),
                              followers=[2])
        rep = section["followers"]["2"]
        assert rep["structure"] == structure, (draw, rep["candidates"])
        rows = {**rep["modes"]["1"], **rep["shared"]}
        truth = {**true, "accel_bias_mps2": 0.02}
        for name, row in rows.items():
            if name in truth:
                assert row["ci95"][0] <= truth[name] <= row["ci95"][1], (draw, name, row, truth[name])
        assert rows[law.GAIN]["estimate"] < 0.3
        assert rep["fit"]["residual_std"]["accel_mps2"] == pytest.approx(0.1, abs=0.015)


def test_a_clean_acc_follower_is_not_taken_for_a_cacc_one() -> None:
    """On a clean log the prediction's error is the plant's own process noise, coloured by the
    engine lag and read back by the controller; without the noise model the CACC structures'
    extra terms in the own acceleration fitted it (held-out BIC chose cacc-a for an ACC
    follower). The noise model's gain goes to 1 (the plant's state read from its
    accelerometer), and ACC is chosen."""
    lw, true = idf.random_follower_law("acc", np.random.default_rng(zlib_seed("clean/acc")))
    _, section = identify(_logs(_trace(PlatoonModel(followers={2: lw}), 0, "clean")), PlatoonModel(), followers=[2])
    rep = section["followers"]["2"]
    assert rep["structure"] == "acc", rep["candidates"]
    assert rep["shared"][law.GAIN]["estimate"] > 0.8
    for name in ("kp", "kd", "T", "engine_time_constant_s", "standstill_m"):
        row = rep["modes"]["1"].get(name) or rep["shared"][name]
        assert row["ci95"][0] <= true[name] <= row["ci95"][1], (name, row, true[name])


def zlib_seed(text: str) -> int:
    import zlib

    return zlib.crc32(text.encode())


def test_the_output_error_method_is_still_available_and_unknown_methods_are_refused() -> None:
    from forensic.errors import ConfigError

    lw, _ = idf.random_follower_law("acc", np.random.default_rng(9))
    logs = _logs(_trace(PlatoonModel(followers={2: lw}), 0, "clean", 120.0))
    _, section = identify(logs, PlatoonModel(), followers=[2], structures=("acc",), method="output-error")
    assert section["method"].startswith("output error") and "gap_m" in section["followers"]["2"]["fit"]["residual_std"]
    _, section = identify(logs, PlatoonModel(), followers=[2], structures=("acc",))
    assert section["method"] == __import__("forensic.identification_run", fromlist=["METHODS"]).METHODS["logged-inputs"]
    with pytest.raises(ConfigError, match="unknown identification method"):
        identify(logs, PlatoonModel(), followers=[2], method="nope")


def test_the_fit_states_the_laws_free_run_error_which_the_one_step_residual_hides() -> None:
    """On a clean log the noise model's gain goes to 1, so the fit's one-step residual is the
    accelerometer's next sample against its last one: small for any structure. The free-run
    error (gain 0, restarted from the measured acceleration every 2 s, as the output-error
    fit's windows) is the law's own: a CACC follower fitted with an ACC law (no V2V term)
    shows it, the right structure does not; the judgement reads it (model_judgement.fit_error)."""
    from forensic.model_judgement import fit_error

    lw, _ = idf.random_follower_law("cacc-u", np.random.default_rng(zlib_seed("clean/acc")))
    logs = _logs(_trace(PlatoonModel(followers={2: lw}), 0, "clean"))
    _, wrong = identify(logs, PlatoonModel(), followers=[2], structures=("acc",))
    _, right = identify(logs, PlatoonModel(), followers=[2], structures=("cacc-u",))
    w, r = wrong["followers"]["2"]["fit"], right["followers"]["2"]["fit"]
    assert w["residual_std"]["accel_mps2"] < 0.06 and r["residual_std"]["accel_mps2"] < 0.06
    assert w["free_run_std"]["accel_mps2"] > 2.5 * w["residual_std"]["accel_mps2"]
    assert w["free_run_std"]["accel_mps2"] > 2.5 * r["free_run_std"]["accel_mps2"]
    assert r["free_run_std"]["accel_mps2"] < 0.1
    assert fit_error({"followers": {"2": {"residual_std": w["residual_std"], "free_run_std": w["free_run_std"]}}}, 2) \
        == w["free_run_std"]["accel_mps2"]
    assert fit_error({"followers": {"2": {"residual_std": {"accel_mps2": 0.5}}}}, 2) == 0.5
