"""Slicing: a LabelVolume seen by a ConvexProbe at pose(s) X_BP -> sector label images.

Each pixel centre of the probe grid (``ConvexProbe.grid_points_P``, in the x-z plane
of P) is carried to B by X_BP and looked up in the label volume with the nearest
voxel, exactly as ``LabelVolume.lookup`` (ties between two voxels round up).
Pixels outside the sector, and points outside the volume array, read 0
(background); a pose partly or wholly outside the volume therefore gives a partial
or empty image, never an exception.

Speed (why a numba kernel): the voxel coordinate of a pixel is an affine function of
its (row, col), so per pose we fold inv(affine) @ X_BP into a 3x4 matrix once and the
kernel walks each row's in-sector columns with base + col * step.  The columns whose
voxel is inside the array form one interval per row (solved in closed form), so the
inner loop has no bounds tests: one multiply-add and truncation per axis and a
one-byte gather per pixel (~3 ns), no temporary arrays (a numpy version allocates
~10 float64 arrays of the grid size per pose and runs ~20x slower).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.imaging.poses import as_pose_batch
from sono_drake.imaging.probe import ConvexProbe

# Voxel coordinates closer than this (in voxels) to the array's edge are always
# bounds-checked; farther inside, the fast loop skips the checks.  It dwarfs the
# rounding error of base + col * step (~1e-13 voxels).
_EDGE_MARGIN = 1e-6


@njit(cache=True, nogil=True, inline="always")
def _columns_inside(base, step, size, lo, hi):
    """Columns c in [lo, hi) with margin <= base + c * step <= size - margin."""
    if step == 0.0:
        if base >= _EDGE_MARGIN and base <= size - _EDGE_MARGIN:
            return lo, hi
        return lo, lo
    a = (_EDGE_MARGIN - base) / step
    b = (size - _EDGE_MARGIN - base) / step
    if step < 0.0:
        a, b = b, a
    # Clip in float first so huge quotients never overflow the int conversion.
    first = int(np.ceil(min(max(a, lo), hi)))
    last = int(np.floor(min(max(b, lo - 1), hi - 1)))
    if last < first:
        return first, first
    return first, last + 1


@njit(cache=True, nogil=True)
def gather_sector_image(labels, table, voxel_from_P, spans, grid, out):
    """Fill ``out`` (rows, cols) uint8 with table[label] at the sector pixels.

    Nearest voxel: index = floor(coordinate + 0.5) (ties round up); coordinates
    outside [-0.5, size - 0.5) on any axis read 0.

    Args:
        labels: (I, J, K) uint8 C-contiguous label array.
        table: (256,) uint8 label remap (identity for raw labels).
        voxel_from_P: (3, 4) float64, P (metres) -> fractional voxel index.
        spans: (rows, 2, 2) int32 in-sector [start, stop) column intervals per row.
        grid: (4,) float64 = x of column 0's centre, column pitch, z of row 0's
            centre, row pitch (metres, in P).
        out: (rows, cols) uint8, overwritten (0 outside the sector / volume).
    """
    size_i, size_j, size_k = labels.shape
    flat = labels.reshape(-1)
    rows = out.shape[0]
    x0, dx, z0, dz = grid[0], grid[1], grid[2], grid[3]
    # Voxel-space step per column and per row; the voxel coordinate of pixel (0, 0)
    # shifted by +0.5 so that truncation of a non-negative value rounds to nearest.
    col_i = voxel_from_P[0, 0] * dx
    col_j = voxel_from_P[1, 0] * dx
    col_k = voxel_from_P[2, 0] * dx
    row_i = voxel_from_P[0, 2] * dz
    row_j = voxel_from_P[1, 2] * dz
    row_k = voxel_from_P[2, 2] * dz
    origin_i = voxel_from_P[0, 3] + voxel_from_P[0, 0] * x0 + voxel_from_P[0, 2] * z0
    origin_j = voxel_from_P[1, 3] + voxel_from_P[1, 0] * x0 + voxel_from_P[1, 2] * z0
    origin_k = voxel_from_P[2, 3] + voxel_from_P[2, 0] * x0 + voxel_from_P[2, 2] * z0
    origin_i += 0.5
    origin_j += 0.5
    origin_k += 0.5
    out[:, :] = 0
    for row in range(rows):
        base_i = origin_i + row * row_i
        base_j = origin_j + row * row_j
        base_k = origin_k + row * row_k
        for span in range(2):
            lo = spans[row, span, 0]
            hi = spans[row, span, 1]
            if hi <= lo:
                continue
            # The columns whose voxel lies safely inside the array on all three axes
            # form one interval (each axis is affine in the column).
            first, last = _columns_inside(base_i, col_i, size_i, lo, hi)
            first, last = _columns_inside(base_j, col_j, size_j, first, last)
            first, last = _columns_inside(base_k, col_k, size_k, first, last)
            for col in range(first, last):
                index = (
                    int(base_i + col * col_i) * size_j + int(base_j + col * col_j)
                ) * size_k + int(base_k + col * col_k)
                out[row, col] = table[flat[index]]
            # The rest of the span: exact bounds test on every pixel (tested on the
            # float, so far-away poses never overflow the integer conversion).
            for part in range(2):
                start = lo if part == 0 else max(last, first)
                stop = first if part == 0 else hi
                for col in range(start, stop):
                    fi = base_i + col * col_i
                    fj = base_j + col * col_j
                    fk = base_k + col * col_k
                    if (
                        fi >= 0.0
                        and fi < size_i
                        and fj >= 0.0
                        and fj < size_j
                        and fk >= 0.0
                        and fk < size_k
                    ):
                        index = (int(fi) * size_j + int(fj)) * size_k + int(fk)
                        out[row, col] = table[flat[index]]


@njit(cache=True, nogil=True)
def gather_sector_images(labels, table, voxel_from_P, spans, grid, out):
    """Batched :func:`gather_sector_image`: voxel_from_P (n, 3, 4), out (n, rows,
    cols)."""
    for n in range(voxel_from_P.shape[0]):
        gather_sector_image(labels, table, voxel_from_P[n], spans, grid, out[n])


def probe_grid_parameters(probe: ConvexProbe) -> np.ndarray:
    """(4,) float64 (x0, dx, z0, dz): pixel (0, 0) centre and pitches in P, metres."""
    x_min, _, z_min, _ = probe.bounds_P
    dz, dx = probe.pixel_size_m
    return np.array([x_min + 0.5 * dx, dx, z_min + 0.5 * dz, dz])


def voxel_from_probe(volume: LabelVolume, X_BP: np.ndarray) -> np.ndarray:
    """(n, 3, 4) float64: P -> fractional voxel index, for validated poses (n, 4, 4)."""
    return np.ascontiguousarray((volume.X_voxel_B @ X_BP)[:, :3, :])


IDENTITY_TABLE = np.arange(256, dtype=np.uint8)
IDENTITY_TABLE.setflags(write=False)


def slice_volume(
    volume: LabelVolume, X_BP: np.ndarray, probe: ConvexProbe | None = None
) -> np.ndarray:
    """Sector label images of ``volume`` at probe pose(s) X_BP.

    Args:
        volume: the label volume (labels in its own node order, 0 = background).
        X_BP: probe pose(s) in B, (4, 4) or (n, 4, 4), metres.
        probe: probe geometry and grid; default ``ConvexProbe()``.
    Returns:
        uint8 (n, rows, cols) label images (always 3-D; n = 1 for a single pose),
        0 outside the sector and outside the volume.
    Raises:
        ValueError: a pose is non-finite or not a rigid transform.
    """
    probe = ConvexProbe() if probe is None else probe
    X_BP = as_pose_batch(X_BP)
    out = np.empty((len(X_BP), probe.rows, probe.cols), dtype=np.uint8)
    if len(X_BP):
        gather_sector_images(
            volume.labels,
            IDENTITY_TABLE,
            voxel_from_probe(volume, X_BP),
            probe.row_spans,
            probe_grid_parameters(probe),
            out,
        )
    return out


def slice_body_mask(
    volume: LabelVolume, X_BP: np.ndarray, probe: ConvexProbe | None = None
) -> np.ndarray:
    """Bool (n, rows, cols): sector pixels inside the body (for pictures / contact)."""
    probe = ConvexProbe() if probe is None else probe
    X_BP = as_pose_batch(X_BP)
    out = np.empty((len(X_BP), probe.rows, probe.cols), dtype=np.uint8)
    if len(X_BP):
        gather_sector_images(
            volume.body.view(np.uint8),
            IDENTITY_TABLE,
            voxel_from_probe(volume, X_BP),
            probe.row_spans,
            probe_grid_parameters(probe),
            out,
        )
    return out.astype(bool)
