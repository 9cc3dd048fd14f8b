"""Checks on output paths that commands run before any work starts.

Folders go through ``sono_drake.atomic.prepare_output_dir``; a single output file
(a PNG, a JSON) goes through :func:`check_output_file`, which creates nothing, so a
command that fails later leaves no empty folder behind.
"""

from __future__ import annotations

import os
from pathlib import Path

from sono_drake.errors import OutputPathError


def check_output_file(path: str | Path, flag: str, suffix: str | None = None) -> Path:
    """Refuse an output file that could not be written, with one clear line.

    Refused: a name without ``suffix`` (when given, e.g. ".png"), an existing
    folder, a path under an existing file, and a path whose nearest existing folder
    this process cannot write into.  Missing parent folders are fine (the writer
    creates them).

    Raises:
        OutputPathError: naming ``flag`` (e.g. "--out") and the problem.
    """
    path = Path(path)
    if suffix is not None and path.suffix.lower() != suffix:
        raise OutputPathError(f"{flag} must name a {suffix} file, got {path}")
    if path.is_dir():
        raise OutputPathError(f"{flag} {path} is an existing folder, not a file")
    for parent in path.parents:
        if not parent.exists():
            continue
        if not parent.is_dir():
            raise OutputPathError(f"{flag} {path} lies under the file {parent}")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputPathError(f"{flag} {path}: folder {parent} is not writable")
        break
    return path
