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


def _plant_on_a_soft_block() -> tuple[DiagramBuilder, object]:
    """A hydroelastic plant (lagged, 2 ms) with a compliant 30 x 30 x 10 cm block
    whose top face is the world's z = 0 plane."""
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
    return builder, plant


def _rigid_properties() -> ProximityProperties:
    """Rigid hydroelastic properties with the block's friction."""
    rigid = ProximityProperties()
    AddRigidHydroelasticProperties(0.004, rigid)
    AddContactMaterial(None, None, CoulombFriction(0.5, 0.5), rigid)
    return rigid


def _rest(builder, plant, probe, sensors) -> tuple[list[np.ndarray], object]:
    """Add and connect the (finalized) plant's wrench ``sensors``, drop ``probe``
    from RADIUS above the block and let it rest for 1.5 s; each sensor's wrench
    then, and the root context."""
    for sensor in sensors:
        builder.AddSystem(sensor)
        builder.Connect(
            plant.get_contact_results_output_port(), sensor.get_input_port(0)
        )
        builder.Connect(plant.get_body_poses_output_port(), sensor.get_input_port(1))
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    plant.SetFreeBodyPose(
        plant.GetMyMutableContextFromRoot(context),
        probe,
        RigidTransform([0, 0, RADIUS]),
    )
    simulator.AdvanceTo(1.5)
    wrenches = [
        sensor.GetOutputPort("probe_wrench_measured").Eval(
            sensor.GetMyContextFromRoot(context)
        )
        for sensor in sensors
    ]
    return wrenches, context


def test_resting_probe_wrench_is_its_weight_about_p():
    builder, plant = _plant_on_a_soft_block()
    probe = plant.AddRigidBody(
        "probe", SpatialInertia.SolidCapsuleWithMass(MASS, RADIUS, LENGTH, [1, 0, 0])
    )
    rigid = _rigid_properties()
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
    (wrench,), context = _rest(
        builder, plant, probe, [ProbeWrenchSensor(plant, probe, face)]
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


def test_a_sensor_on_some_geometries_reads_their_share_by_the_lever_rule():
    """A body resting on two parallel capsules, 10 mm and 30 mm either side of its
    centre of mass: at rest the moments about the centre of mass balance, so the
    far capsule carries a quarter of the weight and the near one three quarters.
    A sensor on one capsule reads its share; the two shares sum to the whole."""
    builder, plant = _plant_on_a_soft_block()
    probe = plant.AddRigidBody(
        "probe", SpatialInertia.SolidBoxWithMass(MASS, 0.04, 0.05, 0.01)
    )
    rigid = _rigid_properties()
    near_y, far_y = -0.010, 0.030
    near, far = (
        plant.RegisterCollisionGeometry(
            probe,
            RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2), [0, y, 0]),
            Capsule(RADIUS, LENGTH),
            name,
            rigid,
        )
        for name, y in (("near", near_y), ("far", far_y))
    )
    plant.Finalize()
    sensors = {
        name: ProbeWrenchSensor(plant, probe, probe.body_frame(), geometries=ids)
        for name, ids in (("both", None), ("near", [near]), ("far", [far]))
    }
    wrenches, _ = _rest(builder, plant, probe, list(sensors.values()))
    force = {name: w[3:] for name, w in zip(sensors, wrenches, strict=True)}
    weight = MASS * 9.81
    np.testing.assert_allclose(force["both"], [0, 0, weight], atol=1e-3 * weight)
    share = weight * (0.0 - near_y) / (far_y - near_y)  # a quarter
    assert force["far"][2] == pytest.approx(share, rel=0.02)
    assert force["near"][2] == pytest.approx(weight - share, rel=0.02)
    np.testing.assert_allclose(
        force["near"] + force["far"], force["both"], atol=1e-9 * weight
    )
