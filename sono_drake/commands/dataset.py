"""Build the SG-pose dataset from a cohort: target views, skin-constrained probe
trajectories, scene graphs at every waypoint, and samples (H history pairs, the
current action, the goal set, K futures), split patient-disjoint.

The cohort is a `sono-drake cohort` directory (cohort.json) or a directory of label
maps (*.nii.gz files, or sub-folders holding labels.nii.gz).  Real CT label maps
(TotalSegmentator `total`, CADS) work as they come: any orientation, cut at the
scan's ends (cut faces are not skin), organs missing.  A CT (`<patient>/ct.nii.gz`
or --ct-pattern) or a body mask (`<patient>/body.nii.gz`) beside the labels gives
the body mask, exactly as `anatomy-info --ct` does.  A patient that yields nothing
is reported with its reason and the build goes on.

Writes DIR/train/, DIR/test/ (arrays), DIR/manifest.json, DIR/normalization.json,
DIR/pictures/ and, last, DIR/summary.json.  Rerunning an interrupted build resumes
it; a patient whose inputs or settings changed is rebuilt.  Example:

  sono-drake dataset --cohort out/cohort --out out/dataset --workers 2 --seed 0

--backend ray [--ray-address ADDR] builds the patients on a Ray cluster instead
(docs/scaling.md); the dataset is byte-identical to the local build.
"""

from __future__ import annotations

import argparse

from sono_drake.commands import (
    add_backend_arguments,
    add_time_limit_argument,
    check_backend_arguments,
    time_limit,
)
from sono_drake.commands.outputs import check_cache_dir

# Seconds one patient may take (--time-limit): a synthetic patient takes 5-10 s
# of one core, a fine whole-body CT label map a few minutes.
PATIENT_TIME_LIMIT_S = 3600.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cohort", required=True, help="cohort directory")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: every CPU this process may use)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="random seed (>= 0; default 0)"
    )
    parser.add_argument(
        "--test-patients",
        type=int,
        default=4,
        help="held-out test patients, chosen by the seed (default 4)",
    )
    parser.add_argument(
        "--test-patient-ids",
        nargs="+",
        default=None,
        metavar="ID",
        help="the held-out test patients by id instead (e.g. new patients kept "
        "aside to validate planner settings); overrides --test-patients",
    )
    parser.add_argument(
        "--label-map",
        default="auto",
        help="label map for plain NIfTI cohorts (default auto)",
    )
    parser.add_argument(
        "--targets",
        nargs="+",
        default=["gallbladder", "pancreas"],
        help="target organs (default: gallbladder pancreas)",
    )
    parser.add_argument(
        "--starts-per-patient",
        type=int,
        default=16,
        help="start poses per patient (default 16)",
    )
    parser.add_argument(
        "--ct-pattern",
        default=None,
        help="CT file of each patient, relative to the cohort folder, with "
        "{patient} for the patient id (e.g. 'ct/{patient}.nii.gz'); default: "
        "<patient>/ct.nii.gz when present",
    )
    parser.add_argument(
        "--no-pictures", action="store_true", help="skip the per-patient PNGs"
    )
    parser.add_argument(
        "--cache-dir",
        default=None,
        help="cache for skin meshes (default: $SONO_DRAKE_CACHE, else "
        "~/.cache/sono_drake)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_time_limit_argument(parser, "patient", f"{PATIENT_TIME_LIMIT_S:g}")
    add_backend_arguments(parser)


def main(args: argparse.Namespace) -> int:
    check_backend_arguments(args)
    from dataclasses import replace

    from sono_drake.data.build import DatasetConfig, DatasetError, build_dataset
    from sono_drake.trajectories.paths import PathConfig

    for flag, value in (
        ("--workers", args.workers),
        # --test-patient-ids overrides the count.
        ("--test-patients", None if args.test_patient_ids else args.test_patients),
        ("--starts-per-patient", args.starts_per_patient),
    ):
        if value is not None and value < 1:
            raise DatasetError(f"{flag} must be >= 1, got {value}")
    if args.seed < 0:
        raise DatasetError(f"--seed must be >= 0, got {args.seed}")
    limit = time_limit(args, PATIENT_TIME_LIMIT_S)
    try:
        config = DatasetConfig(
            targets=tuple(args.targets),
            test_patients=args.test_patients,
            test_patient_ids=tuple(args.test_patient_ids or ()),
            seed=args.seed,
            paths=replace(PathConfig(), starts_per_patient=args.starts_per_patient),
            pictures=not args.no_pictures,
        )
    except ValueError as error:  # the values came from the command line
        raise DatasetError(str(error)) from None
    check_cache_dir(args.cache_dir, backend=args.backend)
    summary = build_dataset(
        args.cohort,
        args.out,
        config,
        workers=args.workers,
        label_map=args.label_map,
        cache_dir=args.cache_dir,
        ct_pattern=args.ct_pattern,
        backend=args.backend,
        ray_address=args.ray_address,
        time_limit=limit,
        progress=not args.no_progress,
    )
    samples = summary["samples"]
    print(
        f"{summary['patients']} patients, {summary['target_views']} target views, "
        f"{summary['trajectories']} trajectories, {summary['waypoints']} waypoints, "
        f"samples train {samples.get('train', 0)} / test {samples.get('test', 0)}; "
        f"tau {summary['tau']['tau']:.4f}; {summary['seconds']:.0f} s -> {args.out}"
    )
    per_trajectory = summary["waypoints_per_trajectory"]
    print(
        f"waypoints per trajectory mean {per_trajectory['mean']:.1f} / median "
        f"{per_trajectory['median']:.0f} / max {per_trajectory['max']}; steps "
        f"{summary['step_mm']['mean']:.2f} mm, {summary['step_deg']['mean']:.2f} deg "
        f"on average; relation slots {summary['relation_slots']['pruned']} of "
        f"{summary['relation_slots']['layout_size']}"
    )
    for entry in summary["failed_patients"]:
        print(f"warning: {entry['patient']} skipped: {entry['reason']}")
    rejected = {k: v for k, v in summary["rejected"].items() if v}
    if rejected:
        print("rejected by QC: " + ", ".join(f"{k} {v}" for k, v in rejected.items()))
    for entry in summary["targets_with_fewer_views"]:
        print(
            f"warning: {entry['patient']} {entry['organ']}: only {entry['views']} "
            "target views qualify"
        )
    return 0
