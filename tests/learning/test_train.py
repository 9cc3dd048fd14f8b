"""Training on a tiny generated dataset: loss falls, resume, CLI, DDP = 1 process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sono_drake.cli import main
from sono_drake.learning import train as train_module
from sono_drake.learning.checkpoint import check_compatible, load_checkpoint
from sono_drake.learning.config import TrainConfig
from sono_drake.learning.dataset import sensing_from_manifest
from sono_drake.learning.precision import select_precision
from sono_drake.learning.train import train

REPO = Path(__file__).resolve().parents[2]


def tiny_config(**changes) -> TrainConfig:
    base = dict(
        epochs=2,
        batch_size=16,
        learning_rate=3e-3,
        warmup_steps=5,
        max_train_samples=128,
        max_validation_samples=256,
        seed=3,
    )
    return TrainConfig(**{**base, **changes})


def run(dataset, out, config, **kwargs):
    return train(
        dataset,
        out,
        preset="tiny",
        config=config,
        device="cpu",
        precision="fp32",
        threads=1,
        progress=False,
        **kwargs,
    )


def test_training_loss_falls(tiny_dataset, tmp_path):
    run(tiny_dataset, tmp_path, tiny_config(epochs=4, max_train_samples=256))
    rows = json.loads((tmp_path / "log.json").read_text())["epochs"]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    assert rows[-1]["train_total"] < 0.7 * rows[0]["train_total"]
    assert rows[-1]["val_total"] < rows[0]["val_total"]


def test_training_writes_checkpoint_logs_and_curves(tiny_dataset, tmp_path):
    run(tiny_dataset, tmp_path, tiny_config(epochs=1))
    for name in ("model.safetensors", "model.json", "log.csv", "log.json"):
        assert (tmp_path / name).is_file(), name
    for term in ("total", "presence", "relations", "rotation"):
        assert (tmp_path / f"loss_{term}.png").is_file()
    header = (tmp_path / "log.csv").read_text().splitlines()[0].split(",")
    assert {"epoch", "train_total", "val_total", "train_rotation"} <= set(header)
    model, info = load_checkpoint(tmp_path)
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    check_compatible(info, sensing_from_manifest(manifest), manifest["format"])
    provenance = info["provenance"]
    assert provenance["seed"] == 3 and provenance["epochs"] == 1
    assert provenance["dataset"]["format"] == manifest["format"]
    assert provenance["git_revision"] and provenance["wall_seconds"] > 0
    stats = info["normalization"]
    assert len(stats["attributes"]["std"]) == 8
    assert 0 < stats["relation_positive_rate"] < 1


def test_validation_patients_are_training_patients(tiny_dataset, tmp_path):
    run(tiny_dataset, tmp_path, tiny_config(epochs=1))
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    held_out = json.loads((tmp_path / "log.json").read_text())["validation_patients"]
    assert held_out
    assert set(held_out) <= set(manifest["splits"]["train"]["patients"])
    assert not set(held_out) & set(manifest["splits"]["test"]["patients"])


def test_an_interrupted_run_resumes_to_the_same_weights(
    tiny_dataset, tmp_path, monkeypatch
):
    config = tiny_config(epochs=2, max_train_samples=64)
    run(tiny_dataset, tmp_path / "straight", config)
    steps_per_epoch = 64 // 16
    original = train_module.learning_rate_at

    def interrupt_in_epoch_2(step, total, cfg):
        if step == steps_per_epoch + 1:
            raise KeyboardInterrupt
        return original(step, total, cfg)

    monkeypatch.setattr(train_module, "learning_rate_at", interrupt_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_dataset, tmp_path / "resumed", config)
    monkeypatch.setattr(train_module, "learning_rate_at", original)
    state = json.loads((tmp_path / "resumed" / "train_state.json").read_text())
    assert state["epoch"] == 1
    run(tiny_dataset, tmp_path / "resumed", config)
    a = load_file(tmp_path / "straight" / "model.safetensors")
    b = load_file(tmp_path / "resumed" / "model.safetensors")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_an_interruption_between_the_two_state_files_resumes_right(
    tiny_dataset, tmp_path, monkeypatch
):
    """Killed after epoch 2's weights were saved but before its train_state.json:
    the resume must not train epoch 2 again on top of them."""
    config = tiny_config(epochs=3, max_train_samples=32)
    run(tiny_dataset, tmp_path / "straight", config)
    original = train_module.atomic_write_json

    def die_at_epoch_2(path, data, **kwargs):
        if Path(path).name == "train_state.json" and data["epoch"] == 2:
            raise KeyboardInterrupt
        return original(path, data, **kwargs)

    monkeypatch.setattr(train_module, "atomic_write_json", die_at_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_dataset, tmp_path / "resumed", config)
    monkeypatch.setattr(train_module, "atomic_write_json", original)
    stale = json.loads((tmp_path / "resumed" / "train_state.json").read_text())
    assert stale["epoch"] == 1  # one epoch behind the saved weights
    run(tiny_dataset, tmp_path / "resumed", config)
    a = load_file(tmp_path / "straight" / "model.safetensors")
    b = load_file(tmp_path / "resumed" / "model.safetensors")
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_an_unreadable_training_state_is_one_line(tiny_dataset, tmp_path, capsys):
    args = ["train", "--preset", "tiny", "--epochs", "2", "--batch-size", "16"]
    args += ["--max-train-samples", "32", "--threads", "1", "--no-progress"]
    args += ["--dataset", str(tiny_dataset), "--out", str(tmp_path)]
    config = tiny_config(epochs=1, max_train_samples=32)
    run(tiny_dataset, tmp_path, config)
    state = tmp_path / "train_state.safetensors"
    state.write_bytes(state.read_bytes()[:1000])  # truncated
    assert main(args) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "cannot be read" in error, error


def test_a_checkpoint_that_is_not_a_training_run_is_not_trained_over(
    tiny_dataset, tmp_path
):
    shipped = REPO / "models" / "checkpoints" / "small" / "model.json"
    (tmp_path / "model.json").write_text(shipped.read_text())
    with pytest.raises(train_module.TrainingError, match="not a resumable"):
        run(tiny_dataset, tmp_path, tiny_config(epochs=1, max_train_samples=32))
    assert (tmp_path / "model.json").read_text() == shipped.read_text()
    # A run interrupted after its first checkpoint but before its first training
    # state is its own: it starts again.
    own = tmp_path / "own"
    run(tiny_dataset, own, tiny_config(epochs=1, max_train_samples=32))
    for name in ("train_state.json", "train_state.safetensors"):
        (own / name).unlink()
    run(tiny_dataset, own, tiny_config(epochs=1, max_train_samples=32))
    assert (own / "train_state.json").is_file()


def test_a_checkpoint_without_its_state_restarts_only_for_its_own_run(
    tiny_dataset, tmp_path
):
    """A folder interrupted after its first checkpoint but before its first
    training state: the same settings and data start it again; other settings
    are refused."""
    config = tiny_config(epochs=1, max_train_samples=32)
    run(tiny_dataset, tmp_path, config)
    for name in ("train_state.json", "train_state.safetensors"):
        (tmp_path / name).unlink()
    with pytest.raises(train_module.TrainingError, match="not a resumable"):
        run(tiny_dataset, tmp_path, tiny_config(epochs=1, max_train_samples=32, seed=9))
    assert not (tmp_path / "train_state.json").exists()
    run(tiny_dataset, tmp_path, config)
    assert json.loads((tmp_path / "train_state.json").read_text())["epoch"] == 1


def test_a_folder_with_another_run_is_refused(tiny_dataset, tmp_path):
    run(tiny_dataset, tmp_path, tiny_config(epochs=1))
    with pytest.raises(train_module.TrainingError, match="another train.seed"):
        run(tiny_dataset, tmp_path, tiny_config(epochs=1, seed=4))


def test_a_dataset_rebuilt_with_other_contents_is_not_resumed(
    tiny_dataset, tmp_path, capsys
):
    """Same counts, manifest and settings, other bytes in the train split: the
    saved state is another run's.  An unchanged copy of the data, with a stray
    temporary file of an interrupted write beside its arrays, is the run's own;
    so is any data for a state saved before data checksums were kept."""
    import shutil

    import numpy as np

    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    config = tiny_config(epochs=1, max_train_samples=32)
    run(data, tmp_path / "out", config)
    copy = tmp_path / "copy"
    shutil.copytree(data, copy)
    (copy / "train" / ".attributes.npy.123.tmp.npy").write_bytes(b"partial")
    attributes = np.load(data / "train" / "attributes.npy")
    np.save(data / "train" / "attributes.npy", attributes * 1.01)
    with pytest.raises(train_module.TrainingError, match="on other data"):
        run(data, tmp_path / "out", config)
    # The finished run's own data: nothing left to train, nothing refused.
    weights = (tmp_path / "out" / "model.safetensors").read_bytes()
    run(copy, tmp_path / "out", config)
    assert (tmp_path / "out" / "model.safetensors").read_bytes() == weights
    info = json.loads((tmp_path / "out" / "model.json").read_text())
    assert len(info["provenance"]["dataset"]["train_sha256"]) == 64
    # A run from before the checksum (neither its state nor its model.json has
    # one): resumed on any data, and said so.
    del info["provenance"]["dataset"]["train_sha256"]
    (tmp_path / "out" / "model.json").write_text(json.dumps(info))
    from safetensors import safe_open
    from safetensors.torch import save_file

    path = tmp_path / "out" / "train_state.safetensors"
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
        tensors = {name: handle.get_tensor(name) for name in handle.keys()}
    state = json.loads(metadata[train_module.STATE_KEY])
    del state["data_sha256"]
    save_file(
        tensors, str(path), {**metadata, train_module.STATE_KEY: json.dumps(state)}
    )
    capsys.readouterr()
    run(data, tmp_path / "out", config)
    assert "predates data checksums" in capsys.readouterr().out


def test_train_command_runs_and_refuses_a_missing_dataset(
    tiny_dataset, tmp_path, capsys
):
    args = ["train", "--preset", "tiny", "--epochs", "1", "--batch-size", "16"]
    args += ["--max-train-samples", "32", "--threads", "1", "--no-progress"]
    assert (
        main([*args, "--dataset", str(tiny_dataset), "--out", str(tmp_path / "m")]) == 0
    )
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("precision: ")
    assert (tmp_path / "m" / "model.json").is_file()
    code = main(
        [*args, "--dataset", str(tmp_path / "none"), "--out", str(tmp_path / "n")]
    )
    assert code == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "manifest" in error


def test_precision_line_names_the_choice():
    cpu = torch.device("cpu")
    assert select_precision(cpu, "fp32") == ("fp32", "precision: fp32 (requested)")
    chosen, line = select_precision(cpu, "auto")
    assert chosen in ("bf16", "fp32") and line.startswith("precision: ")
    assert ("AMX" in line) or ("without" in line)


def test_two_ddp_processes_match_one_process(tiny_dataset, tmp_path):
    common = ["train", "--dataset", str(tiny_dataset), "--preset", "tiny"]
    common += ["--epochs", "1", "--batch-size", "16", "--max-train-samples", "64"]
    common += ["--precision", "fp32", "--device", "cpu", "--threads", "1"]
    common += ["--no-progress", "--seed", "7"]
    assert main([*common, "--out", str(tmp_path / "single")]) == 0
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    command += ["--nproc_per_node", "2", "-m", "sono_drake.cli"]
    result = subprocess.run(
        [*command, *common, "--out", str(tmp_path / "ddp")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    single = json.loads((tmp_path / "single" / "log.json").read_text())
    ddp = json.loads((tmp_path / "ddp" / "log.json").read_text())
    assert ddp["world_size"] == 2
    for a, b in zip(single["epochs"], ddp["epochs"], strict=True):
        for key in ("train_total", "train_presence", "train_rotation", "val_total"):
            assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), key
    # Weights agree to Adam's amplification of rounding noise: parameters whose
    # true gradient is zero (attention key biases) move by up to lr x noise sign.
    wa = load_file(tmp_path / "single" / "model.safetensors")
    wb = load_file(tmp_path / "ddp" / "model.safetensors")
    for key in wa:
        assert torch.allclose(wa[key], wb[key], atol=1e-3, rtol=1e-3), key


@pytest.mark.parametrize(
    "changes, words",
    [({"learning_rate": float("inf")}, "finite"), ({"seed": -1}, "seed must be")],
)
def test_bad_training_settings_are_refused(changes, words):
    with pytest.raises(ValueError, match=words):
        tiny_config(**changes)


def test_a_negative_seed_is_one_line_and_leaves_no_folder(
    tiny_dataset, tmp_path, capsys
):
    out = tmp_path / "new"
    code = main(
        ["train", "--dataset", str(tiny_dataset), "--out", str(out), "--seed", "-1"]
    )
    assert code == 2
    assert "seed must be >= 0" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not out.exists()
    # A refusal inside the run (a missing dataset) leaves no empty folder either.
    code = main(["train", "--dataset", str(tmp_path / "absent"), "--out", str(out)])
    assert code == 2 and not out.exists()
    # Nor the missing parents it created for a deeper --out; an existing folder
    # above them stays.
    deep = tmp_path / "a" / "b" / "model"
    code = main(["train", "--dataset", str(tmp_path / "absent"), "--out", str(deep)])
    assert code == 2 and not (tmp_path / "a").exists() and tmp_path.is_dir()


def test_a_non_finite_loss_stops_training_before_saving(
    tiny_dataset, tmp_path, monkeypatch
):
    """`--lr inf` used to train to NaN weights and write them with exit 0."""
    original = train_module.world_model_loss

    def diverged(*args, **kwargs):
        total, terms = original(*args, **kwargs)
        return total * float("nan"), terms

    monkeypatch.setattr(train_module, "world_model_loss", diverged)
    with pytest.raises(train_module.TrainingError, match="not finite"):
        run(tiny_dataset, tmp_path, tiny_config(epochs=1))
    assert not (tmp_path / "model.safetensors").exists()


def test_the_json_log_is_strict_json(tiny_dataset, tmp_path):
    """Without validation patients the validation losses are null, not NaN."""
    run(tiny_dataset, tmp_path, tiny_config(epochs=1, validation_patients=0))
    text = (tmp_path / "log.json").read_text()
    rows = json.loads(text, parse_constant=lambda name: pytest.fail(name))["epochs"]
    assert rows[0]["val_total"] is None and rows[0]["train_total"] > 0


def test_a_refused_resume_names_the_setting_that_differs(tiny_dataset, tmp_path):
    """--precision auto picks bf16 or fp32 per machine; a run moved to another
    machine was refused with "other settings or data" and advice to delete it."""
    config = tiny_config(epochs=1, max_train_samples=32)
    run(tiny_dataset, tmp_path / "out", config)
    with pytest.raises(
        train_module.TrainingError,
        match=r"in fp32 precision, this one would train in bf16 .* --precision fp32",
    ):
        train(
            tiny_dataset, tmp_path / "out", preset="tiny", config=config,
            device="cpu", precision="bf16", threads=1, progress=False,
        )  # fmt: skip
    other = tiny_config(epochs=1, max_train_samples=32, learning_rate=1e-3)
    assert other.learning_rate != config.learning_rate
    with pytest.raises(
        train_module.TrainingError, match="with another train.learning_rate; use"
    ):
        run(tiny_dataset, tmp_path / "out", other)
