"""Skin-constrained probe poses: a 5-D parameterization q -> X_BP.

A probe pose on the skin is q = (theta, height, psi, tilt_a, tilt_b):
- (theta, height): the face centre on the skin, BodySurface's cylindrical map
  (theta from anterior toward the patient's right, radians; height = z_B, metres);
- the local skin frame S at that point: z_S = -n (into the body), y_S = the
  superior direction +z_B projected onto the tangent plane, x_S = y_S x z_S (on the
  anterior wall x_S is the patient's right, +x_B);
- the beam z_P = normalize(tan(tilt_a), tan(tilt_b), 1) in S: tilt_a rocks the beam
  toward x_S, tilt_b toward y_S (radians); the angle between beam and inward normal
  is the tilt;
- psi: the array direction x_P is [cos psi, sin psi, 0]_S made orthogonal to the
  beam: psi = 0 a transverse view (array across the body), psi = pi/2 a
  longitudinal (sagittal) view.

Interpolating q is what keeps a path on the skin: every q maps to a face centre on
the surface and a beam within the tilt limit of the local normal.
"""

from __future__ import annotations

import numpy as np

from sono_drake.anatomy.surface import BodySurface

Q_NAMES = ("theta", "height", "psi", "tilt_a", "tilt_b")


def skin_frames(normals_B: np.ndarray) -> np.ndarray:
    """Local skin frames R_BS (n, 3, 3) from outward normals (n, 3)."""
    n = np.asarray(normals_B, float).reshape(-1, 3)
    z = -n
    up = np.array([0.0, 0.0, 1.0])
    y = up - (z @ up)[:, None] * z
    norm = np.linalg.norm(y, axis=1, keepdims=True)
    # On a (nearly) horizontal skin patch the superior direction degenerates: use +y_B.
    fallback = np.array([0.0, 1.0, 0.0]) - z[:, 1:2] * z
    y = np.where(norm > 1e-6, y / np.maximum(norm, 1e-12), fallback)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=2)


def probe_rotation_in_skin_frame(psi, tilt_a, tilt_b) -> np.ndarray:
    """R_SP (n, 3, 3) of the probe in the skin frame (see module docstring)."""
    psi, tilt_a, tilt_b = np.broadcast_arrays(
        np.asarray(psi, float), np.asarray(tilt_a, float), np.asarray(tilt_b, float)
    )
    beam = np.stack([np.tan(tilt_a), np.tan(tilt_b), np.ones_like(psi)], -1)
    beam /= np.linalg.norm(beam, axis=-1, keepdims=True)
    lateral = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], -1)
    lateral = lateral - np.sum(lateral * beam, -1, keepdims=True) * beam
    lateral /= np.linalg.norm(lateral, axis=-1, keepdims=True)
    elevation = np.cross(beam, lateral)
    return np.stack([lateral, elevation, beam], axis=-1).reshape(-1, 3, 3)


def poses_from_q(surface: BodySurface, q: np.ndarray):
    """Probe poses X_BP (n, 4, 4) for skin parameters q (n, 5).

    Heights beyond the surface's tabulated range are clamped to it; such poses sit
    at the mesh's end and fail the trajectories' feasibility checks (the range
    check on q, and the real-skin check where the scan is cut).
    Returns (X_BP, normals_B (n, 3), tilt (n,) radians).
    """
    q = np.asarray(q, float).reshape(-1, 5)
    points, normals = surface.param_to_point(q[:, 0], q[:, 1], clip=True)
    R_BS = skin_frames(normals)
    R_SP = probe_rotation_in_skin_frame(q[:, 2], q[:, 3], q[:, 4])
    X = np.zeros((len(q), 4, 4))
    X[:, :3, :3] = R_BS @ R_SP
    X[:, :3, 3] = points
    X[:, 3, 3] = 1.0
    tilt = np.arccos(np.clip(R_SP[:, 2, 2], -1.0, 1.0))
    return X, normals, tilt


