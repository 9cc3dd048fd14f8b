"""The simulated station: iiwa7 + convex probe + soft phantom on a table.

``build_station(scenario)`` returns a ``Station`` whose ``diagram`` (a Diagram named
"station": MultibodyPlant + SceneGraph) exports

  inputs   iiwa_torque_commanded [7]   joint torques (N m), the iiwa's actuation
  outputs  iiwa_state_measured   [14]  q (rad), v (rad/s) of the iiwa joints
           contact_results       abstract ContactResults (of the last step)
           body_poses            abstract vector of RigidTransform, by BodyIndex
           query_object          abstract QueryObject (for visualisers)

World layout (W, z up): the iiwa base at the origin; the patient supine on a table in
front of it, anterior (+y_B) up (+z_W), superior (+z_B) along +y_W, patient right
(+x_B) toward the robot (-x_W).  ``X_WB`` places the body frame B so that the centre
of the phantom's left-right / cranio-caudal extent lands at
``phantom.body_center_xy`` and its posterior-most point on ``phantom.table_top_z``.
The phantom is a rigid body welded at X_WB carrying the compliant hydroelastic tet
mesh; the observer slices the same LabelVolume with the same X_WB.

Contact with the phantom (all hydroelastic, strict): the probe's curved face
(sim/probe_face.py, generated from the sensing config's ConvexProbe) is the rigid
contact geometry that scans, and the probe's handle behind it is rigid too (the
probe wrench reads both); the wrist links 5-7 and the probe holder are rigid
hydroelastic too, so they push on the phantom physically when they touch it and
``Station.arm_contact_geometries`` lets a monitor raise ARM_CONTACT
(docs/station.md).  Links 0-4 are filtered against the phantom (the workspace guard
keeps them clear), and robot self-contact is not modelled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    CollisionFilterDeclaration,
    GeometryId,
    GeometrySet,
    Mesh,
    ProximityProperties,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlant,
)
from pydrake.multibody.tree import ModelInstanceIndex, SpatialInertia
from pydrake.systems.framework import Diagram, DiagramBuilder

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.control.hybrid_force_position import RobotLimits
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.sim.phantom_mesh import (
    PhantomMesh,
    default_cache_dir,
    phantom_mesh_files,
)
from sono_drake.sim.phantom_surface import PhantomSurface
from sono_drake.sim.probe_face import face_obj_file
from sono_drake.sim.scenario import MODELS_DIR, PatientConfig, PhantomConfig, Scenario

IIWA_URL = "package://sono_drake/iiwa7/iiwa7.sdf"
PROBE_URL = "package://sono_drake/probe/convex_probe.sdf"
# The probe frame P (transducer face) in the probe model.
PROBE_FRAME = "probe_face"
# R_WB of the supine patient: x_B -> -x_W, y_B -> +z_W, z_B -> +y_W.
R_WB_SUPINE = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
TABLE_THICKNESS = 0.05
# Collision geometries that must never touch the phantom (ARM_CONTACT): the wrist
# links and the probe holder, by (model instance name, body name, geometry name).
ARM_CONTACT_BODIES = ("iiwa_link_5", "iiwa_link_6", "iiwa_link_7")
HOLDER_GEOMETRY = "holder"
# The probe's handle (between face and holder): it collides like the face, and the
# probe's wrench sensor reads both (docs/station.md).
HANDLE_GEOMETRY = "handle"
# Colour of the phantom's skin visual (the .obj Meshcat draws).
PHANTOM_VISUAL_RGBA = (0.93, 0.76, 0.65, 1.0)


@dataclass
class Station:
    """The station diagram and what the rest of the sim needs to know about it."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    iiwa: ModelInstanceIndex
    probe: ModelInstanceIndex
    phantom: ModelInstanceIndex
    # Pose of the body frame B (the label volume's RAS frame) in W.
    X_WB: RigidTransform
    volume: LabelVolume
    phantom_mesh: PhantomMesh
    surface: PhantomSurface
    # The probe's face and handle (the geometries the probe wrench sensor reads)
    # and the geometries whose contact with the phantom is an ARM_CONTACT event.
    probe_face_geometry: GeometryId
    probe_handle_geometry: GeometryId
    arm_contact_geometries: list[GeometryId]
    # The transducer geometry the face mesh was generated from.
    probe_geometry: ConvexProbe

    @property
    def probe_frame(self):
        return self.plant.GetFrameByName(PROBE_FRAME, self.probe)


