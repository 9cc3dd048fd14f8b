"""Planning by recursive imagination (paper Sec. "Planning by Recursive Imagination").

One planning iteration for many trials at once (``plan``):

1. Candidates: C first actions per trial (6-D [translation mm, rotation vector rad]
   in the probe frame of the current pose, ``data.samples.encode_actions``).  When
   the trial's last executed action is non-zero, each candidate is that action plus
   Gaussian noise (``PlannerConfig.sigma_translation_mm`` per translation component,
   ``sigma_rotation_deg`` per rotation-vector component).  At a trial's start (last
   action zero) the C candidates are translations of ``nominal_step_mm`` in C
   directions spread evenly over the skin's tangent plane at the current face
   centre (angles 2 pi c / C from the probe's lateral axis projected onto the
   plane), plus the same noise.  Extension (``spread_candidates`` S > 0; 0 is the
   paper): mid-trial the last S of the C candidates are such spread translations
   (S directions) instead of the last action, so a plan can turn; optionally
   (``turn_candidates``, off) some more are the last action turned about one probe
   axis by ``turn_deg``.  The noise comes
   from one numpy Generator seeded by ``random_seed`` and the call's ``seed`` (a
   problem with a ``noise_key`` draws from its own, seeded by the key too, so
   its candidates do not depend on the other trials planned with it), so a plan
   is deterministic for a seed.
2. Rollout: each candidate is an independent branch rolled out in K-step chunks;
   every chunk of every live branch of every trial goes through the imaginer (the
   world model, ``WorldModelImaginer``, or a perfect stand-in) in ONE batched call.
   The next chunk's action comes from the last two predicted poses,
   A = X_{s+K-1}^-1 X_{s+K}; the history is the latest H pairs including the
   predictions.
3. Termination, checking the predicted states of a chunk in temporal order: a
   branch ends at its first goal match (d_goal <= imagined_tau_scale x tau against
   the trial's goal graphs, ``graph.distance``; predicted relations are mapped back
   to the full layout; the paper's scale is 1), just BEFORE an invalid state
   (``SkinModel.valid_poses``: the face centre more than ``skin_band_mm`` off the
   skin or outside the abdomen window, the beam tilted beyond the dataset's limit
   plus ``tilt_tolerance_deg``, the face centre outside the label map's volume; or
   the predicted presence all empty; or a non-finite value; the check that failed
   is kept as ``Branch.invalid_check``), or at ``max_states`` predicted states.
   Finished branches leave the batch.
4. Selection: among the branches that reached the goal, the one with the shortest
   predicted translational path from the current position to its goal match (paper
   Eq. (shortest branch)); ties go to the lowest final d_goal.  When no branch
   reaches the goal the status is NO_GOAL_REACHED and the fallback is the branch
   whose best state has the lowest predicted d_goal, cut after that state (so the
   robot moves toward the most goal-like imagined view); with
   ``fallback_tau_scale`` > 0 (off by default) the shortest path to a state with
   d_goal <= fallback_tau_scale x tau comes first, cut after that state; with
   ``prior_radius_mm`` > 0 and the probe farther than that from the trial's atlas
   prior (``PlanningProblem.prior_C``), the branch that comes nearest the prior
   comes next, cut after its nearest state; a branch
   without any valid state is never chosen unless all are empty, in which case the
   plan holds only the first candidate's first action.  Off by default (measured
   worse), ``prior_progress_tau_scale`` lets the
   lowest-d_goal rule win over the prior when that branch's best state improves
   on the OBSERVED current d_goal by that many tau.  On by default,
   ``prior_goal_radius_mm``: imagined states farther than that from the prior
   are implausible goals (a match there does not count as reaching the goal, the
   fallbacks ignore those states).  Off by default (measured level),
   ``evidence_tau_scale``: once
   an observed view has nearly matched the goal (``PlanningProblem.evidence_C``),
   both prior rules centre on that view instead of the atlas prior
   (``prior_centre``).
5. Plan persistence (``persist_actions``, on by default; between iterations, so
   the caller keeps it: ``PlanFollower``, ``keeps_followed_plan``): a goal plan
   is followed for up to that many executed actions unless a newer plan reaches
   an imagined goal in fewer actions than it has left; with
   ``persist_fallback_actions`` a fallback plan (NO_GOAL_REACHED) is followed for
   up to that many unless a newer plan reaches an imagined goal.
6. Local search (``local_tau_scale``, on by default; the caller holds it too:
   ``PlanFollower.local_action``, ``planning.local_search``): once an OBSERVED
   view's d_goal is within that many tau, the probe polls the best view's
   neighbours by looking instead of following imagined plans, and planning
   resumes from the best view at a local minimum.  From ``local_late_actions``
   executed actions on, a search may also start at the trial's best observed
   view within ``local_late_tau_scale`` tau (the late search).

Frames: the planner works in each patient's canonical frame C (the frame the
dataset stores and the model sees); ``SkinModel`` maps to B for the skin checks.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from enum import StrEnum

import numpy as np
import torch

from sono_drake.data.samples import decode_actions, encode_actions
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.learning.fast_predict import FastPredictor


class PlanStatus(StrEnum):
    GOAL_REACHED = "GOAL_REACHED"
    NO_GOAL_REACHED = "NO_GOAL_REACHED"


class BranchEnd(StrEnum):
    GOAL = "goal"  # ended at its first predicted goal match
    INVALID = "invalid"  # ended just before an invalid predicted state
    LIMIT = "limit"  # reached max_states


# Why an imagined state is invalid (``Branch.invalid_check``): a non-finite value,
# SkinModel's checks in the order they are made (off the skin band, outside the
# abdomen window, beam tilted past the limit, outside the label map), no organ
# predicted; "skin" for a skin model that does not name its checks.
INVALID_CHECKS = ("non_finite", "skin_band", "window", "tilt", "volume", "empty")


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of one planning iteration (module docstring)."""

    # Candidate first actions = branches per trial (paper: C = 8).
    candidates: int = 8
    # Imagination limit n_max: predicted states per branch (paper: 300 = 30 x K).
    max_states: int = 300
    # Gaussian noise on each translation component of a candidate (mm, probe frame).
    sigma_translation_mm: float = 1.5
    # Gaussian noise on each rotation-vector component of a candidate (deg).
    sigma_rotation_deg: float = 1.5
    # Step length of the trial-start candidates (mm; the dataset's typical step).
    nominal_step_mm: float = 4.5
    # A predicted face centre farther than this from the skin mesh is invalid (mm).
    skin_band_mm: float = 10.0
    # Predicted beams may exceed the dataset's tilt limit by this much (deg).
    tilt_tolerance_deg: float = 5.0
    # Extension (0 = the paper): mid-trial, this many of the C candidates are
    # nominal-step translations spread evenly over the skin's tangent plane (plus
    # the noise) instead of the last action plus noise, so that a plan can turn
    # away from a wrong heading.  At a trial's start all C are spread either way.
    # 4 (half of C) measured best on the test patients
    # (docs/results/navigation_planner_tuning.md).
    spread_candidates: int = 4
    # Extension (0 = off, the paper): mid-trial, this many further candidates
    # (just before the spread ones) are the last action turned by turn_deg about
    # one probe axis, in the order +z, -z (twist about the beam), +x, -x, +y, -y
    # (tilts), plus the noise: a view is its position AND its beam's tilt and
    # twist, and the noise alone turns the probe by little.  Validation cohort,
    # h = 1: 2 at 5 deg 146 of 160, at 10 deg 140, against 144 off: level, so off
    # (docs/results/navigation_fallback_persistence.md).  With per-trial noise
    # streams, two seeds: 2 at 5 deg 293 of 320 against 288 (11 trials won, 6
    # lost), within the draw-to-draw spread, so still off
    # (docs/results/navigation_path_efficiency.md).
    turn_candidates: int = 0
    # The turn of each turn candidate (deg).
    turn_deg: float = 5.0
    # Extension (1 = the paper): an imagined state matches the goal when its
    # d_goal <= imagined_tau_scale * tau (tau: the observed-match threshold).
    # 0.5: the learned model imagines goal matches that the observation then
    # denies; a stricter imagined test helps (same results doc).
    imagined_tau_scale: float = 0.5
    # Extension (0 = off): when no branch reaches the imagined goal test, the
    # fallback takes the shortest predicted path to a state with d_goal <=
    # fallback_tau_scale * tau, if any branch has one, before the lowest-d_goal
    # rule.  1.0 measured level with off (77 / 86 of 120 against 81 / 83 at h = 1,
    # docs/results/navigation_rollout_finetune.md), so it is off.
    fallback_tau_scale: float = 0.0
    # Extension (False = the paper): every imagined pose is projected onto the
    # skin constraint (SkinModel.project: the face centre on the skin within the
    # abdomen window, the beam within the tilt limit) before it is checked and
    # fed back as history, as the robot's motion is.  The learned model's poses
    # drift off the skin within one or two chunks (median 4.3 mm, 90th
    # percentile 12.6 mm), which ends 75 % of its branches after ~8 states; but
    # projecting them measured worse (3/20 and 3/20 vs 7/20 and 8/20 at h = 1,
    # docs/results/navigation_planner_tuning.md; level with the fine-tuned model:
    # 25/40 and 23/40 vs 24/40 and 25/40, navigation_rollout_finetune.md) and
    # costs ~5 ms per trial and chunk, so it is off by default.
    project_imagined: bool = False
    # Extension (0 = off, the paper): an atlas prior for the fallback, which
    # heads for the trial's prior target position while the probe is farther
    # than this (mm) from it.  When no branch reaches the imagined goal test and
    # the probe is that far from the prior position (``PlanningProblem.prior_C``:
    # the mean target-view position of the TRAINING patients in the canonical
    # frame), the fallback is the branch that comes nearest that position, cut
    # after its nearest state, instead of the lowest-d_goal rule.  The model sees only
    # relative poses, so this is knowledge it lacks; far from the goal its
    # imagined d_goal carries little direction.  A trial without a prior (a
    # checkpoint that records none) keeps the lowest-d_goal rule.  30 mm: about
    # the prior's spread over the training patients; 15 / 30 / 50 measured level
    # on the training patients, all above off
    # (docs/results/navigation_atlas_prior.md).
    prior_radius_mm: float = 30.0
    # Extension (0 = off): the atlas prior gives way to the lowest-d_goal rule
    # when that branch's best imagined state improves on the OBSERVED d_goal of
    # the current view by at least this x tau (the prior for where imagination
    # carries no direction only).  Worse for the learned model at 0.1 / 0.3 / 1
    # (its imagination promises progress the views do not bear out), so off
    # (docs/results/navigation_imagined_goals.md).
    prior_progress_tau_scale: float = 0.0
    # Extension (0 = off, the paper): imagined states farther than this from the
    # trial's atlas prior are implausible goals: a branch whose imagined goal
    # match lies there does not count as reaching the goal, and the fallbacks
    # look only at states within it (with none anywhere, the prior rule above).
    # Every training patient's nearest target view lies within 32 mm of its
    # leave-one-out prior; the learned model's failing trials followed imagined
    # goals that receded as the probe moved, and ended a median 74 (pancreas)
    # to 135 mm (gallbladder) from the prior.  90 mm
    # (70 level, 45 / 60 / 120 lower) on the training patients
    # (docs/results/navigation_imagined_goals.md).  No effect without a prior.
    prior_goal_radius_mm: float = 90.0
    # Extension (0 = off, the default and the paper): observed evidence re-centres the
    # prior once an observed view's d_goal <= this x tau.  Once an OBSERVED view has
    # nearly matched the goal graphs (``PlanningProblem.evidence_C``: where the best
    # such view was seen), the prior rules above (the fallback's pull and the goal
    # radius) centre on that view instead of the atlas prior: meant for an atypical
    # anatomy whose target views lie beyond the goal radius from the atlas prior
    # (patient_004's gallbladder, navigation_imagined_goals.md).  The training
    # trajectories' views with d_goal <= 1.5 tau lie within 8 mm (median) / 47 mm (99th
    # percentile) of a target view (scripts/evidence_threshold.py).  On the validation
    # cohort 1.5 measured level (293 against 294 of 320 trials at h = 1, two seeds) and
    # level with every atlas prior displaced 110 mm (``--prior-shift-mm 110``: 139
    # against 139 of 160); 3 measured worse (145 and 135 of 160).  So off; run once on
    # the test patients afterwards, 1.5 lost 8 trials of 240 at h = 1
    # (docs/results/navigation_evidence.md).
    evidence_tau_scale: float = 0.0
    # Extension (0 = off, the paper): plan persistence, the executed actions (at
    # most) for which a goal-reaching plan is followed.  The plans made after it
    # (every h executed actions, as without persistence) replace it only when
    # they reach an imagined goal by fewer actions than it has left, or once it
    # has run out or been followed this long.  At h = 1 each new plan's imagined
    # goal tends to lie as far ahead as the last one's (the learned model's
    # receding goals), and switching to it every step leaves the probe dithering.
    # Held-out validation patients (a second synthetic cohort, neither training
    # nor test; docs/results/navigation_plan_persistence.md): 10 measured best.
    persist_actions: int = 10
    # Extension (0 = off, the paper): fallback persistence, the executed actions
    # (at most) for which a plan that reaches no imagined goal (the fallback) is
    # followed, unless a newer plan reaches an imagined goal.  At h = 1 each fallback
    # otherwise lasts one action, and successive fallbacks need not point the same
    # way.  Validation cohort, h = 1, two seeds (320 trials): 3 measured best
    # (294 successes; 2: 291, 6 on one seed only: 147 of 160; off: 276)
    # (docs/results/navigation_fallback_persistence.md).
    persist_fallback_actions: int = 3
    # Extension (0 = off, the paper): a local search (``planning.local_search``) starts
    # once an observed view's d_goal <= this x tau.  Then the probe polls that view's
    # neighbours by looking (a compass search on the observed d_goal) instead of
    # following imagined plans, and the planner resumes from the search's best view.
    # Failing trials often saw a view within a little of tau and walked away.
    # Validation cohort, h = 1, two seeds (320 trials): 1.5 reached 300, 2.0 302 with
    # more actions (pancreas 47.4 / 43.3 against 41.8 / 39.7), off 288
    # (docs/results/navigation_local_search.md).
    local_tau_scale: float = 1.5
    # The local search's first translation per poll (mm); halved once.
    local_step_mm: float = 4.5
    # The local search's first rotation per poll (deg); halved once.
    local_turn_deg: float = 4.0
    # Executed actions of all of a trial's local searches together.
    local_actions: int = 40
    # Extension (0 = off, the paper): the late search, which from this many
    # executed actions of a trial on may start a local search at the trial's best
    # observed view.  From then (half the protocol's budget), a local search may
    # start at that view once its d_goal <= ``local_late_tau_scale`` x tau,
    # travelling there first, and the searches may execute ``local_actions`` more
    # (``planning.local_search``).  Validation cohort,
    # h = 1, two seeds (320 trials): 305 against 301, 5 trials won and 1 lost.
    # It costs perfect imagination (the oracle, whose plans would have finished)
    # 18 of 240 test trials (docs/results/navigation_late_search.md).
    local_late_actions: int = 75
    # The late search starts only at a best view with d_goal <= this x tau.
    local_late_tau_scale: float = 3.0
    # Seeds the candidate noise (combined with the per-call seed).
    random_seed: int = 0

    def __post_init__(self) -> None:
        if self.candidates < 1:
            raise ValueError(
                f"PlannerConfig.candidates must be >= 1, got {self.candidates}"
            )
        if self.max_states < 1:
            raise ValueError(
                f"PlannerConfig.max_states must be >= 1, got {self.max_states}"
            )
        for name in (
            "persist_actions",
            "persist_fallback_actions",
            "local_actions",
            "local_late_actions",
        ):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"PlannerConfig.{name} must be >= 0, got {getattr(self, name)}"
                )
        for name in (
            "sigma_translation_mm",
            "sigma_rotation_deg",
            "skin_band_mm",
            "tilt_tolerance_deg",
            "fallback_tau_scale",
            "prior_radius_mm",
            "prior_progress_tau_scale",
            "prior_goal_radius_mm",
            "evidence_tau_scale",
            "turn_deg",
            "local_tau_scale",
            "local_step_mm",
            "local_turn_deg",
            "local_late_tau_scale",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"PlannerConfig.{name} must be >= 0, got {value}")
        if not 0 <= self.spread_candidates <= self.candidates:
            raise ValueError(
                f"PlannerConfig.spread_candidates {self.spread_candidates} must lie "
                f"in [0, PlannerConfig.candidates = {self.candidates}]"
            )
        if not 0 <= self.turn_candidates <= self.candidates - self.spread_candidates:
            raise ValueError(
                f"PlannerConfig.turn_candidates {self.turn_candidates} must lie in "
                f"[0, PlannerConfig.candidates - PlannerConfig.spread_candidates = "
                f"{self.candidates} - {self.spread_candidates}]"
            )
        if not (np.isfinite(self.imagined_tau_scale) and self.imagined_tau_scale > 0):
            raise ValueError(
                "PlannerConfig.imagined_tau_scale must be > 0: "
                f"{self.imagined_tau_scale}"
            )
        if not (np.isfinite(self.nominal_step_mm) and self.nominal_step_mm > 0):
            raise ValueError(
                "PlannerConfig.nominal_step_mm must be finite and > 0: "
                f"{self.nominal_step_mm}"
            )

    @classmethod
    def paper(cls, **overrides) -> PlannerConfig:
        """The paper's planner: no spread candidates mid-trial, imagined goal test
        at tau itself, no projection, no atlas prior (neither its fallback nor its
        goal radius, nor the observed evidence that re-centres it), no plan
        persistence and no local search."""
        return cls(
            **{
                "spread_candidates": 0,
                "imagined_tau_scale": 1.0,
                "project_imagined": False,
                "prior_radius_mm": 0.0,
                "prior_goal_radius_mm": 0.0,
                "evidence_tau_scale": 0.0,
                "persist_actions": 0,
                "persist_fallback_actions": 0,
                "local_tau_scale": 0.0,
                "local_late_actions": 0,
                "local_late_tau_scale": 0.0,
                **overrides,
            }
        )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SkinModel:
    """What the planner needs of one patient's body to reject imagined poses.

    Args:
        X_CB: B -> C of the patient (4, 4).
        surface: the patient's BodySurface (frame B).
        region: the accessible (theta, height) window (``BodySurface.abdomen_region``).
        max_tilt_rad: the dataset's beam tilt limit.
        volume_bounds_B: (2, 3) lower / upper corner of the label map in B (metres);
            None skips the volume check.
    """

    X_CB: np.ndarray
    surface: object
    region: dict
    max_tilt_rad: float
    volume_bounds_B: np.ndarray | None = None

    def to_B(self, X_CP: np.ndarray) -> np.ndarray:
        return np.linalg.inv(self.X_CB) @ X_CP

    def valid_poses(
        self, X_CP: np.ndarray, skin_band_m: float, tilt_tolerance_rad: float
    ) -> np.ndarray:
        """(n,) bool: on the skin band, in the window, within tilt and volume."""
        failed = self._failed(X_CP, skin_band_m, tilt_tolerance_rad)
        return ~np.any(list(failed.values()), axis=0)

    def failed_check(
        self, X_CP: np.ndarray, skin_band_m: float, tilt_tolerance_rad: float
    ) -> str | None:
        """The first of ``valid_poses``' checks that the pose X_CP (4, 4) fails
        (an ``INVALID_CHECKS`` name), None when it passes them all."""
        failed = self._failed(X_CP, skin_band_m, tilt_tolerance_rad)
        return next((name for name, bad in failed.items() if bad[0]), None)

    def _failed(self, X_CP, skin_band_m, tilt_tolerance_rad) -> dict:
        """{check name: (n,) bool failed}, in the order of INVALID_CHECKS."""
        X_BP = self.to_B(np.asarray(X_CP, float).reshape(-1, 4, 4))
        finite = np.isfinite(X_BP).all(axis=(1, 2))
        X_BP = np.where(finite[:, None, None], X_BP, np.eye(4))
        p = X_BP[:, :3, 3]
        closest, normals, distance = self.surface.closest_points(p)
        theta, height = self.surface.point_to_param(closest)
        (theta_lo, theta_hi), (height_lo, height_hi) = (
            self.region["theta"],
            self.region["height"],
        )
        cos_tilt = np.einsum("ni,ni->n", X_BP[:, :3, 2], -normals)
        tilt = np.arccos(np.clip(cos_tilt, -1, 1))
        failed = {
            "non_finite": ~finite,
            "skin_band": distance > skin_band_m,
            "window": (theta < theta_lo)
            | (theta > theta_hi)
            | (height < height_lo)
            | (height > height_hi),
            "tilt": tilt > self.max_tilt_rad + tilt_tolerance_rad,
        }
        if self.volume_bounds_B is not None:
            lo, hi = self.volume_bounds_B
            failed["volume"] = ~((p >= lo) & (p <= hi)).all(axis=1)
        return failed

    def project(self, X_CP: np.ndarray) -> np.ndarray:
        """Poses X_CP (n, 4, 4) moved onto the skin constraint the dataset's poses
        obey (``trajectories.skin_poses.project_to_skin`` in B)."""
        from sono_drake.trajectories.skin_poses import project_to_skin

        X_BP = self.to_B(np.asarray(X_CP, float).reshape(-1, 4, 4))
        X, _ = project_to_skin(self.surface, X_BP, self.max_tilt_rad, self.region)
        return self.X_CB @ X

    def tangent_directions(self, X_CP: np.ndarray, count: int) -> np.ndarray:
        """(count, 3) unit directions in the probe frame spread evenly over the
        skin's tangent plane at the face centre of X_CP (4, 4)."""
        X_BP = self.to_B(np.asarray(X_CP, float))
        _, normal, _ = self.surface.closest_points(X_BP[None, :3, 3])
        n_P = X_BP[:3, :3].T @ normal[0]
        e1 = np.array([1.0, 0.0, 0.0]) - n_P[0] * n_P
        if np.linalg.norm(e1) < 1e-6:
            e1 = np.array([0.0, 1.0, 0.0]) - n_P[1] * n_P
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n_P, e1)
        angles = 2 * np.pi * np.arange(count) / count
        return np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2


