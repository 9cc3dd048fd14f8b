"""The dataset command on CT-like label maps, resuming safely, and pose invariance.

The fixtures look like real TotalSegmentator segmentations: synthetic patients cut
to thin slabs at their top and bottom (and at the flanks), 3 mm voxels, stored LAS,
TotalSegmentator `total` ids (no skin label), a CT with more slices than the labels.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sono_drake.anatomy.ct_like import ct_like_patient, write_ct_like_patient
from sono_drake.anatomy.nifti import load_label_volume, save_label_map
from sono_drake.anatomy.surface import BodySurface
from sono_drake.cli import main
from sono_drake.data.build import DatasetConfig, PatientTask, build_patient
from sono_drake.data.store import DatasetSplit, read_manifest
from sono_drake.graph.sensing import (
    SensingConfig,
    SensingMismatchError,
    check_same_sensing,
)
from sono_drake.imaging.probe import ConvexProbe


def _error_lines(err: str) -> list[str]:
    return [
        line for line in err.strip().splitlines() if not line.startswith("dataset:")
    ]


@pytest.fixture(scope="module")
def ct_cohort(tmp_path_factory):
    """Four CT-like patients: with a CT on a larger grid, with a body mask, with a
    lateral field-of-view cut, and one slab too thin to scan."""
    root = tmp_path_factory.mktemp("ct_cohort")
    write_ct_like_patient(
        root / "case_a", ct_like_patient(3, 0, slab_mm=90, ct_extra_slices=5)
    )
    write_ct_like_patient(
        root / "case_b",
        ct_like_patient(3, 1, slab_mm=100),
        with_ct=False,
        with_body=True,
    )
    write_ct_like_patient(
        root / "case_c", ct_like_patient(3, 2, slab_mm=90, lateral_fov_mm=300)
    )
    write_ct_like_patient(root / "case_thin", ct_like_patient(3, 3, slab_mm=24))
    return root


@pytest.fixture(scope="module")
def ct_dataset(ct_cohort, tmp_path_factory):
    out = tmp_path_factory.mktemp("ct_dataset")
    cache = tmp_path_factory.mktemp("ct_cache")
    code = main(
        [
            "dataset",
            "--cohort",
            str(ct_cohort),
            "--out",
            str(out),
            "--workers",
            "2",
            "--test-patients",
            "1",
            "--cache-dir",
            str(cache),
        ]
    )
    assert code == 0
    return out, json.loads((out / "summary.json").read_text()), cache


def test_fixtures_look_like_real_scans(ct_cohort):
    import nibabel as nib

    image = nib.load(str(ct_cohort / "case_a" / "labels.nii.gz"))
    assert "".join(nib.aff2axcodes(image.affine)) == "LAS"
    assert np.allclose(image.header.get_zooms(), 3.0)
    ids = np.unique(np.asarray(image.dataobj))
    assert {5, 4, 7, 52}.issubset(set(ids.tolist()))  # TotalSegmentator v2 ids
    assert not {158, 159} & set(ids.tolist())  # no skin / fat label
    ct = nib.load(str(ct_cohort / "case_a" / "ct.nii.gz"))
    assert ct.shape[2] == image.shape[2] + 5
    volume = load_label_volume(
        ct_cohort / "case_a" / "labels.nii.gz", ct=ct_cohort / "case_a" / "ct.nii.gz"
    )
    assert volume.meta["body_source"] == "ct threshold"
    # The body reaches the top and bottom faces: the scan is cut there.
    assert volume.body[:, :, 0].any() and volume.body[:, :, -1].any()


def test_every_patient_is_built_or_reported_with_its_reason(ct_dataset):
    _, summary, _ = ct_dataset
    failed = {f["patient"]: f["reason"] for f in summary["failed_patients"]}
    assert set(failed) == {"case_thin"}
    assert "too thin" in failed["case_thin"] or "no real skin" in failed["case_thin"]
    assert summary["patients_with_data"] == 3
    sources = {p["patient"]: p["body_source"] for p in summary["per_patient"]}
    assert sources == {
        "case_a": "ct threshold",
        "case_b": "body mask file",
        "case_c": "ct threshold",
    }
    assert summary["trajectories"] > 0
    assert summary["waypoints_per_trajectory"]["max"] <= 160


def test_paths_lie_on_real_skin_only(ct_cohort, ct_dataset):
    out, _, cache = ct_dataset
    for split in ("train", "test"):
        data = DatasetSplit(out, split)
        patients = read_manifest(out)["splits"][split]["patients"]
        for p, patient in enumerate(patients):
            folder = ct_cohort / patient
            ct = folder / "ct.nii.gz"
            body = folder / "body.nii.gz"
            volume = load_label_volume(
                folder / "labels.nii.gz",
                ct=ct if ct.exists() else None,
                body=body if body.exists() else None,
            )
            rows = np.asarray(data.trajectories)
            mine = rows[rows[:, 2] == p]
            X_BC = np.linalg.inv(np.asarray(data.patient_X_CB)[p])
            poses = np.asarray(data.poses)
            centres = np.concatenate(
                [(X_BC @ poses[o : o + n])[:, :3, 3] for o, n, *_ in mine]
            )
            # Independently of BodySurface: distance to the volume's cut faces from
            # the voxel grid (top and bottom slices are cut in every fixture).
            ijk = (
                np.linalg.inv(volume.affine) @ np.c_[centres, np.ones(len(centres))].T
            )[:3].T
            spacing = volume.spacing
            depth_bottom = (ijk[:, 2] + 0.5) * spacing[2]
            depth_top = (volume.shape[2] - 0.5 - ijk[:, 2]) * spacing[2]
            margin = 12e-3
            assert depth_bottom.min() >= margin - 1e-9
            assert depth_top.min() >= margin - 1e-9
            surface = BodySurface.from_volume(volume, cache_dir=str(cache))
            assert surface.on_real_skin(centres).all()


def test_a_second_cohort_in_the_same_folder_is_rebuilt_not_reused(
    ct_cohort, ct_dataset, tmp_path
):
    out, _, cache = ct_dataset
    reused = tmp_path / "reused"
    shutil.copytree(out, reused)
    other = tmp_path / "other"
    for name in ("case_a", "case_b", "case_c"):  # same ids, different anatomy
        write_ct_like_patient(
            other / name, ct_like_patient(9, ("case_a", "case_b", "case_c").index(name))
        )
    args = ["--workers", "1", "--test-patients", "1", "--no-pictures"]
    args += ["--cache-dir", str(cache)]
    assert main(["dataset", "--cohort", str(other), "--out", str(reused), *args]) == 0
    fresh = tmp_path / "fresh"
    assert main(["dataset", "--cohort", str(other), "--out", str(fresh), *args]) == 0
    for split in ("train", "test"):
        a = np.load(reused / split / "poses.npy")
        assert np.array_equal(a, np.load(fresh / split / "poses.npy"))
        assert not np.array_equal(a, np.load(out / split / "poses.npy"))


def test_resume_redraws_missing_pictures(ct_cohort, ct_dataset, tmp_path):
    out, _, cache = ct_dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    lost = copy / "pictures" / "case_a_trajectories.png"
    assert lost.exists()
    part_bytes = (copy / "parts" / "case_a.npz").read_bytes()
    lost.unlink()
    (copy / "summary.json").unlink()
    args = ["--workers", "1", "--test-patients", "1", "--cache-dir", str(cache)]
    assert main(["dataset", "--cohort", str(ct_cohort), "--out", str(copy), *args]) == 0
    assert lost.exists()
    assert (copy / "parts" / "case_a.npz").read_bytes() == part_bytes


@pytest.mark.parametrize("value", ["0", "-1", "4"])
def test_bad_test_patient_counts_fail_up_front(ct_cohort, tmp_path, capsys, value):
    out = tmp_path / "out"
    code = main(
        [
            "dataset",
            "--cohort",
            str(ct_cohort),
            "--out",
            str(out),
            "--test-patients",
            value,
        ]
    )
    err = _error_lines(capsys.readouterr().err)
    assert code == 2 and len(err) == 1 and "test" in err[0]
    assert not out.exists()  # nothing written


def test_an_output_path_that_is_a_file_fails_in_one_line(ct_cohort, tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    for out in (target, target / "below"):
        code = main(
            [
                "dataset",
                "--cohort",
                str(ct_cohort),
                "--out",
                str(out),
                "--test-patients",
                "1",
            ]
        )
        err = _error_lines(capsys.readouterr().err)
        assert code == 2 and len(err) == 1 and str(target) in err[0]


def test_translating_the_affine_changes_no_stored_feature(tmp_path):
    case = ct_like_patient(3, 0, slab_mm=90, orientation="RAS")
    shifted = case.affine_mm.copy()
    shifted[:3, 3] += [100.0, -100.0, 100.0]  # 10 cm along each axis
    config = DatasetConfig(pictures=False)
    parts = {}
    for name, affine in (("original", case.affine_mm), ("shifted", shifted)):
        folder = tmp_path / name
        folder.mkdir()
        save_label_map(folder / "labels.nii.gz", case.ids, affine)
        save_label_map(folder / "body.nii.gz", case.body, affine)
        task = PatientTask(
            "p",
            0,
            str(folder / "labels.nii.gz"),
            "auto",
            str(folder / "out"),
            config,
            str(tmp_path / "cache"),
            None,
            str(folder / "body.nii.gz"),
        )
        build_patient(task)
        parts[name] = dict(np.load(folder / "out" / "parts" / "p.npz"))
    a, b = parts["original"], parts["shifted"]
    assert np.allclose(
        np.linalg.inv(b["X_CB"]) @ a["X_CB"], _translation([100e-3, -100e-3, 100e-3])
    )
    for key in a:
        if key in ("key", "X_CB", "summary"):
            continue
        if a[key].dtype.kind in "fc":
            assert np.allclose(a[key], b[key], atol=1e-6), key
        else:
            assert np.array_equal(a[key], b[key]), key


def _translation(p):
    X = np.eye(4)
    X[:3, 3] = p
    return X


def test_sensing_config_round_trip_and_mismatch(ct_dataset):
    out, _, _ = ct_dataset
    config = SensingConfig()
    assert SensingConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    manifest = read_manifest(out, sensing=config)
    assert manifest["sensing"] == config.to_dict()
    deeper = SensingConfig(probe=ConvexProbe(depth_m=0.12))
    with pytest.raises(SensingMismatchError, match="probe.depth_m: 0.12 vs 0.16"):
        read_manifest(out, sensing=deeper)
    with pytest.raises(SensingMismatchError) as error:
        check_same_sensing(config, deeper, "a checkpoint", "the dataset")
    assert "\n" not in str(error.value)


def test_relation_pruning_is_stored_and_computed_on_training_patients(ct_dataset):
    out, summary, _ = ct_dataset
    manifest = read_manifest(out)
    pruning = manifest["relation_slots"]
    layout = pruning["layout_size"]
    assert layout == len(SensingConfig().schema.triplets)
    kept = pruning["pruned"]
    assert 0 < len(kept) < layout and kept == sorted(kept)
    assert summary["relation_slots"] == {"layout_size": layout, "pruned": len(kept)}
    # Independently from the training arrays: frequency among co-present waypoints.
    train = DatasetSplit(out, "train")
    presence = np.asarray(train.presence) > 0
    relations = np.asarray(train.relations) > 0
    triplets = np.array(SensingConfig().schema.triplet_indices)
    both = presence[:, triplets[:, 0]] & presence[:, triplets[:, 2]]
    frequency = (relations & both).sum(0) / np.maximum(both.sum(0), 1)
    expected = np.flatnonzero((both.sum(0) >= 20) & (frequency >= 0.01))
    # The training split holds only trajectories that passed every check, as the
    # pruning did: the two computations see the same waypoints.
    assert kept == expected.tolist()


def test_discovery_finds_upper_case_files_and_class_mask_folders(tmp_path, capsys):
    """A.NII.GZ and a TotalSegmentator class-mask folder used to be skipped
    silently; anything else in the folder is named on stderr."""
    from sono_drake.anatomy.nifti import save_label_map
    from sono_drake.data.build import discover_cohort, file_digest

    ids = np.zeros((8, 8, 8), np.uint8)
    ids[2:6, 2:6, 2:6] = 5
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    save_label_map(tmp_path / "A.NII.GZ", ids, affine)
    save_label_map(tmp_path / "b.nii.gz", ids, affine)
    masks = tmp_path / "case_c"
    masks.mkdir()
    save_label_map(masks / "liver.nii.gz", ids > 0, affine)
    (tmp_path / "notes").mkdir()
    entries = discover_cohort(tmp_path)
    assert [e.patient_id for e in entries] == ["A", "b", "case_c"]
    assert Path(entries[2].labels_path) == masks
    assert (
        "notes is neither a label map nor a patient folder" in capsys.readouterr().err
    )
    # A mask folder's digest follows its files' bytes.
    before = file_digest(masks)
    save_label_map(masks / "liver.nii.gz", np.roll(ids, 1, 0) > 0, affine)
    assert file_digest(masks) != before


def test_discovery_finds_a_mask_folder_s_ct_and_skips_hidden_names(tmp_path, capsys):
    """A CT among a patient's per-class masks was not used (the skin came from
    the organs' hull); labels.nii (uncompressed) in a patient folder was taken for
    a mask folder; a hidden ._x.nii.gz became a patient."""
    from sono_drake.anatomy.nifti import save_label_map
    from sono_drake.data.build import discover_cohort, file_digest

    ids = np.zeros((8, 8, 8), np.uint8)
    ids[2:6, 2:6, 2:6] = 5
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    masks = tmp_path / "case_a"
    masks.mkdir()
    save_label_map(masks / "liver.nii.gz", ids > 0, affine)
    import nibabel as nib

    ct = np.full(ids.shape, -1000, np.int16)
    ct[1:7, 1:7, 1:7] = 40  # soft tissue around the liver, air outside
    nib.save(nib.Nifti1Image(ct, affine), masks / "ct.nii.gz")
    plain = tmp_path / "case_b"
    plain.mkdir()
    save_label_map(plain / "labels.nii", ids, affine)
    save_label_map(plain / "body.nii", ids > 0, affine)
    (tmp_path / "._case_a.nii.gz").write_bytes(b"resource fork")
    (masks / "._spleen.nii.gz").write_bytes(b"resource fork")
    hidden_only = tmp_path / "case_c"
    hidden_only.mkdir()
    (hidden_only / "._liver.nii.gz").write_bytes(b"resource fork")
    before = file_digest(masks)
    (masks / "._spleen.nii.gz").write_bytes(b"another resource fork")
    assert file_digest(masks) == before  # hidden files are not the patient's
    entries = {e.patient_id: e for e in discover_cohort(tmp_path)}
    assert sorted(entries) == ["case_a", "case_b"]
    assert Path(entries["case_a"].labels_path) == masks
    # The mask folder's CT is the loader's to find: the body is the CT's.
    volume = load_label_volume(masks, "totalsegmentator")
    assert volume.meta["body_source"] == "ct threshold"
    assert Path(entries["case_b"].labels_path) == plain / "labels.nii"
    assert Path(entries["case_b"].body_path) == plain / "body.nii"
    assert "case_c is neither a label map" in capsys.readouterr().err


def test_discovery_leaves_the_ct_pattern_folder_out_and_ignores_case(tmp_path, capsys):
    """The documented --ct-pattern 'ct/{patient}.nii.gz' made its ct/ folder a
    patient (a folder of .nii.gz files), listed as failed, shifting the random
    stream of every patient after it; Labels.nii.gz was taken for a mask."""
    from sono_drake.anatomy.nifti import save_label_map
    from sono_drake.data.build import discover_cohort

    ids = np.zeros((8, 8, 8), np.uint8)
    ids[2:6, 2:6, 2:6] = 5
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    save_label_map(tmp_path / "p1.nii.gz", ids, affine)
    folder = tmp_path / "p2"
    folder.mkdir()
    save_label_map(folder / "Labels.NII.GZ", ids, affine)
    (tmp_path / "ct").mkdir()
    for patient in ("p1", "p2"):
        save_label_map(tmp_path / "ct" / f"{patient}.nii.gz", ids, affine)
    entries = discover_cohort(tmp_path, ct_pattern="ct/{patient}.nii.gz")
    assert [e.patient_id for e in entries] == ["p1", "p2"]
    assert [Path(e.ct_path) for e in entries] == [
        tmp_path / "ct" / "p1.nii.gz",
        tmp_path / "ct" / "p2.nii.gz",
    ]
    assert Path(entries[1].labels_path) == folder / "Labels.NII.GZ"
    assert "note:" not in capsys.readouterr().err
    # Without the pattern the folder is what it looks like: a mask folder.
    assert "ct" in [e.patient_id for e in discover_cohort(tmp_path)]


def test_a_listed_patient_whose_folder_is_gone_is_left_to_its_build(tmp_path, capsys):
    """cohort.json naming patient_gone/labels.nii.gz, whose folder was deleted,
    failed the discovery of the whole cohort (looking for a CT beside it)."""
    from sono_drake.anatomy.nifti import save_label_map
    from sono_drake.data.build import discover_cohort

    ids = np.zeros((8, 8, 8), np.uint8)
    ids[2:6, 2:6, 2:6] = 5
    (tmp_path / "p1").mkdir()
    save_label_map(tmp_path / "p1" / "labels.nii.gz", ids, np.eye(4))
    records = [
        {"id": "p1", "labels": "p1/labels.nii.gz"},
        {"id": "patient_gone", "labels": "patient_gone/labels.nii.gz"},
    ]
    (tmp_path / "cohort.json").write_text(json.dumps({"patients": records}))
    entries = discover_cohort(tmp_path)
    assert [e.patient_id for e in entries] == ["p1", "patient_gone"]
    assert entries[1].ct_path is None and entries[1].body_path is None
    assert "patient_gone/labels.nii.gz does not exist" in capsys.readouterr().err


def test_a_found_ct_on_another_grid_leaves_the_hull_and_a_named_one_fails(
    tmp_path, capsys
):
    """labels.nii.gz beside a ct.nii.gz resampled to another grid failed the
    patient, where the same CT among per-class masks left the hull with a note.
    A CT found beside the labels is now left out the same way, here and in the
    evaluations that reload the patient from the manifest's record; one named by
    --ct-pattern still has to fit."""
    from sono_drake.anatomy.nifti import AnatomyInputError
    from sono_drake.data.build import (
        DatasetError,
        _load_patient_volume,
        discover_cohort,
        source_record,
    )
    from sono_drake.planning.kinematic_env import PatientScene

    case = ct_like_patient(3, 0, slab_mm=90, orientation="RAS")
    folder = tmp_path / "cohort" / "case_a"
    write_ct_like_patient(folder, case, with_ct=False)
    coarse = case.affine_mm.copy()
    coarse[:3, :3] *= 2.0  # every other voxel: another grid
    save_label_map(
        folder / "ct.nii.gz", case.ct_hu[::2, ::2, ::2], coarse, dtype=np.int16
    )
    with pytest.raises(AnatomyInputError, match="grid"):
        load_label_volume(folder / "labels.nii.gz", ct=folder / "ct.nii.gz")
    hull = load_label_volume(folder / "labels.nii.gz")
    assert hull.meta["body_source"] == "hull of labelled tissue"

    (entry,) = discover_cohort(tmp_path / "cohort")
    assert Path(entry.ct_path) == folder / "ct.nii.gz" and not entry.ct_required
    record = source_record(entry)
    assert record["ct_required"] is False
    task = PatientTask(
        entry.patient_id, 0, entry.labels_path, entry.label_map, str(tmp_path),
        DatasetConfig(pictures=False), None, entry.ct_path, entry.body_path,
        entry.ct_required,
    )  # fmt: skip
    for volume in (
        _load_patient_volume(task),
        PatientScene.from_record(record, None, np.eye(4), 0.5).volume,
    ):
        assert volume.meta["body_source"] == "hull of labelled tissue"
        assert np.array_equal(volume.body, hull.body)
        (line,) = volume.meta["ignored_files"]
        assert line.startswith("ct.nii.gz: ") and "grid" in line
    # A manifest written before ct_required held a CT that had to fit.
    del record["ct_required"]
    with pytest.raises(AnatomyInputError, match="grid"):
        PatientScene.from_record(record, None, np.eye(4), 0.5)

    (named,) = discover_cohort(tmp_path / "cohort", ct_pattern="{patient}/ct.nii.gz")
    assert named.ct_required and source_record(named)["ct_required"] is True
    task = PatientTask(
        named.patient_id, 0, named.labels_path, named.label_map, str(tmp_path),
        DatasetConfig(pictures=False), None, named.ct_path, named.body_path,
        named.ct_required,
    )  # fmt: skip
    with pytest.raises(DatasetError, match="case_a: .*grid"):
        _load_patient_volume(task)
    assert "note:" not in capsys.readouterr().err
