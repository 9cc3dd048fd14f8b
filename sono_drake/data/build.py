"""Cohort -> SG-pose dataset: target views, trajectories, waypoint graphs, samples.

Two stages:

1. ``build_patient(task)`` — a plain function of one patient (runs in a process
   pool here; unchanged on a distributed engine such as Ray): load the label map,
   build the skin surface, find the target views of every target organ, sample
   start poses, plan and quality-control every start x view trajectory, extract the
   SG at every waypoint, and compute the d_goal values that calibrate tau.  It writes
   one part file ``DIR/parts/<patient>.npz`` atomically, so an interrupted run is
   resumed by running the same command again (parts made with the same settings are
   reused; their settings hash is stored inside).
2. ``build_dataset(...)`` — split patients (patient-disjoint, seeded), calibrate tau
   on the training patients' d_goal values, apply the terminal QC check, merge the
   parts into per-split arrays (``data.store``), compute normalisation statistics on
   the training split, and write manifest.json and summary.json last (the markers of
   a complete dataset; both are removed when a build starts).

Determinism: every random choice of patient i draws from
``numpy.random.default_rng((seed, i))``, so the result does not depend on the number
of workers or their order.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sono_drake.errors import SonoDrakeError
from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.parallel import map_with_progress
from sono_drake.trajectories.paths import QC_CHECKS, PathConfig
from sono_drake.trajectories.views import ViewCriteria

PART_FORMAT = "sono_drake.dataset_part/1"


class DatasetError(SonoDrakeError, ValueError):
    """A cohort or dataset problem the user can fix (one line)."""


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that shapes the dataset (saved in manifest.json)."""

    # Target organs (schema node names); each gets M = views_per_target views.
    targets: tuple[str, ...] = ("gallbladder", "pancreas")
    # History and future lengths of a sample.
    history: int = 10
    future: int = 10
    # Number of test patients (the rest train), chosen by the seed.
    test_patients: int = 4
    seed: int = 0
    views: ViewCriteria = field(default_factory=ViewCriteria)
    paths: PathConfig = field(default_factory=PathConfig)
    # tau rule: percentile of positives, allowed false-match rate of negatives.
    tau_positive_percentile: float = 90.0
    tau_max_false_match_rate: float = 0.05
    # Perturbations that define "near a target view" (positives for tau).
    near_translation_mm: float = 4.0
    near_rotation_deg: float = 4.0
    near_per_view: int = 8
    # Random far poses per patient and organ (negatives for tau), >= this from views.
    far_per_target: int = 40
    far_min_distance_mm: float = 40.0
    pictures: bool = True

    def __post_init__(self) -> None:
        if self.history < 1 or self.future < 1:
            raise ValueError("history and future must be >= 1")
        if self.test_patients < 0:
            raise ValueError(f"test_patients must be >= 0, got {self.test_patients}")
        if not self.targets:
            raise ValueError("at least one target organ is needed")

    def to_dict(self) -> dict:
        data = asdict(self)
        data["targets"] = list(self.targets)
        return data

    def settings_hash(self) -> str:
        """Hash of what a part file depends on (not the split or tau rule)."""
        data = self.to_dict()
        for key in (
            "test_patients",
            "tau_positive_percentile",
            "tau_max_false_match_rate",
            "history",
            "future",
            "pictures",
        ):
            data.pop(key)
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[
            :16
        ]


@dataclass(frozen=True)
class PatientTask:
    """One patient's work order (plain data: picklable, serialisable)."""

    patient_id: str
    index: int
    labels_path: str
    label_map: str
    out_dir: str
    config: DatasetConfig
    cache_dir: str | None = None


