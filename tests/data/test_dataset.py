"""The SG-pose dataset: files, samples, split, normalisation, errors, resuming."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sono_drake.cli import main
from sono_drake.data.build import DatasetError, PatientTask, build_dataset, part_key
from sono_drake.data.samples import decode_actions
from sono_drake.data.store import DatasetSplit, read_manifest
from sono_drake.data.torch_dataset import SGPoseDataset
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.distance import batch_goal_distance

from .conftest import SMALL_CONFIG


def test_summary_counts_match_the_arrays(small_dataset):
    out, summary, _ = small_dataset
    manifest = read_manifest(out)
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["trajectories"] == summary["trajectories"] > 0
    waypoints = trajectories = samples = 0
    for split in ("train", "test"):
        data = DatasetSplit(out, split)
        waypoints += len(data.poses)
        trajectories += len(data.trajectories)
        samples += len(data.samples)
        assert summary["samples"][split] == len(data.samples)
        # One sample per waypoint that has a successor: W - T.
        assert len(data.samples) == len(data.poses) - len(data.trajectories)
        assert manifest["splits"][split]["waypoints"] == len(data.poses)
    assert waypoints == summary["waypoints"]
    assert trajectories == summary["trajectories"]
    for key in (
        "patients",
        "target_views",
        "trajectories",
        "waypoints",
        "samples",
        "rejected",
        "seconds",
        "failed_patients",
        "peak_rss_mb",
        "relation_slots",
    ):
        assert key in on_disk
    # Waypoint statistics, independently from the trajectory table.
    lengths = np.concatenate(
        [np.asarray(DatasetSplit(out, s).trajectories)[:, 1] for s in ("train", "test")]
    )
    stats = on_disk["waypoints_per_trajectory"]
    assert stats["mean"] == pytest.approx(lengths.mean(), abs=0.01)
    assert stats["median"] == np.median(lengths) and stats["max"] == lengths.max()
    assert 0 < on_disk["step_mm"]["mean"] <= on_disk["step_mm"]["p95"] <= 5.0 + 1e-9
    assert 0 < on_disk["step_deg"]["mean"] <= on_disk["step_deg"]["p95"]
    assert all(p["peak_rss_mb"] > 0 for p in on_disk["per_patient"])
    assert set(on_disk["rejected"]) == {
        "contact",
        "feasibility",
        "continuity",
        "terminal",
    }
    assert (
        out / "pictures" / f"{on_disk['split']['train'][0]}_trajectories.png"
    ).exists()


def test_actions_compose_back_to_the_poses(small_dataset):
    out, _, _ = small_dataset
    dataset = SGPoseDataset(out, "train")
    batch = dataset.split
    from sono_drake.data.samples import assemble_samples

    arrays = assemble_samples(batch, np.arange(len(batch)), 10, 10, graphs=False)
    trajectory, t = arrays["trajectory"], arrays["t"]
    offsets = np.asarray(batch.trajectories)[trajectory, 0]
    X_next = np.asarray(batch.poses)[offsets + t + 1]
    composed = arrays["current_pose"] @ decode_actions(arrays["action"])
    assert np.max(np.abs(composed - X_next)) < 1e-9


def test_samples_have_the_documented_shapes(small_dataset):
    out, _, _ = small_dataset
    dataset = SGPoseDataset(out, "train")
    item = dataset[0]
    N, P, R = 7, 21, item["history_relations"].shape[-1]
    H, K, M = 10, 10, 3
    assert item["history_presence"].shape == (H, N)
    assert item["history_attributes"].shape == (H, N, 8)
    assert item["history_pair_features"].shape == (H, P, 4)
    assert item["history_poses"].shape == (H, 4, 4)
    assert item["action"].shape == (6,)
    assert item["goal_presence"].shape == (M, N)
    assert item["goal_relations"].shape == (M, R)
    assert item["future_attributes"].shape == (K, N, 8)
    assert item["future_delta"].shape == (K, 4, 4)
    # Sample 0 is step 0 of trajectory 0: only the current state is real history.
    assert item["history_mask"].tolist() == [False] * 9 + [True]
    assert bool(item["future_mask"].all())


def test_trajectory_end_pads_futures_with_a_mask(small_dataset):
    out, _, _ = small_dataset
    split = DatasetSplit(out, "train")
    from sono_drake.data.samples import assemble_samples

    length = int(split.trajectories[0, 1])
    last = length - 2  # the last sample of trajectory 0
    arrays = assemble_samples(split, np.array([last]), 10, 10)
    assert arrays["future_mask"][0].tolist() == [True] + [False] * 9
    final = np.asarray(split.poses)[int(split.trajectories[0, 0]) + length - 1]
    assert np.allclose(arrays["future_poses"][0], final)


def test_final_graph_matches_the_goal_and_views_show_their_organ(small_dataset):
    out, summary, _ = small_dataset
    tau = summary["tau"]["tau"]
    schema_nodes = read_manifest(out)["sensing"]["schema"]["node_names"]
    for split in ("train", "test"):
        data = DatasetSplit(out, split)
        for row in np.asarray(data.trajectories):
            offset, length, _, organ, _, _, goal = row
            final = GraphBatch(
                *(
                    np.asarray(getattr(data, k)[offset + length - 1 : offset + length])
                    for k in ("presence", "attributes", "pair_features", "relations")
                )
            )
            mask = np.asarray(data.goal_mask[goal])
            goals = GraphBatch(
                *(
                    np.asarray(getattr(data, f"goal_{k}")[goal])[mask]
                    for k in ("presence", "attributes", "pair_features", "relations")
                )
            )
            assert batch_goal_distance(final, goals)[0] <= tau
            node = schema_nodes.index(SMALL_CONFIG.targets[organ])
            assert np.all(goals.presence[:, node] == 1)


def test_split_is_patient_disjoint_and_normalization_uses_train_only(small_dataset):
    out, summary, _ = small_dataset
    manifest = read_manifest(out)
    train = set(manifest["splits"]["train"]["patients"])
    test = set(manifest["splits"]["test"]["patients"])
    assert train and test and not train & test
    assert len(train | test) == summary["patients"] == 3
    stats = json.loads((out / "normalization.json").read_text())
    assert stats["split"] == "train"
    # Independently: action statistics straight from the training poses.
    data = DatasetSplit(out, "train")
    poses = np.asarray(data.poses)
    actions = []
    for offset, length, *_ in np.asarray(data.trajectories):
        X = poses[offset : offset + length]
        A = np.linalg.inv(X[:-1]) @ X[1:]
        actions.append(A[:, :3, 3] * 1e3)
    actions = np.concatenate(actions)
    assert np.allclose(stats["action"]["mean"][:3], actions.mean(0), atol=1e-6)
    assert np.allclose(stats["action"]["std"][:3], actions.std(0), atol=1e-6)
    positions = poses[:, :3, 3] * 1e3
    assert np.allclose(stats["position_mm"]["mean"], positions.mean(0), atol=1e-6)
    test_positions = np.asarray(DatasetSplit(out, "test").poses)[:, :3, 3] * 1e3
    both = np.concatenate([positions, test_positions])
    assert not np.allclose(stats["position_mm"]["mean"], both.mean(0), atol=1e-3)


def test_same_seed_gives_identical_arrays(small_cohort, small_dataset, tmp_path):
    out, _, cache = small_dataset
    again = tmp_path / "again"
    build_dataset(
        small_cohort,
        again,
        SMALL_CONFIG,
        workers=2,
        cache_dir=str(cache),
        progress=False,
    )
    for split in ("train", "test"):
        for path in sorted((out / split).glob("*.npy")):
            assert path.read_bytes() == (again / split / path.name).read_bytes(), path
    for path in sorted((out / "parts").glob("*.npz")):
        assert path.read_bytes() == (again / "parts" / path.name).read_bytes(), path
    for name in ("manifest.json", "normalization.json"):
        assert (out / name).read_text() == (again / name).read_text()


def test_test_patients_can_be_named(small_cohort, small_dataset, tmp_path):
    from dataclasses import replace

    from sono_drake.data.build import DatasetConfig, split_patients

    ids = ["p0", "p1", "p2", "p3"]
    assert split_patients(ids, 1, 0, ("p3", "p1")) == (["p0", "p2"], ["p1", "p3"])
    # A patient that yields nothing moves the seeded choice on by one: the test
    # set keeps every other patient it had.
    cohort = [f"p{i}" for i in range(10)]
    _, full = split_patients(cohort, 3, 5)
    assert split_patients(cohort, 3, 5, cohort=cohort)[1] == full
    for failed in cohort:
        left = [p for p in cohort if p != failed]
        train, test = split_patients(left, 3, 5, cohort=cohort)
        assert len(test) == 3 and failed not in test + train
        assert len(set(full) - set(test)) == (failed in full)
    with pytest.raises(DatasetError, match="p9"):
        split_patients(ids, 1, 0, ("p9",))
    with pytest.raises(ValueError, match="repeat"):
        DatasetConfig(test_patient_ids=("p1", "p1"))
    # --targets gallbladder gallbladder doubled every gallbladder sample.
    with pytest.raises(ValueError, match="target organs repeat: gallbladder"):
        DatasetConfig(targets=("gallbladder", "pancreas", "gallbladder"))
    named = replace(SMALL_CONFIG, test_patient_ids=("p1", "p2"))
    assert named.test_patients == 2
    assert named.settings_hash() == SMALL_CONFIG.settings_hash()  # parts reused
    # A name the cohort lacks fails before anything is built.
    with pytest.raises(DatasetError, match="nobody"):
        build_dataset(
            small_cohort,
            tmp_path / "none",
            replace(SMALL_CONFIG, test_patient_ids=("nobody",)),
            workers=1,
            progress=False,
        )
    assert not (tmp_path / "none" / "parts").exists()
    # The seed's split held out one patient; hold out another one by name (the
    # rebuild reuses the part files).
    out, _, cache = small_dataset
    manifest = read_manifest(out)
    seeded = manifest["splits"]["test"]["patients"]
    other = manifest["splits"]["train"]["patients"][0]
    copy = tmp_path / "named"
    shutil.copytree(out, copy)
    build_dataset(
        small_cohort,
        copy,
        replace(SMALL_CONFIG, test_patient_ids=(other,)),
        workers=1,
        cache_dir=str(cache),
        progress=False,
    )
    splits = read_manifest(copy)["splits"]
    assert splits["test"]["patients"] == [other]
    assert seeded[0] in splits["train"]["patients"]


def test_interrupted_build_can_be_rerun(small_cohort, small_dataset, tmp_path):
    out, _, cache = small_dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # An interruption: no markers, one part missing, one half-written.
    (copy / "manifest.json").unlink()
    (copy / "summary.json").unlink()
    parts = sorted((copy / "parts").glob("*.npz"))
    parts[0].unlink()
    parts[1].write_bytes(parts[1].read_bytes()[:100])
    build_dataset(
        small_cohort,
        copy,
        SMALL_CONFIG,
        workers=1,
        cache_dir=str(cache),
        progress=False,
    )
    assert (copy / "summary.json").exists()
    for name in ("poses", "samples"):
        assert np.array_equal(
            np.load(out / "train" / f"{name}.npy"),
            np.load(copy / "train" / f"{name}.npy"),
        )


def test_a_label_map_files_location_does_not_change_the_part_key(tmp_path):
    # On Ray a patient's label-map YAML is read from a worker's scratch copy; a map
    # without a name of its own must key the part by its content alone.
    from importlib import resources

    text = (
        resources.files("sono_drake.anatomy")
        .joinpath("label_maps", "cads.yaml")
        .read_text()
    )
    unnamed = "\n".join(
        line for line in text.splitlines() if not line.startswith("name:")
    )
    labels = tmp_path / "labels.nii.gz"
    labels.write_bytes(b"the same label volume")
    keys = []
    for folder in ("driver", "worker_scratch"):
        label_map = tmp_path / folder / "map.yaml"
        label_map.parent.mkdir()
        label_map.write_text(unnamed)
        task = PatientTask(
            "p", 0, str(labels), str(label_map), str(tmp_path / "out"), SMALL_CONFIG
        )
        keys.append(part_key(task))
    assert keys[0] == keys[1]
    # The patient's place in the cohort seeds its random stream: another place,
    # another part (a patient added before it must not leave its part reused).
    task = PatientTask(
        "p", 1, str(labels), str(label_map), str(tmp_path / "out"), SMALL_CONFIG
    )
    assert part_key(task) != keys[0]


def test_a_mask_folder_s_part_follows_the_folder_rules(tmp_path, monkeypatch):
    """A mask folder's ct.nii.gz came to give its body (the hull did before), with
    the folder's bytes unchanged: its part built by the earlier rules was reused.
    The rules are in a mask folder's key, and only there."""
    from sono_drake.data import build

    folder = tmp_path / "case_a"
    folder.mkdir()
    (folder / "liver.nii.gz").write_bytes(b"a mask")
    labels = tmp_path / "labels.nii.gz"
    labels.write_bytes(b"a label volume")
    tasks = [
        PatientTask("p", 0, str(path), "cads", str(tmp_path / "out"), SMALL_CONFIG)
        for path in (folder, labels)
    ]
    before = [part_key(task) for task in tasks]
    monkeypatch.setattr(build, "MASK_FOLDER_RULES", "later rules")
    after = [part_key(task) for task in tasks]
    assert after[0] != before[0] and after[1] == before[1]


