"""What the world model reads from an SG-pose dataset directory.

- The sensing config and the relation-slot pruning (``sensing_from_manifest``,
  ``relation_slots_from_manifest``): dataset format 2 records ``sensing`` {probe,
  schema, extraction} exactly as used and ``relation_slots`` {layout_size, pruned,
  rule} computed on the training patients (docs/dataset.md).
- Model batches: ``model_batch`` moves a data.torch_dataset batch to a device and
  cuts its relations (history, goal, future) to the model's pruned slots.
- Extra training statistics the model normalises with (``training_statistics``),
  computed from the training split and stored in the checkpoint.
- The patient-disjoint validation split of the TRAINING patients
  (``validation_split``); the test patients are never read for training.
- ``training_fingerprint``: a digest of the bytes a training run reads, so that
  resuming refuses a dataset rebuilt with other contents under the same counts.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from sono_drake.data.samples import assemble_samples
from sono_drake.errors import SonoDrakeError
from sono_drake.graph.schema import GraphSchema

FORMAT_2 = "sono_drake.sg_pose_dataset/2"
SUPPORTED_FORMATS = (FORMAT_2,)


class DatasetMismatchError(SonoDrakeError, ValueError):
    """A dataset that this model or training run cannot use (one line)."""


def dataset_format(manifest: dict) -> str:
    value = manifest.get("format")
    if value not in SUPPORTED_FORMATS:
        raise DatasetMismatchError(
            f"dataset format {value!r} is not one of {', '.join(SUPPORTED_FORMATS)}"
        )
    return value


def sensing_from_manifest(manifest: dict) -> dict:
    """{"probe", "schema", "extraction"} dicts exactly as the dataset was built."""
    if "sensing" not in manifest:
        raise DatasetMismatchError("dataset manifest records no sensing config")
    sensing = manifest["sensing"]
    missing = [k for k in ("probe", "schema", "extraction") if k not in sensing]
    if missing:
        raise DatasetMismatchError(f"dataset manifest lacks sensing {missing}")
    return {k: sensing[k] for k in ("probe", "schema", "extraction")}


def schema_from_manifest(manifest: dict) -> GraphSchema:
    return GraphSchema.from_dict(sensing_from_manifest(manifest)["schema"])


def relation_slots_from_manifest(manifest: dict) -> dict:
    """{"layout_size", "pruned" (indices into the full layout), "rule"}."""
    layout_size = schema_from_manifest(manifest).num_relations
    if "relation_slots" not in manifest:
        raise DatasetMismatchError("dataset manifest records no relation_slots")
    entry = manifest["relation_slots"]
    slots = {
        "layout_size": int(entry["layout_size"]),
        "pruned": [int(s) for s in entry["pruned"]],
        "rule": str(entry.get("rule", "")),
    }
    pruned = slots["pruned"]
    if slots["layout_size"] != layout_size or (
        pruned
        and (
            min(pruned) < 0
            or max(pruned) >= layout_size
            or len(set(pruned)) != len(pruned)
        )
    ):
        raise DatasetMismatchError(
            "dataset relation_slots do not fit its schema's relation layout "
            f"({layout_size} slots)"
        )
    if not pruned:
        raise DatasetMismatchError("dataset relation_slots keep no slot")
    return slots


def dataset_summary(manifest: dict) -> dict:
    """What a checkpoint records about its training data."""
    return {
        "format": manifest.get("format"),
        "targets": manifest.get("targets"),
        "history": manifest.get("history"),
        "future": manifest.get("future"),
        "views_per_target": manifest.get("views_per_target"),
        "splits": {
            name: {k: split.get(k) for k in ("patients", "trajectories", "samples")}
            for name, split in manifest.get("splits", {}).items()
        },
        "seed": manifest.get("config", {}).get("seed"),
    }


def training_fingerprint(root: str | Path, split_files) -> str:
    """Hex SHA-256 over what training reads from a dataset directory: the
    manifest, the normalisation statistics and the train split's arrays
    (``split_files``: ``DatasetSplit.files``), each one's name, size and bytes
    (about 0.1 s per 50 MB).

    Raises:
        OSError: a file that cannot be read.
    """
    root = Path(root)
    files = [root / "manifest.json", root / "normalization.json", *split_files]
    digest = hashlib.sha256()
    for path in files:
        name = Path(path).relative_to(root).as_posix()
        digest.update(f"{name}\0{Path(path).stat().st_size}\0".encode())
        with open(path, "rb") as handle:
            for block in iter(lambda h=handle: h.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def model_batch(
    batch: dict[str, torch.Tensor],
    relation_slots: list[int],
    device: torch.device | str = "cpu",
) -> dict[str, torch.Tensor]:
    """A dataset batch on ``device`` with relations cut to the model's slots."""
    index = torch.as_tensor(relation_slots, dtype=torch.long)
    out = {}
    for key, value in batch.items():
        if key.endswith("_relations"):
            value = value.index_select(-1, index)
        out[key] = value.to(device, non_blocking=True)
    return out


