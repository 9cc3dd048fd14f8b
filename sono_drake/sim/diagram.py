"""The simulation diagrams: the ONLY place where systems are connected.

``build_controlled_station(builder, scenario)`` adds the controlled station that
every diagram shares, and leaves the controller's targets unconnected:

    station --iiwa_state_measured------------------------------------> controller
    station --contact_results, body_poses--> probe_wrench --probe_wrench--+
        [optional: --> ft_sensor (noise <- ft_noise RandomSource) -->]    |
                                         --probe_wrench_measured-------> controller
    station --contact_results, body_poses--> handle_wrench (logged only)
    station --contact_results--> arm_contact --arm_contact-----------> controller
    station --contact_results--> face_contact, handle_contact (logged only)
    controller --iiwa_torque_commanded--> station
    (open: controller.probe_pose_desired, controller.probe_force_desired)

``build_scan_diagram(scenario)`` drives it with a precomputed scan path:

    scan_path (ProbePoseSource) --probe_pose_desired, probe_force_desired--> controller

``build_navigation_diagram(scenario, setup)`` closes the loop through the anatomy:

    station --body_poses, contact_results--> observer (AnatomyGraphObserver)
    observer --observation--> planner (WorldModelPlanner)
    controller --controller_status--> planner
    planner --probe_pose_desired, probe_force_desired--> controller
    [optional recorder (McapRecorder) <-- station, probe_wrench, handle_wrench,
        handle_contact, controller, observer, planner]

``build_replay_diagram(station, meshcat, publish_period)`` shows a station
(uncontrolled; sim/replay.py sets its joint angles) in Meshcat:

    station --query_object--> visualizer (MeshcatVisualizer)

Systems are added by name (station, controller, probe_wrench, handle_wrench,
arm_contact, face_contact, handle_contact, ft_sensor + ft_noise when the sensor is
not ideal, scan_path); loggers record controller_status, iiwa_torque_commanded and
iiwa_state_measured every ``scenario.log_period``, and the signals computed from
the contact results (the true probe wrench, the handle's share of it, the wrench
the controller sees, the arm's, face's and handle's contact counts) every plant
step (``CONTACT_SIGNALS``; sim/run.py picks the samples at the log times: a logger
between two plant steps would make the plant solve the contact problem once more).
A navigation diagram also logs the planner's status vector.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, OutputPort
from pydrake.systems.primitives import LogVectorOutput, RandomSource, VectorLogSink

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.control.hybrid_force_position import RobotLimits
from sono_drake.errors import SetupError
from sono_drake.sim.probe_ik import solve_probe_ik
from sono_drake.sim.scan_path import ScanPath, make_scan_path
from sono_drake.sim.scenario import MAX_SIMULATION_S, Scenario
from sono_drake.sim.station import (
    PROBE_FRAME,
    Station,
    build_station,
    make_controller_plant,
    robot_limits,
)
from sono_drake.sim.systems.anatomy_observer import AnatomyGraphObserver
from sono_drake.sim.systems.contact_monitor import ContactMonitor
from sono_drake.sim.systems.force_torque_sensor import ForceTorqueSensorModel
from sono_drake.sim.systems.hybrid_controller import HybridForcePositionController
from sono_drake.sim.systems.probe_pose_source import ProbePoseSource
from sono_drake.sim.systems.probe_wrench import ProbeWrenchSensor
from sono_drake.sim.systems.world_model_planner import WorldModelPlanner

# The contact monitors (ContactMonitor), each named after its one output port and
# held by ControlledStation under that name: arm links + holder, face, handle.
CONTACT_COUNTS = ("arm_contact", "face_contact", "handle_contact")


@dataclass
class ControlledStation:
    """The station with its controller and sensors, as added to a builder."""

    station: Station
    controller: HybridForcePositionController
    probe_wrench: ProbeWrenchSensor
    # The same sensor on the handle alone (logged): the handle's share of
    # probe_wrench, which a flange F/T sensor cannot tell apart.
    handle_wrench: ProbeWrenchSensor
    # Contact counts: arm links + holder (the controller's ARM_CONTACT input),
    # the probe's face and its handle (logged).
    arm_contact: ContactMonitor
    face_contact: ContactMonitor
    handle_contact: ContactMonitor
    # The F/T sensor model (None when the scenario's sensor is ideal).
    ft_sensor: ForceTorqueSensorModel | None
    # The controller's own model of the arm + probe (kinematics, gravity) and its
    # context (which carries a payload-mass mismatch).
    controller_plant: MultibodyPlant
    controller_plant_context: Context
    limits: RobotLimits

    @property
    def probe_wrench_measured(self) -> OutputPort:
        """The wrench the controller sees (after the sensor model, if any)."""
        system = self.ft_sensor if self.ft_sensor is not None else self.probe_wrench
        return system.GetOutputPort("probe_wrench_measured")

    def solve_configuration(
        self, X_WP: RigidTransform, posture_seed: np.ndarray
    ) -> np.ndarray:
        """Joint angles (rad) putting the probe frame P at X_WP.

        Tries ``posture_seed`` first; when it does not converge (poses far from
        it: a flank view, a rotated array), the seed with the wrist (joint 6)
        flipped and the last joint turned over its range, keeping the solution
        clear of the joint limits (0.3 rad) with the last joint nearest the middle
        of its range (deterministic).

        Raises:
            ValueError: no seed reaches the pose (the first seed's error).
        """
        seed = np.asarray(posture_seed, float)
        frame = self.controller_plant.GetFrameByName(PROBE_FRAME)
        seeds = [seed]
        for q5 in (seed[5], -seed[5]):
            for q6 in np.linspace(-2.8, 2.8, 8):
                candidate = seed.copy()
                candidate[5], candidate[6] = q5, q6
                seeds.append(candidate)
        first_error = None
        best, best_margin = None, -np.inf
        for candidate in seeds:
            try:
                q = solve_probe_ik(
                    self.controller_plant, frame, X_WP, candidate, self.limits
                )
            except ValueError as error:
                first_error = first_error or error
                continue
            if candidate is seed:
                return q  # the seed posture itself reaches: keep it
            # Clear of every limit first; then the last joint nearest the middle
            # of its range (it turns with the array direction during a scan).
            margin = min(self.joint_margin(q), 0.3) - 0.1 * abs(q[6])
            if margin > best_margin + 1e-9:
                best, best_margin = q, margin
        if best is None:
            raise first_error
        return best

    def probe_pose_W(self, q: np.ndarray) -> np.ndarray:
        """X_WP (4, 4) of joint angles q, by the controller model's kinematics."""
        plant = self.controller_plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, np.asarray(q, float))
        return plant.CalcRelativeTransform(
            context, plant.world_frame(), plant.GetFrameByName(PROBE_FRAME)
        ).GetAsMatrix4()

    def joint_margin(self, q: np.ndarray) -> float:
        """Smallest distance (rad) of q to a joint limit."""
        lower, upper = self.limits.position_lower, self.limits.position_upper
        return float(np.minimum(q - lower, upper - q).min())

    def set_arm_state(self, root_context: Context, q: np.ndarray) -> None:
        """Arm at rest at q (call before Simulator.Initialize)."""
        plant = self.station.plant
        plant_context = plant.GetMyMutableContextFromRoot(root_context)
        plant.SetPositions(plant_context, self.station.iiwa, q)
        plant.SetVelocities(plant_context, self.station.iiwa, np.zeros(7))


