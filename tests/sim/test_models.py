"""models/: the iiwa7 against its public kinematics, the probe frame on its tip."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import Cylinder
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from .conftest import add_reference_arm


@pytest.fixture(scope="module")
def models():
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.001)
    iiwa, probe = add_reference_arm(plant)
    plant.Finalize()
    return plant, scene_graph, iiwa, probe


def test_iiwa_has_the_public_limits(models):
    plant, _, iiwa, _ = models
    assert plant.num_actuators(iiwa) == 7 and plant.num_positions(iiwa) == 7
    np.testing.assert_allclose(
        np.degrees(plant.GetPositionUpperLimits()),
        [170, 120, 170, 120, 170, 120, 175],
        atol=0.01,
    )
    np.testing.assert_allclose(
        np.degrees(plant.GetVelocityUpperLimits()),
        [98, 98, 100, 130, 140, 180, 180],
        atol=0.01,
    )
    efforts = [
        plant.get_joint_actuator(a).effort_limit()
        for a in plant.GetJointActuatorIndices(iiwa)
    ]
    np.testing.assert_allclose(efforts, [176, 176, 110, 110, 110, 40, 40])


def test_iiwa_chain_lengths_and_mass(models):
    plant, _, iiwa, _ = models
    context = plant.CreateDefaultContext()
    flange = plant.GetFrameByName("iiwa_flange", iiwa)
    # Zero pose: straight up, 0.34 + 0.40 + 0.40 + 0.126 m.
    np.testing.assert_allclose(
        plant.CalcRelativeTransform(context, plant.world_frame(), flange).translation(),
        [0, 0, 1.266],
        atol=1e-9,
    )
    # Elbow (joint 4) at 90 deg: the flange swings 0.40 + 0.126 m off the axis.
    q = np.zeros(7)
    q[3] = np.pi / 2
    plant.SetPositions(context, q)
    p = plant.CalcRelativeTransform(context, plant.world_frame(), flange).translation()
    assert np.hypot(p[0], p[1]) == pytest.approx(0.526, abs=1e-9)
    assert p[2] == pytest.approx(0.74, abs=1e-9)
    arm = sum(plant.get_body(b).default_mass() for b in plant.GetBodyIndices(iiwa))
    assert arm == pytest.approx(23.9, rel=0.03)


def test_probe_model_collides_only_with_its_holder(models):
    # The face is generated and registered by the station (test_probe_face.py);
    # the model's one collision shape is the holder clamp behind the handle.
    plant, scene_graph, _, probe = models
    inspector = scene_graph.model_inspector()
    body = plant.GetBodyByName("probe", probe)
    (holder,) = plant.GetCollisionGeometriesForBody(body)
    assert inspector.GetName(holder).endswith("holder")
    cylinder = inspector.GetShape(holder)
    assert isinstance(cylinder, Cylinder)
    X_BodyP = plant.GetFrameByName("probe_face", probe).GetFixedPoseInBodyFrame()
    p_P_holder = X_BodyP.inverse().multiply(
        inspector.GetPoseInFrame(holder).translation()
    )
    # Its front end lies 100 mm behind the face along the tool axis.
    assert p_P_holder[2] + cylinder.length() / 2 == pytest.approx(-0.100)
    assert _is_rigid_hydroelastic(inspector, holder)


def test_wrist_links_are_rigid_hydroelastic_and_the_upper_arm_is_not(models):
    plant, scene_graph, iiwa, _ = models
    inspector = scene_graph.model_inspector()
    for link in range(8):
        body = plant.GetBodyByName(f"iiwa_link_{link}", iiwa)
        for geometry in plant.GetCollisionGeometriesForBody(body):
            assert _is_rigid_hydroelastic(inspector, geometry) == (link >= 5), link


def _is_rigid_hydroelastic(inspector, geometry) -> bool:
    props = inspector.GetProximityProperties(geometry)
    return props.HasProperty("hydroelastic", "compliance_type")
