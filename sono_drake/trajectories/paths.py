"""Start poses, skin-constrained reference trajectories and their quality control.

Start poses (``sample_start_poses``): the accessible lower/mid abdomen is the part of
BodySurface's (theta, height) map with |theta| <= ``start_theta_deg`` and height
from the lower end of the abdomen region up to ``start_height_fraction`` of it; a
jittered grid of candidates there gets a random array direction psi in [0, pi) and
random tilts up to ``start_max_tilt_deg``; a candidate is infeasible when its face
is off the skin or tilted beyond the limit (contact QC below), and near-duplicates
are removed greedily so that kept face centres lie ``min_start_spacing_mm`` apart.

Trajectories (``plan_trajectory``): from a start q0 to a target view qT (the 5-D
skin parameters of ``skin_poses``), the path's geometry is q(s) = q0 + (qT - q0) s
plus a smooth sideways detour on the skin, sin(pi s) times a random offset of up to
``detour_fraction`` of the distance, perpendicular to the straight path in
(theta, height); orientation follows s warped by a random exponent (it adjusts
earlier or later than position), so paths differ in how they approach.
Re-timing: the waypoints are spaced evenly in one combined step metric,
m = max(|dp| / max_step_mm, |d angle| / max_step_deg) (translation of the face
centre and rotation angle of the relative pose), with no eased ramps: the path is
previewed densely, its cumulative metric tau(s) computed, and n steps placed at
equal increments of tau with n the smallest count whose increment is at most
``step_fill`` (just below 1); the actual poses are then checked and n raised if a
step exceeds a bound.  Every step therefore has m close to ``step_fill`` (at least
``min_step_metric`` except, at most, where translation and rotation trade
dominance), and the path ends exactly at the target view.  Both the preview and the
refinement are bounded: a path that needs more than ``max_waypoints`` waypoints, or
that still breaks a bound after ``refine_iterations`` refinements, is rejected
(counted as "continuity"), never grown without limit.

Quality control, each counted by name (``QC_CHECKS``):
- contact: every face centre within ``contact_tolerance_mm`` of the skin mesh and
  the beam within ``max_tilt_deg`` of the inward normal;
- feasibility: every waypoint inside the accessible region (|theta| within the
  abdomen window, height within the surface's range) with the face's lateral ends
  no more than ``max_face_gap_mm`` further off the skin than on flat skin (the
  curved face's own sag), i.e. no large air gap under a rocked face, and the face
  centre and the four ends of its footprint on real skin (not near a cut face of
  the scan: ``BodySurface.on_real_skin``);
- continuity: every step within the translation and rotation bounds, reached
  within the re-timing bounds above;
- terminal (applied in ``data.build`` once tau is calibrated; see
  ``terminal_ok``): the path's first goal match comes in its last
  ``terminal_fraction`` (a path that matches the goal earlier and then moves on
  would teach the model to leave the goal), and the target is present in each of
  its last ``terminal_present_steps`` waypoints.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sono_drake.anatomy.surface import ABDOMEN_THETA, BodySurface
from sono_drake.imaging.poses import invert_pose, rotation_vector_from_matrix
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.trajectories.skin_poses import poses_from_q, wrap_angle

QC_CHECKS = ("contact", "feasibility", "continuity", "terminal")

# Preview resolution of the re-timing (segments per expected step, and a floor).
_PREVIEW_PER_STEP = 4
_PREVIEW_MIN = 129


@dataclass(frozen=True)
class PathConfig:
    """Start-pose and trajectory settings (see module docstring)."""

    starts_per_patient: int = 16
    start_theta_deg: float = 75.0
    start_height_fraction: float = 0.6
    start_max_tilt_deg: float = 10.0
    min_start_spacing_mm: float = 30.0
    # Starts closer than this (mm) to any target view are not useful starts.
    min_start_to_target_mm: float = 40.0
    max_step_mm: float = 5.0
    max_step_deg: float = 4.0
    # Waypoints are spaced at this fraction of the combined step bound (< 1 leaves
    # room for the difference between the preview and the actual poses).
    step_fill: float = 0.95
    # Documented lower bound of the combined step metric of every step but the last.
    min_step_metric: float = 0.5
    # Bounds of the re-timing: longest path (waypoints) and refinement rounds.
    max_waypoints: int = 160
    refine_iterations: int = 3
    # Terminal check: the first goal match lies in this last fraction of the path,
    # and the target is present in this many final waypoints.
    terminal_fraction: float = 0.2
    terminal_present_steps: int = 3
    max_tilt_deg: float = 30.0
    detour_fraction: float = 0.15
    contact_tolerance_mm: float = 2.0
    max_face_gap_mm: float = 8.0

    def __post_init__(self) -> None:
        if self.starts_per_patient < 1:
            raise ValueError(
                f"starts_per_patient must be >= 1, got {self.starts_per_patient}"
            )
        if self.max_step_mm <= 0 or self.max_step_deg <= 0:
            raise ValueError("max_step_mm and max_step_deg must be > 0")
        if not 0.5 <= self.step_fill <= 1.0:
            raise ValueError(f"step_fill must lie in [0.5, 1], got {self.step_fill}")
        if self.max_waypoints < 2 or self.refine_iterations < 0:
            raise ValueError("max_waypoints must be >= 2, refine_iterations >= 0")
        if not 0 < self.terminal_fraction <= 1:
            raise ValueError(
                f"terminal_fraction must lie in (0, 1], got {self.terminal_fraction}"
            )
        if not 0 < self.start_height_fraction <= 1:
            raise ValueError(
                f"start_height_fraction must lie in (0, 1], "
                f"got {self.start_height_fraction}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def contact_ok(
    surface: BodySurface, X_BP: np.ndarray, tilt: np.ndarray, config: PathConfig
) -> np.ndarray:
    """Contact check per pose: face centre on the skin, tilt within the limit."""
    _, _, distance = surface.closest_points(X_BP[:, :3, 3])
    return (distance <= config.contact_tolerance_mm * 1e-3) & (
        tilt <= np.deg2rad(config.max_tilt_deg)
    )


def feasibility_ok(
    surface: BodySurface,
    q: np.ndarray,
    X_BP: np.ndarray,
    probe: ConvexProbe,
    config: PathConfig,
) -> np.ndarray:
    """Feasibility per pose: inside the accessible window, face ends on the skin."""
    lo, hi = surface.height_range
    inside = (
        (q[:, 0] >= ABDOMEN_THETA[0])
        & (q[:, 0] <= ABDOMEN_THETA[1])
        & (q[:, 1] > lo + 0.01)
        & (q[:, 1] < hi - 0.01)
    )
    half = probe.face_lateral_m / 2
    ends_P = np.array([[-half, 0, -probe.face_sag_m], [half, 0, -probe.face_sag_m]])
    ends_B = np.einsum("nij,kj->nki", X_BP[:, :3, :3], ends_P) + X_BP[:, None, :3, 3]
    signed = surface.signed_distance(ends_B.reshape(-1, 3)).reshape(len(q), 2)
    excess = signed.max(axis=1) - probe.face_sag_m
    # Centre and footprint ends (lateral and elevation) on real skin.
    elevation = probe.face_elevation_m / 2
    footprint_P = np.array(
        [
            [0.0, 0.0, 0.0],
            [-half, 0.0, -probe.face_sag_m],
            [half, 0.0, -probe.face_sag_m],
            [0.0, -elevation, 0.0],
            [0.0, elevation, 0.0],
        ]
    )
    footprint_B = (
        np.einsum("nij,kj->nki", X_BP[:, :3, :3], footprint_P) + X_BP[:, None, :3, 3]
    )
    real = surface.on_real_skin(footprint_B).all(axis=1)
    return inside & real & (excess <= config.max_face_gap_mm * 1e-3)


def sample_start_poses(
    surface: BodySurface,
    targets_X: np.ndarray,
    probe: ConvexProbe,
    config: PathConfig,
    rng: np.random.Generator,
):
    """Diverse feasible start poses: returns (q (S, 5), X_BP (S, 4, 4), rejected)."""
    region = surface.abdomen_region(margin=0.02)
    lo, hi = region["height"]
    top = lo + config.start_height_fraction * (hi - lo)
    half = np.deg2rad(config.start_theta_deg)
    # A jittered grid 4x denser than needed, visited in random order.
    count = 4 * config.starts_per_patient
    columns = int(np.ceil(np.sqrt(count * 2 * half / 1.2)))
    rows = int(np.ceil(count / columns))
    theta_edges = np.linspace(-half, half, columns + 1)
    height_edges = np.linspace(lo, top, rows + 1)
    T, H = np.meshgrid(theta_edges[:-1], height_edges[:-1], indexing="ij")
    T = T.ravel() + rng.uniform(0, theta_edges[1] - theta_edges[0], T.size)
    H = H.ravel() + rng.uniform(0, height_edges[1] - height_edges[0], H.size)
    n = T.size
    tilt_limit = np.deg2rad(config.start_max_tilt_deg)
    q = np.stack(
        [
            T,
            H,
            rng.uniform(0, np.pi, n),
            rng.uniform(-tilt_limit, tilt_limit, n) / np.sqrt(2),
            rng.uniform(-tilt_limit, tilt_limit, n) / np.sqrt(2),
        ],
        1,
    )
    X, _, tilt = poses_from_q(surface, q)
    ok = contact_ok(surface, X, tilt, config) & feasibility_ok(
        surface, q, X, probe, config
    )
    if len(targets_X):
        to_target = np.linalg.norm(
            X[:, None, :3, 3] - targets_X[None, :, :3, 3], axis=2
        ).min(axis=1)
        ok &= to_target >= config.min_start_to_target_mm * 1e-3
    rejected = int((~ok).sum())
    chosen: list[int] = []
    for index in rng.permutation(n):
        if not ok[index]:
            continue
        if chosen:
            gaps = np.linalg.norm(X[chosen, :3, 3] - X[index, :3, 3], axis=1)
            if gaps.min() < config.min_start_spacing_mm * 1e-3:
                continue
        chosen.append(int(index))
        if len(chosen) == config.starts_per_patient:
            break
    chosen_index = np.array(sorted(chosen), dtype=int)
    return q[chosen_index], X[chosen_index], rejected


def _path_q(q0, qT, s, detour, warp):
    """Skin parameters along the path's geometry at phases s (n,) in [0, 1]."""
    delta = qT - q0
    delta[2] = (delta[2] + np.pi) % (2 * np.pi) - np.pi  # shortest psi change
    orientation = s**warp
    q = q0 + np.outer(s, delta)
    q[:, 2:] = q0[2:] + np.outer(orientation, delta[2:])
    bump = np.sin(np.pi * s)
    q[:, 0] += bump * detour[0]
    q[:, 1] += bump * detour[1]
    q[:, 2] = wrap_angle(q[:, 2])
    return q