def build_controlled_station(
    builder: DiagramBuilder,
    scenario: Scenario,
    cache_dir: str | Path | None = None,
    volume: LabelVolume | None = None,
) -> ControlledStation:
    """Add station + controller + probe wrench (+ F/T sensor model) + arm-contact
    monitor to ``builder`` and connect them (module docstring).

    The controller's ``probe_pose_desired`` and ``probe_force_desired`` inputs stay
    open for the caller.  Random sources (sensor noise) are seeded by
    ``Diagram.SetRandomContext`` with the scenario's random_seed (sim/run.py).
    """
    station = build_station(scenario, cache_dir=cache_dir, volume=volume)
    builder.AddNamedSystem("station", station.diagram)
    plant = station.plant

    controller_plant = make_controller_plant()
    controller_plant_context = controller_plant.CreateDefaultContext()
    error = scenario.robot.payload_mass_error
    if error != 0.0:
        model_probe = controller_plant.GetBodyByName("probe")
        model_probe.SetMass(
            controller_plant_context, model_probe.default_mass() + error
        )
    limits = robot_limits(plant, station.iiwa)
    controller = builder.AddNamedSystem(
        "controller",
        HybridForcePositionController(
            controller_plant,
            controller_plant.GetFrameByName(PROBE_FRAME),
            scenario.controller,
            limits,
            plant_context=controller_plant_context,
        ),
    )
    probe_body = plant.GetBodyByName("probe", station.probe)
    probe_wrench = builder.AddNamedSystem(
        "probe_wrench",
        ProbeWrenchSensor(
            plant,
            probe_body,
            station.probe_frame,
            geometries=[station.probe_face_geometry, station.probe_handle_geometry],
        ),
    )
    handle_wrench = builder.AddNamedSystem(
        "handle_wrench",
        ProbeWrenchSensor(
            plant,
            probe_body,
            station.probe_frame,
            geometries=[station.probe_handle_geometry],
        ),
    )
    watched = (
        station.arm_contact_geometries,
        [station.probe_face_geometry],
        [station.probe_handle_geometry],
    )
    monitors = {
        name: builder.AddNamedSystem(name, ContactMonitor(geometries, name))
        for name, geometries in zip(CONTACT_COUNTS, watched, strict=True)
    }
    for system in (probe_wrench, handle_wrench, *monitors.values()):
        builder.Connect(
            station.diagram.GetOutputPort("contact_results"),
            system.GetInputPort("contact_results"),
        )
    for system in (probe_wrench, handle_wrench):
        builder.Connect(
            station.diagram.GetOutputPort("body_poses"),
            system.GetInputPort("body_poses"),
        )

    ft_sensor = None
    sensor_config = scenario.force_torque_sensor
    if not sensor_config.is_ideal:
        # The sensor samples at the plant step (the fastest the wrench changes).
        period = scenario.plant_config.time_step
        ft_sensor = builder.AddNamedSystem(
            "ft_sensor",
            ForceTorqueSensorModel(
                sensor_config,
                period,
                probe_body.index(),
                station.probe_frame.GetFixedPoseInBodyFrame().rotation(),
            ),
        )
        noise = builder.AddNamedSystem(
            "ft_noise", RandomSource(RandomDistribution.kGaussian, 6, period)
        )
        builder.Connect(noise.get_output_port(0), ft_sensor.GetInputPort("noise"))
        builder.Connect(
            probe_wrench.GetOutputPort("probe_wrench_measured"),
            ft_sensor.GetInputPort("probe_wrench"),
        )
        builder.Connect(
            station.diagram.GetOutputPort("body_poses"),
            ft_sensor.GetInputPort("body_poses"),
        )

    handles = ControlledStation(
        station=station,
        controller=controller,
        probe_wrench=probe_wrench,
        handle_wrench=handle_wrench,
        arm_contact=monitors["arm_contact"],
        face_contact=monitors["face_contact"],
        handle_contact=monitors["handle_contact"],
        ft_sensor=ft_sensor,
        controller_plant=controller_plant,
        controller_plant_context=controller_plant_context,
        limits=limits,
    )
    builder.Connect(
        handles.probe_wrench_measured,
        controller.GetInputPort("probe_wrench_measured"),
    )
    builder.Connect(
        monitors["arm_contact"].GetOutputPort("arm_contact"),
        controller.GetInputPort("arm_contact"),
    )
    builder.Connect(
        station.diagram.GetOutputPort("iiwa_state_measured"),
        controller.GetInputPort("iiwa_state_measured"),
    )
    builder.Connect(
        controller.GetOutputPort("iiwa_torque_commanded"),
        station.diagram.GetInputPort("iiwa_torque_commanded"),
    )
    return handles


