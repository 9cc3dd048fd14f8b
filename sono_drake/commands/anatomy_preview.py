"""Axial, sagittal and coronal slices through the target organs, with a colour
legend, and the skin surface seen from the front, as one PNG.  Works on synthetic
and real label maps.  Example:

  sono-drake anatomy-preview out/cohort/patient_000/labels.nii.gz --out preview.png
"""

from __future__ import annotations

import argparse

from sono_drake.commands import add_label_map_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_label_map_arguments(parser)
    parser.add_argument("--out", required=True, help="output PNG")
    parser.add_argument(
        "--targets",
        nargs="+",
        default=["gallbladder", "pancreas"],
        help="nodes to slice through (default: gallbladder pancreas)",
    )


def main(args: argparse.Namespace) -> int:
    from sono_drake.anatomy.nifti import load_label_volume
    from sono_drake.anatomy.preview import write_preview

    volume = load_label_volume(args.path, args.label_map, args.ct)
    unknown = [t for t in args.targets if t not in volume.node_names]
    if unknown:
        raise ValueError(f"unknown target node(s): {', '.join(unknown)}")
    write_preview(volume, args.out, tuple(args.targets))
    print(f"wrote {args.out}")
    return 0
