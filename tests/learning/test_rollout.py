"""Recursive rollout and the copy-last baseline, against hand-built inputs."""

from __future__ import annotations

import numpy as np
import torch

from sono_drake.data.samples import decode_actions, encode_actions
from sono_drake.learning.rollout import copy_last, decode_graphs, rollout

from .test_world_model import batch_for, make_model

GRAPH_KEYS = ("presence", "attributes", "pair_features", "relations")


def test_one_chunk_is_the_forward_pass():
    model = make_model()
    batch = batch_for(batch=3, seed=20)
    with torch.no_grad():
        expected = model(batch)
    (chunk,) = rollout(model, batch, 1)
    assert torch.allclose(chunk["delta"], expected["delta"], atol=1e-5)
    poses = batch["current_pose"][:, None] @ expected["delta"]
    assert torch.allclose(chunk["poses"], poses, atol=1e-5)


def test_the_second_chunk_is_conditioned_on_the_first_chunks_predictions():
    # H = K: the second chunk's history is exactly the first chunk's decoded
    # graphs and poses, its action the motion between the last two predictions.
    model = make_model()
    batch = batch_for(batch=3, seed=21)
    first, second = rollout(model, batch, 2)
    by_hand = dict(batch)
    for key in GRAPH_KEYS:
        by_hand[f"history_{key}"] = first[key]
    by_hand["history_poses"] = first["poses"]
    by_hand["history_mask"] = torch.ones(3, 10, dtype=torch.bool)
    by_hand["current_pose"] = first["poses"][:, -1]
    X = first["poses"].double().numpy()
    action = encode_actions(np.linalg.inv(X[:, -2]) @ X[:, -1])
    by_hand["action"] = torch.from_numpy(action).float()
    assert torch.allclose(second["action"], by_hand["action"], atol=1e-6)
    with torch.no_grad():
        expected = model(by_hand)
    assert torch.allclose(second["delta"], expected["delta"], atol=1e-5)
    # A = X_{s+K-1}^-1 X_{s+K}: applying it to the second-to-last pose gives the last.
    composed = X[:, -2] @ decode_actions(action)
    assert np.allclose(composed, X[:, -1], atol=1e-5)


def test_decoded_graphs_obey_the_schema_rules():
    model = make_model()
    batch = batch_for(batch=4, seed=22)
    with torch.no_grad():
        graphs = decode_graphs(
            model(batch), model.graph_encoder.pair_nodes, model.relation_nodes
        )
    absent = graphs["presence"] == 0
    assert set(graphs["presence"].unique().tolist()) <= {0.0, 1.0}
    assert torch.all(graphs["attributes"][absent] == 0)
    pairs = model.graph_encoder.pair_nodes
    pair_absent = absent[..., pairs[:, 0]] | absent[..., pairs[:, 1]]
    assert torch.all(graphs["pair_features"][pair_absent] == 0)
    slots = model.relation_nodes
    slot_absent = absent[..., slots[:, 0]] | absent[..., slots[:, 1]]
    assert torch.all(graphs["relations"][slot_absent] == 0)


def test_copy_last_keeps_the_graph_and_repeats_the_action():
    batch = batch_for(batch=2, seed=23)
    out = copy_last(batch, 4)
    for key in GRAPH_KEYS:
        last = batch[f"history_{key}"][:, -1]
        assert torch.equal(out[key], last[:, None].expand_as(out[key]))
    A = decode_actions(batch["action"].double().numpy())
    X = batch["current_pose"].double().numpy()
    for n in range(4):
        expected = X @ np.linalg.matrix_power(A, n + 1)
        assert np.allclose(out["poses"][:, n].numpy(), expected, atol=1e-5)