# Logged signals computed from the plant's contact results.  They are logged at
# every plant step, not at the log period: evaluated at a time between two steps
# (5 ms after a 4 ms step) they make the plant solve its contact problem for that
# time, and the next step solves it again; at a step's own time they share that
# step's solve.  Between steps the plant state, and so each of these signals, is
# constant.
CONTACT_SIGNALS = ("wrench", "handle_wrench", "wrench_measured", *CONTACT_COUNTS)


class _ControlledDiagram:
    """What every built diagram offers: its controlled station (``controlled``)
    and the arm's start (``q_initial``)."""

    @property
    def station(self) -> Station:
        return self.controlled.station

    @property
    def controller(self) -> HybridForcePositionController:
        return self.controlled.controller

    def set_initial_conditions(self, root_context: Context) -> None:
        """Arm at rest at q_initial (call before Simulator.Initialize)."""
        self.controlled.set_arm_state(root_context, self.q_initial)


@dataclass
class ScanDiagram(_ControlledDiagram):
    """A built scan diagram, its named systems and the initial configuration."""

    diagram: Diagram
    controlled: ControlledStation
    scan_path: ProbePoseSource
    path: ScanPath
    # Start joint angles (rad): the probe hovering above the first skin point.
    q_initial: np.ndarray
    # Logged signals by name: status, torque, state (every log period) and the
    # CONTACT_SIGNALS wrench, handle_wrench, wrench_measured and the contact
    # counts (every plant step).
    loggers: dict[str, VectorLogSink] = field(default_factory=dict)

    @property
    def probe_wrench(self) -> ProbeWrenchSensor:
        return self.controlled.probe_wrench


