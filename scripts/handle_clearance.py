"""How close did the probe's handle come to the phantom?  Read from navigation logs.

The handle between the probe's face and its holder is a 40 x 28 x 80 mm box from 20
to 100 mm behind the face (the visual "handle" of models/probe/convex_probe.sdf; the
station gives it a rigid hydroelastic collision, docs/station.md). This script
measures how deep the box went into the undeformed skin: with the collision, how
far it pressed into the phantom; in logs from before the handle collided, how far
it passed through it unopposed.

For each log.mcap (a `sono-drake run` folder, or every trial folder of a `sono-drake
trials` DIR) it places the handle's box, read from the SDF, at every ``--every``-th
logged probe pose (/probe/pose, with world -> B from /tf). Points on the box's
surface are compared with the phantom's undeformed skin mesh (/scene/phantom). It
prints the deepest point inside the skin (mm; negative: the clearance left) and the
share of sampled poses with some point inside. The last line sums the logs up.
Hydroelastic contact pushes back wherever a shape enters the undeformed compliant
surface, so a positive depth is a handle contact (summary.json's
force.handle_contact_fraction says for how long).

  python scripts/handle_clearance.py out/trials [more folders or log.mcap files]
      [--every 5]
"""

from __future__ import annotations

import argparse
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np

from sono_drake.logs.mcap_read import (
    LogReadError,
    log_files,
    pose_matrix,
    read_protobuf_topic,
)

PROBE_SDF = (
    Path(__file__).resolve().parents[1] / "models" / "probe" / "convex_probe.sdf"
)


def handle_box_P(sdf: Path = PROBE_SDF) -> tuple[np.ndarray, np.ndarray]:
    """(centre, size) of the handle's box in the face frame P (m): the SDF's
    ``handle`` visual and ``probe_face`` frame, both posed along the probe body's
    z axis without rotation (checked)."""
    # Drake's SDF extensions use an undeclared "drake:" prefix.
    root = ElementTree.fromstring(sdf.read_text().replace("drake:", "drake_"))

    def pose(element) -> np.ndarray:
        values = np.array(element.find("pose").text.split(), float)
        if np.any(values[3:]):
            raise ValueError(f"{sdf}: {element.get('name')} is rotated; not handled")
        return values[:3]

    (handle,) = [v for v in root.iter("visual") if v.get("name") == "handle"]
    (face,) = [f for f in root.iter("frame") if f.get("name") == "probe_face"]
    size = np.array(handle.find("geometry/box/size").text.split(), float)
    return pose(handle) - pose(face), size


def box_surface_points(centre: np.ndarray, size: np.ndarray, per_edge: int = 7):
    """(n, 3) points on the faces of an axis-aligned box (a grid, edges included)."""
    axes = [np.linspace(-0.5, 0.5, per_edge) * s for s in size]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_face = np.isclose(np.abs(grid), 0.5 * size).any(axis=1)
    return centre + grid[on_face]


def handle_depths(log: Path, points_P: np.ndarray, every: int) -> np.ndarray:
    """Per sampled pose, the deepest handle point inside the undeformed skin (m;
    negative: outside by that much)."""
    import trimesh

    scenes = read_protobuf_topic(log, "/scene/phantom")
    if not scenes or not scenes[0][1].entities:
        raise LogReadError(f"{log}: no /scene/phantom mesh")
    triangles = scenes[0][1].entities[0].triangles[0]
    vertices = np.array([[p.x, p.y, p.z] for p in triangles.points])
    mesh = trimesh.Trimesh(vertices, np.array(triangles.indices).reshape(-1, 3))
    X_WB = next(
        (
            pose_matrix(t.rotation, t.translation)
            for _, message in read_protobuf_topic(log, "/tf")
            for t in message.transforms
            if t.child_frame_id == "B"
        ),
        None,
    )
    if X_WB is None:
        raise LogReadError(f"{log}: no world -> B transform on /tf")
    poses = read_protobuf_topic(log, "/probe/pose")[::every]
    if not poses:
        raise LogReadError(f"{log}: no /probe/pose messages")
    X_BW = np.linalg.inv(X_WB)
    depths = []
    for _, message in poses:
        X_BP = X_BW @ pose_matrix(message.pose.orientation, message.pose.position)
        points_B = points_P @ X_BP[:3, :3].T + X_BP[:3, 3]
        depths.append(trimesh.proximity.signed_distance(mesh, points_B).max())
    return np.array(depths)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("paths", nargs="+", help="log.mcap files or their folders")
    parser.add_argument(
        "--every", type=int, default=5, help="sample every n-th probe pose (5)"
    )
    args = parser.parse_args(argv)
    try:  # usage errors exit with 2 and say why on stderr
        if args.every < 1:
            raise ValueError("--every must be >= 1")
        files = log_files(args.paths)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    centre, size = handle_box_P()
    points = box_surface_points(centre, size)
    deepest = []
    print("log | deepest handle point inside the skin (mm) | poses with one inside (%)")
    for log in files:
        try:
            depths = handle_depths(log, points, args.every)
        except LogReadError as error:
            print(f"{log}: skipped: {error}")
            continue
        deepest.append(1e3 * depths.max())
        print(f"{log} | {deepest[-1]:.1f} | {100 * np.mean(depths > 0):.1f}")
    if not deepest:
        print("error: no log could be read", file=sys.stderr)
        return 1
    deepest = np.array(deepest)
    print(
        f"{len(deepest)} logs: the handle entered the undeformed skin in "
        f"{int((deepest > 0).sum())}, at most {deepest.max():.1f} mm (median over "
        f"the logs {np.median(deepest):.1f} mm)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
