"""Import a file of scripts/ as a module, for the tests of its functions."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def refused_line(capsys, main, argv) -> str:
    """The error line of a script's ``main(argv)``, which must exit 2 (argparse's
    parser.error) with nothing on stdout."""
    import pytest

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert not captured.out
    lines = captured.err.strip().splitlines()
    assert "error:" in lines[-1]
    return lines[-1]


def load_script(name: str):
    """scripts/<name>.py as a module (not run as __main__), registered in
    sys.modules as ``scripts.<name>`` (dataclasses look their module up there)."""
    qualified = f"scripts.{name}"
    spec = importlib.util.spec_from_file_location(qualified, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[qualified] = module
    spec.loader.exec_module(module)
    return module