def build_scan_diagram(
    scenario: Scenario,
    cache_dir: str | Path | None = None,
    volume: LabelVolume | None = None,
) -> ScanDiagram:
    """The controlled station driven along the scenario's scan path, with loggers.

    Args:
        scenario: a loaded scenario.
        cache_dir: phantom mesh cache root (default $SONO_DRAKE_CACHE or
            ~/.cache/sono_drake).
        volume: the patient's LabelVolume if already loaded.
    Raises:
        ValueError: the scan path leaves the body or its start is out of reach.
    """
    builder = DiagramBuilder()
    controlled = build_controlled_station(
        builder, scenario, cache_dir=cache_dir, volume=volume
    )
    station, controller = controlled.station, controlled.controller
    # Without a duration the run takes the path's own: bounded like any run's.
    path = make_scan_path(
        scenario.scan_path,
        station.surface,
        station.X_WB.GetAsMatrix4(),
        max_duration=None if scenario.simulation_duration else MAX_SIMULATION_S,
    )
    scan_path = builder.AddNamedSystem(
        "scan_path", ProbePoseSource(path, scenario.controller.force_target)
    )
    builder.Connect(
        scan_path.GetOutputPort("probe_pose_desired"),
        controller.GetInputPort("probe_pose_desired"),
    )
    builder.Connect(
        scan_path.GetOutputPort("probe_force_desired"),
        controller.GetInputPort("probe_force_desired"),
    )

    loggers = _add_station_loggers(
        builder, controlled, scenario.log_period, scenario.plant_config.time_step
    )

    p_start, R_start = path.start_pose()
    q_initial = controlled.solve_configuration(
        RigidTransform(RotationMatrix(R_start), p_start), scenario.robot.posture_seed
    )
    diagram = builder.Build()
    diagram.set_name("scan")
    return ScanDiagram(
        diagram=diagram,
        controlled=controlled,
        scan_path=scan_path,
        path=path,
        q_initial=q_initial,
        loggers=loggers,
    )


def _add_station_loggers(
    builder, controlled: ControlledStation, period: float, step: float
):
    """VectorLogSinks of the controlled station's signals, as in the scan diagram:
    CONTACT_SIGNALS every plant ``step``, the others every ``period``."""
    controller, station = controlled.controller, controlled.station
    loggers = {
        "status": LogVectorOutput(
            controller.GetOutputPort("controller_status"), builder, period
        ),
        "torque": LogVectorOutput(
            controller.GetOutputPort("iiwa_torque_commanded"), builder, period
        ),
        "state": LogVectorOutput(
            station.diagram.GetOutputPort("iiwa_state_measured"), builder, period
        ),
        "wrench": LogVectorOutput(
            controlled.probe_wrench.GetOutputPort("probe_wrench_measured"),
            builder,
            step,
        ),
        "handle_wrench": LogVectorOutput(
            controlled.handle_wrench.GetOutputPort("probe_wrench_measured"),
            builder,
            step,
        ),
        "wrench_measured": LogVectorOutput(
            controlled.probe_wrench_measured, builder, step
        ),
        **{
            name: LogVectorOutput(
                getattr(controlled, name).GetOutputPort(name), builder, step
            )
            for name in CONTACT_COUNTS
        },
    }
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    return loggers


@dataclass
class NavigationDiagram(_ControlledDiagram):
    """A built closed-loop navigation diagram and its named systems."""

    diagram: Diagram
    controlled: ControlledStation
    observer: AnatomyGraphObserver
    planner: WorldModelPlanner
    # The probe's start on the skin (B) and the arm's start (probe hovering above).
    X_BP_start: np.ndarray
    q_initial: np.ndarray
    loggers: dict[str, VectorLogSink] = field(default_factory=dict)
    recorder: object = None
    # The loop's twist bound from the start posture (rad;
    # ``ClosedLoopSettings.twist_range_rad``).
    twist_range_rad: tuple[float, float] = (0.0, 0.0)