def make_parser(plant: MultibodyPlant) -> Parser:
    parser = Parser(plant)
    package_xml = MODELS_DIR / "package.xml"
    if not package_xml.exists():
        raise FileNotFoundError(
            f"{package_xml} not found: install sono_drake editable from its "
            "repository (pip install -e .) or set SONO_DRAKE_MODELS to its models/"
        )
    parser.package_map().AddPackageXml(str(package_xml))
    return parser


def add_robot_and_probe(
    plant: MultibodyPlant,
) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    """Parse the iiwa and the probe, weld the base at W's origin, the probe to the
    flange.  Works on plants with or without a SceneGraph."""
    parser = make_parser(plant)
    (iiwa,) = parser.AddModels(url=IIWA_URL)
    (probe,) = parser.AddModels(url=PROBE_URL)
    plant.RenameModelInstance(iiwa, "iiwa")
    plant.RenameModelInstance(probe, "probe")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", iiwa))
    plant.WeldFrames(
        plant.GetFrameByName("iiwa_flange", iiwa),
        plant.GetFrameByName("probe", probe),
    )
    return iiwa, probe


def make_controller_plant() -> MultibodyPlant:
    """A finalized plant of the arm + probe only (no SceneGraph, no phantom): the
    controller's model for kinematics and gravity."""
    plant = MultibodyPlant(0.0)
    add_robot_and_probe(plant)
    plant.Finalize()
    return plant


def robot_limits(plant: MultibodyPlant, iiwa: ModelInstanceIndex) -> RobotLimits:
    """Joint position/velocity/torque limits of the iiwa model instance."""
    joints = [plant.get_joint(j) for j in plant.GetJointIndices(iiwa)]
    joints = [j for j in joints if j.num_positions() == 1]
    actuators = [
        plant.get_joint_actuator(a) for a in plant.GetJointActuatorIndices(iiwa)
    ]
    return RobotLimits(
        position_lower=np.array([j.position_lower_limits()[0] for j in joints]),
        position_upper=np.array([j.position_upper_limits()[0] for j in joints]),
        velocity=np.array([j.velocity_upper_limits()[0] for j in joints]),
        torque=np.array([a.effort_limit() for a in actuators]),
    )


def load_patient_volume(patient: PatientConfig) -> LabelVolume:
    """The patient's LabelVolume: a NIfTI label map, or the synthetic patient."""
    if patient.label_file:
        from sono_drake.anatomy.nifti import load_label_volume

        return load_label_volume(Path(patient.label_file), label_map=patient.label_map)
    from sono_drake.anatomy.synthetic import generate_patient

    return generate_patient(
        seed=patient.seed, index=patient.index, spacing_mm=patient.spacing_mm
    ).volume