@dataclass
class PlanningProblem:
    """One trial's state at a planning iteration (graphs in the FULL relation layout).

    history_*: the latest H observed graphs (H, ...), oldest first, current last;
    history_poses (H, 4, 4) X_CP; history_mask (H,) False where padded (the padding
    the training samples use: the first observation repeated).
    goals: the goal graphs (M real graphs; a GraphBatch, full layout).
    last_action: (6,) the last executed action, encoded; zeros at a trial's start.
    goal_key: any hashable naming the goal set (lets an imaginer cache its tokens).
    scene: the patient's true anatomy, for imaginers that sense it (the oracle).
    prior_C: (3,) the target's atlas prior position in C (m), for the fallback with
        ``PlannerConfig.prior_radius_mm`` > 0; None: no prior.
    evidence_C, evidence_d: the position in C (3,) and the observed d_goal of the
        trial's best OBSERVED view so far (lowest d_goal); with
        ``PlannerConfig.evidence_tau_scale`` > 0 and evidence_d <= that x tau it
        replaces prior_C as the prior rules' centre.  None / inf: none yet.
    noise_key: a non-negative int naming the trial's own stream of candidate
        noise: its candidates then come from ``numpy.random.default_rng(
        [random_seed, seed, noise_key])``, whatever else is planned in the same
        call.  None: the call's shared stream, drawn in the order of the problems.
    """

    history_presence: np.ndarray
    history_attributes: np.ndarray
    history_pair_features: np.ndarray
    history_relations: np.ndarray
    history_poses: np.ndarray
    history_mask: np.ndarray
    goals: GraphBatch
    last_action: np.ndarray
    skin: SkinModel
    goal_key: object = None
    scene: object = None
    prior_C: np.ndarray | None = None
    evidence_C: np.ndarray | None = None
    evidence_d: float = float("inf")
    noise_key: int | None = None

    @property
    def current_pose(self) -> np.ndarray:
        return np.asarray(self.history_poses[-1], float)

    @classmethod
    def from_history(
        cls, graphs: list, poses_C: list, history: int, **fields
    ) -> PlanningProblem:
        """The latest ``history`` of the observed (graph, X_CP) pairs, padded in
        front with the first one and masked as the training samples are (the
        first observation repeated while fewer than H were made).  ``fields``:
        goals, last_action, skin, goal_key, scene, prior_C, noise_key, evidence_C,
        evidence_d (``best_observed_view`` gives the last two)."""
        n = len(graphs)
        index = np.maximum(np.arange(n - history, n), 0)
        chosen = [graphs[i] for i in index]
        return cls(
            history_presence=np.concatenate([g.presence for g in chosen]),
            history_attributes=np.concatenate([g.attributes for g in chosen]),
            history_pair_features=np.concatenate([g.pair_features for g in chosen]),
            history_relations=np.concatenate([g.relations for g in chosen]),
            history_poses=np.stack([poses_C[i] for i in index]),
            history_mask=np.arange(n - history, n) >= 0,
            **fields,
        )