def build_navigation_diagram(
    scenario: Scenario,
    setup,
    cache_dir: str | Path | None = None,
    recorder_factory=None,
) -> NavigationDiagram:
    """The controlled station closed through observer and planner (module docstring).

    Args:
        scenario: a navigation scenario (``scenario.navigation.target`` set).
        setup: ``sim.navigation.NavigationSetup`` (patient, goal set, model, start).
        recorder_factory: optional ``(builder, handles) -> system`` that adds and
            connects a recorder (the MCAP log); ``handles`` is this function's
            NavigationDiagram before Build (diagram None).
    Raises:
        ValueError: the start pose is out of the arm's reach.
    """
    from sono_drake.planning.closed_loop import ClosedLoopPlanner, ClosedLoopSettings
    from sono_drake.planning.observation_noise import observation_model

    nav = scenario.navigation
    builder = DiagramBuilder()
    controlled = build_controlled_station(
        builder, scenario, cache_dir=cache_dir, volume=setup.volume
    )
    station, controller = controlled.station, controlled.controller
    plant = station.plant
    probe_body = plant.GetBodyByName("probe", station.probe)
    observer = builder.AddNamedSystem(
        "observer",
        AnatomyGraphObserver(
            setup.volume,
            setup.patient.scene.extractor,
            station.X_WB,
            probe_body.index(),
            station.probe_frame.GetFixedPoseInBodyFrame(),
            station.probe_face_geometry,
            period=1.0 / nav.imaging_rate_hz,
            coupling_force_n=nav.coupling_force_n,
            coupling_offset_m=1e-3 * nav.coupling_offset_mm,
            imaging_pose=lambda X_BP: setup.patient.scene.project(X_BP)[0],
        ),
    )
    builder.Connect(
        station.diagram.GetOutputPort("body_poses"),
        observer.GetInputPort("body_poses"),
    )
    builder.Connect(
        station.diagram.GetOutputPort("contact_results"),
        observer.GetInputPort("contact_results"),
    )
    settings = ClosedLoopSettings(
        period=nav.planner_period,
        latency=nav.latency_s,
        budget=nav.budget,
        execute_steps=nav.execute_steps,
        on_no_goal_plan=nav.on_no_goal_plan,
        random_seed=scenario.random_seed,
    )
    X_BP_start, q_initial = _reachable_start(controlled, scenario, setup)
    settings = replace(settings, twist_range_rad=_twist_range(controlled, q_initial))
    loop = ClosedLoopPlanner(
        setup.patient, setup.imaginer, setup.planner_config, settings, X_BP_start
    )
    planner = builder.AddNamedSystem(
        "planner",
        WorldModelPlanner(
            loop,
            station.X_WB,
            scenario.controller.force_target,
            observe=(
                observation_model(nav.observation_noise)
                if nav.observation_noise > 0
                else None
            ),
            noise_seed=scenario.random_seed,
        ),
    )
    builder.Connect(
        observer.GetOutputPort("observation"), planner.GetInputPort("observation")
    )
    builder.Connect(
        controller.GetOutputPort("controller_status"),
        planner.GetInputPort("controller_status"),
    )
    builder.Connect(
        planner.GetOutputPort("probe_pose_desired"),
        controller.GetInputPort("probe_pose_desired"),
    )
    builder.Connect(
        planner.GetOutputPort("probe_force_desired"),
        controller.GetInputPort("probe_force_desired"),
    )
    loggers = _add_station_loggers(
        builder, controlled, scenario.log_period, scenario.plant_config.time_step
    )
    loggers["planner"] = LogVectorOutput(
        planner.GetOutputPort("planner_status"), builder, scenario.log_period
    )
    loggers["planner"].set_name("log_planner")

    handles = NavigationDiagram(
        diagram=None,
        controlled=controlled,
        observer=observer,
        planner=planner,
        X_BP_start=np.asarray(X_BP_start),
        q_initial=q_initial,
        loggers=loggers,
        twist_range_rad=settings.twist_range_rad,
    )
    if recorder_factory is not None:
        handles.recorder = recorder_factory(builder, handles)
    handles.diagram = builder.Build()
    handles.diagram.set_name("navigation")
    return handles


# A start posture closer than this to a joint limit (rad) is not used: the
# controller's joint-limit zone is 0.1 rad and the trial must be able to move.
START_JOINT_MARGIN = 0.3


