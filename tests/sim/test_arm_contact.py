"""Arm-contact safety: the wrist_contact scenario lays the probe down until its
holder meets the skin (its handle first); ARM_CONTACT must fire and the arm
retract clear."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sono_drake.control.hybrid_force_position import Mode, SafetyEvent
from sono_drake.sim.diagram import build_scan_diagram
from sono_drake.sim.run import simulate
from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario

from .conftest import reference_arm_plant


@pytest.fixture(scope="module")
def wrist_run(default_volume, phantom_cache):
    scenario = load_scenario(DIAGRAMS_DIR / "scan.yaml", "wrist_contact")
    scan = build_scan_diagram(scenario, cache_dir=phantom_cache, volume=default_volume)
    return scenario, scan, simulate(scan, scenario)


def test_the_holder_touches_the_phantom_before_the_face(wrist_run):
    _, _, traces = wrist_run
    touching = np.flatnonzero(traces.arm_contact > 0)
    assert len(touching) > 0
    # The face never touched the skin: this is the holder's contact.
    assert np.all(traces.face_contact == 0)


def test_the_handle_meets_the_skin_first_and_its_force_is_sensed(wrist_run):
    # Leaning 78 degrees in elevation, the handle's edge (14 mm out in elevation,
    # 20 mm behind the face) is lower than the holder's (30 mm out, 100 mm behind):
    # 20 cos 78 - 14 sin 78 = -9.5 mm against 100 cos 78 - 30 sin 78 = -8.5 mm.
    _, _, traces = wrist_run
    handle = np.flatnonzero(traces.handle_contact > 0)
    arm = np.flatnonzero(traces.arm_contact > 0)
    assert len(handle) > 0 and handle[0] <= arm[0]
    force = np.linalg.norm(traces.wrench[:, 3:], axis=1)
    # The probe's wrench is the handle's alone here: none without its contact,
    # some with it (the phantom pushes back on the handle).
    assert np.all(force[traces.handle_contact == 0] == 0.0)
    assert np.all(force[handle] > 0.0)
    # The handle's own sensor reads all of it: the face never touched.
    np.testing.assert_array_equal(traces.handle_wrench, traces.wrench)


def test_the_handles_share_of_the_force_is_summarised(wrist_run):
    from sono_drake.sim.run import handle_force_figures

    _, scan, traces = wrist_run
    everything = np.ones(len(traces.times), bool)
    # The figures read the handle's own sensor, not the probe's total: a face
    # share added on top of the total (three times the handle's wrench in all)
    # leaves them as they are.
    loaded = dataclasses.replace(traces, wrench=3.0 * traces.wrench)
    figures = handle_force_figures(loaded, scan, everything)
    assert figures == handle_force_figures(traces, scan, everything)
    # The handle's share: its mean pressing force (-f . z_P, z_P from the
    # reference arm's forward kinematics) over the touching samples, and the
    # largest force of the run.
    touching = np.flatnonzero(traces.handle_contact > 0)
    plant = reference_arm_plant()
    context = plant.CreateDefaultContext()
    frame_P = plant.GetFrameByName("probe_face")

    def pressing(index):
        plant.SetPositions(context, traces.state[index, :7])
        X_WP = plant.CalcRelativeTransform(context, plant.world_frame(), frame_P)
        return -traces.handle_wrench[index, 3:] @ X_WP.rotation().matrix()[:, 2]

    total = np.array([pressing(i) for i in touching])
    assert figures["handle_touching_normal_mean_n"] == pytest.approx(total.mean())
    largest = np.linalg.norm(traces.handle_wrench[:, 3:], axis=1).max()
    assert figures["handle_force_magnitude_max_n"] == pytest.approx(largest)
    assert largest > 0.0
    # Over samples without the handle's contact: no mean, a zero largest force.
    clear = handle_force_figures(traces, scan, traces.handle_contact == 0)
    assert clear == {
        "handle_touching_normal_mean_n": None,
        "handle_force_magnitude_max_n": 0.0,
    }
    # Over no samples at all: nothing.
    none = handle_force_figures(traces, scan, ~everything)
    assert none == {
        "handle_touching_normal_mean_n": None,
        "handle_force_magnitude_max_n": None,
    }


def test_arm_contact_raises_the_event_and_retracts(wrist_run):
    scenario, _, traces = wrist_run
    t = traces.times
    mode = traces.column("mode").astype(int)
    first_touch = t[np.flatnonzero(traces.arm_contact > 0)[0]]
    events = traces.column("safety_events").astype(int)
    raised = np.flatnonzero(events & SafetyEvent.ARM_CONTACT)
    assert len(raised) > 0
    # Raised within one log period of the first logged contact, and only that.
    assert t[raised[0]] - first_touch <= scenario.log_period + 1e-9
    assert events[-1] == SafetyEvent.ARM_CONTACT
    retract = np.flatnonzero(mode == Mode.RETRACT)
    assert len(retract) > 0 and t[retract[0]] >= t[raised[0]] - 1e-9
    assert mode[-1] == Mode.HOLD


def test_the_retraction_backs_off_along_the_probe_axis_and_clears(wrist_run):
    scenario, _, traces = wrist_run
    plant = reference_arm_plant()
    context = plant.CreateDefaultContext()
    frame_P = plant.GetFrameByName("probe_face")

    def pose(index):
        plant.SetPositions(context, traces.state[index, :7])
        return plant.CalcRelativeTransform(context, plant.world_frame(), frame_P)

    mode = traces.column("mode").astype(int)
    start = np.flatnonzero(mode == Mode.RETRACT)[0]
    X_start, X_end = pose(start), pose(len(mode) - 1)
    z_P = X_start.rotation().matrix()[:, 2]
    backed_off = -(X_end.translation() - X_start.translation()) @ z_P
    safety = scenario.controller.safety
    assert backed_off >= safety.retract_distance - 0.002
    # Clear of the phantom at the end, the handle too.
    assert traces.arm_contact[-1] == 0 and traces.handle_contact[-1] == 0
