"""Acceptance of the station on the default synthetic phantom (cohort seed 0,
patient 0): approach and settle, slide, safety retraction.

Forces are recomputed here from the logged probe wrench and the logged joint angles
(forward kinematics of an independently assembled plant), not read from the
controller's own status.
"""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.control.hybrid_force_position import Mode
from sono_drake.sim.diagram import build_scan_diagram
from sono_drake.sim.run import simulate
from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario

from .conftest import reference_arm_plant

SCENARIOS = DIAGRAMS_DIR / "scan.yaml"


def _normal_force(traces) -> np.ndarray:
    """-(f_probe . z_P) per sample, z_P from forward kinematics of logged q."""
    plant = reference_arm_plant()
    context = plant.CreateDefaultContext()
    frame_P = plant.GetFrameByName("probe_face")
    forces = np.empty(len(traces.times))
    for i, (state, wrench) in enumerate(zip(traces.state, traces.wrench, strict=True)):
        plant.SetPositions(context, state[:7])
        z_P = (
            plant.CalcRelativeTransform(context, plant.world_frame(), frame_P)
            .rotation()
            .matrix()[:, 2]
        )
        forces[i] = -wrench[3:] @ z_P
    return forces


@pytest.fixture(scope="module")
def scan_run(default_volume, phantom_cache):
    scenario = load_scenario(SCENARIOS, "scan")
    scan = build_scan_diagram(scenario, cache_dir=phantom_cache, volume=default_volume)
    traces = simulate(scan, scenario)
    return scenario, scan, traces, _normal_force(traces)


@pytest.fixture(scope="module")
def push_run(default_volume, phantom_cache):
    scenario = load_scenario(SCENARIOS, "push_limit")
    scan = build_scan_diagram(scenario, cache_dir=phantom_cache, volume=default_volume)
    traces = simulate(scan, scenario)
    return scenario, scan, traces, _normal_force(traces)


def test_scan_slides_five_centimetres_at_one_centimetre_per_second(scan_run):
    scenario, scan, _, _ = scan_run
    assert scan.path.length == pytest.approx(0.05, abs=0.002)
    assert scenario.scan_path.speed == 0.01


def test_probe_reaches_contact_and_settles_within_1_5_s(scan_run):
    scenario, scan, traces, force = scan_run
    target = scenario.controller.force_target
    assert target == 6.0
    t = traces.times
    # The probe starts in free space, 1 cm above the skin.
    assert force[0] == pytest.approx(0.0, abs=1e-9)
    assert scenario.scan_path.hover_height == 0.01
    # From 1.5 s until the probe starts to slide, the force stays in 6 +- 0.5 N.
    window = (t >= 1.5) & (t < scan.path.motion_start)
    assert window.sum() > 50
    assert np.all(np.abs(force[window] - target) <= 0.5), force[window].min()


def test_sliding_keeps_the_force_in_band_and_never_loses_contact(scan_run):
    scenario, scan, traces, force = scan_run
    t = traces.times
    slide = (t >= scan.path.motion_start) & (t <= scan.path.motion_end)
    assert slide.sum() > 500
    assert np.all(np.abs(force[slide] - 6.0) <= 2.0), (
        force[slide].min(),
        force[slide].max(),
    )
    # The goal's band is 6 +- 2 N; the station holds 5.93-6.05 N (docs/station.md):
    # a regression of a few tenths of a newton shows here, not only past 2 N.
    assert np.all(np.abs(force[slide] - 6.0) <= 0.3), (
        force[slide].min(),
        force[slide].max(),
    )
    assert np.all(traces.column("mode")[slide] == Mode.CONTACT)
    assert traces.column("contact_loss_count")[-1] == 0
    assert traces.column("safety_events")[-1] == 0


def test_the_face_alone_carries_the_force_of_an_upright_scan(scan_run):
    # An upright probe on the flank: the handle (20 mm behind the face) stays
    # clear, so its own sensor reads nothing while the probe's reads 6 N.
    _, scan, traces, force = scan_run
    assert np.all(traces.handle_contact == 0)
    assert not traces.handle_wrench.any()
    assert force.max() > 5.0


def test_probe_actually_moves_along_the_skin(scan_run):
    _, scan, traces, _ = scan_run
    plant = reference_arm_plant()
    context = plant.CreateDefaultContext()
    frame_P = plant.GetFrameByName("probe_face")

    def probe_position(index):
        plant.SetPositions(context, traces.state[index, :7])
        return plant.CalcRelativeTransform(
            context, plant.world_frame(), frame_P
        ).translation()

    t = traces.times
    start = probe_position(np.searchsorted(t, scan.path.motion_start))
    end = probe_position(np.searchsorted(t, scan.path.motion_end))
    travelled = np.linalg.norm(end - start)
    assert travelled == pytest.approx(scan.path.length, abs=0.005)