def _reachable_start(controlled: ControlledStation, scenario: Scenario, setup):
    """(X_BP, q) of the ``navigation.start_index``-th start candidate of ``setup``
    the arm reaches with the probe hovering ``scan_path.hover_height`` above it,
    at least START_JOINT_MARGIN from every joint limit.

    ``navigation.start_posture``:
    - "roomiest": of the postures reaching the start (``_wrist_postures``), the
      one with the most room to turn the probe about its axis either way
      (``twist_room``); a start needs ``navigation.start_twist_room_deg`` of it;
    - "twist_prior" (the default): the same starts, in the roomiest posture
      unless that leaves less than ``start_twist_room_deg`` around the twist the
      target view will likely need (``_posture_for_twist``);
    - "first": the IK's first posture, no room required.

    An explicit ``start_q`` is the only candidate, and only its joint margin is
    required."""
    X_WB = controlled.station.X_WB.GetAsMatrix4()
    nav = scenario.navigation
    explicit = bool(nav.start_q)
    wanted = 0 if explicit else nav.start_index
    choose = nav.start_posture != "first"
    room = 0.0 if explicit or not choose else np.deg2rad(nav.start_twist_room_deg)
    reachable = 0
    error = None
    for X_BP in setup.start_candidates:
        X_WP = X_WB @ X_BP
        X_WP[:3, 3] -= scenario.scan_path.hover_height * X_WP[:3, 2]
        X_WP = RigidTransform(X_WP)
        try:
            q = controlled.solve_configuration(X_WP, scenario.robot.posture_seed)
        except ValueError as exc:
            error = error or exc
            continue
        if choose:
            postures = _wrist_postures(controlled, X_WP, q)
            q = _best_posture(controlled, postures, 0.0)
        if controlled.joint_margin(q) < START_JOINT_MARGIN:
            continue  # reachable, but with no room to move
        if room > 0 and twist_room(controlled, q) < room:
            continue  # the probe could barely turn about its axis one way
        if reachable == wanted:
            if nav.start_posture == "twist_prior":
                q = _posture_for_twist(
                    controlled,
                    q,
                    postures,
                    expected_twist(setup.patient, X_BP),
                    np.deg2rad(nav.start_twist_room_deg),
                )
            return np.asarray(X_BP), q
        reachable += 1
    raise SetupError(
        f"only {reachable} of {len(setup.start_candidates)} start candidates are in "
        f"the arm's reach with room to move; navigation.start_index {wanted} is "
        "out of range" + (f" ({error})" if error else "")
    )


def wrist_flipped(q: np.ndarray) -> np.ndarray:
    """The iiwa's other wrist solution for the same probe pose.

    Joints 5, 6 and 7 of the LBR iiwa meet at one point (a spherical wrist), and
    Rz(a) Ry(b) Rz(c) = Rz(a + pi) Ry(-b) Rz(c + pi): turning joints 5 and 7 by half
    a turn each (toward the middle of their ranges) and mirroring joint 6 puts the
    flange where q put it.  The two postures differ in where the last joint sits
    in its range, so in how far the probe can turn about its axis.
    """
    flipped = np.array(q, float)
    for i in (4, 6):
        flipped[i] += -np.pi if flipped[i] > 0 else np.pi
    flipped[5] = -flipped[5]
    return flipped


def _posture_for_twist(
    controlled: ControlledStation,
    roomiest: np.ndarray,
    postures: list[np.ndarray],
    expected: float,
    needed: float,
) -> np.ndarray:
    """The start posture for an expected twist (rad, ``expected_twist``): the
    roomiest posture while it keeps ``needed`` rad around the turn from 0 to
    ``expected`` (``twist_slack``), else the posture of ``postures`` (those clear
    of the joint limits by START_JOINT_MARGIN) with the most, the roomiest on
    ties.

    The prediction is uncertain (within 31 degrees on the seed-0 phantom trials,
    and a start's first moves can go either way), so it overrides the room both
    ways only where that room would not hold the expected twist.
    """
    if twist_slack(controlled, roomiest, expected) >= needed:
        return roomiest
    clear = [p for p in postures if controlled.joint_margin(p) >= START_JOINT_MARGIN]
    return _best_posture(controlled, [roomiest, *clear], expected)


def twist_room(controlled: ControlledStation, q: np.ndarray) -> float:
    """How far (rad) the probe can turn about its axis from q in its tighter
    direction (``_twist_range``)."""
    return twist_slack(controlled, q, 0.0)


