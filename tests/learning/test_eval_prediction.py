"""The prediction evaluation (paper Table I protocol) end to end on a tiny model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sono_drake.cli import main
from sono_drake.data.store import DatasetSplit, read_manifest
from sono_drake.evaluation.prediction import eligible_samples

METRICS = {
    "node_f1",
    "relation_f1_strict",
    "relation_f1_covisible",
    "bbox_miou",
    "node_f1_se",
    "relation_f1_strict_se",
    "relation_f1_covisible_se",
    "bbox_miou_se",
    "n",
}


@pytest.fixture(scope="module")
def evaluated(tiny_dataset, tmp_path_factory):
    model = tmp_path_factory.mktemp("eval_model")
    code = main(
        [
            "train",
            "--dataset",
            str(tiny_dataset),
            "--out",
            str(model),
            "--preset",
            "tiny",
            "--epochs",
            "1",
            "--max-train-samples",
            "256",
            "--threads",
            "1",
            "--no-progress",
        ]
    )
    assert code == 0
    out = tmp_path_factory.mktemp("eval_out")
    code = main(
        [
            "eval-prediction",
            "--checkpoint",
            str(model),
            "--dataset",
            str(tiny_dataset),
            "--out",
            str(out),
            "--max-samples",
            "40",
            "--threads",
            "1",
            "--no-progress",
        ]
    )
    assert code == 0
    return model, out, json.loads((out / "prediction.json").read_text())


def test_prediction_json_has_exactly_the_documented_layout(evaluated):
    _, out, result = evaluated
    assert set(result) == {"model", "copy_last"}
    for predictor in result.values():
        assert set(predictor) == {"gallbladder", "pancreas"}
        for target in predictor.values():
            assert set(target) == {"initial", "recursive"}
            assert set(target["initial"]) == {"1", "3", "5", "10"}
            assert set(target["recursive"]) == {str(n) for n in range(11, 21)}
            for phase in target.values():
                for by_reference in phase.values():
                    assert set(by_reference) == {"predicted_pose", "true_pose"}
                    for entry in by_reference.values():
                        assert set(entry) == METRICS
    for name in ("prediction.md", "prediction.png", "prediction_per_patient.json"):
        assert (out / name).stat().st_size > 0
    assert "paper (CADS)" in (out / "prediction.md").read_text()


def test_copy_last_against_the_true_graph_matches_a_hand_computation(
    tiny_dataset, evaluated
):
    _, _, result = evaluated
    manifest = read_manifest(tiny_dataset)
    test = DatasetSplit(tiny_dataset, "test")
    organ = manifest["targets"].index("pancreas")
    indices = eligible_samples(test, 10, 10, organ)
    if len(indices) > 40:
        indices = np.sort(np.random.default_rng(0).choice(indices, 40, replace=False))
    samples = np.asarray(test.samples)[indices]
    offsets = np.asarray(test.trajectories)[samples[:, 0], 0]
    now = offsets + samples[:, 1]
    presence = np.asarray(test.presence) > 0
    for n in (1, 5, 20):
        predicted, reference = presence[now], presence[now + n]
        tp = (predicted & reference).sum()
        fp = (predicted & ~reference).sum()
        fn = (~predicted & reference).sum()
        expected = 100 * 2 * tp / (2 * tp + fp + fn)
        phase = "initial" if n <= 10 else "recursive"
        entry = result["copy_last"]["pancreas"][phase][str(n)]["true_pose"]
        assert entry["node_f1"] == pytest.approx(expected, abs=1e-3)
        assert entry["n"] == len(indices)


def test_a_checkpoint_sensed_differently_is_refused_in_one_line(
    tiny_dataset, evaluated, tmp_path, capsys
):
    import shutil

    model, _, _ = evaluated
    other = tmp_path / "other"
    shutil.copytree(model, other)
    info = json.loads((other / "model.json").read_text())
    info["sensing"]["probe"]["depth_m"] = 0.12
    (other / "model.json").write_text(json.dumps(info))
    code = main(
        [
            "eval-prediction",
            "--checkpoint",
            str(other),
            "--dataset",
            str(tiny_dataset),
            "--out",
            str(tmp_path / "out"),
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "depth_m" in err[0]


def test_a_test_patient_whose_label_map_moved_is_refused_first(
    tiny_dataset, evaluated, tmp_path, capsys
):
    """The manifest records where each patient's label map lies; a test patient's
    that is gone is one line before the model predicts anything."""
    import shutil

    model, _, _ = evaluated
    moved = tmp_path / "dataset"
    shutil.copytree(tiny_dataset, moved)
    manifest = json.loads((moved / "manifest.json").read_text())
    patient = manifest["splits"]["test"]["patients"][0]
    gone = str(tmp_path / "elsewhere" / "labels.nii.gz")
    manifest["patients"][patient]["labels"] = gone
    (moved / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "out"
    out.mkdir()
    (out / "prediction.json").write_text('{"an": "earlier run"}')
    argv = ["eval-prediction", "--checkpoint", str(model), "--dataset", str(moved)]
    code = main(argv + ["--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"test patient {patient}'s labels file {gone}" in err[0]
    # The earlier run's result stays.
    assert (out / "prediction.json").read_text() == '{"an": "earlier run"}'


def test_the_report_names_every_rollout_fine_tune_oldest_first():
    from sono_drake.evaluation.prediction import finetune_summary

    first = {"chunks": 4, "steps": 3000}
    second = {"chunks": 3, "steps": 500, "after": first}
    assert finetune_summary({"rollout_finetune": second}) == (
        " + a rollout fine-tune of 4 chunks, 3000 steps"
        " + a rollout fine-tune of 3 chunks, 500 steps"
    )
    assert finetune_summary({}) == ""


def test_prediction_json_comes_last_and_no_earlier_output_survives(
    evaluated, tiny_dataset, tmp_path, monkeypatch
):
    """prediction.json, written first, made a run that failed while drawing look
    complete; an earlier run's files were left beside a new run's."""
    from sono_drake.evaluation import prediction

    model, _, _ = evaluated
    for name in prediction.PREDICTION_OUTPUTS:
        (tmp_path / name).write_text("an earlier run's")

    def broken_plot(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(prediction, "_write_plot", broken_plot)
    with pytest.raises(RuntimeError, match="no display"):
        prediction.evaluate_prediction(
            model, tiny_dataset, tmp_path, threads=1, max_samples=8, progress=False
        )
    assert not (tmp_path / "prediction.json").exists()
    assert not (tmp_path / "prediction.png").exists()
    assert (tmp_path / "prediction.md").read_text() != "an earlier run's"


def test_a_parameter_count_not_recorded_reads_as_unknown():
    from sono_drake.evaluation.prediction import _count

    assert _count(1234567) == "1,234,567" and _count(None) == "?"


def test_batches_run_patient_by_patient_each_scene_loaded_once(
    evaluated, tiny_dataset, tmp_path, monkeypatch
):
    """Every test patient's scene was kept to the end, so memory grew with the
    test split; now at most SCENES_KEPT are held and each is loaded once, and the
    batching changes no figure."""
    from sono_drake.evaluation import prediction
    from sono_drake.planning.kinematic_env import PatientScene

    model, _, whole = evaluated
    loads = []
    load = PatientScene.from_record.__func__

    def counted(cls, record, *args, **kwargs):
        loads.append(record["labels"])
        return load(cls, record, *args, **kwargs)

    monkeypatch.setattr(PatientScene, "from_record", classmethod(counted))
    result = prediction.evaluate_prediction(
        model,
        tiny_dataset,
        tmp_path,
        threads=1,
        batch_size=7,
        max_samples=40,
        progress=False,
    )
    assert loads and len(loads) == len(set(loads))
    # copy-last is exact whatever the batches (the model's rounding may not be).
    assert result["copy_last"] == whole["copy_last"]
    per_patient = json.loads((tmp_path / "prediction_per_patient.json").read_text())
    assert len(per_patient["copy_last"]["pancreas"]["1"]["true_pose"]) == len(
        set(loads)
    )


def test_a_batch_over_more_patients_than_the_cache_loads_each_once(monkeypatch):
    """Sensing went predictor by predictor, each over the batch's patients: a
    batch over three patients with room for two loaded every one twice."""
    from types import SimpleNamespace

    from sono_drake.evaluation.prediction import _SceneCache, _sense_at
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.planning.kinematic_env import PatientScene

    N, A = DEFAULT_SCHEMA.num_nodes, DEFAULT_SCHEMA.num_attributes
    R = DEFAULT_SCHEMA.num_relations
    loads = []

    def fake_scene(cls, record, *args, **kwargs):
        loads.append(record)
        mark = float(record)

        def sense(X):
            n = len(X)
            return SimpleNamespace(
                presence=np.full((n, N), mark),
                attributes=np.full((n, N, A), mark) + X[:, :1, 3:4],
                relations=np.full((n, R), mark),
            )

        return SimpleNamespace(project=lambda X: X, sense=sense)

    monkeypatch.setattr(PatientScene, "from_record", classmethod(fake_scene))
    patient = np.array([0, 0, 1, 2, 2])
    S = 3
    poses = [np.tile(np.eye(4), (5, S, 1, 1)) for _ in range(2)]
    poses[1][..., 0, 3] = 7.0  # the second predictor's poses differ
    outs = _sense_at(
        poses,
        patient,
        np.tile(np.eye(4), (3, 1, 1)),
        _SceneCache(2),
        ["a", "b", "c"],
        {"a": 0, "b": 1, "c": 2},
        SimpleNamespace(schema=DEFAULT_SCHEMA),
        0.5,
        None,
    )
    assert loads == [0, 1, 2]
    for out, offset in zip(outs, (0.0, 7.0), strict=True):
        assert out["presence"].shape == (5, S, N)
        assert (out["presence"][:, 0, 0] == (patient > 0)).all()
        assert np.allclose(out["attributes"][:, 0, 0, 0], patient + offset)


def test_the_scene_cache_holds_the_latest_used_up_to_its_capacity():
    from sono_drake.evaluation.prediction import _SceneCache

    cache = _SceneCache(2)
    cache[0], cache[1] = "a", "b"
    assert cache[0] == "a"  # 0 is now the latest used
    cache[2] = "c"
    assert 1 not in cache and 0 in cache and 2 in cache and len(cache) == 2
    cache[2] = "c2"
    assert len(cache) == 2 and cache[2] == "c2"


def test_a_target_without_eligible_samples_is_left_out_not_the_evaluation(
    evaluated, tiny_dataset, tmp_path, monkeypatch, capsys
):
    """Test patients whose pancreas trajectories are all shorter than H + 2K
    waypoints failed the whole evaluation, the gallbladder's tables with it."""
    from sono_drake.evaluation import prediction

    model, _, whole = evaluated
    pancreas = read_manifest(tiny_dataset)["targets"].index("pancreas")
    eligible = prediction.eligible_samples

    def no_pancreas(split, history, future, organ):
        found = eligible(split, history, future, organ)
        return found[:0] if organ == pancreas else found

    monkeypatch.setattr(prediction, "eligible_samples", no_pancreas)
    result = prediction.evaluate_prediction(
        model, tiny_dataset, tmp_path, threads=1, max_samples=40, progress=False
    )
    assert set(result["copy_last"]) == {"gallbladder"}
    assert result["copy_last"]["gallbladder"] == whole["copy_last"]["gallbladder"]
    assert "no pancreas test sample has a full history" in capsys.readouterr().err
    assert (
        "Left out: no pancreas test sample" in (tmp_path / "prediction.md").read_text()
    )
    # No target with samples: refused, and the earlier run's files stay whole.
    monkeypatch.setattr(prediction, "eligible_samples", lambda *a: np.zeros(0, int))
    before = (tmp_path / "prediction.json").read_bytes()
    with pytest.raises(prediction.PredictionEvalError, match="no gallbladder test"):
        prediction.evaluate_prediction(
            model, tiny_dataset, tmp_path, threads=1, progress=False
        )
    assert (tmp_path / "prediction.json").read_bytes() == before


