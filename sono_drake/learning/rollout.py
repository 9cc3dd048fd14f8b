"""Recursive imagination: chunks of K predictions, each conditioned on the last.

Paper Sec. "Planning by Recursive Imagination" (and the Table I protocol): the
first chunk starts from the observed history and the given action; every further
chunk takes as history the latest H (SG, pose) pairs INCLUDING the predictions,
starts from the last predicted pose, and takes as action the motion between the
last two predicted poses, A = X_{s+K-1}^-1 X_{s+K}.  Predicted graphs are decoded
before they are fed back (``decode_graphs``): presence and relations thresholded at
0.5, attributes / pair features / relations zeroed where their nodes are absent,
exactly as an extracted graph would be.

Also the copy-last baseline (``copy_last``): the scene graph stays as last
observed and the pose repeats the given action (X_t A^n, constant velocity).

Batches are in the model's layout (learning.dataset.model_batch).
"""

from __future__ import annotations

import numpy as np
import torch

from sono_drake.data.samples import decode_actions, encode_actions
from sono_drake.graph.anatomy_graph import TENSOR_KEYS as GRAPH_KEYS
from sono_drake.learning.world_model import WorldModel, relative_poses

DECODE_THRESHOLD = 0.5


def decode_graphs(
    output: dict[str, torch.Tensor],
    pair_nodes: torch.Tensor,
    relation_nodes: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Model outputs -> graphs (B, K, ...) as the extractor would write them.

    Args:
        output: WorldModel outputs (presence_logits, attributes, pair_features,
            relation_logits).
        pair_nodes: (P, 2) nodes of each pair; relation_nodes: (R, 2) nodes of each
            model relation slot.
    Returns:
        {presence (0 / 1), attributes, pair_features, relations (0 / 1)}, float32.
    """
    presence = (torch.sigmoid(output["presence_logits"]) >= DECODE_THRESHOLD).float()
    both = presence[..., pair_nodes[:, 0]] * presence[..., pair_nodes[:, 1]]
    visible = presence[..., relation_nodes[:, 0]] * presence[..., relation_nodes[:, 1]]
    relations = (torch.sigmoid(output["relation_logits"]) >= DECODE_THRESHOLD).float()
    return {
        "presence": presence,  # (B, K, N)
        "attributes": output["attributes"] * presence[..., None],  # (B, K, N, A)
        "pair_features": output["pair_features"] * both[..., None],  # (B, K, P, F)
        "relations": relations * visible,  # (B, K, R)
    }


def action_between(X_from: torch.Tensor, X_to: torch.Tensor) -> torch.Tensor:
    """6-D action (B, 6) [mm, rad] of X_from^-1 X_to, poses (B, 4, 4)."""
    a = X_from.detach().cpu().double().numpy()
    b = X_to.detach().cpu().double().numpy()
    action = encode_actions(np.linalg.inv(a) @ b)
    return torch.from_numpy(action).to(X_to.device, torch.float32)


@torch.no_grad()
def rollout(
    model: WorldModel, batch: dict[str, torch.Tensor], chunks: int
) -> list[dict[str, torch.Tensor]]:
    """``chunks`` chunks of K predictions from one batch of samples.

    Returns one dict per chunk: the decoded graphs (presence, attributes,
    pair_features, relations; (B, K, ...)), ``poses`` (B, K, 4, 4) X_CP in the
    canonical frame C (as the batch's), ``delta`` (B, K, 4, 4) relative to the
    chunk's start pose, ``action`` (B, 6) the action the chunk was conditioned on,
    and the raw model ``output``.
    Goal tokens are encoded once for all chunks.
    """
    if chunks < 1:
        raise ValueError(f"chunks must be >= 1, got {chunks}")
    goals = model.encode_goals(*(batch[f"goal_{k}"] for k in GRAPH_KEYS))
    history = {k: batch[f"history_{k}"].float() for k in GRAPH_KEYS}
    poses = batch["history_poses"].float()  # (B, H, 4, 4)
    mask = batch["history_mask"].bool()  # (B, H)
    current = batch["current_pose"].float()  # (B, 4, 4)
    action = batch["action"].float()  # (B, 6)
    results = []
    for _ in range(chunks):
        embeddings = model.encode_graphs(*(history[k] for k in GRAPH_KEYS))
        states = model.encode_states(embeddings, relative_poses(current, poses))
        output = model.predict(states, mask, action, goals, batch["goal_mask"])
        graphs = decode_graphs(
            output, model.graph_encoder.pair_nodes, model.relation_nodes
        )
        future = current[:, None] @ output["delta"]  # (B, K, 4, 4)
        results.append(
            {**graphs, "poses": future, "delta": output["delta"], "action": action}
        )
        history, poses, mask, current, action = advance(
            history, poses, mask, graphs, future
        )
    return results


def advance(
    history: dict[str, torch.Tensor],
    poses: torch.Tensor,
    mask: torch.Tensor,
    graphs: dict[str, torch.Tensor],
    future: torch.Tensor,
) -> tuple[
    dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor
]:
    """The next chunk's inputs after K predictions: the latest H (graph, pose) pairs
    including the predicted ones (marked valid), the last predicted pose as the
    current pose and A = X_{s+K-1}^-1 X_{s+K} as the action.

    Args: history {key: (B, H, ...)}, poses (B, H, 4, 4), mask (B, H) bool, the
    decoded ``graphs`` {key: (B, K, ...)} and ``future`` poses (B, K, 4, 4).
    Returns (history, poses, mask, current pose (B, 4, 4), action (B, 6)).
    """
    H = poses.shape[1]
    history = {k: torch.cat([history[k], graphs[k]], 1)[:, -H:] for k in history}
    sequence = torch.cat([poses, future], 1)  # (B, H + K, 4, 4)
    predicted = torch.ones(future.shape[:2], dtype=torch.bool, device=mask.device)
    mask = torch.cat([mask, predicted], 1)[:, -H:]
    action = action_between(sequence[:, -2], sequence[:, -1])
    return history, sequence[:, -H:], mask, sequence[:, -1], action


def copy_last(batch: dict[str, torch.Tensor], steps: int) -> dict[str, torch.Tensor]:
    """Copy-last baseline for n = 1..steps: the last observed graph, X_t A^n.

    Returns graphs (B, steps, ...) (the current graph repeated) and ``poses``
    (B, steps, 4, 4) X_CP in the canonical frame C.
    """
    current_graph = {k: batch[f"history_{k}"][:, -1].float() for k in GRAPH_KEYS}
    out = {
        k: v[:, None].expand(v.shape[:1] + (steps,) + v.shape[1:]).clone()
        for k, v in current_graph.items()
    }
    A = decode_actions(batch["action"].detach().cpu().double().numpy())  # (B, 4, 4)
    X = batch["current_pose"].detach().cpu().double().numpy()
    poses = []
    for _ in range(steps):
        X = X @ A
        poses.append(X)
    out["poses"] = (
        torch.from_numpy(np.stack(poses, 1)).float().to(batch["current_pose"].device)
    )
    return out
