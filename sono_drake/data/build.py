"""Cohort -> SG-pose dataset: target views, trajectories, waypoint graphs, samples.

Two stages:

1. ``build_patient(task)`` — a plain function of one patient (runs in a local
   process pool, or unchanged on Ray: ``sono_drake.parallel``, where its input
   files travel with the task and the part and pictures come back to the driver,
   which writes them; the same bytes either way): load the label map
   (and its CT or body mask), build the skin surface (cut faces of the scan are not
   skin), find the target views of every target organ, sample start poses, plan,
   re-time and quality-control every start x view trajectory, extract the SG at
   every waypoint, and compute the d_goal values that calibrate tau and drive the
   terminal check.  It writes one part file ``DIR/parts/<patient>.npz`` atomically.
   The part records the hash of everything it depends on (``part_key``: the
   settings, the sensing config, the patient's random stream (its place in the
   cohort) and the CONTENT of the label map / CT / body mask files), so a rerun
   reuses a part only when nothing it depends on changed, and rebuilds it
   otherwise (another cohort in the same folder, an edited file).  A
   part whose pictures are missing is rebuilt as well (same bytes), so an interrupt
   never loses them.
2. ``build_dataset(...)`` — report the patients that yielded nothing (one reason
   each; the build fails only if none yields data), split the others
   patient-disjoint (seeded), calibrate tau on the training patients' d_goal
   values, apply the terminal QC check, prune the relation slots on the training
   patients, merge the parts into per-split arrays (``data.store``), compute
   normalisation statistics on the training split, and write manifest.json and
   summary.json last (the markers of a complete dataset; both are removed when a
   build starts).

Poses are stored in the canonical patient frame C (``anatomy.canonical``), never in
the label map's frame B, whose origin is arbitrary; X_CB is kept per patient.

Determinism: every random choice of patient i (its place in the sorted cohort)
draws from ``numpy.random.default_rng((seed, i))``, so the result does not depend on
the number of workers or their order; a patient added or removed before it changes
its stream, and its part is rebuilt.  The test patients are the first of the
seed's order of the whole cohort that yield data (``split_patients``), so each
patient that fails changes the test set by at most one patient.

Memory: one patient's build holds its label volume, skin mesh and waypoint graphs
(a few hundred MB at 1.5 mm); every loop is bounded (``PathConfig.max_waypoints``,
the views' search grid, the starts' candidate grid).  summary.json reports the
peak resident memory of the process that built each patient (``peak_rss_mb``; with
several workers a process builds several patients, so it is an upper bound).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from sono_drake.anatomy.label_maps import is_label_map_file
from sono_drake.anatomy.nifti import mask_files
from sono_drake.errors import SonoDrakeError
from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.sensing import SensingConfig
from sono_drake.parallel import RemoteRun, TaskFailure, map_with_progress
from sono_drake.trajectories.paths import QC_CHECKS, PathConfig
from sono_drake.trajectories.views import ViewCriteria

PART_FORMAT = "sono_drake.dataset_part/2"
# How a per-class mask folder is read (part_key): its CT, hidden files, strays.
MASK_FOLDER_RULES = "mask folder rules 2"


class DatasetError(SonoDrakeError, ValueError):
    """A cohort or dataset problem the user can fix (one line)."""


class PatientYieldsNothing(DatasetError):
    """A patient that gives no trajectory (reported per patient, the build goes on)."""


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
    # The test patients by id instead (a split fixed elsewhere, or new patients
    # held out for validation); their number then sets test_patients.
    test_patient_ids: tuple[str, ...] = ()
    seed: int = 0
    # Probe, graph schema and extraction thresholds: how every SG is sensed.
    sensing: SensingConfig = field(default_factory=SensingConfig)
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
    # Relation-slot pruning (training patients only): a slot is kept when its
    # relation holds in at least this fraction of the training waypoints where both
    # of its nodes are present, over at least relation_min_copresent such waypoints.
    relation_min_frequency: float = 0.01
    relation_min_copresent: int = 20
    # Canonical frame: spine voxels within this height of the targets' level.
    canonical_band_mm: float = 30.0
    pictures: bool = True

    def __post_init__(self) -> None:
        if self.history < 1 or self.future < 1:
            raise ValueError("history and future must be >= 1")
        if self.test_patient_ids:
            ids = tuple(self.test_patient_ids)
            if len(set(ids)) != len(ids):
                raise ValueError(f"test patient ids repeat: {', '.join(ids)}")
            object.__setattr__(self, "test_patient_ids", ids)
            object.__setattr__(self, "test_patients", len(ids))
        if self.test_patients < 1:
            raise ValueError(
                f"test_patients must be >= 1 (a held-out split), got "
                f"{self.test_patients}"
            )
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not self.targets:
            raise ValueError("at least one target organ is needed")
        repeated = sorted({t for t in self.targets if list(self.targets).count(t) > 1})
        if repeated:
            # Each would double that organ's views, trajectories and samples.
            raise ValueError(f"target organs repeat: {', '.join(repeated)}")
        unknown = [t for t in self.targets if t not in self.sensing.schema.node_names]
        if unknown:
            raise ValueError(
                f"unknown target organ {unknown[0]!r}; the schema's nodes are "
                f"{', '.join(self.sensing.schema.node_names)}"
            )
        if not 0 <= self.relation_min_frequency < 1:
            raise ValueError(
                "relation_min_frequency must lie in [0, 1), got "
                f"{self.relation_min_frequency}"
            )

    def to_dict(self) -> dict:
        data = asdict(self)
        data["targets"] = list(self.targets)
        data["test_patient_ids"] = list(self.test_patient_ids)
        data["sensing"] = self.sensing.to_dict()
        return data

    def settings_hash(self) -> str:
        """Hash of the settings a part file depends on (not split, tau or pruning)."""
        data = self.to_dict()
        for key in (
            "test_patients",
            "test_patient_ids",
            "tau_positive_percentile",
            "tau_max_false_match_rate",
            "relation_min_frequency",
            "relation_min_copresent",
            "history",
            "future",
            "pictures",
        ):
            data.pop(key)
        text = json.dumps(data, sort_keys=True) + PART_FORMAT
        return hashlib.sha256(text.encode()).hexdigest()[:16]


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
    # Optional CT (HU) or body mask beside the labels (see discover_cohort).
    ct_path: str | None = None
    body_path: str | None = None
    # False for a CT found beside the labels, True for one --ct-pattern names.
    ct_required: bool = True


@dataclass(frozen=True)
class CohortEntry:
    """A patient found in a cohort folder."""

    patient_id: str
    labels_path: str
    label_map: str
    ct_path: str | None = None
    body_path: str | None = None
    # A CT --ct-pattern names must fit the label grid; one found beside the
    # labels that does not is left out (load_label_volume's ct_required).
    ct_required: bool = True


# ---- cohort discovery ------------------------------------------------------------
def discover_cohort(
    cohort_dir: str | Path, label_map: str = "auto", ct_pattern: str | None = None
) -> list[CohortEntry]:
    """The patients of a cohort directory.

    A cohort is either a directory with cohort.json (``sono-drake cohort``), or a
    directory of label maps: ``*.nii.gz`` files (any case), sub-folders holding
    ``labels.nii.gz`` (or ``labels.nii``), or sub-folders of per-class masks
    (TotalSegmentator's default output; patient id = file stem / folder name).
    Anything else inside is skipped with a note on stderr; hidden names (``.*``)
    silently.  A patient's CT is ``<patient>/ct.nii(.gz)`` beside the labels, or
    the file named by ``ct_pattern`` (relative to the cohort folder, ``{patient}``
    replaced by the patient id, e.g. ``ct/{patient}.nii.gz``); a body mask
    ``<patient>/body.nii(.gz)`` beside the labels is used in preference to the CT.
    A CT the pattern names must fit the label grid (else the patient fails); one
    merely found beside the labels that does not is left out with a note in the
    volume's meta and the body is the labels' hull.
    A mask folder's own ct.nii.gz and body masks are the loader's to find
    (``anatomy.nifti.load_label_volume``).  The folder ``ct_pattern`` points into
    (``ct`` above) holds CTs, not a patient, and is not listed.  File names are
    matched in any case.  Unreadable files are reported per patient by the build,
    not here.
    """
    cohort_dir = Path(cohort_dir)
    if cohort_dir.exists() and not cohort_dir.is_dir():
        raise DatasetError(f"cohort {cohort_dir} is a file, not a folder")
    if not cohort_dir.is_dir():
        raise DatasetError(f"cohort directory not found: {cohort_dir}")
    manifest = cohort_dir / "cohort.json"
    if manifest.exists():
        try:
            cohort = json.loads(manifest.read_text())
            records = cohort["patients"]
            raw = [
                (
                    r["id"],
                    cohort_dir / r["labels"],
                    cohort.get("label_map", label_map),
                )
                for r in records
            ]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise DatasetError(
                f"{manifest}: not a valid cohort.json ({error})"
            ) from None
    else:
        raw = []
        ct_folder = _ct_pattern_folder(ct_pattern)
        for path in sorted(cohort_dir.iterdir()):
            name = path.name.lower()
            if name.startswith("."):
                continue  # hidden: a copy's resource forks, a tool's state
            if ct_folder is not None and path.name == ct_folder and path.is_dir():
                continue  # the CTs --ct-pattern names
            if path.is_file() and name.endswith((".nii.gz", ".nii")):
                raw.append((path.name[: name.index(".nii")], path, label_map))
            elif path.is_dir() and (labels := _nifti_named(path, "labels")):
                raw.append((path.name, labels, label_map))
            elif path.is_dir() and mask_files(path):
                # A folder of per-class masks (TotalSegmentator's default output).
                raw.append((path.name, path, label_map))
            else:
                print(
                    f"note: {path} is neither a label map nor a patient folder "
                    "(labels.nii.gz or per-class masks inside); skipped",
                    file=sys.stderr,
                )
    if not raw:
        raise DatasetError(
            f"{cohort_dir}: no cohort.json and no label maps (*.nii.gz) inside"
        )
    # A listed label map that is gone, like an unreadable one, is that patient's
    # failure (failed_patients), not the cohort's.
    for patient_id, path, _ in raw:
        if not Path(path).exists():
            print(
                f"note: patient {patient_id}: {path} does not exist; it will be "
                "listed as failed",
                file=sys.stderr,
            )
    entries = []
    for patient_id, path, mapping in raw:
        ct = body = None
        ct_required = False
        # A patient folder's ct / body images beside labels.nii(.gz).  Among
        # per-class masks the loader finds them itself (ct.nii.gz; body classes),
        # and the folder's digest covers them.
        if Path(path).name.lower() in LABEL_FILE_NAMES:
            folder = Path(path).parent
            ct, body = _nifti_named(folder, "ct"), _nifti_named(folder, "body")
        if ct_pattern:
            candidate = cohort_dir / ct_pattern.replace("{patient}", patient_id)
            if not candidate.exists():
                print(
                    f"note: patient {patient_id}: --ct-pattern gives {candidate}, "
                    "which does not exist; it will be listed as failed",
                    file=sys.stderr,
                )
            ct, ct_required = candidate, True
        entries.append(
            CohortEntry(
                patient_id,
                str(path),
                mapping,
                str(ct) if ct else None,
                str(body) if body else None,
                ct_required,
            )
        )
    ids = [e.patient_id for e in entries]
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{cohort_dir}: two patients share an id")
    return entries


LABEL_FILE_NAMES = ("labels.nii.gz", "labels.nii")


def _nifti_named(folder: Path, stem: str) -> Path | None:
    """folder/<stem>.nii.gz or folder/<stem>.nii in any case (Labels.nii.gz),
    whichever is a file; .nii.gz first (None, also for a folder that is gone or
    unreadable: its patient's build reports that)."""
    try:
        files = {p.name.lower(): p for p in sorted(folder.iterdir()) if p.is_file()}
    except OSError:
        return None
    for suffix in (".nii.gz", ".nii"):
        if f"{stem}{suffix}" in files:
            return files[f"{stem}{suffix}"]
    return None


def _ct_pattern_folder(ct_pattern: str | None) -> str | None:
    """The cohort-level folder a --ct-pattern's CTs lie in ('ct' for
    'ct/{patient}.nii.gz'), or None (no pattern, or one inside each patient's
    folder such as '{patient}/scan.nii.gz')."""
    if not ct_pattern:
        return None
    parts = Path(ct_pattern).parts
    if len(parts) < 2 or "{patient}" in parts[0] or parts[0] in (".", ".."):
        return None
    return parts[0]


def source_record(entry: CohortEntry) -> dict:
    """The manifest's record of where a patient's inputs are (absolute paths: the
    evaluations read them from any folder): labels, label_map (a YAML file's path,
    or a shipped map's name), ct, ct_required (whether a CT that does not fit
    fails the patient or is left out; see discover_cohort), body."""

    def absolute(path):
        return str(Path(path).resolve()) if path else None

    label_map = entry.label_map
    return {
        "labels": absolute(entry.labels_path),
        "label_map": absolute(label_map) if is_label_map_file(label_map) else label_map,
        "ct": absolute(entry.ct_path),
        "ct_required": entry.ct_required,
        "body": absolute(entry.body_path),
    }


def file_digest(path: str | Path | None) -> str:
    """sha256 of a file's bytes, or of a mask folder's file names and bytes (hex,
    16 chars); "-" for no file."""
    if path is None:
        return "-"
    from sono_drake.atomic import sha256_file

    path = Path(path)
    if path.is_dir():
        digest = hashlib.sha256()
        for mask in mask_files(path):
            digest.update(f"{mask.name}\0{sha256_file(mask)}\0".encode())
        return digest.hexdigest()[:16]
    return sha256_file(path)[:16]


def part_key(task: PatientTask) -> str:
    """What a part depends on: settings, label-map name and the input files' bytes."""
    from sono_drake.anatomy.label_maps import load_label_map

    mapping = task.label_map
    if mapping != "auto":
        try:  # the resolved map (a YAML's content matters, not its name)
            resolved = load_label_map(mapping)
        except SonoDrakeError:
            pass  # reported when the patient is built
        else:
            if is_label_map_file(mapping) and resolved.name == str(Path(mapping)):
                # A YAML without a name of its own is named by its path, which
                # differs between a Ray worker's copy and the driver's file.
                resolved = replace(resolved, name="")
            mapping = repr(resolved)
    text = "|".join(
        [
            task.config.settings_hash(),
            # The patient's random stream: its place in the cohort (module
            # docstring, Determinism).
            f"stream {task.index}",
            mapping,
            file_digest(task.labels_path),
            file_digest(task.ct_path),
            file_digest(task.body_path),
        ]
        # A mask folder's body rules changed (its own ct.nii.gz gives the body,
        # not the organs' hull): parts built by the earlier rules are rebuilt.
        + ([MASK_FOLDER_RULES] if Path(task.labels_path).is_dir() else [])
    )
    return hashlib.sha256(text.encode()).hexdigest()[:24]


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


def _peak_rss_mb() -> float:
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def picture_names(patient_id: str) -> list[str]:
    """The pictures a build with pictures on writes for a patient."""
    return [f"{patient_id}_trajectories.png", f"{patient_id}_strip.png"]


def _pictures_complete(out_dir: str, patient_id: str, summary: dict) -> bool:
    """Whether the part's summary lists this patient's pictures and they are on
    disk (a part built with --no-pictures lists none: it is rebuilt, same bytes,
    to draw them)."""
    folder = Path(out_dir) / "pictures"
    expected = picture_names(patient_id)
    return set(expected) <= set(summary.get("pictures", [])) and all(
        (folder / name).exists() for name in expected
    )


def reusable_part(task: PatientTask, key: str | None = None) -> dict | None:
    """The summary of the part an earlier build left for this task (seconds 0), or
    None when there is none, it is damaged, or it was built from other inputs."""
    part_path = Path(task.out_dir) / "parts" / f"{task.patient_id}.npz"
    if not part_path.exists():
        return None
    try:
        key = part_key(task) if key is None else key  # reads the inputs
        with np.load(part_path) as existing:
            if str(existing["key"]) != key:
                return None
            summary = json.loads(str(existing["summary"]))
    except Exception:  # a damaged or older part is rebuilt
        return None
    if task.config.pictures and not _pictures_complete(
        task.out_dir, task.patient_id, summary
    ):
        return None
    return {**summary, "seconds": 0.0, "peak_rss_mb": None}


def build_patient(task: PatientTask) -> dict:
    """Stage 1 for one patient; writes DIR/parts/<patient>.npz, returns its summary.

    Raises PatientYieldsNothing (with the reason) for a patient that gives no
    trajectory, DatasetError for unusable input.
    """
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    config = task.config
    part_path = Path(task.out_dir) / "parts" / f"{task.patient_id}.npz"
    key = part_key(task)
    earlier = reusable_part(task, key)
    if earlier is not None:
        return earlier
    started = time.perf_counter()
    arrays, summary, picture_inputs = _patient_arrays(task, key)
    from sono_drake.atomic import atomic_write

    atomic_write(part_path, lambda tmp: save_npz_deterministic(tmp, arrays))
    if config.pictures:
        from sono_drake.data.pictures import write_patient_pictures

        write_patient_pictures(Path(task.out_dir) / "pictures", *picture_inputs)
    return {
        **summary,
        "seconds": round(time.perf_counter() - started, 3),
        "peak_rss_mb": _peak_rss_mb(),
    }


def _load_patient_volume(task: PatientTask):
    from sono_drake.anatomy.nifti import load_label_volume

    try:
        return load_label_volume(
            task.labels_path,
            task.label_map,
            ct=task.ct_path,
            body=task.body_path,
            ct_required=task.ct_required,
        )
    except SonoDrakeError as error:
        raise DatasetError(f"patient {task.patient_id}: {error}") from None


def _patient_arrays(task: PatientTask, key: str):
    """The part's arrays, its summary and the pictures' inputs (see build_patient)."""
    from sono_drake.anatomy.canonical import canonical_frame
    from sono_drake.anatomy.surface import BodySurface, SurfaceError
    from sono_drake.graph.distance import batch_goal_distance
    from sono_drake.trajectories.paths import (
        feasibility_ok,
        plan_trajectory,
        quality_control,
        sample_start_poses,
    )
    from sono_drake.trajectories.skin_poses import poses_from_q
    from sono_drake.trajectories.views import find_target_views

    config = task.config
    pid = task.patient_id
    rng = np.random.default_rng((config.seed, task.index))
    volume = _load_patient_volume(task)
    extractor = config.sensing.extractor()
    probe, schema = extractor.probe, extractor.schema
    M = config.views.views_per_target
    organs = list(config.targets)
    absent = [o for o in organs if volume.node_centroid_B(o) is None]
    if len(absent) == len(organs):
        raise PatientYieldsNothing(
            f"patient {pid}: no target organ in the label map's field of view "
            f"({', '.join(organs)} absent)"
        )
    surface = BodySurface.from_volume(volume, cache_dir=task.cache_dir)
    try:
        region = surface.abdomen_region(margin=0.02)
    except SurfaceError as error:
        raise PatientYieldsNothing(f"patient {pid}: {error}") from None
    band_mm = 1e3 * (region["height"][1] - region["height"][0])
    if band_mm < 1e3 * probe.face_elevation_m + 2 * config.paths.max_step_mm:
        raise PatientYieldsNothing(
            f"patient {pid}: the real skin band is {band_mm:.0f} mm tall, too thin "
            f"for the probe's {1e3 * probe.face_elevation_m:.0f} mm footprint"
        )
    X_CB, canonical_source = canonical_frame(
        volume, tuple(organs), config.canonical_band_mm
    )

    # Target views per organ (none for an organ outside the field of view).
    def contact_filter(q, X):
        return feasibility_ok(surface, q, X, probe, config.paths)

    views = []
    for organ in organs:
        if organ in absent:
            from sono_drake.trajectories.views import TargetViews

            views.append(
                TargetViews(
                    organ,
                    np.zeros((0, 4, 4)),
                    np.zeros((0, 5)),
                    GraphBatch.empty(0, schema),
                    np.zeros(0),
                    0,
                )
            )
            continue
        views.append(
            find_target_views(
                volume,
                surface,
                extractor,
                organ,
                config.views,
                contact_filter=contact_filter,
            )
        )
    all_view_X = np.concatenate([v.poses for v in views])
    if len(all_view_X) == 0:
        raise PatientYieldsNothing(
            f"patient {pid}: no target view qualifies "
            f"({', '.join(f'{v.organ} {v.qualifying} candidates' for v in views)})"
        )

    # Start poses.
    start_q, start_X, start_rejected = sample_start_poses(
        surface, all_view_X, probe, config.paths, rng
    )
    if len(start_q) == 0:
        raise PatientYieldsNothing(
            f"patient {pid}: no feasible start pose on the real skin "
            f"({start_rejected} candidates rejected)"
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
    if not accepted:
        raise PatientYieldsNothing(
            f"patient {pid}: no trajectory passed quality control "
            f"({', '.join(f'{k} {n}' for k, n in qc_rejected.items() if n)})"
        )

    # SGs at every waypoint (one batched call).
    lengths = np.array([len(t.X_BP) for *_, t in accepted], dtype=np.int64)
    poses_B = np.concatenate([t.X_BP for *_, t in accepted])
    qs = np.concatenate([t.q for *_, t in accepted])
    graphs = extractor.extract_at_poses(volume, poses_B)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    trajectories = np.stack(
        [
            offsets,
            lengths,
            np.array([a[0] for a in accepted], np.int64),
            np.array([a[1] for a in accepted], np.int64),
            np.array([a[2] for a in accepted], np.int64),
        ],
        1,
    )
    waypoint_organ = np.repeat(trajectories[:, 2], lengths)

    # Goal sets (padded to M), d_goal of every waypoint, and the tau samples.
    empty_goals = GraphBatch.empty(len(organs) * M, schema)
    goal_arrays = {
        k: getattr(empty_goals, k).reshape(
            (len(organs), M) + getattr(empty_goals, k).shape[1:]
        )
        for k in GRAPH_KEYS
    }
    goal_mask = np.zeros((len(organs), M), bool)
    goal_poses_B = np.tile(np.eye(4), (len(organs), M, 1, 1))
    goal_distance = np.zeros(len(poses_B))
    positives, negatives = [], []
    radius = float(
        np.median(np.linalg.norm(all_view_X[:, :2, 3] - surface.axis_xy, axis=1))
    )
    for o, view in enumerate(views):
        count = len(view.poses)
        goal_mask[o, :count] = True
        goal_poses_B[o, :count] = view.poses
        for k in GRAPH_KEYS:
            goal_arrays[k][o, :count] = getattr(view.graphs, k)
        if count == 0:
            continue
        mine = waypoint_organ == o
        if mine.any():
            goal_distance[mine] = batch_goal_distance(
                graphs[np.flatnonzero(mine)], view.graphs
            )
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
        far_X = np.concatenate([far_X[far_ok][: config.far_per_target], start_X])
        negatives.append(
            batch_goal_distance(extractor.extract_at_poses(volume, far_X), view.graphs)
        )

    pictures = picture_names(pid) if config.pictures else []
    summary = {
        "patient": pid,
        "target_views": {
            organ: len(v.poses) for organ, v in zip(organs, views, strict=True)
        },
        "qualifying_views": {
            organ: v.qualifying for organ, v in zip(organs, views, strict=True)
        },
        "organs_absent": absent,
        "starts": int(len(start_q)),
        "starts_rejected": int(start_rejected),
        "trajectories_planned": int(len(all_view_X) * len(start_q)),
        "trajectories": int(len(accepted)),
        "waypoints": int(lengths.sum()),
        "rejected": qc_rejected,
        "real_skin_band_mm": round(band_mm, 1),
        "canonical_origin": canonical_source,
        "body_source": volume.meta.get("body_source", ""),
        # Files the loader left out with the reason (a CT found beside the labels
        # on another grid, a stray file among masks); only when there are some.
        **(
            {"ignored_files": volume.meta["ignored_files"]}
            if volume.meta.get("ignored_files")
            else {}
        ),
        "pictures": pictures,
    }

    def to_C(X_B):
        return X_CB @ X_B

    q_C = qs.copy()
    q_C[:, 1] += X_CB[2, 3]  # height is z: expressed in C
    arrays = {
        "key": np.array(key),
        "summary": np.array(json.dumps(summary)),  # timing stays out: same bytes
        "organs": np.array(organs),
        "X_CB": X_CB,
        "poses": to_C(poses_B),
        "q": q_C.astype(np.float32),
        "trajectories": trajectories,
        "goal_distance": goal_distance.astype(np.float32),
        "goal_mask": goal_mask,
        "goal_poses": to_C(goal_poses_B),
        "start_poses": to_C(start_X),
        "tau_positives": np.concatenate(positives) if positives else np.zeros(0),
        "tau_negatives": np.concatenate(negatives) if negatives else np.zeros(0),
        "view_scores": np.concatenate([v.scores for v in views]),
    }
    for k in GRAPH_KEYS:
        arrays[k] = getattr(graphs, k)
        arrays[f"goal_{k}"] = goal_arrays[k]
    picture_inputs = (pid, volume, surface, extractor, views, start_X, accepted)
    return arrays, summary, picture_inputs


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
def split_patients(
    patient_ids: list[str], test_patients: int, seed: int, test_ids=(), cohort=None
):
    """Patient-disjoint split: (train ids, test ids), test chosen by the seed, or
    ``test_ids`` when given (each must be among ``patient_ids``).

    The seed orders the whole ``cohort`` (default: ``patient_ids``), and the test
    patients are the first in that order that yield data (``patient_ids``): a
    patient that failed moves the choice on by one, instead of reshuffling it.
    """
    if test_ids:
        _check_named_patients(test_ids, patient_ids, "the patients that yield data")
        test_patients = len(test_ids)
    if test_patients >= len(patient_ids):
        raise DatasetError(
            f"--test-patients {test_patients} leaves no training patient "
            f"({len(patient_ids)} patients yield data)"
        )
    cohort = list(patient_ids if cohort is None else cohort)
    yielded = set(patient_ids)
    order = np.random.default_rng(seed).permutation(len(cohort))
    chosen = [cohort[i] for i in order if cohort[i] in yielded][:test_patients]
    test = sorted(test_ids or chosen)
    train = [p for p in patient_ids if p not in test]
    return train, test


def _check_named_patients(named, known: list[str], where: str) -> None:
    """DatasetError (one line) for the first of ``named`` not in ``known``."""
    unknown = [p for p in named if p not in known]
    if unknown:
        listed = ", ".join(known[:6]) + (", ..." if len(known) > 6 else "")
        raise DatasetError(
            f"test patient {unknown[0]} is not among {where} ({len(known)}: {listed})"
        )


def _safe_build_patient(task: PatientTask):
    """build_patient, with a patient's own failure returned instead of raised."""
    try:
        return build_patient(task)
    except PatientYieldsNothing as error:
        return {"patient": task.patient_id, "failed": " ".join(str(error).split())}
    except FileNotFoundError as error:  # an input gone since the cohort was listed
        return {
            "patient": task.patient_id,
            "failed": f"file not found: {error.filename or error}",
        }


def _ships_patient_input(field: str, value) -> bool:
    """Whether a PatientTask input is a file to ship: the label map only when it is
    a YAML path, not a name such as "cads" that a folder in the current directory
    may share."""
    return field != "label_map" or is_label_map_file(value)


# On Ray: a patient's label map, CT and body mask travel with its task; the part
# and pictures come back to the driver, which writes them; a part an earlier build
# left is reused without submitting the patient.
PATIENT_REMOTE_RUN = RemoteRun(
    inputs=("labels_path", "label_map", "ct_path", "body_path"),
    ships=_ships_patient_input,
    output="out_dir",
    reuse=reusable_part,
)


def build_dataset(
    cohort_dir: str | Path,
    out_dir: str | Path,
    config: DatasetConfig = DatasetConfig(),
    workers: int | None = None,
    label_map: str = "auto",
    cache_dir: str | None = None,
    progress: bool = True,
    ct_pattern: str | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    time_limit: float | None = None,
) -> dict:
    """Build the whole dataset (module docstring); returns summary.json's content.

    ``backend`` / ``ray_address``: where the patients are built
    (``sono_drake.parallel``); the outputs are the same on every backend.
    ``time_limit``: seconds one patient may take (None: no limit); a patient past
    it is a failed patient ("stopped at its time limit") and the build goes on.

    Raises DatasetError (one line) for an unusable cohort or output folder, or when
    no patient yields data; per-patient failures are listed in summary.json
    (``failed_patients``) and the build goes on without them.
    """
    from sono_drake.atomic import atomic_write_json, prepare_output_dir
    from sono_drake.data.store import write_dataset

    started = time.perf_counter()
    entries = discover_cohort(cohort_dir, label_map, ct_pattern)
    _check_named_patients(  # before building anything
        config.test_patient_ids, [e.patient_id for e in entries], "the cohort"
    )
    if config.test_patients >= len(entries):
        raise DatasetError(
            f"--test-patients {config.test_patients} leaves no training patient "
            f"(the cohort has {len(entries)})"
        )
    out_dir = prepare_output_dir(out_dir, "dataset folder")
    for marker in ("manifest.json", "summary.json"):
        (out_dir / marker).unlink(missing_ok=True)
    tasks = [
        PatientTask(
            e.patient_id,
            i,
            e.labels_path,
            e.label_map,
            str(out_dir),
            config,
            cache_dir,
            e.ct_path,
            e.body_path,
            e.ct_required,
        )
        for i, e in enumerate(entries)
    ]
    results = map_with_progress(
        _safe_build_patient,
        tasks,
        workers,
        desc="dataset",
        unit="patient",
        progress=progress,
        collect_failures=True,
        names=[task.patient_id for task in tasks],
        backend=backend,
        ray_address=ray_address,
        remote=PATIENT_REMOTE_RUN,
        time_limit=time_limit,
    )
    summaries, failed = [], []
    for task, result in zip(tasks, results, strict=True):
        if isinstance(result, TaskFailure):
            reason = result.reason
            if result.kind == "died":
                reason = "its worker process died (killed for memory?)"
            elif result.kind == "timed_out":
                reason = f"stopped at its time limit of {time_limit:g} s (--time-limit)"
            failed.append({"patient": task.patient_id, "reason": reason})
        elif "failed" in result:
            failed.append({"patient": task.patient_id, "reason": result["failed"]})
        else:
            summaries.append(result)
            for line in result.get("ignored_files", ()):
                print(
                    f"note: patient {task.patient_id}: left out {line}", file=sys.stderr
                )
    ids = [s["patient"] for s in summaries]
    if not ids:
        first = failed[0]["reason"] if failed else "no patient"
        raise DatasetError(f"no patient yields data ({len(failed)} failed; {first})")
    if config.test_patients >= len(ids):
        raise DatasetError(
            f"only {len(ids)} of {len(entries)} patients yield data: too few for "
            f"{config.test_patients} test patient(s) plus training "
            f"(first failure: {failed[0]['patient']}: {failed[0]['reason']})"
        )
    train_ids, test_ids = split_patients(
        ids,
        config.test_patients,
        config.seed,
        config.test_patient_ids,
        cohort=[e.patient_id for e in entries],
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
    # Terminal check, now that tau is known.
    schema = config.sensing.schema
    terminal_rejected = 0
    for pid in ids:
        keep = _terminal_keep(parts[pid], tau.tau, config, schema)
        terminal_rejected += int((~keep).sum())
        parts[pid] = _drop_trajectories(parts[pid], keep)
    # A patient left without trajectories fails alone (its views still count in
    # tau, which comes before the terminal check).
    empty = [p for p in ids if len(parts[p]["trajectories"]) == 0]
    for pid in empty:
        failed.append(
            {
                "patient": pid,
                "reason": f"every trajectory failed the terminal check (tau "
                f"{tau.tau:.3f})",
            }
        )
        del parts[pid]
    ids = [p for p in ids if p not in empty]
    train_ids = [p for p in train_ids if p not in empty]
    test_ids = [p for p in test_ids if p not in empty]
    summaries = [s for s in summaries if s["patient"] not in empty]
    if not train_ids or not test_ids:
        side = "training" if not train_ids else "test"
        raise DatasetError(
            f"no {side} patient is left: every trajectory of "
            f"{', '.join(empty)} failed the terminal check (tau {tau.tau:.3f})"
        )
    pruning = prune_relation_slots(
        [parts[p] for p in train_ids],
        schema,
        config.relation_min_frequency,
        config.relation_min_copresent,
    )
    # Where each patient's inputs are, so evaluation can re-sense at any pose.
    sources = {e.patient_id: source_record(e) for e in entries if e.patient_id in parts}
    counts = write_dataset(
        out_dir,
        parts,
        {"train": train_ids, "test": test_ids},
        config,
        tau,
        pruning,
        sources,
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
    rss = [s["peak_rss_mb"] for s in summaries if s.get("peak_rss_mb")]
    summary = {
        "patients": len(entries),
        "patients_with_data": len(ids),
        "failed_patients": failed,
        "split": {"train": train_ids, "test": test_ids},
        "target_views": int(sum(sum(s["target_views"].values()) for s in summaries)),
        "targets_with_fewer_views": short,
        "start_poses": int(sum(s["starts"] for s in summaries)),
        "trajectories": counts["trajectories"],
        "waypoints": counts["waypoints"],
        "samples": counts["samples"],
        **trajectory_statistics(parts, config),
        "rejected": rejected,
        "relation_slots": {
            "layout_size": pruning["layout_size"],
            "pruned": len(pruning["pruned"]),
        },
        "tau": tau.to_dict(),
        "peak_rss_mb": max(rss) if rss else None,
        "seconds": round(time.perf_counter() - started, 2),
        "per_patient": summaries,
    }
    atomic_write_json(out_dir / "summary.json", summary)
    return summary


def _terminal_keep(part: dict, tau: float, config: DatasetConfig, schema) -> np.ndarray:
    """(T,) bool: trajectories passing the terminal check (paths.terminal_ok)."""
    from sono_drake.trajectories.paths import terminal_ok

    organs = [str(o) for o in part["organs"]]
    node_of_organ = [schema.node_index(o) for o in organs]
    keep = np.zeros(len(part["trajectories"]), bool)
    for j, (offset, length, organ, *_) in enumerate(part["trajectories"]):
        rows = slice(offset, offset + length)
        present = part["presence"][rows, node_of_organ[organ]] > 0
        keep[j] = terminal_ok(part["goal_distance"][rows], present, tau, config.paths)
    return keep


def prune_relation_slots(
    train_parts: list[dict],
    schema,
    min_frequency: float,
    min_copresent: int,
) -> dict:
    """Relation slots kept for the model (rule in DatasetConfig), training data only.

    Returns {"layout_size", "pruned" (slot indices into the full layout), "rule",
    "frequency" (per slot, of the co-present waypoints)}.
    """
    triplets = np.array(schema.triplet_indices, dtype=np.int64).reshape(-1, 3)
    on = np.zeros(len(triplets))
    copresent = np.zeros(len(triplets))
    for part in train_parts:
        presence = part["presence"] > 0
        both = presence[:, triplets[:, 0]] & presence[:, triplets[:, 2]]
        copresent += both.sum(axis=0)
        on += ((part["relations"] > 0) & both).sum(axis=0)
    frequency = on / np.maximum(copresent, 1)
    keep = (copresent >= min_copresent) & (frequency >= min_frequency)
    return {
        "layout_size": int(len(triplets)),
        "pruned": np.flatnonzero(keep).tolist(),
        "rule": (
            f"slots whose relation holds in >= {100 * min_frequency:g}% of the "
            f"training waypoints where both nodes are present (over >= "
            f"{min_copresent} such waypoints)"
        ),
        "frequency": [round(float(f), 5) for f in frequency],
    }


def trajectory_statistics(parts: dict, config: DatasetConfig) -> dict:
    """Waypoints per trajectory, step sizes, and the travel a K-step future covers."""
    from sono_drake.trajectories.paths import step_sizes

    lengths, translations, rotations, travel = [], [], [], []
    K = config.future
    for part in parts.values():
        poses = part["poses"]
        for offset, length, *_ in part["trajectories"]:
            X = poses[offset : offset + length]
            lengths.append(length)
            dp, dr = step_sizes(X)
            translations.append(dp * 1e3)
            rotations.append(np.rad2deg(dr))
            if length > K:  # travel over every full K-step window
                cumulative = np.concatenate([[0.0], np.cumsum(dp * 1e3)])
                travel.append(cumulative[K:] - cumulative[:-K])
    lengths = np.asarray(lengths)
    translations = np.concatenate(translations)
    rotations = np.concatenate(rotations)
    travel = np.concatenate(travel) if travel else np.zeros(1)

    def stats(values):
        return {
            "mean": round(float(np.mean(values)), 3),
            "p95": round(float(np.percentile(values, 95)), 3),
        }

    return {
        "waypoints_per_trajectory": {
            "mean": round(float(lengths.mean()), 2),
            "median": float(np.median(lengths)),
            "max": int(lengths.max()),
        },
        "step_mm": stats(translations),
        "step_deg": stats(rotations),
        "future_travel_mm": {"mean": round(float(travel.mean()), 2), "k": K},
    }


def _drop_trajectories(part: dict, keep: np.ndarray) -> dict:
    """A part with only the kept trajectories (waypoints re-packed)."""
    if keep.all():
        return part
    trajectories = part["trajectories"]
    rows = [np.arange(o, o + n) for o, n, *_ in trajectories[keep]]
    index = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    new = dict(part)
    for key in ("poses", "q", "goal_distance", *GRAPH_KEYS):
        new[key] = part[key][index]
    lengths = trajectories[keep, 1]
    kept = trajectories[keep].copy()
    kept[:, 0] = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if len(lengths) else []
    new["trajectories"] = kept
    return new