def test_a_scene_that_fails_to_load_names_its_patient(monkeypatch):
    """A label map that became unreadable after the pre-check ended the evaluation
    with the loader's bare error, no patient named."""
    from types import SimpleNamespace

    from sono_drake.anatomy.nifti import AnatomyInputError
    from sono_drake.evaluation.prediction import (
        PredictionEvalError,
        _SceneCache,
        _sense_at,
    )
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.planning.kinematic_env import PatientScene

    def unreadable(cls, record, *args, **kwargs):
        raise AnatomyInputError("labels.nii.gz: not a gzip file")

    monkeypatch.setattr(PatientScene, "from_record", classmethod(unreadable))
    with pytest.raises(PredictionEvalError, match="test patient b: labels.nii.gz"):
        _sense_at(
            [np.tile(np.eye(4), (1, 2, 1, 1))],
            np.array([1]),
            np.tile(np.eye(4), (2, 1, 1)),
            _SceneCache(2),
            ["a", "b"],
            {"a": {}, "b": {}},
            SimpleNamespace(schema=DEFAULT_SCHEMA),
            0.5,
            None,
        )


def test_the_report_s_steps_and_paper_rows_follow_the_dataset_s_chunk():
    """With K = 5 the report listed n = 10 twice (once as a second-chunk step)
    beside the paper's n = 10, a step of its first chunk of ten, and the paper's
    n = 15 with no row of ours."""
    from sono_drake.evaluation.prediction import PAPER_TABLE_I, paper_rows, table_steps

    assert table_steps(10) == [1, 3, 5, 10, 11, 13, 15, 20]
    assert table_steps(5) == [1, 3, 5, 6, 8, 10]
    assert table_steps(2) == [1, 3]
    assert paper_rows("gallbladder", 10) == PAPER_TABLE_I["gallbladder"]
    assert set(paper_rows("gallbladder", 10)) == set(table_steps(10))
    assert paper_rows("gallbladder", 5) == {} and paper_rows("liver", 10) == {}
