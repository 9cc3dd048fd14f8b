"""models/: the iiwa7 against its public kinematics, the probe frame on its tip."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import Capsule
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


def test_probe_frame_is_the_lowest_point_of_the_capsule_tip(models):
    plant, scene_graph, _, probe = models
    inspector = scene_graph.model_inspector()
    body = plant.GetBodyByName("probe", probe)
    (tip,) = plant.GetCollisionGeometriesForBody(body)
    capsule = inspector.GetShape(tip)
    assert isinstance(capsule, Capsule)
    X_BodyTip = inspector.GetPoseInFrame(tip)
    X_BodyP = plant.GetFrameByName("probe_face", probe).GetFixedPoseInBodyFrame()
    R_P_tip = X_BodyP.rotation().inverse() @ X_BodyTip.rotation()
    # Capsule axis (its local z) along x_P; centre one radius behind P along z_P.
    np.testing.assert_allclose(
        np.abs(R_P_tip.matrix()[:, 2]), [1.0, 0.0, 0.0], atol=1e-12
    )
    p_P_tip = X_BodyP.inverse().multiply(X_BodyTip.translation())
    np.testing.assert_allclose(p_P_tip, [0.0, 0.0, -capsule.radius()], atol=1e-12)
    # Overall length ~ the 53 mm face chord of a 46 mm, 70 deg array.
    chord = 2 * 0.046 * np.sin(np.radians(35))
    assert capsule.length() + 2 * capsule.radius() == pytest.approx(chord, abs=0.002)
    assert inspector.GetProximityProperties(tip).HasProperty(
        "hydroelastic", "compliance_type"
    )
