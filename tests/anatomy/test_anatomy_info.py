"""anatomy-info on a hand-built label map with a known layout."""

from __future__ import annotations

import json

import numpy as np

from sono_drake.anatomy.nifti import save_label_map
from sono_drake.cli import main


def test_reports_known_centroids_and_absent_nodes(tmp_path, capsys):
    # TotalSegmentator v2 ids on a 1 mm grid with origin (-50, -40, -30) mm.
    ids = np.zeros((100, 80, 60), dtype=np.uint8)
    ids[70:90, 30:50, 20:40] = 5  # liver: centres i 70..89 -> x = -50 + 79.5
    ids[10:30, 40:60, 25:35] = 6  # stomach: x = -50 + 19.5
    ids[45:55, 10:20, 0:60] = 52  # aorta (vessel)
    affine = np.eye(4)
    affine[:3, 3] = [-50.0, -40.0, -30.0]
    path = tmp_path / "total.nii.gz"
    save_label_map(path, ids, affine)
    assert main(["anatomy-info", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["label_map"] == "totalsegmentator_v2"  # auto-detected from id 52
    assert report["shape"] == [100, 80, 60]
    assert report["spacing_mm"] == [1.0, 1.0, 1.0]
    assert report["orientation"] == "RAS"
    liver = report["nodes"]["liver"]
    assert liver["voxels"] == 20 * 20 * 20
    assert np.isclose(liver["volume_ml"], 8.0)
    assert np.allclose(liver["centroid_mm"], [29.5, -0.5, -0.5])
    assert np.allclose(liver["bbox_mm"], [[20, -10, -10], [39, 9, 9]])
    stomach = report["nodes"]["stomach"]
    assert np.allclose(stomach["centroid_mm"], [-30.5, 9.5, -0.5])
    assert liver["centroid_mm"][0] > stomach["centroid_mm"][0]
    assert report["nodes"]["vessel"]["voxels"] == 10 * 10 * 60
    assert report["nodes"]["gallbladder"]["voxels"] == 0
    assert report["nodes"]["gallbladder"]["centroid_mm"] is None


def test_table_output_lists_every_node(tmp_path, capsys):
    ids = np.zeros((20, 20, 20), dtype=np.uint8)
    ids[5:10, 5:10, 5:10] = 5
    path = tmp_path / "small.nii.gz"
    save_label_map(path, ids, np.eye(4))
    assert main(["anatomy-info", str(path), "--label-map", "cads"]) == 0
    out = capsys.readouterr().out
    for name in (
        "liver",
        "gallbladder",
        "pancreas",
        "kidney",
        "vessel",
        "spine",
        "stomach",
    ):
        assert name in out
    # The table gives the bounding box too (its extent: 5 voxels of 1 mm).
    (liver,) = [line for line in out.splitlines() if line.startswith("liver")]
    assert liver.split("(")[-1] == "   5.0,    5.0,    5.0)"


def test_a_body_mask_file_gives_the_body_the_dataset_would_use(tmp_path, capsys):
    ids = np.zeros((20, 20, 20), dtype=np.uint8)
    ids[5:10, 5:10, 5:10] = 5
    body = np.zeros(ids.shape, np.uint8)
    body[2:18, 2:18, :] = 1  # wider than the organs' hull
    save_label_map(tmp_path / "labels.nii.gz", ids, np.eye(4))
    save_label_map(tmp_path / "body.nii.gz", body, np.eye(4))
    args = ["anatomy-info", str(tmp_path / "labels.nii.gz"), "--label-map", "cads"]
    assert main(args + ["--json"]) == 0
    hull = json.loads(capsys.readouterr().out)
    assert main(args + ["--body", str(tmp_path / "body.nii.gz"), "--json"]) == 0
    given = json.loads(capsys.readouterr().out)
    assert given["body_source"] == "body mask file" != hull["body_source"]
    assert given["body_voxels"] == 16 * 16 * 20