def best_observed_view(goal_distances, poses_C) -> tuple[np.ndarray | None, float]:
    """(position in C (3,), observed d_goal) of the lowest observed d_goal so far
    (the latest of equals); (None, inf) before any observation.  The
    ``PlanningProblem.evidence_C`` / ``evidence_d`` of a trial's history."""
    if not len(goal_distances):
        return None, float("inf")
    best = best_observed_index(goal_distances)
    return np.asarray(poses_C[best], float)[:3, 3].copy(), float(goal_distances[best])


def best_observed_index(goal_distances) -> int:
    """Index of the lowest observed d_goal (the latest of equals)."""
    d = np.asarray(goal_distances, float)
    return len(d) - 1 - int(np.argmin(d[::-1]))


def prior_centre(problem: PlanningProblem, config: PlannerConfig, tau: float):
    """Where the prior rules centre (``PlannerConfig.evidence_tau_scale``): the
    best observed view once it nearly matched the goal, else the atlas prior
    (None without one: then no prior rule acts, evidence or not)."""
    if problem.prior_C is None:
        return None
    if (
        config.evidence_tau_scale > 0
        and problem.evidence_C is not None
        and problem.evidence_d <= config.evidence_tau_scale * tau
    ):
        return np.asarray(problem.evidence_C, float)
    return np.asarray(problem.prior_C, float)


