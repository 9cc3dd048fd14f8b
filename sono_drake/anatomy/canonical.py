"""The canonical patient frame C: pose features that do not depend on the scanner.

B is the label map's RAS+ world frame, whose origin is wherever the scanner (or the
reconstruction) put it: absolute poses in B do not transfer between patients.  C is
defined from the anatomy:

- axes: those of B (RAS+ after the loader's canonical reorientation: +x patient
  right, +y anterior, +z superior), so C differs from B by a translation only;
- origin: the centroid of the spine voxels within ``band_mm`` (cranio-caudally) of
  the targets' level, the mean height of the target organs' centroids.  Fallbacks,
  in order, recorded as ``source``: all spine voxels (no spine at that level), the
  body mask's voxels within the band, all body voxels (no spine at all), and the
  height of the volume's centre when no target is labelled.

X_CB maps B coordinates to C: p_C = X_CB p_B.  Translating a label map's affine moves
B's origin and the anatomy together, so everything expressed in C is unchanged.
"""

from __future__ import annotations

import numpy as np

from sono_drake.anatomy.label_volume import LabelVolume, mask_centroid_ijk

# Voxels per slab of band_mean_B (bounds its memory to a few tens of MB).
SLAB_VOXELS = 1 << 20


def canonical_frame(
    volume: LabelVolume, targets: tuple[str, ...], band_mm: float = 30.0
) -> tuple[np.ndarray, str]:
    """(X_CB (4, 4), source) of a volume (module docstring)."""
    centres = [c for name in targets if (c := volume.node_centroid_B(name)) is not None]
    all_ijk = None
    if centres:
        level = float(np.mean([c[2] for c in centres]))
    else:
        lower, upper = volume.bounds_B()
        level = float((lower[2] + upper[2]) / 2)

    def centroid_in_band(mask: np.ndarray) -> np.ndarray | None:
        nonlocal all_ijk
        ijk = np.argwhere(mask)
        if len(ijk) == 0:
            return None
        p = volume.voxel_to_B(ijk.astype(float))
        near = np.abs(p[:, 2] - level) <= band_mm * 1e-3
        all_ijk = p
        return p[near].mean(axis=0) if near.any() else None

    origin, source = None, ""
    if "spine" in volume.node_names:
        spine = volume.node_mask("spine")
        origin = centroid_in_band(spine)
        source = "spine at the targets' level"
        if origin is None and all_ijk is not None and len(all_ijk):
            origin, source = all_ijk.mean(axis=0), "spine (all levels)"
    if origin is None:
        # The body is most of the volume: its voxels are visited slab by slab,
        # never listed whole (72 bytes per voxel as points in B).
        origin = band_mean_B(volume, volume.body, level, band_mm * 1e-3)
        source = "body at the targets' level"
        if origin is None:
            if not volume.body.any():
                raise ValueError("no spine and no body voxels: no canonical frame")
            origin = volume.voxel_to_B(mask_centroid_ijk(volume.body)[None])[0]
            source = "body (all levels)"
    if not centres:
        source += ", no target labelled"
    X_CB = np.eye(4)
    X_CB[:3, 3] = -np.asarray(origin, float)
    return X_CB, source


def band_mean_B(
    volume: LabelVolume, mask: np.ndarray, level: float, band_m: float
) -> np.ndarray | None:
    """Mean point in B (3,) of the ``mask`` voxels whose B height (z) lies within
    ``band_m`` of ``level``, or None when there are none; the mask is read in slabs
    of whole first-axis layers (about ``SLAB_VOXELS`` voxels each)."""
    layer = int(np.prod(mask.shape[1:])) or 1
    step = max(1, SLAB_VOXELS // layer)
    total, count = np.zeros(3), 0
    for start in range(0, mask.shape[0], step):
        ijk = np.argwhere(mask[start : start + step])
        if len(ijk) == 0:
            continue
        ijk[:, 0] += start
        p = volume.voxel_to_B(ijk)
        near = np.abs(p[:, 2] - level) <= band_m
        total += p[near].sum(axis=0)
        count += int(np.count_nonzero(near))
    return total / count if count else None
