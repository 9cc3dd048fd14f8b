"""cohort, anatomy-info and anatomy-preview: each bad argument or unusable output
path is exit code 2 and exactly one stderr line naming the problem, before any work
(nothing is written)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from sono_drake.anatomy.nifti import save_label_map
from sono_drake.cli import main


def _one_error_line(capsys, argv: list[str]) -> str:
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"sono-drake {argv[0]}: error: ")
    return lines[0]


@pytest.fixture()
def label_file(tmp_path):
    """A 12^3 label map at 2 mm: a liver cube (id 5)."""
    ids = np.zeros((12, 12, 12), dtype=np.uint8)
    ids[3:8, 3:8, 3:8] = 5
    path = tmp_path / "labels.nii.gz"
    save_label_map(path, ids, np.diag([2.0, 2.0, 2.0, 1.0]))
    return path


@pytest.fixture()
def a_file(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("not a folder")
    return path


# ---- cohort ---------------------------------------------------------------------
def test_cohort_out_that_is_a_file(capsys, a_file):
    line = _one_error_line(capsys, ["cohort", "--out", str(a_file), "--patients", "1"])
    assert f"{a_file} is an existing file, not a folder" in line
    assert a_file.read_text() == "not a folder"


def test_cohort_out_under_a_file(capsys, a_file):
    out = a_file / "cohort"
    line = _one_error_line(capsys, ["cohort", "--out", str(out), "--patients", "1"])
    assert f"lies under the file {a_file}" in line


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_cohort_out_not_writable(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        line = _one_error_line(
            capsys, ["cohort", "--out", str(locked / "c"), "--patients", "1"]
        )
    finally:
        locked.chmod(0o700)
    assert "cannot create" in line or "not writable" in line


def test_cohort_out_not_writable_is_refused_before_work(capsys, tmp_path, unwritable):
    out = tmp_path / "cohort"
    unwritable(out)
    line = _one_error_line(capsys, ["cohort", "--out", str(out), "--patients", "1"])
    assert f"{out} is not writable" in line
    assert not (out / "cohort.json").exists()


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--patients", "0"], "--patients must be >= 1, got 0"),
        (["--spacing-mm", "0.1"], "--spacing-mm must lie in 0.75..5, got 0.1"),
        (["--spacing-mm", "nan"], "--spacing-mm must lie in 0.75..5, got nan"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
    ],
)
def test_cohort_bad_numbers(capsys, tmp_path, flags, expected):
    out = tmp_path / "cohort"
    line = _one_error_line(capsys, ["cohort", "--out", str(out), *flags])
    assert expected in line
    assert not out.exists()


# ---- anatomy-info ---------------------------------------------------------------
def test_info_missing_ct(capsys, label_file, tmp_path):
    ct = tmp_path / "ct.nii.gz"
    line = _one_error_line(capsys, ["anatomy-info", str(label_file), "--ct", str(ct)])
    assert f"file not found: {ct}" in line


def test_info_ct_on_another_grid(capsys, label_file, tmp_path):
    ct = tmp_path / "ct.nii.gz"
    save_label_map(ct, np.zeros((12, 12, 9)), np.diag([2.0, 2.0, 2.0, 1.0]))
    line = _one_error_line(capsys, ["anatomy-info", str(label_file), "--ct", str(ct)])
    assert "does not share the label map's grid" in line
    assert "(12, 12, 9) vs (12, 12, 12)" in line


# ---- anatomy-preview ------------------------------------------------------------
def test_preview_out_under_a_file(capsys, label_file, a_file):
    out = a_file / "preview.png"
    line = _one_error_line(
        capsys, ["anatomy-preview", str(label_file), "--out", str(out)]
    )
    assert f"--out {out} lies under the file {a_file}" in line


def test_preview_out_that_is_a_folder(capsys, label_file, tmp_path):
    folder = tmp_path / "preview.png"
    folder.mkdir()
    line = _one_error_line(
        capsys, ["anatomy-preview", str(label_file), "--out", str(folder)]
    )
    assert f"--out {folder} is an existing folder, not a file" in line


def test_preview_out_not_writable(capsys, label_file, tmp_path, unwritable):
    folder = tmp_path / "pictures"
    folder.mkdir()
    unwritable(folder)
    out = folder / "preview.png"
    line = _one_error_line(
        capsys, ["anatomy-preview", str(label_file), "--out", str(out)]
    )
    assert f"folder {folder} is not writable" in line


def test_preview_out_without_png_suffix(capsys, label_file, tmp_path):
    out = tmp_path / "preview.jpg"
    line = _one_error_line(
        capsys, ["anatomy-preview", str(label_file), "--out", str(out)]
    )
    assert f"--out must name a .png file, got {out}" in line
    assert not out.exists()


def test_preview_unknown_target(capsys, label_file, tmp_path):
    out = tmp_path / "preview.png"
    line = _one_error_line(
        capsys,
        ["anatomy-preview", str(label_file), "--out", str(out)]
        + ["--targets", "liver", "spleen"],
    )
    assert "unknown target node(s) spleen" in line
    assert not out.exists()


def test_preview_missing_input(capsys, tmp_path):
    missing = tmp_path / "absent.nii.gz"
    line = _one_error_line(
        capsys, ["anatomy-preview", str(missing), "--out", str(tmp_path / "p.png")]
    )
    assert f"file not found: {missing}" in line


def test_preview_writes_a_png_into_a_new_folder(label_file, tmp_path):
    out = tmp_path / "new" / "preview.png"
    assert main(["anatomy-preview", str(label_file), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.parent.iterdir()) == ["preview.png"]
