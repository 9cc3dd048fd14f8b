"""Scene-graph prediction accuracy of a checkpoint on a dataset's test patients,
the paper's Table I protocol (sono_drake/evaluation/prediction.py pins every
definition): an initial chunk (n = 1, 3, 5, 10) from the reference history and the
trajectory action, one recursive extension (n = 11..20) from the model's own
predictions; references sensed at the predicted pose (a) and the trajectory's true
graph (b); node-visibility F1, relation F1 (strict and co-visible), bbox mIoU, with
the copy-last baseline on the same samples.

Writes DIR/prediction.json, DIR/prediction_per_patient.json, DIR/prediction.md
(beside the paper's numbers) and DIR/prediction.png.  Any dataset built with the
checkpoint's sensing config is evaluable (a new cohort included).  Example:

  sono-drake eval-prediction --checkpoint models/checkpoints/small \\
      --dataset out/dataset --out out/prediction --threads 2
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint folder (default: the shipped models/checkpoints/small)",
    )
    parser.add_argument("--dataset", required=True, help="SG-pose dataset folder")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument(
        "--max-samples",
        type=int,
        default=None,
        help="evaluate a seeded subset of at most this many samples per target",
    )
    parser.add_argument("--batch-size", type=int, default=128, help="default 128")
    parser.add_argument("--seed", type=int, default=0, help="subset seed (default 0)")
    parser.add_argument(
        "--cache-dir",
        default=None,
        help="skin-mesh cache (default: $SONO_DRAKE_CACHE, else ~/.cache/sono_drake)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from sono_drake.evaluation.prediction import (
        PredictionEvalError,
        evaluate_prediction,
    )

    for name in ("threads", "max_samples", "batch_size"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise PredictionEvalError(f"--{name.replace('_', '-')} must be >= 1")
    if args.seed < 0:
        raise PredictionEvalError(f"--seed must be >= 0, got {args.seed}")
    from sono_drake.commands.outputs import check_cache_dir
    from sono_drake.learning.checkpoint import shipped_checkpoint_dir

    check_cache_dir(args.cache_dir)
    result = evaluate_prediction(
        args.checkpoint or shipped_checkpoint_dir(),
        args.dataset,
        args.out,
        threads=args.threads,
        batch_size=args.batch_size,
        max_samples=args.max_samples,
        seed=args.seed,
        cache_dir=args.cache_dir,
        progress=not args.no_progress,
    )
    for target, phases in result["model"].items():
        last = max(phases["recursive"], key=int)
        model = phases["recursive"][last]["predicted_pose"]
        baseline = result["copy_last"][target]["recursive"][last]["predicted_pose"]

        def cell(entry: dict, key: str) -> str:  # None: undefined on these samples
            return "-" if entry.get(key) is None else f"{entry[key]:.1f}"

        print(
            f"{target} n={last} (reference at predicted pose): node F1 "
            f"{cell(model, 'node_f1')} (copy-last {cell(baseline, 'node_f1')}), "
            f"relation F1 co-visible {cell(model, 'relation_f1_covisible')} "
            f"({cell(baseline, 'relation_f1_covisible')}), bbox mIoU "
            f"{cell(model, 'bbox_miou')} ({cell(baseline, 'bbox_miou')}); "
            f"{model['n']} samples"
        )
    print(f"-> {args.out}/prediction.md")
    return 0
