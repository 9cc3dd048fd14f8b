"""The shipped `small` checkpoint: present, small, loadable, and sensed as the
default dataset is."""

from __future__ import annotations

import pytest

from sono_drake.graph.sensing import SensingConfig
from sono_drake.learning.checkpoint import (
    check_compatible,
    load_checkpoint,
    shipped_checkpoint_dir,
)


def test_the_shipped_checkpoint_loads_and_fits_the_default_sensing():
    folder = shipped_checkpoint_dir()
    weights = folder / "model.safetensors"
    assert weights.stat().st_size <= 25 * 2**20  # the project's 25 MB budget
    model, info = load_checkpoint(folder)
    assert info["model_config"]["d_model"] == 128  # the `small` preset
    check_compatible(info, SensingConfig().to_dict(), "sono_drake.sg_pose_dataset/2")
    assert 0 < len(model.relation_slots) <= info["relation_slots"]["layout_size"]
    assert info["provenance"]["epochs"] == info["provenance"]["epochs_planned"]
    # It is the rollout fine-tune of the trained model, and says of which weights.
    finetune = info["provenance"]["rollout_finetune"]
    assert finetune["chunks"] >= 2 and finetune["steps"] >= 1
    assert finetune["from_weights_sha256"] != info["weights_sha256"]


def test_the_shipped_checkpoint_carries_the_atlas_priors_of_both_targets():
    import numpy as np

    _, info = load_checkpoint(shipped_checkpoint_dir())
    navigation = info["provenance"]["navigation"]
    priors = navigation["target_priors_C_m"]
    assert set(priors) == set(navigation["targets"]) == {"gallbladder", "pancreas"}
    # Positions in C (metres): anterior of the spine (y > 0), within the abdomen.
    for position in priors.values():
        position = np.asarray(position)
        assert position.shape == (3,) and np.all(np.abs(position) < 0.3)
        assert position[1] > 0.05
    # The gallbladder lies on the patient's right of the pancreas (+x is right).
    assert priors["gallbladder"][0] > priors["pancreas"][0]


def test_the_shipped_checkpoint_carries_unit_array_priors_of_both_targets():
    import numpy as np

    _, info = load_checkpoint(shipped_checkpoint_dir())
    navigation = info["provenance"]["navigation"]
    arrays = navigation["target_array_priors_C"]
    assert set(arrays) == set(navigation["targets"])
    for direction in arrays.values():
        assert np.linalg.norm(direction) == pytest.approx(1.0)
        # Target views look from the anterior skin into the body, so the array
        # lies across the anterior-posterior axis (y of C).
        assert abs(direction[1]) < 0.3


def test_the_shipped_checkpoint_carries_a_small_prior_bank():
    import numpy as np

    from sono_drake.planning.prior_bank import BANK_FILE, PriorBank

    folder = shipped_checkpoint_dir()
    assert (folder / BANK_FILE).stat().st_size <= 2 * 2**20
    model, _ = load_checkpoint(folder)
    bank = PriorBank.load(folder / BANK_FILE, model.schema)
    assert 0 < len(bank) <= bank.config.size
    # Face centres in C (metres), within the abdomen's reach.
    assert np.all(np.abs(bank.positions_C) < 0.4)