def phantom_pose(vertices_B: np.ndarray, config: PhantomConfig) -> RigidTransform:
    """X_WB placing the phantom on the table (module docstring): supine, rolled by
    ``config.roll_deg`` about its cranio-caudal axis (positive: onto its left side,
    the right flank up toward the robot), the centre of its x_W / y_W extent at
    ``body_center_xy`` and its lowest point on ``table_top_z``."""
    a = np.deg2rad(config.roll_deg)
    roll_W = np.array(
        [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    )
    b = np.deg2rad(config.yaw_deg)
    yaw_W = np.array(
        [[np.cos(b), -np.sin(b), 0.0], [np.sin(b), np.cos(b), 0.0], [0.0, 0.0, 1.0]]
    )
    R_WB = yaw_W @ roll_W @ R_WB_SUPINE
    p_W = vertices_B @ R_WB.T
    lower, upper = p_W.min(axis=0), p_W.max(axis=0)
    anchor_W = np.array(
        [0.5 * (lower[0] + upper[0]), 0.5 * (lower[1] + upper[1]), lower[2]]
    )
    target_W = np.array([*config.body_center_xy, config.table_top_z])
    return RigidTransform(RotationMatrix(R_WB), target_W - anchor_W)


def _phantom_properties(config: PhantomConfig) -> ProximityProperties:
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(
        resolution_hint=config.mesh.voxel_size,
        hydroelastic_modulus=config.hydroelastic_modulus,
        properties=props,
    )
    AddContactMaterial(
        dissipation=config.hunt_crossley_dissipation,
        friction=CoulombFriction(config.friction, config.friction),
        properties=props,
    )
    props.AddProperty("material", "relaxation_time", config.relaxation_time)
    return props


def build_station(
    scenario: Scenario,
    cache_dir: str | Path | None = None,
    volume: LabelVolume | None = None,
) -> Station:
    """Build the station diagram for ``scenario``.

    Args:
        scenario: the scenario (plant config, patient, phantom, probe).
        cache_dir: phantom mesh cache root (default: $SONO_DRAKE_CACHE or
            ~/.cache/sono_drake).
        volume: the patient's LabelVolume, if already loaded (else from
            ``scenario.patient``).
    """
    volume = volume if volume is not None else load_patient_volume(scenario.patient)
    mesh = phantom_mesh_files(volume, scenario.phantom.mesh, cache_dir=cache_dir)
    surface = PhantomSurface.from_mesh(mesh.mesh)
    X_WB = phantom_pose(mesh.mesh.vertices, scenario.phantom)

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    iiwa, probe = add_robot_and_probe(plant)
    probe_geometry = ConvexProbe()
    face = _add_probe_face(plant, probe, probe_geometry, scenario, cache_dir)
    handle = _add_probe_handle(plant, scene_graph, probe, scenario)

    phantom = plant.AddModelInstance("phantom")
    body = plant.AddRigidBody(
        "phantom_body", phantom, SpatialInertia.SolidBoxWithMass(1.0, 0.1, 0.1, 0.1)
    )
    plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WB)
    plant.RegisterCollisionGeometry(
        body,
        RigidTransform(),
        Mesh(str(mesh.vtk_path)),
        "phantom_collision",
        _phantom_properties(scenario.phantom),
    )
    plant.RegisterVisualGeometry(
        body,
        RigidTransform(),
        Mesh(str(mesh.obj_path)),
        "phantom_visual",
        np.array(PHANTOM_VISUAL_RGBA),
    )
    _add_table(plant, X_WB, mesh.mesh.vertices, scenario.phantom)
    plant.Finalize()
    arm_contact = _filter_arm_collisions(plant, scene_graph, iiwa, probe, body)

    builder.ExportInput(plant.get_actuation_input_port(iiwa), "iiwa_torque_commanded")
    builder.ExportOutput(plant.get_state_output_port(iiwa), "iiwa_state_measured")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    diagram = builder.Build()
    diagram.set_name("station")
    return Station(
        diagram=diagram,
        plant=plant,
        scene_graph=scene_graph,
        iiwa=iiwa,
        probe=probe,
        phantom=phantom,
        X_WB=X_WB,
        volume=volume,
        phantom_mesh=mesh,
        surface=surface,
        probe_face_geometry=face,
        probe_handle_geometry=handle,
        arm_contact_geometries=arm_contact,
        probe_geometry=probe_geometry,
    )