# ---- cohort discovery ------------------------------------------------------------
def discover_cohort(cohort_dir: str | Path, label_map: str = "auto") -> list[tuple]:
    """[(patient_id, labels_path, label_map)] of a cohort directory.

    A cohort is either a directory with cohort.json (``sono-drake cohort``), or a
    directory of label maps: ``*.nii.gz`` files or sub-folders holding
    ``labels.nii.gz`` (patient id = file stem / folder name).
    """
    cohort_dir = Path(cohort_dir)
    if not cohort_dir.is_dir():
        raise DatasetError(f"cohort directory not found: {cohort_dir}")
    manifest = cohort_dir / "cohort.json"
    if manifest.exists():
        try:
            cohort = json.loads(manifest.read_text())
            records = cohort["patients"]
            entries = [
                (
                    r["id"],
                    str(cohort_dir / r["labels"]),
                    cohort.get("label_map", label_map),
                )
                for r in records
            ]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise DatasetError(
                f"{manifest}: not a valid cohort.json ({error})"
            ) from None
    else:
        entries = []
        for path in sorted(cohort_dir.iterdir()):
            if path.is_file() and path.name.endswith((".nii.gz", ".nii")):
                entries.append((path.name.split(".nii")[0], str(path), label_map))
            elif path.is_dir() and (path / "labels.nii.gz").exists():
                entries.append((path.name, str(path / "labels.nii.gz"), label_map))
    if not entries:
        raise DatasetError(
            f"{cohort_dir}: no cohort.json and no label maps (*.nii.gz) inside"
        )
    missing = [p for _, p, _ in entries if not Path(p).exists()]
    if missing:
        raise DatasetError(f"cohort is incomplete: {missing[0]} does not exist")
    for patient_id, path, _ in entries:  # headers only: cheap, fails early
        _check_header(patient_id, path)
    return entries


def _check_header(patient_id: str, path: str) -> None:
    import nibabel as nib

    try:
        image = nib.load(path)
        shape = image.shape
    except Exception as error:
        raise DatasetError(
            f"patient {patient_id}: cannot read NIfTI file {path}: {error}"
        ) from None
    if len(shape) < 3:
        raise DatasetError(f"patient {patient_id}: {path} is not a 3-D volume")


