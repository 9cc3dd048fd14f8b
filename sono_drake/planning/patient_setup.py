"""What a navigation trial needs of one patient, from its label map alone.

A closed-loop trial (the Drake diagram, ``sim.navigation``) runs on a label map that
need not be part of any dataset, so it rebuilds what the dataset would have stored
for that patient with the dataset's own settings, which every checkpoint carries
(``navigation_settings``: tau, the target-view criteria, the path and start rules,
the canonical-frame band):

- the canonical frame X_CB (``anatomy.canonical.canonical_frame`` over the
  dataset's targets), the skin (BodySurface) and the accessible window, as a
  ``PatientScene``;
- the target's M views (``trajectories.views.find_target_views`` with the
  dataset's feasibility check), whose graphs are the goal set; their poses are kept
  only for the final position error: they never reach the planner;
- the target's atlas prior (``target_priors``: the mean target-view position of
  the dataset's training patients in C), which the checkpoint carries too, for
  the planner's prior-guided fallback, and its array prior
  (``target_array_priors``: the mean array direction of the same views), with
  which the Drake loop picks a start posture that leaves the wrist room for the
  twist the target view will likely need;
- start poses (``draw_start_poses``): the dataset's start-region rule
  (``trajectories.paths.sample_start_poses``), minus starts whose observed graph
  already matches the goal set.

Same label map, same settings -> the same goal graphs as the dataset's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sono_drake.errors import SonoDrakeError
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.planning.kinematic_env import PatientScene


class PatientSetupError(SonoDrakeError, ValueError):
    """A patient or checkpoint that cannot host a navigation trial."""


# Keys of a checkpoint's provenance["navigation"] record.
NAVIGATION_KEYS = ("tau", "targets", "views", "paths", "canonical_band_mm")


def navigation_record(manifest: dict, train=None) -> dict:
    """The dataset settings a closed-loop trial needs, from a dataset manifest
    (stored in every checkpoint's provenance by ``learning.train``); with the
    training split ``train`` also its atlas priors (``target_priors``, as lists
    in metres under "target_priors_C_m") and array priors
    (``target_array_priors``, unit vectors under "target_array_priors_C")."""
    config = manifest["config"]
    record = {
        "tau": float(manifest["tau"]["tau"]),
        "targets": list(manifest["targets"]),
        "views": dict(config["views"]),
        "paths": dict(config["paths"]),
        "canonical_band_mm": float(config["canonical_band_mm"]),
        "history": int(manifest["history"]),
        "test_patients": list(manifest["splits"]["test"]["patients"]),
        "train_patients": list(manifest["splits"]["train"]["patients"]),
    }
    priors = {} if train is None else target_priors(train, manifest)
    if priors:
        record["target_priors_C_m"] = {k: v.tolist() for k, v in priors.items()}
    arrays = {} if train is None else target_array_priors(train, manifest)
    if arrays:
        record["target_array_priors_C"] = {k: v.tolist() for k, v in arrays.items()}
    return record


def _training_views(train, manifest, leave_out: int | None):
    """{target: (n, 4, 4) X_CP of the TRAINING patients' target views}.  Goal set
    g of a split is patient g // n_targets, target g % n_targets; ``leave_out``:
    a training patient index whose views do not count."""
    targets = list(manifest["targets"])
    mask = np.asarray(train.goal_mask, bool)
    poses = np.asarray(train.goal_poses)  # (G, M, 4, 4)
    views = {}
    for organ, target in enumerate(targets):
        sets = np.arange(organ, len(mask), len(targets))
        if leave_out is not None:
            sets = sets[sets // len(targets) != leave_out]
        chosen = poses[sets][mask[sets]]
        if len(chosen):
            views[target] = chosen
    return views


def target_priors(train, manifest, leave_out: int | None = None) -> dict:
    """{target: (3,) mean target-view position (m, frame C) of the TRAINING
    patients}: the atlas prior of ``PlannerConfig.prior_radius_mm``
    (``leave_out``: as ``_training_views``)."""
    views = _training_views(train, manifest, leave_out)
    return {target: X[:, :3, 3].mean(axis=0) for target, X in views.items()}


# Length of the mean of unit array directions below which they carry no
# direction worth a posture choice (1 = all alike; 0.5: the views' directions
# spread about 60 degrees around their mean, or split between opposites).
MIN_ARRAY_RESULTANT = 0.5


def target_array_priors(train, manifest, leave_out: int | None = None) -> dict:
    """{target: (3,) unit mean array direction x_P (frame C) of the TRAINING
    patients' target views}: which way the probe's array will likely point at the
    goal, for the Drake loop's start posture (``sim.diagram.expected_twist``).
    A target whose views point every way (a mean shorter than
    ``MIN_ARRAY_RESULTANT``) has none."""
    priors = {}
    for target, X in _training_views(train, manifest, leave_out).items():
        mean = X[:, :3, 0].mean(axis=0)
        length = float(np.linalg.norm(mean))
        if length >= MIN_ARRAY_RESULTANT:
            priors[target] = mean / length
    return priors


def navigation_settings(info: dict) -> dict:
    """A checkpoint's navigation record (model.json's provenance["navigation"]).

    Raises:
        PatientSetupError: the checkpoint predates the record.
    """
    record = (info.get("provenance") or {}).get("navigation")
    if not isinstance(record, dict) or any(k not in record for k in NAVIGATION_KEYS):
        raise PatientSetupError(
            "the checkpoint carries no navigation settings (tau, view and path "
            "rules); train it with this version of sono_drake"
        )
    return record


@dataclass
class PatientTarget:
    """One patient prepared for navigating to one target organ."""

    scene: PatientScene
    target: str
    # The goal set: the target views' graphs (full relation layout).
    goals: GraphBatch
    # (V, 4, 4) X_BP of the target views (for the final position error only).
    views_B: np.ndarray
    tau: float
    history: int
    # The target's atlas prior in C (m; the checkpoint's "target_priors_C_m"),
    # for PlannerConfig.prior_radius_mm; None when the checkpoint has none.
    prior_C: np.ndarray | None = None
    # The target's array prior in C (unit; "target_array_priors_C"), for the
    # Drake loop's start posture; None when the checkpoint has none.
    array_prior_C: np.ndarray | None = None


def prepare_patient_target(
    volume, sensing, settings: dict, target: str, cache_dir=None
) -> PatientTarget:
    """Scene, goal set and tau of ``target`` in ``volume`` (module docstring).

    Args:
        volume: the patient's LabelVolume; sensing: the checkpoint's SensingConfig;
        settings: ``navigation_settings(info)``; target: a schema node name.
    Raises:
        PatientSetupError: unknown target, target absent, or no target view.
    """
    from sono_drake.anatomy.canonical import canonical_frame
    from sono_drake.anatomy.surface import BodySurface, SurfaceError
    from sono_drake.trajectories.paths import PathConfig, feasibility_ok
    from sono_drake.trajectories.views import ViewCriteria, find_target_views

    names = sensing.schema.node_names
    if target not in names:
        raise PatientSetupError(
            f"unknown target organ {target!r}; the schema's nodes are "
            f"{', '.join(names)}"
        )
    source = volume.meta.get("source", "the label map")
    if volume.node_centroid_B(target) is None:
        raise PatientSetupError(f"{source}: no {target} in the label map")
    extractor = sensing.extractor()
    paths = PathConfig(**settings["paths"])
    criteria = ViewCriteria(**_tuples(settings["views"]))
    try:
        surface = BodySurface.from_volume(volume, cache_dir=cache_dir)
        X_CB, _ = canonical_frame(
            volume, tuple(settings["targets"]), settings["canonical_band_mm"]
        )
        scene = PatientScene(
            volume, surface, extractor, X_CB, np.deg2rad(paths.max_tilt_deg)
        )
    except SurfaceError as error:
        raise PatientSetupError(f"{source}: {error}") from None

    def contact_filter(q, X):
        return feasibility_ok(surface, q, X, extractor.probe, paths)

    views = find_target_views(
        volume, surface, extractor, target, criteria, contact_filter=contact_filter
    )
    if len(views.poses) == 0:
        raise PatientSetupError(
            f"{source}: no view of the {target} qualifies "
            f"({views.qualifying} candidates)"
        )
    return PatientTarget(
        scene=scene,
        target=target,
        goals=views.graphs,
        views_B=np.asarray(views.poses),
        tau=float(settings["tau"]),
        history=int(settings.get("history", 10)),
        prior_C=(
            np.asarray(settings["target_priors_C_m"][target], float)
            if target in settings.get("target_priors_C_m", {})
            else None
        ),
        array_prior_C=(
            np.asarray(settings["target_array_priors_C"][target], float)
            if target in settings.get("target_array_priors_C", {})
            else None
        ),
    )


def draw_start_poses(
    patient: PatientTarget,
    settings: dict,
    count: int,
    rng: np.random.Generator,
    spacing_mm: float = 15.0,
) -> np.ndarray:
    """Up to ``count`` start poses X_BP (n, 4, 4) on the skin (module docstring),
    in random order; fewer when the start region holds fewer."""
    from sono_drake.graph.distance import batch_goal_distance
    from sono_drake.trajectories.paths import PathConfig, sample_start_poses

    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    paths = replace(
        PathConfig(**settings["paths"]),
        starts_per_patient=3 * count + 8,
        min_start_spacing_mm=spacing_mm,
    )
    scene = patient.scene
    _, X, _ = sample_start_poses(
        scene.surface, patient.views_B, scene.extractor.probe, paths, rng
    )
    if len(X) == 0:
        return np.zeros((0, 4, 4))
    X = scene.project(X[rng.permutation(len(X))])
    d_goal = batch_goal_distance(scene.sense(X), patient.goals)
    return X[d_goal > patient.tau][:count]


def final_position_error_mm(patient: PatientTarget, X_BP: np.ndarray) -> float:
    """Distance (mm) from a face centre to the nearest target-view position."""
    p = np.asarray(X_BP, float)[:3, 3]
    return 1e3 * float(np.linalg.norm(patient.views_B[:, :3, 3] - p, axis=1).min())


def final_region_error_mm(patient: PatientTarget, X_BP: np.ndarray) -> float:
    """Distance (mm) from a face centre to the triangle the target-view positions
    span (the paper's "region defined by the three target-view positions")."""
    return 1e3 * distance_to_hull(
        np.asarray(X_BP, float)[:3, 3], patient.views_B[:, :3, 3]
    )


def distance_to_hull(point: np.ndarray, vertices: np.ndarray) -> float:
    """Distance from ``point`` (3,) to the region ``vertices`` (n >= 1, 3) span:
    the nearest vertex, the nearest point of a segment (2), of a triangle (3; a
    degenerate one: of its edges) or, for more than three, of the union of the
    triangles of every three (their convex hull where they lie in one plane, as
    views on the skin nearly do)."""
    p = np.asarray(point, float)
    v = np.asarray(vertices, float).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError("distance_to_hull needs at least one vertex")
    if len(v) > 3:
        from itertools import combinations

        return min(
            _distance_to_triangle(p, v[list(three)])
            for three in combinations(range(len(v)), 3)
        )
    return _distance_to_triangle(p, v)


def _distance_to_triangle(p: np.ndarray, v: np.ndarray) -> float:
    """``distance_to_hull`` for 1-3 vertices."""

    def segment(a, b):
        ab = b - a
        length2 = float(ab @ ab)
        s = 0.0 if length2 == 0 else float(np.clip((p - a) @ ab / length2, 0.0, 1.0))
        return float(np.linalg.norm(p - (a + s * ab)))

    if len(v) == 1:
        return float(np.linalg.norm(p - v[0]))
    edges = min(segment(v[i], v[(i + 1) % len(v)]) for i in range(len(v)))
    if len(v) == 2:
        return edges
    a, b, c = v
    normal = np.cross(b - a, c - a)
    area2 = float(normal @ normal)
    if area2 <= 1e-24:  # collinear: the hull is a segment
        return edges
    # Barycentric coordinates of p's projection onto the triangle's plane.
    offset = p - a
    u = np.cross(offset, c - a) @ normal / area2  # weight of b
    w = np.cross(b - a, offset) @ normal / area2  # weight of c
    if u >= 0 and w >= 0 and u + w <= 1:
        return abs(float(offset @ normal)) / np.sqrt(area2)
    return edges


def _tuples(data: dict) -> dict:
    """JSON lists back to the tuples the frozen config dataclasses hold."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
