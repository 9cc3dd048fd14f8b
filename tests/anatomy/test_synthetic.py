"""The synthetic cohort: plausible, non-overlapping, deterministic anatomy."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from sono_drake.anatomy import synthetic
from sono_drake.anatomy.label_maps import DEFAULT_NODE_NAMES
from sono_drake.anatomy.nifti import load_label_volume
from sono_drake.anatomy.synthetic import (
    ADULT_VOLUME_RANGES_ML,
    CADS_IDS,
    generate_patient,
    node_volumes_ml,
    write_cohort,
)

# Fraction of each organ's shape that must survive painting (no organ carved away).
MIN_KEPT = 0.75


def _check_patient(patient) -> None:
    volume = patient.volume
    volumes = node_volumes_ml(volume)
    for name in DEFAULT_NODE_NAMES:
        lo, hi = ADULT_VOLUME_RANGES_ML[name]
        assert lo <= volumes[name] <= hi, (patient.patient_id, name, volumes[name])
    for organ, kept in patient.ground_truth["kept"].items():
        assert kept >= MIN_KEPT, (patient.patient_id, organ, kept)
    # Torso size of a typical adult (docs/architecture.md, "Synthetic cohort"):
    # left-right 30-38 cm, antero-posterior 20-28 cm.
    body = np.argwhere(volume.body)
    extent_mm = (body.max(axis=0) - body.min(axis=0) + 1) * volume.spacing * 1e3
    assert 290 <= extent_mm[0] <= 385 and 195 <= extent_mm[1] <= 285, extent_mm
    centre = {n: volume.node_centroid_B(n) for n in DEFAULT_NODE_NAMES}
    assert centre["liver"][0] > centre["stomach"][0]  # liver right of stomach
    # Aorta posterior to the pancreas: aorta voxels (CADS 7) behind the pancreas.
    aorta_y = volume.voxel_to_B(np.argwhere(patient.ids == 7).mean(0)[None])[0][1]
    assert aorta_y < centre["pancreas"][1]
    # Gallbladder inferior to the liver's dome (highest liver voxel).
    liver_top_z = volume.node_bbox_B("liver")[1][2]
    assert centre["gallbladder"][2] < liver_top_z - 0.03
    # Gallbladder on the right, kidneys on both sides of the spine.
    assert centre["gallbladder"][0] > 0.02
    right = np.argwhere(patient.ids == 2)[:, 0].mean()
    left = np.argwhere(patient.ids == 3)[:, 0].mean()
    x_right = volume.voxel_to_B(np.array([[right, 0, 0]]))[0][0]
    x_left = volume.voxel_to_B(np.array([[left, 0, 0]]))[0][0]
    assert x_right > 0.03 and x_left < -0.03
    # Every organ lies inside the body.
    assert not np.any((volume.labels > 0) & ~volume.body)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_patient_is_plausible(index):
    _check_patient(generate_patient(seed=0, index=index))


@pytest.mark.slow
def test_whole_default_cohort_is_plausible():
    for index in range(24):
        _check_patient(generate_patient(seed=0, index=index))


def test_painting_never_overwrites_an_organ(monkeypatch):
    """Organs are painted into free cavity voxels only, so no voxel has two organs.

    Independent record: every call of the painter is observed (the ids before and
    after it), and the final map is checked against that record."""
    calls = []
    original_paint = synthetic._Grid.paint

    def recording_paint(grid, slices, inside, label):
        before = grid.ids.copy()
        cavity = grid.cavity.copy()
        result = original_paint(grid, slices, inside, label)
        changed = np.flatnonzero(before != grid.ids)
        calls.append((label, changed, before.reshape(-1)[changed], cavity))
        return result

    monkeypatch.setattr(synthetic._Grid, "paint", recording_paint)
    patient = generate_patient(seed=3, index=0, spacing_mm=3.0)
    final = patient.ids.reshape(-1)
    assert len(calls) >= 10  # every organ went through the painter
    wall_ids = (CADS_IDS["subcutaneous_tissue"], CADS_IDS["muscle"])
    written = np.zeros(final.size, dtype=int)
    for label, changed, before, cavity in calls:
        # Each call only filled free voxels, inside the abdominal cavity ...
        assert np.all(before == 0), label
        assert np.all(cavity.reshape(-1)[changed]), label
        # ... and no later step changed what it wrote.
        assert np.all(final[changed] == label), label
        written[changed] += 1
    assert written.max() == 1  # no voxel written twice
    # Every organ voxel of the final map came from exactly one painter call: only
    # the wall layers (painted directly, before the organs) are set otherwise.
    organ = (final != 0) & ~np.isin(final, wall_ids)
    assert np.all(written[organ] == 1)


def test_node_masks_follow_the_cads_ids():
    # The CADS id table by hand (CADS global ids; spine = vertebrae L5..T10).
    node_ids = {
        "liver": [5],
        "gallbladder": [4],
        "pancreas": [10],
        "kidney": [2, 3],
        "vessel": [7, 8, 9],
        "spine": list(range(18, 26)),
        "stomach": [6],
    }
    patient = generate_patient(seed=3, index=0, spacing_mm=3.0)
    for name, ids in node_ids.items():
        expected = np.isin(patient.ids, ids)
        assert expected.any(), name
        assert np.array_equal(patient.volume.node_mask(name), expected), name
    # Spleen, duodenum and the wall are no nodes: background in the LabelVolume.
    others = np.isin(patient.ids, [1, 56, 158, 159])
    assert others.any() and not patient.volume.labels[others].any()


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_same_seed_identical_bytes_other_seed_differs(tmp_path):
    a = write_cohort(
        tmp_path / "a", 2, seed=7, spacing_mm=3.0, workers=1, progress=False
    )
    write_cohort(tmp_path / "b", 2, seed=7, spacing_mm=3.0, workers=2, progress=False)
    c = write_cohort(
        tmp_path / "c", 2, seed=8, spacing_mm=3.0, workers=1, progress=False
    )
    for record in a["patients"]:
        file = record["labels"]
        assert _digest(tmp_path / "a" / file) == _digest(tmp_path / "b" / file)
        assert _digest(tmp_path / "a" / file) != _digest(tmp_path / "c" / file)
    assert (tmp_path / "a" / "cohort.json").read_text() == (
        tmp_path / "b" / "cohort.json"
    ).read_text()
    assert a["patients"][0]["volumes_ml"] != c["patients"][0]["volumes_ml"]


def test_cohort_files_load_as_real_label_maps(tmp_path):
    cohort = write_cohort(
        tmp_path, 1, seed=0, spacing_mm=3.0, workers=1, progress=False
    )
    record = cohort["patients"][0]
    volume = load_label_volume(tmp_path / record["labels"])  # auto-detects CADS
    assert volume.meta["label_map"] == "cads"
    on_disk = json.loads((tmp_path / "cohort.json").read_text())
    assert on_disk["seed"] == 0 and on_disk["spacing_mm"] == 3.0
    counts = volume.node_voxel_counts()
    per_voxel_ml = volume.voxel_volume * 1e6
    for name, ml in record["volumes_ml"].items():
        assert np.isclose(counts[name] * per_voxel_ml, ml, atol=1e-3)


def test_a_cohort_written_again_reuses_its_patients_and_writes_the_rest(
    tmp_path, monkeypatch, capsys
):
    """An interrupted cohort (no cohort.json; one patient's labels missing) went
    back to its first patient.  Now the patients written with the same seed,
    spacing and generator are reused, the rest written, and the files are those
    of a cohort written in one go; another seed or a changed generator writes
    anew."""
    fresh = write_cohort(
        tmp_path / "fresh", 3, seed=7, spacing_mm=3.0, workers=1, progress=False
    )
    out = tmp_path / "resumed"
    write_cohort(out, 3, seed=7, spacing_mm=3.0, workers=1, progress=False)
    (out / "cohort.json").unlink()
    (out / "patient_001" / "labels.nii.gz").unlink()
    (out / "patient_002" / "record.json").write_text("{not json")
    made = []
    real = synthetic.generate_patient
    monkeypatch.setattr(
        synthetic,
        "generate_patient",
        lambda seed, index, spacing: made.append(index) or real(seed, index, spacing),
    )
    capsys.readouterr()
    again = write_cohort(out, 3, seed=7, spacing_mm=3.0, workers=1, progress=False)
    assert made == [1, 2]
    assert "note: 1 of 3 patients were written already" in capsys.readouterr().err
    assert again == fresh
    assert (out / "cohort.json").read_text() == (
        tmp_path / "fresh" / "cohort.json"
    ).read_text()
    for name in ("patient_000", "patient_001", "patient_002"):
        for file in ("labels.nii.gz", "ground_truth.json", "record.json"):
            assert _digest(out / name / file) == _digest(
                tmp_path / "fresh" / name / file
            ), (name, file)
    # Another seed in the same folder: every patient is drawn again.
    made.clear()
    other = write_cohort(out, 3, seed=8, spacing_mm=3.0, workers=1, progress=False)
    assert made == [0, 1, 2] and other != fresh
    # And a changed generator (its key) too.
    made.clear()
    monkeypatch.setattr(synthetic, "patient_key", lambda *draw: "another generator")
    write_cohort(out, 3, seed=8, spacing_mm=3.0, workers=1, progress=False)
    assert made == [0, 1, 2]
