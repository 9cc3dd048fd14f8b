"""Normalisation statistics, from the training split only.

normalization.json holds per-component mean and std (std floored at 1e-6) of
- ``action``: the 6-D action encoding [translation (mm), rotation vector (rad)] of
  every training sample;
- ``future_translation_mm``: the relative translations of Delta X_{t->t+k}
  (k = 1..K, valid futures only), mm;
- ``position_mm``: the waypoint positions p_CP in each patient's canonical frame
  C (``anatomy.canonical``; never B, whose origin is arbitrary), mm.
The world model normalises its inputs with these; execution stays in physical units.
"""

from __future__ import annotations

import numpy as np

from sono_drake.data.samples import assemble_samples

STD_FLOOR = 1e-6


def _stats(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=np.float64)
    return {
        "mean": values.mean(axis=0).tolist(),
        "std": np.maximum(values.std(axis=0), STD_FLOOR).tolist(),
        "count": int(len(values)),
    }


def compute_normalization(
    split, future: int, history: int = 1, chunk: int = 8192
) -> dict:
    """Statistics of a (training) DatasetSplit; see module docstring."""
    actions, translations = [], []
    for start in range(0, len(split), chunk):
        index = np.arange(start, min(start + chunk, len(split)))
        batch = assemble_samples(split, index, history, future, graphs=False)
        actions.append(batch["action"])
        mask = batch["future_mask"]
        translations.append(batch["future_delta"][..., :3, 3][mask] * 1e3)
    return {
        "split": split.split,
        "action": _stats(np.concatenate(actions)),
        "future_translation_mm": _stats(np.concatenate(translations)),
        "position_mm": _stats(np.asarray(split.poses[:, :3, 3]) * 1e3),
    }
