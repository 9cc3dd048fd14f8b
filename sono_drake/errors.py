"""One error base class for problems a user can fix.

Every module raises a subclass of ``SonoDrakeError`` (or the class itself) for bad
input, a bad configuration or an unusable output path; the CLI catches exactly this
class and prints ``sono-drake <command>: error: <message>`` on one line with exit
code 2.  Programming errors (a plain ValueError, TypeError, ...) are NOT caught, so
they keep their traceback.
"""

from __future__ import annotations


class SonoDrakeError(Exception):
    """A problem the user can fix; the CLI prints it as one line, exit code 2."""


class OutputPathError(SonoDrakeError):
    """An output folder that cannot be used (a file, under a file, not writable)."""


class SetupError(SonoDrakeError, ValueError):
    """A scenario that cannot be set up as given: a start out of the arm's reach, a
    scan waypoint off the body, a probe direction along the skin normal.  Also a
    ValueError, as these were before they had a type of their own."""


def cache_write_error(what: str, folder, error: OSError) -> OutputPathError:
    """The one-line error for a mesh the cache cannot take (read-only, full) where
    the mesh must be a file (Drake reads the phantom and the probe face from
    theirs)."""
    return OutputPathError(
        f"cannot write the {what} into the cache folder {folder}: "
        f"{error.strerror or error} (a read-only cache serves only the meshes it "
        "holds; give --cache-dir or $SONO_DRAKE_CACHE a writable folder)"
    )