def test_missing_cohort_gives_a_clear_error(tmp_path, capsys):
    code = main(
        ["dataset", "--cohort", str(tmp_path / "nope"), "--out", str(tmp_path / "out")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "cohort directory not found" in err
    a_file = tmp_path / "labels.nii.gz"
    a_file.write_bytes(b"x")
    code = main(["dataset", "--cohort", str(a_file), "--out", str(tmp_path / "out")])
    assert code == 2 and "is a file, not a folder" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no cohort.json and no label maps"):
        build_dataset(empty, tmp_path / "out2")


@pytest.mark.parametrize(
    ("damage", "reason"), [("corrupt", "cannot read NIfTI"), ("gone", "not found")]
)
def test_a_corrupt_patient_is_skipped_and_reported(
    small_cohort, tmp_path, capsys, damage, reason
):
    """A label map listed in cohort.json that cannot be read, or that is gone, is
    that patient's failure: the build goes on without it."""
    broken = tmp_path / "broken"
    shutil.copytree(small_cohort, broken)
    victim = sorted(broken.glob("patient_*/labels.nii.gz"))[1]
    if damage == "corrupt":
        victim.write_bytes(b"not a nifti at all")
    else:
        victim.unlink()
    out = tmp_path / "out"
    args = ["--workers", "1", "--test-patients", "1", "--no-pictures"]
    code = main(["dataset", "--cohort", str(broken), "--out", str(out), *args])
    printed = capsys.readouterr().out
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [f["patient"] for f in summary["failed_patients"]] == ["patient_001"]
    assert reason in summary["failed_patients"][0]["reason"]
    assert "warning: patient_001 skipped" in printed
    assert summary["patients"] == 3 and summary["patients_with_data"] == 2
    assert "patient_001" not in summary["split"]["train"] + summary["split"]["test"]


def test_a_cohort_where_no_patient_yields_data_fails_in_one_line(
    small_cohort, tmp_path, capsys
):
    broken = tmp_path / "broken"
    shutil.copytree(small_cohort, broken)
    for victim in broken.glob("patient_*/labels.nii.gz"):
        victim.write_bytes(b"junk")
    out = tmp_path / "out"
    code = main(
        [
            "dataset",
            "--cohort",
            str(broken),
            "--out",
            str(out),
            "--workers",
            "1",
            "--test-patients",
            "1",
            "--no-pictures",
        ]
    )
    # The progress bar also writes to stderr: the error itself is one line.
    err = [
        line
        for line in capsys.readouterr().err.strip().splitlines()
        if not line.startswith("dataset:")
    ]
    assert code == 2 and len(err) == 1 and "no patient yields data" in err[0]
    assert not (out / "manifest.json").exists()
    assert not (out / "summary.json").exists()
    bad_json = tmp_path / "bad_json"
    bad_json.mkdir()
    (bad_json / "cohort.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="not a valid cohort.json"):
        build_dataset(bad_json, tmp_path / "out3")


def test_dataset_command_writes_a_complete_dataset(small_cohort, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(
        [
            "dataset",
            "--cohort",
            str(small_cohort),
            "--out",
            str(out),
            "--workers",
            "1",
            "--test-patients",
            "1",
            "--starts-per-patient",
            "2",
            "--no-pictures",
            "--cache-dir",
            str(tmp_path / "cache"),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert f"{summary['trajectories']} trajectories" in printed
    # 3 patients x 2 targets x 3 views x 2 starts, minus the QC rejections.
    assert summary["target_views"] == 3 * 2 * 3
    assert summary["start_poses"] == 3 * 2
    planned = 3 * 2 * 3 * 2
    assert summary["trajectories"] == planned - sum(summary["rejected"].values())
    assert read_manifest(out)["splits"]["test"]["patients"] == summary["split"]["test"]
    assert not (out / "pictures").exists()


def test_trajectory_statistics_of_hand_built_paths():
    from sono_drake.data.build import trajectory_statistics

    def line(n, step_mm, turn_deg=0.0):
        X = np.tile(np.eye(4), (n, 1, 1))
        X[:, 0, 3] = np.arange(n) * step_mm * 1e-3
        angle = np.deg2rad(turn_deg) * np.arange(n)
        X[:, 0, 0], X[:, 0, 1] = np.cos(angle), -np.sin(angle)
        X[:, 1, 0], X[:, 1, 1] = np.sin(angle), np.cos(angle)
        return X

    # Three paths: 12 waypoints of 4 mm, 21 of 2 mm turning 1 deg, 5 of 5 mm.
    paths = [line(12, 4.0), line(21, 2.0, 1.0), line(5, 5.0)]
    poses = np.concatenate(paths)
    lengths = [len(p) for p in paths]
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    table = np.array([[o, n, 0, 0, 0] for o, n in zip(offsets, lengths, strict=True)])
    stats = trajectory_statistics(
        {"p": {"poses": poses, "trajectories": table}}, SMALL_CONFIG
    )
    assert stats["waypoints_per_trajectory"] == {
        "mean": round(38 / 3, 2),
        "median": 12.0,
        "max": 21,
    }
    steps_mm = [4.0] * 11 + [2.0] * 20 + [5.0] * 4
    assert stats["step_mm"]["mean"] == pytest.approx(np.mean(steps_mm), abs=1e-3)
    steps_deg = [0.0] * 11 + [1.0] * 20 + [0.0] * 4
    assert stats["step_deg"]["mean"] == pytest.approx(np.mean(steps_deg), abs=1e-3)
    # K = 10 travel: the 12-point path has 2 full windows of 40 mm, the 21-point
    # path 11 windows of 20 mm, the 5-point path none.
    expected = (2 * 40.0 + 11 * 20.0) / 13
    assert stats["future_travel_mm"]["mean"] == pytest.approx(expected, abs=0.01)


def test_a_damaged_split_is_a_one_line_format_error(small_dataset, tmp_path):
    """A split whose arrays do not match the manifest (a file deleted, cut short
    or replaced) is refused when opened, naming the file."""
    from sono_drake.data.store import DatasetFormatError

    out = small_dataset[0]
    manifest = read_manifest(out)
    files = manifest["splits"]["test"]["files"]

    def damaged(name: str) -> Path:
        root = tmp_path / name
        root.mkdir()
        shutil.copy(out / "manifest.json", root / "manifest.json")
        shutil.copytree(out / "test", root / "test")
        return root

    root = damaged("missing")
    (root / "test" / "goal_mask.npy").unlink()
    with pytest.raises(DatasetFormatError, match=r"missing goal_mask\.npy"):
        DatasetSplit(root, "test")
    root = damaged("truncated")
    poses = root / "test" / "poses.npy"
    poses.write_bytes(poses.read_bytes()[: poses.stat().st_size // 2])
    with pytest.raises(DatasetFormatError, match=r"poses\.npy: not a readable"):
        DatasetSplit(root, "test")
    root = damaged("empty")  # cut to nothing (a full disk): numpy reads no header
    (root / "test" / "poses.npy").write_bytes(b"")
    with pytest.raises(DatasetFormatError, match=r"poses\.npy: not a readable"):
        DatasetSplit(root, "test")
    root = damaged("replaced")
    shape = files["q"]["shape"]
    np.save(root / "test" / "q.npy", np.zeros((shape[0] + 1, shape[1]), np.float32))
    with pytest.raises(DatasetFormatError, match=r"q\.npy: float32 .* manifest says"):
        DatasetSplit(root, "test")
    assert (
        len(DatasetSplit(damaged("intact"), "test"))
        == manifest["splits"]["test"]["samples"]
    )


def test_a_patient_failing_every_terminal_check_fails_alone(
    small_cohort, small_dataset, tmp_path, monkeypatch
):
    """It used to end the whole build (one error line), the other patients' data
    discarded."""
    import shutil

    import numpy as np

    from sono_drake.data import build
    from tests.data.conftest import SMALL_CONFIG

    out, summary, cache = small_dataset
    shutil.copytree(out / "parts", tmp_path / "parts")  # reused: same inputs
    victim = summary["split"]["train"][0]
    victim_frame = np.load(out / "parts" / f"{victim}.npz")["X_CB"]
    original = build._terminal_keep

    def reject_victim(part, tau, config, schema):
        keep = original(part, tau, config, schema)
        return (
            np.zeros_like(keep) if np.array_equal(part["X_CB"], victim_frame) else keep
        )

    monkeypatch.setattr(build, "_terminal_keep", reject_victim)
    again = build.build_dataset(
        small_cohort,
        tmp_path,
        SMALL_CONFIG,
        workers=1,
        cache_dir=str(cache),
        progress=False,
    )
    assert {"patient": victim, "reason": again["failed_patients"][-1]["reason"]} in (
        again["failed_patients"]
    )
    assert "terminal check" in again["failed_patients"][-1]["reason"]
    assert victim not in again["split"]["train"] + again["split"]["test"]
    assert again["patients_with_data"] == summary["patients_with_data"] - 1
    assert again["split"]["test"] == summary["split"]["test"]
    assert again["tau"] == summary["tau"]  # calibrated before the terminal check


def test_a_patient_past_its_time_limit_fails_alone(
    small_cohort, small_dataset, tmp_path, monkeypatch
):
    """A patient whose build never ends (stuck in a native call, a label map too
    big for the machine) used to hold the whole build forever."""
    import shutil
    import time

    from sono_drake.data import build
    from tests.data.conftest import SMALL_CONFIG

    out, summary, cache = small_dataset
    shutil.copytree(out / "parts", tmp_path / "parts")  # the others are reused
    victim = summary["split"]["train"][0]
    original = build.build_patient

    def stuck_on_victim(task):
        if task.patient_id == victim:
            time.sleep(3600)
        return original(task)

    monkeypatch.setattr(build, "build_patient", stuck_on_victim)
    again = build.build_dataset(
        small_cohort,
        tmp_path,
        SMALL_CONFIG,
        workers=1,
        cache_dir=str(cache),
        progress=False,
        time_limit=10,  # the others are reused parts: a second or two each
    )
    assert again["failed_patients"] == [
        {
            "patient": victim,
            "reason": "stopped at its time limit of 10 s (--time-limit)",
        }
    ]
    assert victim not in again["split"]["train"] + again["split"]["test"]
    assert again["patients_with_data"] == summary["patients_with_data"] - 1
    assert again["split"]["test"] == summary["split"]["test"]


def test_the_manifest_records_a_label_map_file_by_its_absolute_path(
    tmp_path, monkeypatch
):
    """--label-map my.yaml was recorded as typed: the evaluations, run from
    another folder, could not find it."""
    from sono_drake.data.build import CohortEntry, source_record

    monkeypatch.chdir(tmp_path)
    record = source_record(CohortEntry("p", "c/p.nii.gz", "maps/my.yaml", "c/ct.nii"))
    assert record == {
        "labels": str(tmp_path / "c" / "p.nii.gz"),
        "label_map": str(tmp_path / "maps" / "my.yaml"),
        "ct": str(tmp_path / "c" / "ct.nii"),
        "ct_required": True,
        "body": None,
    }
    assert source_record(CohortEntry("p", "p.nii.gz", "cads"))["label_map"] == "cads"


def test_a_part_built_without_pictures_is_rebuilt_when_pictures_are_asked_for(
    tmp_path,
):
    """A part from a --no-pictures build lists no pictures, so a later build with
    pictures reused it and drew none."""
    from dataclasses import replace

    from sono_drake.data.build import picture_names, reusable_part

    labels = tmp_path / "labels.nii.gz"
    labels.write_bytes(b"a label volume")
    (tmp_path / "parts").mkdir()
    with_pictures = PatientTask(
        "p", 0, str(labels), "cads", str(tmp_path), SMALL_CONFIG
    )
    without = replace(with_pictures, config=replace(SMALL_CONFIG, pictures=False))
    assert part_key(with_pictures) == part_key(without)  # the same part

    def leave_part(pictures: list[str]) -> None:
        summary = json.dumps({"patient": "p", "pictures": pictures})
        np.savez(tmp_path / "parts" / "p.npz", key=part_key(without), summary=summary)

    leave_part([])  # as a --no-pictures build leaves it
    assert reusable_part(without)["pictures"] == []
    assert reusable_part(with_pictures) is None
    leave_part(picture_names("p"))
    assert reusable_part(with_pictures) is None  # listed, but not on disk
    (tmp_path / "pictures").mkdir()
    for name in picture_names("p"):
        (tmp_path / "pictures" / name).write_bytes(b"png")
    assert reusable_part(with_pictures)["pictures"] == picture_names("p")
