"""World-model checkpoints: weights in safetensors, everything else in model.json.

A checkpoint folder holds::

    model.safetensors   the state dict (loading never unpickles anything)
    model.json          format, model config, sensing config {probe, schema,
                        extraction}, relation slots {layout_size, pruned, rule},
                        normalisation statistics, training config, provenance
                        (dataset summary and format, seed, epochs, git revision,
                        wall time), and the weights' SHA-256

Both files are written atomically, model.json last, so a folder with a model.json
is complete.  ``check_compatible`` refuses (one line, CheckpointMismatchError) a
dataset or scene whose sensing config or dataset format differs from training.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from sono_drake.atomic import atomic_write, atomic_write_json, sha256_file
from sono_drake.errors import SonoDrakeError
from sono_drake.graph.schema import GraphSchema
from sono_drake.learning.config import WorldModelConfig
from sono_drake.learning.world_model import WorldModel

CHECKPOINT_FORMAT = "sono_drake.world_model/1"
# The shipped `small` model (README "Shipped model"): models/checkpoints/small of
# the checkout (found from the editable install), or $SONO_DRAKE_MODELS/checkpoints.
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "model.json"
SENSING_KEYS = ("probe", "schema", "extraction")


class CheckpointError(SonoDrakeError, ValueError):
    """A checkpoint folder that cannot be read (missing, corrupt, wrong format)."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint used with a dataset / scene of another sensing config or format."""


def git_revision(path: str | Path | None = None) -> str:
    """The source tree's git revision (+ "-dirty"), or "unknown" outside git."""
    where = Path(path) if path else Path(__file__).resolve().parent
    try:
        revision = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return revision + ("-dirty" if dirty else "")


def shipped_checkpoint_dir() -> Path:
    """Folder of the shipped `small` checkpoint (see CHECKPOINT_FORMAT's note)."""
    import os

    models = os.environ.get("SONO_DRAKE_MODELS")
    root = Path(models) if models else Path(__file__).resolve().parents[2] / "models"
    return root / "checkpoints" / "small"


def save_checkpoint(
    out_dir: str | Path,
    model: WorldModel,
    sensing: dict,
    relation_slots: dict,
    normalization: dict,
    provenance: dict,
    train_config: dict | None = None,
) -> Path:
    """Write model.safetensors + model.json into ``out_dir``; returns model.json.

    Args:
        model: the (unwrapped) WorldModel.
        sensing: {"probe", "schema", "extraction"} dicts of the training data.
        relation_slots: {"layout_size", "pruned", "rule"}; pruned must equal the
            model's relation slots.
        normalization: the statistics the model was built with.
        provenance: dataset summary, seed, epochs, git revision, wall time, ...
    """
    if list(relation_slots["pruned"]) != list(model.relation_slots):
        raise ValueError("relation_slots['pruned'] differs from the model's slots")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    weights = atomic_write(out_dir / WEIGHTS_FILE, lambda tmp: save_file(state, tmp))
    info = {
        "format": CHECKPOINT_FORMAT,
        "weights": WEIGHTS_FILE,
        "weights_sha256": sha256_file(weights),
        "parameters": model.num_parameters(),
        "model_config": model.config.to_dict(),
        "sensing": {k: sensing[k] for k in SENSING_KEYS},
        "relation_slots": {
            "layout_size": int(relation_slots["layout_size"]),
            "pruned": [int(s) for s in relation_slots["pruned"]],
            "rule": str(relation_slots.get("rule", "")),
        },
        "normalization": normalization,
        "train_config": train_config,
        "provenance": provenance,
    }
    return atomic_write_json(out_dir / CONFIG_FILE, info)


def read_checkpoint_info(path: str | Path) -> dict:
    """model.json of a checkpoint folder (validated), or one-line CheckpointError."""
    folder = Path(path)
    config_path = folder / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{folder}: no {CONFIG_FILE} (not a checkpoint folder)")
    try:
        info = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{config_path}: unreadable ({error})") from None
    if not isinstance(info, dict) or info.get("format") != CHECKPOINT_FORMAT:
        found = info.get("format") if isinstance(info, dict) else None
        raise CheckpointError(
            f"{config_path}: checkpoint format {found!r}, expected "
            f"{CHECKPOINT_FORMAT!r}"
        )
    missing = [
        k
        for k in ("model_config", "sensing", "relation_slots", "normalization")
        if k not in info
    ]
    if missing:
        raise CheckpointError(f"{config_path}: missing {', '.join(missing)}")
    return info


