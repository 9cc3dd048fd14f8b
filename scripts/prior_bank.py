"""Add the retrieval prior's bank to a checkpoint trained before it was written.

The Drake loop's retrieval prior (scenario ``navigation.prior: retrieval``,
sono_drake/planning/prior_bank.py) reads ``prior_bank.npz`` beside the
checkpoint's model.json.  ``sono-drake train`` and ``finetune`` write it; for an
older checkpoint this script builds it from the dataset the checkpoint was
trained on (its training patients and tau must match the checkpoint's record) and
prints where each target's atlas and retrieval priors lie for the dataset's test
patients (mm, frame C), with the distance of each to the nearest target view.

  python scripts/prior_bank.py out/dataset out/model

An existing prior_bank.npz is replaced only with --force.  The shipped
checkpoint's bank is part of the repository: with --force into
models/checkpoints/small it is rewritten: give it the dataset that checkpoint
was trained on.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="the checkpoint's dataset folder")
    parser.add_argument("checkpoint", type=Path, help="checkpoint folder")
    parser.add_argument(
        "--force", action="store_true", help="replace an existing prior_bank.npz"
    )
    args = parser.parse_args(argv)

    from sono_drake.data.store import DatasetSplit, dataset_sensing, read_manifest
    from sono_drake.errors import SonoDrakeError
    from sono_drake.graph.anatomy_graph import GraphBatch
    from sono_drake.planning.patient_setup import target_priors
    from sono_drake.planning.prior_bank import BANK_FILE, GRAPH_KEYS, build_prior_bank

    info_path = args.checkpoint / "model.json"
    if not info_path.is_file():
        parser.error(f"{args.checkpoint} is not a checkpoint (no model.json)")
    bank_path = args.checkpoint / BANK_FILE
    if bank_path.exists() and not args.force:
        parser.error(f"{bank_path} exists; give --force to replace it")
    try:
        record = (json.loads(info_path.read_text()).get("provenance") or {}).get(
            "navigation", {}
        )
    except (OSError, ValueError, AttributeError) as error:
        parser.error(f"{info_path}: not a readable model record ({error})")
    try:
        manifest = read_manifest(args.dataset)
        train = DatasetSplit(args.dataset, "train")
        test = DatasetSplit(args.dataset, "test")
    except (OSError, KeyError, SonoDrakeError) as error:
        parser.error(f"{args.dataset}: {error}")
    mine = list(manifest["splits"]["train"]["patients"])
    if record.get("train_patients") not in (None, mine) or (
        "tau" in record and abs(float(record["tau"]) - manifest["tau"]["tau"]) > 1e-9
    ):
        parser.error(
            f"{args.checkpoint} was not trained on {args.dataset} (its "
            "training patients or tau differ)"
        )
    schema = dataset_sensing(manifest).schema
    bank = build_prior_bank(train, float(manifest["tau"]["tau"]), schema)
    path = bank.save(bank_path)
    print(f"{len(bank)} waypoints -> {path} ({path.stat().st_size / 1e6:.2f} MB)")

    targets = list(manifest["targets"])
    atlas = target_priors(train, manifest)
    patients = manifest["splits"]["test"]["patients"]
    print("test patient | target | atlas prior: error | retrieval prior: error (mm)")
    for g in range(len(test.goal_mask)):
        mask = np.asarray(test.goal_mask[g], bool)
        if not mask.any():
            continue
        goals = GraphBatch(
            *[np.asarray(getattr(test, f"goal_{k}")[g])[mask] for k in GRAPH_KEYS],
            schema=schema,
        )
        views = np.asarray(test.goal_poses[g])[mask][:, :3, 3]
        target = targets[g % len(targets)]
        row = [patients[g // len(targets)], target]
        for prior in (atlas.get(target), bank.prior(goals)):
            if prior is None:
                row.append("-")
                continue
            error = 1e3 * np.linalg.norm(views - prior, axis=1).min()
            row.append(f"{np.round(1e3 * prior).astype(int).tolist()}: {error:.1f}")
        print(" | ".join(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
