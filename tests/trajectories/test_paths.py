"""Target views and skin-constrained trajectories on a synthetic patient."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sono_drake.anatomy.surface import BodySurface
from sono_drake.graph.extract import GraphExtractor
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.imaging.slicing import slice_volume
from sono_drake.trajectories.paths import (
    PathConfig,
    feasibility_ok,
    plan_trajectory,
    quality_control,
    sample_start_poses,
    step_metric,
    terminal_ok,
)
from sono_drake.trajectories.views import ViewCriteria, find_target_views

CONFIG = PathConfig()


@pytest.fixture(scope="module")
def scene(synthetic_patient, surface_cache):
    volume = synthetic_patient.volume
    surface = BodySurface.from_volume(volume, cache_dir=surface_cache)
    probe = ConvexProbe()
    extractor = GraphExtractor(DEFAULT_SCHEMA, probe)

    def contact(q, X):
        return feasibility_ok(surface, q, X, probe, CONFIG)

    views = {
        organ: find_target_views(
            volume, surface, extractor, organ, contact_filter=contact
        )
        for organ in ("gallbladder", "pancreas")
    }
    targets = np.concatenate([v.poses for v in views.values()])
    rng = np.random.default_rng(3)
    start_q, start_X, _ = sample_start_poses(surface, targets, probe, CONFIG, rng)
    trajectories = [
        plan_trajectory(surface, start_q[s], views[organ].q[v], CONFIG, rng)
        for organ in views
        for v in range(len(views[organ].q))
        for s in range(0, len(start_q), 4)
    ]
    return volume, surface, probe, views, start_X, trajectories


def test_three_distinct_views_per_target(scene):
    _, _, _, views, _, _ = scene
    for view in views.values():
        assert len(view.poses) == ViewCriteria().views_per_target
        for i in range(len(view.poses)):
            for j in range(i):
                apart = np.linalg.norm(view.poses[i, :3, 3] - view.poses[j, :3, 3])
                dpsi = abs(
                    (view.q[i, 2] - view.q[j, 2] + np.pi / 2) % np.pi - np.pi / 2
                )
                assert apart >= 0.015 or dpsi >= np.deg2rad(30) - 1e-9


def test_target_views_show_their_organ_unclipped(scene):
    volume, _, probe, views, _, _ = scene
    for organ, view in views.items():
        label = volume.node_label(organ)
        images = slice_volume(volume, view.poses, probe)
        sector = probe.sector_mask
        area = (images == label).sum(axis=(1, 2)) / sector.sum()
        assert np.all(area >= ViewCriteria().min_area_ratio), (organ, area)
        # Not on the sector's lateral edges: no target pixel in the outermost columns
        # of any row of the sector.
        for image in images:
            rows = np.flatnonzero(sector.any(axis=1))
            for r in rows[::8]:
                cols = np.flatnonzero(sector[r])
                assert image[r, cols[0]] != label and image[r, cols[-1]] != label


def test_start_poses_are_spaced_and_away_from_targets(scene):
    _, _, _, views, start_X, _ = scene
    assert len(start_X) == CONFIG.starts_per_patient
    gaps = np.linalg.norm(start_X[:, None, :3, 3] - start_X[None, :, :3, 3], axis=2)
    gaps[np.diag_indices(len(start_X))] = np.inf
    assert gaps.min() >= CONFIG.min_start_spacing_mm * 1e-3
    targets = np.concatenate([v.poses for v in views.values()])
    to_target = np.linalg.norm(
        start_X[:, None, :3, 3] - targets[None, :, :3, 3], axis=2
    )
    assert to_target.min() >= CONFIG.min_start_to_target_mm * 1e-3


def test_waypoints_stay_on_the_skin_within_the_tilt_limit(scene):
    _, surface, _, _, _, trajectories = scene
    points = np.concatenate([t.X_BP[:, :3, 3] for t in trajectories])
    beams = np.concatenate([t.X_BP[:, :3, 2] for t in trajectories])
    # Independent of BodySurface's own queries: trimesh's exact proximity.
    closest, distance, face = trimesh.proximity.closest_point(surface.mesh, points)
    assert distance.max() <= 2e-3
    inward = -surface.mesh.face_normals[face]
    tilt = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", beams, inward), -1, 1)))
    assert tilt.max() <= CONFIG.max_tilt_deg + 2.0  # face normal vs smoothed normal


def test_steps_within_bounds_and_paths_end_at_the_view(scene):
    _, surface, probe, views, _, trajectories = scene
    for trajectory in trajectories:
        X = trajectory.X_BP
        translation = np.linalg.norm(np.diff(X[:, :3, 3], axis=0), axis=1)
        R = np.swapaxes(X[:-1, :3, :3], 1, 2) @ X[1:, :3, :3]
        angle = np.degrees(
            np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
        )
        assert translation.max() <= CONFIG.max_step_mm * 1e-3 + 1e-12
        assert angle.max() <= CONFIG.max_step_deg + 1e-9
    checks = [quality_control(surface, t, probe, CONFIG) for t in trajectories]
    assert all(c["contact"] and c["continuity"] for c in checks)
    # Feasibility (face ends on the skin) rejects a few paths over convex regions.
    assert np.mean([c["feasibility"] for c in checks]) >= 0.8
    ends = np.array([t.X_BP[-1] for t in trajectories])
    targets = np.concatenate([v.poses for v in views.values()])
    assert (
        np.min(np.abs(ends[:, None] - targets[None]).max(axis=(2, 3)), axis=1).max()
        < 1e-12
    )


def test_retimed_steps_are_even_in_the_combined_metric(scene):
    _, _, _, _, _, trajectories = scene
    for trajectory in trajectories:
        assert trajectory.retimed
        # The combined metric from the poses, independently of step_metric.
        X = trajectory.X_BP
        translation = np.linalg.norm(np.diff(X[:, :3, 3], axis=0), axis=1)
        R = np.swapaxes(X[:-1, :3, :3], 1, 2) @ X[1:, :3, :3]
        angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
        metric = np.maximum(
            translation / (CONFIG.max_step_mm * 1e-3),
            angle / np.deg2rad(CONFIG.max_step_deg),
        )
        assert np.allclose(metric, step_metric(X, CONFIG), atol=1e-6)
        assert metric.max() <= 1.0 + 1e-9
        # No eased ramps: every step but the last is at least the documented minimum.
        assert metric[:-1].min() >= CONFIG.min_step_metric, metric.min()


def test_a_path_that_needs_too_many_waypoints_is_rejected_not_grown(scene):
    _, surface, probe, views, start_X, _ = scene
    tight = PathConfig(max_waypoints=6)
    q0 = views["pancreas"].q[0]
    qT = views["gallbladder"].q[0]
    trajectory = plan_trajectory(surface, q0, qT, tight, np.random.default_rng(0))
    assert not trajectory.retimed
    assert len(trajectory.X_BP) <= tight.max_waypoints
    assert quality_control(surface, trajectory, probe, tight)["continuity"] is False


def test_terminal_check_requires_a_late_first_match_and_a_visible_target():
    config = PathConfig(terminal_fraction=0.2, terminal_present_steps=3)
    tau = 0.3
    # 11 waypoints: the last 20 % starts at index floor(0.8 * 10) = 8.
    late = np.array([0.9] * 8 + [0.2, 0.1, 0.0])
    seen = np.ones(11, bool)
    assert terminal_ok(late, seen, tau, config)
    early = late.copy()
    early[3] = 0.25  # a goal match at 30 % of the way
    assert not terminal_ok(early, seen, tau, config)
    never = np.full(11, 0.9)
    assert not terminal_ok(never, seen, tau, config)
    lost = seen.copy()
    lost[-2] = False  # target vanishes one step before the end
    assert not terminal_ok(late, lost, tau, config)


def test_skin_parameters_round_trip_through_poses(scene):
    from sono_drake.trajectories.skin_poses import poses_from_q, q_from_poses

    _, surface, _, _, _, _ = scene
    region = surface.abdomen_region(margin=0.03)
    rng = np.random.default_rng(1)
    n = 200
    q = np.stack(
        [
            rng.uniform(-1.2, 1.2, n),
            rng.uniform(*region["height"], n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-0.3, 0.3, n),
            rng.uniform(-0.3, 0.3, n),
        ],
        1,
    )
    X, _, _ = poses_from_q(surface, q)
    back = q_from_poses(surface, X)
    assert np.allclose(back[:, [0, 3, 4]], q[:, [0, 3, 4]], atol=2e-3)
    assert np.allclose(back[:, 1], q[:, 1], atol=1e-3)
    dpsi = (back[:, 2] - q[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dpsi).max() < 2e-3


def test_projection_keeps_any_pose_on_the_skin_within_the_tilt_limit(scene):
    from sono_drake.trajectories.skin_poses import project_to_skin

    _, surface, _, _, start_X, _ = scene
    rng = np.random.default_rng(2)
    # Start poses pushed 3 cm off the skin, rotated up to 90 deg, some flipped.
    X = np.repeat(start_X, 10, axis=0)
    X[:, :3, 3] += rng.normal(scale=0.03, size=(len(X), 3))
    axes = rng.normal(size=(len(X), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0, np.pi / 2, len(X))
    from scipy.spatial.transform import Rotation

    X[:, :3, :3] = (
        Rotation.from_rotvec(axes * angles[:, None]).as_matrix() @ X[:, :3, :3]
    )
    X[::7, :3, :3] = X[::7, :3, :3] @ np.diag([1.0, -1.0, -1.0])  # beam outward
    limit = np.deg2rad(CONFIG.max_tilt_deg)
    projected, _ = project_to_skin(surface, X, limit)
    closest, distance, face = trimesh.proximity.closest_point(
        surface.mesh, projected[:, :3, 3]
    )
    assert distance.max() <= 2e-3
    _, normals, _ = surface.closest_points(projected[:, :3, 3])
    tilt = np.arccos(
        np.clip(np.einsum("ij,ij->i", projected[:, :3, 2], -normals), -1, 1)
    )
    assert tilt.max() <= limit + 1e-6
    assert np.allclose(
        projected[:, :3, :3] @ np.swapaxes(projected[:, :3, :3], 1, 2),
        np.eye(3),
        atol=1e-9,
    )
