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
  centres outside the body to the centroid of the body-voxel centres (voxels of the
  array and of one layer around it).  On a flat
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

    Only the voxels of a box around the face centre that covers the search ball
    are read, one slab at a time, so neither time nor memory grows with the volume.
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
    shape = np.array(volume.shape)
    # Voxels beyond the array are outside the body; one layer of them is enough
    # (the nearest outside voxel of an inside point is never farther out).
    lo = np.maximum(np.floor(centre - half).astype(np.int64), -1)
    hi = np.minimum(np.floor(centre + half).astype(np.int64) + 1, shape + 1)
    box = _Box(volume, p, lo, hi)
    nearest_squared = np.inf
    for body, distance2 in box.slabs():
        others = distance2[~body] if inside else distance2[body]
        if others.size:
            nearest_squared = min(nearest_squared, float(others.min()))
    nearest = float(np.sqrt(nearest_squared))
    if nearest > search_radius_m:
        return SkinContact(-np.inf if inside else np.inf, None, None)
    signed = -nearest if inside else nearest
    radius = min(nearest + normal_radius_m, search_radius_m)
    # Round-off must not make the ball lopsided: lattice points at exactly the
    # radius (common on symmetric grids) are all in.
    limit = (radius * (1 + 1e-9)) ** 2
    counts = np.zeros(2)
    sums = np.zeros((2, 3))  # sums of voxel indices, (in body, outside)
    for i, (body, distance2) in enumerate(box.slabs()):
        ball = distance2 <= limit
        for part, mask in enumerate((ball & body, ball & ~body)):
            count = int(mask.sum())
            if count:
                counts[part] += count
                sums[part, 0] += count * (lo[0] + i)
                sums[part, 1] += float(mask.sum(axis=1) @ box.axes[1])
                sums[part, 2] += float(mask.sum(axis=0) @ box.axes[2])
    if counts.min() == 0:
        return SkinContact(signed, None, None)
    A = volume.affine[:3, :3]
    normal = A @ (sums[0] / counts[0] - sums[1] / counts[1])
    length = float(np.linalg.norm(normal))
    if length == 0.0:
        return SkinContact(signed, None, None)
    normal /= length
    cos_angle = float(np.clip(X_BP[:3, 2] @ normal, -1.0, 1.0))
    return SkinContact(signed, normal, float(np.degrees(np.arccos(cos_angle))))


class _Box:
    """Voxels lo..hi - 1 (per axis, may reach one layer beyond the array), visited
    one slab of the first axis at a time so memory stays at two slabs."""

    def __init__(self, volume: LabelVolume, p: np.ndarray, lo, hi) -> None:
        self.volume, self.lo, self.hi = volume, lo, hi
        self.axes = [np.arange(lo[k], hi[k], dtype=np.float64) for k in range(3)]
        self._A = volume.affine[:3, :3]
        self._c = volume.affine[:3, 3] - p

    def slabs(self):
        """Yield (body (n1, n2) bool, squared distance to p (n1, n2)) per slab."""
        lo, hi, shape = self.lo, self.hi, self.volume.shape
        a = [max(int(lo[k]), 0) for k in range(3)]
        b = [min(int(hi[k]), shape[k]) for k in range(3)]
        j = self.axes[1][:, None]
        k = self.axes[2][None, :]
        A, c = self._A, self._c
        for i in range(int(lo[0]), int(hi[0])):
            body = np.zeros((hi[1] - lo[1], hi[2] - lo[2]), dtype=bool)
            if 0 <= i < shape[0] and b[1] > a[1] and b[2] > a[2]:
                body[a[1] - lo[1] : b[1] - lo[1], a[2] - lo[2] : b[2] - lo[2]] = (
                    self.volume.body[i, a[1] : b[1], a[2] : b[2]]
                )
            distance2 = np.zeros(body.shape)
            for row in range(3):
                distance2 += (
                    A[row, 0] * i + A[row, 1] * j + A[row, 2] * k + c[row]
                ) ** 2
            yield body, distance2
