"""Attack semantics in simulated traces (paper, section "Cyberattack policy")."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from forensic.attacks import TIME_TOL_S, Attack, parse_attack
from forensic.errors import ConfigError
from forensic.profiles import highway_profile
from forensic.scenarios import Scenario, Uncertainty
from forensic.simulator import simulate

PROFILE = highway_profile(20.0)


def _run(attacks: tuple[Attack, ...], n_vehicles: int = 6, duration_s: float = 12.0,
         rate_hz: float = 10.0, schedule: tuple[tuple[float, int], ...] = (), mode: int = 1,
         seed: int = 1) -> pl.DataFrame:
    sc = Scenario("atk", "", n_vehicles=n_vehicles, mode=mode, mode_schedule=schedule,
                  duration_s=duration_s, rate_hz=rate_hz, attacks=attacks,
                  uncertainty=Uncertainty(std=1.0), seed=seed)
    return simulate(sc, PROFILE).frame


def _col(frame: pl.DataFrame, vehicle: int, column: str) -> np.ndarray:
    """One vehicle's column in time order; nulls become NaN (floats) or -1 (ints)."""
    s = frame.filter(pl.col("vehicle") == vehicle).sort("t_ns")[column]
    if s.dtype.is_float():
        return s.fill_null(np.nan).to_numpy()
    if s.dtype.is_integer():
        return s.fill_null(-1).to_numpy()
    return s.to_numpy()


def _t(frame: pl.DataFrame) -> np.ndarray:
    return frame.filter(pl.col("vehicle") == 0).sort("t_ns")["t_ns"].to_numpy() / 1e9


def _between(t: np.ndarray, start: float, end: float = np.inf) -> np.ndarray:
    return (t >= start - 1e-9) & (t < end - 1e-9)


@pytest.mark.parametrize(("rate_hz", "start_s", "window_s"), [(10.0, 6.0, 2.0), (30.0, 3.7, 1.0), (10.0, 5.0, 0.7)])
def test_v2v_replay_repeats_the_recorded_window(rate_hz: float, start_s: float, window_s: float) -> None:
    frame = _run((Attack("v2v", "replay", (3,), start_s, window_s=window_s),), rate_hz=rate_hz, duration_s=9.0)
    t = _t(frame)
    pred_u = _col(frame, 2, "truth_u_mps2")
    pred_seq = _col(frame, 3, "v2v_seq")  # sequence numbers vehicle 3 received before the attack
    rx = _col(frame, 3, "v2v_u_rx_mps2")
    used = _col(frame, 3, "truth_v2v_u_used_mps2")
    seq = _col(frame, 3, "v2v_seq")
    k0 = int(np.flatnonzero(_between(t, start_s))[0])
    w = int(round(window_s * rate_hz))
    recorded = np.arange(k0 - w, k0)  # samples of [start - window, start)
    assert np.allclose(t[recorded[0]], start_s - window_s) and np.allclose(t[k0], start_s)
    replayed = np.arange(k0, t.size)
    src = recorded[(replayed - k0) % w]
    np.testing.assert_array_equal(rx[replayed], pred_u[src])
    np.testing.assert_array_equal(used[replayed], pred_u[src])
    np.testing.assert_array_equal(seq[replayed], pred_seq[src])  # original sequence numbers
    np.testing.assert_array_equal(seq[replayed], src)
    # Before the attack: the live value, in order.
    np.testing.assert_array_equal(rx[:k0], pred_u[:k0])
    np.testing.assert_array_equal(seq[:k0], np.arange(k0))
    truth = _col(frame, 3, "truth_v2v")
    np.testing.assert_array_equal(truth, _between(t, start_s))
    # The replay loops: the first replayed sample comes back after one window.
    assert rx[k0] == rx[k0 + w] == pred_u[k0 - w]


def test_v2v_dos_holds_the_value_of_t0_and_ends() -> None:
    start, end = 5.0, 8.0
    frame = _run((Attack("v2v", "dos", (2, 4), start, end_s=end),))
    t = _t(frame)
    act = _between(t, start, end)
    k_last = int(np.flatnonzero(act)[0]) - 1  # t0: the last sample before the start
    assert np.isclose(t[k_last], 4.9)
    for i in (2, 4):  # DDoS: each vehicle holds its own predecessor's value
        pred_u = _col(frame, i - 1, "truth_u_mps2")
        rx = _col(frame, i, "v2v_u_rx_mps2")
        used = _col(frame, i, "truth_v2v_u_used_mps2")
        assert np.isnan(rx[act]).all()  # no message
        assert (_col(frame, i, "v2v_seq")[act] == -1).all()
        assert (_col(frame, i, "v2v_sender")[act] == -1).all()
        np.testing.assert_array_equal(used[act], pred_u[k_last])
        assert np.ptp(pred_u[act]) > 1e-3  # the live value did change meanwhile
        # Intact outside the attack.
        np.testing.assert_array_equal(rx[~act], pred_u[~act])
        np.testing.assert_array_equal(used[~act], pred_u[~act])
        assert (_col(frame, i, "v2v_sender")[~act] == i - 1).all()
        np.testing.assert_array_equal(_col(frame, i, "truth_v2v"), act)
    np.testing.assert_array_equal(_col(frame, 3, "v2v_u_rx_mps2"), _col(frame, 2, "truth_u_mps2"))
    assert not _col(frame, 3, "truth_v2v").any()


