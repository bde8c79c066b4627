"""The configuration toolkit: every field named by its dotted path, design configs and attack
tables checked alike."""

from __future__ import annotations

from pathlib import Path

import pytest

from forensic.config_values import finite, model_table, no_unknown, number_field, read_toml
from forensic.design_config import design_config_from_dict, load_design_config
from forensic.errors import ConfigError


def test_numbers() -> None:
    assert finite(2, "x", lo=0.0) == 2.0
    for bad, match in ((True, "finite number"), (float("nan"), "finite"), ("1", "finite"), (-1, ">= 0"),
                       (0.0, "> 0")):
        with pytest.raises(ConfigError, match=match):
            finite(bad, "x", lo=0.0, strict_lo=match == "> 0")
    with pytest.raises(ConfigError, match="x: expected a number <= 1"):
        finite(2, "x", hi=1.0)
    assert number_field({}, "a", "t", required=False) is None
    with pytest.raises(ConfigError, match=r"^t\.a: required$"):
        number_field({}, "a", "t", required=True)
    with pytest.raises(ConfigError, match=r"^t\.b: unknown field"):
        no_unknown({"a": 1, "b": 2}, {"a"}, "t")


def test_model_tables_are_checked_the_same_everywhere() -> None:
    good = {"modes": [{"index": 1, "name": "m", "gains": [0.2, 0.7, 0.0], "time_headway_s": 0.7}]}
    assert model_table(good).modes[1].name == "m"
    bad_gain = {"modes": [{"index": 1, "name": "m", "gains": [0.2, "x", 0.0], "time_headway_s": 0.7}]}
    for check in (model_table, lambda d: design_config_from_dict({"model": d})):
        with pytest.raises(ConfigError, match=r"model\.modes\[0\]\.gains\[1\]: expected a finite number"):
            check(bad_gain)
        with pytest.raises(ConfigError, match=r"model\.modes\[0\]\.extra: unknown field"):
            check({"modes": [{**good["modes"][0], "extra": 1}]})


def test_toml_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "d.toml"
    bad.write_text("[design\n")
    with pytest.raises(ConfigError, match=f"config {bad}: not valid TOML"):
        load_design_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        read_toml(tmp_path / "absent.toml", "config")
    bad.write_text("[design]\nmu = 2.0\n")
    with pytest.raises(ConfigError, match=r"design\.mu: expected a number <= 1"):
        load_design_config(bad)


def test_integers_strings_and_table_lists() -> None:
    from forensic.config_values import integer, required, string, table_list

    assert integer(3, "n", 2, 200) == 3
    for bad in (1, 201, 3.0, True, "3"):
        with pytest.raises(ConfigError, match=r"^n: expected an integer in 2\.\.200 \(leader included\), got "):
            integer(bad, "n", 2, 200, "(leader included)")
    with pytest.raises(ConfigError, match=r"^seed: expected an integer >= 0, got -1$"):
        integer(-1, "seed", lo=0)
    assert string("a", "name") == "a"
    with pytest.raises(ConfigError, match=r"^name: expected a non-empty string, got ''$"):
        string("", "name")
    assert table_list([{"a": 1}], "rows", "a list of tables") == [{"a": 1}]
    with pytest.raises(ConfigError, match=r"^rows: expected a list of tables$"):
        table_list({"a": 1}, "rows", "a list of tables")
    with pytest.raises(ConfigError, match=r"^rows\[1\]: expected a table$"):
        table_list([{}, 1], "rows", "a list of tables")
    with pytest.raises(ConfigError, match=r"^rows\[0\]\.at_s: required$"):
        required({"mode": 1}, ("at_s", "mode"), "rows[0]")
