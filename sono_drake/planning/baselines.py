"""Baselines in the same environment and protocol as the world-model planner.

- ``random_walk_step``: one random move on the skin: a translation of the nominal
  step length in a uniformly random direction of the skin's tangent plane plus the
  planner's rotation noise (each component N(0, sigma_rotation_deg)); executed
  through the environment's skin projection like every action.
- ``greedy_step``: model-free descent on the OBSERVED goal distance.  It probes the
  four neighbouring moves (nominal step along +-e1, +-e2 of the tangent plane, in
  an order rotated at random each iteration); each probe is executed and observed
  and counts as an action.  The first probe that lowers d_goal is kept; a probe
  that does not is undone (one more action, back to where it came from) and the
  next is tried.  When no neighbour improves, one random-walk move escapes the
  local minimum.  Success is checked after every executed move, probes included.
- ``OracleImaginer``: a perfect world model with the planner's interface: for a
  branch's action A it imagines the skin-constrained motion of executing A
  repeatedly, X_k = poses_from_q(q_0 + k dq) with dq the skin-parameter change of
  one executed step (project(X_0 A); clamped to the window and tilt limit), and the
  TRUE graph of the label map at every imagined pose (``PatientScene``).  The same
  planner (candidates, chunks, termination, selection) runs on it, so it bounds
  what better imagination alone can give the learned model.
"""

from __future__ import annotations

import numpy as np

from sono_drake.data.samples import decode_actions
from sono_drake.planning.planner import ChunkPrediction, PlannerConfig


def _tangent_move(env, direction_P: np.ndarray, config: PlannerConfig, rotation):
    A = decode_actions(
        np.concatenate([config.nominal_step_mm * direction_P, np.asarray(rotation)])
    )
    return A


def random_walk_step(env, rng: np.random.Generator, config: PlannerConfig) -> bool:
    """One random move (module docstring); returns success."""
    X_CP = env.scene.X_CB @ env.X_BP
    directions = env.scene.skin_model().tangent_directions(X_CP, 360)
    direction = directions[rng.integers(len(directions))]
    rotation = rng.normal(0.0, np.deg2rad(config.sigma_rotation_deg), 3)
    return env.step(_tangent_move(env, direction, config, rotation))


def greedy_step(env, rng: np.random.Generator, config: PlannerConfig) -> bool:
    """One greedy iteration (module docstring); returns success."""
    X_CP = env.scene.X_CB @ env.X_BP
    directions = env.scene.skin_model().tangent_directions(X_CP, 4)
    order = np.roll(np.arange(4), rng.integers(4))
    current = env.goal_distances[-1]
    for k in order:
        if env.done:
            return env.success
        before = env.X_BP
        if env.step(_tangent_move(env, directions[k], config, np.zeros(3))):
            return True
        if env.goal_distances[-1] < current:
            return False
        if env.done:
            return env.success
        if env.step(np.linalg.inv(env.X_BP) @ before):  # undo the probe
            return True
    if env.done:
        return env.success
    return random_walk_step(env, rng, config)


class OracleImaginer:
    """The planner's imaginer interface over the true anatomy (module docstring).

    Every planning problem must carry its ``scene`` (a PatientScene).
    """

    def __init__(self, future: int):
        self.future = int(future)
        self.batch_sizes: list[int] = []

    def start(self, problems, branch_trial: np.ndarray) -> dict:
        if any(p.scene is None for p in problems):
            raise ValueError("the oracle needs every problem's scene")
        poses = np.stack([p.current_pose for p in problems])[branch_trial]
        return {"poses": poses, "trial": branch_trial.copy(), "problems": problems}

    def predict(self, state: dict, actions: np.ndarray) -> ChunkPrediction:
        from sono_drake.trajectories.skin_poses import clamp_q, poses_from_q

        self.batch_sizes.append(len(actions))
        A = decode_actions(np.asarray(actions, float))  # (B, 4, 4)
        B, K = len(A), self.future
        poses = np.zeros((B, K, 4, 4))
        trial = state["trial"]
        scenes = [p.scene for p in state["problems"]]
        keys = np.array([id(scenes[t]) for t in trial])
        graphs = {}
        for key in dict.fromkeys(keys.tolist()):
            rows = np.flatnonzero(keys == key)
            scene = scenes[trial[rows[0]]]
            X_BC = np.linalg.inv(scene.X_CB)
            X = X_BC @ state["poses"][rows]  # (b, 4, 4) on the skin
            # One executed step in skin parameters, then repeated K times.
            q0 = self._q(scene, X)
            dq = self._q(scene, scene.project(X @ A[rows])) - q0
            dq[:, 2] = (dq[:, 2] + np.pi) % (2 * np.pi) - np.pi
            steps = np.arange(1, K + 1)[None, :, None]
            q = clamp_q(
                (q0[:, None] + steps * dq[:, None]).reshape(-1, 5),
                scene.region,
                scene.max_tilt_rad,
            )
            X_BP, _, _ = poses_from_q(scene.surface, q)
            poses[rows] = (scene.X_CB @ X_BP).reshape(len(rows), K, 4, 4)
            graphs[key] = (rows, scene.sense(X_BP))
        schema_graph = next(iter(graphs.values()))[1]
        out = {
            key: np.zeros((B, K) + getattr(schema_graph, key).shape[1:], np.float32)
            for key in ("presence", "attributes", "pair_features", "relations")
        }
        for rows, graph in graphs.values():
            for key in out:
                out[key][rows] = getattr(graph, key).reshape(
                    (len(rows), K) + out[key].shape[2:]
                )
        return ChunkPrediction(
            presence=out["presence"] > 0.5,
            attributes=out["attributes"],
            pair_features=out["pair_features"],
            relations=out["relations"] > 0.5,
            poses=poses,
        )

    @staticmethod
    def _q(scene, X_BP):
        from sono_drake.trajectories.skin_poses import q_from_poses

        return q_from_poses(scene.surface, X_BP)

    def advance(self, state: dict, keep: np.ndarray, prediction: ChunkPrediction):
        return {
            "poses": prediction.poses[keep, -1],
            "trial": state["trial"][keep],
            "problems": state["problems"],
        }
