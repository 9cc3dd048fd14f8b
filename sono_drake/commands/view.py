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

Pose check (before anything is written).  Let s be the distance from the face centre
(the origin of P) to the nearest body voxel of the label map (negative inside the
body; the body mask as `sono-drake anatomy-info` reports it, from --body or --ct
when given):
  s > --max-outside-mm (default 50 mm)   refused: one error line, exit 2 (catches
                                         poses in the wrong unit or frame);
  |s| > 5 mm                             warning on stderr: the probe does not
                                         touch the skin;
  beam more than 90 deg from the inward skin normal, s >= -5 mm
                                         warning on stderr: the probe faces away
                                         from the skin.
A warning does not stop the command: the scene graph of such a pose is still drawn.

Example:
  sono-drake view --volume out/cohort/patient_000/labels.nii.gz \\
      --pose 40 106 0 90 0 0 --out view.png --json sg.json --bmode
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sono_drake.cli import UserError
from sono_drake.commands.outputs import check_output_file

# Pose check (module docstring): the face centre may lie at most this far outside
# the body (default of --max-outside-mm), and within this distance of the skin
# counts as touching it.
MAX_OUTSIDE_BODY_MM = 50.0
CONTACT_TOLERANCE_MM = 5.0
# The beam may make at most this angle with the inward skin normal.
MAX_BEAM_ANGLE_DEG = 90.0
# Added to the refusal when the body mask is the hull of the labels: with an
# organ-only map (no skin layer labelled) that lies inside the real skin.
_BODY_HINT = {
    "hull of labelled tissue": (
        "; the body mask is the hull of the labelled tissue: with an organ-only "
        "label map give --ct"
    )
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--volume", required=True, help="label map (.nii/.nii.gz/dir)")
    parser.add_argument(
        "--label-map",
        default="auto",
        help="auto (default), totalsegmentator, cads or a label-map YAML file",
    )
    parser.add_argument(
        "--ct",
        default=None,
        help="CT image (HU) on the label map's grid, for the body mask (skin)",
    )
    parser.add_argument(
        "--body",
        default=None,
        help="body (skin) mask file on the label map's grid: the dataset's "
        "body.nii.gz beside a patient's labels, so the view sees the skin the "
        "dataset saw (before --ct; default: none)",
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
    parser.add_argument(
        "--seed", type=int, default=0, help="speckle seed (--bmode; default 0)"
    )
    parser.add_argument(
        "--depth-mm", type=float, default=160.0, help="imaging depth (default 160)"
    )
    parser.add_argument(
        "--sector-angle-deg",
        type=float,
        default=70.0,
        help="sector opening angle (default 70)",
    )
    parser.add_argument(
        "--radius-mm",
        type=float,
        default=46.0,
        help="probe radius of curvature (default 46)",
    )
    parser.add_argument(
        "--sensing",
        default=None,
        help="take probe, graph schema and extraction thresholds from a dataset or "
        "checkpoint folder (its manifest.json / model.json), exactly as it was "
        "sensed; overrides --depth-mm, --sector-angle-deg and --radius-mm",
    )
    parser.add_argument(
        "--max-outside-mm",
        type=float,
        default=MAX_OUTSIDE_BODY_MM,
        help="refuse poses whose face centre lies farther than this outside the "
        f"body (default {MAX_OUTSIDE_BODY_MM:g} mm)",
    )


def _numbers(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A finite float array of ``shape`` from JSON, or one UserError line."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = None
    if array is None or array.shape != shape:
        size = " x ".join(str(n) for n in shape)
        raise UserError(f"{what} must be {size} numbers")
    if not np.all(np.isfinite(array)):
        raise UserError(f"{what} values must be finite numbers")
    return array


def _read_pose(args) -> np.ndarray:
    from sono_drake.imaging.poses import as_pose_batch, pose_from_xyz_mm_rpy_deg

    if args.pose is not None:
        values = np.asarray(args.pose, dtype=float)
        if not np.all(np.isfinite(values)):
            raise UserError("--pose values must be finite numbers")
        X_BP = pose_from_xyz_mm_rpy_deg(values[:3], values[3:])
    else:
        path = Path(args.pose_json)
        if path.is_dir():
            raise UserError(f"pose file {path} is a folder, not a JSON file")
        if not path.is_file():
            raise UserError(f"pose file not found: {path}")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except OSError as error:
            raise UserError(f"cannot read pose file {path}: {error.strerror}") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise UserError(f"{path}: not valid JSON ({error})") from None
        if isinstance(data, dict) and "X_BP" in data:
            X_BP = _numbers(data["X_BP"], (4, 4), f"{path}: X_BP")
        elif isinstance(data, dict) and "xyz_mm" in data and "rpy_deg" in data:
            X_BP = pose_from_xyz_mm_rpy_deg(
                _numbers(data["xyz_mm"], (3,), f"{path}: xyz_mm"),
                _numbers(data["rpy_deg"], (3,), f"{path}: rpy_deg"),
            )
        else:
            raise UserError(f"{path}: expected {{'X_BP': 4x4}} or xyz_mm + rpy_deg")
    try:
        return as_pose_batch(X_BP)[0]
    except ValueError as error:
        raise UserError(f"bad pose: {error}") from None


def _check_arguments(args) -> None:
    """Refuse bad numbers before anything is loaded (flag names in the message)."""
    for flag, value in (("--depth-mm", args.depth_mm), ("--radius-mm", args.radius_mm)):
        if not (np.isfinite(value) and value > 0):
            raise UserError(f"{flag} must be a positive number of mm, got {value:g}")
    if not 0 < args.sector_angle_deg < 180:
        raise UserError(
            f"--sector-angle-deg must lie in (0, 180), got {args.sector_angle_deg:g}"
        )
    if not (np.isfinite(args.max_outside_mm) and args.max_outside_mm >= 0):
        raise UserError(f"--max-outside-mm must be >= 0, got {args.max_outside_mm:g}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")


def check_pose(volume, X_BP: np.ndarray, max_outside_mm: float) -> str | None:
    """Apply the pose check of the module docstring to X_BP (4 x 4, metres).

    Returns:
        The warning line, None when the probe touches the skin and faces into it.
    Raises:
        UserError: the face centre lies more than ``max_outside_mm`` outside the body.
    """
    from sono_drake.imaging.skin_contact import skin_contact

    contact = skin_contact(volume, X_BP, search_radius_m=max_outside_mm * 1e-3)
    distance_mm = contact.signed_distance_m * 1e3
    if distance_mm > max_outside_mm:
        xyz = X_BP[:3, 3] * 1e3
        lower, upper = (b * 1e3 for b in volume.bounds_B())
        raise UserError(
            f"the probe face at ({xyz[0]:.4g}, {xyz[1]:.4g}, {xyz[2]:.4g}) mm lies "
            f"more than {max_outside_mm:g} mm outside the body (the label map spans "
            f"x {lower[0]:.0f}..{upper[0]:.0f}, y {lower[1]:.0f}..{upper[1]:.0f}, "
            f"z {lower[2]:.0f}..{upper[2]:.0f} mm in B; --pose takes mm and degrees)"
            + _BODY_HINT.get(volume.meta.get("body_source"), "")
        )
    problems = []
    if abs(distance_mm) > CONTACT_TOLERANCE_MM:
        side = "outside" if distance_mm > 0 else "inside"
        amount = "more than " if np.isinf(distance_mm) else ""
        size = max_outside_mm if np.isinf(distance_mm) else abs(distance_mm)
        problems.append(
            f"the probe does not touch the skin (face centre {amount}{size:.0f} mm "
            f"{side} the body)"
        )
    angle = contact.beam_angle_deg
    # Deep inside the body the nearest skin may be the back: no direction to judge.
    near_or_outside = distance_mm >= -CONTACT_TOLERANCE_MM
    if angle is not None and near_or_outside and angle > MAX_BEAM_ANGLE_DEG:
        problems.append(
            f"the probe faces away from the skin (beam {angle:.0f} deg from the "
            "inward skin normal)"
        )
    return "; ".join(problems) or None


def main(args: argparse.Namespace) -> int:
    from sono_drake.anatomy.nifti import load_label_volume
    from sono_drake.atomic import atomic_write_text
    from sono_drake.graph.sensing import SensingConfig, load_sensing
    from sono_drake.imaging.probe import ConvexProbe
    from sono_drake.imaging.render import bmode_like, render_view
    from sono_drake.imaging.slicing import slice_body_mask

    _check_arguments(args)
    out = check_output_file(args.out, "--out", suffix=".png")
    if args.json:
        sg_path = check_output_file(args.json, "--json")
        if sg_path.resolve() == out.resolve():
            raise UserError("--json and --out name the same file")
    X_BP = _read_pose(args)
    if args.sensing:
        sensing = load_sensing(args.sensing)
    else:
        sensing = SensingConfig(
            probe=ConvexProbe(
                radius_m=args.radius_mm * 1e-3,
                sector_angle_deg=args.sector_angle_deg,
                depth_m=args.depth_mm * 1e-3,
            )
        )
    probe = sensing.probe
    volume = load_label_volume(
        args.volume, label_map=args.label_map, ct=args.ct, body=args.body
    )
    warning = check_pose(volume, X_BP, args.max_outside_mm)
    if warning:
        print(f"sono-drake view: warning: {warning}", file=sys.stderr)
    if tuple(sensing.schema.node_names) != tuple(volume.node_names):
        raise UserError(
            f"the label map's nodes ({', '.join(volume.node_names)}) differ from the "
            f"sensing config's ({', '.join(sensing.schema.node_names)})"
        )
    extractor = sensing.extractor()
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
        atomic_write_text(args.json, json.dumps(payload, indent=2))
    render_view(out, image, graph, probe, bmode=bmode, title=title, body_mask=body)
    present = ", ".join(graph.present_nodes()) or "none"
    print(f"present: {present}; {len(graph.relation_triplets())} relations")
    print(f"wrote {out}" + (f" and {args.json}" if args.json else ""))
    return 0
