"""Random batches in the data.torch_dataset layout, for tests and benchmarks.

Graphs are consistent with the schema's rules (attributes, pair features and
relations zero unless their nodes are present), poses are rigid transforms near
a body surface, and the masks pad some history, goal and future entries.
Relations are in the schema's full layout.
"""

from __future__ import annotations

import numpy as np
import torch

from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.imaging.poses import pose_from_xyz_rpy


def random_poses(rng, shape) -> np.ndarray:
    p = rng.normal(0.0, 0.05, shape + (3,)) + np.array([0.0, 0.12, 0.0])
    rpy = rng.uniform(-np.pi, np.pi, shape + (3,))
    return pose_from_xyz_rpy(p, rpy)


def random_graphs(rng, shape, schema=DEFAULT_SCHEMA) -> dict[str, np.ndarray]:
    N, P, R = schema.num_nodes, schema.num_pairs, schema.num_relations
    presence = rng.random(shape + (N,)) < 0.5
    attributes = rng.random(shape + (N, schema.num_attributes)) * presence[..., None]
    attributes[..., 0] = np.round(attributes[..., 0] * 4) * presence
    pairs = np.asarray(schema.pairs)
    both = presence[..., pairs[:, 0]] & presence[..., pairs[:, 1]]
    pair_features = rng.uniform(-1, 1, shape + (P, 4)) * both[..., None]
    triplets = np.asarray(schema.triplet_indices)
    visible = presence[..., triplets[:, 0]] & presence[..., triplets[:, 2]]
    relations = (rng.random(shape + (R,)) < 0.45) & visible
    return {
        "presence": presence.astype(np.float32),
        "attributes": attributes.astype(np.float32),
        "pair_features": pair_features.astype(np.float32),
        "relations": relations.astype(np.float32),
    }


def random_batch(
    batch: int = 4,
    history: int = 10,
    future: int = 10,
    goals: int = 3,
    seed: int = 0,
    schema=DEFAULT_SCHEMA,
) -> dict[str, torch.Tensor]:
    """A batch with random graphs, rigid poses and masks (relations: full layout)."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for prefix, shape in (
        ("history", (batch, history)),
        ("goal", (batch, goals)),
        ("future", (batch, future)),
    ):
        for key, value in random_graphs(rng, shape, schema).items():
            out[f"{prefix}_{key}"] = value
    history_poses = random_poses(rng, (batch, history))
    current = history_poses[:, -1]
    future_poses = random_poses(rng, (batch, future))
    out["history_poses"] = history_poses
    out["current_pose"] = current
    out["future_poses"] = future_poses
    out["future_delta"] = np.linalg.inv(current)[:, None] @ future_poses
    out["action"] = np.concatenate(
        [rng.normal(0, 2, (batch, 3)), rng.normal(0, 0.02, (batch, 3))], 1
    )
    start = rng.integers(0, history, batch)
    out["history_mask"] = np.arange(history)[None] >= start[:, None]
    goal_count = rng.integers(1, goals + 1, batch)
    out["goal_mask"] = np.arange(goals)[None] < goal_count[:, None]
    future_count = rng.integers(1, future + 1, batch)
    out["future_mask"] = np.arange(future)[None] < future_count[:, None]
    tensors = {}
    for key, value in out.items():
        if value.dtype == np.float64:
            value = value.astype(np.float32)
        tensors[key] = torch.from_numpy(np.ascontiguousarray(value))
    return tensors
