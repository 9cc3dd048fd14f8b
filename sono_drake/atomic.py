"""Atomic file writes: write to a temporary name beside the target, then rename.

A crash or an interrupt never leaves a half-written file under the final name, and
a reader never sees one: ``os.replace`` is atomic on one file system.  The temporary
name starts with a dot and carries the process id, so two processes writing the same
target never share a temporary file.  The data are flushed before the rename
(fsync of the file, then of its folder, where the system allows it), so on Linux
a power loss either keeps the old file or leaves the whole new one, never an empty
file under the final name.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from sono_drake.errors import OutputPathError


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)``, then rename the temporary file to ``path``.

    ``write`` must create the file at the path it is given (any writer that takes a
    file name: ``np.save`` with an explicit file handle, ``fig.savefig``,
    ``nib.save``...).  The temporary name keeps the target's suffixes, so writers
    that infer the format from the name still do.  Returns ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(path.suffixes)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{suffix}")
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
        _fsync(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _fsync(path: Path) -> None:
    """Flush a file's (or a folder's) data to the disk, where the system allows it:
    a file is opened for writing (Windows flushes no read-only handle), a folder
    read-only (not possible on Windows: skipped).  On macOS fsync reaches the
    drive's cache, not always its platter."""
    try:
        fd = os.open(path, os.O_RDONLY if path.is_dir() else os.O_RDWR)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_json(path: str | Path, data, indent: int | None = 1) -> Path:
    """Write ``data`` as JSON to ``path`` atomically (keys in insertion order)."""
    return atomic_write_text(path, json.dumps(data, indent=indent) + "\n")


def atomic_write_csv(path: str | Path, rows: list[dict]) -> Path:
    """``rows`` (dicts with the same keys, in column order) as a CSV with a header."""
    import csv

    columns = list(rows[0]) if rows else []

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)

    return atomic_write(path, write)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def remove_earlier_outputs(folder: str | Path, names) -> None:
    """Delete the files ``names`` from ``folder`` (those absent are skipped): what
    a command writes there, so an earlier run's files neither pass for this run's
    (it writes its own or none) nor sit beside them."""
    for name in names:
        (Path(folder) / name).unlink(missing_ok=True)


@contextmanager
def output_dir(path: str | Path, what: str = "output folder"):
    """``prepare_output_dir`` for a block of work: when the block fails, the
    folders this call created (the folder and any missing parents), which are still
    empty, are removed again (a refused run leaves no empty folder behind)."""
    path = Path(path)
    created = [p for p in (path, *path.parents) if not p.exists()]  # deepest first
    try:
        yield prepare_output_dir(path, what)  # refused after mkdir: removed too
    except BaseException:
        for folder in created:
            if not folder.is_dir() or any(folder.iterdir()):
                break
            folder.rmdir()
        raise


def prepare_output_dir(path: str | Path, what: str = "output folder") -> Path:
    """Create ``path`` as a folder (parents too) or raise one clear OutputPathError.

    Refuses an existing file, a path under a file, and a folder this process cannot
    write into, before any work starts.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{what} {path} is an existing file, not a folder")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(f"{what} {path} lies under the file {parent}")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputPathError(
            f"cannot create {what} {path}: {error.strerror}"
        ) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what} {path} is not writable")
    return path
