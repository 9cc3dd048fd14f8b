"""Anatomy preview: axial, sagittal and coronal slices through the target organs plus
the skin surface, with a colour legend, so a person can judge plausibility at a
glance.  Works on any LabelVolume (synthetic or real)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.atomic import atomic_write

# One colour per schema node (fixed, so pictures compare across patients).
NODE_COLOURS = {
    "liver": "#8c3b2e",
    "gallbladder": "#3fae49",
    "pancreas": "#e8b04a",
    "kidney": "#b05fc4",
    "vessel": "#d62839",
    "spine": "#f2f2e6",
    "stomach": "#4a90d9",
}
BODY_COLOUR = "#3a3a3a"
# The positive direction of B's axes (RAS+).
SIDES = ("patient right", "anterior", "superior")
OUTSIDE_COLOUR = "#000000"


def _rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)]) / 255.0


def colour_table(node_names) -> np.ndarray:
    """(N + 2, 3) RGB: index 0 background-in-body, n + 1 node n, last = outside."""
    table = [_rgb(BODY_COLOUR)]
    for name in node_names:
        table.append(_rgb(NODE_COLOURS.get(name, "#999999")))
    table.append(_rgb(OUTSIDE_COLOUR))
    return np.array(table)


def _slice_rgb(volume: LabelVolume, axis: int, index: int) -> np.ndarray:
    table = colour_table(volume.node_names)
    labels = np.take(volume.labels, index, axis=axis)
    body = np.take(volume.body, index, axis=axis)
    codes = np.where(body, labels, len(table) - 1)
    return table[codes]


def panel_frame(volume: LabelVolume) -> tuple[bool, np.ndarray, np.ndarray, list]:
    """(aligned, lower mm, upper mm, axis names) of the preview's panels.

    Slices are cut along the voxel axes.  After the reorientation to RAS+ they are
    B's axes unless the scan is oblique (a tilted gantry, a rotated affine): then
    the panels are drawn in mm along the voxel axes from the first voxel, and say
    so, instead of over B's bounding box."""
    spacing_mm = volume.spacing * 1e3
    direction = volume.affine[:3, :3] / volume.spacing
    if np.allclose(direction, np.eye(3), atol=1e-3):
        lower, upper = volume.bounds_B()
        names = [f"{c} (mm, {d} ->)" for c, d in zip("xyz", SIDES, strict=True)]
        return True, lower * 1e3, upper * 1e3, names
    names = [
        f"{v} (mm, voxel axis ~{c}, {d.split()[-1]} ->)"
        for v, c, d in zip("ijk", "xyz", SIDES, strict=True)
    ]
    return False, np.zeros(3), np.array(volume.shape) * spacing_mm, names


def write_preview(
    volume: LabelVolume, out_png: str | Path, targets=("gallbladder", "pancreas")
) -> None:
    """Write a PNG: one row of slices per target, then the skin surface, a frontal
    projection of the organs and the legend.  Written atomically (sono_drake.atomic).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    spacing_mm = volume.spacing * 1e3
    aligned, lower_mm, upper_mm, names = panel_frame(volume)
    centres = {}
    for name in targets:
        c = volume.node_centroid_B(name) if name in volume.node_names else None
        if c is None:
            c = volume.voxel_to_B((np.array(volume.shape)[None] - 1) / 2.0)[0]
        centres[name] = np.rint(volume.B_to_voxel(c[None])[0]).astype(int)

    fig, axes = plt.subplots(
        len(targets) + 1, 3, figsize=(13, 4.2 * (len(targets) + 1))
    )
    views = [
        (2, "axial", (0, 1), names[0], names[1]),
        (0, "sagittal", (1, 2), names[1], names[2]),
        (1, "coronal", (0, 2), names[0], names[2]),
    ]
    for row, name in enumerate(targets):
        ijk = np.clip(centres[name], 0, np.array(volume.shape) - 1)
        for col, (axis, title, (a, b), xlabel, ylabel) in enumerate(views):
            rgb = _slice_rgb(volume, axis, int(ijk[axis]))
            extent = [lower_mm[a], upper_mm[a], lower_mm[b], upper_mm[b]]
            ax = axes[row, col]
            ax.imshow(
                np.transpose(rgb, (1, 0, 2)),
                origin="lower",
                extent=extent,
                interpolation="nearest",
            )
            if aligned:
                position = volume.voxel_to_B(ijk[None].astype(float))[0][axis] * 1e3
                where = f"{'xyz'[axis]} = {position:.0f} mm"
            else:
                where = f"{'ijk'[axis]} = {ijk[axis] * spacing_mm[axis]:.0f} mm"
            ax.set_title(f"{title} through {name} ({where})")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.set_aspect("equal")
    # Skin surface: anterior height map (y of the first body voxel from the front).
    body = volume.body
    any_body = body.any(axis=1)
    first_from_front = body.shape[1] - 1 - np.argmax(body[:, ::-1, :], axis=1)
    y_mm = (volume.affine[1, 3] * 1e3 if aligned else 0.0) + (
        first_from_front * spacing_mm[1]
    )
    y_mm = np.where(any_body, y_mm, np.nan)
    ax = axes[-1, 0]
    image = ax.imshow(
        y_mm.T,
        origin="lower",
        cmap="copper",
        extent=[lower_mm[0], upper_mm[0], lower_mm[2], upper_mm[2]],
    )
    fig.colorbar(image, ax=ax, label=f"anterior skin {'y' if aligned else 'j'} (mm)")
    ax.set_title("skin surface seen from the front (height map)")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[2])
    # Maximum-intensity style projection of the organs, coronal.
    ax = axes[-1, 1]
    table = colour_table(volume.node_names)
    labels = volume.labels
    depth_first = np.argmax(labels[:, ::-1, :] > 0, axis=1)
    hit = labels.any(axis=1)
    front = np.take_along_axis(labels[:, ::-1, :], depth_first[:, None, :], axis=1)[
        :, 0, :
    ]
    rgb = table[np.where(hit, front, len(table) - 1)]
    rgb[~any_body & ~hit] = 0
    ax.imshow(
        np.transpose(rgb, (1, 0, 2)),
        origin="lower",
        extent=[lower_mm[0], upper_mm[0], lower_mm[2], upper_mm[2]],
    )
    ax.set_title("organs seen from the front (first organ hit)")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[2])
    axes[-1, 2].axis("off")
    handles = [
        Patch(color=NODE_COLOURS.get(n, "#999999"), label=n) for n in volume.node_names
    ]
    handles.append(Patch(color=BODY_COLOUR, label="other tissue (in body)"))
    axes[-1, 2].legend(handles=handles, loc="center", fontsize=12, title="schema nodes")
    source = volume.meta.get("source", "")
    fig.suptitle(
        f"{source}  shape {volume.shape}  spacing {np.round(spacing_mm, 2).tolist()} mm"
        + ("" if aligned else "  (oblique scan: panels along its voxel axes)")
    )
    fig.tight_layout()
    try:
        atomic_write(out_png, lambda tmp: fig.savefig(tmp, dpi=80))
    finally:
        plt.close(fig)
