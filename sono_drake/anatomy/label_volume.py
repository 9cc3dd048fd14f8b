"""LabelVolume: a schema-node label array in the anatomy body frame B.

A LabelVolume holds
- ``labels``: a uint8 array (I, J, K) whose value is 0 for background and
  ``n + 1`` for the n-th schema node (``node_names[n]``);
- ``body``: a bool array of the same shape, True inside the body (skin);
- ``affine``: the 4x4 voxel-index -> B transform in metres (B is the label map's
  RAS+ world frame: +x patient right, +y anterior, +z superior).

Voxel (i, j, k) covers the cube centred at ``affine @ [i, j, k, 1]``; lookups use
the nearest voxel, and every point outside the array reads as background (0) /
outside the body (False).

The arrays are plain C-contiguous numpy arrays, so a LabelVolume pickles as three
buffers: a process pool hands it to each worker once (see ``initializer`` patterns in
``sono_drake.data.build``); queries never copy it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class LabelVolume:
    """Schema-node labels + body mask on a voxel grid placed in B (metres)."""

    # (I, J, K) uint8: 0 background, n + 1 = node_names[n].
    labels: np.ndarray
    # 4x4 voxel index -> B (metres), RAS+.
    affine: np.ndarray
    # Schema node names, in label order (label n + 1 is node_names[n]).
    node_names: tuple[str, ...]
    # (I, J, K) bool: inside the body.  Defaults to "any node" when not given.
    body: np.ndarray | None = None
    # Free-form provenance (source file, label map used, orientation on disk ...).
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        labels = np.ascontiguousarray(self.labels)
        if labels.ndim != 3:
            raise ValueError(f"labels must be 3-D, got shape {labels.shape}")
        if labels.dtype != np.uint8:
            if not np.issubdtype(labels.dtype, np.integer):
                raise ValueError(f"labels must be integers, got {labels.dtype}")
            if labels.size and (labels.min() < 0 or labels.max() > 255):
                raise ValueError("labels must lie in 0..255")
            labels = labels.astype(np.uint8)
        n_nodes = len(self.node_names)
        if labels.size and int(labels.max()) > n_nodes:
            raise ValueError(
                f"label value {int(labels.max())} exceeds the {n_nodes} schema nodes"
            )
        affine = np.asarray(self.affine, dtype=np.float64)
        if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
            raise ValueError("affine must be a finite 4x4 matrix")
        if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
            raise ValueError("affine is singular")
        body = labels > 0 if self.body is None else np.ascontiguousarray(self.body)
        if body.shape != labels.shape:
            raise ValueError(
                f"body mask shape {body.shape} differs from labels {labels.shape}"
            )
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "affine", affine)
        object.__setattr__(self, "body", body.astype(bool, copy=False))
        object.__setattr__(self, "node_names", tuple(self.node_names))
        inverse = np.linalg.inv(affine)
        object.__setattr__(self, "_B_to_voxel", inverse)
        # Axis-aligned affines (all canonical RAS volumes) get a cheaper lookup.
        object.__setattr__(
            self,
            "_axis_aligned",
            bool(np.allclose(affine[:3, :3], np.diag(np.diag(affine[:3, :3])))),
        )

    # ---- geometry -------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.labels.shape)

    @property
    def spacing(self) -> np.ndarray:
        """Voxel edge lengths (metres) along the array axes."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel in m^3."""
        return float(abs(np.linalg.det(self.affine[:3, :3])))

    @property
    def X_voxel_B(self) -> np.ndarray:
        """The 4x4 inverse affine: points in B (metres) -> fractional voxel indices."""
        return self._B_to_voxel

    def voxel_to_B(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel indices (n, 3), possibly fractional -> points in B (n, 3), metres."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def B_to_voxel(self, p_B: np.ndarray) -> np.ndarray:
        """Points in B (..., 3), metres -> fractional voxel indices (..., 3)."""
        p_B = np.asarray(p_B, dtype=np.float64)
        inverse = self._B_to_voxel
        return p_B @ inverse[:3, :3].T + inverse[:3, 3]

    def bounds_B(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box in B (metres) enclosing every voxel's cube."""
        shape = np.array(self.shape)
        corners = np.array(
            [[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float
        )
        corners = corners * shape - 0.5
        points = self.voxel_to_B(corners)
        return points.min(axis=0), points.max(axis=0)

    # ---- lookups --------------------------------------------------------------
    def _nearest_flat_index(self, p_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p_B = np.asarray(p_B, dtype=np.float64).reshape(-1, 3)
        # Nearest voxel, ties rounding up (floor(x + 0.5)), as the slicing kernel.
        ijk = np.floor(self.B_to_voxel(p_B) + 0.5).astype(np.int64)
        shape = np.array(self.shape)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
        ijk = np.where(inside[:, None], ijk, 0)
        flat = (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]
        return flat, inside

    def lookup(self, p_B: np.ndarray) -> np.ndarray:
        """Node labels (uint8, 0 = background) at points p_B (..., 3) in metres."""
        p_B = np.asarray(p_B, dtype=np.float64)
        flat, inside = self._nearest_flat_index(p_B)
        values = self.labels.reshape(-1)[flat]
        values[~inside] = 0
        return values.reshape(p_B.shape[:-1])

    def inside_body(self, p_B: np.ndarray) -> np.ndarray:
        """True where points p_B (..., 3) fall in a body voxel."""
        p_B = np.asarray(p_B, dtype=np.float64)
        flat, inside = self._nearest_flat_index(p_B)
        values = self.body.reshape(-1)[flat] & inside
        return values.reshape(p_B.shape[:-1])

    # ---- per-node summaries ---------------------------------------------------
    def node_label(self, name: str) -> int:
        """The label value of schema node ``name``."""
        try:
            return self.node_names.index(name) + 1
        except ValueError:
            raise KeyError(
                f"unknown node {name!r}; nodes are {', '.join(self.node_names)}"
            ) from None

    def node_mask(self, name: str) -> np.ndarray:
        return self.labels == self.node_label(name)

    def node_voxel_counts(self) -> dict[str, int]:
        counts = np.bincount(
            self.labels.reshape(-1), minlength=len(self.node_names) + 1
        )
        return {name: int(counts[n + 1]) for n, name in enumerate(self.node_names)}

    def node_centroid_B(self, name: str) -> np.ndarray | None:
        """Centroid in B (metres) of a node's voxels, None when absent."""
        ijk = np.argwhere(self.node_mask(name))
        if len(ijk) == 0:
            return None
        return self.voxel_to_B(ijk.mean(axis=0)[None])[0]

    def node_bbox_B(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(min, max) corners in B (metres) of a node's voxel centres."""
        ijk = np.argwhere(self.node_mask(name))
        if len(ijk) == 0:
            return None
        points = self.voxel_to_B(
            np.array(
                [
                    [a, b, c]
                    for a in (ijk[:, 0].min(), ijk[:, 0].max())
                    for b in (ijk[:, 1].min(), ijk[:, 1].max())
                    for c in (ijk[:, 2].min(), ijk[:, 2].max())
                ],
                dtype=float,
            )
        )
        return points.min(axis=0), points.max(axis=0)


def mask_centroid_ijk(mask: np.ndarray) -> np.ndarray:
    """Mean voxel index (3,) of a 3-D mask's True voxels, from its per-axis counts
    (exact integer sums: the same value as np.argwhere(mask).mean(0), without a
    24-byte row per voxel).

    Raises:
        ValueError: the mask is empty.
    """
    total = int(np.count_nonzero(mask))
    if total == 0:
        raise ValueError("the mask is empty (the volume has no body voxels)")
    sums = []
    for axis in range(3):
        others = tuple(a for a in range(3) if a != axis)
        counts = np.count_nonzero(mask, axis=others).astype(np.int64)
        sums.append(int(np.dot(np.arange(mask.shape[axis], dtype=np.int64), counts)))
    return np.array(sums, dtype=np.float64) / total