def twist_slack(controlled: ControlledStation, q: np.ndarray, expected: float) -> float:
    """The room (rad) the probe keeps beyond a turn from the start to ``expected``
    (rad about its axis) in posture q: the least margin of the interval between 0
    and ``expected`` inside ``_twist_range`` (negative when it does not fit).
    With ``expected`` 0 it is ``twist_room``."""
    low, high = _twist_range(controlled, q)
    return min(high - max(expected, 0.0), min(expected, 0.0) - low)


# Below this in-plane share of the array prior (sine of its angle to the start's
# beam: 30 degrees) the prior says nothing about the twist.
MIN_PRIOR_IN_PLANE = 0.5


def expected_twist(patient, X_BP: np.ndarray) -> float:
    """The turn (rad, in (-pi, pi]) about the probe axis from the start pose
    X_BP's array direction to the target's array prior
    (``PatientTarget.array_prior_C``, mapped to B and projected onto the start's
    face plane), signed as ``closed_loop.twist_angle``; 0 without a prior or when
    the prior lies within 30 degrees of the beam (``MIN_PRIOR_IN_PLANE``).  A
    turn beyond the loop's +-175 degree bound fits no posture; the start posture
    rule then keeps the roomiest unless another holds more of it.

    Across the 20 seed-0 phantom trials of the default scenario this predicted the
    twist at the trial's end to within 31 degrees (median 5).  Only the training
    views' mean direction enters, never the trial patient's view poses."""
    if patient.array_prior_C is None:
        return 0.0
    R_CB = patient.scene.X_CB[:3, :3]
    direction = R_CB.T @ np.asarray(patient.array_prior_C, float)
    z, x = X_BP[:3, 2], X_BP[:3, 0]
    projected = direction - np.dot(direction, z) * z
    if np.linalg.norm(projected) < MIN_PRIOR_IN_PLANE * np.linalg.norm(direction):
        return 0.0  # the prior's array points along the beam: no direction
    return float(np.arctan2(np.dot(z, np.cross(x, projected)), np.dot(x, projected)))


# Elbow (joint 3) angles tried per wrist posture by _wrist_postures.
ELBOW_SEEDS = 5


def _wrist_postures(
    controlled: ControlledStation, X_WP: RigidTransform, q: np.ndarray
) -> list[np.ndarray]:
    """Postures reaching X_WP: q itself (not checked: the caller checks the
    posture it keeps), then those of the IK seeded with q's flipped wrist
    (``wrist_flipped``) or with either's elbow (joint 3) swung over its range
    that keep START_JOINT_MARGIN from every limit (deterministic).

    They differ in where the last joint sits in its range, so in how far the probe
    can turn about its axis each way (``_twist_range``).
    """
    lower = controlled.limits.position_lower + 0.15
    upper = controlled.limits.position_upper - 0.15
    frame = controlled.controller_plant.GetFrameByName(PROBE_FRAME)
    seeds = [wrist_flipped(q)]  # (q itself is already a solution)
    for base in (wrist_flipped(q), q):
        for elbow in np.linspace(-2.4, 2.4, ELBOW_SEEDS):
            swung = base.copy()
            swung[2] = elbow
            seeds.append(swung)
    postures = [q]
    for seed in seeds:
        try:
            other = solve_probe_ik(
                controlled.controller_plant,
                frame,
                X_WP,
                np.clip(seed, lower, upper),
                controlled.limits,
            )
        except ValueError:
            continue
        if controlled.joint_margin(other) >= START_JOINT_MARGIN:
            postures.append(other)
    return postures


def _best_posture(
    controlled: ControlledStation, postures: list[np.ndarray], expected: float
) -> np.ndarray:
    """The posture with the most ``twist_slack`` around ``expected`` (with 0: the
    roomiest either way); a later one must beat an earlier by more than 1e-6 rad
    (ties: the earlier).

    A navigation trial turns the probe about its axis as the plan asks, within the
    last joint's range (``ClosedLoopSettings.twist_range_rad``); a start posture
    with the last joint near a limit leaves the planner a few degrees one way, and
    the target view may lie the other way.
    """
    best, best_slack = postures[0], twist_slack(controlled, postures[0], expected)
    for other in postures[1:]:
        slack = twist_slack(controlled, other, expected)
        if slack > best_slack + 1e-6:
            best, best_slack = other, slack
    return best


