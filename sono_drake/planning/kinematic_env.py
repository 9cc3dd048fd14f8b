"""Kinematic navigation environment: a probe moved over one patient's label map.

- ``PatientScene``: a patient's label volume, skin (BodySurface), accessible window,
  graph extractor and canonical frame X_CB, with the dataset's tilt limit: it
  projects probe poses onto the skin constraint exactly as the dataset does
  (``trajectories.skin_poses.project_to_skin``: face centre on the skin within the
  abdomen window, beam within the tilt limit of the inward normal) and senses the
  TRUE scene graph at any pose.
- ``KinematicEnv``: one navigation trial.  ``step(A)`` executes a relative action
  (4, 4) in the probe frame: the pose X_BP A is projected onto the skin constraint,
  the true graph is observed there (optionally through an observation model, see
  ``evaluation.navigation``), and success (an OBSERVED graph with d_goal <= tau) is
  checked after every executed step.  The start's observation is never a success:
  the protocol excludes starts whose true graph matches, and a noisy observation
  of another start that happens to match is no navigation.  A trial ends at
  success or after ``budget`` executed actions (paper protocol: 150).  Beside
  the observed d_goal of every executed pose it keeps the exact graph's
  (``exact_goal_distances``): under observation noise, whether the probe passed
  a matching view that its observation missed.  ``abort(reason)`` ends a trial
  that raised (``error`` keeps the reason; it is no success), so a batch of
  trials goes on without it.
  ``problem()`` gives the planner the latest H observed (graph, pose) pairs with
  the training samples' padding (the first observation repeated, masked) and the
  last executed action.
"""

from __future__ import annotations

import numpy as np

from sono_drake.data.samples import encode_actions
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.distance import batch_goal_distance
from sono_drake.planning.planner import (
    PlanningProblem,
    SkinModel,
    best_observed_index,
    best_observed_view,
)


