"""One spelling for command-line flags: lower case words joined by dashes."""

from __future__ import annotations

import re

import pytest

from sono_drake.cli import build_parser
from sono_drake.errors import OutputPathError

DASHED = re.compile(r"^--[a-z0-9]+(-[a-z0-9]+)*$")


def _subparser(command: str):
    parser = build_parser([command])
    action = next(a for a in parser._actions if a.dest == "command")
    return action.choices[command]


@pytest.mark.parametrize(
    "command", ["cohort", "anatomy-info", "anatomy-preview", "view"]
)
def test_every_flag_uses_dashes(command):
    flags = [
        option
        for action in _subparser(command)._actions
        for option in action.option_strings
        if option not in ("-h", "--help")
    ]
    assert flags  # the subcommand was built with its own arguments
    bad = [flag for flag in flags if not DASHED.match(flag)]
    assert bad == [], bad


@pytest.mark.parametrize("command", ["dataset", "eval-navigation", "trials"])
def test_the_scale_out_commands_take_the_backend_flags(command):
    parser = _subparser(command)
    flags = {option for action in parser._actions for option in action.option_strings}
    assert {"--backend", "--ray-address", "--workers"} <= flags
    backend = next(a for a in parser._actions if a.dest == "backend")
    assert backend.choices == ("local", "ray") and backend.default == "local"


