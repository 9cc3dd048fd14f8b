"""Checks on output paths that commands run before any work starts.

Folders go through ``sono_drake.atomic.prepare_output_dir``; a single output file
(a PNG, a JSON) goes through :func:`check_output_file`, which creates nothing, so a
command that fails later leaves no empty folder behind; the mesh cache goes through
:func:`check_cache_dir`.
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
    _check_nearest_folder(path, flag)
    return path


def _check_nearest_folder(path: Path, what: str) -> None:
    """The nearest existing ancestor of ``path`` must be a folder this process can
    write into (so that the missing rest can be created)."""
    for parent in path.parents:
        if not parent.exists():
            continue
        if not parent.is_dir():
            raise OutputPathError(f"{what} {path} lies under the file {parent}")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputPathError(f"{what} {path}: folder {parent} is not writable")
        return


def check_cache_dir(
    path: str | Path | None, flag: str = "--cache-dir", backend: str = "local"
) -> Path:
    """The mesh cache (``path``, else $SONO_DRAKE_CACHE, else ~/.cache/sono_drake),
    checked before any work starts and created by nothing here (the first mesh
    written creates it): a cache path that is a file, lies under one or could not
    be created would otherwise fail only after minutes of meshing.  An existing
    folder this process cannot write into is accepted (a shared, read-only cache
    still serves the meshes it holds; a mesh it lacks is then refused with its own
    one-line error when it is written).

    With ``backend`` "ray" nothing is checked: the workers mesh on their own
    machines, with their own caches.

    Raises:
        OutputPathError: naming ``flag`` (or $SONO_DRAKE_CACHE, where the path came
            from it) and the problem.
    """
    from sono_drake.anatomy.surface import default_cache_dir

    if path is None:
        what = "mesh cache"
        if os.environ.get("SONO_DRAKE_CACHE"):
            what += " ($SONO_DRAKE_CACHE)"
        path = default_cache_dir()
    else:
        what = f"{flag} folder"
    path = Path(path)
    if backend != "local" or path.is_dir():
        return path
    if path.exists():
        raise OutputPathError(f"{what} {path} is an existing file, not a folder")
    _check_nearest_folder(path, what)
    return path