# The folders load_checkpoint has warned of in this process (once each).
_WARNED: set = set()


def unfinished_training(info: dict) -> tuple[int, int] | None:
    """(epochs done, epochs planned) of a model.json that `train` wrote before
    its last epoch (it rewrites the checkpoint after every epoch, so an
    interrupted run leaves one that loads); None for a finished run or a
    record without the counts."""
    provenance = info.get("provenance")
    if not isinstance(provenance, dict):
        return None
    done, planned = provenance.get("epochs"), provenance.get("epochs_planned")
    if isinstance(done, int) and isinstance(planned, int) and done < planned:
        return done, planned
    return None


def load_checkpoint(
    path: str | Path, device: torch.device | str = "cpu"
) -> tuple[WorldModel, dict]:
    """(WorldModel in eval mode, model.json) from a checkpoint folder; a note on
    stderr when it is an unfinished training run's (``unfinished_training``)."""
    folder = Path(path)
    info = read_checkpoint_info(folder)
    if (progress := unfinished_training(info)) and folder.resolve() not in _WARNED:
        _WARNED.add(folder.resolve())
        done, planned = progress
        print(
            f"warning: {folder} holds an unfinished training run (epoch {done} of "
            f"{planned}): resume it with the same `sono-drake train` command, or "
            "know that the model is partly trained",
            file=sys.stderr,
        )
    try:
        config = WorldModelConfig.from_dict(info["model_config"])
        schema = GraphSchema.from_dict(info["sensing"]["schema"])
        model = WorldModel(
            config, schema, info["relation_slots"]["pruned"], info["normalization"]
        )
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{folder / CONFIG_FILE}: invalid ({error})") from None
    weights = folder / info.get("weights", WEIGHTS_FILE)
    if not weights.is_file():
        raise CheckpointError(f"{folder}: no {weights.name}")
    expected = info.get("weights_sha256")
    if expected and sha256_file(weights) != expected:
        # train and finetune replace the weights, then model.json: a folder
        # read between the two, or left so by an interruption, looks like this.
        raise CheckpointError(
            f"{weights}: SHA-256 differs from model.json (corrupt, or caught "
            "between the weights and model.json of a run still writing it or "
            "stopped there: let it finish, or rerun the command that wrote it)"
        )
    try:
        state = load_file(weights, device=str(device))
    except (SafetensorError, OSError) as error:
        raise CheckpointError(f"{weights}: unreadable ({error})") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).splitlines()[0]
        raise CheckpointError(f"{weights}: does not fit model.json ({first})") from None
    return model.to(device).eval(), info


def first_difference(a, b, prefix: str = "") -> str | None:
    """The dotted path of the first key where nested dicts ``a`` and ``b``
    differ (sorted order), or None when they are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{prefix}{key}"
            found = first_difference(a[key], b[key], f"{prefix}{key}.")
            if found:
                return found
        return None
    return None if a == b else prefix.rstrip(".")


def check_compatible(
    info: dict,
    sensing: dict,
    dataset_format: str | None = None,
    source: str = "the dataset",
) -> None:
    """Refuse a dataset / scene whose sensing config or format differs from training.

    Raises:
        CheckpointMismatchError: one line naming the first differing setting.
    """
    trained = info["sensing"]
    for key in SENSING_KEYS:
        if key not in sensing:
            raise CheckpointMismatchError(f"{source} records no {key} settings")
        where = first_difference(trained[key], sensing[key])
        if where is not None:
            ours = _lookup(trained[key], where)
            theirs = _lookup(sensing[key], where)
            raise CheckpointMismatchError(
                f"checkpoint was trained with {key} {where} = {ours!r}, but "
                f"{source} has {theirs!r}: build the data with the checkpoint's "
                "sensing config or train a model for it"
            )
    trained_format = info.get("provenance", {}).get("dataset", {}).get("format")
    if dataset_format is not None and trained_format not in (None, dataset_format):
        raise CheckpointMismatchError(
            f"checkpoint was trained on dataset format {trained_format!r}, but "
            f"{source} is {dataset_format!r}"
        )
    layout = GraphSchema.from_dict(sensing["schema"]).num_relations
    if info["relation_slots"]["layout_size"] != layout:
        raise CheckpointMismatchError(
            f"checkpoint relation layout has {info['relation_slots']['layout_size']} "
            f"slots, {source} {layout}"
        )


def _lookup(data, dotted: str):
    for part in dotted.split("."):
        if not isinstance(data, dict) or part not in data:
            return "<missing>"
        data = data[part]
    return data
