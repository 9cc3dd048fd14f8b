"""Rollout fine-tuning: teach a trained world model to continue from its own output.

The planner feeds the model its own predictions from the second chunk of a branch
on; ordinary training never does (every sample's history is observed).  Here each
sample carries ``chunks`` x K future steps and the model is run chunk after chunk
as the planner runs it (``learning.rollout``):

- chunk c + 1 is conditioned on the model's own decoded chunk c: history = the
  latest H graphs and poses including the K predicted ones, action = the motion
  between the last two predicted poses; no gradient flows through that input;
- chunk c + 1 is scored against the ground truth cK..(c + 1)K - 1 steps ahead,
  with its pose targets taken relative to the model's OWN predicted pose, so a
  chunk that drifted off the trajectory (and off the skin) is taught to come back;
- loss = the sum of the chunks' world-model losses (the training loss, with the
  checkpoint's relation positive weight);
- optionally (``FinetuneConfig.history_noise``) the observed history of chunk 1
  is corrupted by the evaluation's perception-noise model
  (``planning.observation_noise``) at a level drawn per sample, so the model
  learns the true future from noisy observations (goals and targets exact).

Only the dataset's training split is read.  The result is a complete checkpoint
folder: the input's records, with the fine-tune added to its provenance
(``provenance.rollout_finetune``), plus finetune_log.csv / finetune_log.json /
loss_chunks.png (named apart from the base training's log.csv / log.json, which
the shipped checkpoint folder keeps beside them).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from sono_drake.atomic import atomic_write, atomic_write_csv, atomic_write_json
from sono_drake.data.torch_dataset import SGPoseDataset
from sono_drake.errors import SonoDrakeError
from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.learning.checkpoint import (
    check_compatible,
    git_revision,
    load_checkpoint,
    save_checkpoint,
    shipped_checkpoint_dir,
)
from sono_drake.learning.config import LossConfig
from sono_drake.learning.dataset import (
    dataset_format,
    model_batch,
    relation_slots_from_manifest,
    sensing_from_manifest,
)
from sono_drake.learning.losses import world_model_loss
from sono_drake.learning.rollout import advance, decode_graphs
from sono_drake.planning.observation_noise import corrupt
from sono_drake.planning.patient_setup import navigation_record
from sono_drake.planning.prior_bank import write_checkpoint_bank

SCHEDULES = ("constant", "cosine")


class FinetuneError(SonoDrakeError, ValueError):
    """Bad fine-tune settings or inputs (one line)."""


@dataclass(frozen=True)
class FinetuneConfig:
    """Settings of a rollout fine-tune (stored in the checkpoint's provenance)."""

    # The recipe of the shipped checkpoint's first fine-tune; its second ran the
    # same at learning_rate 1e-4, seed 1 (docs/results/navigation_rollout_finetune.md).
    steps: int = 3000
    chunks: int = 4
    batch_size: int = 64
    learning_rate: float = 2e-4
    schedule: str = "cosine"  # constant | cosine (decay to 0 over the steps)
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 50
    # Perception noise on the observed history (planning/observation_noise.py):
    # each sample draws its level P uniformly in [0, history_noise] and every
    # history graph gets that noise; goals and targets stay exact.  0: none.
    history_noise: float = 0.0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise FinetuneError(
                    f"FinetuneConfig.{name} must be >= 1, got {getattr(self, name)}"
                )
        if self.chunks < 2:
            raise FinetuneError(
                "FinetuneConfig.chunks must be >= 2 (one chunk is ordinary "
                f"training), got {self.chunks}"
            )
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise FinetuneError(
                "FinetuneConfig.learning_rate must be finite and > 0, got "
                f"{self.learning_rate}"
            )
        if self.seed < 0:
            raise FinetuneError(f"FinetuneConfig.seed must be >= 0, got {self.seed}")
        if not 0.0 <= self.history_noise <= 1.0:
            raise FinetuneError(
                "FinetuneConfig.history_noise must lie in [0, 1], got "
                f"{self.history_noise}"
            )
        if self.schedule not in SCHEDULES:
            raise FinetuneError(
                f"FinetuneConfig.schedule {self.schedule!r} is not one of "
                f"{', '.join(SCHEDULES)}"
            )

    def learning_rate_at(self, step: int) -> float:
        if self.schedule == "cosine":
            return self.learning_rate * 0.5 * (1 + np.cos(np.pi * step / self.steps))
        return self.learning_rate


def split_chunks(batch: dict, K: int, chunks: int) -> tuple[dict, list[dict]]:
    """(chunk-1 batch, ground truth of chunks 2..n) of a batch with n K futures."""
    first, truths = dict(batch), [{} for _ in range(chunks - 1)]
    for key, value in batch.items():
        if key.startswith("future_"):
            first[key] = value[:, :K]
            for c, truth in enumerate(truths, 1):
                truth[key] = value[:, c * K : (c + 1) * K]
    return first, truths


def noisy_history(
    batch: dict, schema, history_noise: float, rng: np.random.Generator
) -> dict:
    """``batch`` (a dataset batch, full relation layout) with each sample's history
    graphs corrupted by the observation-noise model at a level P drawn uniformly in
    [0, history_noise] for that sample (``FinetuneConfig.history_noise``)."""
    if history_noise == 0.0:
        return batch
    keys = [f"history_{k}" for k in GRAPH_KEYS]
    out = dict(batch)
    noisy = {key: batch[key].numpy().copy() for key in keys}
    levels = rng.uniform(0.0, history_noise, len(batch[keys[0]]))
    for i, P in enumerate(levels):
        graphs = corrupt(
            GraphBatch(*(noisy[key][i] for key in keys), schema=schema), float(P), rng
        )
        for key in keys:
            noisy[key][i] = getattr(graphs, key.removeprefix("history_"))
    out.update({key: torch.from_numpy(value) for key, value in noisy.items()})
    return out


def next_chunk(model, previous: dict, output: dict, truth: dict) -> dict:
    """The batch of the chunk after ``previous``: its own decoded output as history.

    ``truth`` holds the next chunk's future_* ground truth (absolute poses in
    ``future_poses``); its pose targets become relative to the model's own
    predicted pose.
    """
    with torch.no_grad():
        graphs = decode_graphs(
            output, model.graph_encoder.pair_nodes, model.relation_nodes
        )
        future = previous["current_pose"][:, None] @ output["delta"]  # (B, K, 4, 4)
        history, poses, mask, current, action = advance(
            {k: previous[f"history_{k}"].float() for k in GRAPH_KEYS},
            previous["history_poses"],
            previous["history_mask"].bool(),
            graphs,
            future,
        )
    batch = dict(previous)
    batch.update({f"history_{k}": v for k, v in history.items()})
    batch.update(history_poses=poses, history_mask=mask, current_pose=current)
    batch["action"] = action
    batch.update(truth)
    batch["future_delta"] = torch.linalg.inv(current)[:, None] @ truth["future_poses"]
    return batch


def rollout_losses(
    model, batch: dict, chunks: int, loss_config: LossConfig, pos_weight: float = 1.0
) -> list[torch.Tensor]:
    """Each chunk's world-model loss of one (chunks x K)-future batch."""
    K = model.config.future
    first, truths = split_chunks(batch, K, chunks)
    output = model(first)
    losses = [world_model_loss(output, first, model, loss_config, pos_weight)[0]]
    previous = first
    for truth in truths:
        previous = next_chunk(model, previous, output, truth)
        output = model(previous)
        losses.append(
            world_model_loss(output, previous, model, loss_config, pos_weight)[0]
        )
    return losses


def _write_logs(out: Path, rows: list[dict], header: dict) -> None:
    columns = list(rows[0])
    atomic_write_csv(out / "finetune_log.csv", rows)
    atomic_write_json(out / "finetune_log.json", {**header, "steps": rows})

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chunk_columns = [c for c in columns if c.startswith("chunk_")]
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=100)
    steps = [row["step"] for row in rows]
    for column in chunk_columns:
        ax.plot(steps, [row[column] for row in rows], label=column.replace("_", " "))
    ax.set_xlabel("step")
    ax.set_ylabel("loss (mean since last point)")
    ax.set_title("rollout fine-tune: loss of each chunk")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    atomic_write(out / "loss_chunks.png", lambda tmp: fig.savefig(tmp))
    plt.close(fig)


