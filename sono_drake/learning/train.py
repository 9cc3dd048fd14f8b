"""Training of the world model: single process, or DDP under ``torchrun``.

``train(dataset, out, preset, config)`` is the whole pipeline:

1. read the dataset (its sensing config and relation-slot pruning through
   learning.dataset's adapters), split a patient-disjoint validation subset off
   the TRAINING patients (the test split is never read), compute the extra
   normalisation statistics on the training split;
2. build the WorldModel of the preset; AdamW, linear warm-up then cosine decay;
3. each epoch: seeded shuffling through a DistributedSampler (one replica when
   not distributed), forward / loss / backward, validation on rank 0, then rank 0
   writes the checkpoint (model.safetensors + model.json), the training state
   (train_state.safetensors + train_state.json), log.csv, log.json and one
   loss-curve PNG per term.

Determinism and resuming: dropout draws from a generator reseeded from (seed,
epoch, rank) at every epoch start and the shuffling from (seed, epoch), so running
the same command again after an interruption resumes after the last finished epoch
and ends with the same weights as an uninterrupted run (CPU, same thread count).

Distributed: under ``torchrun --nproc_per_node N`` (WORLD_SIZE > 1) each process
takes 1/N of every global batch (DistributedSampler), gradients are averaged by
DistributedDataParallel (gloo on CPU, nccl on GPU) and each loss term is divided
by the global batch's entry count (losses.py), so N processes follow the same
trajectory as one process with the same global batch, to float rounding, when
dropout is 0 (the ``tiny`` preset; each rank draws its own dropout masks, so with
dropout the N-process run is another draw of the same training, not the same
weights).

Precision: bf16 autocast on GPUs and on CPUs with AMX (detected at run time), fp32
elsewhere; one line says which.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import save_file
from torch.utils.data.distributed import DistributedSampler

from sono_drake.atomic import atomic_write, atomic_write_csv, atomic_write_json
from sono_drake.data.torch_dataset import SGPoseDataset
from sono_drake.errors import SonoDrakeError
from sono_drake.learning.checkpoint import git_revision, save_checkpoint
from sono_drake.learning.config import (
    LOSS_TERMS,
    TRAIN_PRESETS,
    TrainConfig,
    model_config_for,
)
from sono_drake.learning.dataset import (
    dataset_format,
    dataset_summary,
    model_batch,
    relation_slots_from_manifest,
    schema_from_manifest,
    sensing_from_manifest,
    training_fingerprint,
    training_statistics,
    validation_split,
)
from sono_drake.learning.losses import relation_pos_weight_for, world_model_loss
from sono_drake.learning.precision import select_precision
from sono_drake.learning.world_model import WorldModel
from sono_drake.planning.patient_setup import navigation_record
from sono_drake.planning.prior_bank import write_checkpoint_bank

STATE_FORMAT = "sono_drake.train_state/1"
# The metadata key of train_state.safetensors that holds the state's JSON.
STATE_KEY = "sono_drake.train_state"


class TrainingError(SonoDrakeError, ValueError):
    """A training run that cannot start or resume (one line)."""


# ---- environment -----------------------------------------------------------------


def select_device(requested: str, local_rank: int = 0) -> torch.device:
    if requested not in ("auto", "cpu", "cuda"):
        raise TrainingError(f"--device must be auto, cpu or cuda, got {requested!r}")
    if requested == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda: no CUDA GPU is available")
    if requested == "cpu" or not torch.cuda.is_available():
        return torch.device("cpu")
    return torch.device("cuda", local_rank)


def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    return int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0"))


# ---- schedule, state -------------------------------------------------------------


def learning_rate_at(step: int, total_steps: int, config: TrainConfig) -> float:
    """Linear warm-up to the peak, then cosine decay to 5 % of it."""
    warmup = min(config.warmup_steps, max(total_steps // 10, 1))
    if step < warmup:
        return config.learning_rate * (step + 1) / warmup
    progress = (step - warmup) / max(total_steps - warmup, 1)
    return config.learning_rate * (
        0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress))
    )


def _epoch_seed(seed: int, epoch: int, rank: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(1)[0])


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict, dict]:
    """Optimizer state as (flat tensors for safetensors, JSON-able rest)."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for index, entry in state["state"].items():
        for name, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"optimizer.{index}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{index}.{name}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _restore_optimizer(optimizer, tensors: dict, meta: dict) -> None:
    state: dict = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    for key, value in meta["scalars"].items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def _run_key(entries: dict) -> str:
    return hashlib.sha256(json.dumps(entries, sort_keys=True).encode()).hexdigest()