def add_mcap_recorder(builder, handles: NavigationDiagram, log, setup, scenario):
    """Add the MCAP recorder (sim/systems/mcap_recorder.py) and connect it: a
    ``recorder_factory`` for build_navigation_diagram (``functools.partial`` of
    this with ``log``, ``setup`` and ``scenario``)."""
    import trimesh

    from sono_drake.sim.navigation import FORCE_BAND_N
    from sono_drake.sim.systems.mcap_recorder import McapRecorder

    station = handles.station
    plant = station.plant
    probe_body = plant.GetBodyByName("probe", station.probe)
    skin = trimesh.load(station.phantom_mesh.obj_path, force="mesh", process=False)
    recorder = builder.AddNamedSystem(
        "recorder",
        McapRecorder(
            log,
            1.0 / scenario.navigation.imaging_rate_hz,
            station.X_WB,
            probe_body.index(),
            station.probe_frame.GetFixedPoseInBodyFrame(),
            handles.planner,
            setup.patient.scene.extractor.schema,
            setup.patient.scene.extractor.probe,
            scenario.navigation.target,
            setup.patient.tau,
            scenario.controller.force_target,
            FORCE_BAND_N,
            phantom_mesh=(np.asarray(skin.vertices), np.asarray(skin.faces)),
            goals=setup.patient.goals,
        ),
    )
    connections = (
        (station.diagram.GetOutputPort("body_poses"), "body_poses"),
        (station.diagram.GetOutputPort("iiwa_state_measured"), "iiwa_state"),
        (handles.controller.GetOutputPort("iiwa_torque_commanded"), "iiwa_torque"),
        (
            handles.controlled.probe_wrench.GetOutputPort("probe_wrench_measured"),
            "probe_wrench",
        ),
        (
            handles.controlled.handle_wrench.GetOutputPort("probe_wrench_measured"),
            "handle_wrench",
        ),
        (
            handles.controlled.handle_contact.GetOutputPort("handle_contact"),
            "handle_contact",
        ),
        (handles.controller.GetOutputPort("controller_status"), "controller_status"),
        (handles.observer.GetOutputPort("observation"), "observation"),
        (handles.planner.GetOutputPort("planner_state"), "planner_state"),
        (handles.planner.GetOutputPort("probe_pose_desired"), "probe_pose_desired"),
    )
    for port, name in connections:
        builder.Connect(port, recorder.GetInputPort(name))
    return recorder


def build_replay_diagram(
    station: Station, meshcat: Meshcat, publish_period: float
) -> tuple[Diagram, MeshcatVisualizer]:
    """The station (its ``diagram`` becomes a subsystem) with a MeshcatVisualizer
    of its illustration geometry, which publishes only when forced (a replay
    sets the joint angles and publishes frame by frame).

    Args:
        station: from build_station; its diagram must not be in another diagram.
        meshcat: the Meshcat to draw into.
        publish_period: the visualizer's period (s); also the frame period of a
            recording started with ``visualizer.StartRecording()``.
    Returns:
        The built diagram ("replay") and its visualizer.
    """
    builder = DiagramBuilder()
    builder.AddNamedSystem("station", station.diagram)
    visualizer = MeshcatVisualizer.AddToBuilder(
        builder,
        station.diagram.GetOutputPort("query_object"),
        meshcat,
        MeshcatVisualizerParams(
            publish_period=publish_period, delete_on_initialization_event=False
        ),
    )
    visualizer.set_name("visualizer")
    diagram = builder.Build()
    diagram.set_name("replay")
    return diagram, visualizer


# Room (rad) kept between the last joint and its limits when the probe turns.
TWIST_JOINT_MARGIN = 0.35


def _twist_range(controlled: ControlledStation, q: np.ndarray) -> tuple[float, float]:
    """The probe's twist about its axis from the start pose that keeps the last
    joint TWIST_JOINT_MARGIN inside its limits (the twist follows the last joint
    one to one; its sign from the forward kinematics at q), within
    +-``closed_loop.MAX_TWIST_RAD``."""
    from sono_drake.planning.closed_loop import MAX_TWIST_RAD, twist_angle

    delta = 1e-3
    turned = np.array(q, float)
    turned[6] += delta
    X_WP = controlled.probe_pose_W
    sign = np.sign(twist_angle(X_WP(turned), X_WP(q))) or 1.0
    lower = controlled.limits.position_lower[6] + TWIST_JOINT_MARGIN - q[6]
    upper = controlled.limits.position_upper[6] - TWIST_JOINT_MARGIN - q[6]
    low, high = sorted((sign * lower, sign * upper))
    return (float(max(low, -MAX_TWIST_RAD)), float(min(high, MAX_TWIST_RAD)))