def _add_probe_face(
    plant, probe, geometry: ConvexProbe, scenario: Scenario, cache_dir
) -> GeometryId:
    """Register the generated curved face (collision + visual) on the probe body,
    its frame P being the face frame of the probe model."""
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    obj = face_obj_file(geometry, scenario.probe.resolution_hint, root)
    body = plant.GetBodyByName("probe", probe)
    X_BodyP = plant.GetFrameByName(PROBE_FRAME, probe).GetFixedPoseInBodyFrame()
    props = ProximityProperties()
    # A rigid mesh is used as it is: its own triangles are the contact mesh.
    AddRigidHydroelasticProperties(properties=props)
    friction = CoulombFriction(scenario.phantom.friction, scenario.phantom.friction)
    AddContactMaterial(friction=friction, properties=props)
    shape = Mesh(str(obj))
    plant.RegisterVisualGeometry(
        body, X_BodyP, shape, "face_visual", np.array([0.1, 0.3, 0.8, 1.0])
    )
    return plant.RegisterCollisionGeometry(body, X_BodyP, shape, "face", props)


def _add_probe_handle(plant, scene_graph, probe, scenario: Scenario) -> GeometryId:
    """Register the handle's collision: the shape and pose of the probe model's
    visual "handle", rigid hydroelastic, with the face's (the gel's) friction."""
    inspector = scene_graph.model_inspector()
    body = plant.GetBodyByName("probe", probe)
    visuals = [
        g
        for g in plant.GetVisualGeometriesForBody(body)
        if inspector.GetName(g).endswith(HANDLE_GEOMETRY)
    ]
    if len(visuals) != 1:
        raise RuntimeError(f"the probe model needs one visual '{HANDLE_GEOMETRY}'")
    props = ProximityProperties()
    AddRigidHydroelasticProperties(properties=props)
    friction = CoulombFriction(scenario.phantom.friction, scenario.phantom.friction)
    AddContactMaterial(friction=friction, properties=props)
    (visual,) = visuals
    return plant.RegisterCollisionGeometry(
        body,
        inspector.GetPoseInFrame(visual),
        inspector.GetShape(visual),
        HANDLE_GEOMETRY,
        props,
    )


def _add_table(plant, X_WB: RigidTransform, vertices_B: np.ndarray, config) -> None:
    """A visual-only table top under the phantom."""
    p_W = X_WB.multiply(vertices_B.T).T
    lower, upper = p_W.min(axis=0), p_W.max(axis=0)
    size = np.array(
        [upper[0] - lower[0] + 0.2, upper[1] - lower[1] + 0.4, TABLE_THICKNESS]
    )
    centre = np.array(
        [
            0.5 * (lower[0] + upper[0]),
            0.5 * (lower[1] + upper[1]),
            config.table_top_z - 0.5 * TABLE_THICKNESS,
        ]
    )
    plant.RegisterVisualGeometry(
        plant.world_body(),
        RigidTransform(centre),
        Box(*size),
        "table",
        np.array([0.55, 0.6, 0.65, 1.0]),
    )


def _filter_arm_collisions(
    plant, scene_graph, iiwa, probe, phantom_body
) -> list[GeometryId]:
    """Filter robot self-contact and links 0-4 against the phantom; return the
    geometries left to touch it besides the probe's face and handle (wrist links
    and holder)."""
    inspector = scene_graph.model_inspector()

    def geometries(instance):
        ids = []
        for index in plant.GetBodyIndices(instance):
            ids += plant.GetCollisionGeometriesForBody(plant.get_body(index))
        return ids

    wrist = []
    for name in ARM_CONTACT_BODIES:
        wrist += plant.GetCollisionGeometriesForBody(plant.GetBodyByName(name, iiwa))
    holder = [
        g
        for g in plant.GetCollisionGeometriesForBody(
            plant.GetBodyByName("probe", probe)
        )
        if inspector.GetName(g).endswith(HOLDER_GEOMETRY)
    ]
    if len(holder) != 1:
        raise RuntimeError(f"the probe model needs one collision '{HOLDER_GEOMETRY}'")
    upper_arm = GeometrySet([g for g in geometries(iiwa) if g not in wrist])
    robot = GeometrySet(geometries(iiwa) + geometries(probe))
    environment = GeometrySet(plant.GetCollisionGeometriesForBody(phantom_body))
    manager = scene_graph.collision_filter_manager()
    manager.Apply(
        CollisionFilterDeclaration()
        .ExcludeWithin(robot)
        .ExcludeBetween(upper_arm, environment)
    )
    return wrist + holder
