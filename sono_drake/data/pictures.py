"""Per-patient dataset pictures.

- ``<patient>_trajectories.png``: the anatomy seen from the front (first organ hit
  along -y) with every accepted trajectory's face-centre path over the skin, start
  poses (circles) and target views (stars, coloured by target organ);
- ``<patient>_strip.png``: the sector label images and present nodes at evenly
  spaced waypoints along one trajectory, start to target view.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TARGET_MARKER_COLOURS = ("#3fae49", "#e8b04a", "#4a90d9", "#d62839")


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    from sono_drake.atomic import atomic_write

    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80, format="png"))
    finally:
        plt.close(fig)


def write_patient_pictures(
    folder, patient_id, volume, surface, extractor, views, start_X, accepted
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sono_drake.anatomy.preview import colour_table
    from sono_drake.imaging.render import label_image_rgb

    folder = Path(folder)
    lower, upper = volume.bounds_B()
    lower_mm, upper_mm = lower * 1e3, upper * 1e3
    table = colour_table(volume.node_names)
    labels = volume.labels
    hit = labels.any(axis=1)
    depth = np.argmax(labels[:, ::-1, :] > 0, axis=1)
    front = np.take_along_axis(labels[:, ::-1, :], depth[:, None, :], axis=1)[:, 0, :]
    rgb = table[np.where(hit, front, 0)]
    rgb[~volume.body.any(axis=1)] = 1.0
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.imshow(
        np.transpose(rgb, (1, 0, 2)),
        origin="lower",
        alpha=0.55,
        extent=[lower_mm[0], upper_mm[0], lower_mm[2], upper_mm[2]],
    )
    for *_, trajectory in accepted:
        p = trajectory.X_BP[:, :3, 3] * 1e3
        ax.plot(p[:, 0], p[:, 2], color="#9b30d9", lw=0.6, alpha=0.5)
    if len(start_X):
        ax.scatter(
            start_X[:, 0, 3] * 1e3,
            start_X[:, 2, 3] * 1e3,
            s=40,
            facecolor="white",
            edgecolor="black",
            zorder=3,
            label="start poses",
        )
    for o, view in enumerate(views):
        if len(view.poses):
            ax.scatter(
                view.poses[:, 0, 3] * 1e3,
                view.poses[:, 2, 3] * 1e3,
                marker="*",
                s=260,
                color=TARGET_MARKER_COLOURS[o % 4],
                edgecolor="black",
                zorder=4,
                label=f"{view.organ} target views",
            )
    ax.set_xlabel("x (mm, patient right ->)")
    ax.set_ylabel("z (mm, superior ->)")
    ax.set_title(
        f"{patient_id}: {len(accepted)} trajectories over the skin (front view)"
    )
    ax.legend(loc="lower left", fontsize=9)
    ax.set_aspect("equal")
    _save(fig, folder / f"{patient_id}_trajectories.png")

    if not accepted:
        return
    *_, trajectory = accepted[0]
    steps = np.unique(np.linspace(0, len(trajectory.X_BP) - 1, 6).round().astype(int))
    graphs, images = extractor.extract_at_poses(
        volume, trajectory.X_BP[steps], return_images=True
    )
    x_min, x_max, z_min, z_max = (1e3 * b for b in extractor.probe.bounds_P)
    fig, axes = plt.subplots(1, len(steps), figsize=(3.0 * len(steps), 4.6))
    for ax, step, image, i in zip(
        np.atleast_1d(axes), steps, images, range(len(steps)), strict=True
    ):
        ax.imshow(
            label_image_rgb(image, extractor.schema.node_names, extractor.probe),
            extent=(x_min, x_max, z_max, z_min),
        )
        present = graphs.graph(i).present_nodes()
        ax.set_title(f"waypoint {step}", fontsize=10)
        ax.set_xlabel("\n".join(present) if present else "(no node)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        f"{patient_id}: SG views along trajectory 0 (target "
        f"{views[accepted[0][0]].organ})"
    )
    fig.tight_layout()
    _save(fig, folder / f"{patient_id}_strip.png")
