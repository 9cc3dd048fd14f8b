"""A small synthetic log written with every McapLog method, and what went into it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sono_drake.logs.mcap_io import McapLog, lines_entity, mesh_entity


def rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(R: np.ndarray, p) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = p
    return X


# 90 deg about z: the quaternion is (0, 0, sin 45, cos 45).
X_WP = pose(rotation_z(math.pi / 2), [0.5, -0.25, 0.125])
X_WB = pose(np.eye(3), [0.6, 0.0, 0.1])
WRENCH = {
    "force_n": [0.1, -0.2, 5.5],
    "torque_nm": [0.0, 0.01, 0.0],
    "normal_force_n": 5.5,
    "normal_force_sensed_n": 5.6,
    "force_desired_n": 6.0,
    "force_band_n": [5.0, 7.0],
    "tracking_error_mm": 1.25,
    "coupled": True,
    "handle_contact": False,
    "handle_force_n": [0.0, 0.0, 0.0],
    "handle_normal_force_n": 0.0,
    "patch_offset_mm": 3.5,
}
METADATA = {"scenario": {"name": "scan", "seed": "7"}, "sensing": {"probe": "c5"}}
SECTOR = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
TIMES = (0.0, 0.05, 0.1)


def write_every_method(path) -> None:
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    faces = np.array([[0, 1, 2], [0, 1, 3]])
    with McapLog(path, metadata=METADATA) as log:
        log.scene_update(
            "/scene/phantom",
            0.0,
            [mesh_entity("phantom", "B", vertices, faces, (1.0, 0.5, 0.25, 0.8))],
        )
        for k, t in enumerate(TIMES):
            log.frame_transforms(t, [("world", "B", X_WB), ("world", "P", X_WP)])
            log.pose("/probe/pose", t, "world", X_WP)
            log.pose("/probe/pose_desired", t, "world", X_WP)
            log.joint_states(t, ["a1", "a2"], [0.1, k], [0.0, 0.5], [1.0, -2.0])
            log.raw_image("/us/sector", t, "image", SECTOR)
            log.json("/probe/wrench", t, WRENCH)
        polylines = [np.zeros((3, 3)), np.ones((2, 3))]
        log.scene_update(
            "/scene/plan",
            0.1,
            [
                lines_entity(
                    "plan", "world", polylines, [(0, 1, 0, 1), (1, 0, 0, 1)], 0.002
                )
            ],
            deletions_all=True,
        )
        log.log(0.1, "warning", "planner", "no goal reached")
        log.json(
            "/planner/timing",
            0.1,
            {
                "tick": 0,
                "plan_time_s": 0.1,
                "release_time_s": 0.3,
                "compute_ms": 181.5,
                "status": "NO_GOAL_REACHED",
                "branches": 8,
                "reaching": 0,
                "chosen_length_mm": None,
            },
        )
        log.json(
            "/planner/status",
            0.1,
            {
                "mode": "planning",
                "actions": 0,
                "d_goal": 0.4,
                "tau": 0.1,
                "target": "gallbladder",
            },
        )


@pytest.fixture()
def every_method_log(tmp_path):
    path = tmp_path / "run.mcap"
    write_every_method(path)
    return path