@pytest.mark.parametrize(
    "arguments",
    [
        ["dataset", "--cohort", "{tmp}/no_cohort", "--out", "{tmp}/out"],
        ["eval-navigation", "--dataset", "{tmp}/no_dataset", "--out", "{tmp}/out"],
        ["trials", "--trials", "0", "--out", "{tmp}/out"],
    ],
)
def test_a_ray_address_without_the_ray_backend_is_refused_first(
    arguments, tmp_path, capsys
):
    from sono_drake.cli import main

    argv = [a.replace("{tmp}", str(tmp_path)) for a in arguments]
    assert main([*argv, "--ray-address", "head:6379"]) == 2
    assert "--ray-address needs --backend ray" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["train", "--epochs", "0"], "--epochs must be an integer >= 1, got 0"),
        (["train", "--lr", "-1"], "--lr must be finite and > 0, got -1.0"),
        (["finetune", "--checkpoint", "c", "--steps", "0"], "--steps must be >= 1"),
        (["finetune", "--checkpoint", "c", "--chunks", "1"], "--chunks must be >= 2"),
        (["eval-navigation", "--candidates", "0"], "--candidates must be >= 1, got 0"),
        (["eval-navigation", "--tau", "-1"], "--tau must be > 0: -1.0"),
        (["dataset", "--cohort", "c", "--seed", "-1"], "--seed must be >= 0, got -1"),
        (["dataset", "--cohort", "c", "--test-patients", "0"], "--test-patients"),
    ],
)
def test_a_bad_setting_is_named_by_its_flag(argv, expected, tmp_path, capsys):
    """Values checked by a config class are reported with the flag that set them,
    before anything is created."""
    from sono_drake.cli import main

    out = tmp_path / "out"
    extra = ["--out", str(out)]
    if argv[0] != "dataset":
        extra += ["--dataset", str(tmp_path)]
    assert main(argv + extra) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert expected in line and "Config" not in line, line
    assert not out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["dataset", "--cohort", "c"],
        ["eval-prediction", "--dataset", "d"],
        ["eval-navigation", "--dataset", "d"],
        ["run"],
        ["trials", "--trials", "1"],
    ],
)
def test_a_mesh_cache_that_cannot_be_used_is_refused_first(
    argv, tmp_path, capsys, monkeypatch
):
    """A cache path that is a file is refused in one line before any work (the
    meshing would fail minutes later otherwise), from --cache-dir and from
    $SONO_DRAKE_CACHE alike; the --out folder is not created."""
    from sono_drake.cli import main

    a_file = tmp_path / "cache"
    a_file.write_text("not a folder")
    out = tmp_path / "out"
    assert main(argv + ["--out", str(out), "--cache-dir", str(a_file)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"--cache-dir folder {a_file} is an existing file" in line
    monkeypatch.setenv("SONO_DRAKE_CACHE", str(a_file))
    assert main(argv + ["--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"mesh cache ($SONO_DRAKE_CACHE) {a_file} is an existing file" in line
    assert not out.exists()


def test_a_read_only_cache_folder_is_accepted(tmp_path, unwritable):
    """A shared cache this process cannot write into still serves the meshes it
    holds: check_cache_dir accepts it (a missing mesh fails when written)."""

    from sono_drake.commands.outputs import check_cache_dir

    unwritable(tmp_path)
    assert check_cache_dir(tmp_path) == tmp_path
    # A cache still to be made inside it is refused: it could not be created.
    with pytest.raises(OutputPathError, match="folder .* is not writable"):
        check_cache_dir(tmp_path / "new")
    assert list(tmp_path.iterdir()) == []


def test_a_refused_command_creates_no_cache_folder(tmp_path, capsys):
    """The cache is checked, not created: a run refused for another reason leaves
    no cache folder behind."""
    from sono_drake.cli import main

    cache = tmp_path / "cache"
    argv = ["dataset", "--cohort", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]
    assert main(argv + ["--cache-dir", str(cache)]) == 2
    assert "cohort directory not found" in capsys.readouterr().err
    assert not cache.exists() and not (tmp_path / "o").exists()


def test_test_patient_ids_override_a_zero_test_patients(tmp_path, capsys):
    """--test-patient-ids sets the count, so --test-patients 0 beside it is no
    error: the run goes on to the cohort (missing here)."""
    from sono_drake.cli import main

    argv = ["dataset", "--cohort", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]
    argv += ["--test-patients", "0", "--test-patient-ids", "patient_000"]
    assert main(argv + ["--cache-dir", str(tmp_path / "cache")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "cohort directory not found" in line


@pytest.mark.parametrize(
    "arguments",
    [
        ["cohort", "--out", "{tmp}/out"],
        ["dataset", "--cohort", "{tmp}/no_cohort", "--out", "{tmp}/out"],
        ["eval-navigation", "--dataset", "{tmp}/no_dataset", "--out", "{tmp}/out"],
        ["trials", "--out", "{tmp}/out"],
    ],
)
@pytest.mark.parametrize("value", ["-1", "inf", "nan"])
def test_a_time_limit_that_is_no_duration_is_refused_first(
    arguments, value, tmp_path, capsys
):
    from sono_drake.cli import main

    argv = [a.replace("{tmp}", str(tmp_path)) for a in arguments]
    assert main([*argv, "--time-limit", value]) == 2
    err = capsys.readouterr().err
    assert f"--time-limit must be >= 0 seconds, got {float(value):g}" in err
    assert not (tmp_path / "out").exists()


def test_the_default_trial_time_limit_grows_with_the_simulated_duration():
    from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario
    from sono_drake.sim.trials import trial_time_limit

    def limit(text: str) -> float:
        return trial_time_limit(
            load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", text)
        )

    # A set duration: half an hour plus 20 s per simulated second.
    assert limit("{simulation_duration: 100.0}") == 1800.0 + 20 * 100.0
    assert limit("{simulation_duration: 3600.0}") == 1800.0 + 20 * 3600.0
    # Unset: the budget's duration, which grows by 2 ticks of 0.5 s per action.
    more = limit("{navigation: {budget: 160}}") - limit("{navigation: {budget: 150}}")
    assert more == pytest.approx(20 * 10 * 2 * 0.5)


def test_eval_navigations_time_limit_help_names_the_group_set_up_time():
    from sono_drake.evaluation.navigation import GROUP_SET_UP_S

    action = next(
        a for a in _subparser("eval-navigation")._actions if a.dest == "time_limit"
    )
    assert f"{GROUP_SET_UP_S:g} + N x SECONDS" in action.help


def test_no_progress_silences_the_cohort_bar(tmp_path, capsys):
    from sono_drake.cli import main

    argv = ["cohort", "--patients", "1", "--spacing-mm", "5", "--workers", "1"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert "cohort:" in capsys.readouterr().err  # the bar, by default
    assert main([*argv, "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    "command, module, function",
    [
        ("dataset", "sono_drake.data.build", "build_dataset"),
        ("trials", "sono_drake.sim.trials", "run_trials"),
    ],
)
def test_no_progress_reaches_the_long_commands(
    command, module, function, tmp_path, monkeypatch, capsys
):
    import importlib

    from sono_drake.cli import UserError, main

    def record(*args, progress=True, **kwargs):
        raise UserError(f"progress={progress}")

    monkeypatch.setattr(importlib.import_module(module), function, record)
    cohort = tmp_path / "cohort"
    cohort.mkdir()
    argv = {
        "dataset": ["dataset", "--cohort", str(cohort), "--out", str(tmp_path / "o")],
        "trials": ["trials", "--trials", "1", "--out", str(tmp_path / "o")],
    }[command]
    assert main(argv) == 2
    assert "progress=True" in capsys.readouterr().err
    assert main([*argv, "--no-progress"]) == 2
    assert "progress=False" in capsys.readouterr().err
