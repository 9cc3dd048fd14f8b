"""Report the schema nodes of a label map.

Per node: voxel count, volume (ml), centroid in B (mm) and bounding box (mm: its
extent in the table, its corners with --json), plus the volume's shape, spacing,
orientation on disk, where its body mask came from and any file the loader left
out (with the reason).  PATH is a multi-label NIfTI file or
a folder of per-class masks (TotalSegmentator output).  Absent nodes are listed with
0 voxels.  Example:

  sono-drake anatomy-info out/cohort/patient_000/labels.nii.gz --json
"""

from __future__ import annotations

import argparse
import json

from sono_drake.commands import add_label_map_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_label_map_arguments(parser)
    parser.add_argument(
        "--json", action="store_true", help="print JSON instead of a table"
    )


def anatomy_report(volume) -> dict:
    """The anatomy-info JSON document of a LabelVolume (mm, B frame)."""
    per_voxel_ml = volume.voxel_volume * 1e6
    counts = volume.node_voxel_counts()
    nodes = {}
    for name in volume.node_names:
        entry = {
            "voxels": counts[name],
            "volume_ml": round(counts[name] * per_voxel_ml, 3),
        }
        if counts[name]:
            centroid = volume.node_centroid_B(name) * 1e3
            lo, hi = volume.node_bbox_B(name)
            entry["centroid_mm"] = [round(float(v), 3) for v in centroid]
            entry["bbox_mm"] = [
                [round(float(v), 3) for v in lo * 1e3],
                [round(float(v), 3) for v in hi * 1e3],
            ]
        else:
            entry["centroid_mm"] = None
            entry["bbox_mm"] = None
        nodes[name] = entry
    return {
        "source": volume.meta.get("source"),
        "label_map": volume.meta.get("label_map"),
        "shape": list(volume.shape),
        "spacing_mm": [round(float(s) * 1e3, 6) for s in volume.spacing],
        "orientation": volume.meta.get("orientation_on_disk"),
        "body_source": volume.meta.get("body_source"),
        "body_voxels": int(volume.body.sum()),
        "ignored_files": list(volume.meta.get("ignored_files", [])),
        "nodes": nodes,
    }


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from sono_drake.anatomy.nifti import load_label_volume

    volume = load_label_volume(args.path, args.label_map, args.ct, args.body)
    report = anatomy_report(volume)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"{report['source']}  ({report['label_map']} label map)")
    print(
        f"shape {report['shape']}  spacing {report['spacing_mm']} mm  "
        f"orientation on disk {report['orientation']}  body: {report['body_source']}"
    )
    for line in report["ignored_files"]:
        print(f"left out: {line}")
    print(
        f"{'node':12s} {'voxels':>9s} {'ml':>9s}   centroid_mm (x, y, z)"
        f"{'':10s}bbox extent_mm (x, y, z)"
    )
    for name, entry in report["nodes"].items():
        centroid = entry["centroid_mm"]
        if centroid is None:
            text = "absent"
        else:
            # The corners are voxel centres: the box spans a voxel more.
            lo, hi = (np.asarray(corner) for corner in entry["bbox_mm"])
            extent = hi - lo + np.asarray(report["spacing_mm"])
            text = (
                "("
                + ", ".join(f"{v:7.1f}" for v in centroid)
                + ")   ("
                + ", ".join(f"{v:6.1f}" for v in extent)
                + ")"
            )
        print(f"{name:12s} {entry['voxels']:9d} {entry['volume_ml']:9.1f}   {text}")
    return 0