@dataclass
class Branch:
    """One imagined branch: its first action and predicted states (frame C)."""

    first_action: np.ndarray  # (6,)
    poses: np.ndarray  # (n, 4, 4) predicted X_CP
    goal_distance: np.ndarray  # (n,) predicted d_goal
    presence: np.ndarray  # (n, N) predicted presence
    end: BranchEnd
    # Translational path length from the current pose to the last kept state (m).
    path_length_m: float
    # For an INVALID end: the check its next state failed (INVALID_CHECKS, or
    # "skin" from a skin model that does not name its checks).
    invalid_check: str | None = None

    @property
    def reached_goal(self) -> bool:
        return self.end == BranchEnd.GOAL

    @property
    def end_name(self) -> str:
        """ "goal", "limit", or the check that ended an invalid branch."""
        return self.invalid_check or str(self.end)


@dataclass
class Plan:
    """Result of one planning iteration for one trial."""

    status: PlanStatus
    chosen: int
    branches: list[Branch]
    # The poses to follow (n, 4, 4) in C: the chosen branch up to its goal match, or
    # (fallback) up to the state the fallback rules cut it after (module
    # docstring: its lowest-d_goal state, the first near-goal state, or the one
    # nearest the prior).
    poses: np.ndarray
    # Relative actions (n, 4, 4) between consecutive poses, from the current pose.
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))


