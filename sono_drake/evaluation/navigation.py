"""Closed-loop navigation on held-out patients (the paper's Table II protocol).

Definitions the paper leaves open, pinned here:

- Trials: per target organ ``trials`` (paper: 120) spread evenly over the dataset's
  TEST patients (patient i gets trials // P, the first trials % P one more); a
  patient without a view of the target (its label map lacks the organ, or no view
  qualified) is left out for that target, and the others share its trials
  (``trial_patients``; navigation_config.json's ``patients_left_out``).  Start
  poses are drawn with the dataset's start-region rule (``trajectories.paths.
  sample_start_poses`` with the manifest's PathConfig: the lower / mid abdomen
  window, random array direction, tilt up to start_max_tilt_deg, at least
  min_start_to_target_mm from every target view) from ``numpy.random.
  default_rng((seed, 7919, patient index))``, with the starts' spacing lowered to
  ``start_spacing_mm`` so that enough fit; starts whose true (noise-free) graph
  already matches the target's goal set are excluded (the same starts at every
  observation-noise level).  The same starts serve every planner
  and execution horizon.  The number drawn per patient grows with the trials it
  takes (3 per trial of its largest target share, plus 8), so a run with another
  ``--trials`` draws other starts, not a prefix of these.
- d0: the surface-path distance from the start to the nearest hidden target-view
  pose of the target: the length of the straight segment in the skin's (theta,
  height) parameters mapped onto the skin (``surface_path_length``, 64 samples), the
  minimum over the target's views.  d_split = the median d0 of the TRAINING
  patients' trajectories (their start waypoint to the nearest view of their goal
  set, the same measure), fixed before any trial runs; near: d0 <= d_split.
- Goal poses never reach a planner: it gets the goal graphs (the patient's own goal
  set for the target; with ``goals`` other / others a training patient's,
  ``goal_sets``) and tau from the manifest (``NavigationConfig.tau``, when
  set, replaces it); the poses are used for starts, d0
  and the final position error only.  The planner's atlas prior
  (``PlannerConfig.prior_radius_mm``) is the mean target-view position of the
  TRAINING patients (``planning.patient_setup.target_priors``); ``prior``
  "retrieval" / "auto" takes it from the goal graphs and the training waypoints
  instead (``planning.prior_bank``).
- ``patients = "train"`` runs the same protocol on the training patients, to choose
  planner settings without the test patients; each one's prior then leaves its own
  views out.
- A trial: the environment (``planning.kinematic_env``) with a budget of 150
  executed actions; the world-model and oracle planners plan, execute ``h`` planned
  steps (1, 5 or 10), observe and replan; success = an observed goal match, checked
  after every executed step.  All active trials of one (planner, h) are planned
  together in one batch, each with its own streams of candidate and observation
  noise (seeded by the run's seed and the trial's index): what a trial draws
  does not depend on which other trials run beside it, so two settings can be
  compared trial by trial.  (The batched model calls may still round a row
  differently when the batch has another size.)  Greedy and random walk act
  per step (``planning.baselines``).
- Metrics per target, horizon and group (near, far, overall): successes / trials,
  success rate (% of trials), actions to goal (executed actions until the first
  observed match; mean and sd over successes), final position error
  (the minimum distance from the final face centre to the target's view positions,
  mm; mean and sd over successes) and the distance to the triangle they span
  (``final_region_error_mm``: the paper's text says both "the region defined by
  the three predefined target-view positions" and "the nearest reference
  target-view position", so both are given; the triangle's is never the
  larger); beyond the paper, the mean d0 of the successes
  (actions grow with it, so this is what a comparison of actions needs), the
  executed face-centre path (``path_mm``: the sum of the executed steps' lengths;
  mean and sd over successes) and SPL (success weighted by path length, Anderson et
  al. 2018: the mean over all trials of success x d0 / max(path, d0), in %).
  Every sd is the sample sd (n - 1 in the denominator; ``sample_sd``), as the
  paper's are (its overall sds follow from its near and far rows only so); none
  for fewer than two values.
- Reference paths: the dataset's own trajectories on the navigated patients, ended
  at their first waypoint within tau (``reference_rows``): the actions and final
  position error of following a path built with the hidden view pose.  Their
  final position error is the floor the goal test leaves: a trial ends at its
  first observed match, and along these paths that comes on average this far
  from the view.

Outputs (navigation.json last, so a failed run leaves nothing that looks
complete; a trial that raises is ended there as a failure, its record keeps
the ``error``, navigation.md lists it and the command warns, and the other
trials go on; only when every trial raises does the command fail):
navigation.json (planner -> target -> "execute_<h>" -> "near" | "far" |
"overall" -> {successes, trials, success_rate, actions_mean, actions_sd,
final_error_mm_mean, final_error_mm_sd, final_region_error_mm_mean,
final_region_error_mm_sd, d0_mm_mean, path_mm_mean, path_mm_sd, spl, errors};
success_rate and spl in %; errors: the trials that raised), navigation_trials.json
(every trial, with its executed path ``path_mm``, its lowest observed d_goal and
how far from a target view it was seen: ``best_goal_distance``,
``best_view_error_mm``; how near a target view its path came,
``nearest_view_mm``, and the lowest d_goal of the exact graphs along it,
``best_exact_goal_distance`` (the observed one without observation noise); a
planner's trials also
count their planning iterations, those that reached an imagined goal and the
plans set aside for a followed one: ``plans``,
``goal_plans``, ``plans_set_aside``; and how their imagined branches ended:
``branch_ends``, "goal", "limit" or the failed check of ``planning.planner.
INVALID_CHECKS`` -> count; the first observation-noise level's trials; greedy
and random walk, which do not plan, ran once for every h and are filed under
``execute_1`` alone),
with a noise sweep navigation_noise.json (noise level -> the navigation.json
layout) and navigation_noise_trials.json (noise level -> the
navigation_trials.json layout: every level's trials),
navigation_config.json (the resolved settings, planner config, tau and where it
came from, d_split, ``reference_paths``, and ``patients_left_out``: per target
the patients without a view of it, whose share of its trials the others took),
navigation.md (beside the paper's
Table II; where the failed trials ended, per noise level: how many came within
10 mm of a view and how many passed an exactly matching pose, ``failure_ends``;
with a noise sweep also its success rates), navigation_paths.png (executed paths and
imagined branches on the skin map), navigation_success.png (success rate vs d0
per planner) and navigation_efficiency.png (the successes' executed path vs d0,
beside the reference paths).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from sono_drake.errors import SonoDrakeError
from sono_drake.planning.patient_setup import distance_to_hull, target_priors
from sono_drake.planning.planner import PlannerConfig, best_observed_view
from sono_drake.planning.prior_bank import PRIORS

TARGETS = ("gallbladder", "pancreas")
PLANNERS = ("world_model", "oracle", "greedy", "random")
# The planners that plan (run once per --execute horizon); greedy and random walk
# run once for every horizon.
PLANNERS_THAT_PLAN = ("world_model", "oracle")
GROUPS = ("near", "far", "overall")

# Paper Table II (held-out CT cases): target -> h -> group ->
# (successes, trials, rate %, actions mean, sd, final error mm mean, sd).
PAPER_TABLE_II = {
    "gallbladder": {
        1: {
            "near": (52, 64, 81.25, 19.37, 11.76, 12.43, 11.86),
            "far": (41, 56, 73.21, 37.51, 15.67, 16.25, 11.77),
            "overall": (93, 120, 77.50, 27.37, 16.29, 14.11, 11.91),
        },
        5: {
            "near": (22, 64, 34.38, 19.64, 15.84, 15.32, 13.29),
            "far": (27, 56, 48.21, 38.59, 16.32, 12.14, 9.08),
            "overall": (49, 120, 40.83, 30.08, 18.57, 13.56, 11.16),
        },
        10: {
            "near": (25, 64, 39.06, 27.64, 28.30, 11.69, 9.60),
            "far": (21, 56, 37.50, 42.76, 25.40, 13.38, 11.04),
            "overall": (46, 120, 38.33, 34.54, 27.78, 12.46, 10.20),
        },
    },
    "pancreas": {
        1: {
            "near": (52, 65, 80.00, 18.33, 10.57, 15.15, 8.11),
            "far": (38, 55, 69.09, 33.18, 13.56, 13.10, 7.08),
            "overall": (90, 120, 75.00, 24.60, 13.96, 14.28, 7.72),
        },
        5: {
            "near": (19, 65, 29.23, 13.95, 22.02, 15.80, 9.58),
            "far": (9, 55, 16.36, 46.89, 34.60, 19.77, 3.52),
            "overall": (28, 120, 23.33, 24.54, 30.39, 17.08, 8.27),
        },
        10: {
            "near": (21, 65, 32.31, 17.57, 21.42, 12.38, 7.97),
            "far": (6, 55, 10.91, 58.00, 35.01, 16.80, 2.55),
            "overall": (27, 120, 22.50, 26.56, 29.70, 13.36, 7.33),
        },
    },
}

# Seed stream of the navigation starts (kept apart from the dataset's own draws).
_START_STREAM = 7919

# Where a trial's goal graphs come from (NavigationConfig.goals).
GOAL_SOURCES = ("own", "other", "others")


# What evaluate_navigation writes (navigation.json last).
NAVIGATION_OUTPUTS = (
    "navigation.json",
    "navigation_trials.json",
    "navigation_config.json",
    "navigation_noise.json",
    "navigation_noise_trials.json",
    "navigation_noise.png",
    "navigation.md",
    "navigation_paths.png",
    "navigation_success.png",
    "navigation_efficiency.png",
)


class NavigationEvalError(SonoDrakeError):
    """The navigation evaluation cannot run on these inputs (one line)."""


@dataclass(frozen=True)
class NavigationConfig:
    """Protocol settings (module docstring)."""

    # Trials per target organ, spread over the test patients.
    trials: int = 120
    # Execution horizons h (planned steps executed before replanning).
    execute: tuple[int, ...] = (1, 5, 10)
    # Planners to run, a subset of PLANNERS.
    planners: tuple[str, ...] = ("world_model",)
    # Executed actions per trial.
    budget: int = 150
    # Seeds the starts, the planners' candidate noise and the baselines' moves.
    seed: int = 0
    # Minimum spacing of the starts' face centres (mm).
    start_spacing_mm: float = 10.0
    # Trials whose executed paths and imagined branches are drawn (per target).
    pictures_per_target: int = 3
    # Goal graphs: the test patient's "own" target views; "other": those of one
    # training patient (test patient i gets training patient i mod n_train);
    # "others": the training patients in turn, trial by trial (``goal_sets``),
    # so every pairing is measured, not four.
    goals: str = "own"
    # Perception-noise levels P (planning.observation_noise); the first one fills
    # navigation.json, all of them the sweep (navigation_noise.json).
    observation_noise: tuple[float, ...] = (0.0,)
    # The patients navigated: "test" (the held-out protocol) or "train", for
    # choosing planner settings without looking at the test patients (the model
    # has seen these anatomies, so their rates are optimistic; compare settings,
    # not models).  With "train" the atlas prior of each patient leaves out that
    # patient's own views.
    patients: str = "test"
    # The goal-match threshold tau (d_goal <= tau is a match) for the observed and
    # imagined tests; None = the dataset manifest's.  A dataset built with other
    # patients (a validation split) derives its own tau: set the model's dataset's
    # here to compare like with like.
    tau: float | None = None
    # Stress test for an atypical anatomy (0 = the protocol): every trial's atlas
    # prior is displaced this far (mm) in a direction of C's coronal (x-z) plane
    # drawn from the seed and the trial index (``shifted_prior``), as if the
    # patient's target lay that far from the training patients' targets.
    prior_shift_mm: float = 0.0
    # The target prior of the planner's prior rules: "atlas" (the training
    # patients' mean target-view position, one per target), "retrieval" (per
    # goal set: where training views that look like the goal graphs were seen)
    # or "auto": the atlas prior unless the retrieved one lies beyond the default
    # goal radius from it (``planning.prior_bank``).  Measured no better than
    # the atlas prior (docs/results/navigation_retrieval_prior.md).
    prior: str = "atlas"
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        if self.trials < 1 or self.budget < 1:
            raise ValueError(
                "NavigationConfig.trials and NavigationConfig.budget must be >= 1"
            )
        if self.seed < 0:
            raise ValueError(f"NavigationConfig.seed must be >= 0: {self.seed}")
        if self.pictures_per_target < 1:
            raise ValueError(
                "NavigationConfig.pictures_per_target must be >= 1 (navigation_"
                f"paths.png draws them): {self.pictures_per_target}"
            )
        if not self.execute or min(self.execute) < 1:
            raise ValueError(f"NavigationConfig.execute must be >= 1: {self.execute}")
        if self.goals not in GOAL_SOURCES:
            raise ValueError(
                f"NavigationConfig.goals must be own, other or others: {self.goals}"
            )
        if self.patients not in ("test", "train"):
            raise ValueError(
                f"NavigationConfig.patients must be test or train: {self.patients}"
            )
        if self.patients == "train" and self.goals != "own":
            raise ValueError(
                f"NavigationConfig.goals {self.goals} (training patients' goals) "
                "needs NavigationConfig.patients test"
            )
        if not self.observation_noise or not all(
            0.0 <= p <= 1.0 for p in self.observation_noise
        ):
            raise ValueError(
                "NavigationConfig.observation_noise levels must lie in [0, 1]: "
                f"{self.observation_noise}"
            )
        if not (np.isfinite(self.prior_shift_mm) and self.prior_shift_mm >= 0):
            raise ValueError(
                f"NavigationConfig.prior_shift_mm must be >= 0: {self.prior_shift_mm}"
            )
        if self.prior not in PRIORS:
            raise ValueError(
                f"NavigationConfig.prior must be one of {PRIORS}: {self.prior!r}"
            )
        if self.tau is not None and not (np.isfinite(self.tau) and self.tau > 0):
            raise ValueError(f"NavigationConfig.tau must be > 0: {self.tau}")
        unknown = [p for p in self.planners if p not in PLANNERS]
        if unknown or not self.planners:
            raise ValueError(
                f"NavigationConfig.planners: unknown {unknown}; use {PLANNERS}"
            )

    def to_dict(self) -> dict:
        data = asdict(self)
        data["execute"] = list(self.execute)
        data["planners"] = list(self.planners)
        data["observation_noise"] = list(self.observation_noise)
        return data


def goal_tau(manifest: dict, config: NavigationConfig) -> float:
    """The goal-match threshold of a run: the config's, else the manifest's."""
    return float(manifest["tau"]["tau"]) if config.tau is None else float(config.tau)


# ---- geometry -------------------------------------------------------------------
def surface_path_length(surface, q0: np.ndarray, q1: np.ndarray, samples=64):
    """Length (m) of the straight (theta, height) segment q0 -> q1 on the skin.

    q0 (n, >= 2) and q1 (m, >= 2) skin parameters; returns (n, m).
    """
    q0 = np.asarray(q0, float).reshape(-1, q0.shape[-1])[:, :2]
    q1 = np.asarray(q1, float).reshape(-1, q1.shape[-1])[:, :2]
    s = np.linspace(0.0, 1.0, samples)
    path = q0[:, None, None] + s[None, None, :, None] * (
        q1[None, :, None] - q0[:, None, None]
    )  # (n, m, S, 2)
    points, _ = surface.param_to_point(
        path[..., 0].ravel(), path[..., 1].ravel(), clip=True
    )
    points = points.reshape(path.shape[:3] + (3,))
    return np.linalg.norm(np.diff(points, axis=2), axis=3).sum(axis=2)


def start_distances(surface, X_BP_starts, X_BP_views) -> np.ndarray:
    """(n,) d0: surface-path distance from each start to the nearest view (m)."""
    from sono_drake.trajectories.skin_poses import q_from_poses

    q_starts = q_from_poses(surface, np.asarray(X_BP_starts).reshape(-1, 4, 4))
    q_views = q_from_poses(surface, np.asarray(X_BP_views).reshape(-1, 4, 4))
    return surface_path_length(surface, q_starts, q_views).min(axis=1)


# ---- metrics --------------------------------------------------------------------
def summarize(records: list[dict], d_split_mm: float) -> dict:
    """{near, far, overall} -> metrics (module docstring) from trial records with
    d0_mm, success, actions, final_error_mm."""
    out = {}
    for group in GROUPS:
        if group == "near":
            chosen = [r for r in records if r["d0_mm"] <= d_split_mm]
        elif group == "far":
            chosen = [r for r in records if r["d0_mm"] > d_split_mm]
        else:
            chosen = list(records)
        won = [r for r in chosen if r["success"]]
        actions = np.array([r["actions"] for r in won], float)
        errors = np.array([r["final_error_mm"] for r in won], float)
        has_regions = all("final_region_error_mm" in r for r in won)
        regions = np.array(
            [r["final_region_error_mm"] for r in won] if has_regions else [], float
        )
        d0 = np.array([r["d0_mm"] for r in won], float)
        has_paths = all("path_mm" in r for r in chosen)
        paths = np.array([r["path_mm"] for r in won] if has_paths else [], float)

        out[group] = {
            "successes": len(won),
            "trials": len(chosen),
            "success_rate": round(100.0 * len(won) / len(chosen), 2)
            if chosen
            else None,
            "actions_mean": _stat(actions, np.mean),
            "actions_sd": _stat(actions, sample_sd),
            "final_error_mm_mean": _stat(errors, np.mean),
            "final_error_mm_sd": _stat(errors, sample_sd),
            "final_region_error_mm_mean": _stat(regions, np.mean),
            "final_region_error_mm_sd": _stat(regions, sample_sd),
            "d0_mm_mean": _stat(d0, np.mean),
            "path_mm_mean": _stat(paths, np.mean),
            "path_mm_sd": _stat(paths, sample_sd),
            "spl": spl_percent(chosen) if chosen and has_paths else None,
            # Trials that raised and were ended there (counted as failures).
            "errors": sum("error" in r for r in chosen),
        }
    return out


def _stat(values, fn, scale=1.0):
    """fn of the values (times scale) to 3 decimals; None when there are none (or
    fn gives None)."""
    values = np.asarray(values, float)
    if not len(values):
        return None
    value = fn(values * scale)
    return None if value is None else round(float(value), 3)


def sample_sd(values) -> float | None:
    """The sample standard deviation (n - 1 in the denominator, as the paper's
    sds); None for fewer than two values."""
    values = np.asarray(values, float)
    return float(np.std(values, ddof=1)) if len(values) >= 2 else None


def spl_percent(records: list[dict]) -> float:
    """Success weighted by path length (Anderson et al. 2018, "On evaluation of
    embodied navigation agents"), in %: the mean over ALL trials of
    success x d0 / max(path, d0).  1 per trial that succeeds along a path no
    longer than d0, less for a detour, 0 for a failure."""
    weights = [
        (r["d0_mm"] / max(r["path_mm"], r["d0_mm"]) if r["d0_mm"] > 0 else 1.0)
        if r["success"]
        else 0.0
        for r in records
    ]
    return round(100.0 * float(np.mean(weights)), 2)


def reference_rows(split, targets, target_names, scenes, patients, tau) -> dict:
    """What the dataset's own trajectories on the navigated patients do, per
    trajectory.

    Each trajectory runs from a start drawn with the trials' start rule to a hidden
    target view, built knowing the view's pose.  Its first waypoint whose d_goal is
    <= tau is where a trial along it would end: ``actions`` = steps to it,
    ``errors`` = its distance to the nearest view of the goal set (m),
    ``regions`` = to the triangle of the set's views (m), ``path`` =
    the face-centre path up to it (m), ``d0`` = the start's surface-path distance
    to the nearest view (m; the trials' measure).  A trajectory with no waypoint
    within tau (a looser --tau than the dataset's can change that) counts in
    ``paths`` and has no entry.  Returns target -> {"paths", "d0", "actions",
    "errors", "path"}; targets without trajectories are absent.
    """
    rows = np.asarray(split.trajectories)
    out = {}
    for target in targets:
        organ = target_names.index(target)
        values = {
            "paths": 0,
            "d0": [],
            "actions": [],
            "errors": [],
            "regions": [],
            "path": [],
        }
        for p, pid in enumerate(patients):
            mine = rows[(rows[:, 2] == p) & (rows[:, 3] == organ)]
            if not len(mine) or pid not in scenes:
                continue
            X_BC = np.linalg.inv(np.asarray(split.patient_X_CB[p]))
            values["paths"] += len(mine)
            for goal in np.unique(mine[:, 6]):
                views_B = (
                    X_BC
                    @ np.asarray(split.goal_poses[goal])[
                        np.asarray(split.goal_mask[goal], bool)
                    ]
                )
                starts_B = []
                for first, length in mine[mine[:, 6] == goal][:, :2]:
                    d = np.asarray(split.goal_distance[first : first + length])
                    hit = np.flatnonzero(d <= tau)
                    if not len(hit):
                        continue
                    poses_B = X_BC @ np.asarray(split.poses[first : first + hit[0] + 1])
                    starts_B.append(poses_B[0])
                    values["actions"].append(int(hit[0]))
                    values["errors"].append(
                        np.linalg.norm(
                            views_B[:, :3, 3] - poses_B[-1, :3, 3], axis=1
                        ).min()
                    )
                    values["regions"].append(
                        distance_to_hull(poses_B[-1, :3, 3], views_B[:, :3, 3])
                    )
                    values["path"].append(executed_path_length(poses_B))
                if starts_B:  # one skin-path computation per goal set
                    values["d0"].extend(
                        start_distances(
                            scenes[pid].surface, np.stack(starts_B), views_B
                        )
                    )
        if values["paths"]:
            out[target] = values
    return out


def summarize_reference(rows: dict) -> dict:
    """``reference_rows`` -> target -> {paths, reached, d0_mm_mean, actions_mean,
    actions_sd, final_error_mm_mean, final_error_mm_sd, final_region_error_mm_mean,
    final_region_error_mm_sd, path_mm_mean, path_mm_sd}
    (navigation_config.json's ``reference_paths``)."""
    return {
        target: {
            "paths": v["paths"],
            "reached": len(v["actions"]),
            "d0_mm_mean": _stat(v["d0"], np.mean, 1e3),
            "actions_mean": _stat(v["actions"], np.mean),
            "actions_sd": _stat(v["actions"], sample_sd),
            "final_error_mm_mean": _stat(v["errors"], np.mean, 1e3),
            "final_error_mm_sd": _stat(v["errors"], sample_sd, 1e3),
            "final_region_error_mm_mean": _stat(v["regions"], np.mean, 1e3),
            "final_region_error_mm_sd": _stat(v["regions"], sample_sd, 1e3),
            "path_mm_mean": _stat(v["path"], np.mean, 1e3),
            "path_mm_sd": _stat(v["path"], sample_sd, 1e3),
        }
        for target, v in rows.items()
    }


# ---- trials ---------------------------------------------------------------------
@dataclass
class TrialSpec:
    """One trial: its patient, target, start and hidden view poses (frame B)."""

    index: int
    patient: str
    patient_index: int
    target: str
    goal_set: int  # index into the goal arrays of goal_split
    X_BP_start: np.ndarray
    X_BP_views: np.ndarray
    d0_mm: float
    # The split whose goal arrays hold the trial's goal graphs ("test" or "train").
    goal_split: str = "test"
    # The patient whose target views gave the goal graphs ("" : not recorded).
    goal_patient: str = ""


_GOAL_BATCHES: dict = {}


def _goal_batch(split, goal_set: int, schema):
    """The goal graphs of a goal set (one shared object per split and set, so the
    planner checks all trials of one goal set in one call)."""
    from sono_drake.graph.anatomy_graph import GraphBatch

    key = (id(split), goal_set)
    if key in _GOAL_BATCHES:
        return _GOAL_BATCHES[key]

    mask = np.asarray(split.goal_mask[goal_set], bool)
    arrays = [
        np.asarray(getattr(split, f"goal_{key}")[goal_set])[mask]
        for key in ("presence", "attributes", "pair_features", "relations")
    ]
    _GOAL_BATCHES[key] = GraphBatch(*arrays, schema=schema)
    return _GOAL_BATCHES[key]


_RETRIEVED: dict = {}


def _trial_prior(mode, atlas_C, bank, goals):
    """(prior, source) of a trial (``choose_prior``; one retrieval per bank and
    goal batch: every trial of a goal set shares its goal batch object)."""
    from sono_drake.planning.prior_bank import choose_prior

    key = (mode, id(bank), id(goals), None if atlas_C is None else tuple(atlas_C))
    entry = _RETRIEVED.get(key)
    # The entry holds its bank and goals, so their ids cannot be reused meanwhile.
    if entry is None or entry[0] is not bank or entry[1] is not goals:
        entry = (bank, goals, choose_prior(mode, atlas_C, bank, goals))
        _RETRIEVED[key] = entry
    return entry[2]


def shifted_prior(prior_C, shift_mm: float, seed: int, index: int):
    """The atlas prior displaced ``shift_mm`` in C's coronal (x-z: right-left,
    superior-inferior) plane, in a direction drawn from (seed, trial index) alone
    (``NavigationConfig.prior_shift_mm``); unchanged at 0 or without a prior."""
    if prior_C is None or shift_mm <= 0:
        return prior_C
    angle = np.random.default_rng((seed, 104_729, index)).uniform(0.0, 2 * np.pi)
    direction = np.array([np.cos(angle), 0.0, np.sin(angle)])
    return np.asarray(prior_C, float) + 1e-3 * shift_mm * direction


def _make_env(
    spec: TrialSpec,
    scenes,
    splits,
    schema,
    tau,
    history,
    budget,
    rng,
    P,
    priors=None,
    prior_shift_mm=0.0,
    seed=0,
    banks=None,
    prior_mode="atlas",
):
    """A trial's environment, reset to its start.  ``priors``: {patient: {target:
    atlas prior}}; ``banks``: {patient: PriorBank} of the retrieval prior;
    ``prior_mode``: ``NavigationConfig.prior`` (``planning.prior_bank.
    choose_prior``)."""
    from sono_drake.planning.kinematic_env import KinematicEnv
    from sono_drake.planning.observation_noise import observation_model

    goals = _goal_batch(splits[spec.goal_split], spec.goal_set, schema)
    atlas_C = (priors or {}).get(spec.patient, {}).get(spec.target)
    bank = (banks or {}).get(spec.patient)
    prior_C, source = _trial_prior(prior_mode, atlas_C, bank, goals)

    env = KinematicEnv(
        scenes[spec.patient],
        goals,
        tau,
        history,
        budget=budget,
        observe=observation_model(P),
        rng=rng,
        goal_key=(spec.goal_split, spec.goal_set),
        prior_C=shifted_prior(prior_C, prior_shift_mm, seed, spec.index),
        noise_key=spec.index,
    )
    # Which prior the trial got (for its record).
    env.prior_source = source
    env.reset(spec.X_BP_start)
    return env


def nearest_view_m(poses, views) -> float:
    """Least distance (m) from the poses' positions (n, 4, 4) to the views'
    positions (m, 4, 4): how near a target view a path came."""
    positions = np.asarray(poses)[:, :3, 3]
    targets = np.asarray(views)[:, :3, 3]
    return float(np.linalg.norm(positions[:, None] - targets[None], axis=-1).min())


def executed_path_length(poses) -> float:
    """Length (m) of the polyline through the poses' positions."""
    positions = np.asarray(poses)[:, :3, 3]
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def _record(spec: TrialSpec, env, d_split_mm: float, follower=None) -> dict:
    """One trial's outcome; with the planner's ``PlanFollower`` also its planning
    iterations, how many reached an imagined goal, how many of their plans were
    set aside (plan persistence) and how their imagined branches ended."""
    views = spec.X_BP_views[:, :3, 3]
    error = np.linalg.norm(views - env.X_BP[:3, 3], axis=1).min()
    # The best observed view (the latest of equal d_goal, as the planner's
    # evidence), in B like the views.
    best_B, best_d = best_observed_view(env.goal_distances, env.poses_B)
    best_error = np.linalg.norm(views - best_B, axis=1).min()
    record = {
        "index": spec.index,
        "patient": spec.patient,
        # Whose target views gave the goal graphs (the patient itself with own goals).
        "goal_patient": spec.goal_patient or spec.patient,
        "target": spec.target,
        "d0_mm": round(spec.d0_mm, 3),
        # From the recorded d0, as ``summarize`` groups the records.
        "group": "near" if round(spec.d0_mm, 3) <= d_split_mm else "far",
        "success": bool(env.success),
        "actions": int(env.actions),
        "final_error_mm": round(1e3 * float(error), 3),
        # To the triangle of the target-view positions (the paper's "region
        # defined by the three target-view positions").
        "final_region_error_mm": round(
            1e3 * distance_to_hull(env.X_BP[:3, 3], views), 3
        ),
        # The executed face-centre path (sum of the steps' lengths, mm).
        "path_mm": round(1e3 * float(executed_path_length(env.poses_B)), 3),
        "final_goal_distance": round(float(env.goal_distances[-1]), 5),
        "best_goal_distance": round(best_d, 5),
        "best_view_error_mm": round(1e3 * float(best_error), 3),
    }
    # How near a target view the executed poses came, and the lowest d_goal of
    # the EXACT graphs at them: under observation noise, whether the probe
    # reached a view, or passed a matching one that its noisy observation missed.
    nearest = nearest_view_m(env.poses_B, spec.X_BP_views)
    record["nearest_view_mm"] = round(1e3 * nearest, 3)
    record["best_exact_goal_distance"] = round(
        float(np.min(env.exact_goal_distances)), 5
    )
    record["prior_source"] = getattr(env, "prior_source", "none")
    if env.prior_C is not None:
        # How far the trial's prior (atlas or retrieval, shifted or not) lay from
        # the nearest target view.
        X_BC = np.linalg.inv(env.scene.X_CB)
        prior_B = X_BC[:3, :3] @ env.prior_C + X_BC[:3, 3]
        prior_error = np.linalg.norm(views - prior_B, axis=1).min()
        record["prior_error_mm"] = round(1e3 * float(prior_error), 3)
    if follower is not None:
        record["plans"] = follower.plans
        record["goal_plans"] = follower.goal_plans
        record["plans_set_aside"] = follower.kept
        record["branch_ends"] = dict(sorted(follower.branch_ends.items()))
        search = follower.search
        if search is not None and search.searches:
            record["local_searches"] = search.searches
            record["local_actions"] = search.spent
    if getattr(env, "error", None) is not None:
        # The trial raised and was ended there: a failure, with its reason.
        record["error"] = env.error
    return record


def run_planner_trials(
    specs: list[TrialSpec],
    envs: list,
    imaginer,
    tau: float,
    horizon: int,
    config: PlannerConfig,
    seed: int,
    keep_branches: set[int] = frozenset(),
    progress=None,
) -> tuple[dict[int, list], list]:
    """Plan-execute-replan every trial together until all are done.

    Returns {trial index: [first plan's branch poses (n, 4, 4) in C]} for the
    trials in ``keep_branches`` (for pictures), and each trial's ``PlanFollower``
    (its counts of plans, goal plans, plans set aside and branch ends).
    """
    from sono_drake.planning.local_search import LocalSearch
    from sono_drake.planning.planner import PlanFollower

    kept: dict[int, list] = {}
    followers = [
        PlanFollower(
            config.persist_actions,
            config.persist_fallback_actions,
            # The poll order from the trial's own stream (seed, trial index).
            search=LocalSearch.from_config(
                config, tau, np.random.default_rng((seed, 7_919, spec.index))
            ),
        )
        for spec in specs
    ]
    iteration = 0
    while True:
        active = [i for i, env in enumerate(envs) if not env.done]
        if not active:
            break
        planned = []
        for i in active:
            env, follower = envs[i], followers[i]
            try:
                action = None
                if follower.search is not None:
                    action = follower.local_action(
                        env.X_BP, env.goal_distances[-1], env.actions, env.best_view()
                    )
                if action is None:
                    problem = env.problem()
                else:
                    env.step(action)
            except Exception as error:  # this trial only (module docstring)
                env.abort(error)
                continue
            if action is None:
                planned.append((i, problem))
        call_seed = seed * 100_003 + iteration
        for (i, _), result in zip(
            planned,
            _plans(planned, envs, imaginer, tau, config, call_seed),
            strict=True,
        ):
            if result is None:  # its planning raised: envs[i] is aborted
                continue
            if specs[i].index in keep_branches and specs[i].index not in kept:
                kept[specs[i].index] = [b.poses for b in result.branches]
            try:
                actions = followers[i].choose(result)
                followers[i].executed(envs[i].execute_plan(actions, horizon))
            except Exception as error:
                envs[i].abort(error)
        iteration += 1
        if progress is not None:
            progress(sum(env.done for env in envs))
    return kept, followers


def _plans(planned, envs, imaginer, tau, config, seed) -> list:
    """The plans of the (trial, problem) pairs ``planned``, in one batched call.  If
    that call raises, each problem is planned alone (the same seed), and a trial
    whose own planning raises is aborted with its error (None in its place)."""
    from sono_drake.planning.planner import plan

    if not planned:
        return []
    try:
        return plan([problem for _, problem in planned], imaginer, tau, config, seed)
    except Exception:
        pass  # find the trial(s) it was
    results = []
    for i, problem in planned:
        try:
            results.append(plan([problem], imaginer, tau, config, seed)[0])
        except Exception as error:
            envs[i].abort(error)
            results.append(None)
    return results


def run_policy_trials(
    specs: list, envs: list, step, config: PlannerConfig, seed: int
) -> None:
    """Greedy or random walk: ``step(env, rng, config)`` until each trial is done,
    each trial with its own stream (its index: the same draws however a group is
    split over workers).  A trial whose step raises is aborted with its error."""
    for spec, env in zip(specs, envs, strict=True):
        rng = np.random.default_rng((seed, 104_729, spec.index))
        while not env.done:
            try:
                step(env, rng, config)
            except Exception as error:
                env.abort(error)


# ---- the protocol ---------------------------------------------------------------
def default_checkpoint() -> Path | None:
    """The shipped checkpoint when it exists (``learning.checkpoint.
    shipped_checkpoint_dir``: models/checkpoints/small, or under
    $SONO_DRAKE_MODELS), as eval-prediction and the closed loop find it."""
    from sono_drake.learning.checkpoint import shipped_checkpoint_dir

    path = shipped_checkpoint_dir()
    return path if (path / "model.json").exists() else None


def _prior_banks(patients, navigated, train, manifest, sensing) -> dict:
    """{patient: PriorBank} of the retrieval prior, from the training split (the
    manifest's own tau picks its waypoints); a navigated training patient's bank
    leaves its own waypoints out."""
    from sono_drake.planning.prior_bank import PriorBankError, build_prior_bank

    tau = float(manifest["tau"]["tau"])
    schema = sensing.schema
    try:
        if navigated == "test":
            bank = build_prior_bank(train, tau, schema)
            return {pid: bank for pid in patients}
        return {
            pid: build_prior_bank(train, tau, schema, leave_out=p)
            for p, pid in enumerate(patients)
        }
    except PriorBankError as error:
        raise NavigationEvalError(f"retrieval prior: {error}") from None


def _load_scenes(patients, split, manifest, sensing, tilt, cache_dir):
    return {
        pid: _load_scene(p, pid, split, manifest, sensing, tilt, cache_dir)
        for p, pid in enumerate(patients)
    }


def _load_scene(p, pid, split, manifest, sensing, tilt, cache_dir):
    """Patient pid's (index p of ``split``) PatientScene from the manifest's record."""
    from sono_drake.planning.kinematic_env import PatientScene

    record = manifest.get("patients", {}).get(pid)
    if record is None:
        raise NavigationEvalError(
            f"the dataset manifest does not record where patient {pid}'s label "
            "map is; rebuild it with this version"
        )
    try:
        return PatientScene.from_record(
            record, sensing, split.patient_X_CB[p], tilt, cache_dir
        )
    except SonoDrakeError as error:
        raise NavigationEvalError(f"patient {pid}: {error}") from None


def training_d_split(dataset, manifest, sensing, tilt, cache_dir) -> float:
    """Median d0 (m) of the training trajectories (module docstring).  One training
    patient's anatomy is loaded at a time: memory does not grow with their number."""
    from sono_drake.data.store import DatasetSplit

    train = DatasetSplit(Path(dataset), "train")
    patients = manifest["splits"]["train"]["patients"]
    rows = np.asarray(train.trajectories)
    d0 = []
    for p, pid in enumerate(patients):
        mine = rows[rows[:, 2] == p]
        if not len(mine):
            continue
        surface = _load_scene(p, pid, train, manifest, None, tilt, cache_dir).surface
        X_BC = np.linalg.inv(np.asarray(train.patient_X_CB[p]))
        starts = X_BC @ np.asarray(train.poses)[mine[:, 0]]
        for goal in np.unique(mine[:, 6]):
            views = X_BC @ np.asarray(train.goal_poses[goal])[train.goal_mask[goal]]
            chosen = mine[:, 6] == goal
            d0.append(start_distances(surface, starts[chosen], views))
        del surface
    if not d0:
        raise NavigationEvalError("the training split has no trajectories")
    return float(np.median(np.concatenate(d0)))


def used_goal_set(manifest, config, p: int, organ: int) -> tuple[str, int]:
    """(split name, goal set index) of the goal graphs navigated patient p's
    trials for target ``organ`` use with ``config.goals`` own or other (for
    "others": ``goal_sets``)."""
    n_targets = len(manifest["targets"])
    if config.goals == "other":
        n_train = len(manifest["splits"]["train"]["patients"])
        return "train", (p % n_train) * n_targets + organ
    return config.patients, p * n_targets + organ


def goal_sets(manifest, config, p: int, organ: int, split=None, train=None) -> list:
    """[(split name, goal set index)] that navigated patient p's trials for
    target ``organ`` take in turn (trial k: entry k mod the length).  One entry
    for goals own and other; for "others" every training patient's goal set of
    the target, from training patient p n_train / n_navigated on: with equal
    trials per patient the training patients' goals are used equally often (4
    test patients x 30 trials over 20 training patients: 6 each, every one by
    every test patient).  Given the arrays of the navigated ``split`` and the
    ``train`` split, empty goal sets are left out (no entry: nothing to use)."""
    if config.goals != "others":
        sets = [used_goal_set(manifest, config, p, organ)]
    else:
        n_targets = len(manifest["targets"])
        n_train = len(manifest["splits"]["train"]["patients"])
        n_navigated = len(manifest["splits"][config.patients]["patients"])
        first = (p * n_train) // max(n_navigated, 1)
        sets = [
            ("train", ((first + k) % n_train) * n_targets + organ)
            for k in range(n_train)
        ]
    arrays = {"train": train, config.patients: split}
    return [
        (name, index)
        for name, index in sets
        if arrays.get(name) is None or np.any(arrays[name].goal_mask[index])
    ]


def trial_patients(manifest, split, targets, config, train=None) -> dict:
    """{target: [index of each navigated patient its trials are spread over]}:
    the patients with a target view of it (its trials need a goal set and the
    views' poses for d0 and the final error) whose goal graphs, with ``--goals
    other`` those of the training patient it is paired with (with ``others``:
    those of at least one training patient), are not empty.  A label map
    without the organ, or with no view of it that qualified, leaves a patient
    out for that target (the dataset build warns about it)."""
    patients = manifest["splits"][config.patients]["patients"]
    out = {}
    for target in targets:
        organ = manifest["targets"].index(target)
        eligible = []
        for p in range(len(patients)):
            own = p * len(manifest["targets"]) + organ
            used = goal_sets(manifest, config, p, organ, split, train)
            if np.any(split.goal_mask[own]) and used:
                eligible.append(p)
        out[target] = eligible
    return out


def _trials_per_patient(trials: int, eligible: list[int]) -> dict[int, int]:
    """{patient index: trials}: ``trials`` spread evenly over ``eligible`` (the
    first ones take the remainder)."""
    n = len(eligible)
    return {p: trials // n + (rank < trials % n) for rank, p in enumerate(eligible)}


def draw_trials(
    manifest, split, scenes, targets, config: NavigationConfig, tau, train=None
):
    """TrialSpecs per target (module docstring), spread over the patients of
    ``split`` (``config.patients``: the test patients, or the training ones)
    that have a view of it (``trial_patients``).

    With ``config.goals`` "other" or "others" the goal graphs come from the
    training split ``train`` (``goal_sets``: test patient i gets training patient
    i mod n_train, or the training patients in turn); a start whose true
    graph already matches the goals its trial would use is skipped (the next
    start takes that trial's goals)."""
    from sono_drake.graph.distance import batch_goal_distance
    from sono_drake.trajectories.paths import PathConfig, sample_start_poses

    patients = manifest["splits"][config.patients]["patients"]
    n_targets = len(manifest["targets"])
    paths = PathConfig(**manifest["config"]["paths"])
    shares = {
        target: _trials_per_patient(config.trials, eligible)
        for target, eligible in trial_patients(
            manifest, split, targets, config, train
        ).items()
        if eligible
    }
    specs = []
    for p, pid in enumerate(patients):
        wants = {target: share[p] for target, share in shares.items() if p in share}
        if not wants:
            continue  # no view of any target on this patient
        scene = scenes[pid]
        X_BC = np.linalg.inv(scene.X_CB)
        views_all = np.concatenate(
            [
                X_BC @ np.asarray(split.goal_poses[g])[split.goal_mask[g]]
                for g in range(p * n_targets, (p + 1) * n_targets)
            ]
        )
        rng = np.random.default_rng((config.seed, _START_STREAM, p))
        settings = replace(
            paths,
            starts_per_patient=3 * max(wants.values()) + 8,
            min_start_spacing_mm=config.start_spacing_mm,
        )
        _, X_starts, _ = sample_start_poses(
            scene.surface, views_all, scene.extractor.probe, settings, rng
        )
        if len(X_starts) == 0:
            warnings.warn(f"{pid}: no start pose fits its start region", stacklevel=2)
            continue
        X_starts = scene.project(X_starts[rng.permutation(len(X_starts))])
        exact = scene.sense(X_starts)  # noise-free, whatever the noise level
        for target in targets:
            if target not in wants:
                continue
            organ = manifest["targets"].index(target)
            goal_set = p * n_targets + organ
            sources = goal_sets(manifest, config, p, organ, split, train)
            d_goal = {
                source: batch_goal_distance(
                    exact,
                    _goal_batch(
                        train if source[0] == "train" else split,
                        source[1],
                        scene.extractor.schema,
                    ),
                )
                for source in sources
            }
            # Each start in turn takes the next trial's goals, unless it already
            # shows them.
            chosen: list = []
            for s in range(len(X_starts)):
                if len(chosen) == wants[target]:
                    break
                source = sources[len(chosen) % len(sources)]
                if d_goal[source][s] > tau:
                    chosen.append((s, source))
            if len(chosen) < wants[target]:
                # Too few starts fit at the spacing, or too many show the goal:
                # the group has fewer trials (trials_per_target says how many).
                warnings.warn(
                    f"{pid}, {target}: {len(chosen)} of {wants[target]} trials: "
                    f"only {len(chosen)} of the {len(X_starts)} drawn starts do not "
                    "already show the goal",
                    stacklevel=2,
                )
            views = (
                X_BC @ np.asarray(split.goal_poses[goal_set])[split.goal_mask[goal_set]]
            )
            d0 = start_distances(scene.surface, X_starts[[s for s, _ in chosen]], views)
            for k, (s, (goal_split, used_set)) in enumerate(chosen):
                goal_patients = manifest["splits"][goal_split]["patients"]
                specs.append(
                    TrialSpec(
                        index=len(specs),
                        patient=pid,
                        patient_index=p,
                        target=target,
                        goal_set=used_set,
                        X_BP_start=X_starts[s],
                        X_BP_views=views,
                        d0_mm=1e3 * float(d0[k]),
                        goal_split=goal_split,
                        goal_patient=goal_patients[used_set // n_targets],
                    )
                )
    return specs


@dataclass
class GroupTask:
    """One (planner, horizon, noise level) over its trials: a unit of work (a
    group split over workers, ``split_groups``, is several, one per ``part``)."""

    planner: str
    horizon: int
    noise: float
    dataset: str
    checkpoint: str | None
    cache_dir: str | None
    threads: int | None
    config: NavigationConfig
    specs: list
    d_split_mm: float
    pictured: frozenset
    progress: bool = False
    # Local pool with several workers: a multiprocessing queue that receives
    # (group, trials done) as trials finish, for the driver's one trial bar.
    progress_queue: object = None
    # Which share of its group's trials this task holds (``split_groups``).
    part: int = 0


# Seconds a group of trials may take beyond its trials' time limits: a worker's
# start, loading the model and the test scenes.
GROUP_SET_UP_S = 600.0


def split_groups(tasks: list[GroupTask], workers: int | None) -> list[GroupTask]:
    """With more workers than groups, each group's trials split into
    workers // groups interleaved shares (part k: trials k, k + n, ...), so a run
    of one horizon uses every worker.  Every trial draws from its own noise
    streams, so where it runs does not change its draws; only the batched model
    calls see other batch sizes, whose float rounding differs in the last digits
    (identical outcomes in the runs of docs/results/navigation_retrieval_prior.md;
    distances may differ in the 5th decimal, and a trial whose goal distance
    lies that close to tau could end otherwise)."""
    if not workers or workers <= len(tasks):
        return tasks
    parts = workers // len(tasks)
    split = []
    for task in tasks:
        n = max(1, min(parts, len(task.specs)))
        split += [replace(task, specs=task.specs[k::n], part=k) for k in range(n)]
    return split


def _group_key(task: GroupTask) -> tuple:
    """The group a task (or a part of one, split_groups) belongs to."""
    return (task.planner, task.horizon, task.noise)


def _failure_reason(task: GroupTask, failure, time_limit: float | None) -> str:
    """A failed group's reason, a time limit's in the --time-limit's words."""
    if failure.kind != "timed_out":
        return failure.reason
    return (
        f"{len(task.specs)} trials stopped at their time limit of "
        f"{GROUP_SET_UP_S + time_limit * len(task.specs):g} s "
        f"({GROUP_SET_UP_S:g} s + {time_limit:g} s per trial, --time-limit)"
    )


def merge_parts(tasks: list[GroupTask], outputs: list[dict]) -> list[tuple]:
    """[(task, output)] with one entry per group: the parts' records in trial
    order, their paths and branches together."""
    merged: dict = {}
    for task, output in zip(tasks, outputs, strict=True):
        key = _group_key(task)
        if key not in merged:
            merged[key] = (task, {"records": [], "paths": {}, "branches": {}})
        whole = merged[key][1]
        whole["records"] += output["records"]
        whole["paths"].update(output["paths"])
        whole["branches"].update(output["branches"])
    for _, whole in merged.values():
        whole["records"].sort(key=lambda record: record["index"])
    return list(merged.values())


# Per process: what a GroupTask needs, loaded once (dataset path, checkpoint).
_CONTEXT: dict = {}


def _context_key(task: GroupTask) -> tuple:
    return (task.dataset, task.checkpoint, task.cache_dir, task.config.patients)


def _context(task: GroupTask) -> dict:
    """Manifest, splits, scenes (of the navigated patients: ``config.patients``)
    and model for a task (cached per process)."""
    from sono_drake.data.store import DatasetSplit, dataset_sensing, read_manifest

    key = _context_key(task)
    if key in _CONTEXT:
        return _CONTEXT[key]
    manifest = read_manifest(task.dataset)
    sensing = dataset_sensing(manifest)
    tilt = np.deg2rad(manifest["config"]["paths"]["max_tilt_deg"])
    splits = {
        "test": DatasetSplit(Path(task.dataset), "test"),
        "train": DatasetSplit(Path(task.dataset), "train"),
    }
    navigated = task.config.patients
    patients = manifest["splits"][navigated]["patients"]
    scenes = _load_scenes(
        patients, splits[navigated], manifest, sensing, tilt, task.cache_dir
    )
    # The atlas prior per navigated patient; a training patient's own views are
    # left out of its prior.
    priors = {
        pid: target_priors(
            splits["train"], manifest, p if navigated == "train" else None
        )
        for p, pid in enumerate(patients)
    }
    banks = None
    if task.config.prior != "atlas":
        banks = _prior_banks(patients, navigated, splits["train"], manifest, sensing)
    model = None
    if task.checkpoint is not None:
        from sono_drake.learning.checkpoint import load_checkpoint

        model, _ = load_checkpoint(task.checkpoint)
    _install_context(
        (
            key,
            {
                "manifest": manifest,
                "sensing": sensing,
                "splits": splits,
                "scenes": scenes,
                "model": model,
                "priors": priors,
                "banks": banks,
            },
        )
    )
    return _CONTEXT[key]


def _shipped_context(context: dict) -> dict:
    """What ``run_group`` reads of a context, for Ray workers: the splits cut down
    to their goal graphs (the sample arrays are not needed and stay here)."""
    from types import SimpleNamespace

    keys = [
        "goal_mask",
        "goal_presence",
        "goal_attributes",
        "goal_pair_features",
        "goal_relations",
    ]
    splits = {
        name: SimpleNamespace(**{k: np.asarray(getattr(split, k)) for k in keys})
        for name, split in context["splits"].items()
    }
    return {**context, "splits": splits}


def _install_context(keyed: tuple) -> None:
    """Make ``_context`` return ``keyed[1]`` for the key ``keyed[0]`` in this process
    (on Ray: the driver's loaded context, shipped once per worker)."""
    key, context = keyed
    _CONTEXT.clear()
    # The goal-batch and prior caches are keyed by the ids of a context's objects:
    # a new context's objects may reuse a freed one's id.
    _GOAL_BATCHES.clear()
    _RETRIEVED.clear()
    _CONTEXT[key] = context


class _TrialProgress:
    """One bar of finished trials over every group, fed by the local pool's worker
    processes through a multiprocessing queue (the groups run in parallel, so a
    bar of groups would stand still until the first whole group is done).

    ``with _TrialProgress(total, enabled) as queue``: queue is None when disabled.
    """

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled = total, enabled

    def __enter__(self):
        if not self.enabled:
            return None
        import multiprocessing
        import threading

        from tqdm import tqdm

        self._manager = multiprocessing.Manager()
        self.queue = self._manager.Queue()
        self._bar = tqdm(total=self.total, desc="navigation", unit="trial")
        self._thread = threading.Thread(target=self._follow, daemon=True)
        self._thread.start()
        return self.queue

    def _follow(self) -> None:
        done: dict = {}
        while True:
            item = self.queue.get()
            if item is None:
                return
            group, count = item
            done[group] = count
            self._bar.n = sum(done.values())
            self._bar.refresh()

    def __exit__(self, *exc) -> None:
        if not self.enabled:
            return
        self.queue.put(None)
        self._thread.join(timeout=10)
        self._bar.close()
        self._manager.shutdown()


def run_group(task: GroupTask) -> dict:
    """Run every trial of one (planner, horizon, noise); returns records, the
    pictured trials' executed paths (B) and first-plan branches (C)."""
    import torch
    from tqdm import tqdm

    from sono_drake.planning.baselines import (
        OracleImaginer,
        greedy_step,
        random_walk_step,
    )
    from sono_drake.planning.planner import WorldModelImaginer

    if task.threads:
        torch.set_num_threads(int(task.threads))
    context = _context(task)
    manifest, config = context["manifest"], task.config
    tau = goal_tau(manifest, config)
    history, future = int(manifest["history"]), int(manifest["future"])
    # Every trial draws its observation noise (and, through its noise key, its
    # planner's candidate noise) from its own stream: a trial's outcome does not
    # depend on the other trials run beside it.
    stream = (config.seed, 15_485_863, task.horizon, int(round(1e6 * task.noise)))
    envs = [
        _make_env(
            s,
            context["scenes"],
            context["splits"],
            context["sensing"].schema,
            tau,
            history,
            config.budget,
            np.random.default_rng((*stream, s.index)),
            task.noise,
            context["priors"],
            config.prior_shift_mm,
            config.seed,
            context["banks"],
            config.prior,
        )
        for s in task.specs
    ]
    bar = tqdm(
        total=len(envs),
        desc=f"{task.planner} h={task.horizon} P={task.noise:g}",
        unit="trial",
        disable=not task.progress,
    )

    group = (task.planner, task.horizon, task.noise, task.part)
    reported = [0]

    def update(done):
        bar.n = done
        bar.refresh()
        if task.progress_queue is not None and done != reported[0]:
            reported[0] = done
            task.progress_queue.put((group, done))

    kept: dict = {}
    followers = [None] * len(envs)
    if task.planner in PLANNERS_THAT_PLAN:
        imaginer = (
            WorldModelImaginer(context["model"])
            if task.planner == "world_model"
            else OracleImaginer(future)
        )
        kept, followers = run_planner_trials(
            task.specs,
            envs,
            imaginer,
            tau,
            task.horizon,
            config.planner,
            config.seed,
            task.pictured,
            update,
        )
    else:
        step = greedy_step if task.planner == "greedy" else random_walk_step
        run_policy_trials(task.specs, envs, step, config.planner, config.seed)
    update(len(envs))
    bar.close()
    records = [
        _record(s, e, task.d_split_mm, f)
        for s, e, f in zip(task.specs, envs, followers, strict=True)
    ]
    paths = {s.index: e.path_B() for s, e in zip(task.specs, envs, strict=True)}
    return {
        "records": records,
        "paths": {i: p for i, p in paths.items() if i in task.pictured},
        "branches": kept,
    }


def evaluate_navigation(
    checkpoint: str | Path | None,
    dataset: str | Path,
    out_dir: str | Path,
    config: NavigationConfig | None = None,
    cache_dir: str | None = None,
    threads: int | None = None,
    workers: int | None = 1,
    progress: bool = True,
    backend: str = "local",
    ray_address: str | None = None,
    time_limit: float | None = None,
) -> dict:
    """Run the protocol (module docstring); writes the outputs, returns the JSON.

    ``time_limit``: wall-clock seconds per trial (None: no limit); a group of
    trials may take ``GROUP_SET_UP_S`` plus that many per trial.  A group past
    it, or one that raised or whose worker died, is left out of the outputs and
    listed with its reason (``failed_groups`` in navigation_config.json, a note
    in navigation.md); the others' results are written.  When every group
    failed, NavigationEvalError names the first and nothing is written.

    ``workers`` > 1 runs the (planner, horizon, noise) groups in that many
    processes (each loads the scenes and the model once; with fewer groups than
    workers each group's trials are split, ``split_groups``): the same draws,
    and the same records up to the float rounding of other batch sizes
    (``split_groups``).  ``threads``: torch threads per process (None: torch's default
    with one worker, the CPUs shared among several, ``threads_per_worker``).
    ``backend="ray"`` runs the groups on a Ray cluster (``sono_drake.parallel``;
    ``workers`` None: all its CPUs): the test scenes, the goal graphs and the
    model loaded here travel through the object store once per worker, so the
    workers need neither the dataset, the cohort nor the checkpoint on their disks.
    """
    from sono_drake.atomic import (
        atomic_write_json,
        prepare_output_dir,
        remove_earlier_outputs,
    )
    from sono_drake.data.store import dataset_sensing, read_manifest
    from sono_drake.parallel import (
        RemoteRun,
        TaskFailure,
        map_with_progress,
        threads_per_worker,
    )

    config = NavigationConfig() if config is None else config
    started = time.perf_counter()
    if threads is None and backend == "local" and (workers or 1) > 1:
        threads = threads_per_worker(workers)
    manifest = read_manifest(dataset)
    sensing = dataset_sensing(manifest)
    info: dict = {}
    if "world_model" in config.planners:
        from sono_drake.learning.checkpoint import (
            check_compatible,
            read_checkpoint_info,
        )

        if checkpoint is None:
            raise NavigationEvalError(
                "the world_model planner needs --checkpoint (no shipped checkpoint "
                "in models/checkpoints/small)"
            )
        info = read_checkpoint_info(checkpoint)
        check_compatible(
            info, manifest["sensing"], manifest.get("format"), f"dataset {dataset}"
        )
        model_config = info.get("model_config", {})
        H, K = int(manifest["history"]), int(manifest["future"])
        if (model_config.get("history"), model_config.get("future")) != (H, K):
            raise NavigationEvalError(
                f"dataset H/K {H}/{K} differ from the model's "
                f"{model_config.get('history')}/{model_config.get('future')}"
            )
    else:
        checkpoint = None
    targets = [t for t in TARGETS if t in manifest["targets"]]
    if not targets:
        raise NavigationEvalError("the dataset has neither gallbladder nor pancreas")
    if config.goals != "own" and not manifest["splits"]["train"]["patients"]:
        raise NavigationEvalError(f"--goals {config.goals} needs training patients")
    out_dir = prepare_output_dir(out_dir, "output folder")
    tau = goal_tau(manifest, config)
    tilt = np.deg2rad(manifest["config"]["paths"]["max_tilt_deg"])
    d_split_mm = 1e3 * training_d_split(dataset, manifest, sensing, tilt, cache_dir)
    base = GroupTask(
        "random",
        1,
        0.0,
        str(dataset),
        None if checkpoint is None else str(checkpoint),
        cache_dir,
        threads,
        config,
        [],
        d_split_mm,
        frozenset(),
        progress,
    )
    context = _context(base)
    key = _context_key(base)
    # One group per process shows its own trial bar; several, or Ray, one bar of
    # groups.
    inner_bars = progress and backend == "local" and (workers or 1) <= 1
    navigated, scenes = context["splits"][config.patients], context["scenes"]
    patients = manifest["splits"][config.patients]["patients"]
    eligible = trial_patients(
        manifest, navigated, targets, config, context["splits"]["train"]
    )
    for target in targets:
        if not eligible[target]:
            raise NavigationEvalError(
                f"no {config.patients} patient has a {target} view"
                + (
                    " (nor its training patients' goal graphs)"
                    if config.goals != "own"
                    else ""
                )
                + ": nothing to navigate to"
            )
    left_out = {
        target: [pid for p, pid in enumerate(patients) if p not in eligible[target]]
        for target in targets
    }
    specs = draw_trials(
        manifest, navigated, scenes, targets, config, tau, context["splits"]["train"]
    )
    if not specs:
        raise NavigationEvalError(
            f"no usable start pose on the {config.patients} patients"
        )
    # Only now that the run will go ahead (a refusal above leaves the earlier
    # run's files as they were): e.g. a noise sweep's files after a run without
    # one.
    remove_earlier_outputs(out_dir, NAVIGATION_OUTPUTS)
    pictured = set()
    for target in targets:
        mine = [s.index for s in specs if s.target == target]
        pictured |= set(mine[: config.pictures_per_target])

    tasks = []
    for noise in config.observation_noise:
        for name in config.planners:
            # Greedy and random walk do not plan: one run serves every h.
            planned = name in PLANNERS_THAT_PLAN
            for horizon in config.execute if planned else (1,):
                tasks.append(
                    replace(
                        base,
                        planner=name,
                        horizon=horizon,
                        noise=noise,
                        specs=specs,
                        pictured=frozenset(
                            pictured
                            if noise == config.observation_noise[0]
                            and horizon == (min(config.execute) if planned else 1)
                            else ()
                        ),
                        progress=inner_bars,
                    )
                )
    tasks = split_groups(tasks, workers)
    trial_bar = progress and backend == "local" and not inner_bars
    total = sum(len(t.specs) for t in tasks)
    with _TrialProgress(total, enabled=trial_bar) as queue:
        if queue is not None:
            tasks = [replace(t, progress_queue=queue) for t in tasks]
        outputs = map_with_progress(
            run_group,
            tasks,
            workers=workers if backend == "ray" else workers or 1,
            desc="navigation",
            unit="group",
            progress=progress and not inner_bars and not trial_bar,
            collect_failures=True,
            backend=backend,
            ray_address=ray_address,
            remote=RemoteRun(
                install=_install_context,
                shared=(key, _shipped_context(context) if backend == "ray" else None),
            ),
            time_limit=[
                None
                if time_limit is None
                else GROUP_SET_UP_S + time_limit * len(t.specs)
                for t in tasks
            ],
        )
    # A group that raised, whose worker died or that ran past its time limit is
    # reported as such; the other groups' results are kept and written.  A group
    # split into parts (split_groups) counts only whole.
    failed_groups: dict = {}  # (planner, horizon, noise) -> reason
    for task, output in zip(tasks, outputs, strict=True):
        if isinstance(output, TaskFailure):
            failed_groups.setdefault(
                _group_key(task), _failure_reason(task, output, time_limit)
            )
    if len(failed_groups) == len({_group_key(t) for t in tasks}):
        (planner, horizon, _), reason = next(iter(failed_groups.items()))
        raise NavigationEvalError(f"{planner} h={horizon}: {reason}")
    kept_parts = [
        (t, o)
        for t, o in zip(tasks, outputs, strict=True)
        if _group_key(t) not in failed_groups
    ]
    tasks, outputs = [t for t, _ in kept_parts], [o for _, o in kept_parts]
    errored = [
        (t, r)
        for t, o in zip(tasks, outputs, strict=True)
        for r in o["records"]
        if "error" in r
    ]
    if errored:
        task, record = errored[0]
        where = f"{task.planner} h={task.horizon}: trial {record['index']}"
        if len(errored) == sum(len(o["records"]) for o in outputs):
            raise NavigationEvalError(f"every trial raised; {where}: {record['error']}")
        warnings.warn(
            f"{len(errored)} navigation trial(s) raised and count as failures "
            f"(their records' 'error'); the first, {where}: {record['error']}",
            stacklevel=2,
        )

    sweep: dict = {}
    noise_trials: dict = {}  # noise level -> planner -> execute_<h> -> records
    paths_out: dict = {}
    branches_out: dict = {}
    for task, output in merge_parts(tasks, outputs):
        planned = task.planner in PLANNERS_THAT_PLAN
        table = sweep.setdefault(f"{task.noise:g}", {}).setdefault(
            task.planner, {t: {} for t in targets}
        )
        for target in targets:
            mine = [r for r in output["records"] if r["target"] == target]
            summary = summarize(mine, d_split_mm)
            for h in (task.horizon,) if planned else config.execute:
                table[target][f"execute_{h}"] = summary
        # Greedy and random walk ran once for every h: their trials are filed
        # once, under execute_1 (navigation.json repeats their summary per h).
        noise_trials.setdefault(f"{task.noise:g}", {}).setdefault(task.planner, {})[
            f"execute_{task.horizon}"
        ] = output["records"]
        if task.pictured:
            paths_out[task.planner] = output["paths"]
            branches_out[task.planner] = output["branches"]
    # (empty where every group of the first noise level failed)
    result = sweep.get(f"{config.observation_noise[0]:g}", {})
    trials_out = noise_trials.get(f"{config.observation_noise[0]:g}", {})
    reference = reference_rows(
        navigated, targets, list(manifest["targets"]), scenes, patients, tau
    )
    seconds = time.perf_counter() - started
    settings = {
        "navigation": config.to_dict(),
        "tau": tau,
        "tau_source": "manifest" if config.tau is None else "--tau",
        "d_split_mm": round(d_split_mm, 3),
        "history": int(manifest["history"]),
        "future": int(manifest["future"]),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "checkpoint_parameters": info.get("parameters"),
        "patients_split": config.patients,
        "test_patients": patients if config.patients == "test" else [],
        "navigated_patients": patients,
        "trials_per_target": {t: sum(s.target == t for s in specs) for t in targets},
        # Patients without a view of a target: its trials went to the others.
        "patients_left_out": {t: ids for t, ids in left_out.items() if ids},
        "reference_paths": summarize_reference(reference),
        "workers": workers,
        "threads": threads,
        "backend": backend,
        "seconds": round(seconds, 1),
        # Groups whose results are missing from every output, with the reason.
        "failed_groups": [
            {"planner": planner, "execute": horizon, "noise": noise, "reason": why}
            for (planner, horizon, noise), why in failed_groups.items()
        ],
    }
    # navigation.json marks a complete result: it is written last.
    atomic_write_json(out_dir / "navigation_trials.json", trials_out)
    atomic_write_json(out_dir / "navigation_config.json", settings)
    if len(config.observation_noise) > 1:
        atomic_write_json(out_dir / "navigation_noise.json", sweep)
        atomic_write_json(out_dir / "navigation_noise_trials.json", noise_trials)
        _write_noise_plot(out_dir / "navigation_noise.png", sweep, targets, config)
    _write_markdown(
        out_dir / "navigation.md",
        result,
        targets,
        config,
        settings,
        sweep,
        noise_trials,
    )
    _write_paths_plot(
        out_dir / "navigation_paths.png",
        specs,
        scenes,
        paths_out,
        branches_out,
        pictured,
    )
    _write_success_plot(
        out_dir / "navigation_success.png", trials_out, targets, d_split_mm
    )
    _write_efficiency_plot(
        out_dir / "navigation_efficiency.png", trials_out, targets, reference
    )
    atomic_write_json(out_dir / "navigation.json", result)
    return result


# ---- reports --------------------------------------------------------------------
def _cell(value) -> str:
    return "-" if value is None else f"{value:.1f}"


def _cell_mean_sd(mean, sd) -> str:
    if mean is None:
        return "-"
    return f"{mean:.2f}" if sd is None else f"{mean:.2f} ± {sd:.2f}"


def failure_ends(records: list[dict], tau: float, near_mm: float = 10.0) -> dict:
    """Where a group's failed trials ended: {failed, near_view (their path came
    within ``near_mm`` of a target view), passed_match (the exact graph matched
    somewhere on their path: a noisy observation missed it)}; the last two None
    for records without ``nearest_view_mm`` / ``best_exact_goal_distance``."""
    failed = [r for r in records if not r["success"]]
    out = {"failed": len(failed), "near_view": None, "passed_match": None}
    if all("nearest_view_mm" in r for r in failed):
        out["near_view"] = sum(r["nearest_view_mm"] <= near_mm for r in failed)
    if all("best_exact_goal_distance" in r for r in failed):
        out["passed_match"] = sum(r["best_exact_goal_distance"] <= tau for r in failed)
    return out


def _error_lines(noise_trials: dict, shown: int = 20) -> list[str]:
    """navigation.md's list of the trials that raised (none: no lines)."""
    errors = [
        f"- {planner} {key.replace('_', ' ')}, P = {level}: trial {r['index']} "
        f"({r['target']}, {r['patient']}): {r['error']}"
        for level, planners in noise_trials.items()
        for planner, horizons in planners.items()
        for key, records in horizons.items()
        for r in records
        if "error" in r
    ]
    if not errors:
        return []
    more = len(errors) - shown
    return [
        "## Trials that raised",
        "",
        f"{len(errors)} trial(s) raised and were ended there; they count as "
        "failures in the tables above, and their records in the trials JSON keep "
        "the error.",
        "",
        *errors[:shown],
        *([f"- and {more} more"] if more > 0 else []),
        "",
    ]


def _write_markdown(
    path, result, targets, config, settings, sweep=None, noise_trials=None
) -> None:
    from sono_drake.atomic import atomic_write_text

    lines = [
        "# Closed-loop navigation (paper Table II protocol)",
        "",
        f"{sum(settings['trials_per_target'].values())} trials "
        f"({', '.join(f'{t}: {n}' for t, n in settings['trials_per_target'].items())})"
        f" on {settings['patients_split']} patients "
        f"{', '.join(settings['navigated_patients'])}; budget "
        f"{config.budget} actions; tau = {settings['tau']:.4f} "
        f"({'the dataset manifest' if config.tau is None else 'set by --tau'}); "
        "near: d0 <= "
        f"d_split = {settings['d_split_mm']:.1f} mm (median of the training "
        f"trajectories); planner: {config.planner.to_dict()}; "
        f"goals: {config.goals} (own: the test patient's target views; other: "
        "one training patient's; others: the training patients' in turn, trial by "
        "trial; the final error is to the test patient's own views either way); "
        "observation noise P = "
        f"{config.observation_noise[0]:g}; {settings['seconds']:.0f} s. Actions and "
        "final position error (to the nearest target-view position; beside it to "
        "the triangle the target's view positions span: the paper's text names both "
        "readings): mean ± sd over successful trials; d0: the mean start "
        "distance of the successful trials (actions grow with it); SPL: success "
        "weighted by path length, % (each success counts d0 / max(path, d0), a "
        "failure 0). Paper rows: held-out CT cases of the paper (own goals, exact "
        "observations); the paper gives no d0 or paths. Reference rows: the "
        "dataset's own trajectories on these patients to their own target views "
        "(built knowing the view pose), ended at their first waypoint within "
        "tau: what following a reference path would score, the floor of the "
        "final position error that the goal test leaves.",
        "",
    ]
    if config.prior_shift_mm > 0:
        lines += [
            f"**Stress test**: every trial's atlas prior displaced "
            f"{config.prior_shift_mm:g} mm (`--prior-shift-mm`), as for an anatomy "
            "whose target lies that far from the training patients'.",
            "",
        ]
    if settings.get("failed_groups"):
        lines += [
            "**Not finished**: these groups' rows are missing below (the other "
            "groups ran to the end):",
            "",
            *(
                f"- {g['planner']} h = {g['execute']}, P = {g['noise']:g}: "
                f"{g['reason']}"
                for g in settings["failed_groups"]
            ),
            "",
        ]
    if settings["patients_split"] == "train":
        lines += [
            "**Training patients**: the model has seen these anatomies, so these "
            "rates are optimistic. They are for choosing planner settings without "
            "looking at the test patients; they are not the held-out table.",
            "",
        ]
    for target in targets:
        lines += [
            f"## {target}",
            "",
            "| planner | h | group | successes / trials | success rate (%) | "
            "actions to goal | final position error (mm) | to the views' "
            "triangle (mm) | d0 (mm) | path (mm) | SPL (%) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        reference = settings.get("reference_paths", {}).get(target)
        if reference:
            actions = _cell_mean_sd(reference["actions_mean"], reference["actions_sd"])
            error = _cell_mean_sd(
                reference["final_error_mm_mean"], reference["final_error_mm_sd"]
            )
            region = _cell_mean_sd(
                reference.get("final_region_error_mm_mean"),
                reference.get("final_region_error_mm_sd"),
            )
            path_cell = _cell_mean_sd(
                reference["path_mm_mean"], reference["path_mm_sd"]
            )
            lines.append(
                f"| reference path | - | overall | {reference['reached']}/"
                f"{reference['paths']} | - | {actions} | {error} | {region} | "
                f"{_cell(reference['d0_mm_mean'])} | {path_cell} | - |"
            )
        for h in config.execute:
            for planner_name in result:
                entry = result[planner_name][target].get(f"execute_{h}")
                if entry is None:
                    continue
                for group in GROUPS:
                    e = entry[group]
                    actions = _cell_mean_sd(e["actions_mean"], e["actions_sd"])
                    error = _cell_mean_sd(
                        e["final_error_mm_mean"], e["final_error_mm_sd"]
                    )
                    region = _cell_mean_sd(
                        e.get("final_region_error_mm_mean"),
                        e.get("final_region_error_mm_sd"),
                    )
                    rate = (
                        "-" if e["success_rate"] is None else f"{e['success_rate']:.2f}"
                    )
                    path_cell = _cell_mean_sd(e["path_mm_mean"], e["path_mm_sd"])
                    lines.append(
                        f"| {planner_name} | {h} | {group} | {e['successes']}/"
                        f"{e['trials']} | {rate} | {actions} | {error} | "
                        f"{region} | {_cell(e['d0_mm_mean'])} | {path_cell} | "
                        f"{_cell(e['spl'])} |"
                    )
            paper = PAPER_TABLE_II.get(target, {}).get(h)
            if paper:
                for group in GROUPS:
                    n, total, rate, am, asd, em, esd = paper[group]
                    lines.append(
                        f"| paper | {h} | {group} | {n}/{total} | {rate:.2f} | "
                        f"{am:.2f} ± {asd:.2f} | {em:.2f} ± {esd:.2f} | - | - | - | "
                        "- |"
                    )
        lines.append("")
    lines += _error_lines(noise_trials or {})
    if sweep and len(sweep) > 1:
        lines += [
            "## Perception noise sweep (overall success rate, %)",
            "",
            "Noise model: planning/observation_noise.py (nodes dropped with "
            "probability P, bbox / centroid jitter sd 0.2 P, relations between "
            "present nodes flipped with probability P / 4).",
            "",
            "| target | planner | h | " + " | ".join(f"P = {p}" for p in sweep) + " |",
            "|---|---|---|" + "---|" * len(sweep),
        ]
        for target in targets:
            for planner_name in result:
                for h in config.execute:
                    cells = []
                    for p in sweep:
                        entry = (sweep[p].get(planner_name, {}).get(target, {})).get(
                            f"execute_{h}"
                        )
                        rate = entry["overall"]["success_rate"] if entry else None
                        cells.append("-" if rate is None else f"{rate:.2f}")
                    lines.append(
                        f"| {target} | {planner_name} | {h} | {' | '.join(cells)} |"
                    )
        lines.append("")
    if noise_trials:
        lines += [
            "## Where the failed trials ended",
            "",
            "How many failed trials came within 10 mm of a target view, and how "
            "many passed a pose whose EXACT graph matches (only under observation "
            "noise: a noisy observation missed the match).",
            "",
            "| target | planner | h | P | failed | within 10 mm of a view | "
            "passed an exact match |",
            "|---|---|---|---|---|---|---|",
        ]
        for target in targets:
            for planner_name in result:
                for h in config.execute:
                    for p in noise_trials:
                        horizons = noise_trials[p].get(planner_name)
                        if not horizons:
                            continue  # the group did not finish
                        records = horizons.get(f"execute_{h}")
                        if records is None and planner_name in PLANNERS_THAT_PLAN:
                            continue  # the group did not finish
                        if records is None:  # a baseline: one run for every h
                            records = horizons["execute_1"]
                        ends = failure_ends(
                            [r for r in records if r["target"] == target],
                            settings["tau"],
                        )
                        near, passed = (
                            "-" if ends[k] is None else str(ends[k])
                            for k in ("near_view", "passed_match")
                        )
                        lines.append(
                            f"| {target} | {planner_name} | {h} | {p} | "
                            f"{ends['failed']} | {near} | {passed} |"
                        )
        lines.append("")
    atomic_write_text(path, "\n".join(lines) + "\n")


def _save_figure(fig, path) -> None:
    """Write a figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    from sono_drake.atomic import atomic_write

    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    finally:
        plt.close(fig)


def _write_noise_plot(path, sweep, targets, config) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = list(sweep)
    fig, axes = plt.subplots(1, len(targets), figsize=(5 * len(targets), 3.6))
    axes = np.atleast_1d(axes)
    for ax, target in zip(axes, targets, strict=True):
        for planner_name in sweep[levels[0]]:
            for h in config.execute:
                rates = [
                    sweep[p][planner_name][target][f"execute_{h}"]["overall"][
                        "success_rate"
                    ]
                    for p in levels
                ]
                ax.plot(
                    [float(p) for p in levels],
                    [np.nan if r is None else r for r in rates],
                    marker="o",
                    label=f"{planner_name} h={h}",
                )
        ax.set_title(f"{target}: success vs observation noise", fontsize=10)
        ax.set_xlabel("noise level P")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    _save_figure(fig, path)


def _skin_map(scene, points_B):
    """(n, 2) (theta deg, height mm) of points projected onto the skin."""
    closest, _, _ = scene.surface.closest_points(np.asarray(points_B).reshape(-1, 3))
    theta, height = scene.surface.point_to_param(closest)
    return np.stack([np.rad2deg(theta), 1e3 * height], 1)


def _write_paths_plot(path, specs, scenes, paths_out, branches_out, pictured):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = [s for s in specs if s.index in pictured]
    planners = [p for p in paths_out if paths_out[p]]
    if not chosen or not planners:
        chosen = chosen or specs[:1]
        planners = planners or list(paths_out)[:1]
    fig, axes = plt.subplots(
        len(planners),
        len(chosen),
        figsize=(3.2 * len(chosen), 3.0 * max(len(planners), 1)),
        squeeze=False,
    )
    for row, planner_name in enumerate(planners):
        for col, spec in enumerate(chosen):
            ax = axes[row, col]
            scene = scenes[spec.patient]
            X_BC = np.linalg.inv(scene.X_CB)
            for poses in branches_out.get(planner_name, {}).get(spec.index, []):
                if len(poses):
                    q = _skin_map(scene, (X_BC @ poses)[:, :3, 3])
                    ax.plot(q[:, 0], q[:, 1], color="#9ecae1", lw=0.8)
            executed = paths_out.get(planner_name, {}).get(spec.index)
            if executed is not None:
                q = _skin_map(scene, executed)
                ax.plot(q[:, 0], q[:, 1], color="#d62728", lw=1.4)
                ax.plot(q[0, 0], q[0, 1], "ko", ms=4)
            views = _skin_map(scene, spec.X_BP_views[:, :3, 3])
            ax.plot(views[:, 0], views[:, 1], "g*", ms=9)
            ax.set_title(
                f"{planner_name}: {spec.target} {spec.patient}\nd0 {spec.d0_mm:.0f} mm",
                fontsize=8,
            )
            ax.set_xlabel("theta (deg)", fontsize=7)
            ax.set_ylabel("height (mm)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle(
        "executed path (red), first plan's imagined branches (blue), target views "
        "(green)",
        fontsize=9,
    )
    _save_figure(fig, path)


def _write_success_plot(path, trials_out, targets, d_split_mm):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(targets), figsize=(5 * len(targets), 3.6))
    axes = np.atleast_1d(axes)
    for ax, target in zip(axes, targets, strict=True):
        for planner_name, by_h in trials_out.items():
            for key, records in by_h.items():
                mine = [r for r in records if r["target"] == target]
                if not mine:
                    continue
                d0 = np.array([r["d0_mm"] for r in mine])
                won = np.array([r["success"] for r in mine], float)
                edges = np.unique(np.percentile(d0, np.linspace(0, 100, 6)))
                if len(edges) < 2:
                    edges = np.array([d0.min(), d0.max() + 1e-6])
                which = np.clip(
                    np.searchsorted(edges, d0, "right") - 1, 0, len(edges) - 2
                )
                centres, rates = [], []
                for b in range(len(edges) - 1):
                    if (which == b).any():
                        centres.append(d0[which == b].mean())
                        rates.append(100 * won[which == b].mean())
                ax.plot(centres, rates, marker="o", label=f"{planner_name} {key}")
        ax.axvline(d_split_mm, color="#999999", ls="--", lw=0.8)
        ax.set_title(f"{target}: success rate vs d0", fontsize=10)
        ax.set_xlabel("d0 (mm)")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    _save_figure(fig, path)


def _write_efficiency_plot(path, trials_out, targets, reference):
    """Executed path vs d0 of every successful trial (each planner's shortest
    horizon) beside the reference paths; on the diagonal a path is as long as d0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(targets), figsize=(5 * len(targets), 4.2))
    axes = np.atleast_1d(axes)
    for ax, target in zip(axes, targets, strict=True):
        top = 1.0
        rows = reference.get(target)
        if rows and rows["d0"]:
            d0, length = 1e3 * np.array(rows["d0"]), 1e3 * np.array(rows["path"])
            ax.scatter(d0, length, s=6, c="#bbbbbb", label="reference paths")
            top = max(top, d0.max(), length.max())
        for planner_name, by_h in trials_out.items():
            key = min(by_h, key=lambda k: int(k.split("_")[1]))
            won = [r for r in by_h[key] if r["target"] == target and r["success"]]
            if not won:
                continue
            d0 = np.array([r["d0_mm"] for r in won])
            length = np.array([r["path_mm"] for r in won])
            ratio = np.median(length / np.maximum(d0, 1e-9))
            ax.scatter(
                d0,
                length,
                s=9,
                label=f"{planner_name} {key} (median path / d0 {ratio:.2f})",
            )
            top = max(top, d0.max(), length.max())
        ax.plot([0, top], [0, top], color="#666666", lw=0.8, ls="--")
        ax.set_xlim(0, 1.05 * top)
        ax.set_ylim(0, 1.05 * top)
        ax.set_title(f"{target}: executed path of the successes vs d0", fontsize=10)
        ax.set_xlabel("d0 (mm)")
        ax.set_ylabel("path to the first match (mm)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # nothing succeeded: no legend
            ax.legend(fontsize=6)
    _save_figure(fig, path)
