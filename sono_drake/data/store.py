"""On-disk format of an SG-pose dataset.

A dataset directory holds::

    manifest.json        format, sensing config (probe + schema + extraction, as
                         used), dataset settings, tau, the relation-slot pruning,
                         the frame convention, each patient's input files, and
                         per split its patients and array files
    normalization.json   statistics of the training split (data.normalization)
    summary.json         counts, QC rejections, timing (written last)
    parts/<patient>.npz  per-patient stage-1 results (kept for resuming)
    pictures/            per-patient PNGs
    <split>/             one folder per split ("train", "test"), plain .npy arrays
                         (np.load(..., mmap_mode="r") maps them without reading):

        waypoints (W):   presence (W, N) uint8, attributes (W, N, 8) float32,
                         pair_features (W, P, 4) float32, relations (W, R) uint8
                         (the FULL relation layout; manifest "relation_slots"
                         lists the pruned slots a model uses), poses (W, 4, 4)
                         float64 X_CP in the patient's canonical frame C (metres;
                         anatomy.canonical), q (W, 5) float32 skin parameters
                         (trajectories.skin_poses; height in C), goal_distance
                         (W,) float32 d_goal against the trajectory's goal set
        patients (P):    patient_X_CB (P, 4, 4): B -> C of each patient of the
                         split (X_BP = X_CB^-1 X_CP)
        trajectories (T, 7) int64: first waypoint, length, patient (index into the
                         split's patient list), target organ index, view index,
                         start index, goal-set index
        goal sets (G = patients x targets): goal_presence (G, M, N) uint8,
                         goal_attributes (G, M, N, 8), goal_pair_features
                         (G, M, P, 4), goal_relations (G, M, R) uint8, goal_mask
                         (G, M) bool (False where a target had fewer than M views),
                         goal_poses (G, M, 4, 4) in C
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

from sono_drake.atomic import atomic_write, atomic_write_json
from sono_drake.errors import SonoDrakeError
from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS

FORMAT = "sono_drake.sg_pose_dataset/2"

# Stored dtype per graph key (presence / relations are 0/1).
GRAPH_DTYPES = {
    "presence": np.uint8,
    "attributes": np.float32,
    "pair_features": np.float32,
    "relations": np.uint8,
}
TRAJECTORY_COLUMNS = ("offset", "length", "patient", "organ", "view", "start", "goal")


def _save(path: Path, array: np.ndarray) -> dict:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.save(handle, array)

    atomic_write(path, write)
    return {"shape": list(array.shape), "dtype": str(array.dtype)}


FRAMES = (
    "poses are X_CP in each patient's canonical frame C (origin at the spine "
    "centroid at the targets' level, axes of the label map's RAS+ frame B; "
    "sono_drake.anatomy.canonical); patient_X_CB maps B to C"
)


def write_dataset(
    out_dir, parts: dict, splits: dict, config, tau, pruning, sources=None
) -> dict:
    """Merge per-patient parts into split folders; writes normalization + manifest.

    Returns totals {"trajectories", "waypoints", "samples": {split: n}}.
    """
    from sono_drake.data.normalization import compute_normalization

    out_dir = Path(out_dir)
    n_organs = len(config.targets)
    manifest_splits = {}
    totals = {"trajectories": 0, "waypoints": 0, "samples": {}}
    for split, patients in splits.items():
        folder = out_dir / split
        folder.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, list] = {
            k: [] for k in (*GRAPH_KEYS, "poses", "q", "goal_distance")
        }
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
        X_CB = np.stack([parts[pid]["X_CB"] for pid in patients]).reshape(-1, 4, 4)
        files["patient_X_CB"] = _save(folder / "patient_X_CB.npy", X_CB)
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
        atomic_write_json(out_dir / "normalization.json", normalization)
    manifest = {
        "format": FORMAT,
        "sensing": config.sensing.to_dict(),
        "relation_slots": pruning,
        "frames": FRAMES,
        "config": config.to_dict(),
        "targets": list(config.targets),
        "history": config.history,
        "future": config.future,
        "views_per_target": config.views.views_per_target,
        "tau": tau.to_dict(),
        "normalization": "normalization.json" if normalization else None,
        "trajectory_columns": list(TRAJECTORY_COLUMNS),
        # patient -> {labels, label_map, ct, body}: the inputs, to re-sense later.
        "patients": sources or {},
        "splits": manifest_splits,
    }
    atomic_write_json(out_dir / "manifest.json", manifest)
    return totals


def sample_index(trajectories: np.ndarray) -> np.ndarray:
    """(S, 2) (trajectory, t) pairs for t = 0 .. length - 2 of every trajectory."""
    lengths = trajectories[:, 1] if len(trajectories) else np.zeros(0, np.int64)
    counts = np.maximum(lengths - 1, 0)
    traj = np.repeat(np.arange(len(lengths)), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else counts
    t = np.arange(counts.sum()) - np.repeat(starts, counts)
    return np.stack([traj, t], 1).astype(np.int64)


class DatasetFormatError(SonoDrakeError):
    """Not a (complete, current-format) dataset folder."""


def read_manifest(root, sensing=None) -> dict:
    """manifest.json of a dataset folder, checked.

    Args:
        sensing: if given (a SensingConfig), the dataset must have been sensed with
            exactly it; otherwise SensingMismatchError (one line).
    Raises:
        DatasetFormatError for a missing manifest or another format version.
    """
    root = Path(root)
    path = root / "manifest.json"
    if not path.exists():
        raise DatasetFormatError(
            f"{root}: no manifest.json (not a dataset, or its build did not finish)"
        )
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DatasetFormatError(f"{path}: not valid JSON ({error})") from None
    if manifest.get("format") != FORMAT:
        raise DatasetFormatError(
            f"{path}: dataset format {manifest.get('format')!r}, this version reads "
            f"{FORMAT!r}; rebuild the dataset with `sono-drake dataset`"
        )
    if sensing is not None:
        from sono_drake.graph.sensing import SensingConfig, check_same_sensing

        check_same_sensing(
            sensing,
            SensingConfig.from_dict(manifest["sensing"]),
            f"dataset {root}",
            "the expected sensing config",
        )
    return manifest


def dataset_sensing(manifest: dict):
    """The SensingConfig a dataset was built with."""
    from sono_drake.graph.sensing import SensingConfig

    return SensingConfig.from_dict(manifest["sensing"])


def _split_files(root: Path, split: str) -> dict:
    """{array name: {"shape", "dtype"}} the manifest records for ``split`` ({}
    while the dataset is being built and has no manifest yet)."""
    path = root / "manifest.json"
    if not path.is_file():
        return {}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise DatasetFormatError(f"{path}: not valid JSON ({error})") from None
    files = manifest.get("splits", {}).get(split, {}).get("files", {})
    return files if isinstance(files, dict) else {}


@dataclass
class DatasetSplit:
    """Memory-mapped arrays of one split (see module docstring)."""

    root: Path
    split: str

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        folder = self.root / self.split
        if not folder.is_dir():
            raise DatasetFormatError(f"{folder}: no such split")
        # The manifest lists each array's shape and dtype (absent only while the
        # dataset is being built): a missing, truncated or replaced file is a
        # one-line DatasetFormatError here, not an AttributeError mid-training.
        expected = _split_files(self.root, self.split)
        names = sorted(
            path.stem
            for path in folder.glob("*.npy")
            if not path.name.startswith(".")  # a temporary file of an atomic write
        )
        missing = sorted(set(expected) - set(names))
        if missing:
            raise DatasetFormatError(
                f"{folder}: missing {', '.join(m + '.npy' for m in missing)} "
                "(the dataset is incomplete; rebuild it with `sono-drake dataset`)"
            )
        # The files this split reads (learning.dataset.training_fingerprint).
        self.files = [folder / f"{name}.npy" for name in names]
        for name in names:
            path = folder / f"{name}.npy"
            try:
                array = np.load(path, mmap_mode="r")
            except (OSError, ValueError, EOFError) as error:
                # EOFError: a file cut to nothing (numpy reads no header at all).
                reason = " ".join(str(error).split())[:200] or type(error).__name__
                raise DatasetFormatError(
                    f"{path}: not a readable .npy array ({reason}); rebuild the "
                    "dataset with `sono-drake dataset`"
                ) from None
            want = expected.get(name)
            if want is not None and (
                list(array.shape) != list(want["shape"])
                or str(array.dtype) != want["dtype"]
            ):
                raise DatasetFormatError(
                    f"{path}: {array.dtype} {list(array.shape)}, the manifest "
                    f"says {want['dtype']} {list(want['shape'])}; rebuild the "
                    "dataset with `sono-drake dataset`"
                )
            setattr(self, name, array)

    def __len__(self) -> int:
        return int(len(self.samples))