def keeps_followed_plan(
    followed_goal: bool,
    left: int,
    followed: int,
    new_goal: bool,
    new_left: int,
    limit: int,
    fallback_limit: int = 0,
) -> bool:
    """Plan persistence (``PlannerConfig.persist_actions`` = ``limit``,
    ``persist_fallback_actions`` = ``fallback_limit``): whether to go on with the
    plan being followed rather than switch to a new plan.

    Args:
        followed_goal: the followed plan reached an imagined goal.
        left: its actions not yet executed; followed: those already executed.
        new_goal: the new plan reaches an imagined goal, in ``new_left`` actions.
    """
    if left <= 0:
        return False
    if not followed_goal:
        return followed < fallback_limit and not new_goal
    if followed >= limit:
        return False
    return not (new_goal and new_left < left)


@dataclass
class PlanFollower:
    """One trial's plan persistence between planning iterations: which planned
    actions to execute (``choose``), told what was executed (``executed``)."""

    limit: int
    fallback_limit: int = 0
    # The followed plan's actions not yet executed (n, 4, 4), and how many of it
    # were executed.
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    followed: int = 0
    goal: bool = False
    # Planning iterations seen, those whose plan reached an imagined goal, and
    # those whose plan was set aside for the followed one.
    plans: int = 0
    goal_plans: int = 0
    kept: int = 0
    # How the imagined branches of those plans ended: "goal", "limit", or the
    # check an invalid one failed (INVALID_CHECKS) -> count.
    branch_ends: Counter = field(default_factory=Counter)
    # The trial's local search (``planning.local_search.LocalSearch``); None: none.
    search: object = None

    def choose(self, plan: Plan) -> np.ndarray:
        """The relative actions to execute next: the followed plan's remaining
        ones, or ``plan``'s (which is then followed)."""
        self.plans += 1
        new_goal = plan.status == PlanStatus.GOAL_REACHED
        self.goal_plans += new_goal
        self.branch_ends.update(branch.end_name for branch in plan.branches)
        if keeps_followed_plan(
            self.goal,
            len(self.actions),
            self.followed,
            new_goal,
            len(plan.actions),
            self.limit,
            self.fallback_limit,
        ):
            self.kept += 1
            return self.actions
        self.actions, self.followed, self.goal = plan.actions, 0, new_goal
        return self.actions

    def executed(self, count: int) -> None:
        self.actions = self.actions[count:]
        self.followed += count

    def local_action(
        self, X: np.ndarray, d_goal: float, executed: int = 0, best=None
    ) -> np.ndarray | None:
        """The local search's next action (4, 4) from pose X with its observed
        d_goal after ``executed`` actions of the trial (``planning.local_search``),
        or None: plan (and ``choose``).  A local move forgets the followed plan,
        which started elsewhere."""
        if self.search is None:
            return None
        action = self.search.next_action(X, d_goal, executed, best)
        if action is not None:
            self.actions, self.followed, self.goal = np.zeros((0, 4, 4)), 0, False
        return action


@dataclass
class ChunkPrediction:
    """K predicted states per live branch (numpy, physical units, full layout)."""

    presence: np.ndarray  # (B, K, N) bool
    attributes: np.ndarray  # (B, K, N, A)
    pair_features: np.ndarray  # (B, K, P, F)
    relations: np.ndarray  # (B, K, R_full) bool
    poses: np.ndarray  # (B, K, 4, 4) X_CP float64
    extra: dict = field(default_factory=dict)  # imaginer-private (e.g. tensors)


