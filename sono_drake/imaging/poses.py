"""Small SE(3) helpers (numpy only): poses from xyz + roll-pitch-yaw, rotation vectors.

Conventions
- A pose X_BP is a 4x4 homogeneous transform (metres) mapping probe-frame points to
  the body frame: p_B = X_BP @ [p_P, 1].  Batches are (n, 4, 4).
- Roll-pitch-yaw (rpy) is Drake's RollPitchYaw: a rotation about the FIXED axes x,
  then y, then z, i.e. R = Rz(yaw) @ Ry(pitch) @ Rx(roll), with rpy = (roll, pitch,
  yaw).  The CLI's ``--pose X Y Z RX RY RZ`` is (x, y, z) in mm and (roll, pitch, yaw)
  in degrees in this convention.
- A rotation vector w (radians) is axis * angle; ``rotation_matrix_from_vector`` is the
  exponential map (Rodrigues) and ``rotation_vector_from_matrix`` its inverse with the
  angle in [0, pi].
"""

from __future__ import annotations

import numpy as np

# Tolerance on |R^T R - I| and |det R - 1| accepted as a rotation (float32 round
# trips and 6-D-rotation decodes stay well inside it).
ROTATION_TOLERANCE = 1e-4


def rotation_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for rpy (..., 3) in radians -> (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    roll, pitch, yaw = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def rpy_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_rpy`: (..., 3, 3) -> rpy (..., 3), radians.

    Pitch lies in [-pi/2, pi/2]; at gimbal lock (|pitch| = pi/2) roll is set to 0.
    """
    R = np.asarray(R, dtype=np.float64)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    cos_pitch = np.hypot(R[..., 0, 0], R[..., 1, 0])
    locked = cos_pitch < 1e-9
    roll = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    yaw = np.where(
        locked,
        np.arctan2(-R[..., 0, 1], R[..., 1, 1]),
        np.arctan2(R[..., 1, 0], R[..., 0, 0]),
    )
    return np.stack([roll, pitch, yaw], axis=-1)


def pose_from_xyz_rpy(p_m: np.ndarray, rpy_rad: np.ndarray) -> np.ndarray:
    """4x4 pose(s) from translation (..., 3) in metres and rpy (..., 3) in radians."""
    p_m = np.asarray(p_m, dtype=np.float64)
    R = rotation_from_rpy(rpy_rad)
    shape = np.broadcast_shapes(p_m.shape[:-1], R.shape[:-2])
    X = np.zeros(shape + (4, 4))
    X[..., :3, :3] = R
    X[..., :3, 3] = p_m
    X[..., 3, 3] = 1.0
    return X


def pose_from_xyz_mm_rpy_deg(xyz_mm, rpy_deg) -> np.ndarray:
    """CLI convention: translation in mm, roll-pitch-yaw in degrees -> X (metres)."""
    return pose_from_xyz_rpy(
        np.asarray(xyz_mm, dtype=np.float64) * 1e-3,
        np.deg2rad(np.asarray(rpy_deg, dtype=np.float64)),
    )


def xyz_mm_rpy_deg_from_pose(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_from_xyz_mm_rpy_deg`."""
    X = np.asarray(X, dtype=np.float64)
    return X[..., :3, 3] * 1e3, np.rad2deg(rpy_from_rotation(X[..., :3, :3]))


def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [w]x."""
    w = np.asarray(w, dtype=np.float64)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def rotation_matrix_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (..., 3) in radians -> (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    angle = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    # Taylor series below 1e-8 rad keeps the expansion exact to double precision.
    a = np.where(small, 1.0 - angle**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - angle**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_vector_from_matrix(R: np.ndarray) -> np.ndarray:
    """Log map: (..., 3, 3) rotation -> rotation vector (..., 3), angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos_angle = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos_angle)
    vee = np.stack(
        [
            R[..., 2, 1] - R[..., 1, 2],
            R[..., 0, 2] - R[..., 2, 0],
            R[..., 1, 0] - R[..., 0, 1],
        ],
        axis=-1,
    )
    sin_angle = np.sin(angle)
    small = angle < 1e-6
    near_pi = angle > np.pi - 1e-3
    scale = np.where(
        small, 0.5 + angle**2 / 12.0, angle / np.where(small, 1.0, 2 * sin_angle)
    )
    w = vee * scale[..., None]
    if np.any(near_pi):
        # Near pi the antisymmetric part vanishes: take the axis from R + I instead.
        B = (R[near_pi] + np.eye(3)) / 2.0
        column = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = np.take_along_axis(B, column[:, None, None], axis=-1)[..., 0]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # Pick the sign that agrees with the (small) antisymmetric part.
        sign = np.where(np.sum(axis * vee[near_pi], axis=-1) < 0, -1.0, 1.0)
        w[near_pi] = axis * (sign * angle[near_pi])[:, None]
    return w


def invert_pose(X: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4)."""
    X = np.asarray(X, dtype=np.float64)
    R_T = np.swapaxes(X[..., :3, :3], -1, -2)
    inverse = np.zeros_like(X)
    inverse[..., :3, :3] = R_T
    inverse[..., :3, 3] = -(R_T @ X[..., :3, 3, None])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def as_pose_batch(X: np.ndarray, name: str = "X_BP") -> np.ndarray:
    """Validate pose(s) (4, 4) or (n, 4, 4) -> float64 (n, 4, 4).

    Raises:
        ValueError: wrong shape, non-finite entries, or a block that is not a rotation.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.shape == (4, 4):
        X = X[None]
    if X.ndim != 3 or X.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4) or (n, 4, 4), got {X.shape}")
    finite = np.isfinite(X).all(axis=(1, 2))
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{name}[{bad}] holds NaN or inf: poses must be finite")
    R = X[:, :3, :3]
    orthogonality = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R) if len(X) else np.ones(0)
    bad_rotation = (orthogonality > ROTATION_TOLERANCE) | (
        np.abs(det - 1.0) > ROTATION_TOLERANCE
    )
    bad_row = np.abs(X[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) > 1e-9
    if bad_rotation.any() or bad_row.any():
        bad = int(np.flatnonzero(bad_rotation | bad_row)[0])
        raise ValueError(
            f"{name}[{bad}] is not a rigid transform (rotation block not orthonormal "
            "with det 1, or last row not [0, 0, 0, 1])"
        )
    return X


def pose_looking_along(
    p_BF: np.ndarray, beam_B: np.ndarray, lateral_B: np.ndarray
) -> np.ndarray:
    """Probe pose X_BP with its face centre at p_BF, +z_P along beam_B, +x_P near
    lateral_B (made orthogonal to the beam).  All (3,) in B; metres.
    """
    z = np.asarray(beam_B, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(lateral_B, dtype=np.float64)
    x = x - np.dot(x, z) * z
    norm = np.linalg.norm(x)
    if norm < 1e-9:
        raise ValueError("lateral direction is parallel to the beam")
    x /= norm
    y = np.cross(z, x)
    X = np.eye(4)
    X[:3, 0], X[:3, 1], X[:3, 2] = x, y, z
    X[:3, 3] = p_BF
    return X
