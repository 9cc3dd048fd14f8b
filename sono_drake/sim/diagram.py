"""The simulation diagrams: the ONLY place where systems are connected.

``build_scan_diagram(scenario)`` wires a scan driven by the controller alone:

    scan_path (ProbePoseSource) --probe_pose_desired, probe_force_desired--+
                                                                           v
    station --iiwa_state_measured--------------------------------> controller
    station --contact_results, body_poses--> probe_wrench --probe_wrench_measured-^
    controller --iiwa_torque_commanded--> station

Systems are added by name (station, scan_path, controller, probe_wrench); loggers
record controller_status, iiwa_torque_commanded, probe_wrench_measured and
iiwa_state_measured every ``scenario.log_period``.  Later issues add the observer
and planner here, in place of scan_path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, VectorLogSink

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.sim.probe_ik import solve_probe_ik
from sono_drake.sim.scan_path import ScanPath, make_scan_path
from sono_drake.sim.scenario import Scenario
from sono_drake.sim.station import (
    PROBE_FRAME,
    Station,
    build_station,
    make_controller_plant,
    robot_limits,
)
from sono_drake.sim.systems.hybrid_controller import HybridForcePositionController
from sono_drake.sim.systems.probe_pose_source import ProbePoseSource
from sono_drake.sim.systems.probe_wrench import ProbeWrenchSensor


@dataclass
class ScanDiagram:
    """A built scan diagram, its named systems and the initial configuration."""

    diagram: Diagram
    station: Station
    controller: HybridForcePositionController
    probe_wrench: ProbeWrenchSensor
    scan_path: ProbePoseSource
    path: ScanPath
    # Start joint angles (rad): the probe hovering above the first skin point.
    q_initial: np.ndarray
    # Logged signals by name: status, torque, wrench, state.
    loggers: dict[str, VectorLogSink] = field(default_factory=dict)

    def set_initial_conditions(self, root_context: Context) -> None:
        """Arm at rest at q_initial (call before Simulator.Initialize)."""
        plant = self.station.plant
        plant_context = plant.GetMyMutableContextFromRoot(root_context)
        plant.SetPositions(plant_context, self.station.iiwa, self.q_initial)
        plant.SetVelocities(plant_context, self.station.iiwa, np.zeros(7))


def build_scan_diagram(
    scenario: Scenario,
    cache_dir: str | Path | None = None,
    volume: LabelVolume | None = None,
) -> ScanDiagram:
    """Station + scan path + hybrid controller + wrench sensor + loggers.

    Args:
        scenario: a loaded scenario.
        cache_dir: phantom mesh cache root (default $SONO_DRAKE_CACHE or
            ~/.cache/sono_drake).
        volume: the patient's LabelVolume if already loaded.
    Raises:
        ValueError: the scan path leaves the body or its start is out of reach.
    """
    builder = DiagramBuilder()
    station = build_station(scenario, cache_dir=cache_dir, volume=volume)
    builder.AddNamedSystem("station", station.diagram)

    path = make_scan_path(
        scenario.scan_path, station.surface, station.X_WB.GetAsMatrix4()
    )
    scan_path = builder.AddNamedSystem(
        "scan_path", ProbePoseSource(path, scenario.controller.force_target)
    )

    controller_plant = make_controller_plant()
    limits = robot_limits(station.plant, station.iiwa)
    controller = builder.AddNamedSystem(
        "controller",
        HybridForcePositionController(
            controller_plant,
            controller_plant.GetFrameByName(PROBE_FRAME),
            scenario.controller,
            limits,
        ),
    )
    probe_wrench = builder.AddNamedSystem(
        "probe_wrench",
        ProbeWrenchSensor(
            station.plant,
            station.plant.GetBodyByName("probe", station.probe),
            station.probe_frame,
        ),
    )

    builder.Connect(
        station.diagram.GetOutputPort("iiwa_state_measured"),
        controller.GetInputPort("iiwa_state_measured"),
    )
    builder.Connect(
        scan_path.GetOutputPort("probe_pose_desired"),
        controller.GetInputPort("probe_pose_desired"),
    )
    builder.Connect(
        scan_path.GetOutputPort("probe_force_desired"),
        controller.GetInputPort("probe_force_desired"),
    )
    builder.Connect(
        station.diagram.GetOutputPort("contact_results"),
        probe_wrench.GetInputPort("contact_results"),
    )
    builder.Connect(
        station.diagram.GetOutputPort("body_poses"),
        probe_wrench.GetInputPort("body_poses"),
    )
    builder.Connect(
        probe_wrench.GetOutputPort("probe_wrench_measured"),
        controller.GetInputPort("probe_wrench_measured"),
    )
    builder.Connect(
        controller.GetOutputPort("iiwa_torque_commanded"),
        station.diagram.GetInputPort("iiwa_torque_commanded"),
    )

    period = scenario.log_period
    loggers = {
        "status": LogVectorOutput(
            controller.GetOutputPort("controller_status"), builder, period
        ),
        "torque": LogVectorOutput(
            controller.GetOutputPort("iiwa_torque_commanded"), builder, period
        ),
        "wrench": LogVectorOutput(
            probe_wrench.GetOutputPort("probe_wrench_measured"), builder, period
        ),
        "state": LogVectorOutput(
            station.diagram.GetOutputPort("iiwa_state_measured"), builder, period
        ),
    }
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")

    p_start, R_start = path.start_pose()
    q_initial = solve_probe_ik(
        controller_plant,
        controller_plant.GetFrameByName(PROBE_FRAME),
        RigidTransform(RotationMatrix(R_start), p_start),
        np.asarray(scenario.robot.posture_seed),
        limits,
    )
    diagram = builder.Build()
    diagram.set_name("scan")
    return ScanDiagram(
        diagram=diagram,
        station=station,
        controller=controller,
        probe_wrench=probe_wrench,
        scan_path=scan_path,
        path=path,
        q_initial=q_initial,
        loggers=loggers,
    )