def aim_tilts(surface_normals: np.ndarray, p_B: np.ndarray, target_B: np.ndarray):
    """(tilt_a, tilt_b, tilt) that point the beam from skin points p_B at target_B."""
    R_BS = skin_frames(surface_normals)
    direction_B = np.asarray(target_B, float) - np.asarray(p_B, float)
    direction_B /= np.linalg.norm(direction_B, axis=-1, keepdims=True)
    d_S = np.einsum("nji,nj->ni", R_BS, direction_B)  # R_BS^T d
    with np.errstate(divide="ignore", invalid="ignore"):
        tilt_a = np.arctan2(d_S[:, 0], d_S[:, 2])
        tilt_b = np.arctan2(d_S[:, 1], d_S[:, 2])
    tilt = np.arccos(np.clip(d_S[:, 2], -1.0, 1.0))
    return tilt_a, tilt_b, tilt


def wrap_angle(a):
    """Angles wrapped into (-pi, pi]."""
    return -((-np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi)


def q_from_poses(surface: BodySurface, X_BP: np.ndarray) -> np.ndarray:
    """Skin parameters q (n, 5) of probe poses (n, 4, 4): the inverse of
    ``poses_from_q`` for poses on the skin, a projection for the others.

    The face centre goes to its closest skin point (theta, height); the beam and
    array direction are expressed in that point's skin frame (tilt_a, tilt_b and
    psi as defined in the module docstring).  A beam pointing out of the body
    (z_S component <= 0) is replaced by the inward normal.
    """
    X_BP = np.asarray(X_BP, float).reshape(-1, 4, 4)
    closest, _, _ = surface.closest_points(X_BP[:, :3, 3])
    theta, height = surface.point_to_param(closest)
    lo, hi = surface.height_range
    height = np.clip(height, lo + 1e-3, hi - 1e-3)
    _, normals = surface.param_to_point(theta, height, clip=True)
    R_SP = np.swapaxes(skin_frames(normals), 1, 2) @ X_BP[:, :3, :3]
    beam, lateral = R_SP[:, :, 2], R_SP[:, :, 0]
    outward = beam[:, 2] <= 1e-6
    beam = np.where(outward[:, None], [0.0, 0.0, 1.0], beam)
    tilt_a = np.arctan2(beam[:, 0], beam[:, 2])
    tilt_b = np.arctan2(beam[:, 1], beam[:, 2])
    # The in-plane direction (cos psi, sin psi, 0) whose part normal to the beam is
    # the lateral axis: lateral - (l_z / b_z) beam has no z component.
    v = lateral - (lateral[:, 2] / beam[:, 2])[:, None] * beam
    psi = np.arctan2(v[:, 1], v[:, 0])
    return np.stack([theta, height, psi, tilt_a, tilt_b], axis=1)


def clamp_q(q: np.ndarray, region: dict, max_tilt_rad: float) -> np.ndarray:
    """q (n, 5) moved into the (theta, height) region and the tilt limit.

    The tilt is clamped along its own direction (the beam keeps the side it leans
    to); psi is left as it is.
    """
    q = np.asarray(q, float).reshape(-1, 5).copy()
    q[:, 0] = np.clip(wrap_angle(q[:, 0]), *region["theta"])
    q[:, 1] = np.clip(q[:, 1], *region["height"])
    beam = np.stack([np.tan(q[:, 3]), np.tan(q[:, 4]), np.ones(len(q))], 1)
    beam /= np.linalg.norm(beam, axis=1, keepdims=True)
    tilt = np.arccos(np.clip(beam[:, 2], -1.0, 1.0))
    over = tilt > max_tilt_rad
    if over.any():
        phi = np.arctan2(beam[over, 1], beam[over, 0])
        z = np.cos(max_tilt_rad)
        x = np.sin(max_tilt_rad) * np.cos(phi)
        y = np.sin(max_tilt_rad) * np.sin(phi)
        q[over, 3] = np.arctan2(x, z)
        q[over, 4] = np.arctan2(y, z)
    return q


def project_to_skin(
    surface: BodySurface,
    X_BP: np.ndarray,
    max_tilt_rad: float,
    region: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Probe poses moved onto the skin constraint: face centre on the skin (within
    ``region``, default the abdomen window), beam within ``max_tilt_rad`` of the
    inward normal.  Returns (X_BP (n, 4, 4), q (n, 5))."""
    region = surface.abdomen_region(margin=0.02) if region is None else region
    q = clamp_q(q_from_poses(surface, X_BP), region, max_tilt_rad)
    X, _, _ = poses_from_q(surface, q)
    return X, q