def test_v2v_dos_cut_uses_zero() -> None:
    frame = _run((Attack("v2v", "dos-cut", (1,), 4.0),))
    act = _between(_t(frame), 4.0)
    assert np.isnan(_col(frame, 1, "v2v_u_rx_mps2")[act]).all()
    np.testing.assert_array_equal(_col(frame, 1, "truth_v2v_u_used_mps2")[act], 0.0)
    np.testing.assert_array_equal(_col(frame, 1, "truth_v2v_u_used_mps2")[~act],
                                  _col(frame, 0, "truth_u_mps2")[~act])


@pytest.mark.parametrize("kind", ["fdi", "fdi-offset"])
def test_v2v_fdi_values(kind: str) -> None:
    value = 1.7
    frame = _run((Attack("v2v", kind, (3,), 4.0, end_s=9.0, value=value),))
    act = _between(_t(frame), 4.0, 9.0)
    pred_u = _col(frame, 2, "truth_u_mps2")
    expected = np.where(act, value if kind == "fdi" else pred_u + value, pred_u)
    np.testing.assert_array_equal(_col(frame, 3, "v2v_u_rx_mps2"), expected)
    np.testing.assert_array_equal(_col(frame, 3, "truth_v2v_u_used_mps2"), expected)
    # A forged message still looks like the predecessor's: sender and counter kept.
    np.testing.assert_array_equal(_col(frame, 3, "v2v_seq"), np.arange(act.size))
    assert (_col(frame, 3, "v2v_sender") == 2).all()
    np.testing.assert_array_equal(_col(frame, 3, "truth_v2v"), act)


def test_v2i_fdi_runs_the_wrong_mode_from_start() -> None:
    frame = _run((Attack("v2i", "fdi", (3,), 4.0, mode=2),), duration_s=40.0)
    t = _t(frame)
    act = _between(t, 4.0)
    for i in range(6):
        np.testing.assert_array_equal(_col(frame, i, "mode_ref"), 1)  # infrastructure unchanged
    np.testing.assert_array_equal(_col(frame, 3, "truth_mode"), np.where(act, 2, 1))
    np.testing.assert_array_equal(_col(frame, 3, "v2i_mode_rx"), np.where(act, 2, 1))
    np.testing.assert_array_equal(_col(frame, 3, "truth_v2i"), act)
    for i in (1, 2, 4, 5):
        np.testing.assert_array_equal(_col(frame, i, "truth_mode"), 1)
        assert not _col(frame, i, "truth_v2i").any()
    assert not frame["truth_v2v"].any()
    # The compromised vehicle drifts to the urban spacing 5 + 1.2 v (multiplicative anomaly).
    gap, speed = _col(frame, 3, "gap_m"), _col(frame, 3, "speed_mps")
    assert abs(gap[-1] - (5.0 + 1.2 * speed[-1])) < abs(gap[-1] - (5.0 + 0.5 * speed[-1]))


def test_v2i_dos_keeps_the_mode_while_the_infrastructure_switches() -> None:
    frame = _run((Attack("v2i", "dos", (2,), 5.0),), schedule=((8.0, 2),))
    t = _t(frame)
    switched = _between(t, 8.0)
    act = _between(t, 5.0)
    np.testing.assert_array_equal(_col(frame, 2, "mode_ref"), np.where(switched, 2, 1))
    np.testing.assert_array_equal(_col(frame, 2, "truth_mode"), 1)  # kept mode of t0
    rx = _col(frame, 2, "v2i_mode_rx")
    assert (rx[act] == -1).all()  # no mode message
    np.testing.assert_array_equal(rx[~act], 1)
    np.testing.assert_array_equal(_col(frame, 2, "truth_v2i"), act)
    for i in (1, 3):  # the others follow the switch
        np.testing.assert_array_equal(_col(frame, i, "truth_mode"), np.where(switched, 2, 1))
        np.testing.assert_array_equal(_col(frame, i, "v2i_mode_rx"), np.where(switched, 2, 1))


def test_v2i_replay_loops_the_recorded_modes() -> None:
    frame = _run((Attack("v2i", "replay", (4,), 6.0, window_s=3.0),), schedule=((4.0, 2), (7.0, 1)))
    t = _t(frame)
    ref = _col(frame, 4, "mode_ref")
    k0, w = 60, 30
    idx = np.arange(k0, t.size)
    src = k0 - w + (idx - k0) % w
    np.testing.assert_array_equal(_col(frame, 4, "truth_mode")[idx], ref[src])
    np.testing.assert_array_equal(_col(frame, 4, "v2i_mode_rx")[idx], ref[src])
    np.testing.assert_array_equal(_col(frame, 4, "truth_mode")[:k0], ref[:k0])
    # Recorded [3, 6): highway for 1 s, urban for 2 s; replayed although the reference is back to 1.
    assert _col(frame, 4, "truth_mode")[k0 + 15] == 2 and ref[k0 + 15] == 1


