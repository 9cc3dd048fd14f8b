"""Scenario files: every named scenario loads; bad input names the field."""

from __future__ import annotations

import pytest

from sono_drake.sim.scenario import (
    DIAGRAMS_DIR,
    dump_scenario,
    load_scenario,
    scenario_names,
)

NAMED = [
    (path, name)
    for path in sorted(DIAGRAMS_DIR.glob("*.yaml"))
    for name in scenario_names(path)
]


def test_the_scan_scenarios_are_shipped():
    assert {"scan", "approach", "push_limit"} <= {name for _, name in NAMED}


@pytest.mark.parametrize("path,name", NAMED, ids=[n for _, n in NAMED])
def test_named_scenario_loads_and_round_trips(path, name, tmp_path):
    scenario = load_scenario(path, name)
    dumped = tmp_path / "scenario.yaml"
    dumped.write_text(dump_scenario(scenario, name))
    assert dump_scenario(load_scenario(dumped, name), name) == dumped.read_text()


def _write(tmp_path, text: str):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return path


def test_unknown_field_names_its_path(tmp_path):
    path = _write(tmp_path, "s:\n  controller:\n    forcee_target: 6.0\n")
    with pytest.raises(
        ValueError, match=r"s\.controller: unknown field 'forcee_target'"
    ):
        load_scenario(path, "s")


def test_unknown_drake_config_field_names_its_path(tmp_path):
    path = _write(tmp_path, "s:\n  plant_config:\n    time_stepp: 0.001\n")
    with pytest.raises(
        ValueError, match=r"s\.plant_config: unknown field 'time_stepp'"
    ):
        load_scenario(path, "s")


def test_bad_value_names_the_field(tmp_path):
    path = _write(tmp_path, "s:\n  controller:\n    force_target: 30.0\n")
    with pytest.raises(ValueError, match=r"s\.controller: force_target .*got 30"):
        load_scenario(path, "s")


def test_bad_nested_value_names_the_field(tmp_path):
    path = _write(tmp_path, "s:\n  controller:\n    safety: {force_limit: -1}\n")
    with pytest.raises(ValueError, match=r"s\.controller\.safety: force_limit"):
        load_scenario(path, "s")


def test_wrong_type_is_a_clear_error(tmp_path):
    path = _write(tmp_path, "s:\n  scan_path:\n    speed: fast\n")
    with pytest.raises(ValueError, match="scenario 's'"):
        load_scenario(path, "s")


def test_unknown_scenario_lists_the_names(tmp_path):
    path = _write(tmp_path, "a: {}\nb: {}\n")
    with pytest.raises(ValueError, match="no scenario named 'c'; it has a, b"):
        load_scenario(path, "c")


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_scenario(tmp_path / "none.yaml", "scan")