def test_push_beyond_the_limit_triggers_the_retraction(push_run):
    scenario, _, traces, force = push_run
    limit = scenario.controller.safety.force_limit
    t = traces.times
    mode = traces.column("mode")
    assert traces.column("force_limit_count")[-1] == 1
    trip = t[np.flatnonzero(mode == Mode.RETRACT)[0]]
    # The commanded force crosses the limit ramping 6 -> 30 N over 2..4 s.
    assert 3.0 < trip < 4.0
    assert force[t < trip].max() == pytest.approx(limit, abs=1.0)
    # Off the skin shortly after the trip, and holding clear at the end.
    after = t > trip + 0.3
    assert np.all(np.abs(force[after]) < 0.05)
    assert mode[-1] == Mode.HOLD
    depth = traces.column("indentation")
    assert depth[-1] <= depth[np.searchsorted(t, trip)] - (
        scenario.controller.safety.retract_distance - 0.002
    )


# ---- realism knobs -------------------------------------------------------------
def _run(name, default_volume, phantom_cache, duration=None, seed=None):
    scenario = load_scenario(SCENARIOS, name)
    if seed is not None:
        scenario.random_seed = seed
    scan = build_scan_diagram(scenario, cache_dir=phantom_cache, volume=default_volume)
    traces = simulate(scan, scenario, duration=duration)
    return scenario, scan, traces


@pytest.fixture(scope="module")
def noisy_run(default_volume, phantom_cache):
    scenario, scan, traces = _run("scan_sensor_noise", default_volume, phantom_cache)
    return scenario, scan, traces, _normal_force(traces)


def test_with_sensor_noise_the_force_settles_and_stays_in_band(noisy_run):
    scenario, scan, traces, force = noisy_run
    sensor = scenario.force_torque_sensor
    assert sensor.force_noise_std > 0 and sensor.lowpass_time_constant > 0
    t = traces.times
    hold = (t >= 1.5) & (t < scan.path.motion_start)
    slide = (t >= scan.path.motion_start) & (t <= scan.path.motion_end)
    # The controller regulates the biased reading to 6 N, so the true force
    # sits one bias (along z_P) above it.
    bias = sensor.force_bias[2]
    assert np.all(np.abs(force[hold] - (6.0 + bias)) <= 0.5)
    assert np.all(np.abs(force[slide] - 6.0) <= 2.0)
    assert np.mean(force[slide]) == pytest.approx(6.0 + bias, abs=0.05)
    assert traces.column("safety_events")[-1] == 0


def test_the_sensor_reading_carries_the_configured_noise(noisy_run):
    scenario, scan, traces, force = noisy_run
    sensor = scenario.force_torque_sensor
    t = traces.times
    slide = (t >= scan.path.motion_start) & (t <= scan.path.motion_end)
    reading = traces.column("normal_force_measured")[slide]
    # The low-pass keeps sigma sqrt(a / (2 - a)) of the white noise (a the gain
    # per plant step); the contact force itself varies far less (< 0.03 N std).
    a = 1.0 - np.exp(-scenario.plant_config.time_step / sensor.lowpass_time_constant)
    expected = sensor.force_noise_std * np.sqrt(a / (2.0 - a))
    assert np.std(reading - force[slide]) == pytest.approx(expected, rel=0.15)
    assert np.mean(force[slide] - reading) == pytest.approx(
        sensor.force_bias[2], abs=0.01
    )


def test_same_seed_gives_identical_station_traces(default_volume, phantom_cache):
    runs = [
        _run("scan_sensor_noise", default_volume, phantom_cache, 0.8, seed)[2]
        for seed in (5, 5, 6)
    ]
    for field in ("status", "torque", "wrench", "wrench_measured", "state"):
        np.testing.assert_array_equal(getattr(runs[0], field), getattr(runs[1], field))
    assert not np.array_equal(runs[0].wrench_measured, runs[2].wrench_measured)


def test_payload_mismatch_still_settles_and_slides_in_band(
    default_volume, phantom_cache
):
    scenario, scan, traces = _run(
        "scan_payload_mismatch", default_volume, phantom_cache
    )
    assert scenario.robot.payload_mass_error > 0
    force = _normal_force(traces)
    t = traces.times
    first_contact = t[np.flatnonzero(traces.column("mode") == Mode.CONTACT)[0]]
    settled = (t >= first_contact + 1.5) & (t < scan.path.motion_start)
    slide = (t >= scan.path.motion_start) & (t <= scan.path.motion_end)
    assert settled.sum() > 20
    assert np.all(np.abs(force[settled] - 6.0) <= 0.5)
    assert np.all(np.abs(force[slide] - 6.0) <= 2.0)
    assert traces.column("safety_events")[-1] == 0


def test_soft_phantom_indents_like_abdominal_tissue(default_volume, phantom_cache):
    scenario, scan, traces = _run("scan_soft_phantom", default_volume, phantom_cache)
    force = _normal_force(traces)
    t = traces.times
    hold = (t >= 1.5) & (t < scan.path.motion_start)
    slide = (t >= scan.path.motion_start) & (t <= scan.path.motion_end)
    assert np.all(np.abs(force[hold] - 6.0) <= 0.5)
    assert np.all(np.abs(force[slide] - 6.0) <= 2.0)
    # Real abdominal tissue indents roughly 10-20 mm at 6 N.
    depth = traces.column("indentation")[hold]
    assert 0.010 <= depth.mean() <= 0.020
