"""The anatomical scene graph at one probe pose: a PNG and the SG JSON.

Renders the sector label image the probe sees at the pose, each present node's bbox
and centroid, and the relation list; ``--json`` writes the AnatomyGraph as JSON.

The pose X_BP places the probe frame P in the label map's RAS+ frame B:
  --pose X Y Z RX RY RZ   translation of the face centre in mm, then roll, pitch, yaw
                          in degrees about the FIXED x, y, z axes of B (Drake's
                          RollPitchYaw: R = Rz(yaw) Ry(pitch) Rx(roll)).  The beam is
                          +z_P; e.g. RX = 90 points the beam along -y_B (posterior),
                          the usual anterior-abdomen view with x_P along +x_B.
  --pose-json FILE        {"X_BP": 4x4 (metres)} or {"xyz_mm": [..], "rpy_deg": [..]}

Example:
  sono-drake view --volume labels.nii.gz --pose 40 120 950 90 0 0 --out view.png \\
      --json sg.json --bmode
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from sono_drake.cli import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--volume", required=True, help="label map (.nii/.nii.gz/dir)")
    parser.add_argument(
        "--label-map",
        default="auto",
        help="auto (default), totalsegmentator, cads or a label-map YAML file",
    )
    pose = parser.add_mutually_exclusive_group(required=True)
    pose.add_argument(
        "--pose",
        nargs=6,
        type=float,
        metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
        help="probe pose: x y z (mm) and roll pitch yaw (deg, fixed axes)",
    )
    pose.add_argument("--pose-json", help="JSON file with X_BP or xyz_mm + rpy_deg")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--json", help="write the scene graph JSON here")
    parser.add_argument(
        "--bmode", action="store_true", help="add a B-mode-like panel (figures only)"
    )
    parser.add_argument("--seed", type=int, default=0, help="speckle seed (--bmode)")
    parser.add_argument("--depth-mm", type=float, default=160.0, help="imaging depth")
    parser.add_argument(
        "--sector-angle-deg", type=float, default=70.0, help="sector opening angle"
    )
    parser.add_argument(
        "--radius-mm", type=float, default=46.0, help="probe radius of curvature"
    )


def _read_pose(args) -> np.ndarray:
    from sono_drake.imaging.poses import as_pose_batch, pose_from_xyz_mm_rpy_deg

    if args.pose is not None:
        values = np.asarray(args.pose, dtype=float)
        if not np.all(np.isfinite(values)):
            raise UserError("--pose values must be finite numbers")
        X_BP = pose_from_xyz_mm_rpy_deg(values[:3], values[3:])
    else:
        path = Path(args.pose_json)
        if not path.is_file():
            raise UserError(f"pose file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise UserError(f"{path}: not valid JSON ({error})") from None
        if isinstance(data, dict) and "X_BP" in data:
            X_BP = np.asarray(data["X_BP"], dtype=float)
        elif isinstance(data, dict) and "xyz_mm" in data and "rpy_deg" in data:
            X_BP = pose_from_xyz_mm_rpy_deg(data["xyz_mm"], data["rpy_deg"])
        else:
            raise UserError(f"{path}: expected {{'X_BP': 4x4}} or xyz_mm + rpy_deg")
    try:
        return as_pose_batch(X_BP)[0]
    except ValueError as error:
        raise UserError(f"bad pose: {error}") from None


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    tmp.write_text(text)
    tmp.replace(path)


def main(args: argparse.Namespace) -> int:
    from sono_drake.anatomy.nifti import load_label_volume
    from sono_drake.graph.extract import GraphExtractor
    from sono_drake.graph.schema import GraphSchema
    from sono_drake.imaging.probe import ConvexProbe
    from sono_drake.imaging.render import bmode_like, render_view
    from sono_drake.imaging.slicing import slice_body_mask

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise UserError(f"--out must be a .png file, got {out}")
    for target in [out] + ([Path(args.json)] if args.json else []):
        if not target.parent.is_dir():
            raise UserError(f"output folder does not exist: {target.parent}")
    X_BP = _read_pose(args)
    probe = ConvexProbe(
        radius_m=args.radius_mm * 1e-3,
        sector_angle_deg=args.sector_angle_deg,
        depth_m=args.depth_mm * 1e-3,
    )
    volume = load_label_volume(args.volume, label_map=args.label_map)
    extractor = GraphExtractor(GraphSchema(node_names=volume.node_names), probe)
    graphs, images = extractor.extract_at_poses(volume, X_BP, return_images=True)
    graph, image = graphs.graph(0), images[0]
    body = slice_body_mask(volume, X_BP, probe)[0]
    bmode = None
    if args.bmode:
        bmode = bmode_like(image, volume.node_names, probe, body, seed=args.seed)
    xyz = X_BP[:3, 3] * 1e3
    title = f"probe at ({xyz[0]:.0f}, {xyz[1]:.0f}, {xyz[2]:.0f}) mm in B"
    # JSON first: the PNG is the last file written, so a complete PNG means success.
    if args.json:
        payload = graph.to_json_dict()
        payload["X_BP"] = X_BP.tolist()
        payload["probe"] = probe.to_dict()
        payload["extraction"] = extractor.config.to_dict()
        _write_text(Path(args.json), json.dumps(payload, indent=2))
    render_view(out, image, graph, probe, bmode=bmode, title=title, body_mask=body)
    present = ", ".join(graph.present_nodes()) or "none"
    print(f"present: {present}; {len(graph.relation_triplets())} relations")
    print(f"wrote {out}" + (f" and {args.json}" if args.json else ""))
    return 0