def _other_run_message(out: Path, state: dict, run: dict) -> str:
    """Why the training run in ``out`` is not this one: the first setting that
    differs when its state records them (a precision that --precision auto
    chose on another machine says how to resume it), else the general words."""
    from sono_drake.learning.checkpoint import first_difference

    saved = state.get("run")
    run = json.loads(json.dumps(run))  # as saved: tuples are lists
    where = first_difference(saved, run) if isinstance(saved, dict) else None
    if where == "precision":
        return (
            f"{out} holds a training run in {saved['precision']} precision, this "
            f"one would train in {run['precision']} (--precision auto chooses per "
            f"machine): resume it with --precision {saved['precision']}, or use "
            "another --out"
        )
    if where is not None:
        return (
            f"{out} holds a training run with another {where}; use the same "
            "settings to resume it, or another --out (or delete it)"
        )
    return (
        f"{out} holds a training run with other settings or data; use another "
        "--out (or delete it)"
    )


# ---- logs ------------------------------------------------------------------------


def _write_logs(out: Path, rows: list[dict], header: dict) -> None:
    atomic_write_csv(out / "log.csv", rows)
    # Strict JSON: a loss not measured (no validation patients) is null, not NaN.
    strict = [
        {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in r.items()
        }
        for r in rows
    ]
    atomic_write_json(out / "log.json", {**header, "epochs": strict})
    _plot_losses(out, rows)


