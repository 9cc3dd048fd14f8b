"""FastPredictor computes the WorldModel's inference methods (fp32 and bf16)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.learning.config import model_config_for
from sono_drake.learning.fast_predict import FastPredictor, packing_available
from sono_drake.learning.world_model import WorldModel, normalization_widths
from sono_drake.planning.planner import PlannerConfig, WorldModelImaginer, plan
from tests.learning.test_world_model import OUTPUT_KEYS
from tests.planning.scripted import start_problem

SCHEMA = DEFAULT_SCHEMA
SLOTS = list(range(0, SCHEMA.num_relations, 2))
H = K = 10
M = 3


def make_model(preset: str = "small") -> WorldModel:
    """Random weights and non-trivial normalisation statistics."""
    torch.manual_seed(3)
    config = model_config_for(preset, SCHEMA, len(SLOTS), H, K, M)
    rng = np.random.default_rng(3)
    stats = {
        key: {
            "mean": rng.normal(0, 2, width).tolist(),
            "std": rng.uniform(0.5, 3, width).tolist(),
        }
        for key, width in normalization_widths(config).items()
    }
    return WorldModel(config, SCHEMA, SLOTS, stats).eval()


def inputs(model: WorldModel, B: int = 6) -> dict:
    """Graphs, relative poses, actions, goal tokens; padded histories and goals."""
    c = model.config
    g = torch.Generator().manual_seed(5)
    N, P, R = c.num_nodes, c.num_pairs, c.num_relations
    rotation = torch.linalg.qr(torch.randn(B, H, 3, 3, generator=g)).Q
    poses = torch.zeros(B, H, 4, 4)
    poses[..., :3, :3] = rotation
    poses[..., :3, 3] = torch.randn(B, H, 3, generator=g) * 0.02
    poses[..., 3, 3] = 1.0
    history_mask = torch.ones(B, H, dtype=torch.bool)
    history_mask[:2, :4] = False  # a trial's start: padded history
    goal_mask = torch.ones(B, M, dtype=torch.bool)
    goal_mask[1:3, 2] = False  # a goal set with fewer views
    return {
        "presence": (torch.rand(B, H, N, generator=g) > 0.3).float(),
        "attributes": torch.rand(B, H, N, c.num_attributes, generator=g) * 20,
        "pair_features": torch.rand(B, H, P, c.num_pair_features, generator=g) * 20,
        "relations": (torch.rand(B, H, R, generator=g) > 0.5).float(),
        "poses": poses,
        "history_mask": history_mask,
        "action": torch.randn(B, 6, generator=g) * 3,
        "goal_tokens": torch.randn(B, M, c.d_model, generator=g),
        "goal_mask": goal_mask,
    }


@torch.inference_mode()
def run(target, model, x) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """(graph embeddings, state tokens, predictions) through target's methods."""
    graphs = target.encode_graphs(
        x["presence"], x["attributes"], x["pair_features"], x["relations"]
    )
    states = target.encode_states(graphs, x["poses"])
    out = target.predict(
        states,
        x["history_mask"],
        x["action"],
        x["goal_tokens"].to(model.dtype),
        x["goal_mask"],
    )
    return graphs.float(), states.float(), out


def max_error(a: dict, b: dict) -> dict:
    return {k: float((a[k] - b[k]).abs().max()) for k in OUTPUT_KEYS}


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_fp32_equals_the_model(preset):
    model = make_model(preset)
    x = inputs(model)
    graphs, states, out = run(model, model, x)
    fast_graphs, fast_states, fast = run(FastPredictor(model), model, x)
    torch.testing.assert_close(fast_graphs, graphs, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fast_states, states, atol=1e-5, rtol=1e-5)
    for key in OUTPUT_KEYS:
        torch.testing.assert_close(fast[key], out[key], atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("pack", ["auto", False])
def test_bf16_stays_as_close_to_fp32_as_the_models_own_bf16(pack):
    reference = make_model("small")
    x = inputs(reference)
    *_, exact = run(reference, reference, x)
    bf16 = copy.deepcopy(reference).cast_weights_(torch.bfloat16)
    *_, own = run(bf16, bf16, x)
    fast_predictor = FastPredictor(bf16, pack=pack)
    assert fast_predictor.pack == (pack == "auto" and packing_available())
    *_, fast = run(fast_predictor, bf16, x)
    own_error, fast_error = max_error(own, exact), max_error(fast, exact)
    for key in OUTPUT_KEYS:
        assert fast[key].dtype == torch.float32
        # bf16 rounding in another order: the same size of error, not a new one.
        assert fast_error[key] <= 2.0 * own_error[key] + 1e-3, key


def test_a_later_cast_is_noticed():
    model = make_model("tiny")
    x = inputs(model)
    predictor = FastPredictor(model)  # built on fp32 weights
    model.cast_weights_(torch.bfloat16)
    *_, fast = run(predictor, model, x)
    *_, own = run(model, model, x)
    assert predictor.dtype == torch.bfloat16
    for key in OUTPUT_KEYS:
        torch.testing.assert_close(fast[key], own[key], atol=0.1, rtol=0.05)


def test_refuses_what_it_cannot_run():
    model = make_model("tiny")
    with pytest.raises(ValueError, match="eval mode"):
        FastPredictor(model.train())
    with pytest.raises(ValueError, match="bf16"):
        FastPredictor(model.eval(), pack=True)
    with pytest.raises(ValueError, match="pack"):
        FastPredictor(model, pack="yes")


def test_the_planner_plans_the_same_with_either_path():
    torch.set_num_threads(1)
    model = make_model("tiny")
    with torch.no_grad():
        model.presence_head.bias.fill_(4.0)  # predicted graphs are not empty
    problems = [start_problem(history=H), start_problem(history=H)]  # padded
    settings = PlannerConfig(max_states=30, skin_band_mm=1e9)
    plain = plan(problems, WorldModelImaginer(model, fast=False), -1.0, settings, 2)
    fast = plan(problems, WorldModelImaginer(model), -1.0, settings, 2)
    for a, b in zip(plain, fast, strict=True):
        assert (a.status, a.chosen) == (b.status, b.chosen)
        assert len(a.branches) == len(b.branches)
        for x, y in zip(a.branches, b.branches, strict=True):
            assert x.end == y.end and len(x.poses) == len(y.poses) == 30
            np.testing.assert_allclose(x.poses, y.poses, atol=1e-5)
