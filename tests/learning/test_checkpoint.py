"""Checkpoints: bit-exact round trip, safetensors only, one-line refusals."""

from __future__ import annotations

import json

import pytest
import torch

from sono_drake.graph.extract import ExtractionConfig
from sono_drake.graph.schema import DEFAULT_SCHEMA, GraphSchema
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.learning.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    check_compatible,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
)

from .test_world_model import SLOTS, batch_for, make_model

SENSING = {
    "probe": ConvexProbe().to_dict(),
    "schema": DEFAULT_SCHEMA.to_dict(),
    "extraction": ExtractionConfig().to_dict(),
}
NORMALIZATION = {
    "future_translation_mm": {"mean": [0.1, -8.0, 0.0], "std": [6.0, 6.0, 2.0]},
    "attributes": {"mean": [1.0] + [0.3] * 7, "std": [0.8] + [0.2] * 7},
}


def save(tmp_path, model=None, dataset_format="sono_drake.sg_pose_dataset/2"):
    model = model or make_model("small", normalization=NORMALIZATION)
    save_checkpoint(
        tmp_path,
        model,
        SENSING,
        {"layout_size": 105, "pruned": SLOTS, "rule": "every other slot (test)"},
        NORMALIZATION,
        {"dataset": {"format": dataset_format}, "seed": 0, "epochs": 0},
    )
    return model


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_save_load_round_trip_is_bit_exact(tmp_path, preset):
    model = make_model(preset, normalization=NORMALIZATION)
    save(tmp_path, model)
    loaded, info = load_checkpoint(tmp_path)
    original, again = model.state_dict(), loaded.state_dict()
    assert original.keys() == again.keys()
    for key in original:
        assert torch.equal(original[key], again[key]), key
    batch = batch_for(batch=2)
    with torch.no_grad():
        a, b = model(batch), loaded(batch)
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    assert info["relation_slots"]["pruned"] == SLOTS
    assert loaded.future_translation_mm_std.tolist() == [6.0, 6.0, 2.0]


def test_weights_are_safetensors_and_model_json_is_plain_json(tmp_path):
    save(tmp_path)
    header_length = int.from_bytes(
        (tmp_path / "model.safetensors").read_bytes()[:8], "little"
    )
    header = json.loads(
        (tmp_path / "model.safetensors").read_bytes()[8 : 8 + header_length]
    )
    assert "queries" in header
    info = json.loads((tmp_path / "model.json").read_text())
    assert info["model_config"]["d_model"] == 128
    assert set(info["sensing"]) == {"probe", "schema", "extraction"}


def test_matching_sensing_passes(tmp_path):
    save(tmp_path)
    check_compatible(
        read_checkpoint_info(tmp_path), SENSING, "sono_drake.sg_pose_dataset/2"
    )


@pytest.mark.parametrize(
    "key, change",
    [
        ("probe", {**SENSING["probe"], "radius_m": 0.05}),
        (
            "schema",
            GraphSchema(
                node_names=DEFAULT_SCHEMA.node_names[:-1] + ("colon",)
            ).to_dict(),
        ),
        ("extraction", {**SENSING["extraction"], "presence_min_pixels": 80}),
    ],
)
def test_mismatched_sensing_is_refused_with_one_line(tmp_path, key, change):
    save(tmp_path)
    with pytest.raises(CheckpointMismatchError) as error:
        check_compatible(read_checkpoint_info(tmp_path), {**SENSING, key: change})
    message = str(error.value)
    assert "\n" not in message and key in message


def test_mismatched_dataset_format_is_refused(tmp_path):
    save(tmp_path, dataset_format="sono_drake.sg_pose_dataset/2")
    with pytest.raises(CheckpointMismatchError, match="format"):
        check_compatible(
            read_checkpoint_info(tmp_path), SENSING, "sono_drake.sg_pose_dataset/1"
        )


def test_unknown_checkpoint_format_is_refused(tmp_path):
    save(tmp_path)
    info = json.loads((tmp_path / "model.json").read_text())
    info["format"] = "someone_else/9"
    (tmp_path / "model.json").write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path)


def test_corrupt_weights_are_refused(tmp_path):
    save(tmp_path)
    path = tmp_path / "model.safetensors"
    path.write_bytes(path.read_bytes()[:-16])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path)


def test_missing_folder_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint(tmp_path / "nothing")
