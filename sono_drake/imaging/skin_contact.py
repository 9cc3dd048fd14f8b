"""Where a probe pose sits relative to the skin: distance to the body and beam angle.

`sono-drake view` uses this to refuse poses far outside the body and to warn about a
probe that does not touch the skin or faces away from it.

Definitions (frame B, metres; p is the face centre, the origin of P):
- signed distance s(p): outside the body (the nearest voxel of p is not a body
  voxel) s is the distance from p to the nearest body-voxel centre, s > 0; inside,
  s = -(distance from p to the nearest centre of a voxel outside the body).  Voxels
  beyond the array count as outside the body, as in ``LabelVolume.inside_body``.
  s is exact up to ``search_radius_m``; beyond it s is reported as +inf / -inf.
- inward skin normal n_in: within a ball of radius |s| + ``normal_radius_m`` (at
  most the search radius) around p, the unit vector from the centroid of the voxel
  centres outside the body to the centroid of the body-voxel centres.  On a flat
  skin this is exactly the inward normal, wherever p lies; it is undefined (None)
  when |s| is beyond the search radius (or the ball holds one kind of voxel only).
- beam angle: the angle between the beam +z_P and n_in; above 90 deg the probe
  faces away from the skin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sono_drake.anatomy.label_volume import LabelVolume


@dataclass(frozen=True)
class SkinContact:
    """Face centre vs. skin of one probe pose (see module docstring)."""

    # Signed distance of the face centre to the skin (metres): > 0 outside the body,
    # < 0 inside; +-inf when farther than the search radius.
    signed_distance_m: float
    # Unit inward skin normal in B near the face centre, None when |s| is infinite.
    inward_normal_B: np.ndarray | None
    # Angle between the beam (+z_P) and the inward normal (degrees), None likewise.
    beam_angle_deg: float | None


def _distance_to_box(p: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lower - p, p - upper))))


def skin_contact(
    volume: LabelVolume,
    X_BP: np.ndarray,
    search_radius_m: float = 0.05,
    normal_radius_m: float = 0.01,
) -> SkinContact:
    """Signed skin distance, inward normal and beam angle of pose X_BP (4 x 4, m).

    Only a box of voxels around the face centre that covers the search ball is
    read, so the cost does not grow with the volume.
    """
    X_BP = np.asarray(X_BP, dtype=np.float64)
    p = X_BP[:3, 3]
    lower, upper = volume.bounds_B()
    if _distance_to_box(p, lower, upper) > search_radius_m:
        return SkinContact(np.inf, None, None)  # no voxel, let alone skin, is near
    inside = bool(volume.inside_body(p))
    # Half-widths (voxels) of the box that holds the ball |q - p| <= radius: row i
    # of the inverse affine maps a displacement in B to voxel axis i.
    rows = volume.X_voxel_B[:3, :3]
    half = search_radius_m * np.linalg.norm(rows, axis=1) + 1.0
    centre = volume.B_to_voxel(p)
    lo = np.floor(centre - half).astype(np.int64)
    hi = np.floor(centre + half).astype(np.int64) + 1
    shape = np.array(volume.shape)
    body = np.zeros(tuple(hi - lo), dtype=bool)
    a, b = np.maximum(lo, 0), np.minimum(hi, shape)
    if np.all(b > a):
        body[tuple(slice(a[k] - lo[k], b[k] - lo[k]) for k in range(3))] = volume.body[
            tuple(slice(a[k], b[k]) for k in range(3))
        ]
    # Squared distance from p of every voxel centre in the box, by broadcasting
    # the three index axes (memory: a few arrays of the box's size).
    axes = [np.arange(lo[k], hi[k], dtype=np.float64) for k in range(3)]
    grid = [axes[0][:, None, None], axes[1][None, :, None], axes[2][None, None, :]]
    A, c = volume.affine[:3, :3], volume.affine[:3, 3] - p
    distance2 = np.zeros(body.shape)
    for row in range(3):
        component = A[row, 0] * grid[0] + A[row, 1] * grid[1] + A[row, 2] * grid[2]
        distance2 += (component + c[row]) ** 2
    others = distance2[~body] if inside else distance2[body]
    nearest = float(np.sqrt(others.min())) if others.size else np.inf
    if nearest > search_radius_m:
        return SkinContact(-np.inf if inside else np.inf, None, None)
    signed = -nearest if inside else nearest
    radius = min(nearest + normal_radius_m, search_radius_m)
    ball = distance2 <= (radius * (1 + 1e-9)) ** 2  # round-off: keep the ball symmetric
    centroids = []
    for part in (ball & body, ball & ~body):
        count = part.sum()
        if count == 0:
            return SkinContact(signed, None, None)
        mean_ijk = [
            float((part.sum(axis=tuple(j for j in range(3) if j != k)) * axes[k]).sum())
            / count
            for k in range(3)
        ]
        centroids.append(A @ np.array(mean_ijk) + c)
    normal = centroids[0] - centroids[1]
    length = float(np.linalg.norm(normal))
    if length == 0.0:
        return SkinContact(signed, None, None)
    normal /= length
    cos_angle = float(np.clip(X_BP[:3, 2] @ normal, -1.0, 1.0))
    return SkinContact(signed, normal, float(np.degrees(np.arccos(cos_angle))))
