"""Write the synthetic cohort: one CADS-style NIfTI label map per patient.

Writes DIR/<patient>/labels.nii.gz (CADS global ids, RAS+, isotropic spacing),
DIR/<patient>/ground_truth.json (the generator's organ centres and parameters),
DIR/<patient>/record.json and, last, DIR/cohort.json (ids, seed, spacing, shape,
per-organ volumes).  Same seed -> identical files.  Run again into the same folder
(after an interruption, or with more --patients), it reuses the patients written
with the same seed, spacing and generator and writes the rest.  Example:

  sono-drake cohort --out out/cohort --patients 24 --seed 0
"""

from __future__ import annotations

import argparse
import time

from sono_drake.atomic import prepare_output_dir
from sono_drake.commands import add_time_limit_argument, time_limit
from sono_drake.errors import SonoDrakeError as UserError
from sono_drake.parallel import TaskTimedOut

# Seconds one patient may take (--time-limit): a 0.75 mm patient takes about a
# minute of one core.
PATIENT_TIME_LIMIT_S = 1800.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument(
        "--patients", type=int, default=24, help="number of patients (default 24)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="random seed (>= 0; default 0)"
    )
    parser.add_argument(
        "--spacing-mm",
        type=float,
        default=1.5,
        help="voxel size (mm, 0.75..5; default 1.5)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: every CPU this process may use)",
    )
    parser.add_argument(
        "--preview",
        action="store_true",
        help="also write DIR/<patient>/preview.png for each patient",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_time_limit_argument(
        parser,
        "patient",
        f"{PATIENT_TIME_LIMIT_S:g}",
        then="and the cohort with it, naming the patient",
    )


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sono_drake.anatomy.synthetic import (
        MAX_SPACING_MM,
        MIN_SPACING_MM,
        write_cohort,
    )

    if args.patients < 1:
        raise UserError(f"--patients must be >= 1, got {args.patients}")
    if not MIN_SPACING_MM <= args.spacing_mm <= MAX_SPACING_MM:
        raise UserError(
            f"--spacing-mm must lie in {MIN_SPACING_MM:g}..{MAX_SPACING_MM:g}, "
            f"got {args.spacing_mm:g}"
        )
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    limit = time_limit(args, PATIENT_TIME_LIMIT_S)
    prepare_output_dir(args.out, "--out folder")
    start = time.perf_counter()
    try:
        cohort = write_cohort(
            args.out,
            args.patients,
            args.seed,
            args.spacing_mm,
            args.workers,
            time_limit=limit,
            progress=not args.no_progress,
        )
    except TaskTimedOut as error:
        raise UserError(f"{error} (--time-limit)") from None
    seconds = time.perf_counter() - start
    print(f"wrote {len(cohort['patients'])} patients to {args.out} in {seconds:.1f} s")
    if args.preview:
        from sono_drake.anatomy.nifti import load_label_volume
        from sono_drake.anatomy.preview import write_preview

        for record in cohort["patients"]:
            volume = load_label_volume(Path(args.out) / record["labels"], "cads")
            write_preview(volume, Path(args.out) / record["id"] / "preview.png")
        print(f"wrote previews to {args.out}/<patient>/preview.png")
    return 0
