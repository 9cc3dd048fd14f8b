"""ProbeWrenchSensor: a probe resting on a soft block feels exactly its weight."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    Capsule,
    ProximityProperties,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import FixedOffsetFrame, SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from sono_drake.sim.systems.probe_wrench import ProbeWrenchSensor

MASS, RADIUS, LENGTH = 0.6, 0.008, 0.036


def test_resting_probe_wrench_is_its_weight_about_p():
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(
        MultibodyPlantConfig(
            time_step=0.002,
            discrete_contact_approximation="lagged",
            contact_model="hydroelastic",
        ),
        builder,
    )
    soft = ProximityProperties()
    AddCompliantHydroelasticProperties(0.01, 2e5, soft)
    AddContactMaterial(5.0, None, CoulombFriction(0.5, 0.5), soft)
    plant.RegisterCollisionGeometry(
        plant.world_body(),
        RigidTransform([0, 0, -0.05]),
        Box(0.3, 0.3, 0.1),
        "block",
        soft,
    )
    probe = plant.AddRigidBody(
        "probe", SpatialInertia.SolidCapsuleWithMass(MASS, RADIUS, LENGTH, [1, 0, 0])
    )
    rigid = ProximityProperties()
    AddRigidHydroelasticProperties(0.004, rigid)
    AddContactMaterial(None, None, CoulombFriction(0.5, 0.5), rigid)
    plant.RegisterCollisionGeometry(
        probe,
        RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2)),
        Capsule(RADIUS, LENGTH),
        "tip",
        rigid,
    )
    # P at the capsule's lowest point, z_P pointing down into the block.
    face = plant.AddFrame(
        FixedOffsetFrame(
            "face",
            probe.body_frame(),
            RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0, 0, -RADIUS]),
        )
    )
    plant.Finalize()
    sensor = builder.AddSystem(ProbeWrenchSensor(plant, probe, face))
    builder.Connect(plant.get_contact_results_output_port(), sensor.get_input_port(0))
    builder.Connect(plant.get_body_poses_output_port(), sensor.get_input_port(1))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant.SetFreeBodyPose(
        plant.GetMyMutableContextFromRoot(context),
        probe,
        RigidTransform([0, 0, RADIUS]),
    )
    simulator.AdvanceTo(1.5)
    wrench = sensor.GetOutputPort("probe_wrench_measured").Eval(
        sensor.GetMyContextFromRoot(context)
    )
    weight = MASS * 9.81
    np.testing.assert_allclose(wrench[3:], [0.0, 0.0, weight], atol=1e-3 * weight)
    # At rest the contact's moment about the centre of mass vanishes, so about P
    # it is (p_CoM - p_P) x F.
    plant_context = plant.GetMyContextFromRoot(context)
    p_WCoM = plant.EvalBodyPoseInWorld(plant_context, probe).translation()
    p_WP = plant.CalcRelativeTransform(
        plant_context, plant.world_frame(), face
    ).translation()
    expected = np.cross(p_WCoM - p_WP, wrench[3:])
    np.testing.assert_allclose(wrench[:3], expected, atol=1e-3 * weight * RADIUS)
    assert np.linalg.norm(p_WCoM - p_WP) == pytest.approx(RADIUS)