# ---- stage 1: one patient ----------------------------------------------------------
def _perturb_q(
    q: np.ndarray,
    count: int,
    translation_m: float,
    rotation_rad: float,
    radius_m: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Random skin parameters within a small neighbourhood of each row of q."""
    base = np.repeat(q, count, axis=0)
    direction = rng.normal(size=(len(base), 2))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    step = translation_m * np.sqrt(rng.uniform(0, 1, len(base)))[:, None] * direction
    base[:, 0] += step[:, 0] / radius_m
    base[:, 1] += step[:, 1]
    base[:, 2:] += rng.uniform(-rotation_rad, rotation_rad, (len(base), 3)) / np.sqrt(3)
    return base


def build_patient(task: PatientTask) -> dict:
    """Stage 1 for one patient; writes DIR/parts/<patient>.npz, returns its summary."""
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from sono_drake.anatomy.nifti import load_label_volume
    from sono_drake.anatomy.surface import BodySurface
    from sono_drake.graph.distance import batch_goal_distance
    from sono_drake.graph.extract import GraphExtractor
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.imaging.probe import ConvexProbe
    from sono_drake.trajectories.paths import (
        feasibility_ok,
        plan_trajectory,
        quality_control,
        sample_start_poses,
    )
    from sono_drake.trajectories.skin_poses import poses_from_q
    from sono_drake.trajectories.views import find_target_views

    config = task.config
    part_path = Path(task.out_dir) / "parts" / f"{task.patient_id}.npz"
    settings = config.settings_hash()
    if part_path.exists():
        try:
            with np.load(part_path) as existing:
                if str(existing["settings"]) == settings:
                    return {**json.loads(str(existing["summary"])), "seconds": 0.0}
        except Exception:  # a damaged part is rebuilt
            pass
    started = time.perf_counter()
    rng = np.random.default_rng((config.seed, task.index))
    try:
        volume = load_label_volume(task.labels_path, task.label_map)
    except ValueError as error:
        raise DatasetError(f"patient {task.patient_id}: {error}") from None
    surface = BodySurface.from_volume(volume, cache_dir=task.cache_dir)
    probe = ConvexProbe()
    extractor = GraphExtractor(DEFAULT_SCHEMA, probe)
    schema = extractor.schema
    M = config.views.views_per_target
    organs = list(config.targets)
    for organ in organs:
        if organ not in schema.node_names:
            raise DatasetError(f"unknown target organ {organ!r}")

    # Target views per organ.
    def contact_filter(q, X):
        return feasibility_ok(surface, q, X, probe, config.paths)

    views = [
        find_target_views(
            volume,
            surface,
            extractor,
            organ,
            config.views,
            contact_filter=contact_filter,
        )
        for organ in organs
    ]
    all_view_X = (
        np.concatenate([v.poses for v in views]) if views else np.zeros((0, 4, 4))
    )

    # Start poses.
    start_q, start_X, start_rejected = sample_start_poses(
        surface, all_view_X, probe, config.paths, rng
    )

    # Trajectories: every start x every view of every organ.
    qc_rejected = dict.fromkeys(QC_CHECKS, 0)
    accepted = []  # (organ, view, start, Trajectory)
    for o, view in enumerate(views):
        for v in range(len(view.poses)):
            for s in range(len(start_q)):
                trajectory = plan_trajectory(
                    surface, start_q[s], view.q[v], config.paths, rng
                )
                checks = quality_control(surface, trajectory, probe, config.paths)
                failed = [name for name, ok in checks.items() if not ok]
                for name in failed:
                    qc_rejected[name] += 1
                if not failed:
                    accepted.append((o, v, s, trajectory))

    # SGs at every waypoint (one batched call).
    lengths = np.array([len(t.X_BP) for *_, t in accepted], dtype=np.int64)
    poses = (
        np.concatenate([t.X_BP for *_, t in accepted])
        if accepted
        else np.zeros((0, 4, 4))
    )
    qs = np.concatenate([t.q for *_, t in accepted]) if accepted else np.zeros((0, 5))
    graphs = (
        extractor.extract_at_poses(volume, poses)
        if len(poses)
        else GraphBatch.empty(0, schema)
    )
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    trajectories = (
        np.stack(
            [
                offsets,
                lengths,
                np.array([a[0] for a in accepted], np.int64),
                np.array([a[1] for a in accepted], np.int64),
                np.array([a[2] for a in accepted], np.int64),
            ],
            1,
        )
        if accepted
        else np.zeros((0, 5), np.int64)
    )

    # Goal sets (padded to M) and d_goal values for tau and the terminal check.
    empty_goals = GraphBatch.empty(len(organs) * M, schema)
    goal_arrays = {
        k: getattr(empty_goals, k).reshape(
            (len(organs), M) + getattr(empty_goals, k).shape[1:]
        )
        for k in GRAPH_KEYS
    }
    goal_mask = np.zeros((len(organs), M), bool)
    goal_poses = np.tile(np.eye(4), (len(organs), M, 1, 1))
    final_distance = np.zeros(len(accepted))
    start_distance = np.zeros(len(accepted))
    positives, negatives = [], []
    region = surface.abdomen_region(margin=0.02)
    radius = (
        float(np.median(np.linalg.norm(all_view_X[:, :2, 3] - surface.axis_xy, axis=1)))
        if len(all_view_X)
        else 0.14
    )
    for o, view in enumerate(views):
        count = len(view.poses)
        goal_mask[o, :count] = True
        goal_poses[o, :count] = view.poses
        for k in GRAPH_KEYS:
            goal_arrays[k][o, :count] = getattr(view.graphs, k)
        if count == 0:
            positives.append(np.zeros(0))
            negatives.append(np.zeros(0))
            continue
        mine = trajectories[:, 2] == o if len(trajectories) else np.zeros(0, bool)
        if mine.any():
            last = trajectories[mine, 0] + trajectories[mine, 1] - 1
            first = trajectories[mine, 0]
            final_distance[mine] = batch_goal_distance(graphs[last], view.graphs)
            start_distance[mine] = batch_goal_distance(graphs[first], view.graphs)
        near_q = _perturb_q(
            view.q,
            config.near_per_view,
            config.near_translation_mm * 1e-3,
            np.deg2rad(config.near_rotation_deg),
            radius,
            rng,
        )
        near_X, _, _ = poses_from_q(surface, near_q)
        positives.append(
            batch_goal_distance(extractor.extract_at_poses(volume, near_X), view.graphs)
        )
        far_q = np.stack(
            [
                rng.uniform(*region["theta"], 4 * config.far_per_target),
                rng.uniform(*region["height"], 4 * config.far_per_target),
                rng.uniform(0, np.pi, 4 * config.far_per_target),
                np.zeros(4 * config.far_per_target),
                np.zeros(4 * config.far_per_target),
            ],
            1,
        )
        far_X, _, _ = poses_from_q(surface, far_q)
        gap = np.linalg.norm(
            far_X[:, None, :3, 3] - view.poses[None, :, :3, 3], axis=2
        ).min(1)
        far_ok = (gap >= config.far_min_distance_mm * 1e-3) & feasibility_ok(
            surface, far_q, far_X, probe, config.paths
        )
        far_X = far_X[far_ok][: config.far_per_target]
        far_X = np.concatenate([far_X, start_X]) if len(start_X) else far_X
        negatives.append(
            batch_goal_distance(extractor.extract_at_poses(volume, far_X), view.graphs)
            if len(far_X)
            else np.zeros(0)
        )

    summary = {
        "patient": task.patient_id,
        "target_views": {
            organ: len(v.poses) for organ, v in zip(organs, views, strict=True)
        },
        "qualifying_views": {
            organ: v.qualifying for organ, v in zip(organs, views, strict=True)
        },
        "starts": int(len(start_q)),
        "starts_rejected": int(start_rejected),
        "trajectories_planned": int(sum(len(v.poses) for v in views) * len(start_q)),
        "trajectories": int(len(accepted)),
        "waypoints": int(lengths.sum()),
        "rejected": qc_rejected,
    }
    arrays = {
        "settings": np.array(settings),
        "summary": np.array(json.dumps(summary)),  # timing stays out: same bytes
        "organs": np.array(organs),
        "poses": poses,
        "q": qs.astype(np.float32),
        "trajectories": trajectories,
        "final_goal_distance": final_distance,
        "start_goal_distance": start_distance,
        "goal_mask": goal_mask,
        "goal_poses": goal_poses,
        "start_poses": start_X,
        "tau_positives": np.concatenate(positives) if positives else np.zeros(0),
        "tau_negatives": np.concatenate(negatives) if negatives else np.zeros(0),
        "view_scores": np.concatenate([v.scores for v in views])
        if views
        else np.zeros(0),
    }
    for k in GRAPH_KEYS:
        arrays[k] = getattr(graphs, k)
        arrays[f"goal_{k}"] = goal_arrays[k]
    part_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path.with_name(part_path.name + ".part.npz")
    save_npz_deterministic(tmp, arrays)
    tmp.replace(part_path)
    if config.pictures:
        from sono_drake.data.pictures import write_patient_pictures

        write_patient_pictures(
            Path(task.out_dir) / "pictures",
            task.patient_id,
            volume,
            surface,
            extractor,
            views,
            start_X,
            accepted,
        )
    return {**summary, "seconds": round(time.perf_counter() - started, 3)}


def save_npz_deterministic(path: Path, arrays: dict) -> None:
    """Like np.savez, but with fixed zip timestamps: same arrays -> same bytes."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with archive.open(info, "w", force_zip64=True) as handle:
                np.lib.format.write_array(
                    handle, np.asanyarray(value), allow_pickle=False
                )


# ---- stage 2: the whole dataset ----------------------------------------------------
def split_patients(patient_ids: list[str], test_patients: int, seed: int):
    """Patient-disjoint split: (train ids, test ids), test chosen by the seed."""
    if test_patients >= len(patient_ids):
        raise DatasetError(
            f"--test-patients {test_patients} leaves no training patient "
            f"(cohort has {len(patient_ids)})"
        )
    order = np.random.default_rng(seed).permutation(len(patient_ids))
    test = sorted(patient_ids[i] for i in order[:test_patients])
    train = [p for p in patient_ids if p not in test]
    return train, test


def build_dataset(
    cohort_dir: str | Path,
    out_dir: str | Path,
    config: DatasetConfig = DatasetConfig(),
    workers: int | None = None,
    label_map: str = "auto",
    cache_dir: str | None = None,
    progress: bool = True,
) -> dict:
    """Build the whole dataset (module docstring); returns summary.json's content."""
    from sono_drake.data.store import write_dataset

    started = time.perf_counter()
    entries = discover_cohort(cohort_dir, label_map)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for marker in ("manifest.json", "summary.json"):
        (out_dir / marker).unlink(missing_ok=True)
    ids = [e[0] for e in entries]
    train_ids, test_ids = split_patients(ids, config.test_patients, config.seed)
    tasks = [
        PatientTask(pid, i, path, lm, str(out_dir), config, cache_dir)
        for i, (pid, path, lm) in enumerate(entries)
    ]
    summaries = map_with_progress(
        build_patient, tasks, workers, desc="dataset", unit="patient", progress=progress
    )
    parts = {pid: dict(np.load(out_dir / "parts" / f"{pid}.npz")) for pid in ids}

    # tau from training patients only.
    from sono_drake.graph.distance import calibrate_tau_from_distances

    positives = np.concatenate([parts[p]["tau_positives"] for p in train_ids])
    negatives = np.concatenate([parts[p]["tau_negatives"] for p in train_ids])
    if len(positives) == 0:
        raise DatasetError("no target view was found on any training patient")
    tau = calibrate_tau_from_distances(
        positives,
        negatives,
        config.tau_positive_percentile,
        config.tau_max_false_match_rate,
    )
    # Terminal consistency, now that tau is known.
    terminal_rejected = 0
    for pid in ids:
        keep = parts[pid]["final_goal_distance"] <= tau.tau
        terminal_rejected += int((~keep).sum())
        parts[pid] = _drop_trajectories(parts[pid], keep)
    counts = write_dataset(
        out_dir, parts, {"train": train_ids, "test": test_ids}, config, tau
    )
    rejected = dict.fromkeys(QC_CHECKS, 0)
    for s in summaries:
        for k, v in s["rejected"].items():
            rejected[k] += v
    rejected["terminal"] = terminal_rejected
    short = [
        {"patient": s["patient"], "organ": organ, "views": n}
        for s in summaries
        for organ, n in s["target_views"].items()
        if n < config.views.views_per_target
    ]
    summary = {
        "patients": len(ids),
        "split": {"train": train_ids, "test": test_ids},
        "target_views": int(sum(sum(s["target_views"].values()) for s in summaries)),
        "targets_with_fewer_views": short,
        "start_poses": int(sum(s["starts"] for s in summaries)),
        "trajectories": counts["trajectories"],
        "waypoints": counts["waypoints"],
        "samples": counts["samples"],
        "rejected": rejected,
        "tau": tau.to_dict(),
        "seconds": round(time.perf_counter() - started, 2),
        "per_patient": summaries,
    }
    tmp = out_dir / "summary.json.part"
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(out_dir / "summary.json")
    return summary


def _drop_trajectories(part: dict, keep: np.ndarray) -> dict:
    """A part with only the kept trajectories (waypoints re-packed)."""
    if keep.all():
        return part
    trajectories = part["trajectories"]
    rows = [np.arange(o, o + n) for o, n, *_ in trajectories[keep]]
    index = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    new = dict(part)
    for key in ("poses", "q", *GRAPH_KEYS):
        new[key] = part[key][index]
    lengths = trajectories[keep, 1]
    kept = trajectories[keep].copy()
    kept[:, 0] = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if len(lengths) else []
    new["trajectories"] = kept
    new["final_goal_distance"] = part["final_goal_distance"][keep]
    new["start_goal_distance"] = part["start_goal_distance"][keep]
    return new
