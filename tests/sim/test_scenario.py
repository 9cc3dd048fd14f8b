"""Scenario files: every named scenario loads; bad input names the field."""

from __future__ import annotations

import pytest

from sono_drake.sim.scenario import (
    DIAGRAMS_DIR,
    Scenario,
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
    assert {
        "scan",
        "approach",
        "push_limit",
        "scan_legacy_tamsi",
        "wrist_contact",
        "scan_sensor_noise",
        "scan_payload_mismatch",
        "scan_soft_phantom",
    } <= {name for _, name in NAMED}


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


# ---- the plant config -------------------------------------------------------------
def test_default_plant_is_lagged_at_2_ms_unsampled_and_strictly_hydroelastic():
    plant = Scenario().plant_config
    assert plant.discrete_contact_approximation == "lagged"
    assert plant.time_step == 0.002
    assert plant.use_sampled_output_ports is False
    assert plant.contact_model == "hydroelastic"
    assert Scenario().controller.control_period == 0.002


@pytest.mark.parametrize("period", [0.002, 0.004, 0.010])
def test_control_period_an_integer_multiple_of_the_step_is_accepted(period, tmp_path):
    path = _write(tmp_path, f"s:\n  controller: {{control_period: {period}}}\n")
    assert load_scenario(path, "s").controller.control_period == period


@pytest.mark.parametrize("period", [0.001, 0.003, 0.005])
def test_control_period_off_the_step_grid_is_rejected(period, tmp_path):
    path = _write(tmp_path, f"s:\n  controller: {{control_period: {period}}}\n")
    with pytest.raises(ValueError, match="exact integer multiple of plant_config"):
        load_scenario(path, "s")


@pytest.mark.parametrize("model", ["hydroelastic_with_fallback", "point"])
def test_contact_models_other_than_strict_hydroelastic_are_rejected(model, tmp_path):
    path = _write(tmp_path, f"s:\n  plant_config: {{contact_model: {model}}}\n")
    with pytest.raises(ValueError, match="must be 'hydroelastic' \\(strict\\)"):
        load_scenario(path, "s")


def test_tamsi_needs_the_explicit_legacy_flag(tmp_path):
    tamsi = (
        "  plant_config: {time_step: 0.001, discrete_contact_approximation: tamsi}\n"
        "  controller: {control_period: 0.001}\n"
    )
    path = _write(
        tmp_path, "s:\n" + tamsi + "t:\n" + tamsi + "  allow_legacy_tamsi: true\n"
    )
    with pytest.raises(ValueError, match="'tamsi' is deprecated"):
        load_scenario(path, "s")
    assert load_scenario(path, "t").plant_config.discrete_contact_approximation == (
        "tamsi"
    )


def test_the_legacy_plant_is_only_in_its_named_scenario():
    for path, name in NAMED:
        scenario = load_scenario(path, name)
        tamsi = scenario.plant_config.discrete_contact_approximation == "tamsi"
        assert tamsi == (name == "scan_legacy_tamsi"), name


def test_start_posture_fields_are_read_and_checked(tmp_path):
    path = _write(
        tmp_path,
        "s:\n  navigation: {target: pancreas, start_posture: first, "
        "start_twist_room_deg: 30}\n"
        "t:\n  navigation: {target: pancreas, start_posture: widest}\n"
        "r:\n  navigation: {target: pancreas, start_posture: roomiest}\n"
        "u:\n  navigation: {target: pancreas, start_twist_room_deg: 120}\n",
    )
    nav = load_scenario(path, "s").navigation
    assert (nav.start_posture, nav.start_twist_room_deg) == ("first", 30.0)
    defaults = Scenario().navigation
    assert (defaults.start_posture, defaults.start_twist_room_deg) == (
        "twist_prior",
        45.0,
    )
    assert load_scenario(path, "r").navigation.start_posture == "roomiest"
    with pytest.raises(ValueError, match="start_posture must be"):
        load_scenario(path, "t")
    with pytest.raises(ValueError, match="start_twist_room_deg"):
        load_scenario(path, "u")


@pytest.mark.parametrize(
    "text, message",
    [
        ("{random_seed: -1}", "random_seed must be >= 0"),
        ("{patient: {seed: -1}}", "seed and index must be >= 0"),
        ("{navigation: {start_seed: -2}}", "start_seed must be >= 0"),
        ("{navigation: {start_index: 1000}}", "start_index must lie in 0..999"),
        ("{navigation: {start_q: [0, 0.1, 0, 0, .nan]}}", "5 finite numbers"),
        ("{navigation: {latency: 5.5}}", r"latency must lie in \[-1.0, 5.0\]"),
        ("{navigation: {latency: 0.3}}", "whole number of planner periods"),
        ("{plant_config: {stiction_tolerance: 0}}", "stiction_tolerance must be > 0"),
        ("{plant_config: {penetration_allowance: -1}}", "penetration_allowance"),
        ("{plant_config: {sap_near_rigid_threshold: -1}}", "must be >= 0"),
        ("{plant_config: {contact_surface_representation: foo}}", "'triangle' or"),
        ("{navigation: {imaging_rate_hz: 3}}", "whole number of imaging periods"),
        ("{navigation: {imaging_rate_hz: 1}}", "whole number of imaging periods"),
        ("{navigation: {imaging_rate_hz: 2}}", "at least 2 imaging periods"),
        ("{simulator_config: {integration_scheme: foo}}", "one of .*runge_kutta3"),
        ("{simulator_config: {max_step_size: 0}}", "max_step_size must be > 0"),
        ("{scan_path: {array_direction: [0, 0, 0]}}", "must not be zero"),
        (
            "{scan_path: {force_profile: [[0.0, 6.0], [2.0, 0.4]]}}",
            r"force_profile\[1\]: 0.4 N is at or below",
        ),
        ("{scan_path: {speed: 0.08}}", "exceeds controller.max_reference_speed"),
        ("{robot: {payload_mass_error: 0.2}}", "approach would stall"),
        (
            # 5 cm at 0.03 m/s takes 1.67 s.
            "{scan_path: {hover_height: 0.05}, "
            "controller: {safety: {approach_time_limit: 1.5}}}",
            r"approach_time_limit \(1.5 s\) must exceed the 1.67 s",
        ),
        ("{controller: {safety: {approach_time_limit: 0}}}", "must be > 0"),
        (
            # 0.16 kg lifts 1.57 N of the 1.8 N push: (1.8 - 1.5696) / 60 N s/m =
            # 3.84 mm/s, so 10 cm take 26.04 s, beyond the default 20 s.
            "{robot: {payload_mass_error: 0.16}, scan_path: {hover_height: 0.1}}",
            r"must exceed the 26.04 s .* at 0.00384 m/s",
        ),
        (
            "{controller: {safety: {contact_loss_force: 3.0}, force_target: 2.0}}",
            "contact_loss_force < contact_force_threshold <= force_target",
        ),
        (
            "{controller: {contact_force_threshold: 7.0}}",
            "contact_loss_force < contact_force_threshold <= force_target",
        ),
    ],
)
def test_values_drake_or_the_loop_would_refuse_later_are_refused_at_load(text, message):
    """Each of these used to load, and then failed only after the phantom was
    meshed (a traceback from Drake, numpy or the loop's own settings) or ran with
    a meaningless setting."""
    with pytest.raises(ValueError, match=message):
        load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", text)


def test_the_loop_accepts_every_latency_the_scenario_accepts():
    from sono_drake.planning.closed_loop import ClosedLoopSettings

    nav = load_scenario(
        DIAGRAMS_DIR / "navigation.yaml", "default", "{navigation: {latency: 5.0}}"
    ).navigation
    settings = ClosedLoopSettings(period=nav.planner_period, latency=nav.latency_s)
    assert settings.latency == 10 * settings.period


def test_relative_paths_come_from_the_scenario_file_or_the_command_line(
    tmp_path, monkeypatch
):
    folder = tmp_path / "scenarios"
    folder.mkdir()
    path = folder / "own.yaml"
    path.write_text(
        "s:\n  patient: {label_file: maps/labels.nii.gz}\n"
        "  navigation: {target: liver}\n"
    )
    monkeypatch.chdir(tmp_path)
    from_file = load_scenario(path, "s")
    assert from_file.patient.label_file == str(folder / "maps" / "labels.nii.gz")
    assert from_file.navigation.checkpoint == ""
    typed = load_scenario(
        path, "s", "{patient: {label_file: mine.nii.gz}, navigation: {checkpoint: ck}}"
    )
    assert typed.patient.label_file == str(tmp_path / "mine.nii.gz")
    assert typed.navigation.checkpoint == str(tmp_path / "ck")
    # A --scenario_text that leaves the path alone keeps the file's rule.
    other = load_scenario(path, "s", "{navigation: {target: pancreas}}")
    assert other.patient.label_file == from_file.patient.label_file


def test_a_label_map_file_is_found_from_the_scenario_file_a_map_name_stays(
    tmp_path, monkeypatch
):
    """patient.label_map: maps/custom.yaml was read from the current folder, so
    a scenario (and the scenario.yaml a run writes) only loaded from one place."""
    folder = tmp_path / "scenarios"
    folder.mkdir()
    path = folder / "own.yaml"
    path.write_text(
        "s:\n  patient: {label_map: maps/custom.yaml}\n"
        "t:\n  patient: {label_map: cads}\n"
    )
    monkeypatch.chdir(tmp_path)
    assert load_scenario(path, "s").patient.label_map == str(
        folder / "maps" / "custom.yaml"
    )
    assert load_scenario(path, "t").patient.label_map == "cads"


@pytest.mark.parametrize("command", ["run", "trials"])
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--scenario-text", "{random_seed: -1}"], "random_seed must be >= 0"),
        (["--scenario-name", "defualt"], "no scenario named 'defualt'"),
    ],
)
def test_a_bad_scenario_is_one_line_and_leaves_no_output_folder(
    command, flags, message, tmp_path, capsys
):
    from sono_drake.cli import main

    out = tmp_path / "out"
    assert main([command, *flags, "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert len(error.splitlines()) == 1 and message in error, error
    assert not out.exists()


def test_trials_refuses_a_negative_seed(tmp_path, capsys):
    from sono_drake.cli import main

    assert main(["trials", "--seed", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--seed must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_run_refuses_a_duration_that_never_ends(tmp_path, capsys):
    from sono_drake.cli import main

    assert main(["run", "--duration", "inf", "--out", str(tmp_path / "o")]) == 2
    assert "--duration must lie in (0, 3600] s" in capsys.readouterr().err


def test_a_navigation_budget_that_implies_over_an_hour_is_refused():
    """--duration and simulation_duration stop at an hour, but a budget's implied
    duration did not: budget 100000 meant a 28-hour run whose logs grow with it."""
    from sono_drake.commands.run import MAX_DURATION_S
    from sono_drake.sim.navigation import (
        NavigationError,
        check_navigation_inputs,
        default_duration,
        navigation_duration,
    )
    from sono_drake.sim.scenario import MAX_SIMULATION_S

    assert MAX_DURATION_S == MAX_SIMULATION_S
    path = DIAGRAMS_DIR / "navigation.yaml"
    default = load_scenario(path, "default")
    assert navigation_duration(default) == default_duration(default) < 3600
    huge = load_scenario(path, "default", "{navigation: {budget: 100000}}")
    with pytest.raises(NavigationError, match=r"needs \d+ s of simulation, above"):
        navigation_duration(huge)
    with pytest.raises(NavigationError, match="budget"):
        check_navigation_inputs(huge)  # the trials command: before any trial
    # A duration given (the scenario's, or `run --duration`) is the run's length.
    assert navigation_duration(huge, 60.0) == 60.0
    given = load_scenario(
        path, "default", "{simulation_duration: 60, navigation: {budget: 100000}}"
    )
    assert navigation_duration(given) == 60.0
