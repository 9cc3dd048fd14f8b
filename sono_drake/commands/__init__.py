"""One module per `sono-drake` subcommand (see sono_drake.cli), plus the argument
groups several of them share."""

from __future__ import annotations

import argparse


def add_label_map_arguments(parser: argparse.ArgumentParser) -> None:
    """PATH, --label-map and --ct: how a subcommand is given a label map."""
    parser.add_argument("path", help="label map (.nii/.nii.gz) or per-class folder")
    parser.add_argument(
        "--label-map",
        default="auto",
        help="totalsegmentator | cads | <path.yaml> | auto (default)",
    )
    parser.add_argument("--ct", default=None, help="CT image (HU) for the body mask")
