"""learning.finetune: each later chunk is built as the planner builds it, and a
fine-tune on a tiny dataset is a complete, deterministic checkpoint."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sono_drake.cli import main
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.learning.checkpoint import load_checkpoint
from sono_drake.learning.config import model_config_for
from sono_drake.learning.dataset import model_batch
from sono_drake.learning.finetune import (
    FinetuneConfig,
    FinetuneError,
    finetune_rollout,
    next_chunk,
    noisy_history,
    rollout_losses,
    split_chunks,
)
from sono_drake.learning.random_batch import random_batch
from sono_drake.learning.rollout import action_between, decode_graphs
from sono_drake.learning.train import TrainingError, train
from sono_drake.learning.world_model import WorldModel

from .test_train import tiny_config

SLOTS = list(range(0, DEFAULT_SCHEMA.num_relations, 2))
H = K = 10


def _model():
    torch.manual_seed(0)
    config = model_config_for("small", DEFAULT_SCHEMA, len(SLOTS), H, K, 3)
    return WorldModel(config, DEFAULT_SCHEMA, SLOTS).eval()


def test_the_second_chunk_is_conditioned_on_the_models_own_first_chunk():
    model = _model()
    batch = model_batch(random_batch(batch=3, future=2 * K, seed=1), SLOTS)
    first, (truth,) = split_chunks(batch, K, 2)
    assert first["future_poses"].shape[1] == K == truth["future_poses"].shape[1]
    torch.testing.assert_close(truth["future_poses"], batch["future_poses"][:, K:])
    with torch.no_grad():
        out = model(first)
    second = next_chunk(model, first, out, truth)

    graphs = decode_graphs(out, model.graph_encoder.pair_nodes, model.relation_nodes)
    for key, value in graphs.items():  # H = K: the whole history is predicted
        torch.testing.assert_close(second[f"history_{key}"], value)
    predicted = first["current_pose"][:, None] @ out["delta"]
    torch.testing.assert_close(second["history_poses"], predicted)
    assert second["history_mask"].all()
    torch.testing.assert_close(second["current_pose"], predicted[:, -1])
    torch.testing.assert_close(
        second["action"], action_between(predicted[:, -2], predicted[:, -1])
    )
    # The targets are relative to the model's own pose and land on the truth.
    landed = second["current_pose"][:, None] @ second["future_delta"]
    torch.testing.assert_close(landed, truth["future_poses"], atol=1e-5, rtol=0)
    torch.testing.assert_close(second["future_mask"], batch["future_mask"][:, K:])


def test_the_third_chunk_continues_from_the_second_chunks_own_poses():
    model = _model()
    batch = model_batch(random_batch(batch=2, future=3 * K, seed=2), SLOTS)
    first, truths = split_chunks(batch, K, 3)
    assert len(truths) == 2
    torch.testing.assert_close(
        truths[1]["future_poses"], batch["future_poses"][:, 2 * K :]
    )
    with torch.no_grad():
        out1 = model(first)
        second = next_chunk(model, first, out1, truths[0])
        out2 = model(second)
    third = next_chunk(model, second, out2, truths[1])
    # Poses compose: the first chunk's last pose, then the second chunk's deltas.
    expected = first["current_pose"][:, None] @ out1["delta"][:, -1:] @ out2["delta"]
    torch.testing.assert_close(third["history_poses"], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        third["current_pose"], expected[:, -1], atol=1e-5, rtol=0
    )
    landed = third["current_pose"][:, None] @ third["future_delta"]
    torch.testing.assert_close(landed, truths[1]["future_poses"], atol=1e-5, rtol=0)


def test_rollout_losses_has_one_finite_term_per_chunk():
    model = _model()
    from sono_drake.learning.config import LossConfig
    from sono_drake.learning.losses import world_model_loss

    batch = model_batch(random_batch(batch=2, future=3 * K, seed=3), SLOTS)
    with torch.no_grad():
        losses = rollout_losses(model, batch, 3, LossConfig())
    assert len(losses) == 3 and all(torch.isfinite(v) for v in losses)
    # Chunk c is scored against its own K futures, from the model's own chunk
    # c - 1: the first against the batch's futures 0..K-1 (built here by hand),
    # the second against futures K..2K-1 after the model's first chunk.
    first = {key: value.clone() for key, value in batch.items()}
    for key in batch:
        if key.startswith("future_"):
            first[key] = batch[key][:, :K]
    _, truths = split_chunks(batch, K, 3)
    with torch.no_grad():
        out = model(first)
        expected0 = world_model_loss(out, first, model, LossConfig())[0]
        second = next_chunk(model, first, out, truths[0])
        expected1 = world_model_loss(model(second), second, model, LossConfig())[0]
    torch.testing.assert_close(losses[0], expected0)
    torch.testing.assert_close(losses[1], expected1)
    assert not torch.allclose(losses[0], losses[1])


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"chunks": 1}, "chunks"),
        ({"steps": 0}, "steps"),
        ({"schedule": "step"}, "schedule"),
        ({"learning_rate": float("inf")}, "finite"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"history_noise": 1.5}, "history_noise"),
        ({"history_noise": -0.1}, "history_noise"),
    ],
)
def test_bad_settings_are_refused_in_one_line(changes, words):
    with pytest.raises(FinetuneError, match=words):
        FinetuneConfig(**changes)


def test_noisy_history_corrupts_only_the_history_at_the_drawn_levels():
    batch = random_batch(batch=300, future=K, seed=6)
    batch["history_mask"][:] = True
    untouched = {k: v.clone() for k, v in batch.items()}
    noisy = noisy_history(batch, DEFAULT_SCHEMA, 0.4, np.random.default_rng(0))
    for key, value in batch.items():  # the input batch is not changed
        torch.testing.assert_close(value, untouched[key])
    for key in noisy:  # goals, futures, poses and actions stay exact
        if not key.startswith("history_") or key in ("history_poses", "history_mask"):
            torch.testing.assert_close(noisy[key], batch[key])
    before = batch["history_presence"].bool()
    after = noisy["history_presence"].bool()
    assert not (after & ~before).any()  # noise drops nodes, never adds one
    # Levels uniform in [0, 0.4]: a present node is dropped with probability 0.2.
    dropped = (before & ~after).sum().item() / before.sum().item()
    assert dropped == pytest.approx(0.2, abs=0.02)
    # The extractor's rules hold: nothing of an absent node survives.
    assert not noisy["history_attributes"][~after].any()
    pairs = torch.as_tensor(DEFAULT_SCHEMA.pairs).reshape(-1, 2)
    both = after[..., pairs[:, 0]] & after[..., pairs[:, 1]]
    assert not noisy["history_pair_features"][~both].any()
    # Each sample has one level: its drop rate spreads over [0, 0.4].
    per_sample = (before & ~after).sum((1, 2)) / before.sum((1, 2)).clamp(min=1)
    assert per_sample.min() < 0.05 and per_sample.max() > 0.3
    again = noisy_history(batch, DEFAULT_SCHEMA, 0.4, np.random.default_rng(0))
    for key in noisy:
        torch.testing.assert_close(again[key], noisy[key])
    assert noisy_history(batch, DEFAULT_SCHEMA, 0.0, np.random.default_rng(0)) is batch


def test_cosine_schedule_decays_from_the_peak_to_zero():
    config = FinetuneConfig(steps=100, learning_rate=1e-3)
    assert config.learning_rate_at(0) == pytest.approx(1e-3)
    assert config.learning_rate_at(50) == pytest.approx(5e-4)
    assert config.learning_rate_at(99) < 1e-6
    assert FinetuneConfig(schedule="constant").learning_rate_at(1999) == 2e-4


def _train_tiny(dataset, out) -> None:
    """One epoch of the tiny preset on one thread (the base of the fine-tunes)."""
    train(
        dataset,
        out,
        preset="tiny",
        config=tiny_config(epochs=1),
        device="cpu",
        precision="fp32",
        threads=1,
        progress=False,
    )


@pytest.fixture(scope="module")
def tiny_checkpoint(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("finetune_base")
    _train_tiny(tiny_dataset, out)
    return out


def test_a_fine_tune_is_a_complete_deterministic_checkpoint(
    tiny_dataset, tiny_checkpoint, tmp_path
):
    config = FinetuneConfig(steps=4, chunks=3, batch_size=8, log_every=2, seed=4)
    for name in ("a", "b"):
        finetune_rollout(
            tiny_checkpoint,
            tiny_dataset,
            tmp_path / name,
            config,
            threads=1,
            progress=False,
        )
    a, b = tmp_path / "a", tmp_path / "b"
    assert (a / "model.safetensors").read_bytes() == (
        b / "model.safetensors"
    ).read_bytes()
    base = (tiny_checkpoint / "model.safetensors").read_bytes()
    assert (a / "model.safetensors").read_bytes() != base  # the weights moved
    model, info = load_checkpoint(a)
    base_info = json.loads((tiny_checkpoint / "model.json").read_text())
    record = info["provenance"]["rollout_finetune"]
    assert record["chunks"] == 3 and record["steps"] == 4
    assert record["from_weights_sha256"] == base_info["weights_sha256"]
    assert len(record["final_chunk_losses"]) == 3
    # The base training's records are kept, for the planner and for provenance.
    assert info["provenance"]["navigation"] == base_info["provenance"]["navigation"]
    # ... and they carry the training split's atlas priors (the planner's fallback).
    from sono_drake.data.store import DatasetSplit, read_manifest
    from sono_drake.planning.patient_setup import target_priors

    expected = target_priors(
        DatasetSplit(Path(tiny_dataset), "train"), read_manifest(tiny_dataset)
    )
    priors = info["provenance"]["navigation"]["target_priors_C_m"]
    assert set(priors) == set(expected) and expected
    for target, position in expected.items():
        np.testing.assert_allclose(priors[target], position)
    # ... and their array priors (the Drake loop's start posture).
    from sono_drake.planning.patient_setup import target_array_priors

    arrays = target_array_priors(
        DatasetSplit(Path(tiny_dataset), "train"), read_manifest(tiny_dataset)
    )
    assert arrays  # the tiny dataset's views agree on a direction
    stored = info["provenance"]["navigation"].get("target_array_priors_C", {})
    assert set(stored) == set(arrays)
    for target, direction in arrays.items():
        np.testing.assert_allclose(stored[target], direction)
    # The retrieval prior's bank, from the same training split.
    from sono_drake.planning.prior_bank import PriorBank, build_prior_bank

    manifest = read_manifest(tiny_dataset)
    bank = PriorBank.load(a / "prior_bank.npz", model.schema)
    built = build_prior_bank(
        DatasetSplit(Path(tiny_dataset), "train"),
        manifest["tau"]["tau"],
        model.schema,
    )
    np.testing.assert_array_equal(bank.positions_C, built.positions_C)
    assert info["normalization"] == base_info["normalization"]
    rows = json.loads((a / "finetune_log.json").read_text())["steps"]
    assert [r["step"] for r in rows] == [2, 4]
    assert (a / "loss_chunks.png").stat().st_size > 0
    # A fine-tune of a fine-tune keeps the chain of records.
    again = FinetuneConfig(steps=1, chunks=2, batch_size=8, seed=5)
    finetune_rollout(a, tiny_dataset, tmp_path / "c", again, threads=1, progress=False)
    chain = load_checkpoint(tmp_path / "c")[1]["provenance"]["rollout_finetune"]
    assert chain["chunks"] == 2 and chain["from"] == "a"
    assert chain["after"]["from_weights_sha256"] == base_info["weights_sha256"]
    # Noisy histories: other weights, recorded, and deterministic too.
    noisy = replace(config, history_noise=0.3)
    for name in ("n1", "n2"):
        finetune_rollout(
            tiny_checkpoint,
            tiny_dataset,
            tmp_path / name,
            noisy,
            threads=1,
            progress=False,
        )
    n1 = (tmp_path / "n1" / "model.safetensors").read_bytes()
    assert n1 == (tmp_path / "n2" / "model.safetensors").read_bytes()
    assert n1 != (a / "model.safetensors").read_bytes()
    record = load_checkpoint(tmp_path / "n1")[1]["provenance"]["rollout_finetune"]
    assert record["history_noise"] == 0.3


def test_the_command_refuses_its_own_input_and_a_missing_dataset(
    tiny_dataset, tiny_checkpoint, tmp_path, capsys
):
    before = (tiny_checkpoint / "model.safetensors").read_bytes()
    code = main(
        [
            "finetune",
            "--checkpoint",
            str(tiny_checkpoint),
            "--dataset",
            str(tiny_dataset),
            "--out",
            str(tiny_checkpoint),
            "--steps",
            "1",
        ]
    )
    assert code == 2 and "is the input checkpoint" in capsys.readouterr().err
    assert (tiny_checkpoint / "model.safetensors").read_bytes() == before
    code = main(
        [
            "finetune",
            "--checkpoint",
            str(tiny_checkpoint),
            "--dataset",
            str(tmp_path / "nothing"),
            "--out",
            str(tmp_path / "o"),
            "--steps",
            "1",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "nothing" in err


def test_a_checkpoint_without_its_optional_records_fine_tunes(
    tiny_dataset, tiny_checkpoint, tmp_path
):
    """weights_sha256 and provenance are optional in a model.json; a fine-tune of
    such a checkpoint used to fail with a KeyError after all its steps."""
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(tiny_checkpoint, bare)
    info = json.loads((bare / "model.json").read_text())
    del info["weights_sha256"], info["provenance"]
    (bare / "model.json").write_text(json.dumps(info))
    config = FinetuneConfig(steps=1, chunks=2, batch_size=8, seed=5)
    finetune_rollout(
        bare, tiny_dataset, tmp_path / "out", config, threads=1, progress=False
    )
    record = load_checkpoint(tmp_path / "out")[1]["provenance"]["rollout_finetune"]
    assert record["from"] == "bare" and record["from_weights_sha256"] is None


def test_training_into_a_fine_tune_is_refused(tiny_dataset, tiny_checkpoint, tmp_path):
    """A fine-tune keeps its base run's provenance; `train` with the base run's
    own settings must still not take the folder for an interrupted run of its own
    and train over the fine-tuned weights."""
    out = tmp_path / "tuned"
    config = FinetuneConfig(steps=1, chunks=2, batch_size=8, seed=5)
    finetune_rollout(
        tiny_checkpoint, tiny_dataset, out, config, threads=1, progress=False
    )
    before = (out / "model.safetensors").read_bytes()
    with pytest.raises(TrainingError, match="not a resumable"):
        _train_tiny(tiny_dataset, out)
    assert (out / "model.safetensors").read_bytes() == before
    assert (
        "rollout_finetune" in json.loads((out / "model.json").read_text())["provenance"]
    )


def test_a_fine_tune_into_a_training_runs_folder_is_refused(
    tiny_dataset, tiny_checkpoint, tmp_path
):
    """It used to replace the run's weights beside its train_state, and `train`
    then took the mixed folder for its own finished run."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    before = (run / "model.safetensors").read_bytes()
    config = FinetuneConfig(steps=1, chunks=2, batch_size=8, seed=5)
    with pytest.raises(FinetuneError, match="holds a training run"):
        finetune_rollout(tiny_checkpoint, tiny_dataset, run, config, threads=1)
    for name in run.glob("train_state.*"):
        name.unlink()
    with pytest.raises(FinetuneError, match="not a fine-tune"):
        finetune_rollout(tiny_checkpoint, tiny_dataset, run, config, threads=1)
    assert (run / "model.safetensors").read_bytes() == before
    # An earlier fine-tune's folder is replaced by the new fine-tune.
    tuned = tmp_path / "tuned"
    finetune_rollout(tiny_checkpoint, tiny_dataset, tuned, config, progress=False)
    again = replace(config, seed=6)
    finetune_rollout(tiny_checkpoint, tiny_dataset, tuned, again, progress=False)
    record = load_checkpoint(tuned)[1]["provenance"]["rollout_finetune"]
    assert record["seed"] == 6


