"""eval-navigation's near/far split from the training trajectories, one training
patient's anatomy in memory at a time."""

from __future__ import annotations

import gc
import weakref
from pathlib import Path

import numpy as np

from sono_drake.data.store import DatasetSplit, read_manifest
from sono_drake.evaluation import navigation
from sono_drake.planning.kinematic_env import PatientScene


def test_d_split_loads_one_training_patient_at_a_time(tiny_dataset, monkeypatch):
    manifest = read_manifest(tiny_dataset)
    tilt = np.deg2rad(manifest["config"]["paths"]["max_tilt_deg"])
    train = DatasetSplit(Path(tiny_dataset), "train")
    patients = manifest["splits"]["train"]["patients"]
    # The median over every training trajectory, all anatomies loaded at once.
    scenes = navigation._load_scenes(patients, train, manifest, None, tilt, None)
    rows = np.asarray(train.trajectories)
    d0 = []
    for p, pid in enumerate(patients):
        mine = rows[rows[:, 2] == p]
        X_BC = np.linalg.inv(np.asarray(train.patient_X_CB[p]))
        starts = X_BC @ np.asarray(train.poses)[mine[:, 0]]
        for goal in np.unique(mine[:, 6]):
            views = X_BC @ np.asarray(train.goal_poses[goal])[train.goal_mask[goal]]
            d0.append(
                navigation.start_distances(
                    scenes[pid].surface, starts[mine[:, 6] == goal], views
                )
            )
    expected = float(np.median(np.concatenate(d0)))
    del scenes
    gc.collect()

    alive, most = [], [0]
    load = PatientScene.from_record.__func__

    def tracked(cls, *args, **kwargs):
        gc.collect()
        most[0] = max(most[0], sum(ref() is not None for ref in alive))
        scene = load(cls, *args, **kwargs)
        alive.append(weakref.ref(scene.surface))
        return scene

    monkeypatch.setattr(PatientScene, "from_record", classmethod(tracked))
    d_split = navigation.training_d_split(tiny_dataset, manifest, None, tilt, None)
    assert len(alive) == len(patients) >= 2
    assert most[0] == 0  # no earlier patient's skin alive when the next loads
    assert d_split == expected
