"""Scene-graph prediction accuracy on held-out patients (the paper's Table I).

Protocol (the definitions the paper leaves open are pinned here):

- Samples: the TEST split, conditioned on a gallbladder or pancreas goal set, with a
  full history (t >= H - 1) and 2K real futures (so every step n = 1..2K has a
  reference on the trajectory).
- Initial chunk: the model gets the reference history and the trajectory's action
  and predicts steps n = 1..K.  Recursive extension: one more chunk whose history is
  the latest H pairs INCLUDING the predictions (with H = K: the K predictions), whose
  current pose is the predicted X_{t+K}, and whose action comes from the last two
  predicted poses, A = X_{t+K-1}^-1 X_{t+K}; it predicts n = K+1..2K.
- A predicted graph: presence logit >= 0 (sigmoid >= 0.5), attributes and pair
  features as predicted (zero where a node is absent), a relation where its
  logit >= 0 and both of its
  nodes are predicted present; relations over the model's pruned slots (the
  checkpoint's pruning applied to the dataset's full layout).
- References: (a) ``predicted_pose``: the graph sensed from the patient's label map
  AT THE PREDICTED POSE (the paper's protocol), after projecting that pose onto the
  skin constraint (``trajectories.skin_poses.project_to_skin``: face centre on the
  skin within the abdomen window, beam within the dataset's tilt limit) when it has
  left it; (b) ``true_pose``: the trajectory's own graph at step t + n (pure graph
  prediction).
- Baseline ``copy_last``: the graph stays as last observed (the history's current
  graph), and the pose repeats the given action, X_t A^n (constant velocity); scored
  by the same references (its reference (a) is sensed at its own poses) and metrics.
- Metrics (``evaluation.metrics``), in %: node-visibility F1, relation F1 strict and
  co-visible, bbox mIoU, each with its standard error over samples; per test
  patient as well (the spread).

Outputs: prediction.json (predictor -> target -> initial|recursive -> n -> reference
-> metrics), prediction_per_patient.json, prediction.md (beside the paper's Table I)
and prediction.png (each metric vs n, model and copy-last, both references).  A
target without an eligible sample is left out of them (with a note); none at all
is refused.

Memory: the batches run patient by patient (ordered by their first sample's
patient; within a batch, patient by patient), with at most ``SCENES_KEPT``
patients' anatomy loaded, however many patients a batch spans (``--max-samples``
spread thin).  A patient is loaded once as a rule; only batches that each span
several patients and interleave (two targets) can make one load again.  Of each
batch only every sample's metric terms are kept
(``evaluation.metrics``: ``f1_terms``, ``miou_terms``), not its graphs.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from sono_drake.errors import SonoDrakeError

TARGETS = ("gallbladder", "pancreas")
PREDICTORS = ("model", "copy_last")
REFERENCES = ("predicted_pose", "true_pose")
INITIAL_STEPS = (1, 3, 5, 10)
# What evaluate_prediction writes (prediction.json last).
PREDICTION_OUTPUTS = (
    "prediction.json",
    "prediction_per_patient.json",
    "prediction.md",
    "prediction.png",
)
METRIC_KEYS = ("node_f1", "relation_f1_strict", "relation_f1_covisible", "bbox_miou")
# Test patients' scenes held at once (module docstring, "Memory").
SCENES_KEPT = 2

# Paper Table I (held-out CADS cases): n -> (node F1, relation F1, bbox mIoU), %,
# for its chunks of PAPER_FUTURE steps (n 1-10 the first chunk, 11-20 the next).
PAPER_FUTURE = 10
PAPER_TABLE_I = {
    "gallbladder": {
        1: (88.74, 94.45, 39.92),
        3: (87.69, 94.35, 38.95),
        5: (86.95, 94.20, 38.34),
        10: (84.84, 93.80, 36.09),
        11: (84.21, 94.14, 34.39),
        13: (84.10, 94.16, 33.57),
        15: (83.94, 94.12, 32.92),
        20: (82.70, 93.59, 31.58),
    },
    "pancreas": {
        1: (93.13, 94.89, 42.44),
        3: (92.33, 94.77, 41.13),
        5: (91.42, 94.67, 39.79),
        10: (89.97, 94.69, 38.87),
        11: (89.21, 94.26, 37.00),
        13: (89.07, 94.19, 35.60),
        15: (88.57, 94.28, 34.60),
        20: (87.50, 94.19, 34.09),
    },
}


class PredictionEvalError(SonoDrakeError):
    """The prediction evaluation cannot run on these inputs (one line)."""


# ---- predictions ----------------------------------------------------------------
def model_predictions(model, batch: dict, chunks: int = 2) -> dict:
    """The model's predictions for n = 1..chunks K (learning.rollout), as numpy:
    presence (B, S, N) bool, attributes (B, S, N, A), relations (B, S, R) bool (the
    model's slots), poses (B, S, 4, 4) in the batch's frame."""
    from sono_drake.learning.rollout import rollout

    parts = rollout(model, batch, chunks)
    return _as_numpy({k: torch.cat([p[k] for p in parts], 1) for k in parts[0]})


def copy_last_predictions(batch: dict, steps: int) -> dict:
    """The copy-last baseline for n = 1..steps (learning.rollout.copy_last)."""
    from sono_drake.learning.rollout import copy_last

    return _as_numpy(copy_last(batch, steps))


def _as_numpy(graphs: dict) -> dict:
    return {
        "presence": graphs["presence"].numpy() > 0.5,
        "attributes": graphs["attributes"].float().numpy(),
        "relations": graphs["relations"].numpy() > 0.5,
        "poses": graphs["poses"].double().numpy(),
    }


# ---- evaluation -----------------------------------------------------------------
def eligible_samples(split, history: int, future: int, organ: int) -> np.ndarray:
    """Sample indices with a full history and 2K real futures, for one organ."""
    samples = np.asarray(split.samples)
    rows = np.asarray(split.trajectories)[samples[:, 0]]
    t, length = samples[:, 1], rows[:, 1]
    ok = (t >= history - 1) & (t + 2 * future <= length - 1) & (rows[:, 3] == organ)
    return np.flatnonzero(ok)


def evaluate_prediction(
    checkpoint: str | Path,
    dataset: str | Path,
    out_dir: str | Path,
    threads: int | None = None,
    batch_size: int = 128,
    max_samples: int | None = None,
    seed: int = 0,
    cache_dir: str | None = None,
    progress: bool = True,
) -> dict:
    """Run the protocol (module docstring); writes the outputs, returns the JSON."""
    from tqdm import tqdm

    from sono_drake.atomic import (
        atomic_write_json,
        prepare_output_dir,
        remove_earlier_outputs,
    )
    from sono_drake.data.store import DatasetSplit, dataset_sensing, read_manifest
    from sono_drake.data.torch_dataset import SGPoseDataset
    from sono_drake.learning.checkpoint import check_compatible, load_checkpoint
    from sono_drake.learning.dataset import model_batch

    started = time.perf_counter()
    if threads:
        torch.set_num_threads(int(threads))
    manifest = read_manifest(dataset)
    model, info = load_checkpoint(checkpoint)
    check_compatible(
        info, manifest["sensing"], manifest.get("format"), f"dataset {dataset}"
    )
    sensing = dataset_sensing(manifest)
    schema = sensing.schema
    slots = list(model.relation_slots)
    history, future = int(manifest["history"]), int(manifest["future"])
    if history != model.config.history or future != model.config.future:
        raise PredictionEvalError(
            f"dataset H/K {history}/{future} differ from the model's "
            f"{model.config.history}/{model.config.future}"
        )
    steps = 2 * future
    test = DatasetSplit(Path(dataset), "test")
    torch_dataset = SGPoseDataset(dataset, "test")
    patients = manifest["splits"]["test"]["patients"]
    sources = manifest.get("patients", {})
    missing = [p for p in patients if p not in sources]
    if missing:
        raise PredictionEvalError(
            f"the dataset manifest does not record where patient {missing[0]}'s "
            "label map is; rebuild it with this version"
        )
    # Every test patient's files are read later, at the predicted poses: a moved
    # cohort is refused now, not after the model's predictions.
    for p in patients:
        for kind in ("labels", "ct", "body", "label_map"):
            path = sources[p].get(kind)
            if kind == "label_map" and Path(str(path)).suffix.lower() not in (
                ".yaml",
                ".yml",
            ):
                continue  # a shipped map's name
            if path and not Path(path).exists():
                raise PredictionEvalError(
                    f"test patient {p}'s {kind} file {path} (recorded in the "
                    "dataset manifest) does not exist: was the cohort moved?"
                )
    X_CB = np.asarray(test.patient_X_CB)
    tilt_limit = np.deg2rad(manifest["config"]["paths"]["max_tilt_deg"])
    targets = [t for t in TARGETS if t in manifest["targets"]]
    if not targets:
        raise PredictionEvalError("the dataset has neither gallbladder nor pancreas")
    bbox = [
        schema.attribute_names.index(k)
        for k in ("bbox_u", "bbox_v", "bbox_w", "bbox_h")
    ]
    rng = np.random.default_rng(seed)
    # Loaded on demand, a few at a time (module docstring): memory does not grow
    # with the number of test patients.
    scenes = _SceneCache(SCENES_KEPT)
    from sono_drake.evaluation.metrics import relation_slot_nodes

    slot_nodes = relation_slot_nodes(schema, slots)
    sample_patients = np.asarray(test.trajectories)[np.asarray(test.samples)[:, 0], 2]
    # (first sample's patient, target index, batch number, target, sample indices)
    jobs = []
    left_out: dict = {}  # target -> why it has no samples
    for t, target in enumerate(targets):
        organ = manifest["targets"].index(target)
        indices = eligible_samples(test, history, future, organ)
        if max_samples is not None and len(indices) > max_samples:
            indices = np.sort(rng.choice(indices, max_samples, replace=False))
        if len(indices) == 0:
            # That target's tables are left out; the others are evaluated.
            left_out[target] = (
                f"no {target} test sample has a full history and {steps} futures "
                f"(a trajectory of {history - 1 + steps + 1} waypoints or more)"
            )
            print(f"note: {left_out[target]}; {target} is left out", file=sys.stderr)
            continue
        for b, start in enumerate(range(0, len(indices), batch_size)):
            chunk = indices[start : start + batch_size]
            jobs.append((int(sample_patients[chunk[0]]), t, b, target, chunk))
    if len(left_out) == len(targets):
        raise PredictionEvalError("; ".join(left_out.values()))
    targets = [t for t in targets if t not in left_out]
    # After every refusal: a refused run leaves the earlier run's files whole.
    out_dir = prepare_output_dir(out_dir, "output folder")
    remove_earlier_outputs(out_dir, PREDICTION_OUTPUTS)
    # Patient by patient; each batch's terms are put back in batch order, so the
    # sums (and the files) do not depend on this order.
    jobs.sort(key=lambda job: job[:3])
    # Per (predictor, target, reference): each batch's metric terms per step and
    # its samples' patients, by batch number.
    collected = {
        (p, target, r): {} for p in PREDICTORS for target in targets for r in REFERENCES
    }
    reported = [
        n
        for n in range(1, steps + 1)
        if n > future or n in INITIAL_STEPS  # the initial chunk's reported steps
    ]
    bar = tqdm(
        total=sum(len(job[-1]) for job in jobs),
        desc="eval",
        unit="sample",
        disable=not progress,
    )
    for _, _, b, target, chunk in jobs:
        raw = torch_dataset.get_batch(chunk)
        batch = model_batch(raw, slots)
        predictions = {
            "model": model_predictions(model, batch, chunks=2),
            "copy_last": copy_last_predictions(batch, steps),
        }
        samples = np.asarray(test.samples)[chunk]
        rows = np.asarray(test.trajectories)[samples[:, 0]]
        waypoint = (
            rows[:, 0][:, None] + samples[:, 1][:, None] + np.arange(1, steps + 1)
        )
        true_ref = {
            "presence": np.asarray(test.presence)[waypoint] > 0,
            "attributes": np.asarray(test.attributes)[waypoint],
            "relations": np.asarray(test.relations)[waypoint][..., slots] > 0,
        }
        patient = rows[:, 2]
        # Every predictor's poses sensed patient by patient: one scene at a time.
        all_sensed = _sense_at(
            [predicted["poses"] for predicted in predictions.values()],
            patient,
            X_CB,
            scenes,
            patients,
            sources,
            sensing,
            tilt_limit,
            cache_dir,
        )
        for (name, predicted), sensed in zip(
            predictions.items(), all_sensed, strict=True
        ):
            sensed["relations"] = sensed["relations"][..., slots]
            for reference, ref in (("predicted_pose", sensed), ("true_pose", true_ref)):
                terms = {
                    n: _metric_terms(predicted, ref, n - 1, slot_nodes, bbox)
                    for n in reported
                }
                collected[(name, target, reference)][b] = (terms, patient)
        bar.update(len(chunk))
    bar.close()
    scenes.clear()

    result, per_patient = {}, {}
    for predictor in PREDICTORS:
        result[predictor], per_patient[predictor] = {}, {}
        for target in targets:
            result[predictor][target] = {"initial": {}, "recursive": {}}
            per_patient[predictor][target] = {}
            for reference in REFERENCES:
                batches = collected[(predictor, target, reference)]
                order = sorted(batches)
                patient = np.concatenate([batches[b][1] for b in order])
                for n in reported:
                    phase = "initial" if n <= future else "recursive"
                    terms = {
                        key: tuple(
                            np.concatenate([batches[b][0][n][key][i] for b in order])
                            for i in range(len(batches[order[0]][0][n][key]))
                        )
                        for key in METRIC_KEYS
                    }
                    result[predictor][target][phase].setdefault(str(n), {})[
                        reference
                    ] = _metrics_from_terms(terms)
                    spread = {}
                    for p in np.unique(patient):
                        mine = patient == p
                        spread[patients[int(p)]] = _metrics_from_terms(
                            {k: tuple(a[mine] for a in v) for k, v in terms.items()}
                        )
                    per_patient[predictor][target].setdefault(str(n), {})[reference] = (
                        spread
                    )
    # prediction.json last: it marks a complete evaluation.
    atomic_write_json(out_dir / "prediction_per_patient.json", per_patient)
    _write_markdown(
        out_dir / "prediction.md",
        result,
        per_patient,
        targets,
        future,
        info,
        time.perf_counter() - started,
        left_out,
    )
    _write_plot(out_dir / "prediction.png", result, targets, future)
    atomic_write_json(out_dir / "prediction.json", result)
    return result


def _sense_at(
    poses_C, patient, X_CB, scenes, patients, sources, sensing, tilt_limit, cache_dir
):
    """Graphs sensed at predicted poses, per sample's patient: one dict of
    (B, S, ...) arrays for each (B, S, 4, 4) array of poses in C in ``poses_C``.
    The patients are the outer loop, so a batch loads each patient's scene once."""
    N = sensing.schema.num_nodes
    outs = []
    for poses in poses_C:
        B, S = poses.shape[:2]
        outs.append(
            {
                "presence": np.zeros((B, S, N), bool),
                "attributes": np.zeros(
                    (B, S, N, sensing.schema.num_attributes), np.float32
                ),
                "relations": np.zeros((B, S, sensing.schema.num_relations), bool),
            }
        )
    for p in np.unique(patient):
        p = int(p)
        if p not in scenes:
            from sono_drake.planning.kinematic_env import PatientScene

            try:
                scenes[p] = PatientScene.from_record(
                    sources[patients[p]], sensing, X_CB[p], tilt_limit, cache_dir
                )
            except (SonoDrakeError, ValueError, OSError) as error:
                # A file that became unreadable since the pre-check: its patient.
                raise PredictionEvalError(
                    f"test patient {patients[p]}: {error}"
                ) from error
        scene = scenes[p]
        mine = np.flatnonzero(patient == p)
        for poses, out in zip(poses_C, outs, strict=True):
            S = poses.shape[1]
            X_BP = np.linalg.inv(X_CB[p]) @ poses[mine].reshape(-1, 4, 4)
            # The reference graph at the predicted pose, projected onto the skin.
            graphs = scene.sense(scene.project(X_BP))
            out["presence"][mine] = (graphs.presence > 0).reshape(len(mine), S, N)
            out["attributes"][mine] = graphs.attributes.reshape(len(mine), S, N, -1)
            out["relations"][mine] = (graphs.relations > 0).reshape(len(mine), S, -1)
    return outs


class _SceneCache:
    """Patient index -> PatientScene, the latest ``capacity`` used (least recently
    used dropped first)."""

    def __init__(self, capacity: int):
        self.capacity = max(int(capacity), 1)
        self._scenes: dict = {}

    def __contains__(self, patient) -> bool:
        return patient in self._scenes

    def __getitem__(self, patient):
        scene = self._scenes.pop(patient)
        self._scenes[patient] = scene  # now the most recently used
        return scene

    def __setitem__(self, patient, scene) -> None:
        self._scenes.pop(patient, None)
        while len(self._scenes) >= self.capacity:
            self._scenes.pop(next(iter(self._scenes)))
        self._scenes[patient] = scene

    def __len__(self) -> int:
        return len(self._scenes)

    def clear(self) -> None:
        self._scenes.clear()


def _metric_terms(pred, ref, j, slot_nodes, bbox) -> dict:
    """Each sample's terms of the four metrics at step index j (``metrics``'s
    ``f1_terms`` / ``miou_terms``): all the evaluation keeps of a batch."""
    from sono_drake.evaluation.metrics import covisible_slots, f1_terms, miou_terms

    pp, rp = pred["presence"][:, j], ref["presence"][:, j]
    pr, rr = pred["relations"][:, j], ref["relations"][:, j]
    return {
        "node_f1": f1_terms(pp, rp),
        "relation_f1_strict": f1_terms(pr, rr),
        "relation_f1_covisible": f1_terms(pr, rr, covisible_slots(pp, rp, slot_nodes)),
        "bbox_miou": miou_terms(
            pred["attributes"][:, j][..., bbox],
            ref["attributes"][:, j][..., bbox],
            pp,
            rp,
        ),
    }


def _metrics_from_terms(terms: dict) -> dict:
    """The report's entry {metric, metric_se, n} (in %) from concatenated terms."""
    from sono_drake.evaluation.metrics import f1_from_terms, ratio_metric

    metrics = {
        key: (ratio_metric(*value) if key == "bbox_miou" else f1_from_terms(*value))
        for key, value in terms.items()
    }
    out = {}
    for key, metric in metrics.items():
        out[key] = round(100 * metric.value, 3) if np.isfinite(metric.value) else None
    for key, metric in metrics.items():
        out[f"{key}_se"] = (
            round(100 * metric.standard_error, 3)
            if np.isfinite(metric.standard_error)
            else None
        )
    out["n"] = int(len(terms["node_f1"][0]))
    return out


# ---- reports --------------------------------------------------------------------
def _fmt(entry: dict, key: str) -> str:
    value, se = entry.get(key), entry.get(f"{key}_se")
    if value is None:
        return "-"
    return f"{value:.1f} ± {se:.1f}" if se is not None else f"{value:.1f}"


def finetune_summary(provenance: dict) -> str:
    """The report's words for a checkpoint's rollout fine-tunes: " + a rollout
    fine-tune of C chunks, S steps" per fine-tune, oldest first (each record keeps
    the one it started from under "after")."""
    chain, record = [], provenance.get("rollout_finetune")
    while isinstance(record, dict) and len(chain) < 32:
        chain.insert(0, record)
        record = record.get("after")
    return "".join(
        f" + a rollout fine-tune of {r.get('chunks', '?')} chunks, "
        f"{r.get('steps', '?')} steps"
        for r in chain
    )


def _count(value) -> str:
    """A parameter count with thousands separators ('?' when not recorded)."""
    return f"{value:,}" if isinstance(value, int) else "?"


def table_steps(future: int) -> list[int]:
    """prediction.md's steps n: 1, 3, 5 and 10 of each chunk of K = ``future``
    steps, those that lie in it (K = 5: 1, 3, 5, then 6, 8, 10)."""
    steps = [k for k in (1, 3, 5, 10) if k <= future]
    return steps + [future + k for k in steps]


def paper_rows(target: str, future: int) -> dict:
    """The paper's Table I rows for ``target``, by step n, where our chunks are
    the paper's (K = PAPER_FUTURE); none beside a model with other chunks, whose
    step n is another point of its rollout."""
    return PAPER_TABLE_I.get(target, {}) if future == PAPER_FUTURE else {}


def _write_markdown(
    path, result, per_patient, targets, future, info, seconds, left_out=None
) -> None:
    from sono_drake.atomic import atomic_write_text

    rows_n = table_steps(future)
    provenance = info.get("provenance", {})
    tuned = finetune_summary(provenance)
    lines = [
        "# Scene-graph prediction (paper Table I protocol)",
        "",
        f"Checkpoint: {_count(info.get('parameters'))} parameters (d_model "
        f"{info['model_config'].get('d_model', '?')}, trained "
        f"{provenance.get('epochs', '?')} epochs{tuned}). "
        f"Evaluated in {seconds:.0f} s. Values in %, mean ± standard error over "
        "samples. Relation F1 is reported strict (every pruned slot) and "
        "co-visible (slots whose two nodes are present in both graphs); the paper "
        "does not define its variant, so both sit beside its single column.",
        "",
    ]
    for reason in (left_out or {}).values():
        lines += [f"Left out: {reason}.", ""]
    for reference, title in (
        (
            "predicted_pose",
            "Reference (a): sensed at the predicted pose (the paper's protocol)",
        ),
        ("true_pose", "Reference (b): the trajectory's graph at the true pose"),
    ):
        lines += [f"## {title}", ""]
        for target in targets:
            lines += [
                f"### {target}",
                "",
                "| stage | k | n | predictor | node F1 | relation F1 strict | "
                "relation F1 co-visible | bbox mIoU |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for n in rows_n:
                phase = "initial" if n <= future else "recursive"
                k = n if n <= future else n - future
                for predictor in PREDICTORS:
                    entry = (
                        result[predictor][target][phase].get(str(n), {}).get(reference)
                    )
                    if entry is None:
                        continue
                    cells = " | ".join(_fmt(entry, key) for key in METRIC_KEYS)
                    lines.append(f"| {phase} | {k} | {n} | {predictor} | {cells} |")
                paper = paper_rows(target, future).get(n)
                if paper and reference == "predicted_pose":
                    lines.append(
                        f"| {phase} | {k} | {n} | paper (CADS) | {paper[0]:.1f} | "
                        f"{paper[1]:.1f} | {paper[1]:.1f} | {paper[2]:.1f} |"
                    )
            lines.append("")
    # Spread over test patients at the last step, reference (a).
    last = str(2 * future)
    lines += [f"## Spread over test patients (n = {last}, reference (a), model)", ""]
    for target in targets:
        spread = per_patient["model"][target].get(last, {}).get("predicted_pose", {})
        for patient, entry in spread.items():
            lines.append(
                f"- {target} {patient}: node F1 {_fmt(entry, 'node_f1')}, relation F1 "
                f"strict {_fmt(entry, 'relation_f1_strict')}, co-visible "
                f"{_fmt(entry, 'relation_f1_covisible')}, bbox mIoU "
                f"{_fmt(entry, 'bbox_miou')} ({entry['n']} samples)"
            )
    atomic_write_text(path, "\n".join(lines) + "\n")


def _write_plot(path, result, targets, future) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sono_drake.atomic import atomic_write

    names = {
        "node_f1": "node-visibility F1 (%)",
        "relation_f1_strict": "relation F1 strict (%)",
        "relation_f1_covisible": "relation F1 co-visible (%)",
        "bbox_miou": "bbox mIoU (%)",
    }
    fig, axes = plt.subplots(
        len(targets),
        len(METRIC_KEYS),
        figsize=(4.2 * len(METRIC_KEYS), 3.4 * len(targets)),
        squeeze=False,
    )
    styles = {
        ("model", "predicted_pose"): dict(color="#1f77b4", ls="-", marker="o"),
        ("model", "true_pose"): dict(color="#1f77b4", ls="--", marker="."),
        ("copy_last", "predicted_pose"): dict(color="#7f7f7f", ls="-", marker="s"),
        ("copy_last", "true_pose"): dict(color="#7f7f7f", ls="--", marker="."),
    }
    for row, target in enumerate(targets):
        for col, key in enumerate(METRIC_KEYS):
            ax = axes[row, col]
            for (predictor, reference), style in styles.items():
                ns, values = [], []
                for phase in ("initial", "recursive"):
                    for n, entry in sorted(
                        result[predictor][target][phase].items(),
                        key=lambda x: int(x[0]),
                    ):
                        value = entry.get(reference, {}).get(key)
                        if value is not None:
                            ns.append(int(n))
                            values.append(value)
                ax.plot(ns, values, label=f"{predictor} ({reference})", **style)
            paper = paper_rows(target, future)
            column = {
                "node_f1": 0,
                "relation_f1_strict": 1,
                "relation_f1_covisible": 1,
                "bbox_miou": 2,
            }[key]
            if paper:
                ax.plot(
                    sorted(paper),
                    [paper[n][column] for n in sorted(paper)],
                    "k*",
                    label="paper (CADS)",
                )
            ax.axvline(future + 0.5, color="#bbbbbb", lw=0.8)
            ax.set_title(f"{target}: {names[key]}", fontsize=10)
            ax.set_xlabel("prediction step n")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    finally:
        plt.close(fig)
