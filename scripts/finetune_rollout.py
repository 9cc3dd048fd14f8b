"""Experiment: fine-tune a checkpoint with a two-chunk rollout loss.

The planner feeds the model its own predictions after the first chunk; training
never does (every sample's history is observed).  This fine-tune adds a second
chunk per sample: the model is conditioned on its own decoded first chunk
(history = the K predicted graphs and poses, action = the motion between the last
two predicted poses, exactly as ``learning.rollout`` and the planner build it;
no gradient through that input), and its second chunk is scored against the
ground truth K..2K-1 steps ahead, with the pose targets taken relative to the
model's OWN predicted pose X_hat_{t+K}: a chunk that drifted off the trajectory
(and off the skin) is taught to come back.  Loss = chunk-1 loss + chunk-2 loss.

It writes a complete checkpoint folder (model.json + model.safetensors, the
input checkpoint's records with the fine-tune added to its provenance):

  OMP_NUM_THREADS=2 python scripts/finetune_rollout.py --checkpoint \
      models/checkpoints/small --dataset out/dataset --out out/model_rollout \
      --steps 800
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from sono_drake.data.torch_dataset import SGPoseDataset
from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS
from sono_drake.learning.checkpoint import load_checkpoint, save_checkpoint
from sono_drake.learning.config import LossConfig
from sono_drake.learning.dataset import model_batch
from sono_drake.learning.losses import world_model_loss
from sono_drake.learning.rollout import action_between, decode_graphs


def split_chunks(batch: dict, K: int) -> tuple[dict, dict]:
    """(chunk-1 batch, chunk-2 ground truth) of a 2K-future batch."""
    first, truth = dict(batch), {}
    for key, value in batch.items():
        if key.startswith("future_"):
            first[key] = value[:, :K]
            truth[key] = value[:, K:]
    return first, truth


def second_chunk(model, first: dict, output: dict, truth: dict) -> dict:
    """The chunk-2 batch: the model's own decoded chunk 1 as history."""
    with torch.no_grad():
        graphs = decode_graphs(
            output, model.graph_encoder.pair_nodes, model.relation_nodes
        )
        poses = first["current_pose"][:, None] @ output["delta"]  # (B, K, 4, 4)
    H = first["history_poses"].shape[1]
    second = dict(first)
    for key in GRAPH_KEYS:
        history = torch.cat([first[f"history_{key}"].float(), graphs[key]], 1)
        second[f"history_{key}"] = history[:, -H:]
    sequence = torch.cat([first["history_poses"], poses], 1)
    second["history_poses"] = sequence[:, -H:]
    mask = torch.ones(poses.shape[:2], dtype=torch.bool)
    second["history_mask"] = torch.cat([first["history_mask"].bool(), mask], 1)[:, -H:]
    current = sequence[:, -1]
    second["current_pose"] = current
    second["action"] = action_between(sequence[:, -2], sequence[:, -1])
    for key, value in truth.items():
        second[key] = value
    # Targets relative to the model's own pose: where it drifted, back to the truth.
    second["future_delta"] = torch.linalg.inv(current)[:, None] @ truth["future_poses"]
    return second


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--learning-rate", type=float, default=2e-4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    model, info = load_checkpoint(args.checkpoint)
    K = model.config.future
    dataset = SGPoseDataset(args.dataset, "train", future=2 * K)
    slots = list(model.relation_slots)
    loss_config = LossConfig(**(info.get("train_config") or {}).get("loss", {}))
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=args.learning_rate, weight_decay=0.01
    )
    samples = len(dataset)
    print(f"{samples} training samples; {args.steps} steps of {args.batch_size}")
    model.train()
    started = time.perf_counter()
    for step in range(args.steps):
        index = np.sort(rng.choice(samples, args.batch_size, replace=False))
        batch = model_batch(dataset.get_batch(index), slots)
        first, truth = split_chunks(batch, K)
        out1 = model(first)
        loss1, _ = world_model_loss(out1, first, model, loss_config)
        second = second_chunk(model, first, out1, truth)
        out2 = model(second)
        loss2, _ = world_model_loss(out2, second, model, loss_config)
        loss = loss1 + loss2
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if step % 50 == 0 or step == args.steps - 1:
            print(
                f"step {step}: chunk 1 {loss1.item():.4f}, chunk 2 {loss2.item():.4f} "
                f"({time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    model.eval()
    provenance = dict(info["provenance"])
    provenance["rollout_finetune"] = {
        "from": str(args.checkpoint),
        "from_weights_sha256": info["weights_sha256"],
        "steps": args.steps,
        "batch_size": args.batch_size,
        "learning_rate": args.learning_rate,
        "seed": args.seed,
        "seconds": round(time.perf_counter() - started, 1),
    }
    save_checkpoint(
        args.out,
        model,
        info["sensing"],
        info["relation_slots"],
        info["normalization"],
        provenance,
        info.get("train_config"),
    )
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
