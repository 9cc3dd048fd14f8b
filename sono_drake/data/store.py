"""On-disk format of an SG-pose dataset.

A dataset directory holds::

    manifest.json        format, schema, probe, extraction and dataset settings,
                         tau, and per split its patients and array files
    normalization.json   statistics of the training split (data.normalization)
    summary.json         counts, QC rejections, timing (written last)
    parts/<patient>.npz  per-patient stage-1 results (kept for resuming)
    pictures/            per-patient PNGs
    <split>/             one folder per split ("train", "test"), plain .npy arrays
                         (np.load(..., mmap_mode="r") maps them without reading):

        waypoints (W):   presence (W, N) uint8, attributes (W, N, 8) float32,
                         pair_features (W, P, 4) float32, relations (W, R) uint8,
                         poses (W, 4, 4) float64 X_BP (metres), q (W, 5) float32
                         skin parameters (trajectories.skin_poses)
        trajectories (T, 7) int64: first waypoint, length, patient (index into the
                         split's patient list), target organ index, view index,
                         start index, goal-set index
        goal sets (G = patients x targets): goal_presence (G, M, N) uint8,
                         goal_attributes (G, M, N, 8), goal_pair_features
                         (G, M, P, 4), goal_relations (G, M, R) uint8, goal_mask
                         (G, M) bool (False where a target had fewer than M views),
                         goal_poses (G, M, 4, 4)
        samples (S, 2) int64: (trajectory, t) for t = 0 .. length - 2 (one sample
                         per waypoint that has a next one)

Samples are index pairs, not copies: the torch Dataset assembles history, action,
goal set and futures from the waypoint arrays when asked, so the format stays small
(W waypoints, not S x (H + K) copies) and loads instantly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS

FORMAT = "sono_drake.sg_pose_dataset/1"

# Stored dtype per graph key (presence / relations are 0/1).
GRAPH_DTYPES = {
    "presence": np.uint8,
    "attributes": np.float32,
    "pair_features": np.float32,
    "relations": np.uint8,
}
TRAJECTORY_COLUMNS = ("offset", "length", "patient", "organ", "view", "start", "goal")


def _save(path: Path, array: np.ndarray) -> dict:
    tmp = path.with_name(path.name + ".part.npy")
    np.save(tmp, array)
    tmp.replace(path)
    return {"shape": list(array.shape), "dtype": str(array.dtype)}


def write_dataset(out_dir, parts: dict, splits: dict, config, tau) -> dict:
    """Merge per-patient parts into split folders; writes normalization + manifest.

    Returns totals {"trajectories", "waypoints", "samples": {split: n}}.
    """
    from sono_drake.data.normalization import compute_normalization
    from sono_drake.graph.extract import ExtractionConfig
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.imaging.probe import ConvexProbe

    out_dir = Path(out_dir)
    n_organs = len(config.targets)
    manifest_splits = {}
    totals = {"trajectories": 0, "waypoints": 0, "samples": {}}
    for split, patients in splits.items():
        folder = out_dir / split
        folder.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, list] = {k: [] for k in (*GRAPH_KEYS, "poses", "q")}
        goal: dict[str, list] = {f"goal_{k}": [] for k in GRAPH_KEYS}
        goal["goal_mask"], goal["goal_poses"] = [], []
        trajectories = []
        offset = 0
        for p, pid in enumerate(patients):
            part = parts[pid]
            for key in arrays:
                arrays[key].append(part[key])
            for key in goal:
                goal[key].append(part[key])
            t = part["trajectories"].copy()
            if len(t):
                goal_index = p * n_organs + t[:, 2]
                rows = np.column_stack(
                    [
                        t[:, 0] + offset,
                        t[:, 1],
                        np.full(len(t), p),
                        t[:, 2],
                        t[:, 3],
                        t[:, 4],
                        goal_index,
                    ]
                )
                trajectories.append(rows)
            offset += len(part["poses"])
        files = {}
        for key, chunks in arrays.items():
            data = np.concatenate(chunks) if chunks else np.zeros((0,))
            if key in GRAPH_DTYPES:
                data = data.astype(GRAPH_DTYPES[key])
            files[key] = _save(folder / f"{key}.npy", data)
        for key, chunks in goal.items():
            data = np.concatenate(chunks)
            base = key.removeprefix("goal_")
            if base in GRAPH_DTYPES:
                data = data.astype(GRAPH_DTYPES[base])
            files[key] = _save(folder / f"{key}.npy", data)
        table = (
            np.concatenate(trajectories)
            if trajectories
            else np.zeros((0, len(TRAJECTORY_COLUMNS)), np.int64)
        ).astype(np.int64)
        files["trajectories"] = _save(folder / "trajectories.npy", table)
        samples = sample_index(table)
        files["samples"] = _save(folder / "samples.npy", samples)
        manifest_splits[split] = {
            "patients": list(patients),
            "waypoints": int(offset),
            "trajectories": int(len(table)),
            "samples": int(len(samples)),
            "goal_sets": int(len(patients) * n_organs),
            "files": files,
        }
        totals["trajectories"] += int(len(table))
        totals["waypoints"] += int(offset)
        totals["samples"][split] = int(len(samples))
    normalization = (
        compute_normalization(DatasetSplit(out_dir, "train"), config.future)
        if manifest_splits.get("train", {}).get("samples")
        else None
    )
    if normalization is not None:
        tmp = out_dir / "normalization.json.part"
        tmp.write_text(json.dumps(normalization, indent=1))
        tmp.replace(out_dir / "normalization.json")
    manifest = {
        "format": FORMAT,
        "schema": DEFAULT_SCHEMA.to_dict(),
        "probe": ConvexProbe().to_dict(),
        "extraction": ExtractionConfig().to_dict(),
        "config": config.to_dict(),
        "targets": list(config.targets),
        "history": config.history,
        "future": config.future,
        "views_per_target": config.views.views_per_target,
        "tau": tau.to_dict(),
        "normalization": "normalization.json" if normalization else None,
        "trajectory_columns": list(TRAJECTORY_COLUMNS),
        "splits": manifest_splits,
    }
    tmp = out_dir / "manifest.json.part"
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(out_dir / "manifest.json")
    return totals


def sample_index(trajectories: np.ndarray) -> np.ndarray:
    """(S, 2) (trajectory, t) pairs for t = 0 .. length - 2 of every trajectory."""
    lengths = trajectories[:, 1] if len(trajectories) else np.zeros(0, np.int64)
    counts = np.maximum(lengths - 1, 0)
    traj = np.repeat(np.arange(len(lengths)), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else counts
    t = np.arange(counts.sum()) - np.repeat(starts, counts)
    return np.stack([traj, t], 1).astype(np.int64)


def read_manifest(root) -> dict:
    root = Path(root)
    path = root / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{root}: no manifest.json (not a dataset, or its build did not finish)"
        )
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown format {manifest.get('format')!r}")
    return manifest


@dataclass
class DatasetSplit:
    """Memory-mapped arrays of one split (see module docstring)."""

    root: Path
    split: str

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        folder = self.root / self.split
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such split")
        for path in sorted(folder.glob("*.npy")):
            if path.name.endswith(".part.npy"):
                continue
            setattr(self, path.stem, np.load(path, mmap_mode="r"))

    def __len__(self) -> int:
        return int(len(self.samples))