class PatientScene:
    """One patient's anatomy for navigation (module docstring).

    Args:
        volume: the LabelVolume; surface: its BodySurface; extractor: the dataset's
        GraphExtractor (``SensingConfig.extractor()``); X_CB: B -> C (4, 4);
        max_tilt_rad: the dataset's tilt limit.
    """

    def __init__(self, volume, surface, extractor, X_CB, max_tilt_rad: float):
        self.volume = volume
        self.surface = surface
        self.region = surface.abdomen_region(margin=0.02)
        self.extractor = extractor
        self.X_CB = np.asarray(X_CB, float)
        self.max_tilt_rad = float(max_tilt_rad)
        corners = np.array(
            [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float
        ) * (np.asarray(volume.shape, float) - 1)
        points = volume.voxel_to_B(corners)
        self.volume_bounds_B = np.stack([points.min(0), points.max(0)])

    @classmethod
    def from_record(cls, record: dict, sensing, X_CB, max_tilt_rad, cache_dir=None):
        """From a dataset manifest's patient record {labels, label_map, ct,
        ct_required, body} (``sensing`` None: geometry only, no extractor; a record
        written before ct_required holds a CT that had to fit)."""
        from sono_drake.anatomy.nifti import load_label_volume
        from sono_drake.anatomy.surface import BodySurface

        volume = load_label_volume(
            record["labels"],
            record.get("label_map", "auto"),
            ct=record.get("ct"),
            body=record.get("body"),
            ct_required=record.get("ct_required", True),
        )
        surface = BodySurface.from_volume(volume, cache_dir=cache_dir)
        extractor = None if sensing is None else sensing.extractor()
        return cls(volume, surface, extractor, X_CB, max_tilt_rad)

    def skin_model(self) -> SkinModel:
        if getattr(self, "_skin", None) is None:
            self._skin = self._make_skin_model()
        return self._skin

    def _make_skin_model(self) -> SkinModel:
        return SkinModel(
            X_CB=self.X_CB,
            surface=self.surface,
            region=self.region,
            max_tilt_rad=self.max_tilt_rad,
            volume_bounds_B=self.volume_bounds_B,
        )

    def project(self, X_BP: np.ndarray) -> np.ndarray:
        """Poses (n, 4, 4) moved onto the skin constraint (module docstring)."""
        from sono_drake.trajectories.skin_poses import project_to_skin

        X, _ = project_to_skin(
            self.surface,
            np.asarray(X_BP, float).reshape(-1, 4, 4),
            self.max_tilt_rad,
            self.region,
        )
        return X

    def sense(self, X_BP: np.ndarray) -> GraphBatch:
        """True graphs (full relation layout) at poses (n, 4, 4) in B."""
        return self.extractor.extract_at_poses(
            self.volume, np.asarray(X_BP, float).reshape(-1, 4, 4)
        )


class KinematicEnv:
    """One navigation trial on a PatientScene (module docstring).

    Args:
        goals: the goal graphs (GraphBatch, full layout); tau: the match threshold;
        history: H of the planner's history; budget: executed actions allowed;
        observe: optional (GraphBatch of one graph, rng) -> GraphBatch, the
            observation model applied to every observed graph (None: exact).
        prior_C: the target's atlas prior position in C (m) for the planner's
            fallback (``PlanningProblem.prior_C``); None: none.
        noise_key: the trial's own stream of candidate noise
            (``PlanningProblem.noise_key``); None: the planning call's.
    """

    def __init__(
        self,
        scene: PatientScene,
        goals: GraphBatch,
        tau: float,
        history: int,
        budget: int = 150,
        observe=None,
        rng: np.random.Generator | None = None,
        goal_key=None,
        prior_C: np.ndarray | None = None,
        noise_key: int | None = None,
    ):
        if budget < 1 or history < 1:
            raise ValueError("budget and history must be >= 1")
        self.scene = scene
        self.goals = goals
        self.tau = float(tau)
        self.history = int(history)
        self.budget = int(budget)
        self.observe = observe
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.goal_key = goal_key
        self.prior_C = None if prior_C is None else np.asarray(prior_C, float)
        self.noise_key = noise_key

    # ---- state --------------------------------------------------------------------
    def reset(self, X_BP: np.ndarray) -> float:
        """Start at X_BP (projected onto the skin); returns the observed d_goal
        (not a success however low: module docstring)."""
        X = self.scene.project(X_BP)[0]
        graph, exact = self._observe(X)
        self.poses_B: list[np.ndarray] = [X]
        self._exact_goal_distances: list[float] = [] if exact is None else [exact]
        self.graphs: list[GraphBatch] = [graph]
        self.goal_distances = [self._d_goal(graph)]
        self.actions = 0
        self.last_action = np.zeros(6)
        self.success = False
        self.error: str | None = None
        return self.goal_distances[-1]

    @property
    def X_BP(self) -> np.ndarray:
        return self.poses_B[-1]

    @property
    def done(self) -> bool:
        return self.success or self.actions >= self.budget or self.error is not None

    def abort(self, error: BaseException | str) -> None:
        """End the trial here as a failure that raised ``error`` (kept, one line, in
        ``self.error``); the poses and observations so far stay."""
        if isinstance(error, BaseException):
            error = f"{type(error).__name__}: {error}"
        self.error = " ".join(str(error).split()) or "error"

    def _observe(self, X_BP: np.ndarray) -> tuple[GraphBatch, float | None]:
        """(the observed graph at X_BP, the exact graph's d_goal; None without an
        observation model); records nothing, so that a step that raises leaves
        the trial as it was."""
        graph = self.scene.sense(X_BP[None])
        if self.observe is None:
            return graph, None
        exact = self._d_goal(graph)  # before the observation model sees the graph
        return self.observe(graph, self.rng), exact

    @property
    def exact_goal_distances(self) -> list[float]:
        """The d_goal of the exact graph at every executed pose (the observed
        ``goal_distances`` themselves without an observation model): whether
        the probe passed a matching view that a noisy observation missed."""
        if self.observe is None:
            return self.goal_distances
        return self._exact_goal_distances

    def _d_goal(self, graph: GraphBatch) -> float:
        return float(batch_goal_distance(graph, self.goals)[0])

    # ---- acting -------------------------------------------------------------------
    def step(self, A: np.ndarray) -> bool:
        """Execute relative action A (4, 4) (probe frame); returns success.

        Raises ValueError for a non-finite action or a finished trial.
        """
        A = np.asarray(A, float)
        if A.shape != (4, 4) or not np.isfinite(A).all():
            raise ValueError("an action must be a finite 4x4 transform")
        if self.done:
            raise ValueError("the trial is over (success, budget or error)")
        X = self.scene.project(self.X_BP @ A)[0]
        executed = np.linalg.inv(self.X_BP) @ X
        last_action = encode_actions(executed)
        graph, exact = self._observe(X)
        d_goal = self._d_goal(graph)
        # Only now, all together: a step that raised has changed nothing.
        self.last_action = last_action
        self.poses_B.append(X)
        self.graphs.append(graph)
        self.goal_distances.append(d_goal)
        if exact is not None:
            self._exact_goal_distances.append(exact)
        self.actions += 1
        self.success = bool(self.goal_distances[-1] <= self.tau)
        return self.success

    def execute_plan(self, actions: np.ndarray, horizon: int) -> int:
        """Execute up to ``horizon`` planned relative actions (n, 4, 4), stopping at
        success or the budget; returns how many were executed."""
        done = 0
        for A in actions[:horizon]:
            if self.done:
                break
            self.step(A)
            done += 1
        return done

    # ---- what the planner sees ----------------------------------------------------
    def problem(self) -> PlanningProblem:
        """The planner's input (module docstring); poses in C."""
        X_CB = self.scene.X_CB
        poses_C = [X_CB @ X for X in self.poses_B]
        evidence_C, evidence_d = best_observed_view(self.goal_distances, poses_C)
        return PlanningProblem.from_history(
            self.graphs,
            poses_C,
            self.history,
            goals=self.goals,
            last_action=self.last_action.copy(),
            skin=self.scene.skin_model(),
            goal_key=self.goal_key,
            scene=self.scene,
            prior_C=self.prior_C,
            noise_key=self.noise_key,
            evidence_C=evidence_C,
            evidence_d=evidence_d,
        )

    def best_view(self) -> tuple[np.ndarray, float]:
        """(executed pose (4, 4) in B, observed d_goal) of the lowest observed d_goal
        so far (the latest of equals)."""
        best = best_observed_index(self.goal_distances)
        return self.poses_B[best], float(self.goal_distances[best])

    def path_B(self) -> np.ndarray:
        """(n, 3) executed face-centre positions in B."""
        return np.stack(self.poses_B)[:, :3, 3]