def _plot_losses(out: Path, rows: list[dict]) -> None:
    """One PNG per loss term (train and validation per epoch), log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    epochs = [row["epoch"] for row in rows]
    # One figure redrawn per term: tight_layout per figure costs ~0.3 s each.
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    fig.subplots_adjust(left=0.16, right=0.97, top=0.9, bottom=0.16)
    for term in ("total", *LOSS_TERMS):
        ax.clear()
        ax.plot(epochs, [row[f"train_{term}"] for row in rows], "o-", label="train")
        val = [row.get(f"val_{term}") for row in rows]
        if any(v is not None and np.isfinite(v) for v in val):
            ax.plot(epochs, val, "s--", label="validation")
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(f"{term} loss")
        ax.set_yscale("log")
        ax.set_title(f"world model: {term}")
        ax.grid(alpha=0.3)
        ax.legend()
        atomic_write(out / f"loss_{term}.png", lambda tmp: fig.savefig(tmp))
    plt.close(fig)


# ---- the run ---------------------------------------------------------------------


def _evaluate(model, dataset, indices, slots, device, precision, loss_config, pos_w):
    """Validation loss terms over ``indices``: the chunks' losses (256 samples
    each) averaged with each chunk weighted by its sample count.  A term that is
    itself a mean over masked entries (nodes, relations) is therefore a mean of
    chunk means, not the mean over every entry of the split."""
    model.eval()
    sums = {name: 0.0 for name in ("total", *LOSS_TERMS)}
    batches = 0
    weight = 0.0
    with torch.no_grad():
        for start in range(0, len(indices), 256):
            chunk = indices[start : start + 256]
            batch = model_batch(dataset.get_batch(chunk), slots, device)
            with torch.autocast(
                device.type, torch.bfloat16, enabled=precision == "bf16"
            ):
                output = model(batch)
            total, terms = world_model_loss(output, batch, model, loss_config, pos_w)
            share = len(chunk)
            sums["total"] += float(total) * share
            for name in LOSS_TERMS:
                sums[name] += float(terms[name]) * share
            weight += share
            batches += 1
    model.train()
    return {k: v / max(weight, 1.0) for k, v in sums.items()}


def train(
    dataset_dir: str | Path,
    out_dir: str | Path,
    preset: str = "small",
    config: TrainConfig | None = None,
    device: str = "auto",
    precision: str = "auto",
    threads: int | None = None,
    progress: bool = True,
) -> dict:
    """Train (or resume training) a world model; returns the final log row.

    Args:
        dataset_dir: an SG-pose dataset directory (`sono-drake dataset`).
        out_dir: checkpoint + logs folder; rerunning with the same arguments
            resumes after its last finished epoch.
        preset: a key of config.PRESETS.
        config: training settings (default: the preset's TRAIN_PRESETS).
        device: "auto" (GPU when present), "cpu" or "cuda".
        precision: "auto" (bf16 autocast on GPU / AMX CPUs), "bf16" or "fp32".
        threads: torch CPU threads (default: torch's choice).
        progress: show tqdm bars (rank 0).
    """
    from tqdm import tqdm

    start_time = time.perf_counter()
    if config is None:
        config = TrainConfig(**TRAIN_PRESETS.get(preset, {}))
    rank, world, local_rank = _distributed()
    if threads is not None:
        if threads < 1:
            raise TrainingError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    torch_device = select_device(device, local_rank)
    if torch_device.type == "cuda":
        torch.cuda.set_device(torch_device)
    started_group = world > 1 and not dist.is_initialized()
    if started_group:
        dist.init_process_group("nccl" if torch_device.type == "cuda" else "gloo")
    if config.batch_size % world:
        raise TrainingError(
            f"batch size {config.batch_size} is not divisible by {world} processes"
        )
    chosen_precision, precision_line = select_precision(torch_device, precision)
    main_process = rank == 0
    say = print if main_process else (lambda *a, **k: None)
    say(precision_line)

    # ---- data ----
    dataset_dir, out = Path(dataset_dir), Path(out_dir)
    try:
        dataset = SGPoseDataset(dataset_dir, "train")
    except (FileNotFoundError, ValueError) as error:
        raise TrainingError(str(error)) from None
    manifest = dataset.manifest
    dataset_format(manifest)  # refuses unknown formats
    sensing = sensing_from_manifest(manifest)
    schema = schema_from_manifest(manifest)
    slots_info = relation_slots_from_manifest(manifest)
    slots = slots_info["pruned"]
    normalization_path = dataset_dir / "normalization.json"
    if not normalization_path.is_file():
        raise TrainingError(f"{dataset_dir}: no normalization.json")
    normalization = json.loads(normalization_path.read_text())
    patients = list(manifest["splits"]["train"]["patients"])
    n_val = config.validation_patients
    if n_val is None:
        n_val = max(1, round(0.15 * len(patients))) if len(patients) >= 2 else 0
    train_index, val_index, val_patients = validation_split(
        dataset.split, patients, n_val, config.seed
    )
    rng = np.random.default_rng(config.seed)
    if config.max_train_samples is not None and len(train_index) > (
        config.max_train_samples
    ):
        train_index = np.sort(
            rng.choice(train_index, config.max_train_samples, replace=False)
        )
    if len(val_index) > config.max_validation_samples:
        val_index = np.sort(
            rng.choice(val_index, config.max_validation_samples, replace=False)
        )
    steps_per_epoch = len(train_index) // config.batch_size
    if steps_per_epoch < 1:
        raise TrainingError(
            f"{len(train_index)} training samples cannot fill one batch of "
            f"{config.batch_size}"
        )
    statistics = training_statistics(
        dataset.split,
        normalization,
        schema,
        slots,
        dataset.history,
        dataset.future,
    )
    pos_weight = relation_pos_weight_for(
        config.loss, statistics["relation_positive_rate"]
    )
    goals = int(dataset.split.goal_mask.shape[1])
    model_config = model_config_for(
        preset, schema, len(slots), dataset.history, dataset.future, goals
    )

    # ---- model, optimizer, resume ----
    torch.manual_seed(config.seed)
    model = WorldModel(model_config, schema, slots, statistics).to(torch_device)
    optimizer = torch.optim.AdamW(
        model.parameters(),
        lr=config.learning_rate,
        weight_decay=config.weight_decay,
    )
    summary = dataset_summary(manifest)
    # This run's settings and data (a checkpoint's model.json records them too).
    run = {
        "model": model_config.to_dict(),
        "train": config.to_dict(),
        "dataset": summary,
        "precision": chosen_precision,
    }
    key = _run_key({"preset": preset, **run})
    # The data's bytes: a dataset rebuilt with other contents under the same
    # counts (other label maps, another probe) is not this run's data.
    try:
        data_sha256 = training_fingerprint(dataset_dir, dataset.split.files)
    except OSError as error:
        raise TrainingError(
            f"cannot read the dataset {dataset_dir}: {error.strerror or error}"
        ) from None
    epoch_done, rows, elapsed_before = 0, [], 0.0
    state_json = out / "train_state.json"
    state_tensors = out / "train_state.safetensors"
    if state_json.is_file() or state_tensors.is_file():
        state, tensors = _read_train_state(out)
        if state.get("format") != STATE_FORMAT or state.get("run_key") != key:
            raise TrainingError(
                _other_run_message(out, state, {"preset": preset, **run})
            )
        saved_sha256 = state.get("data_sha256")
        if saved_sha256 is not None and saved_sha256 != data_sha256:
            raise TrainingError(
                f"{out} holds a training run on other data (the bytes of "
                f"{dataset_dir.name}'s manifest, normalisation or train split "
                "differ); use another --out (or delete it)"
            )
        if saved_sha256 is None:
            say(f"{out}: its training state predates data checksums; not checked")
        if (out / "model.json").is_file() and not _own_checkpoint(
            out, run, data_sha256
        ):
            raise TrainingError(
                f"{out}: its model.json is not this training run's (a fine-tune or "
                "another model was written over it); use another --out"
            )
        try:
            model.load_state_dict(
                {
                    k[len("model.") :]: v
                    for k, v in tensors.items()
                    if k.startswith("model.")
                }
            )
            _restore_optimizer(optimizer, tensors, state["optimizer"])
            epoch_done, rows = int(state["epoch"]), list(state["log"])
            elapsed_before = float(state["seconds"])
        except (RuntimeError, KeyError, TypeError, ValueError) as error:
            raise TrainingError(
                f"{out}: its saved training state does not fit this run "
                f"({' '.join(str(error).split())[:200]}); use another --out, or "
                "delete train_state.* to train from the start"
            ) from None
        say(f"resuming {out} after epoch {epoch_done} of {config.epochs}")
    elif (out / "model.json").is_file() and not _own_checkpoint(out, run, data_sha256):
        raise TrainingError(
            f"{out} holds a checkpoint that is not a resumable training run (a "
            "shipped or fine-tuned model, or one trained with other settings or "
            "data); use another --out"
        )
    if main_process:
        out.mkdir(parents=True, exist_ok=True)
        # The retrieval prior's bank (planning/prior_bank.py) for the Drake loop:
        # the training split's alone, so once per run.
        write_checkpoint_bank(out, dataset.split, manifest)
    network = model
    if world > 1:
        network = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if torch_device.type == "cuda" else None
        )

    def global_counts(counts: torch.Tensor) -> tuple[torch.Tensor, float]:
        counts = counts.clone()
        dist.all_reduce(counts)
        return counts, float(world)

    say(
        f"{preset} world model: {model.num_parameters():,} parameters; "
        f"{len(train_index)} training / {len(val_index)} validation samples "
        f"(validation patients {', '.join(val_patients) or 'none'}); "
        f"{len(slots)} relation slots, positive rate "
        f"{statistics['relation_positive_rate']:.2f} -> pos_weight {pos_weight:.2f}; "
        f"{world} process(es) on {torch_device}"
    )
    sampler = DistributedSampler(
        range(len(train_index)),
        num_replicas=world,
        rank=rank,
        shuffle=True,
        seed=config.seed,
        drop_last=True,
    )
    per_rank = config.batch_size // world
    total_steps = steps_per_epoch * config.epochs
    header = {
        "preset": preset,
        "model_config": model_config.to_dict(),
        "train_config": config.to_dict(),
        "precision": chosen_precision,
        "world_size": world,
        "validation_patients": val_patients,
        "relation_pos_weight": pos_weight,
    }
    row = rows[-1] if rows else {}
    for epoch in range(epoch_done + 1, config.epochs + 1):
        epoch_start = time.perf_counter()
        torch.manual_seed(_epoch_seed(config.seed, epoch, rank))
        sampler.set_epoch(epoch)
        order = np.asarray(list(sampler), dtype=np.int64)
        model.train()
        sums = torch.zeros(len(LOSS_TERMS) + 1, dtype=torch.float64)
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"epoch {epoch}/{config.epochs}",
            disable=not (progress and main_process),
            leave=False,
        )
        for step_in_epoch in bar:
            step = (epoch - 1) * steps_per_epoch + step_in_epoch
            for group in optimizer.param_groups:
                group["lr"] = learning_rate_at(step, total_steps, config)
            rows_of_batch = order[
                step_in_epoch * per_rank : (step_in_epoch + 1) * per_rank
            ]
            batch = model_batch(
                dataset.get_batch(train_index[rows_of_batch]), slots, torch_device
            )
            with torch.autocast(
                torch_device.type, torch.bfloat16, enabled=chosen_precision == "bf16"
            ):
                output = network(batch)
            total, terms = world_model_loss(
                output,
                batch,
                model,
                config.loss,
                pos_weight,
                global_counts if world > 1 else None,
            )
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            values = torch.stack(
                [total.detach(), *(terms[n].detach() for n in LOSS_TERMS)]
            )
            sums += values.double().cpu()
            if step_in_epoch % 10 == 0:
                bar.set_postfix(loss=f"{float(total.detach()):.4f}")
        if world > 1:
            # NCCL reduces device tensors only (gloo, on CPUs, either).
            reduced = sums.to(torch_device)
            dist.all_reduce(reduced)
            sums = reduced.cpu() / world
        means = (sums / steps_per_epoch).tolist()
        if not all(math.isfinite(m) for m in means):
            # Every rank sees the same reduced means: all stop, nothing is saved.
            raise TrainingError(
                f"epoch {epoch}: the training loss is not finite ({means[0]}); the "
                "learning rate may be too high. Nothing of this epoch was saved"
            )
        validation = (
            _evaluate(
                model,
                dataset,
                val_index,
                slots,
                torch_device,
                chosen_precision,
                config.loss,
                pos_weight,
            )
            if main_process and len(val_index)
            else {}
        )
        seconds = elapsed_before + time.perf_counter() - start_time
        row = {
            "epoch": epoch,
            "step": epoch * steps_per_epoch,
            "learning_rate": optimizer.param_groups[0]["lr"],
            "seconds": round(seconds, 3),
            "epoch_seconds": round(time.perf_counter() - epoch_start, 3),
            "train_total": means[0],
            **{f"train_{n}": means[i + 1] for i, n in enumerate(LOSS_TERMS)},
            "val_total": validation.get("total", float("nan")),
            **{f"val_{n}": validation.get(n, float("nan")) for n in LOSS_TERMS},
        }
        rows.append(row)
        if main_process:
            provenance = {
                "dataset": {
                    **summary,
                    "path_name": dataset_dir.name,
                    "train_sha256": data_sha256,
                },
                "validation_patients": val_patients,
                "seed": config.seed,
                "epochs": epoch,
                "epochs_planned": config.epochs,
                "git_revision": git_revision(),
                "wall_seconds": round(seconds, 1),
                "world_size": world,
                "device": str(torch_device),
                "precision": chosen_precision,
                "torch": torch.__version__,
                "relation_pos_weight": pos_weight,
                "final_train_loss": means[0],
                "final_validation_loss": validation.get("total"),
                # What a closed-loop trial on any label map needs of the dataset.
                "navigation": navigation_record(manifest, dataset.split),
            }
            save_checkpoint(
                out,
                model,
                sensing,
                slots_info,
                statistics,
                provenance,
                train_config=config.to_dict(),
            )
            tensors = {
                f"model.{k}": v.detach().cpu().contiguous()
                for k, v in model.state_dict().items()
            }
            optimizer_tensors, optimizer_meta = _optimizer_tensors(optimizer)
            tensors.update(optimizer_tensors)
            state = {
                "format": STATE_FORMAT,
                "run_key": key,
                # What the key is of, so that a refused resume can name the
                # setting that differs.
                "run": {"preset": preset, **run},
                "data_sha256": data_sha256,
                "epoch": epoch,
                "seconds": seconds,
                "optimizer": optimizer_meta,
                "log": rows,
            }
            # The state travels inside the tensors' file, so weights and epoch
            # are replaced in one atomic rename (train_state.json is a readable
            # copy; an interruption between the two writes leaves it one epoch
            # behind, and a resume reads the tensors' copy).
            metadata = {STATE_KEY: json.dumps(state)}
            atomic_write(
                state_tensors,
                lambda tmp, t=tensors, m=metadata: save_file(t, tmp, metadata=m),
            )
            atomic_write_json(state_json, state)
            _write_logs(out, rows, header)
            say(
                f"epoch {epoch}/{config.epochs}: train {means[0]:.4f}, validation "
                f"{row['val_total']:.4f} ({row['epoch_seconds']:.0f} s)"
            )
        if world > 1:
            dist.barrier()
    if epoch_done >= config.epochs:
        say(f"{out}: already trained for {config.epochs} epochs")
    if world > 1 and started_group:
        dist.destroy_process_group()
    return row


def _own_checkpoint(out: Path, entries: dict, data_sha256: str) -> bool:
    """Whether ``out/model.json`` is this run's own checkpoint, saved before its
    first training state (an interruption between the two): then the run starts
    again.  It is when the settings and data of the run (``entries``: model,
    train, dataset, precision; the data's checksum where the checkpoint has one)
    are the ones it records; a fine-tuned model never is (its provenance copies
    the base run's), nor is an unreadable model.json."""
    try:
        info = json.loads((out / "model.json").read_text())
        provenance = info["provenance"]
        if not isinstance(provenance, dict) or "rollout_finetune" in provenance:
            return False
        dataset = dict(provenance["dataset"])
        dataset.pop("path_name", None)
        if dataset.pop("train_sha256", data_sha256) != data_sha256:
            return False
        recorded = {
            "model": info["model_config"],
            "train": info["train_config"],
            "dataset": dataset,
            "precision": provenance["precision"],
        }
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    # Compared as JSON reads them back (tuples become lists).
    return recorded == json.loads(json.dumps(entries))


def _read_train_state(out: Path) -> tuple[dict, dict]:
    """(state, tensors) of a resumable run in ``out``: the state from the
    tensors' own metadata (written in the same rename as the weights), else from
    train_state.json (runs saved before the state moved into the tensors' file).

    Raises:
        TrainingError: a missing, truncated or unreadable state file (one line).
    """
    from safetensors import safe_open

    path = out / "train_state.safetensors"
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
        if STATE_KEY in metadata:
            state = json.loads(metadata[STATE_KEY])
        else:
            state = json.loads((out / "train_state.json").read_text())
    except Exception as error:  # safetensors, OS and JSON errors alike
        raise TrainingError(
            f"{out}: its saved training state cannot be read "
            f"({type(error).__name__}: {' '.join(str(error).split())[:200]}); "
            "delete train_state.* to train from the start, or use another --out"
        ) from None
    if not isinstance(state, dict):
        raise TrainingError(f"{out}: its saved training state is not a JSON object")
    return state, tensors


def train_config_from_args(preset: str, **overrides) -> TrainConfig:
    """The preset's TrainConfig with the given (non-None) fields replaced."""
    config = TrainConfig(**TRAIN_PRESETS.get(preset, {}))
    changes = {k: v for k, v in overrides.items() if v is not None}
    return replace(config, **changes) if changes else config
