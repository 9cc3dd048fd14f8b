"""Pictures of sector images: label colours, graph overlay, a B-mode-like image.

The B-mode-like picture is for figures only, never a model input: per-tissue mean
echogenicity times fully developed speckle (Rayleigh amplitude, smoothed to a
resolution cell of about 2 x 1 pixels), depth attenuation, and an acoustic shadow
along every scan line beyond the first bone (spine) pixel, with a bright bone surface.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from sono_drake.atomic import atomic_write
from sono_drake.imaging.probe import ConvexProbe

# Colours (RGB 0..1) of the default nodes; other names cycle through tab10.
NODE_COLOURS: dict[str, tuple[float, float, float]] = {
    "liver": (0.70, 0.35, 0.25),
    "gallbladder": (0.30, 0.75, 0.30),
    "pancreas": (0.95, 0.75, 0.30),
    "kidney": (0.60, 0.30, 0.70),
    "vessel": (0.85, 0.15, 0.15),
    "spine": (0.92, 0.92, 0.85),
    "stomach": (0.30, 0.55, 0.90),
}
BACKGROUND_COLOUR = (0.22, 0.22, 0.22)  # in-sector tissue that is no node
OUTSIDE_COLOUR = (0.0, 0.0, 0.0)  # outside the sector
AIR_COLOUR = (0.09, 0.09, 0.11)  # in the sector but outside the body

# Mean echogenicity (0 = anechoic, 1 = bright) per node; other tissue 0.35.
ECHOGENICITY: dict[str, float] = {
    "liver": 0.50,
    "gallbladder": 0.04,
    "pancreas": 0.60,
    "kidney": 0.42,
    "vessel": 0.05,
    "spine": 1.00,
    "stomach": 0.30,
}
SOFT_TISSUE_ECHOGENICITY = 0.35
BONE_NODES = ("spine",)


def node_colour(name: str, index: int) -> tuple[float, float, float]:
    if name in NODE_COLOURS:
        return NODE_COLOURS[name]
    import matplotlib

    return tuple(matplotlib.colormaps["tab10"](index % 10)[:3])


def label_image_rgb(
    image: np.ndarray,
    node_names: tuple[str, ...],
    probe: ConvexProbe,
    body_mask: np.ndarray | None = None,
) -> np.ndarray:
    """(rows, cols, 3) float RGB of a label image (label n + 1 = node_names[n]);
    with ``body_mask`` (rows, cols) the unlabelled pixels outside the body are dark."""
    palette = np.array(
        [BACKGROUND_COLOUR] + [node_colour(n, k) for k, n in enumerate(node_names)]
    )
    rgb = palette[np.clip(image, 0, len(node_names))]
    if body_mask is not None:
        rgb[(image == 0) & ~body_mask] = AIR_COLOUR
    rgb[~probe.sector_mask] = OUTSIDE_COLOUR
    return rgb


def label_image_rgb8(
    image: np.ndarray, node_names: tuple[str, ...], probe: ConvexProbe
) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB of a label image: ``label_image_rgb`` scaled to
    0..255 (the same bytes as ``(255 * rgb).astype(np.uint8)``), looked up in an
    8-bit palette; for logs that store a frame many times a second."""
    palette = _palette_rgb8(tuple(node_names))
    index = np.where(
        probe.sector_mask, np.clip(image, 0, len(node_names)), len(palette) - 1
    )
    # One gather of whole palette rows (np.take: about 4x faster here than fancy
    # indexing of the float palette, scaling and the outside-mask assignment).
    return np.take(palette, index.ravel(), axis=0).reshape(*index.shape, 3)


@functools.cache
def _palette_rgb8(node_names: tuple[str, ...]) -> np.ndarray:
    """uint8 colours: background, each node, and last the outside of the sector."""
    colours = (
        [BACKGROUND_COLOUR]
        + [node_colour(n, k) for k, n in enumerate(node_names)]
        + [OUTSIDE_COLOUR]
    )
    palette = (255 * np.clip(np.array(colours), 0, 1)).astype(np.uint8)
    palette.setflags(write=False)
    return palette


