"""Axial, sagittal and coronal slices through the target organs, with a colour
legend, and the skin surface seen from the front, as one PNG.  Works on synthetic
and real label maps.  --out must name a .png file; it is written last, atomically.
Example:

  sono-drake anatomy-preview out/cohort/patient_000/labels.nii.gz --out preview.png
"""

from __future__ import annotations

import argparse

from sono_drake.commands import add_label_map_arguments
from sono_drake.commands.outputs import check_output_file
from sono_drake.errors import SonoDrakeError as UserError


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
    from sono_drake.anatomy.label_maps import DEFAULT_NODE_NAMES
    from sono_drake.anatomy.nifti import load_label_volume
    from sono_drake.anatomy.preview import write_preview

    check_output_file(args.out, "--out", suffix=".png")
    unknown = [t for t in args.targets if t not in DEFAULT_NODE_NAMES]
    if unknown:
        raise UserError(
            f"unknown target node(s) {', '.join(unknown)}; "
            f"nodes are {', '.join(DEFAULT_NODE_NAMES)}"
        )
    volume = load_label_volume(args.path, args.label_map, args.ct, args.body)
    write_preview(volume, args.out, tuple(args.targets))
    print(f"wrote {args.out}")
    return 0
