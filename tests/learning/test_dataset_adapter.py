"""The dataset adapters: sensing config, relation-slot pruning, model batches."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from sono_drake.data.store import DatasetSplit
from sono_drake.graph.extract import ExtractionConfig
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.learning.checkpoint import load_checkpoint
from sono_drake.learning.config import TrainConfig
from sono_drake.learning.dataset import (
    DatasetMismatchError,
    model_batch,
    relation_slots_from_manifest,
    sensing_from_manifest,
    training_statistics,
    validation_split,
)
from sono_drake.learning.random_batch import random_batch
from sono_drake.learning.train import train

PROBE = ConvexProbe().to_dict()
SCHEMA = DEFAULT_SCHEMA.to_dict()
EXTRACTION = ExtractionConfig().to_dict()


def test_a_manifest_without_sensing_or_pruning_is_refused():
    with pytest.raises(DatasetMismatchError, match="no sensing config"):
        sensing_from_manifest({"format": "sono_drake.sg_pose_dataset/2"})
    sensing = {"probe": PROBE, "schema": SCHEMA, "extraction": EXTRACTION}
    with pytest.raises(DatasetMismatchError, match="no relation_slots"):
        relation_slots_from_manifest({"sensing": sensing})


def test_format_2_manifest_gives_its_sensing_and_pruning():
    manifest = {
        "format": "sono_drake.sg_pose_dataset/2",
        "sensing": {"probe": PROBE, "schema": SCHEMA, "extraction": EXTRACTION},
        "relation_slots": {"layout_size": 105, "pruned": [0, 5, 40], "rule": "r"},
    }
    assert sensing_from_manifest(manifest)["probe"] == PROBE
    assert relation_slots_from_manifest(manifest)["pruned"] == [0, 5, 40]


@pytest.mark.parametrize(
    "entry",
    [
        {"layout_size": 104, "pruned": [0]},
        {"layout_size": 105, "pruned": [105]},
        {"layout_size": 105, "pruned": [3, 3]},
        {"layout_size": 105, "pruned": []},
    ],
)
def test_pruning_that_does_not_fit_the_schema_is_refused(entry):
    sensing = {"probe": PROBE, "schema": SCHEMA, "extraction": EXTRACTION}
    with pytest.raises(DatasetMismatchError):
        relation_slots_from_manifest({"sensing": sensing, "relation_slots": entry})


def test_model_batch_cuts_every_relation_array_to_the_slots():
    batch = random_batch(batch=2)
    slots = [4, 0, 77]
    out = model_batch(batch, slots)
    for prefix in ("history", "goal", "future"):
        assert torch.equal(
            out[f"{prefix}_relations"], batch[f"{prefix}_relations"][..., slots]
        )
    assert torch.equal(out["history_presence"], batch["history_presence"])


def test_validation_split_is_patient_disjoint(tiny_dataset):
    split = DatasetSplit(tiny_dataset, "train")
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    patients = manifest["splits"]["train"]["patients"]
    train_index, val_index, held_out = validation_split(split, patients, 1, seed=0)
    patient_of = np.asarray(split.trajectories)[np.asarray(split.samples)[:, 0], 2]
    assert len(held_out) == 1
    assert set(patient_of[val_index]) == {patients.index(held_out[0])}
    assert patients.index(held_out[0]) not in set(patient_of[train_index])
    assert len(train_index) + len(val_index) == len(split)
    with pytest.raises(DatasetMismatchError):
        validation_split(split, patients, len(patients), seed=0)


def test_history_translation_statistics_are_relative_to_the_current_pose(
    tiny_dataset,
):
    split = DatasetSplit(tiny_dataset, "train")
    normalization = json.loads((tiny_dataset / "normalization.json").read_text())
    slots = list(range(105))
    stats = training_statistics(split, normalization, DEFAULT_SCHEMA, slots, 10, 10)
    # Independently: one trajectory's X_t^-1 X_{t-1} translations have the size of
    # a step (mm), far below absolute positions (~100 mm).
    poses = np.asarray(split.poses)
    offset, length = np.asarray(split.trajectories)[0, :2]
    X = poses[offset : offset + length]
    steps = np.linalg.norm((np.linalg.inv(X[1:]) @ X[:-1])[:, :3, 3], axis=1) * 1e3
    assert np.all(np.abs(stats["history_translation_mm"]["mean"]) < 60)
    assert np.median(steps) < 10
    assert stats["action"]["mean"] == normalization["action"]["mean"]


def test_a_dataset_with_pruned_slots_trains_a_model_on_those_slots(
    tiny_dataset, tmp_path
):
    dataset = tmp_path / "pruned"
    shutil.copytree(tiny_dataset, dataset)
    manifest = json.loads((dataset / "manifest.json").read_text())
    pruned = list(range(0, 105, 3))
    manifest["relation_slots"] = {"layout_size": 105, "pruned": pruned, "rule": "test"}
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    config = TrainConfig(epochs=1, batch_size=16, max_train_samples=32, seed=1)
    train(
        dataset,
        tmp_path / "model",
        preset="tiny",
        config=config,
        device="cpu",
        precision="fp32",
        threads=1,
        progress=False,
    )
    model, info = load_checkpoint(tmp_path / "model")
    assert info["relation_slots"]["pruned"] == pruned
    assert model.relation_head.out_features == len(pruned)
    # The checkpoint's pruning applies to any batch in the full layout.
    full = random_batch(batch=2)
    with torch.no_grad():
        out = model(model_batch(full, model.relation_slots))
    assert out["relation_logits"].shape == (2, 10, len(pruned))
