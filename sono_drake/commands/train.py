"""Train the scene-graph world model on an SG-pose dataset.

Validates each epoch on a patient-disjoint subset of the TRAINING patients (the
test patients are never read), writes DIR/model.safetensors + DIR/model.json (the
checkpoint), DIR/log.csv, DIR/log.json and DIR/loss_<term>.png, and keeps
DIR/train_state.* so that running the same command again after an interruption
resumes after the last finished epoch, to the same result.  Uses a GPU when
present; bf16 autocast on GPUs and on CPUs with AMX.  Runs unchanged under
`torchrun --nproc_per_node N` (DistributedDataParallel; rank 0 writes).  Example:

  sono-drake train --dataset out/dataset --out out/model --preset small --threads 2
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sono_drake.learning.config import PRESETS, TRAIN_PRESETS

    parser.add_argument("--dataset", required=True, help="SG-pose dataset directory")
    parser.add_argument("--out", required=True, help="checkpoint and log directory")
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="small",
        help="model size (default small; tiny is for smoke tests)",
    )

    def by_preset(key: str) -> str:
        return ", ".join(
            f"{name} {values[key]:g}" for name, values in sorted(TRAIN_PRESETS.items())
        )

    parser.add_argument(
        "--epochs",
        type=int,
        default=None,
        help=f"default: the preset's ({by_preset('epochs')})",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help=f"global batch (default: the preset's, {by_preset('batch_size')})",
    )
    parser.add_argument(
        "--lr",
        type=float,
        default=None,
        help="peak learning rate (default: the preset's, "
        f"{by_preset('learning_rate')})",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto", help="default auto"
    )
    parser.add_argument(
        "--precision",
        choices=("auto", "bf16", "fp32"),
        default="auto",
        help="auto (default): bf16 autocast on GPUs and AMX CPUs, else fp32",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--validation-patients",
        type=int,
        default=None,
        help="training patients held out for validation (default 15%%, >= 1)",
    )
    parser.add_argument(
        "--max-train-samples",
        type=int,
        default=None,
        help="train on a seeded subset of this many samples (smoke runs)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


# The TrainConfig fields a flag sets.
_TRAIN_FIELDS = (
    "epochs",
    "batch_size",
    "learning_rate",
    "seed",
    "validation_patients",
    "max_train_samples",
)


def main(args: argparse.Namespace) -> int:
    from sono_drake.atomic import output_dir
    from sono_drake.learning.train import train, train_config_from_args

    try:
        config = train_config_from_args(
            args.preset,
            epochs=args.epochs,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            seed=args.seed,
            validation_patients=args.validation_patients,
            max_train_samples=args.max_train_samples,
        )
    except ValueError as error:
        from sono_drake.commands import field_flags, flag_words
        from sono_drake.learning.train import TrainingError

        flags = field_flags("TrainConfig", _TRAIN_FIELDS, {"learning_rate": "--lr"})
        raise TrainingError(flag_words(str(error), flags)) from None
    with output_dir(args.out, "training output folder"):
        row = train(
            args.dataset,
            args.out,
            preset=args.preset,
            config=config,
            device=args.device,
            precision=args.precision,
            threads=args.threads,
            progress=not args.no_progress,
        )
    if row:
        print(
            f"epoch {row['epoch']}: train loss {row['train_total']:.4f}, validation "
            f"{row['val_total']:.4f}; {row['seconds']:.0f} s -> {args.out}"
        )
    return 0
