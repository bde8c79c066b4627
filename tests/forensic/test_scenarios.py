"""Scenarios: the built-in case studies and the validation of custom TOML files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from forensic.attacks import Attack
from forensic.errors import ConfigError
from forensic.profiles import builtin_profile
from forensic.scenarios import BUILTIN_SCENARIOS, get_scenario, load_scenario_toml
from forensic.simulator import simulate

DOC_EXAMPLE = """
name = "my-attack"
vehicles = 12            # leader included
profile = "highway"      # or "urban"; or pass --profile TRACE
mode = "highway"         # the infrastructure's initial mode
duration_s = 60
rate_hz = 10
[[mode_schedule]]
at_s = 40
mode = "urban"
[uncertainty]
std = 1.0
[[attacks]]
channel = "v2v"          # v2v: dos, dos-cut, fdi, fdi-offset, replay; v2i: dos, fdi, replay
kind = "replay"
vehicles = [3]
start_s = 25
window_s = 7
"""

ATTACK = '[[attacks]]\nchannel = "{channel}"\nkind = "{kind}"\nvehicles = {vehicles}\n{extra}\n'


def _attack(channel: str = "v2v", kind: str = "dos", vehicles: str = "[3]", extra: str = "start_s = 5") -> str:
    return ATTACK.format(channel=channel, kind=kind, vehicles=vehicles, extra=extra)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_doc_example_loads(tmp_path: Path) -> None:
    sc = load_scenario_toml(_write(tmp_path, DOC_EXAMPLE))
    assert sc.name == "my-attack" and sc.n_vehicles == 12 and sc.profile == "highway"
    assert sc.mode == 1 and sc.mode_schedule == ((40.0, 2),)
    assert sc.duration_s == 60.0 and sc.rate_hz == 10.0 and sc.seed == 0
    assert sc.uncertainty.std == 1.0 and sc.uncertainty.cap_fraction == 0.05
    assert sc.attacks == (Attack("v2v", "replay", (3,), 25.0, window_s=7.0),)
    assert get_scenario(str(_write(tmp_path, DOC_EXAMPLE))) == sc


def test_all_kinds_and_a_custom_model_load(tmp_path: Path) -> None:
    text = (
        'vehicles = 6\nprofile = "urban"\nmode = "slow"\nseed = 3\n'
        "[model]\nstandstill_m = 3.0\nengine_time_constant_s = 0.2\n"
        '[[model.modes]]\nindex = 1\nname = "fast"\ngains = [0.2, 1.0, 2.0]\ntime_headway_s = 0.6\n'
        '[[model.modes]]\nindex = 2\nname = "slow"\ngains = [0.2, 2.0, -0.6]\ntime_headway_s = 1.5\n'
        + _attack("v2v", "dos", "[1, 2, 2]", "start_s = 5\nend_s = 9.5")
        + _attack("v2v", "dos-cut", "4", "start_s = 5")
        + _attack("v2v", "fdi", "[3]", "start_s = 5\nvalue = -2")
        + _attack("v2v", "fdi-offset", "[3]", "start_s = 5\nvalue = 0.5")
        + _attack("v2v", "replay", "[5]", "start_s = 5\nwindow_s = 5")
        + _attack("v2i", "fdi", "[2]", 'start_s = 1\nmode = "fast"')
        + _attack("v2i", "fdi", "[3]", "start_s = 1\nmode = 1")
        + _attack("v2i", "dos", "[4]", "start_s = 0")
        + _attack("v2i", "replay", "[5]", "start_s = 3\nwindow_s = 1.5")
    )
    sc = load_scenario_toml(_write(tmp_path, text))
    assert sc.mode == 2  # by name, in the custom mode table
    assert sc.model.standstill_m == 3.0 and sc.model.engine_time_constant_s == 0.2
    assert sc.model.mode(2).time_headway_s == 1.5
    assert [a.kind for a in sc.attacks] == ["dos", "dos-cut", "fdi", "fdi-offset", "replay", "fdi", "fdi", "dos",
                                           "replay"]
    assert sc.attacks[0].vehicles == (1, 2) and sc.attacks[0].end_s == 9.5
    assert sc.attacks[1].vehicles == (4,)
    assert sc.attacks[5].mode == 1 and sc.attacks[6].mode == 1
    assert sc.seed == 3


# (name, TOML text, the field the message must name)
BAD = [
    ("unknown field", 'colour = "red"\n', "colour: unknown field"),
    ("unknown attack field", _attack(extra="start_s = 5\nspeed = 3"), "attacks[0].speed: unknown field"),
    ("bad channel", _attack(channel="can"), "attacks[0].channel: expected 'v2v' or 'v2i', got 'can'"),
    ("bad kind", _attack(kind="jam"), "attacks[0].kind: expected one of"),
    ("v2v kind on v2i", _attack(channel="v2i", kind="fdi-offset", extra="start_s = 5\nvalue = 1"),
     "attacks[0].kind"),
    ("vehicle out of range", "vehicles = 12\n" + _attack(vehicles="[3, 12]"),
     "attacks[0].vehicles: 12 is not a follower index in 1..11"),
    ("leader attacked", _attack(vehicles="[0]"), "attacks[0].vehicles: 0 is not a follower index"),
    ("no vehicles", _attack(vehicles="[]"), "attacks[0].vehicles: expected a non-empty list"),
    ("vehicles text", _attack(vehicles='"3"'), "attacks[0].vehicles"),
    ("missing start_s", _attack(extra=""), "attacks[0].start_s: required"),
    ("negative start_s", _attack(extra="start_s = -1"), "attacks[0].start_s: must be >= 0"),
    ("text start_s", _attack(extra='start_s = "soon"'), "attacks[0].start_s: expected a number"),
    ("nan start_s", _attack(extra="start_s = nan"), "attacks[0].start_s: must be finite"),
    ("end before start", _attack(extra="start_s = 5\nend_s = 4"), "attacks[0].end_s: must be > start_s (5.0)"),
    ("end at start", _attack(extra="start_s = 5\nend_s = 5"), "attacks[0].end_s"),
    ("replay window missing", _attack(kind="replay"), "attacks[0].window_s: required"),
    ("replay window > start", _attack(kind="replay", extra="start_s = 5\nwindow_s = 6"),
     "attacks[0].window_s: must be > 0 and <= start_s (5.0)"),
    ("replay window zero", _attack(kind="replay", extra="start_s = 5\nwindow_s = 0"), "attacks[0].window_s"),
    ("v2i replay window > start", _attack(channel="v2i", kind="replay", extra="start_s = 1\nwindow_s = 2"),
     "attacks[0].window_s"),
    ("fdi without value", _attack(kind="fdi"), "attacks[0].value: required"),
    ("fdi-offset without value", _attack(kind="fdi-offset"), "attacks[0].value: required"),
    ("v2i fdi without mode", _attack(channel="v2i", kind="fdi"), "attacks[0].mode: required"),
    ("unknown attack mode", _attack(channel="v2i", kind="fdi", extra='start_s = 5\nmode = "rural"'),
     "attacks[0].mode: unknown mode 'rural'"),
    ("unknown attack mode index", _attack(channel="v2i", kind="fdi", extra="start_s = 5\nmode = 3"),
     "attacks[0].mode: unknown mode '3'"),
    ("second attack", _attack() + _attack(kind="replay"), "attacks[1].window_s: required"),
    ("attacks not a list", '[attacks]\nchannel = "v2v"\n', "attacks: expected a list"),
    ("attack not a table", "attacks = [1]\n", "attacks[0]: expected a table"),
    ("unknown mode", 'mode = "rural"\n', "mode: unknown mode 'rural'; known modes: highway, urban"),
    ("unknown schedule mode", '[[mode_schedule]]\nat_s = 3\nmode = "rural"\n', "mode_schedule[0].mode: unknown mode"),
    ("schedule without at_s", '[[mode_schedule]]\nmode = "urban"\n', "mode_schedule[0].at_s: required"),
    ("negative schedule time", '[[mode_schedule]]\nat_s = -3\nmode = "urban"\n', "mode_schedule[0].at_s"),
    ("unknown schedule field", '[[mode_schedule]]\nat_s = 3\nmode = "urban"\nramp_s = 1\n',
     "mode_schedule[0].ramp_s: unknown field"),
    ("unknown uncertainty field", "[uncertainty]\nsigma = 1\n", "uncertainty.sigma: unknown field"),
    ("negative uncertainty std", "[uncertainty]\nstd = -1\n", "uncertainty.std: expected a number >= 0, got -1"),
    ("text uncertainty", '[uncertainty]\ncap_fraction = "5%"\n', "uncertainty.cap_fraction"),
    ("zero hold", "[uncertainty]\nhold_s = 0\n", "uncertainty.hold_s: expected a number > 0, got 0"),
    ("uncertainty not a table", "uncertainty = 1\n", "uncertainty: expected a table"),
    ("too few vehicles", "vehicles = 1\n", "vehicles: expected an integer in 2..200"),
    ("vehicles float", "vehicles = 12.0\n", "vehicles: expected an integer"),
    ("bad profile", 'profile = "rural"\n', "profile: expected 'highway' or 'urban'"),
    ("zero duration", "duration_s = 0\n", "duration_s: expected a number > 0, got 0"),
    ("infinite duration", "duration_s = inf\n", "duration_s: expected a finite number, got inf"),
    ("text rate", 'rate_hz = "fast"\n', "rate_hz: expected a finite number, got 'fast'"),
    ("negative seed", "seed = -1\n", "seed: expected an integer >= 0"),
    ("empty name", 'name = ""\n', "name: expected a non-empty string"),
    ("unknown model field", "[model]\nstandstil_m = 3\n", "model.standstil_m: unknown field"),
    ("text model field", '[model]\nstandstill_m = "3 m"\n', "model.standstill_m: expected a finite number"),
    ("bad engine constant", "[model]\nengine_time_constant_s = 0\n", "engine_time_constant_s must be > 0"),
    ("model mode missing field", '[[model.modes]]\nindex = 1\nname = "x"\ngains = [1, 1, 1]\n',
     "model.modes[0].time_headway_s: required"),
    ("model mode unknown field",
     '[[model.modes]]\nindex = 1\nname = "highway"\ngains = [1, 1, 1]\ntime_headway_s = 1\nkff = 1\n',
     "model.modes[0].kff: unknown field"),
    ("model mode bad gains",
     '[[model.modes]]\nindex = 1\nname = "highway"\ngains = [1, 1]\ntime_headway_s = 1\n',
     "model.modes[0].gains: expected a list [kp, kd, kdd]"),
    ("model mode text gain",
     '[[model.modes]]\nindex = 1\nname = "highway"\ngains = [1, "x", 1]\ntime_headway_s = 1\n',
     "model.modes[0].gains[1]: expected a finite number"),
    ("invalid TOML", "vehicles = = 3\n", "not valid TOML"),
    ("invalid TOML duplicate key", "vehicles = 3\nvehicles = 4\n", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "field"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_invalid_scenario_names_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario_toml(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg
    assert field in msg, msg
    assert "\n" not in msg


def test_missing_file_and_unknown_name(tmp_path: Path) -> None:
    missing = tmp_path / "absent.toml"
    with pytest.raises(ConfigError, match="absent.toml: no such scenario file"):
        get_scenario(str(missing))
    with pytest.raises(ConfigError, match="unknown scenario 'paper-v2x'; built-in: nominal-highway"):
        get_scenario("paper-v2x")


def test_builtin_scenarios_are_the_papers_case_studies() -> None:
    assert list(BUILTIN_SCENARIOS) == ["nominal-highway", "nominal-urban", "paper-v2v-replay",
                                       "paper-v2i-fdi", "paper-v2x-mixed"]
    for sc in BUILTIN_SCENARIOS.values():
        assert sc.n_vehicles == 12 and sc.rate_hz == 10.0
        assert get_scenario(sc.name) is sc
    replay = BUILTIN_SCENARIOS["paper-v2v-replay"]
    assert (replay.profile, replay.mode) == ("highway", 1)
    assert replay.attacks == (Attack("v2v", "replay", (3,), 25.0, window_s=7.0),)  # records 18-25 s
    v2i = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    assert (v2i.profile, v2i.mode) == ("highway", 1)
    assert v2i.attacks == (Attack("v2i", "fdi", (8,), 20.0, mode=2),)
    mixed = BUILTIN_SCENARIOS["paper-v2x-mixed"]
    assert (mixed.profile, mixed.mode) == ("urban", 2)
    assert set(mixed.attacks) == {Attack("v2v", "dos", (5, 6, 7), 25.0), Attack("v2i", "fdi", (6,), 25.0, mode=1)}
    assert BUILTIN_SCENARIOS["nominal-highway"].attacks == BUILTIN_SCENARIOS["nominal-urban"].attacks == ()


def test_with_options() -> None:
    sc = BUILTIN_SCENARIOS["paper-v2i-fdi"]
    other = sc.with_options(duration_s=5, seed=9, rate_hz=20)
    assert (other.duration_s, other.seed, other.rate_hz) == (5.0, 9, 20.0)
    assert other.attacks == sc.attacks and sc.duration_s == 60.0
    with pytest.raises(ConfigError, match="^duration_s must be > 0") as err:
        sc.with_options(duration_s=0)
    assert err.value.setting == "duration_s"
    with pytest.raises(ConfigError, match="^rate_hz must be > 0"):
        sc.with_options(rate_hz=-1)


def test_custom_toml_v2i_dos_under_a_mode_schedule(tmp_path: Path) -> None:
    """End to end from TOML: vehicle 2 loses the mode channel at 4 s and keeps highway
    while the infrastructure switches to urban at 6 s."""
    text = (
        'vehicles = 4\nduration_s = 8\nmode = "highway"\n'
        '[[mode_schedule]]\nat_s = 6\nmode = "urban"\n'
        + _attack("v2i", "dos", "[2]", "start_s = 4")
    )
    sc = load_scenario_toml(_write(tmp_path, text))
    frame = simulate(sc, builtin_profile(sc.profile, sc.duration_s)).frame
    t = frame.filter(pl.col("vehicle") == 0)["t_ns"].to_numpy() / 1e9

    def col(vehicle: int, name: str) -> np.ndarray:
        return frame.filter(pl.col("vehicle") == vehicle)[name].fill_null(-1).to_numpy()

    urban = t >= 6.0 - 1e-9
    np.testing.assert_array_equal(col(2, "mode_ref"), np.where(urban, 2, 1))
    np.testing.assert_array_equal(col(2, "truth_mode"), 1)
    np.testing.assert_array_equal(col(2, "v2i_mode_rx"), np.where(t >= 4.0 - 1e-9, -1, 1))
    np.testing.assert_array_equal(col(3, "truth_mode"), np.where(urban, 2, 1))
    np.testing.assert_array_equal(col(2, "truth_v2i"), t >= 4.0 - 1e-9)
