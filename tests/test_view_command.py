"""`sono-drake view`: PNG + SG JSON at one pose, one-line errors on bad input."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from sono_drake.cli import main

# TotalSegmentator v2 ids: liver 5, gallbladder 4.
LIVER_ID, GALLBLADDER_ID = 5, 4


@pytest.fixture(scope="module")
def label_file(tmp_path_factory):
    """2 mm voxels; liver at x in [-50, -10] mm, gallbladder at [10, 40] mm, both
    30..70 mm below y = 0, 30 mm thick in z; a box of fat-like body around them."""
    shape = (100, 80, 20)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [-99.0, -139.0, -19.0]
    i, j, k = np.meshgrid(*(np.arange(s) for s in shape), indexing="ij")
    x, y, z = -99.0 + 2 * i, -139.0 + 2 * j, -19.0 + 2 * k
    ids = np.zeros(shape, np.uint8)
    band = (y < -30) & (y > -70) & (np.abs(z) < 15)
    ids[band & (x > -50) & (x < -10)] = LIVER_ID
    ids[band & (x > 10) & (x < 40)] = GALLBLADDER_ID
    path = tmp_path_factory.mktemp("view") / "labels.nii.gz"
    nib.save(nib.Nifti1Image(ids, affine), str(path))
    return path


def test_view_writes_png_and_graph_json(label_file, tmp_path, capsys):
    out, sg = tmp_path / "view.png", tmp_path / "sg.json"
    # Face at y = 0 mm, RX = 90 deg: beam along -y_B, x_P along +x_B.
    rc = main(
        [
            "view",
            "--volume",
            str(label_file),
            "--pose",
            "0",
            "0",
            "0",
            "90",
            "0",
            "0",
            "--out",
            str(out),
            "--json",
            str(sg),
            "--bmode",
        ]
    )
    assert rc == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(sg.read_text())
    assert data["nodes"]["liver"]["present"] and data["nodes"]["gallbladder"]["present"]
    # Liver (smaller x_B) is on the image left; a 20 mm gap is not adjacency.
    assert data["relations"] == [["liver", "left_of", "gallbladder"]]
    np.testing.assert_allclose(np.asarray(data["X_BP"])[:3, 2], [0, -1, 0], atol=1e-12)
    assert "present: liver, gallbladder" in capsys.readouterr().out


def test_pose_json_gives_the_same_graph(label_file, tmp_path):
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"xyz_mm": [0, 0, 0], "rpy_deg": [90, 0, 0]}))
    sg = tmp_path / "sg.json"
    args = ["view", "--volume", str(label_file), "--pose-json", str(pose)]
    assert main(args + ["--out", str(tmp_path / "a.png"), "--json", str(sg)]) == 0
    assert json.loads(sg.read_text())["relations"] == [
        ["liver", "left_of", "gallbladder"]
    ]


def test_non_finite_pose_is_a_one_line_error(label_file, tmp_path, capsys):
    out = tmp_path / "view.png"
    rc = main(
        ["view", "--volume", str(label_file), "--pose", "nan", "0", "0", "0", "0", "0"]
        + ["--out", str(out)]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "finite" in err
    assert not out.exists()


def test_missing_volume_is_a_one_line_error(tmp_path, capsys):
    rc = main(
        ["view", "--volume", str(tmp_path / "none.nii.gz"), "--pose"]
        + ["0"] * 6
        + ["--out", str(tmp_path / "v.png")]
    )
    assert rc == 2
    assert "not found" in capsys.readouterr().err
