"""On a generated patient, a probe placed over the gallbladder sees it by the liver."""

from __future__ import annotations

import numpy as np

from sono_drake.graph.extract import extract_at_poses
from sono_drake.imaging.poses import pose_looking_along


def _anterior_skin_above(volume, point_B: np.ndarray) -> np.ndarray:
    """First body voxel met marching posteriorly (-y_B) from outside the volume at
    the point's x and z (0.5 mm steps)."""
    lower, upper = volume.bounds_B()
    ys = np.arange(upper[1], lower[1], -0.0005)
    line = np.stack([np.full_like(ys, point_B[0]), ys, np.full_like(ys, point_B[2])], 1)
    inside = volume.inside_body(line)
    assert inside.any(), "no skin above the point"
    return line[np.argmax(inside)]


def test_gallbladder_view_shows_it_adjacent_to_the_liver(synthetic_patient):
    volume = synthetic_patient.volume
    centre = np.asarray(synthetic_patient.ground_truth["centres_B"]["gallbladder"])
    skin = _anterior_skin_above(volume, centre)
    # Face on the skin, beam posterior (-y_B), array along the patient's x axis.
    X_BP = pose_looking_along(skin, beam_B=[0, -1, 0], lateral_B=[1, 0, 0])
    graph = extract_at_poses(volume, X_BP).graph(0)
    assert graph.is_present("gallbladder")
    assert graph.is_present("liver")
    assert graph.has_relation("liver", "adjacent_to", "gallbladder")
    # The gallbladder centre lies on the beam axis (x_P = 0), so its centroid sits
    # near the image's middle column.
    assert abs(graph.node_attributes("gallbladder")["centroid_u"] - 0.5) < 0.1
