"""Fine-tune a trained world model on its own rollouts (the planner's use of it).

The planner conditions the model's second and later chunks on the model's own
predictions; ordinary training conditions every sample on observed history.  This
runs each training sample for CHUNKS chunks, conditioning chunk c + 1 on the
model's own decoded chunk c (exactly as the planner does) and scoring it against
the ground truth with pose targets relative to the model's own predicted pose.
Only the dataset's training split is read.  Writes a complete checkpoint folder
(model.json + model.safetensors, the input's records plus
provenance.rollout_finetune), finetune_log.csv, finetune_log.json and
loss_chunks.png; nothing is written before the last step.  The shipped checkpoint
is two fine-tunes of the 5-epoch `sono-drake train` checkpoint: the defaults',
then the same recipe at half the learning rate with another seed (both recorded
in its model.json, provenance.rollout_finetune):

  sono-drake finetune --checkpoint DIR --dataset out/dataset --out out/model_ft \\
      --threads 2
  sono-drake finetune --checkpoint out/model_ft --dataset out/dataset \\
      --out out/model_ft2 --lr 1e-4 --seed 1 --threads 2

--history-noise P corrupts each sample's observed history (not its goals, not its
targets) with the perception-noise model of `eval-navigation --observation-noise`
at a level drawn uniformly in [0, P] per sample, so the model learns to predict
the true future from noisy observations.  1,000 steps at P = 0.3 from the
shipped checkpoint did not make the planner more robust to that noise
(docs/results/navigation_noise_robustness.md).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sono_drake.learning.finetune import SCHEDULES, FinetuneConfig

    default = FinetuneConfig()
    parser.add_argument(
        "--checkpoint", required=True, help="trained checkpoint folder to start from"
    )
    parser.add_argument(
        "--dataset", required=True, help="the SG-pose dataset it was trained on"
    )
    parser.add_argument("--out", required=True, help="folder of the new checkpoint")
    parser.add_argument(
        "--steps", type=int, default=default.steps, help=f"default {default.steps}"
    )
    parser.add_argument(
        "--chunks",
        type=int,
        default=default.chunks,
        help=f"chunks per sample, >= 2 (default {default.chunks})",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=default.batch_size,
        help=f"default {default.batch_size}",
    )
    parser.add_argument(
        "--lr",
        type=float,
        default=default.learning_rate,
        help=f"peak learning rate (default {default.learning_rate:g})",
    )
    parser.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default=default.schedule,
        help=f"learning-rate schedule (default {default.schedule}: decays to 0)",
    )
    parser.add_argument(
        "--history-noise",
        type=float,
        default=default.history_noise,
        metavar="P",
        help="train on noisy observed histories: each sample's history graphs get "
        "the perception-noise model of eval-navigation --observation-noise at a "
        "level drawn uniformly in [0, P] (goals and targets stay exact; default 0: "
        "none)",
    )
    parser.add_argument("--seed", type=int, default=default.seed, help="default 0")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


# The FinetuneConfig fields a flag sets.
_FINETUNE_FIELDS = (
    "steps",
    "chunks",
    "batch_size",
    "learning_rate",
    "schedule",
    "seed",
    "history_noise",
)


def main(args: argparse.Namespace) -> int:
    from sono_drake.atomic import output_dir
    from sono_drake.commands import field_flags, flag_words
    from sono_drake.learning.finetune import (
        FinetuneConfig,
        FinetuneError,
        finetune_rollout,
    )

    try:
        config = FinetuneConfig(
            steps=args.steps,
            chunks=args.chunks,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            schedule=args.schedule,
            seed=args.seed,
            history_noise=args.history_noise,
        )
    except FinetuneError as error:
        flags = field_flags(
            "FinetuneConfig", _FINETUNE_FIELDS, {"learning_rate": "--lr"}
        )
        raise FinetuneError(flag_words(str(error), flags)) from None
    with output_dir(args.out, "fine-tune output folder"):
        finetune_rollout(
            args.checkpoint,
            args.dataset,
            args.out,
            config,
            threads=args.threads,
            progress=not args.no_progress,
        )
    return 0