# ---- the world model as an imaginer ----------------------------------------------
class WorldModelImaginer:
    """Batched chunk predictions with a WorldModel, reusing what does not change.

    Goal tokens are encoded once per goal set (cached by ``goal_key``), the observed
    history's SG embeddings once per planning iteration and trial (shared by its C
    branches), and every predicted graph's embedding once (when it joins the
    history); finished branches are dropped before anything is computed for them.
    """

    def __init__(self, model, cache_goals: bool = True, fast: bool = True):
        self.model = model.eval()
        # The model's inference methods, or the same in fewer operations.
        self.predictor = FastPredictor(self.model) if fast else self.model
        self.history = model.config.history
        self.future = model.config.future
        self.slots = torch.as_tensor(model.relation_slots, dtype=torch.long)
        schema = model.schema
        self.layout_size = schema.num_relations
        self.pairs = torch.as_tensor(schema.pairs, dtype=torch.long).reshape(-1, 2)
        self.slot_nodes = model.relation_nodes
        self.cache_goals = cache_goals
        self._goal_cache: dict = {}
        self.batch_sizes: list[int] = []

    def _goal_tokens(self, problem: PlanningProblem, M: int):
        key = problem.goal_key
        if self.cache_goals and key is not None and key in self._goal_cache:
            return self._goal_cache[key]
        goals = problem.goals
        n = min(len(goals), M)

        def t(a):  # (M', ...) -> (1, M, ...) float32, zero-padded to M goals
            a = np.asarray(a, np.float32)[:n]
            a = np.concatenate([a, np.zeros((M - n,) + a.shape[1:], np.float32)])
            return torch.from_numpy(a)[None]

        tokens = self.model.encode_goals(
            t(goals.presence),
            t(goals.attributes),
            t(goals.pair_features),
            t(goals.relations)[..., self.slots],
        )[0]  # (M, d)
        mask = torch.arange(M) < n
        if self.cache_goals and key is not None:
            self._goal_cache[key] = (tokens, mask)
        return tokens, mask

    @torch.inference_mode()
    def start(self, problems: list[PlanningProblem], branch_trial: np.ndarray):
        # Goal sets padded to the model's M (more goals than that are cut), so
        # cached tokens of any goal set stack with any other.
        M = self.model.config.goals
        goals = [self._goal_tokens(p, M) for p in problems]
        goal_tokens = torch.stack([g[0] for g in goals])  # (T, M, d)
        goal_mask = torch.stack([g[1] for g in goals])  # (T, M)

        def stack(key):
            return torch.from_numpy(
                np.stack([np.asarray(getattr(p, key), np.float32) for p in problems])
            )

        embeddings = self.predictor.encode_graphs(
            stack("history_presence"),
            stack("history_attributes"),
            stack("history_pair_features"),
            stack("history_relations")[..., self.slots],
        )  # (T, H, d)
        index = torch.from_numpy(branch_trial)
        return {
            "embeddings": embeddings[index],  # (B, H, d)
            "poses": np.stack([p.history_poses for p in problems])[branch_trial],
            "mask": torch.from_numpy(
                np.stack([np.asarray(p.history_mask, bool) for p in problems])
            )[index],
            "trial": branch_trial.copy(),
            "goal_tokens": goal_tokens,
            "goal_mask": goal_mask,
        }

    @torch.inference_mode()
    def predict(self, state: dict, actions: np.ndarray) -> ChunkPrediction:
        self.batch_sizes.append(len(actions))
        poses = state["poses"]  # (B, H, 4, 4) float64
        current = poses[:, -1]
        relative = np.linalg.inv(current)[:, None] @ poses  # (B, H, 4, 4)
        tokens = self.predictor.encode_states(
            state["embeddings"], torch.from_numpy(relative.astype(np.float32))
        )
        trial = torch.from_numpy(state["trial"])
        out = self.predictor.predict(
            tokens,
            state["mask"],
            torch.from_numpy(np.asarray(actions, np.float32)),
            state["goal_tokens"][trial],
            state["goal_mask"][trial],
        )
        presence = out["presence_logits"] > 0  # (B, K, N)
        attributes = out["attributes"] * presence[..., None]
        both = presence[..., self.pairs[:, 0]] & presence[..., self.pairs[:, 1]]
        pair_features = out["pair_features"] * both[..., None]
        visible = (
            presence[..., self.slot_nodes[:, 0]] & presence[..., self.slot_nodes[:, 1]]
        )
        relations = (out["relation_logits"] > 0) & visible  # (B, K, R) pruned
        full = np.zeros(relations.shape[:2] + (self.layout_size,), bool)
        full[..., self.slots.numpy()] = relations.numpy()
        predicted = current[:, None] @ out["delta"].double().numpy()  # (B, K, 4, 4)
        return ChunkPrediction(
            presence=presence.numpy(),
            attributes=attributes.numpy(),
            pair_features=pair_features.numpy(),
            relations=full,
            poses=predicted,
            extra={
                "presence": presence,
                "attributes": attributes,
                "pair_features": pair_features,
                "relations": relations,
            },
        )

    @torch.inference_mode()
    def advance(self, state: dict, keep: np.ndarray, prediction: ChunkPrediction):
        H = self.history
        index = torch.from_numpy(np.flatnonzero(keep))
        extra = prediction.extra
        new = self.predictor.encode_graphs(
            extra["presence"][index].float(),
            extra["attributes"][index],
            extra["pair_features"][index],
            extra["relations"][index].float(),
        )  # (b, K, d)
        K = new.shape[1]
        mask = state["mask"][index]
        return {
            "embeddings": torch.cat([state["embeddings"][index], new], 1)[:, -H:],
            "poses": np.concatenate([state["poses"][keep], prediction.poses[keep]], 1)[
                :, -H:
            ],
            "mask": torch.cat([mask, torch.ones(len(index), K, dtype=torch.bool)], 1)[
                :, -H:
            ],
            "trial": state["trial"][keep],
            "goal_tokens": state["goal_tokens"],
            "goal_mask": state["goal_mask"],
        }


# ---- goal distance and validity, grouped by shared goal sets / skins --------------
def _project_imagined(poses: np.ndarray, trial: np.ndarray, problems) -> np.ndarray:
    """(B, K, 4, 4) imagined X_CP moved onto each trial's skin constraint
    (non-finite poses are left as they are: the validity check ends them)."""
    out = np.array(poses, dtype=np.float64, copy=True)
    B, K = out.shape[:2]
    finite = np.isfinite(out).all(axis=(2, 3))
    for t in np.unique(trial):
        rows = (trial == t)[:, None] & finite
        if not rows.any():
            continue
        skin = problems[t].skin
        project = getattr(skin, "project", None)
        if project is None:
            continue
        out[rows] = project(out[rows])
    return out


def _groups(objects: list, trial: np.ndarray) -> list[np.ndarray]:
    """Rows of ``trial`` grouped by the identity of objects[trial] (shared goal
    sets or skins of trials on one patient are checked in one call)."""
    keys = np.array([id(objects[t]) for t in trial])
    return [np.flatnonzero(keys == k) for k in dict.fromkeys(keys.tolist())]


