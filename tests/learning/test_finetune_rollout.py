"""scripts/finetune_rollout.py: the second chunk is built as the planner builds it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.learning.config import model_config_for
from sono_drake.learning.dataset import model_batch
from sono_drake.learning.random_batch import random_batch
from sono_drake.learning.rollout import action_between, decode_graphs
from sono_drake.learning.world_model import WorldModel

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "finetune_rollout.py"
SLOTS = list(range(0, DEFAULT_SCHEMA.num_relations, 2))
H = K = 10


def _script():
    spec = importlib.util.spec_from_file_location("finetune_rollout", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_second_chunk_is_conditioned_on_the_models_own_first_chunk():
    script = _script()
    torch.manual_seed(0)
    config = model_config_for("small", DEFAULT_SCHEMA, len(SLOTS), H, K, 3)
    model = WorldModel(config, DEFAULT_SCHEMA, SLOTS).eval()
    batch = model_batch(random_batch(batch=3, future=2 * K, seed=1), SLOTS)
    first, truth = script.split_chunks(batch, K)
    assert first["future_poses"].shape[1] == K == truth["future_poses"].shape[1]
    torch.testing.assert_close(truth["future_poses"], batch["future_poses"][:, K:])
    with torch.no_grad():
        out = model(first)
    second = script.second_chunk(model, first, out, truth)

    graphs = decode_graphs(out, model.graph_encoder.pair_nodes, model.relation_nodes)
    for key, value in graphs.items():  # H = K: the whole history is predicted
        torch.testing.assert_close(second[f"history_{key}"], value)
    predicted = first["current_pose"][:, None] @ out["delta"]
    torch.testing.assert_close(second["history_poses"], predicted)
    assert second["history_mask"].all()
    torch.testing.assert_close(second["current_pose"], predicted[:, -1])
    torch.testing.assert_close(
        second["action"], action_between(predicted[:, -2], predicted[:, -1])
    )
    # The targets are relative to the model's own pose and land on the truth.
    landed = second["current_pose"][:, None] @ second["future_delta"]
    torch.testing.assert_close(landed, truth["future_poses"], atol=1e-5, rtol=0)
    torch.testing.assert_close(second["future_mask"], batch["future_mask"][:, K:])