def bmode_like(
    image: np.ndarray,
    node_names: tuple[str, ...],
    probe: ConvexProbe,
    body_mask: np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    """(rows, cols) float in [0, 1]: a B-mode-like picture of a label image.

    Args:
        image: (rows, cols) labels on the probe grid.
        body_mask: (rows, cols) bool, False where the beam is in air (black).
        seed: speckle seed (same seed -> same picture).
    """
    rng = np.random.default_rng(seed)
    table = np.array(
        [SOFT_TISSUE_ECHOGENICITY]
        + [ECHOGENICITY.get(n, SOFT_TISSUE_ECHOGENICITY) for n in node_names]
    )
    mean = table[np.clip(image, 0, len(node_names))]
    phi, range_m = probe.polar_coordinates()
    sector = probe.sector_mask
    # Acoustic shadow: beyond the first bone pixel of each scan line (angle bin).
    bone_labels = [node_names.index(n) + 1 for n in BONE_NODES if n in node_names]
    bone = np.isin(image, bone_labels) & sector
    if bone.any():
        bins = np.clip(
            (
                (phi + probe.half_angle_rad) / (2 * probe.half_angle_rad) * probe.cols
            ).astype(int),
            0,
            probe.cols - 1,
        )
        first_bone = np.full(probe.cols, np.inf)
        np.minimum.at(first_bone, bins[bone], range_m[bone])
        beyond = range_m > first_bone[bins] + 0.003  # 3 mm of bright bone surface
        mean = np.where(beyond, 0.03, mean)
    if body_mask is not None:
        mean = np.where(body_mask, mean, 0.0)
    # Speckle: Rayleigh amplitude, smoothed over a small resolution cell.
    speckle = rng.rayleigh(scale=np.sqrt(2 / np.pi), size=image.shape)
    speckle = 0.5 * speckle + 0.25 * (np.roll(speckle, 1, 0) + np.roll(speckle, 1, 1))
    attenuation = np.exp(-np.clip(range_m, 0, None) / (1.5 * probe.depth_m))
    picture = np.clip(mean * speckle * attenuation, 0.0, 1.0)
    return np.where(sector, picture, 0.0)


def render_view(
    path: str | Path,
    image: np.ndarray,
    graph,
    probe: ConvexProbe,
    bmode: np.ndarray | None = None,
    title: str = "",
    body_mask: np.ndarray | None = None,
) -> None:
    """Write a PNG: the sector label image with each present node's bbox, centroid
    and name, the relation list, and optionally a B-mode-like panel.

    Args:
        image: (rows, cols) schema labels; graph: its AnatomyGraph.
        bmode: optional (rows, cols) picture from :func:`bmode_like`.
        body_mask: optional (rows, cols) bool, shades the sector outside the body.
    Written atomically (sono_drake.atomic), so a failure leaves no PNG behind.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    schema = graph.schema
    x_min, x_max, z_min, z_max = (1e3 * b for b in probe.bounds_P)
    extent = (x_min, x_max, z_max, z_min)  # mm; depth grows downwards
    width, height = x_max - x_min, z_max - z_min
    panels = 3 if bmode is not None else 2
    fig, axes = plt.subplots(
        1, panels, figsize=(5.2 * panels, 5.0), gridspec_kw={"wspace": 0.25}
    )
    ax = axes[0]
    ax.imshow(
        label_image_rgb(image, schema.node_names, probe, body_mask),
        extent=extent,
        interpolation="nearest",
    )
    for n, name in enumerate(schema.node_names):
        if not graph.presence[n]:
            continue
        components, u, v, w, h, cu, cv, _ = graph.attributes[n]
        colour = node_colour(name, n)
        ax.add_patch(
            Rectangle(
                (x_min + u * width, z_min + v * height),
                w * width,
                h * height,
                fill=False,
                edgecolor=colour,
                linewidth=1.5,
            )
        )
        cx, cz = x_min + cu * width, z_min + cv * height
        ax.plot(cx, cz, "+", color="white", markersize=9, markeredgewidth=2)
        ax.plot(cx, cz, "+", color=colour, markersize=7, markeredgewidth=1.2)
        ax.annotate(
            f"{name} ({int(components)})",
            (x_min + u * width, z_min + v * height),
            xytext=(2, -3),
            textcoords="offset points",
            color="white",
            fontsize=8,
            va="bottom",
        )
    ax.set_xlabel("lateral x_P (mm)")
    ax.set_ylabel("depth z_P (mm)")
    ax.set_title(title or "sector labels, bbox + centroid", fontsize=9)
    if bmode is not None:
        axes[1].imshow(bmode, extent=extent, cmap="gray", vmin=0, vmax=1)
        axes[1].set_title("B-mode-like (illustration only)", fontsize=9)
        axes[1].set_xlabel("lateral x_P (mm)")
    text_ax = axes[-1]
    text_ax.axis("off")
    lines = ["present: " + (", ".join(graph.present_nodes()) or "(none)"), ""]
    triplets = graph.relation_triplets()
    lines.append(f"relations ({len(triplets)}):")
    lines += [f"  {s} {p} {o}" for s, p, o in triplets[:40]]
    if len(triplets) > 40:
        lines.append(f"  ... {len(triplets) - 40} more")
    text_ax.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=8)
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))
    finally:
        plt.close(fig)
