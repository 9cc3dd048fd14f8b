"""Build the SG-pose dataset from a cohort: target views, skin-constrained probe
trajectories, scene graphs at every waypoint, and samples (H history pairs, the
current action, the goal set, K futures), split patient-disjoint.

The cohort is a `sono-drake cohort` directory (cohort.json) or a directory of label
maps (*.nii.gz files, or sub-folders holding labels.nii.gz).  Writes DIR/train/,
DIR/test/ (arrays), DIR/manifest.json, DIR/normalization.json, DIR/pictures/ and,
last, DIR/summary.json.  Rerunning an interrupted build resumes it.  Example:

  sono-drake dataset --cohort out/cohort --out out/dataset --workers 2 --seed 0
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cohort", required=True, help="cohort directory")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: all cores)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument(
        "--test-patients",
        type=int,
        default=4,
        help="held-out test patients (default 4)",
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
        default=14,
        help="start poses per patient (default 14)",
    )
    parser.add_argument(
        "--no-pictures", action="store_true", help="skip the per-patient PNGs"
    )
    parser.add_argument(
        "--cache-dir",
        default=None,
        help="cache for skin meshes (default $SONO_DRAKE_CACHE)",
    )


def main(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from sono_drake.data.build import DatasetConfig, build_dataset
    from sono_drake.trajectories.paths import PathConfig

    config = DatasetConfig(
        targets=tuple(args.targets),
        test_patients=args.test_patients,
        seed=args.seed,
        paths=replace(PathConfig(), starts_per_patient=args.starts_per_patient),
        pictures=not args.no_pictures,
    )
    summary = build_dataset(
        args.cohort,
        args.out,
        config,
        workers=args.workers,
        label_map=args.label_map,
        cache_dir=args.cache_dir,
    )
    samples = summary["samples"]
    print(
        f"{summary['patients']} patients, {summary['target_views']} target views, "
        f"{summary['trajectories']} trajectories, {summary['waypoints']} waypoints, "
        f"samples train {samples.get('train', 0)} / test {samples.get('test', 0)}; "
        f"tau {summary['tau']['tau']:.4f}; {summary['seconds']:.0f} s -> {args.out}"
    )
    rejected = {k: v for k, v in summary["rejected"].items() if v}
    if rejected:
        print("rejected by QC: " + ", ".join(f"{k} {v}" for k, v in rejected.items()))
    for entry in summary["targets_with_fewer_views"]:
        print(
            f"warning: {entry['patient']} {entry['organ']}: only {entry['views']} "
            "target views qualify"
        )
    return 0
