"""A torch Dataset over an SG-pose dataset split (see data.store / data.samples).

Each item is a dict of tensors (float32 graphs and poses, bool masks):
history_{presence, attributes, pair_features, relations} (H, ...), history_poses
(H, 4, 4), history_mask (H,), action (6,), current_pose (4, 4), goal_* (M, ...),
goal_mask (M,), future_* (K, ...), future_poses / future_delta (K, 4, 4),
future_mask (K,).  ``get_batch(indices)`` assembles many samples in one vectorised
call (much faster than collating items); a sampler of index batches with
``batch_size=None`` uses it directly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sono_drake.data.samples import assemble_samples
from sono_drake.data.store import DatasetSplit, read_manifest


class SGPoseDataset(torch.utils.data.Dataset):
    """Samples of one split ("train" or "test") of a dataset directory."""

    def __init__(
        self, root: str | Path, split: str = "train", future: int | None = None
    ):
        """``future``: future steps per sample (default the dataset's K)."""
        self.manifest = read_manifest(root)
        if split not in self.manifest["splits"]:
            raise ValueError(
                f"unknown split {split!r}; the dataset has "
                f"{', '.join(self.manifest['splits'])}"
            )
        self.split = DatasetSplit(Path(root), split)
        self.history = int(self.manifest["history"])
        self.future = int(self.manifest["future"] if future is None else future)

    def __len__(self) -> int:
        return len(self.split)

    def get_batch(self, indices) -> dict[str, torch.Tensor]:
        arrays = assemble_samples(
            self.split, np.asarray(indices), self.history, self.future
        )
        batch = {}
        for key, value in arrays.items():
            if value.dtype == np.float64:
                value = value.astype(np.float32)
            batch[key] = torch.from_numpy(np.ascontiguousarray(value))
        return batch

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return {k: v[0] for k, v in self.get_batch([i % len(self)]).items()}