def _stats(values: np.ndarray, floor: float = 1e-6) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        width = values.shape[-1]
        return {"mean": [0.0] * width, "std": [1.0] * width, "count": 0}
    return {
        "mean": values.mean(0).tolist(),
        "std": np.maximum(values.std(0), floor).tolist(),
        "count": int(len(values)),
    }


def training_statistics(
    split,
    normalization: dict,
    schema: GraphSchema,
    relation_slots: list[int],
    history: int,
    future: int,
    chunk: int = 8192,
) -> dict:
    """Normalisation statistics of the world model, from a TRAINING DatasetSplit.

    ``action`` and ``future_translation_mm`` come from normalization.json as they
    are; computed here: ``history_translation_mm`` (translations of X_t^-1 X_{t-j},
    j >= 1, real history entries, mm), ``attributes`` (present nodes),
    ``pair_features`` (pairs with both nodes present) and, for the relation loss,
    ``relation_positive_rate`` over the model's slots whose two nodes are present.
    """
    translations = []
    for start in range(0, len(split), chunk):
        index = np.arange(start, min(start + chunk, len(split)))
        arrays = assemble_samples(split, index, history, future, graphs=False)
        X_t = arrays["current_pose"]
        R_T = np.swapaxes(X_t[:, :3, :3], 1, 2)
        p = arrays["history_poses"][:, :-1, :3, 3] - X_t[:, None, :3, 3]
        relative = np.einsum("nij,nhj->nhi", R_T, p) * 1e3  # (n, H - 1, 3) mm
        translations.append(relative[arrays["history_mask"][:, :-1]])
    presence = np.asarray(split.presence).astype(bool)  # (W, N)
    attributes = np.asarray(split.attributes)  # (W, N, A)
    pairs = np.asarray(schema.pairs)
    both = presence[:, pairs[:, 0]] & presence[:, pairs[:, 1]]  # (W, P)
    triplets = np.asarray(schema.triplet_indices)[relation_slots]  # (R, 3)
    visible = presence[:, triplets[:, 0]] & presence[:, triplets[:, 2]]  # (W, R)
    relations = np.asarray(split.relations)[:, relation_slots].astype(bool)
    seen = int(visible.sum())
    return {
        "action": {k: normalization["action"][k] for k in ("mean", "std")},
        "future_translation_mm": {
            k: normalization["future_translation_mm"][k] for k in ("mean", "std")
        },
        "history_translation_mm": _stats(
            np.concatenate(translations) if translations else np.zeros((0, 3))
        ),
        "attributes": _stats(attributes[presence]),
        "pair_features": _stats(np.asarray(split.pair_features)[both]),
        "relation_positive_rate": (
            float(relations[visible].sum() / seen) if seen else 0.0
        ),
        "relation_visible_slots": seen,
    }


def validation_split(
    split, patients: list[str], count: int, seed: int
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Sample indices (train, validation) of a training split, patient-disjoint.

    ``count`` training patients chosen by ``seed`` hold the validation samples.
    Returns (train indices, validation indices, validation patient names).
    """
    if count >= len(patients) and count > 0:
        raise DatasetMismatchError(
            f"{count} validation patients leave none of the {len(patients)} "
            "training patients to train on"
        )
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(patients), size=count, replace=False).tolist())
    patient_of_sample = np.asarray(split.trajectories)[
        np.asarray(split.samples)[:, 0], 2
    ]
    held_out = np.isin(patient_of_sample, chosen)
    return (
        np.flatnonzero(~held_out),
        np.flatnonzero(held_out),
        [patients[i] for i in chosen],
    )
