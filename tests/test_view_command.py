"""`sono-drake view`: PNG + SG JSON at one pose, one-line errors on bad input."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from sono_drake.cli import main

# TotalSegmentator v2 ids: liver 5, gallbladder 4; 90 is no schema node (other
# tissue that makes up the body).
LIVER_ID, GALLBLADDER_ID, OTHER_TISSUE_ID = 5, 4, 90


@pytest.fixture(scope="module")
def label_file(tmp_path_factory):
    """2 mm voxels, centres at odd mm; liver at x in [-50, -10] mm, gallbladder at
    [10, 40] mm, both 30..70 mm below y = 0, 30 mm thick in z, inside a body of
    other tissue filling |x| < 90 mm, y < 0 (the skin is the plane y = 0)."""
    shape = (100, 80, 20)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [-99.0, -139.0, -19.0]
    i, j, k = np.meshgrid(*(np.arange(s) for s in shape), indexing="ij")
    x, y, z = -99.0 + 2 * i, -139.0 + 2 * j, -19.0 + 2 * k
    ids = np.zeros(shape, np.uint8)
    ids[(y < 0) & (np.abs(x) < 90)] = OTHER_TISSUE_ID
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
    captured = capsys.readouterr()
    assert "present: liver, gallbladder" in captured.out
    assert captured.err == ""  # on the skin, facing into the body: no warning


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


def test_a_pose_file_that_is_a_folder_is_named_so(label_file, tmp_path, capsys):
    rc = main(
        ["view", "--volume", str(label_file), "--pose-json", str(tmp_path)]
        + ["--out", str(tmp_path / "v.png")]
    )
    assert rc == 2
    assert "is a folder, not a JSON file" in capsys.readouterr().err


def _view(label_file, tmp_path, pose, *extra):
    return (
        ["view", "--volume", str(label_file), "--pose"]
        + [str(v) for v in pose]
        + ["--out", str(tmp_path / "view.png"), *extra]
    )


def _one_error_line(capsys, argv) -> str:
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sono-drake view: error: ")
    return lines[0]


# ---- the pose check (view's help: refuse > 50 mm outside, warn off-skin) ---------
@pytest.mark.parametrize(
    "pose",
    [
        (0, 80, 0, 90, 0, 0),  # 81 mm above the skin plane
        (1e20, 0, 0, 0, 0, 0),  # metres typed as millimetres, and then some
        (0, -1e6, 0, 90, 0, 0),  # a kilometre behind the patient
    ],
)
def test_pose_far_outside_the_body_is_refused(label_file, tmp_path, capsys, pose):
    line = _one_error_line(capsys, _view(label_file, tmp_path, pose))
    assert "more than 50 mm outside the body" in line
    # The message tells where the label map lies (x spans -100..100 mm).
    assert "x -100..100" in line
    # The body mask is the hull of the labels (no CT): the message says so.
    assert "the body mask is the hull of the labelled tissue" in line
    assert list(tmp_path.iterdir()) == []


def test_max_outside_flag_moves_the_limit(label_file, tmp_path, capsys):
    # 81 mm out: refused by default, accepted (with a warning) under a 100 mm limit.
    pose = (0, 80, 0, 90, 0, 0)
    assert main(_view(label_file, tmp_path, pose, "--max-outside-mm", "100")) == 0
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "does not touch the skin" in lines[0]


def test_probe_above_the_skin_warns_on_one_line(label_file, tmp_path, capsys):
    # Face 20 mm above the skin plane y = 0; the nearest body-voxel centres are at
    # (+-1, -1, +-1) mm, sqrt(21^2 + 2) = 21.05 mm away.
    assert main(_view(label_file, tmp_path, (0, 20, 0, 90, 0, 0))) == 0
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert lines == [
        "sono-drake view: warning: the probe does not touch the skin "
        "(face centre 21 mm outside the body)"
    ]
    assert (tmp_path / "view.png").exists()


def test_probe_facing_away_from_the_skin_warns_on_one_line(
    label_file, tmp_path, capsys
):
    # On the skin but RX = -90: the beam points along +y_B, straight out of the body.
    assert main(_view(label_file, tmp_path, (0, 0, 0, -90, 0, 0))) == 0
    lines = capsys.readouterr().err.splitlines()
    assert lines == [
        "sono-drake view: warning: the probe faces away from the skin "
        "(beam 180 deg from the inward skin normal)"
    ]


def test_both_warnings_share_one_line(label_file, tmp_path, capsys):
    assert main(_view(label_file, tmp_path, (0, 20, 0, -90, 0, 0))) == 0
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1
    assert "does not touch the skin" in lines[0] and "faces away" in lines[0]


def test_tilted_probe_on_the_skin_does_not_warn(label_file, tmp_path, capsys):
    # 60 deg from the inward normal (RX = 30): still facing into the body.
    assert main(_view(label_file, tmp_path, (0, 0, 0, 30, 0, 0))) == 0
    assert capsys.readouterr().err == ""


# ---- outputs --------------------------------------------------------------------
def test_out_under_a_file_is_refused(label_file, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "view.png"
    argv = ["view", "--volume", str(label_file), "--pose", "0", "0", "0", "90", "0"]
    line = _one_error_line(capsys, argv + ["0", "--out", str(out)])
    assert f"--out {out} lies under the file {blocker}" in line


def test_out_that_is_a_folder_is_refused(label_file, tmp_path, capsys):
    folder = tmp_path / "view.png"
    folder.mkdir()
    argv = ["view", "--volume", str(label_file), "--pose", "0", "0", "0", "90", "0"]
    line = _one_error_line(capsys, argv + ["0", "--out", str(folder)])
    assert f"--out {folder} is an existing folder, not a file" in line


def test_out_without_png_suffix_is_refused(label_file, tmp_path, capsys):
    argv = ["view", "--volume", str(label_file), "--pose", "0", "0", "0", "90", "0"]
    line = _one_error_line(capsys, argv + ["0", "--out", str(tmp_path / "v.jpg")])
    assert "--out must name a .png file" in line


def test_json_under_a_file_is_refused_before_any_write(label_file, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    sg = blocker / "sg.json"
    line = _one_error_line(
        capsys, _view(label_file, tmp_path, (0, 0, 0, 90, 0, 0), "--json", str(sg))
    )
    assert f"--json {sg} lies under the file {blocker}" in line
    assert not (tmp_path / "view.png").exists()


def test_json_and_out_naming_one_file_is_refused(label_file, tmp_path, capsys):
    out = tmp_path / "view.png"
    line = _one_error_line(
        capsys, _view(label_file, tmp_path, (0, 0, 0, 90, 0, 0), "--json", str(out))
    )
    assert "--json and --out name the same file" in line


def test_missing_output_folders_are_created(label_file, tmp_path):
    out, sg = tmp_path / "a" / "view.png", tmp_path / "b" / "sg.json"
    argv = ["view", "--volume", str(label_file), "--pose", "0", "0", "0", "90", "0"]
    assert main(argv + ["0", "--out", str(out), "--json", str(sg)]) == 0
    assert out.is_file() and json.loads(sg.read_text())["X_BP"]


# ---- bad numbers and pose files ---------------------------------------------------
@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--depth-mm", "0"], "--depth-mm must be a positive number of mm, got 0"),
        (["--radius-mm", "inf"], "--radius-mm must be a positive number of mm"),
        (["--sector-angle-deg", "180"], "--sector-angle-deg must lie in (0, 180)"),
        (["--max-outside-mm", "-1"], "--max-outside-mm must be >= 0, got -1"),
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
    ],
)
def test_bad_numbers_are_one_line(label_file, tmp_path, capsys, flags, expected):
    line = _one_error_line(
        capsys, _view(label_file, tmp_path, (0, 0, 0, 90, 0, 0), *flags)
    )
    assert expected in line


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ('{"xyz_mm": [0, 0], "rpy_deg": [90, 0, 0]}', "xyz_mm must be 3 numbers"),
        ('{"xyz_mm": [0, 0, "a"], "rpy_deg": [90, 0, 0]}', "xyz_mm must be 3 numbers"),
        ('{"xyz_mm": [0, 0, 0], "rpy_deg": [90, null, 0]}', "rpy_deg values must be"),
        ('{"X_BP": [[1, 0], [0, 1]]}', "X_BP must be 4 x 4 numbers"),
        (
            '{"X_BP": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
            "not a rigid transform",
        ),
        ('{"pose": [0, 0, 0]}', "expected {'X_BP': 4x4} or xyz_mm + rpy_deg"),
        ("[1, 2", "not valid JSON"),
    ],
)
def test_bad_pose_file_is_one_line(label_file, tmp_path, capsys, content, expected):
    pose = tmp_path / "pose.json"
    pose.write_text(content)
    argv = ["view", "--volume", str(label_file), "--pose-json", str(pose)]
    line = _one_error_line(capsys, argv + ["--out", str(tmp_path / "v.png")])
    assert expected in line
    assert not (tmp_path / "v.png").exists()


def test_deep_inside_only_warns_about_contact():
    # A 140 mm thick half-space body (y < 0, 2 mm voxels centred at odd mm): a face
    # 40 mm deep with the beam pointing out (+y) is 41 mm from the nearest voxel
    # outside (y = +1 mm, x and z offsets of 1 mm: sqrt(41^2 + 2) = 41.02 mm).  Deep
    # inside, the beam direction is not judged.
    from sono_drake.anatomy.label_volume import LabelVolume
    from sono_drake.commands.view import check_pose
    from sono_drake.imaging.poses import pose_from_xyz_mm_rpy_deg

    shape = (60, 100, 60)
    affine = np.diag([0.002, 0.002, 0.002, 1.0])
    affine[:3, 3] = [-0.059, -0.139, -0.059]
    y = -0.139 + 0.002 * np.arange(100)
    body = np.broadcast_to((y < 0)[None, :, None], shape).copy()
    labels = np.zeros(shape, np.uint8)
    labels[28:32, 10:14, 28:32] = 1
    volume = LabelVolume(labels, affine, ("liver",), body)
    deep = pose_from_xyz_mm_rpy_deg([0, -40, 0], [-90, 0, 0])
    assert check_pose(volume, deep, 50.0) == (
        "the probe does not touch the skin (face centre 41 mm inside the body)"
    )
    on_skin = pose_from_xyz_mm_rpy_deg([0, 0, 0], [-90, 0, 0])
    assert check_pose(volume, on_skin, 50.0) == (
        "the probe faces away from the skin (beam 180 deg from the inward skin normal)"
    )


def test_ct_body_mask_defines_the_skin(label_file, tmp_path, capsys):
    # A CT whose body reaches 20 mm higher than the labels (soft tissue, 40 HU, for
    # y < 20 mm): a face at y = 20 mm is then on the skin (nearest body-voxel
    # centres at (+-1, 19, +-1) mm, 1.7 mm away), where the labels alone say 21 mm
    # outside.
    image = nib.load(label_file)
    shape = image.shape
    j = np.arange(shape[1])
    y = -139.0 + 2 * j
    x = -99.0 + 2 * np.arange(shape[0])
    inside = (y < 20)[None, :, None] & (np.abs(x) < 90)[:, None, None]
    hu = np.where(np.broadcast_to(inside, shape), 40, -1000).astype(np.int16)
    ct = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(hu, image.affine), str(ct))
    pose = (0, 20, 0, 90, 0, 0)
    assert main(_view(label_file, tmp_path, pose, "--ct", str(ct))) == 0
    assert capsys.readouterr().err == ""
    assert main(_view(label_file, tmp_path, pose)) == 0
    assert "21 mm outside the body" in capsys.readouterr().err


def test_out_in_a_folder_that_is_not_writable_is_refused(
    label_file, tmp_path, capsys, unwritable
):
    folder = tmp_path / "pictures"
    folder.mkdir()
    unwritable(folder)
    argv = ["view", "--volume", str(label_file), "--pose", "0", "0", "0", "90", "0"]
    line = _one_error_line(capsys, argv + ["0", "--out", str(folder / "view.png")])
    assert f"folder {folder} is not writable" in line


def test_view_takes_its_sensing_config_from_a_dataset(label_file, tmp_path, capsys):
    import json

    from sono_drake.graph.sensing import SensingConfig
    from sono_drake.imaging.probe import ConvexProbe

    sensing = SensingConfig(probe=ConvexProbe(depth_m=0.08))
    (tmp_path / "manifest.json").write_text(json.dumps({"sensing": sensing.to_dict()}))
    volume = label_file
    sg = tmp_path / "sg.json"
    code = main(
        [
            "view",
            "--volume",
            str(volume),
            "--pose",
            "0",
            "0",
            "0",
            "90",
            "0",
            "0",
            "--out",
            str(tmp_path / "v.png"),
            "--json",
            str(sg),
            "--sensing",
            str(tmp_path),
        ]
    )
    assert code == 0
    assert json.loads(sg.read_text())["probe"]["depth_m"] == 0.08
    missing = tmp_path / "nothing"
    missing.mkdir()
    code = main(
        [
            "view",
            "--volume",
            str(volume),
            "--pose",
            "0",
            "0",
            "0",
            "90",
            "0",
            "0",
            "--out",
            str(tmp_path / "w.png"),
            "--sensing",
            str(missing),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "neither a dataset" in err[0]


def test_a_body_mask_file_moves_the_skin_the_pose_is_checked_against(
    label_file, tmp_path, capsys
):
    """--body gives the skin the dataset saw: a body mask ending 20 mm below the
    label map's tissue (y < -20 mm) puts the face at y = 0 outside it, by 21 mm to
    the nearest voxel centres at (+-1, -21, +-1) mm, where without it the face
    touches the skin."""
    image = nib.load(str(label_file))
    ids = np.asarray(image.dataobj)
    y = -139.0 + 2 * np.arange(ids.shape[1])
    body = np.zeros(ids.shape, np.uint8)
    body[:, y < -20] = 1
    body_file = tmp_path / "body.nii.gz"
    nib.save(nib.Nifti1Image(body, image.affine), str(body_file))
    pose = (0, 0, 0, 90, 0, 0)
    assert main(_view(label_file, tmp_path, pose)) == 0
    assert capsys.readouterr().err == ""
    assert main(_view(label_file, tmp_path, pose, "--body", str(body_file))) == 0
    assert capsys.readouterr().err.splitlines() == [
        "sono-drake view: warning: the probe does not touch the skin "
        "(face centre 21 mm outside the body)"
    ]