def step_sizes(X_BP: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step translation (m) and rotation angle (rad) between consecutive poses."""
    if len(X_BP) < 2:
        return np.zeros(0), np.zeros(0)
    A = invert_pose(X_BP[:-1]) @ X_BP[1:]
    return np.linalg.norm(A[:, :3, 3], axis=1), np.linalg.norm(
        rotation_vector_from_matrix(A[:, :3, :3]), axis=1
    )


def step_metric(X_BP: np.ndarray, config: PathConfig) -> np.ndarray:
    """Combined step metric max(|dp| / max_step_mm, |angle| / max_step_deg) per step."""
    translation, rotation = step_sizes(X_BP)
    return np.maximum(
        translation / (config.max_step_mm * 1e-3),
        rotation / np.deg2rad(config.max_step_deg),
    )


@dataclass
class Trajectory:
    q: np.ndarray  # (T, 5)
    X_BP: np.ndarray  # (T, 4, 4)
    tilt: np.ndarray  # (T,)
    # False when re-timing could not meet the step bounds within its limits.
    retimed: bool = True


def plan_trajectory(
    surface: BodySurface,
    q0: np.ndarray,
    qT: np.ndarray,
    config: PathConfig,
    rng: np.random.Generator,
    radius_m: float = 0.14,
) -> Trajectory:
    """A skin-constrained path from q0 to qT, re-timed (module docstring).

    Bounded: at most ``max_waypoints`` waypoints and ``refine_iterations`` rounds;
    a path that cannot meet the step bounds within them comes back with
    ``retimed = False`` (and at most ``max_waypoints`` poses).
    """
    q0 = np.asarray(q0, float).copy()
    qT = np.asarray(qT, float).copy()
    # Straight-line direction in (arc length, height) to place the detour sideways.
    d_arc = (qT[0] - q0[0]) * radius_m
    d_h = qT[1] - q0[1]
    length = np.hypot(d_arc, d_h)
    side = np.array([-d_h, d_arc]) / max(length, 1e-9)
    amount = rng.uniform(-config.detour_fraction, config.detour_fraction) * length
    detour = np.array([side[0] * amount / radius_m, side[1] * amount])
    warp = float(np.exp(rng.uniform(np.log(0.7), np.log(1.4))))

    def poses_at(s):
        q = _path_q(q0, qT, s, detour, warp)
        q[-1] = qT  # end exactly at the target view (s[-1] is always 1)
        X, _, tilt = poses_from_q(surface, q)
        return q, X, tilt

    # Dense preview (bounded), cumulative combined metric tau(s).
    preview = _PREVIEW_MIN
    for _ in range(2):
        s_dense = np.linspace(0.0, 1.0, preview)
        _, X_dense, _ = poses_at(s_dense)
        tau = np.concatenate([[0.0], np.cumsum(step_metric(X_dense, config))])
        wanted = int(np.ceil(tau[-1] / config.step_fill)) * _PREVIEW_PER_STEP + 1
        if wanted <= preview or preview >= config.max_waypoints * _PREVIEW_PER_STEP:
            break
        preview = min(wanted, config.max_waypoints * _PREVIEW_PER_STEP + 1)
    steps = max(1, int(np.ceil(tau[-1] / config.step_fill)))
    for _ in range(config.refine_iterations + 1):
        if steps + 1 > config.max_waypoints:
            break
        s = np.interp(np.linspace(0.0, tau[-1], steps + 1), tau, s_dense)
        s[0], s[-1] = 0.0, 1.0
        q, X, tilt = poses_at(s)
        worst = step_metric(X, config).max(initial=0.0)
        if worst <= 1.0:
            return Trajectory(q=q, X_BP=X, tilt=tilt)
        steps = int(np.ceil(steps * worst / config.step_fill))
    # Out of bounds: a short stand-in the caller rejects (never grown further).
    s = np.linspace(0.0, 1.0, min(config.max_waypoints, max(2, steps + 1)))
    q, X, tilt = poses_at(s)
    return Trajectory(q=q, X_BP=X, tilt=tilt, retimed=False)


def terminal_ok(
    goal_distance: np.ndarray,
    target_present: np.ndarray,
    tau: float,
    config: PathConfig,
) -> bool:
    """Terminal check of one path (module docstring).

    Args:
        goal_distance: (T,) d_goal of every waypoint against its goal set.
        target_present: (T,) whether the target node is present at each waypoint.
        tau: the goal-match threshold.
    """
    goal_distance = np.asarray(goal_distance)
    matched = np.flatnonzero(goal_distance <= tau)
    if len(matched) == 0:
        return False
    first_allowed = int(
        np.floor((1.0 - config.terminal_fraction) * (len(goal_distance) - 1))
    )
    tail = np.asarray(target_present)[-config.terminal_present_steps :]
    return bool(matched[0] >= first_allowed and tail.all())


def quality_control(
    surface: BodySurface,
    trajectory: Trajectory,
    probe: ConvexProbe,
    config: PathConfig,
) -> dict[str, bool]:
    """Contact, feasibility and continuity of one trajectory (terminal: data.build)."""
    translation, rotation = step_sizes(trajectory.X_BP)
    if not trajectory.retimed:
        return {"contact": True, "feasibility": True, "continuity": False}
    return {
        "contact": bool(
            contact_ok(surface, trajectory.X_BP, trajectory.tilt, config).all()
        ),
        "feasibility": bool(
            feasibility_ok(surface, trajectory.q, trajectory.X_BP, probe, config).all()
        ),
        "continuity": bool(
            translation.max(initial=0) <= config.max_step_mm * 1e-3 + 1e-12
            and rotation.max(initial=0) <= np.deg2rad(config.max_step_deg) + 1e-12
        ),
    }