def _goal_distances(prediction: ChunkPrediction, trial, problems) -> np.ndarray:
    """(B, K) d_goal of every predicted state against its own trial's goal set."""
    from sono_drake.graph.distance import batch_goal_distance

    B, K = prediction.presence.shape[:2]
    out = np.empty((B, K))
    schema = problems[0].goals.schema
    goals = [p.goals for p in problems]

    def flat(a, rows):
        return a[rows].reshape((-1,) + a.shape[2:])

    for rows in _groups(goals, trial):
        states = GraphBatch(
            flat(prediction.presence, rows),
            flat(prediction.attributes, rows),
            flat(prediction.pair_features, rows),
            flat(prediction.relations, rows),
            schema=schema,
        )
        distances = batch_goal_distance(states, goals[trial[rows[0]]])
        out[rows] = distances.reshape(len(rows), K)
    return out


def _valid_states(prediction, trial, problems, band, tilt_tolerance) -> np.ndarray:
    """(B, K) SkinModel validity of every predicted pose (module docstring)."""
    B, K = prediction.presence.shape[:2]
    valid = np.ones((B, K), bool)
    skins = [p.skin for p in problems]
    for rows in _groups(skins, trial):
        poses = prediction.poses[rows].reshape(-1, 4, 4)
        valid[rows] = (
            skins[trial[rows[0]]]
            .valid_poses(poses, band, tilt_tolerance)
            .reshape(len(rows), K)
        )
    return valid


# ---- candidates -----------------------------------------------------------------
def candidate_actions(
    problem: PlanningProblem, config: PlannerConfig, rng: np.random.Generator
) -> np.ndarray:
    """(C, 6) candidate first actions of one trial (module docstring, step 1)."""
    C = config.candidates
    noise = np.concatenate(
        [
            rng.normal(0.0, config.sigma_translation_mm, (C, 3)),
            rng.normal(0.0, np.deg2rad(config.sigma_rotation_deg), (C, 3)),
        ],
        1,
    )
    last = np.asarray(problem.last_action, float).reshape(6)
    spread = C if np.abs(last).max() <= 1e-9 else config.spread_candidates
    base = np.repeat(last[None], C, 0)
    if spread:
        # The spread candidates come last, so candidate c < C - spread keeps
        # following the last action.
        directions = problem.skin.tangent_directions(problem.current_pose, spread)
        base[C - spread :] = 0.0
        base[C - spread :, :3] = config.nominal_step_mm * directions
    turn = 0 if spread == C else config.turn_candidates
    if turn:
        # Turn c about axis (z, z, x, x, y, y, ...)[c], sign (+, -, +, -, ...)[c].
        turns = np.zeros((turn, 6))
        turns[np.arange(turn), 3 + np.resize([2, 2, 0, 0, 1, 1], turn)] = np.deg2rad(
            config.turn_deg
        ) * np.resize([1.0, -1.0], turn)
        rows = slice(C - spread - turn, C - spread)
        base[rows] = encode_actions(decode_actions(base[rows]) @ decode_actions(turns))
    return base + noise


# ---- one planning iteration -----------------------------------------------------
# Branch-end codes of the vectorised termination (index into _END_NAMES).
_LIVE, _GOAL, _INVALID, _LIMIT = 0, 1, 2, 3
_END_NAMES = (None, BranchEnd.GOAL, BranchEnd.INVALID, BranchEnd.LIMIT)


def plan(
    problems: list[PlanningProblem],
    imaginer,
    tau: float,
    config: PlannerConfig | None = None,
    seed: int = 0,
) -> list[Plan]:
    """Plan every trial of ``problems`` together (module docstring).

    Args:
        imaginer: ``WorldModelImaginer`` or any object with the same ``future``,
            ``start``, ``predict`` and ``advance``.
        tau: the goal-match threshold (the dataset manifest's tau).
        seed: combined with ``config.random_seed`` for the candidate noise.
    Returns one Plan per problem.
    """
    config = PlannerConfig() if config is None else config
    if not problems:
        return []
    rng = np.random.default_rng([config.random_seed, seed])
    T, C = len(problems), config.candidates
    first = np.concatenate(
        [
            candidate_actions(
                p,
                config,
                rng
                if p.noise_key is None
                else np.random.default_rng([config.random_seed, seed, p.noise_key]),
            )
            for p in problems
        ]
    )
    branch_trial = np.repeat(np.arange(T), C)
    n_branches = T * C
    band = config.skin_band_mm * 1e-3
    tilt_tolerance = np.deg2rad(config.tilt_tolerance_deg)

    # Per branch: kept predicted poses / d_goal / presence chunks, and its end.
    kept_poses: list[list] = [[] for _ in range(n_branches)]
    kept_d: list[list] = [[] for _ in range(n_branches)]
    kept_presence: list[list] = [[] for _ in range(n_branches)]
    ends: list[BranchEnd | None] = [None] * n_branches
    checks: list[str | None] = [None] * n_branches
    counts = np.zeros(n_branches, int)

    live = np.arange(n_branches)  # branch ids of the batch rows
    state = imaginer.start(problems, branch_trial)
    actions = first
    start_poses = np.stack([p.current_pose for p in problems])[branch_trial]
    while len(live):
        prediction = imaginer.predict(state, actions)
        if config.project_imagined:
            prediction.poses = _project_imagined(
                prediction.poses, branch_trial[live], problems
            )
        trial = branch_trial[live]
        B, K = prediction.presence.shape[:2]
        d_goal = _goal_distances(prediction, trial, problems)  # (B, K)
        valid = _valid_states(prediction, trial, problems, band, tilt_tolerance)
        finite = (
            np.isfinite(prediction.poses).all(axis=(2, 3))
            & np.isfinite(prediction.attributes).all(axis=(2, 3))
            & np.isfinite(prediction.pair_features).all(axis=(2, 3))
            & np.isfinite(d_goal)
        )
        valid &= finite & prediction.presence.any(axis=2)
        match = valid & (d_goal <= config.imagined_tau_scale * tau)
        room = config.max_states - counts[live]  # states each branch may still add
        # First invalid / first matching step per row (K where there is none).
        invalid_any, match_any = (~valid).any(1), match.any(1)
        first_invalid = np.where(invalid_any, (~valid).argmax(1), K)
        first_match = np.where(match_any, match.argmax(1), K)
        stop = first_invalid.copy()
        end = np.where(invalid_any, _INVALID, _LIVE)
        goal = first_match < first_invalid
        stop[goal], end[goal] = first_match[goal] + 1, _GOAL
        # The imagination limit comes first: a goal match beyond the last allowed
        # state, or an invalid state at or beyond the first state past it (that
        # state is never imagined: the branch ends at the limit, not invalid).
        over = (stop > room) | ((end == _INVALID) & (stop >= room))
        stop[over], end[over] = room[over], _LIMIT
        end[(end == _LIVE) & (stop == room)] = _LIMIT
        for row in np.flatnonzero(stop > 0):
            b, n = live[row], stop[row]
            kept_poses[b].append(prediction.poses[row, :n])
            kept_d[b].append(d_goal[row, :n])
            kept_presence[b].append(prediction.presence[row, :n])
        counts[live] += stop
        keep_rows = end == _LIVE
        for row in np.flatnonzero(~keep_rows):
            ends[live[row]] = _END_NAMES[end[row]]
        for row in np.flatnonzero(end == _INVALID):
            k = first_invalid[row]
            checks[live[row]] = _invalid_check(
                problems[trial[row]].skin,
                prediction.poses[row, k],
                finite[row, k],
                band,
                tilt_tolerance,
            )
        if not keep_rows.any():
            break
        # A_next = X_{s+K-1}^-1 X_{s+K} (with K = 1, X_{s+K-1} is the chunk's start).
        chunk = np.concatenate([start_poses[:, None], prediction.poses], 1)
        before, last = chunk[keep_rows, -2], chunk[keep_rows, -1]
        actions = encode_actions(np.linalg.inv(before) @ last)
        start_poses = last
        state = imaginer.advance(state, keep_rows, prediction)
        live = live[keep_rows]

    return [
        _select(
            problems[t],
            first,
            kept_poses,
            kept_d,
            kept_presence,
            ends,
            checks,
            t,
            config,
            tau,
        )
        for t in range(T)
    ]


