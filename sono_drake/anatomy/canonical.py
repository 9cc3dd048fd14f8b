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

from sono_drake.anatomy.label_volume import LabelVolume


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
        all_ijk = None
        origin = centroid_in_band(volume.body)
        source = "body at the targets' level"
        if origin is None:
            body = np.argwhere(volume.body)
            if len(body) == 0:
                raise ValueError("no spine and no body voxels: no canonical frame")
            origin = volume.voxel_to_B(body.astype(float)).mean(axis=0)
            source = "body (all levels)"
    if not centres:
        source += ", no target labelled"
    X_CB = np.eye(4)
    X_CB[:3, 3] = -np.asarray(origin, float)
    return X_CB, source
