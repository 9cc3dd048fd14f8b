"""The scan diagram: documented port names/sizes; every named scenario builds."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactModel, DiscreteContactApproximation
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from sono_drake.control.hybrid_force_position import STATUS_FIELDS, Mode
from sono_drake.sim.diagram import (
    START_JOINT_MARGIN,
    TWIST_JOINT_MARGIN,
    _best_posture,
    _posture_for_twist,
    _twist_range,
    _wrist_postures,
    build_controlled_station,
    build_scan_diagram,
    expected_twist,
    twist_room,
    twist_slack,
    wrist_flipped,
)
from sono_drake.sim.scenario import (
    ForceTorqueSensorConfig,
    ScanPathConfig,
    Scenario,
    load_scenario,
)

from .test_scenario import NAMED


@pytest.fixture(scope="module")
def small_scan(elliptic_volume, phantom_cache):
    scenario = Scenario(scan_path=ScanPathConfig(waypoints=[[0.0, 0.0]]))
    return build_scan_diagram(scenario, cache_dir=phantom_cache, volume=elliptic_volume)


def _ports(system, kind: str) -> dict:
    count = getattr(system, f"num_{kind}_ports")()
    get = getattr(system, f"get_{kind}_port")
    return {get(i).get_name(): get(i) for i in range(count)}


def test_station_exports_the_documented_ports(small_scan):
    station = small_scan.station.diagram
    inputs = _ports(station, "input")
    outputs = _ports(station, "output")
    assert {name: port.size() for name, port in inputs.items()} == {
        "iiwa_torque_commanded": 7
    }
    assert outputs["iiwa_state_measured"].size() == 14
    assert {"contact_results", "body_poses", "query_object"} <= set(outputs)


def test_the_probe_handle_collides_and_its_contact_is_probe_force(small_scan):
    # The handle's collision is the probe model's handle box (40 x 28 x 80 mm,
    # 20-100 mm behind P), rigid hydroelastic with the gel's friction; it is not
    # an ARM_CONTACT geometry, and the probe wrench reads it with the face.
    station = small_scan.station
    plant, inspector = station.plant, station.scene_graph.model_inspector()
    body = plant.GetBodyByName("probe", station.probe)
    names = {inspector.GetName(g): g for g in plant.GetCollisionGeometriesForBody(body)}
    assert sorted(name.split("::")[-1] for name in names) == [
        "face",
        "handle",
        "holder",
    ]
    handle = station.probe_handle_geometry
    assert handle in names.values() and handle not in station.arm_contact_geometries
    box = inspector.GetShape(handle)
    assert (box.width(), box.depth(), box.height()) == pytest.approx(
        (0.040, 0.028, 0.080)
    )
    X_BodyP = station.probe_frame.GetFixedPoseInBodyFrame()
    p_P = X_BodyP.inverse().multiply(inspector.GetPoseInFrame(handle).translation())
    assert p_P[2] + box.height() / 2 == pytest.approx(-0.020)
    assert p_P[2] - box.height() / 2 == pytest.approx(-0.100)
    props = inspector.GetProximityProperties(handle)
    # Hydroelastic and rigid: a compliant one would carry a modulus.
    assert props.HasProperty("hydroelastic", "compliance_type")
    assert not props.HasProperty("hydroelastic", "hydroelastic_modulus")
    friction = props.GetProperty("material", "coulomb_friction")
    assert friction.dynamic_friction() == pytest.approx(Scenario().phantom.friction)
    assert small_scan.probe_wrench._probe_geometries == {
        station.probe_face_geometry,
        handle,
    }
    # The handle's own sensor reads the handle alone.
    assert small_scan.controlled.handle_wrench._probe_geometries == {handle}


def test_systems_are_named_and_wired(small_scan):
    diagram = small_scan.diagram
    names = {system.get_name() for system in diagram.GetSystems()}
    assert {
        "station",
        "scan_path",
        "controller",
        "probe_wrench",
        "handle_wrench",
        "arm_contact",
        "face_contact",
        "handle_contact",
    } <= names
    # An ideal F/T sensor adds no sensor model.
    assert not {"ft_sensor", "ft_noise"} & names
    assert (
        _ports(small_scan.probe_wrench, "output")["probe_wrench_measured"].size() == 6
    )
    source = _ports(small_scan.scan_path, "output")
    assert set(source) == {"probe_pose_desired", "probe_force_desired"}
    assert source["probe_force_desired"].size() == 1
    controller = _ports(small_scan.controller, "output")
    assert controller["controller_status"].size() == len(STATUS_FIELDS)
    # Every controller input is connected: nothing is left for the user to fix.
    for port in _ports(small_scan.controller, "input").values():
        assert diagram.AreConnected(_source_of(diagram, port), port), port.get_name()


def test_plant_is_lagged_at_2_ms_and_strictly_hydroelastic(small_scan):
    plant = small_scan.station.plant
    assert plant.get_contact_model() == ContactModel.kHydroelastic
    assert (
        plant.get_discrete_contact_approximation()
        == DiscreteContactApproximation.kLagged
    )
    assert plant.time_step() == 0.002


def test_controlled_station_leaves_only_the_targets_open(
    elliptic_volume, phantom_cache
):
    scenario = Scenario(
        force_torque_sensor=ForceTorqueSensorConfig(force_noise_std=0.1)
    )
    builder = DiagramBuilder()
    controlled = build_controlled_station(
        builder, scenario, cache_dir=phantom_cache, volume=elliptic_volume
    )
    names = {system.get_name() for system in builder.GetSystems()}
    assert {"station", "controller", "probe_wrench", "arm_contact"} <= names
    assert {"ft_sensor", "ft_noise"} <= names
    open_inputs = {
        port.get_name()
        for port in _ports(controlled.controller, "input").values()
        if not builder.IsConnectedOrExported(port)
    }
    assert open_inputs == {"probe_pose_desired", "probe_force_desired"}
    # The controller reads the sensor model's output, not the ideal wrench.
    source = builder.connection_map()[
        (
            controlled.controller,
            controlled.controller.GetInputPort("probe_wrench_measured").get_index(),
        )
    ]
    assert source[0] is controlled.ft_sensor


def _source_of(diagram, input_port):
    for (system, index), (source, source_index) in diagram.connection_map().items():
        if system is input_port.get_system() and index == input_port.get_index():
            return source.get_output_port(source_index)
    raise AssertionError(f"{input_port.get_name()} is not connected")


def test_start_configuration_puts_the_probe_above_the_skin(small_scan):
    simulator = Simulator(small_scan.diagram)
    context = simulator.get_mutable_context()
    small_scan.set_initial_conditions(context)
    plant = small_scan.station.plant
    X_WP = plant.CalcRelativeTransform(
        plant.GetMyContextFromRoot(context),
        plant.world_frame(),
        small_scan.station.probe_frame,
    )
    p_start, R_start = small_scan.path.start_pose()
    np.testing.assert_allclose(X_WP.translation(), p_start, atol=1e-4)
    np.testing.assert_allclose(X_WP.rotation().matrix(), R_start, atol=1e-3)


def test_the_flipped_wrist_puts_the_probe_at_the_same_pose(small_scan):
    controlled = small_scan.controlled
    q = np.array(small_scan.q_initial)
    for last in (-2.6, -0.4, 1.2, 2.7):
        q[6] = last
        flipped = wrist_flipped(q)
        np.testing.assert_allclose(
            controlled.probe_pose_W(flipped), controlled.probe_pose_W(q), atol=1e-9
        )
        # Half a turn of joints 5 and 7 toward the middle of their ranges.
        assert abs(flipped[6] - last) == pytest.approx(np.pi)
        assert abs(flipped[6]) < np.pi
        assert flipped[5] == -q[5]


def test_a_start_posture_with_the_last_joint_near_its_limit_gets_room_to_turn(
    small_scan,
):
    controlled = small_scan.controlled
    upper = controlled.limits.position_upper[6]
    q = np.array(small_scan.q_initial)
    q[6] = upper - 0.45  # 0.1 rad of twist left one way past the 0.35 rad margin
    assert twist_room(controlled, q) == pytest.approx(0.1, abs=1e-6)
    X_WP = controlled.probe_pose_W(q)
    roomy = _best_posture(
        controlled, _wrist_postures(controlled, RigidTransform(X_WP), q), 0.0
    )
    # The same probe pose (the IK's tolerance: 1 mm, 0.01 rad) ...
    X = controlled.probe_pose_W(roomy)
    assert np.linalg.norm(X[:3, 3] - X_WP[:3, 3]) < 1e-3
    assert np.abs(X[:3, :3] - X_WP[:3, :3]).max() < 2e-2
    # ... clear of every limit, with the last joint's room both ways.
    assert controlled.joint_margin(roomy) >= START_JOINT_MARGIN
    assert twist_room(controlled, roomy) >= np.deg2rad(45.0)
    # A posture with the last joint mid-range turns as far as its range allows
    # (175 - 20 deg either way: no other posture turns farther): it is kept.
    q[6] = 0.0
    expected = min(upper, -controlled.limits.position_lower[6]) - 0.35
    assert twist_room(controlled, q) == pytest.approx(expected)
    X_WP = RigidTransform(controlled.probe_pose_W(q))
    np.testing.assert_array_equal(
        _best_posture(controlled, _wrist_postures(controlled, X_WP, q), 0.0), q
    )


def test_the_posture_for_an_expected_twist_keeps_room_on_that_side(small_scan):
    controlled = small_scan.controlled
    lower, upper = (
        controlled.limits.position_lower[6],
        controlled.limits.position_upper[6],
    )
    cap = np.deg2rad(175.0)  # closed_loop.MAX_TWIST_RAD
    q = np.array(small_scan.q_initial)
    q[6] = upper - 0.45  # 0.1 rad past the margin toward the upper limit
    flipped = wrist_flipped(q)  # the last joint half a turn lower
    # q's twist range: 0.1 rad one way; the other way the joint has
    # q7 - lower - margin > 175 deg, so the cap.
    ends = sorted(_twist_range(controlled, q), key=abs)
    assert abs(ends[0]) == pytest.approx(0.1) and abs(ends[1]) == pytest.approx(cap)
    assert twist_room(controlled, q) < twist_room(controlled, flipped)
    # A turn of 0.95 x 175 deg toward q's free side: q keeps the 0.1 rad behind
    # it and 0.05 x 175 deg ahead ...
    expected = 0.95 * ends[1]
    assert twist_slack(controlled, q, expected) == pytest.approx(min(0.1, 0.05 * cap))
    # ... while the flipped wrist, its last joint q7 - pi, has only
    # q7 - pi - lower - margin that way: the turn does not fit.
    room = flipped[6] - lower - TWIST_JOINT_MARGIN
    assert twist_slack(controlled, flipped, expected) == pytest.approx(
        room - abs(expected)
    )
    assert twist_slack(controlled, flipped, expected) < 0
    assert twist_slack(controlled, q, 0.0) == pytest.approx(twist_room(controlled, q))
    # The choice: q for the expected turn, the flipped wrist with no expectation.
    np.testing.assert_array_equal(_best_posture(controlled, [flipped, q], expected), q)
    np.testing.assert_array_equal(_best_posture(controlled, [q, flipped], 0.0), flipped)
    # The start rule keeps the roomiest posture (flipped) while it holds the
    # expected twist with 45 deg to spare, and takes q only when it does not.
    needed = np.deg2rad(45.0)
    small = np.sign(expected) * 0.2
    assert twist_slack(controlled, flipped, small) >= needed
    for wanted, turn in ((flipped, small), (q, expected)):
        chosen = _posture_for_twist(controlled, flipped, [q, flipped], turn, needed)
        np.testing.assert_array_equal(chosen, wanted)
    # Where no other posture has more room around the turn, the roomiest stays
    # even short of the 45 deg: toward q's cramped side the flipped wrist holds
    # the turn with a few degrees to spare, q not at all.
    hard = -expected
    assert twist_slack(controlled, q, hard) < twist_slack(controlled, flipped, hard)
    chosen = _posture_for_twist(controlled, flipped, [q, flipped], hard, needed)
    np.testing.assert_array_equal(chosen, flipped)


def test_the_roomiest_posture_stays_while_it_holds_the_expected_twist(small_scan):
    controlled = small_scan.controlled
    cap = np.deg2rad(175.0)
    roomiest = np.array(small_scan.q_initial)
    roomiest[6] = 0.0  # 175 - 20 deg either way
    other = roomiest.copy()
    other[6] = -1.0  # the cap (175 deg) one way, 155 - 57 deg the other
    assert twist_room(controlled, roomiest) > twist_room(controlled, other)
    far = max(_twist_range(controlled, other), key=abs)
    assert abs(far) == pytest.approx(cap)
    expected = np.sign(far) * 1.5  # 86 deg toward the other posture's far side
    # Hand-derived: roomiest keeps 155 - 86 = 69 deg, the other 175 - 86 = 89.
    limits = controlled.limits
    room = min(limits.position_upper[6], -limits.position_lower[6])
    room -= TWIST_JOINT_MARGIN
    assert twist_slack(controlled, roomiest, expected) == pytest.approx(room - 1.5)
    assert twist_slack(controlled, other, expected) == pytest.approx(cap - 1.5)
    # The most room around the turn is the other posture's, but the roomiest
    # holds the turn with more than 45 deg to spare, so it stays.
    postures = [roomiest, other]
    np.testing.assert_array_equal(_best_posture(controlled, postures, expected), other)
    needed = np.deg2rad(45.0)
    kept = _posture_for_twist(controlled, roomiest, postures, expected, needed)
    np.testing.assert_array_equal(kept, roomiest)
    # Asked for 75 deg to spare, it gives way.
    moved = _posture_for_twist(controlled, roomiest, postures, expected, 1.3)
    np.testing.assert_array_equal(moved, other)


def test_the_expected_twist_turns_the_start_array_onto_the_prior():
    from types import SimpleNamespace

    # C is B turned 90 deg about z; the start pose's beam along -y_B, array along
    # +x_B (docs/architecture.md's anterior view).
    X_CB = np.eye(4)
    X_CB[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    X_BP = np.eye(4)
    X_BP[:3, :3] = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])

    def patient(direction_C):
        scene = SimpleNamespace(X_CB=X_CB)
        return SimpleNamespace(scene=scene, array_prior_C=direction_C)

    # The prior +z_C = +z_B = y_P: about the beam z_P, x_P turns onto y_P by +90 deg.
    z_C = np.array([0.0, 0.0, 1.0])
    assert expected_twist(patient(z_C), X_BP) == pytest.approx(np.deg2rad(90.0))
    # Its tilt toward the beam does not count (projected onto the face plane).
    tilted = np.array([0.0, 0.0, 1.0]) + 0.5 * (X_CB[:3, :3] @ [0.0, -1.0, 0.0])
    assert expected_twist(patient(tilted), X_BP) == pytest.approx(np.deg2rad(90.0))
    # +x_B is +y_C: no turn; -y_C: half a turn.
    assert expected_twist(patient(np.array([0.0, 1.0, 0.0])), X_BP) == pytest.approx(0)
    assert abs(expected_twist(patient(np.array([0.0, -1.0, 0.0])), X_BP)) == (
        pytest.approx(np.pi)
    )
    # No prior, or one along the beam or within 30 deg of it: no expectation.
    assert expected_twist(patient(None), X_BP) == 0.0
    beam_C = X_CB[:3, :3] @ [0.0, -1.0, 0.0]
    assert expected_twist(patient(beam_C), X_BP) == 0.0
    near_beam = beam_C + np.tan(np.deg2rad(25.0)) * z_C  # 25 deg off the beam
    assert expected_twist(patient(near_beam), X_BP) == 0.0
    off_beam = beam_C + np.tan(np.deg2rad(35.0)) * z_C  # 35 deg off: it counts
    assert expected_twist(patient(off_beam), X_BP) == pytest.approx(np.pi / 2)


@pytest.mark.parametrize("path,name", NAMED, ids=[n for _, n in NAMED])
def test_named_scenario_builds_and_steps(path, name, default_volume, phantom_cache):
    scenario = load_scenario(path, name)
    scan = build_scan_diagram(scenario, cache_dir=phantom_cache, volume=default_volume)
    simulator = Simulator(scan.diagram)
    context = simulator.get_mutable_context()
    scan.set_initial_conditions(context)
    simulator.Initialize()
    simulator.AdvanceTo(0.02)
    status = scan.controller.GetOutputPort("controller_status").Eval(
        scan.controller.GetMyContextFromRoot(context)
    )
    assert Mode(int(status[0])) == Mode.APPROACH
    assert np.all(np.isfinite(status))