@pytest.mark.parametrize(
    "attack",
    [
        Attack("v2v", "dos", (2,), 3.0, end_s=6.0),
        Attack("v2v", "dos-cut", (2,), 3.0, end_s=6.0),
        Attack("v2v", "fdi", (2,), 3.0, end_s=6.0, value=2.0),
        Attack("v2v", "fdi-offset", (2,), 3.0, end_s=6.0, value=2.0),
        Attack("v2v", "replay", (2,), 3.0, end_s=6.0, window_s=2.0),
        Attack("v2i", "fdi", (2,), 3.0, end_s=6.0, mode=2),
        Attack("v2i", "dos", (2,), 3.0, end_s=6.0),
    ],
    ids=lambda a: f"{a.channel}-{a.kind}",
)
@pytest.mark.parametrize("rate_hz", [10.0, 30.0])
def test_attack_with_end_ends_and_truth_is_exact(attack: Attack, rate_hz: float) -> None:
    frame = _run((attack,), duration_s=8.0, rate_hz=rate_hz, schedule=((3.5, 2),))
    t = _t(frame)
    act = _between(t, attack.start_s, attack.end_s)
    after = t >= attack.end_s - 1e-9
    truth_col = f"truth_{attack.channel}"
    for i in range(6):
        expected = act if i in attack.vehicles else np.zeros_like(act)
        np.testing.assert_array_equal(_col(frame, i, truth_col), expected)
    other = "truth_v2i" if attack.channel == "v2v" else "truth_v2v"
    assert not frame[other].any()
    # After the end the channel is intact again.
    rx = _col(frame, 2, "v2v_u_rx_mps2")
    pred_u = _col(frame, 1, "truth_u_mps2")
    np.testing.assert_array_equal(rx[after], pred_u[after])
    np.testing.assert_array_equal(_col(frame, 2, "truth_v2v_u_used_mps2")[after], pred_u[after])
    np.testing.assert_array_equal(_col(frame, 2, "v2i_mode_rx")[after], _col(frame, 2, "mode_ref")[after])
    np.testing.assert_array_equal(_col(frame, 2, "truth_mode")[after], _col(frame, 2, "mode_ref")[after])
    # ... and it acted during the attack.
    if attack.channel == "v2v":
        used = _col(frame, 2, "truth_v2v_u_used_mps2")
        assert not np.array_equal(used[act], pred_u[act])
    elif attack.kind == "fdi":
        assert (_col(frame, 2, "truth_mode")[act] == 2).all()
    else:
        assert (_col(frame, 2, "truth_mode")[act] == 1).all()


def test_onset_at_a_rate_whose_step_is_inexact() -> None:
    """Regression: at 30 Hz, 111 * (1/30) < 3.7; the attack must act from that sample, as
    the truth column says (it used to start one sample late)."""
    frame = _run((Attack("v2v", "fdi", (1,), 3.7, value=1.5),), n_vehicles=3, duration_s=5.0, rate_hz=30.0)
    assert 111 * (1.0 / 30.0) < 3.7  # the simulator's sample time k * dt
    assert _t(frame)[111] == 3.7  # (t_ns is rounded to the nanosecond)
    truth = _col(frame, 1, "truth_v2v")
    used = _col(frame, 1, "truth_v2v_u_used_mps2")
    assert truth[111] and not truth[110]
    assert used[111] == 1.5 and used[110] != 1.5
    assert Attack("v2v", "fdi", (1,), 3.7, value=1.5).active(111 / 30.0)


def test_attack_active_interval() -> None:
    a = Attack("v2v", "dos", (1,), 2.0, end_s=4.0)
    assert not a.active(1.99) and a.active(2.0) and a.active(2.0 - TIME_TOL_S / 2)
    assert a.active(3.999) and not a.active(4.0) and not a.active(4.0 - TIME_TOL_S / 2)
    assert Attack("v2i", "dos", (1,), 0.0).active(1e9)


def test_attack_json_round_trip() -> None:
    attacks = [
        Attack("v2v", "replay", (3,), 25.0, window_s=7.0),
        Attack("v2v", "fdi-offset", (1, 2), 5.0, end_s=9.0, value=-0.5),
        Attack("v2i", "fdi", (8,), 20.0, mode=2),
    ]
    for a in attacks:
        assert parse_attack(a.to_json(), "attacks[0]", 12, int) == a
    with pytest.raises(ConfigError, match=r"attacks\[0\]: expected a table"):
        parse_attack(["v2v"], "attacks[0]", 12, int)