def test_training_resumes_only_under_its_own_model_json(
    tiny_dataset, tiny_checkpoint, tmp_path
):
    """A training run's folder whose model.json a fine-tune (of an older version,
    or a copy) replaced: `train` said "already trained" and kept the mix."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    tuned = tmp_path / "tuned"
    config = FinetuneConfig(steps=1, chunks=2, batch_size=8, seed=5)
    finetune_rollout(tiny_checkpoint, tiny_dataset, tuned, config, progress=False)
    for name in ("model.json", "model.safetensors"):
        shutil.copy(tuned / name, run / name)
    with pytest.raises(TrainingError, match="not this training run's"):
        _train_tiny(tiny_dataset, run)


def test_a_fine_tune_is_refused_where_it_would_leak_or_replace_the_shipped_model(
    tiny_dataset, tiny_checkpoint, tmp_path, monkeypatch
):
    """A dataset built again with another split passed every check, so the
    fine-tune trained on the checkpoint's own test patients (and trials then ran
    on seen anatomy); and the shipped folder, a fine-tune itself, could be
    written over."""
    import shutil

    config = FinetuneConfig(steps=1, chunks=2, batch_size=8, seed=5)
    other = tmp_path / "other_split"
    shutil.copytree(tiny_checkpoint, other)
    info = json.loads((other / "model.json").read_text())
    train = json.loads((tiny_dataset / "manifest.json").read_text())["splits"]
    train = train["train"]["patients"]
    info["provenance"]["navigation"]["test_patients"] = [train[0], "patient_999"]
    (other / "model.json").write_text(json.dumps(info))
    with pytest.raises(
        FinetuneError,
        match=f"training split holds 1 of the checkpoint's test patients \\({train[0]}",
    ):
        finetune_rollout(other, tiny_dataset, tmp_path / "leak", config, threads=1)
    # Nor may its test patients, which the fine-tune's record would name for
    # every later evaluation, be ones the checkpoint was trained on.
    splits = json.loads((tiny_dataset / "manifest.json").read_text())["splits"]
    test = splits["test"]["patients"]
    info["provenance"]["navigation"]["test_patients"] = ["patient_999"]
    info["provenance"]["navigation"]["train_patients"] = [*train, test[0]]
    (other / "model.json").write_text(json.dumps(info))
    with pytest.raises(
        FinetuneError,
        match=f"test split holds 1 of the checkpoint's training patients \\({test[0]}",
    ):
        finetune_rollout(other, tiny_dataset, tmp_path / "leak", config, threads=1)
    assert not (tmp_path / "leak").exists()

    shipped = tmp_path / "models" / "checkpoints" / "small"
    shipped.parent.mkdir(parents=True)
    finetune_rollout(tiny_checkpoint, tiny_dataset, shipped, config, progress=False)
    monkeypatch.setenv("SONO_DRAKE_MODELS", str(tmp_path / "models"))
    before = (shipped / "model.safetensors").read_bytes()
    with pytest.raises(FinetuneError, match="is the shipped checkpoint"):
        finetune_rollout(tiny_checkpoint, tiny_dataset, shipped, config, threads=1)
    assert (shipped / "model.safetensors").read_bytes() == before


def test_an_unfinished_training_run_s_checkpoint_says_so_when_loaded(
    tiny_checkpoint, tmp_path, capsys
):
    """train rewrites model.json after every epoch: a run stopped after epoch 2
    of 12 left a checkpoint that every command used without a word."""
    import shutil

    from sono_drake.learning.checkpoint import unfinished_training

    info = json.loads((tiny_checkpoint / "model.json").read_text())
    assert unfinished_training(info) is None  # the fixture's run finished
    load_checkpoint(tiny_checkpoint)
    assert "unfinished" not in capsys.readouterr().err
    partial = tmp_path / "partial"
    shutil.copytree(tiny_checkpoint, partial)
    info["provenance"].update(epochs=2, epochs_planned=12)
    (partial / "model.json").write_text(json.dumps(info))
    load_checkpoint(partial)
    load_checkpoint(partial)
    err = capsys.readouterr().err
    assert err.count("unfinished training run (epoch 2 of 12)") == 1
