"""NIfTI loading: round trips, orientation handling and bad-input errors."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

from sono_drake.anatomy.nifti import (
    AnatomyInputError,
    load_label_volume,
    save_label_map,
)
from sono_drake.cli import main

SPACING_MM = 2.0


def _hand_map() -> np.ndarray:
    """CADS ids: liver box on the patient's right (+x), stomach box on the left."""
    ids = np.zeros((40, 30, 20), dtype=np.uint8)
    ids[25:35, 10:20, 5:15] = 5  # liver, voxel centre mean (29.5, 14.5, 9.5)
    ids[5:12, 12:18, 8:12] = 6  # stomach, mean (8.5, 14.5, 9.5)
    ids[18:22, 5:9, 2:18] = 7  # aorta -> vessel
    return ids


def _ras_affine() -> np.ndarray:
    affine = np.diag([SPACING_MM, SPACING_MM, SPACING_MM, 1.0])
    affine[:3, 3] = [-40.0, -30.0, -20.0]
    return affine


def test_round_trip_keeps_ids_affine_and_orientation(tmp_path):
    ids = _hand_map()
    path = tmp_path / "labels.nii.gz"
    save_label_map(path, ids, _ras_affine())
    image = nib.load(path)
    assert np.array_equal(np.asarray(image.dataobj), ids)
    assert np.allclose(image.affine, _ras_affine())
    volume = load_label_volume(path, "cads")
    assert volume.meta["orientation_on_disk"] == "RAS"
    assert np.allclose(volume.affine[:3, :3], np.eye(3) * SPACING_MM * 1e-3)
    assert volume.node_voxel_counts()["liver"] == 10 * 10 * 10


def test_las_and_ras_copies_give_identical_centroids(tmp_path):
    ids = _hand_map()
    ras = tmp_path / "ras.nii.gz"
    save_label_map(ras, ids, _ras_affine())
    # The same anatomy stored with the first axis flipped (LAS): the array is
    # reversed along i and the affine's x column negated, origin at the old far end.
    las_affine = _ras_affine().copy()
    las_affine[0, 0] = -SPACING_MM
    las_affine[0, 3] = -40.0 + SPACING_MM * (ids.shape[0] - 1)
    las = tmp_path / "las.nii.gz"
    save_label_map(las, ids[::-1], las_affine)
    assert "".join(nib.aff2axcodes(nib.load(las).affine)) == "LAS"
    a = load_label_volume(ras, "cads")
    b = load_label_volume(las, "cads")
    assert b.meta["orientation_on_disk"] == "LAS"
    for name in ("liver", "stomach", "vessel"):
        assert np.allclose(a.node_centroid_B(name), b.node_centroid_B(name), atol=1e-12)
    # Independently: liver voxel centres average i = 29.5 -> x = -40 + 2 * 29.5 mm.
    assert np.allclose(a.node_centroid_B("liver") * 1e3, [19.0, -1.0, -1.0])


def test_per_class_folder_matches_multilabel_file(tmp_path):
    ids = _hand_map()
    folder = tmp_path / "segmentations"
    folder.mkdir()
    for cls, value in (("liver", 5), ("stomach", 6), ("aorta", 7)):
        save_label_map(
            folder / f"{cls}.nii.gz", (ids == value).astype(np.uint8), _ras_affine()
        )
    save_label_map(tmp_path / "multi.nii.gz", ids, _ras_affine())
    from_folder = load_label_volume(folder, "totalsegmentator")
    from_file = load_label_volume(tmp_path / "multi.nii.gz", "cads")
    assert from_folder.node_voxel_counts() == from_file.node_voxel_counts()


def test_float_labels_with_integer_values_are_accepted(tmp_path):
    path = tmp_path / "float_int.nii.gz"
    save_label_map(
        path, _hand_map().astype(np.float32), _ras_affine(), dtype=np.float32
    )
    volume = load_label_volume(path, "cads")
    assert volume.node_voxel_counts()["liver"] == 1000


def _bad_inputs(tmp_path):
    not_nifti = tmp_path / "notes.txt"
    not_nifti.write_text("hello")
    corrupt = tmp_path / "corrupt.nii.gz"
    corrupt.write_bytes(b"\x1f\x8b garbage")
    floats = tmp_path / "float.nii.gz"
    save_label_map(floats, _hand_map() * 0.37, _ras_affine(), dtype=np.float32)
    empty = tmp_path / "empty.nii.gz"
    save_label_map(empty, np.zeros((8, 8, 8)), _ras_affine())
    no_nodes = tmp_path / "no_nodes.nii.gz"
    save_label_map(no_nodes, np.full((8, 8, 8), 99), _ras_affine())
    good = tmp_path / "good.nii.gz"
    save_label_map(good, _hand_map(), _ras_affine())
    return {
        "missing": ([str(tmp_path / "absent.nii.gz")], "file not found"),
        "not_nifti": ([str(not_nifti)], "not a NIfTI file"),
        "corrupt": ([str(corrupt)], "cannot read NIfTI"),
        "float": ([str(floats)], "float labels"),
        "empty": ([str(empty)], "empty volume"),
        "no_nodes": ([str(no_nodes)], "matches a node"),
        "unknown_map": ([str(good), "--label-map", "nonsense"], "unknown label map"),
    }


@pytest.mark.parametrize(
    "case",
    ["missing", "not_nifti", "corrupt", "float", "empty", "no_nodes", "unknown_map"],
)
def test_bad_input_gives_one_clear_line(tmp_path, capsys, case):
    arguments, expected = _bad_inputs(tmp_path)[case]
    code = main(["anatomy-info", *arguments])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert expected in lines[0]
    assert "Traceback" not in captured.err


def test_loader_raises_typed_error(tmp_path):
    with pytest.raises(AnatomyInputError):
        load_label_volume(tmp_path / "absent.nii.gz")
