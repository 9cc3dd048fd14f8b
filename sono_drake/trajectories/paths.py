"""Start poses, skin-constrained reference trajectories and their quality control.

Start poses (``sample_start_poses``): the accessible lower/mid abdomen is the part of
BodySurface's (theta, height) map with |theta| <= ``start_theta_deg`` and height
from the lower end of the abdomen region up to ``start_height_fraction`` of it; a
jittered grid of candidates there gets a random array direction psi in [0, pi) and
random tilts up to ``start_max_tilt_deg``; a candidate is infeasible when its face
is off the skin or tilted beyond the limit (contact QC below), and near-duplicates
are removed greedily so that kept face centres lie ``min_start_spacing_mm`` apart.

Trajectories (``plan_trajectory``): from a start q0 to a target view qT (the 5-D
skin parameters of ``skin_poses``), the path is q(s) = q0 + (qT - q0) * profile
plus a smooth sideways detour on the skin, sin(pi s) times a random offset of up to
``detour_fraction`` of the distance, perpendicular to the straight path in
(theta, height).  Position follows a smooth speed profile (raised-cosine ramps
over 15 % of the path at each end, constant speed between); orientation follows the
same profile warped by a random exponent (orientation adjusts earlier or later than
position), so paths differ in how they approach.
The waypoint count is the smallest that keeps every step within ``max_step_mm`` and
``max_step_deg`` (found by computing the poses and refining).

Quality control, each counted by name (``QC_CHECKS``):
- contact: every face centre within ``contact_tolerance_mm`` of the skin mesh and
  the beam within ``max_tilt_deg`` of the inward normal;
- feasibility: every waypoint inside the accessible region (|theta| within the
  abdomen window, height within the surface's range) with the face's lateral ends
  no more than ``max_face_gap_mm`` further off the skin than on flat skin (the
  curved face's own sag), i.e. no large air gap under a rocked face;
- continuity: every step within the translation and rotation bounds;
- terminal: the final SG matches the goal set under tau (applied once tau is
  calibrated, in ``data.build``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sono_drake.anatomy.surface import ABDOMEN_THETA, BodySurface
from sono_drake.imaging.poses import invert_pose, rotation_vector_from_matrix
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.trajectories.skin_poses import poses_from_q, wrap_angle

QC_CHECKS = ("contact", "feasibility", "continuity", "terminal")


@dataclass(frozen=True)
class PathConfig:
    """Start-pose and trajectory settings (see module docstring)."""

    starts_per_patient: int = 14
    start_theta_deg: float = 75.0
    start_height_fraction: float = 0.6
    start_max_tilt_deg: float = 10.0
    min_start_spacing_mm: float = 30.0
    # Starts closer than this (mm) to any target view are not useful starts.
    min_start_to_target_mm: float = 40.0
    max_step_mm: float = 5.0
    max_step_deg: float = 3.0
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
    return inside & (excess <= config.max_face_gap_mm * 1e-3)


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


def smooth_profile(s: np.ndarray, ramp: float = 0.15) -> np.ndarray:
    """Progress in [0, 1] at phase s: speed ramps up and down with raised-cosine
    ramps over ``ramp`` of the duration and cruises in between (C1-smooth; peak
    speed 1 / (1 - ramp) times the mean, so steps stay near their bound)."""
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)

    def ramp_area(x):  # integral of (1 - cos(pi x / ramp)) / 2 from 0 to x <= ramp
        return x / 2 - ramp / (2 * np.pi) * np.sin(np.pi * x / ramp)

    total = 1.0 - ramp
    up = ramp_area(np.minimum(s, ramp))
    cruise = np.clip(s - ramp, 0.0, 1.0 - 2 * ramp)
    down_x = np.clip(s - (1.0 - ramp), 0.0, ramp)
    down = down_x - ramp_area(down_x)
    return (up + cruise + down) / total


def _path_q(q0, qT, s, detour, warp):
    """Skin parameters along the path at phases s (n,) in [0, 1]."""
    delta = qT - q0
    delta[2] = (delta[2] + np.pi) % (2 * np.pi) - np.pi  # shortest psi change
    position = smooth_profile(s)
    orientation = smooth_profile(s**warp)
    q = q0 + np.outer(position, delta)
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


@dataclass
class Trajectory:
    q: np.ndarray  # (T, 5)
    X_BP: np.ndarray  # (T, 4, 4)
    tilt: np.ndarray  # (T,)


def plan_trajectory(
    surface: BodySurface,
    q0: np.ndarray,
    qT: np.ndarray,
    config: PathConfig,
    rng: np.random.Generator,
    radius_m: float = 0.14,
) -> Trajectory:
    """A smooth skin-constrained path from q0 to qT (module docstring)."""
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
    # First guess from a dense preview, then refine until every step is in bounds.
    preview_s = np.linspace(0, 1, 64)
    X, _, _ = poses_from_q(surface, _path_q(q0, qT, preview_s, detour, warp))
    translation, rotation = step_sizes(X)
    total = max(
        translation.sum() / (config.max_step_mm * 1e-3),
        rotation.sum() / np.deg2rad(config.max_step_deg),
    )
    count = max(2, int(np.ceil(total / (1 - 0.15) * 1.03)) + 1)  # profile peak
    for _ in range(6):
        s = np.linspace(0, 1, count)
        q = _path_q(q0, qT, s, detour, warp)
        q[-1] = qT  # end exactly at the target view
        X, _, tilt = poses_from_q(surface, q)
        translation, rotation = step_sizes(X)
        if (translation.max(initial=0) <= config.max_step_mm * 1e-3) and (
            rotation.max(initial=0) <= np.deg2rad(config.max_step_deg)
        ):
            break
        ratio = max(
            translation.max() / (config.max_step_mm * 1e-3),
            rotation.max() / np.deg2rad(config.max_step_deg),
        )
        count = int(np.ceil((count - 1) * ratio * 1.05)) + 1
    return Trajectory(q=q, X_BP=X, tilt=tilt)


def quality_control(
    surface: BodySurface,
    trajectory: Trajectory,
    probe: ConvexProbe,
    config: PathConfig,
) -> dict[str, bool]:
    """Contact, feasibility and continuity of one trajectory (terminal: data.build)."""
    translation, rotation = step_sizes(trajectory.X_BP)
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
