"""WorldModel: shapes, set / mask invariances, frame independence, bf16 weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.imaging.poses import pose_from_xyz_rpy
from sono_drake.learning.config import PRESETS, model_config_for
from sono_drake.learning.dataset import model_batch
from sono_drake.learning.random_batch import random_batch
from sono_drake.learning.world_model import WorldModel, relative_poses

SCHEMA = DEFAULT_SCHEMA
# A pruned layout (every other slot) so the tests exercise the pruning.
SLOTS = list(range(0, SCHEMA.num_relations, 2))
OUTPUT_KEYS = (
    "presence_logits",
    "attributes",
    "pair_features",
    "relation_logits",
    "translation_mm",
    "rotation",
    "delta",
)


def make_model(preset="small", seed=0, normalization=None, **overrides) -> WorldModel:
    torch.manual_seed(seed)
    config = model_config_for(preset, SCHEMA, len(SLOTS), 10, 10, 3, **overrides)
    return WorldModel(config, SCHEMA, SLOTS, normalization).eval()


def batch_for(**kwargs):
    return model_batch(random_batch(**kwargs), SLOTS)


def close(a: dict, b: dict, atol: float) -> None:
    for key in OUTPUT_KEYS:
        assert torch.allclose(a[key], b[key], atol=atol, rtol=0), key


def differs(a: dict, b: dict, atol: float = 1e-4) -> bool:
    """Some output differs by more than ``atol`` (a change the model sees)."""
    return any(not torch.allclose(a[k], b[k], atol=atol, rtol=0) for k in OUTPUT_KEYS)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_outputs_have_the_documented_shapes(preset):
    B = 1 if preset == "paper" else 3
    model = make_model(preset)
    with torch.no_grad():
        out = model(batch_for(batch=B))
    N, A, P, F = 7, 8, 21, 4
    K, R = 10, len(SLOTS)
    assert out["presence_logits"].shape == (B, K, N)
    assert out["attributes"].shape == (B, K, N, A)
    assert out["pair_features"].shape == (B, K, P, F)
    assert out["relation_logits"].shape == (B, K, R)
    assert out["translation_mm"].shape == (B, K, 3)
    assert out["rotation"].shape == (B, K, 3, 3)
    assert out["delta"].shape == (B, K, 4, 4)
    assert all(out[k].dtype == torch.float32 for k in OUTPUT_KEYS)


def test_paper_preset_has_the_paper_sizes():
    config = model_config_for("paper", SCHEMA, len(SLOTS), 10, 10, 3)
    assert (config.d_model, config.encoder_layers, config.decoder_layers) == (384, 4, 4)
    assert (config.heads, config.feedforward, config.dropout) == (8, 1536, 0.1)


def test_small_preset_fits_the_checkpoint_budget():
    # 25 MB of float32 weights at most.
    assert make_model("small").num_parameters() * 4 <= 25e6


def test_predicted_deltas_are_rigid_transforms():
    model = make_model()
    with torch.no_grad():
        out = model(batch_for(batch=4))
    R = out["delta"][..., :3, :3]
    eye = torch.eye(3).expand_as(R)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2]), atol=1e-5)
    assert torch.all(out["delta"][..., 3, :] == torch.tensor([0.0, 0.0, 0.0, 1.0]))


def test_permuting_the_goal_set_leaves_the_output_unchanged():
    model = make_model()
    batch = batch_for(batch=4, seed=1)
    batch["goal_mask"][:] = True
    permutation = torch.tensor([2, 0, 1])
    permuted = dict(batch)
    for key in batch:
        if key.startswith("goal_"):
            permuted[key] = batch[key][:, permutation]
    with torch.no_grad():
        close(model(batch), model(permuted), atol=1e-5)


def test_masked_history_entries_do_not_change_the_output():
    model = make_model()
    batch = batch_for(batch=4, seed=2)
    batch["history_mask"][:] = torch.arange(10) >= 6  # 4 real entries
    changed = {k: v.clone() for k, v in batch.items()}
    other = batch_for(batch=4, seed=99)
    masked = ~batch["history_mask"]
    for key in batch:
        if key.startswith("history_") and key != "history_mask":
            changed[key][masked] = other[key][masked]
    assert not torch.equal(changed["history_poses"], batch["history_poses"])
    # The same change made to a REAL entry's graph does change the output.
    real = {k: v.clone() for k, v in batch.items()}
    for key in batch:
        if key.startswith("history_") and key not in ("history_mask", "history_poses"):
            real[key][:, 6] = other[key][:, 6]
    with torch.no_grad():
        close(model(batch), model(changed), atol=1e-6)
        assert differs(model(batch), model(real))


def test_masked_goal_entries_do_not_change_the_output():
    model = make_model()
    batch = batch_for(batch=4, seed=3)
    batch["goal_mask"][:] = torch.tensor([True, False, False])
    changed = {k: v.clone() for k, v in batch.items()}
    other = batch_for(batch=4, seed=98)
    for key in batch:
        if key.startswith("goal_") and key != "goal_mask":
            changed[key][:, 1:] = other[key][:, 1:]
    real = {k: v.clone() for k, v in batch.items()}
    for key in batch:
        if key.startswith("goal_") and key != "goal_mask":
            real[key][:, :1] = other[key][:, :1]
    with torch.no_grad():
        close(model(batch), model(changed), atol=1e-6)
        assert differs(model(batch), model(real))  # the real goal counts


def test_outputs_do_not_depend_on_the_body_frame_origin():
    # Moving B (10 cm translation + a rotation) moves every pose alike; the model
    # sees only relative poses, so its predicted deltas stay the same.
    model = make_model()
    batch = batch_for(batch=4, seed=4)
    X_newB_B = torch.from_numpy(
        pose_from_xyz_rpy(np.array([0.1, -0.05, 0.1]), np.array([0.3, -0.2, 1.0]))
    ).float()
    moved = dict(batch)
    moved["history_poses"] = X_newB_B @ batch["history_poses"]
    moved["current_pose"] = X_newB_B @ batch["current_pose"]
    with torch.no_grad():
        close(model(batch), model(moved), atol=2e-4)


def test_under_bf16_autocast_the_pose_algebra_and_heads_stay_float32(monkeypatch):
    """Training's bf16 autocast rounds every product to bf16; the relative history
    poses (about 0.5 mm off at 0.3 m from C's origin) and the output heads are
    computed in float32 as at inference."""
    from sono_drake.learning import world_model

    model = make_model()
    batch = batch_for(batch=4, seed=2)
    offset = torch.eye(4)
    offset[:3, 3] = torch.tensor([0.3, -0.25, 0.28])  # far from C's origin
    batch["history_poses"] = offset @ batch["history_poses"]
    batch["current_pose"] = offset @ batch["current_pose"]
    seen = []
    original = world_model.relative_poses

    def recorded(current, poses):
        seen.append(original(current, poses))
        return seen[-1]

    monkeypatch.setattr(world_model, "relative_poses", recorded)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        output = model(batch)
    exact = original(batch["current_pose"].float(), batch["history_poses"].float())
    (relative,) = seen
    assert relative.dtype == torch.float32
    torch.testing.assert_close(relative, exact, rtol=0, atol=0)
    for key in OUTPUT_KEYS:
        assert output[key].dtype == torch.float32, key


def test_relative_poses_of_the_current_pose_is_the_identity():
    batch = random_batch(batch=3)
    relative = relative_poses(batch["current_pose"], batch["history_poses"])
    assert torch.allclose(relative[:, -1], torch.eye(4).expand(3, 4, 4), atol=1e-6)


def test_cached_goal_tokens_give_the_forward_result():
    # The planner path: goal tokens once, states per chunk, predict per chunk.
    model = make_model()
    batch = batch_for(batch=4, seed=5)
    with torch.no_grad():
        goals = model.encode_goals(
            *(batch[f"goal_{k}"] for k in GRAPH_KEYS),
        )
        graphs = model.encode_graphs(*(batch[f"history_{k}"] for k in GRAPH_KEYS))
        states = model.encode_states(
            graphs, relative_poses(batch["current_pose"], batch["history_poses"])
        )
        live = torch.tensor([0, 2])  # a planner skips finished branches
        out = model.predict(
            states[live],
            batch["history_mask"][live],
            batch["action"][live],
            goals[live],
            batch["goal_mask"][live],
        )
        full = model(batch)
    close(out, {k: v[live] for k, v in full.items()}, atol=1e-5)


GRAPH_KEYS = ("presence", "attributes", "pair_features", "relations")


def test_bf16_weights_stay_within_the_documented_tolerance():
    # Documented tolerance of bf16 weights against fp32 (scripts/
    # bench_world_model.py prints the same deviations): presence probability 0.02,
    # translation 0.05 training std, rotation 2.5 deg (an untrained model, whose
    # 6-D rotation outputs are far from the identity, is the worst case).
    model = make_model()
    batch = batch_for(batch=8, seed=6)
    with torch.no_grad():
        reference = model(batch)
        fast = make_model().cast_weights_(torch.bfloat16)(batch)
    assert fast["delta"].dtype == torch.float32
    p_ref = torch.sigmoid(reference["presence_logits"])
    p_fast = torch.sigmoid(fast["presence_logits"])
    assert (p_ref - p_fast).abs().max() < 0.02
    std = model.future_translation_mm_std
    error = (reference["translation_mm"] - fast["translation_mm"]).abs() / std
    assert error.max() < 0.05
    E = reference["rotation"].transpose(-1, -2) @ fast["rotation"]
    cos = ((E.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    assert torch.rad2deg(torch.arccos(cos)).max() < 2.5


def test_model_refuses_relations_in_the_wrong_layout():
    model = make_model()
    with pytest.raises(ValueError, match="slots"):
        model.model_relations(torch.zeros(2, 50))


def test_inference_model_uses_bf16_weights_only_with_amx(monkeypatch):
    from sono_drake.learning import precision

    model = make_model("tiny")
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: False)
    same, line = precision.inference_model(model)
    assert same is model and "fp32" in line
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: True)
    fast, line = precision.inference_model(model)
    assert fast.dtype == torch.bfloat16 and "bf16" in line
    assert model.dtype == torch.float32  # the original is untouched


def test_bf16_support_names_amx_avx512_bf16_or_emulation(monkeypatch):
    from sono_drake.learning import precision

    monkeypatch.setattr(precision, "cpu_has_amx", lambda: False)
    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset({"avx512_bf16"}))
    assert "AVX512-BF16 without AMX" in precision.bf16_support()
    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset({"avx2"}))
    assert "emulated" in precision.bf16_support()
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: True)
    assert precision.bf16_support() == "AMX bf16 tiles"


def test_a_sample_without_goals_or_past_history_gives_finite_outputs():
    # The action token is never masked, so attention always has a key.
    model = make_model()
    batch = batch_for(batch=2, seed=7)
    batch["goal_mask"][:] = False
    batch["history_mask"][:] = False
    with torch.no_grad():
        out = model(batch)
    assert all(torch.isfinite(out[k]).all() for k in OUTPUT_KEYS)
