"""A scripted imaginer and a flat skin for planner tests.

The probe starts at the origin of C with its frame aligned to C, so the probe's
x / y axes span the (flat) skin's tangent plane and a branch's predicted poses are
X_k = X_0 A^k for its first action A: a straight line of steps.  The predicted
graph at a pose depends only on its position p (metres):
- ``goal(p)`` true: the goal graph itself (d_goal = 0);
- ``empty(p)`` true: nothing present;
- otherwise the "far" graph, whose first attribute grows with the distance from
  ``attractor`` (so d_goal decreases toward it).
"""

from __future__ import annotations

import numpy as np

from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.planning.planner import ChunkPrediction, PlanningProblem


def goal_graphs() -> GraphBatch:
    goals = GraphBatch.empty(1, DEFAULT_SCHEMA)
    goals.presence[0, :2] = 1.0
    goals.attributes[0, :2, 1:] = 0.5
    return goals


class FlatSkin:
    """Tangent plane = the probe's x-y plane; invalid where y >= wall_y."""

    def __init__(self, wall_y: float = np.inf):
        self.wall_y = wall_y

    def valid_poses(self, X_CP, skin_band_m, tilt_tolerance_rad):
        return np.asarray(X_CP)[:, 1, 3] < self.wall_y

    def tangent_directions(self, X_CP, count):
        angles = 2 * np.pi * np.arange(count) / count
        return np.stack([np.cos(angles), np.sin(angles), np.zeros(count)], 1)


class ScriptedImaginer:
    """The planner's imaginer interface with the scripted predictions above."""

    def __init__(self, future=3, goal=None, empty=None, attractor=(0.05, 0.0)):
        self.future = future
        self.goal = goal or (lambda p: False)
        self.empty = empty or (lambda p: False)
        self.attractor = np.asarray(attractor)
        self.batch_sizes: list[int] = []

    def start(self, problems, branch_trial):
        return {"poses": np.stack([p.current_pose for p in problems])[branch_trial]}

    def _graph(self, p):
        g = GraphBatch.empty(1, DEFAULT_SCHEMA)
        if self.empty(p):
            return g
        g.presence[0, :2] = 1.0
        g.attributes[0, :2, 1:] = 0.5
        if not self.goal(p):
            g.presence[0, 2] = 1.0
            g.attributes[0, 0, 0] = 1.0 + np.linalg.norm(p[:2] - self.attractor)
        return g

    def predict(self, state, actions):
        from sono_drake.data.samples import decode_actions

        self.batch_sizes.append(len(actions))
        A = decode_actions(np.asarray(actions, float))
        B, K = len(A), self.future
        poses = np.zeros((B, K, 4, 4))
        X = state["poses"]
        for k in range(K):
            X = X @ A
            poses[:, k] = X
        graphs = [self._graph(p) for p in poses.reshape(-1, 4, 4)[:, :3, 3]]
        cat = {
            key: np.concatenate([getattr(g, key) for g in graphs]).reshape(
                (B, K) + getattr(graphs[0], key).shape[1:]
            )
            for key in ("presence", "attributes", "pair_features", "relations")
        }
        return ChunkPrediction(
            presence=cat["presence"] > 0.5,
            attributes=cat["attributes"],
            pair_features=cat["pair_features"],
            relations=cat["relations"] > 0.5,
            poses=poses,
        )

    def advance(self, state, keep, prediction):
        return {"poses": prediction.poses[keep, -1]}


def start_problem(skin=None, last_action=None, history=3) -> PlanningProblem:
    """A trial at the origin of C with an (arbitrary) observed history."""
    empty = GraphBatch.empty(history, DEFAULT_SCHEMA)
    mask = np.zeros(history, bool)
    mask[-1] = True
    return PlanningProblem(
        history_presence=empty.presence,
        history_attributes=empty.attributes,
        history_pair_features=empty.pair_features,
        history_relations=empty.relations,
        history_poses=np.repeat(np.eye(4)[None], history, 0),
        history_mask=mask,
        goals=goal_graphs(),
        last_action=np.zeros(6) if last_action is None else np.asarray(last_action),
        skin=skin or FlatSkin(),
    )