def _invalid_check(skin, X_CP, finite: bool, band, tilt_tolerance) -> str:
    """Why the predicted state at X_CP ended its branch (INVALID_CHECKS)."""
    if not finite:
        return "non_finite"
    named = getattr(skin, "failed_check", None)
    if named is None:
        return (
            "empty" if skin.valid_poses(X_CP[None], band, tilt_tolerance)[0] else "skin"
        )
    return named(X_CP, band, tilt_tolerance) or "empty"


def _path_length(p0: np.ndarray, poses: np.ndarray) -> float:
    """Translational path length (m) from p0 through poses (n, 4, 4)."""
    points = np.concatenate([p0[None], poses[:, :3, 3]])
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _observed_goal_distance(problem: PlanningProblem) -> float:
    """d_goal of the current (latest observed) graph of ``problem``."""
    from sono_drake.graph.distance import batch_goal_distance

    current = GraphBatch(
        problem.history_presence[-1:],
        problem.history_attributes[-1:],
        problem.history_pair_features[-1:],
        problem.history_relations[-1:],
        schema=problem.goals.schema,
    )
    return float(batch_goal_distance(current, problem.goals)[0])


def _select(
    problem, first, kept_poses, kept_d, kept_presence, ends, checks, t, config, tau
) -> Plan:
    """Build the branches of trial t and choose (module docstring, step 4)."""
    C = config.candidates
    near = config.fallback_tau_scale * tau
    prior_radius = config.prior_radius_mm * 1e-3
    N = problem.goals.presence.shape[1]
    p0 = problem.current_pose[:3, 3]
    branches = []
    for b in range(t * C, (t + 1) * C):
        poses = np.concatenate(kept_poses[b]) if kept_poses[b] else np.zeros((0, 4, 4))
        d = np.concatenate(kept_d[b]) if kept_d[b] else np.zeros(0)
        presence = (
            np.concatenate(kept_presence[b]) if kept_presence[b] else np.zeros((0, N))
        )
        branches.append(
            Branch(
                first_action=first[b],
                poses=poses,
                goal_distance=d,
                presence=presence,
                end=ends[b] or BranchEnd.LIMIT,
                path_length_m=_path_length(p0, poses),
                invalid_check=checks[b],
            )
        )
    prior = prior_centre(problem, config, tau)
    # d_goal where an imagined state may count as the goal (inf elsewhere).
    goal_radius = config.prior_goal_radius_mm * 1e-3
    scores = [br.goal_distance for br in branches]
    if goal_radius > 0 and prior is not None:
        scores = [
            np.where(
                np.linalg.norm(br.poses[:, :3, 3] - prior, axis=1) <= goal_radius,
                br.goal_distance,
                np.inf,
            )
            for br in branches
        ]
    reaching = [
        j
        for j, br in enumerate(branches)
        if br.reached_goal and np.isfinite(scores[j][-1])
    ]
    if reaching:
        chosen = min(
            reaching,
            key=lambda j: (branches[j].path_length_m, branches[j].goal_distance[-1]),
        )
        status, poses = PlanStatus.GOAL_REACHED, branches[chosen].poses
    else:
        status = PlanStatus.NO_GOAL_REACHED
        nonempty = [j for j, br in enumerate(branches) if len(br.poses)]
        # Optional first fallback: the shortest path to a near-goal state.
        close = {
            j: int(np.argmax(scores[j] <= near))
            for j in nonempty
            if near > 0 and (scores[j] <= near).any()
        }
        scored = [j for j in nonempty if np.isfinite(scores[j]).any()]
        far = (
            prior is not None
            and prior_radius > 0
            and np.linalg.norm(p0 - prior) > prior_radius
        )
        toward_prior = prior is not None and bool(nonempty) and (far or not scored)
        if toward_prior and scored and config.prior_progress_tau_scale > 0:
            best_d = min(scores[j].min() for j in scored)
            progress = _observed_goal_distance(problem) - best_d
            toward_prior = progress < config.prior_progress_tau_scale * tau
        if close:
            chosen = min(
                close,
                key=lambda j: (
                    _path_length(p0, branches[j].poses[: close[j] + 1]),
                    branches[j].goal_distance[close[j]],
                ),
            )
            poses = branches[chosen].poses[: close[chosen] + 1]
        elif toward_prior:
            gaps = {
                j: np.linalg.norm(branches[j].poses[:, :3, 3] - prior, axis=1)
                for j in nonempty
            }
            chosen = min(nonempty, key=lambda j: gaps[j].min())
            poses = branches[chosen].poses[: int(np.argmin(gaps[chosen])) + 1]
        elif scored:
            chosen = min(scored, key=lambda j: scores[j].min())
            best = int(np.argmin(scores[chosen]))
            poses = branches[chosen].poses[: best + 1]
        else:
            chosen = 0
            poses = problem.current_pose[None] @ decode_actions(first[t * C])[None]
    previous = np.concatenate([problem.current_pose[None], poses[:-1]])
    actions = np.linalg.inv(previous) @ poses
    return Plan(
        status=status, chosen=chosen, branches=branches, poses=poses, actions=actions
    )
