"""One spelling for command-line flags: lower case words joined by dashes."""

from __future__ import annotations

import re

import pytest

from sono_drake.cli import build_parser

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
