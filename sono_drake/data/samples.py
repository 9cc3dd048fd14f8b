"""Samples assembled from waypoint arrays (vectorised over many samples).

Sample (trajectory j, step t) of a trajectory with waypoints w_0..w_{L-1}:
- history: the H waypoints w_{t-H+1} .. w_t (oldest first, current last); before
  the trajectory's start the first waypoint is repeated and ``history_mask`` is
  False there;
- action: A_t = X_t^-1 X_{t+1}, encoded 6-D as [translation (mm), rotation vector
  (rad)] in the probe frame of X_t (``encode_actions`` / ``decode_actions``);
- goal set: the M goal SGs of the trajectory's patient and target organ, with
  ``goal_mask`` (False for padding when fewer than M views exist);
- futures: w_{t+1} .. w_{t+K}; past the trajectory's end the last waypoint is
  repeated and ``future_mask`` is False; ``future_delta`` = X_t^-1 X_{t+k}.
t runs over 0 .. L - 2, so every sample has a real action and at least one real
future.  Poses (history, current, futures) are X_CP in the patient's canonical frame
C, as stored; actions and deltas are relative, so they do not depend on any frame.
"""

from __future__ import annotations

import numpy as np

from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS
from sono_drake.imaging.poses import (
    invert_pose,
    rotation_matrix_from_vector,
    rotation_vector_from_matrix,
)


def encode_actions(A: np.ndarray) -> np.ndarray:
    """Relative transforms (..., 4, 4) -> 6-D [translation mm, rotation vector rad]."""
    A = np.asarray(A, dtype=np.float64)
    return np.concatenate(
        [A[..., :3, 3] * 1e3, rotation_vector_from_matrix(A[..., :3, :3])], axis=-1
    )


def decode_actions(a: np.ndarray) -> np.ndarray:
    """6-D actions (..., 6) -> relative transforms (..., 4, 4)."""
    a = np.asarray(a, dtype=np.float64)
    A = np.zeros(a.shape[:-1] + (4, 4))
    A[..., :3, :3] = rotation_matrix_from_vector(a[..., 3:])
    A[..., :3, 3] = a[..., :3] * 1e-3
    A[..., 3, 3] = 1.0
    return A


def assemble_samples(
    split, index, history: int, future: int, graphs: bool = True
) -> dict:
    """Numpy arrays of samples ``index`` of a DatasetSplit (module docstring).

    Keys: history_<graph key> (n, H, ...), history_poses (n, H, 4, 4), history_mask
    (n, H), action (n, 6), current_pose (n, 4, 4), goal_<graph key> (n, M, ...),
    goal_mask (n, M), future_<graph key> (n, K, ...), future_poses (n, K, 4, 4),
    future_delta (n, K, 4, 4), future_mask (n, K); trajectory and t (n,).
    With ``graphs=False`` only the pose / action entries are built.
    """
    index = np.asarray(index, dtype=np.int64)
    samples = np.asarray(split.samples[index])
    trajectory, t = samples[:, 0], samples[:, 1]
    rows = np.asarray(split.trajectories[trajectory])
    offset, length, goal = rows[:, 0], rows[:, 1], rows[:, 6]
    h = t[:, None] - history + 1 + np.arange(history)[None]
    history_mask = h >= 0
    history_index = offset[:, None] + np.maximum(h, 0)
    k = t[:, None] + 1 + np.arange(future)[None]
    future_mask = k <= (length - 1)[:, None]
    future_index = offset[:, None] + np.minimum(k, (length - 1)[:, None])
    current = offset + t
    poses = split.poses
    X_t = np.asarray(poses[current])
    X_next = np.asarray(poses[current + 1])
    inverse = invert_pose(X_t)
    future_poses = np.asarray(poses[future_index.ravel()]).reshape(
        len(index), future, 4, 4
    )
    out = {
        "trajectory": trajectory,
        "t": t,
        "current_pose": X_t,
        "action": encode_actions(inverse @ X_next),
        "history_poses": np.asarray(poses[history_index.ravel()]).reshape(
            len(index), history, 4, 4
        ),
        "history_mask": history_mask,
        "future_poses": future_poses,
        "future_delta": inverse[:, None] @ future_poses,
        "future_mask": future_mask,
    }
    if graphs:
        for key in GRAPH_KEYS:
            values = getattr(split, key)
            tail = values.shape[1:]
            out[f"history_{key}"] = (
                np.asarray(values[history_index.ravel()])
                .reshape((len(index), history) + tail)
                .astype(np.float32)
            )
            out[f"future_{key}"] = (
                np.asarray(values[future_index.ravel()])
                .reshape((len(index), future) + tail)
                .astype(np.float32)
            )
            out[f"goal_{key}"] = np.asarray(getattr(split, f"goal_{key}")[goal]).astype(
                np.float32
            )
        out["goal_mask"] = np.asarray(split.goal_mask[goal])
    return out