def _check_out_is_free(out: Path) -> None:
    """Refuse an --out holding another kind of run: a training run's folder (its
    state would resume over the fine-tuned weights) or a checkpoint that is no
    fine-tune (a trained or shipped model).  An earlier fine-tune's folder is
    replaced."""
    if any(out.glob("train_state.*")):
        raise FinetuneError(
            f"--out {out} holds a training run (train_state.*); write the fine-tune "
            "elsewhere"
        )
    info_path = out / "model.json"
    if info_path.is_file():
        try:
            provenance = json.loads(info_path.read_text()).get("provenance") or {}
        except (OSError, ValueError, AttributeError):
            provenance = {}
        if not (isinstance(provenance, dict) and "rollout_finetune" in provenance):
            raise FinetuneError(
                f"--out {out} holds a checkpoint that is not a fine-tune; write the "
                "fine-tune elsewhere"
            )


def finetune_rollout(
    checkpoint: str | Path,
    dataset_dir: str | Path,
    out_dir: str | Path,
    config: FinetuneConfig = FinetuneConfig(),
    threads: int | None = None,
    progress: bool = True,
) -> dict:
    """Fine-tune ``checkpoint`` on ``dataset_dir``'s training split into ``out_dir``.

    Returns the last log row.  Same inputs, settings, seed and thread count ->
    the same weights.  Nothing is written into ``out_dir`` until the end; an
    interrupted run leaves it as it was.
    """
    from tqdm import tqdm

    checkpoint, dataset_dir, out = Path(checkpoint), Path(dataset_dir), Path(out_dir)
    if out.resolve() == checkpoint.resolve():
        raise FinetuneError(
            f"--out {out} is the input checkpoint; write the fine-tune elsewhere"
        )
    if out.resolve() == shipped_checkpoint_dir().resolve():
        # A fine-tune itself, so _check_out_is_free would let it be replaced:
        # the default model of run, trials and both evaluations.
        raise FinetuneError(
            f"--out {out} is the shipped checkpoint; write the fine-tune elsewhere"
        )
    _check_out_is_free(out)
    if threads is not None:
        if threads < 1:
            raise FinetuneError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    # The history noise's own stream: the samples drawn do not depend on it.
    noise_rng = np.random.default_rng([config.seed, 1])
    model, info = load_checkpoint(checkpoint)
    K = model.config.future
    try:
        dataset = SGPoseDataset(dataset_dir, "train", future=config.chunks * K)
    except (FileNotFoundError, ValueError) as error:
        raise FinetuneError(str(error)) from None
    manifest = dataset.manifest
    check_compatible(
        info,
        sensing_from_manifest(manifest),
        dataset_format(manifest),
        str(dataset_dir),
    )
    if dataset.history != model.config.history:
        raise FinetuneError(
            f"{dataset_dir} has history {dataset.history}, the checkpoint "
            f"{model.config.history}"
        )
    # Another build of the cohort (another split) passes the checks above.  Its
    # training patients must not include those the checkpoint is tested on, nor
    # its test patients (which the fine-tune's record names for every later
    # evaluation and trial) those the checkpoint was trained on: either way the
    # fine-tune would be evaluated on seen anatomy.
    navigation = (info.get("provenance") or {}).get("navigation") or {}
    words = {"train": "training", "test": "test"}
    for split, recorded in (("train", "test"), ("test", "train")):
        seen = sorted(
            set(navigation.get(f"{recorded}_patients") or ())
            & set(manifest["splits"][split]["patients"])
        )
        if seen:
            named = ", ".join(seen[:4]) + (", ..." if len(seen) > 4 else "")
            raise FinetuneError(
                f"{dataset_dir}'s {words[split]} split holds {len(seen)} of the "
                f"checkpoint's {words[recorded]} patients ({named}): fine-tune on "
                "the dataset the checkpoint was trained on"
            )
    pruned = relation_slots_from_manifest(manifest)["pruned"]
    if list(pruned) != list(model.relation_slots):
        raise FinetuneError(
            f"{dataset_dir} keeps other relation slots than the checkpoint was "
            "trained with: fine-tune on the checkpoint's dataset"
        )
    samples = len(dataset)
    if samples < config.batch_size:
        raise FinetuneError(
            f"{samples} training samples cannot fill one batch of {config.batch_size}"
        )
    slots = list(model.relation_slots)
    loss_config = LossConfig(**(info.get("train_config") or {}).get("loss", {}))
    pos_weight = float(info.get("provenance", {}).get("relation_pos_weight", 1.0))
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    print(
        f"rollout fine-tune of {checkpoint}: {config.chunks} chunks of {K} steps, "
        f"{config.steps} steps of {config.batch_size} from {samples} training "
        f"samples, learning rate {config.learning_rate:g} ({config.schedule})"
    )
    model.train()
    started = time.perf_counter()
    rows: list[dict] = []
    sums = np.zeros(config.chunks)
    counted = 0
    bar = tqdm(range(config.steps), desc="fine-tune", disable=not progress)
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = config.learning_rate_at(step)
        index = np.sort(rng.choice(samples, config.batch_size, replace=False))
        batch = dataset.get_batch(index)
        batch = noisy_history(batch, model.schema, config.history_noise, noise_rng)
        batch = model_batch(batch, slots)
        losses = rollout_losses(model, batch, config.chunks, loss_config, pos_weight)
        loss = sum(losses)
        if not torch.isfinite(loss):
            raise FinetuneError(
                f"the loss became {float(loss)} at step {step}; lower the learning rate"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        sums += [float(value.detach()) for value in losses]
        counted += 1
        if (step + 1) % config.log_every == 0 or step + 1 == config.steps:
            means = sums / counted
            rows.append(
                {
                    "step": step + 1,
                    "learning_rate": optimizer.param_groups[0]["lr"],
                    "seconds": round(time.perf_counter() - started, 3),
                    **{f"chunk_{c + 1}": float(m) for c, m in enumerate(means)},
                }
            )
            bar.set_postfix({f"c{c + 1}": f"{m:.3f}" for c, m in enumerate(means)})
            sums[:] = 0
            counted = 0
    model.eval()
    seconds = round(time.perf_counter() - started, 1)
    provenance = dict(info.get("provenance") or {})
    earlier = provenance.get("rollout_finetune")
    provenance["rollout_finetune"] = {
        **asdict(config),
        "from": checkpoint.name,  # the folder name: no machine paths
        # A model.json without the record (optional in checkpoint.py): None.
        "from_weights_sha256": info.get("weights_sha256"),
        "training_samples": samples,
        "git_revision": git_revision(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "seconds": seconds,
        "final_chunk_losses": [
            rows[-1][f"chunk_{c + 1}"] for c in range(config.chunks)
        ],
    }
    if earlier:  # a fine-tune of a fine-tune keeps the chain
        provenance["rollout_finetune"]["after"] = earlier
    if isinstance(provenance.get("navigation"), dict):
        # The training split's atlas priors (checkpoints trained before they
        # were recorded gain them here).
        provenance["navigation"] = {
            **provenance["navigation"],
            **navigation_record(manifest, dataset.split),
        }
    out.mkdir(parents=True, exist_ok=True)
    _write_logs(out, rows, {"finetune_config": asdict(config), "from": checkpoint.name})
    # The retrieval prior's bank (planning/prior_bank.py) for the Drake loop,
    # written before model.json: a folder with a model.json is complete.
    write_checkpoint_bank(out, dataset.split, manifest)
    save_checkpoint(
        out,
        model,
        info["sensing"],
        info["relation_slots"],
        info["normalization"],
        provenance,
        info.get("train_config"),
    )
    print(
        "final chunk losses "
        + ", ".join(f"{rows[-1][f'chunk_{c + 1}']:.4f}" for c in range(config.chunks))
        + f" ({seconds:.0f} s) -> {out}"
    )
    return rows[-1]
