"""The generated curved probe face: closed, on the true surface, and its contact
patch on a flat compliant slab against a hand-derived hydroelastic answer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    Mesh,
    ProximityProperties,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import PrismaticJoint, SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from scipy import integrate, optimize

from sono_drake.imaging.probe import ConvexProbe
from sono_drake.sim.probe_face import (
    MAX_TRIANGLES,
    face_mesh,
    face_obj_file,
    face_sweep_half_angle,
    indentation_bias,
)

PROBE = ConvexProbe()
HINT = 0.004
R = PROBE.radius_m
r = 0.5 * PROBE.face_elevation_m
CHORD = 2 * R * math.sin(math.radians(PROBE.sector_angle_deg / 2))


def _distance_to_centre_line(p: np.ndarray) -> np.ndarray:
    """Distance of points in P to the tube's centre line (arc of radius R - r about
    the apex, clamped to the sweep: the caps are spheres about its ends)."""
    q = p - np.array([0.0, 0.0, -R])
    phi = np.clip(np.arctan2(q[:, 0], q[:, 2]), *(np.array([-1, 1]) * _sweep()))
    centre = (R - r) * np.stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)], 1)
    return np.linalg.norm(q - centre, axis=1)


def _sweep() -> float:
    return face_sweep_half_angle(PROBE)


def test_face_mesh_is_a_closed_outward_solid():
    vertices, triangles = face_mesh(PROBE, HINT)
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(triangles) <= MAX_TRIANGLES
    # Tube of radius r along the arc of radius R - r, plus two half-spheres.
    exact = math.pi * r**2 * (R - r) * 2 * _sweep() + 4 / 3 * math.pi * r**3
    assert mesh.volume > 0
    assert mesh.volume == pytest.approx(exact, rel=0.08)
    assert mesh.volume < exact  # flat facets lie inside the curved surface


def test_lowest_point_is_P_and_length_is_the_chord():
    vertices, _ = face_mesh(PROBE, HINT)
    lowest = vertices[np.argmax(vertices[:, 2])]
    np.testing.assert_array_equal(lowest, [0.0, 0.0, 0.0])
    assert vertices[:, 0].max() - vertices[:, 0].min() == pytest.approx(CHORD, abs=1e-4)
    assert vertices[:, 1].max() - vertices[:, 1].min() == pytest.approx(
        PROBE.face_elevation_m, abs=1e-9
    )


def test_vertices_lie_on_the_true_surface_and_facets_within_the_bias():
    vertices, triangles = face_mesh(PROBE, HINT)
    np.testing.assert_allclose(_distance_to_centre_line(vertices), r, atol=1e-9)
    centroids = vertices[triangles].mean(axis=1)
    inside = r - _distance_to_centre_line(centroids)
    bias = indentation_bias(PROBE, HINT)
    # 12 vertices per ring at a 4 mm hint: the ring's sagitta, at most twice.
    ring_sagitta = r * (1 - math.cos(math.pi / 12))
    assert ring_sagitta <= bias <= 2 * ring_sagitta
    assert np.all(inside >= -1e-12) and inside.max() <= bias + 1e-12


@pytest.mark.parametrize("hint", [0.005, 0.004, 0.002, 0.001])
def test_the_budget_check_counts_the_triangles_the_mesh_has(hint):
    """The check made before building counts what is built (it once left out a
    cap ring per side: 3,456 counted for 4,512 built at 0.8 mm)."""
    from sono_drake.sim.probe_face import ring_counts

    ring, segments, cap_rings = ring_counts(PROBE, hint)
    _, triangles = face_mesh(PROBE, hint)
    assert len(triangles) == 2 * ring * (segments + 2 * cap_rings - 2) + 2 * ring
    assert len(triangles) <= MAX_TRIANGLES
    with pytest.raises(ValueError, match="4512 face triangles"):
        face_mesh(PROBE, 0.0008)


def test_a_finer_hint_than_the_polygon_budget_raises():
    with pytest.raises(ValueError, match="over the budget"):
        face_mesh(PROBE, 0.0002)


# ---- contact on a flat slab -----------------------------------------------------
SLAB_MODULUS = 4.0e5  # Pa
SLAB_SIZE = (0.3, 0.3, 0.05)  # m; pressure = E * depth / (thickness / 2)
FORCE = 6.0  # N, the probe's weight


def _expected_depth() -> float:
    """Penetration at which E/H * (immersed volume) equals FORCE.

    Drake's pressure at depth d below the slab's top is E d / H (H = half the
    thickness), so the force is E / H times the immersed volume of the face.  Along
    the array the face's lowest line is the arc of radius R (depth
    delta - x^2 / (2 R) at x); each cross-section across it is a circle of radius r,
    whose immersed area at depth d is the circular segment
    r^2 acos(1 - d / r) - (r - d) sqrt(2 r d - d^2).
    """
    H = SLAB_SIZE[2] / 2

    def segment(d):
        d = min(max(d, 0.0), 2 * r)
        return r * r * math.acos(1 - d / r) - (r - d) * math.sqrt(2 * r * d - d * d)

    def force(delta):
        half = math.sqrt(2 * R * delta)
        area = integrate.quad(lambda x: segment(delta - x * x / (2 * R)), -half, half)
        return SLAB_MODULUS / H * area[0]

    return optimize.brentq(lambda d: force(d) - FORCE, 1e-5, r)


@pytest.fixture(
    scope="module", params=[0.005, 0.004, 0.002], ids=["hint5mm", "hint4mm", "hint2mm"]
)
def resting_face(request, tmp_path_factory):
    """The face (free to slide along z_W only) resting on a compliant slab under a
    weight of FORCE; returns its contact results, depth and resolution hint."""
    hint = request.param
    obj = face_obj_file(PROBE, hint, tmp_path_factory.mktemp("face"))
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(
            time_step=0.002,
            discrete_contact_approximation="lagged",
            contact_model="hydroelastic",
        ),
        builder,
    )
    slab = ProximityProperties()
    AddCompliantHydroelasticProperties(
        resolution_hint=0.01, hydroelastic_modulus=SLAB_MODULUS, properties=slab
    )
    AddContactMaterial(
        dissipation=20.0, friction=CoulombFriction(0.2, 0.2), properties=slab
    )
    plant.RegisterCollisionGeometry(
        plant.world_body(),
        RigidTransform([0, 0, -SLAB_SIZE[2] / 2]),
        Box(*SLAB_SIZE),
        "slab",
        slab,
    )
    mass = FORCE / 9.81
    body = plant.AddRigidBody(
        "probe",
        SpatialInertia.SolidBoxWithMass(mass, 0.05, 0.02, 0.02),
    )
    face = ProximityProperties()
    AddRigidHydroelasticProperties(properties=face)
    AddContactMaterial(friction=CoulombFriction(0.2, 0.2), properties=face)
    # P's z (into the body) points down, -z_W; P's origin is the body origin.
    X_BodyP = RigidTransform(RotationMatrix.MakeXRotation(math.pi))
    plant.RegisterCollisionGeometry(body, X_BodyP, Mesh(str(obj)), "face", face)
    joint = plant.AddJoint(
        PrismaticJoint("lift", plant.world_frame(), body.body_frame(), [0.0, 0.0, 1.0])
    )
    plant.Finalize()
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    joint.set_translation(plant_context, 0.001)  # 1 mm above the slab
    simulator.AdvanceTo(1.0)
    results = plant.get_contact_results_output_port().Eval(plant_context)
    depth = -joint.get_translation(plant_context)
    return results, depth, hint


def test_face_sinks_to_the_hand_derived_depth_plus_at_most_its_bias(resting_face):
    results, depth, hint = resting_face
    assert results.num_hydroelastic_contacts() == 1
    info = results.hydroelastic_contact_info(0)
    assert abs(info.F_Ac_W().translational()[2]) == pytest.approx(FORCE, rel=0.01)
    # The facets lie inside the true face by 0..bias, so the faceted face must
    # sink that much further than the smooth one to carry the same weight.
    expected = _expected_depth()
    assert expected * 0.99 <= depth <= (expected + indentation_bias(PROBE, hint)) * 1.01


def test_patch_at_6_N_is_centred_and_shorter_than_the_chord(resting_face):
    results, depth, _ = resting_face
    surface = results.hydroelastic_contact_info(0).contact_surface()
    mesh = surface.poly_mesh_W()
    vertices = np.array([mesh.vertex(i) for i in range(mesh.num_vertices())])
    length = vertices[:, 0].max() - vertices[:, 0].min()
    width = vertices[:, 1].max() - vertices[:, 1].min()
    # The arc of radius R cut at depth delta: 2 sqrt(2 R delta - delta^2).
    expected = 2 * math.sqrt(2 * R * depth - depth**2)
    assert length == pytest.approx(expected, rel=0.1)
    assert length < 0.8 * CHORD
    assert width <= PROBE.face_elevation_m + 1e-9
    centroid = surface.centroid()
    assert abs(centroid[0]) < 1e-4 and abs(centroid[1]) < 1e-4
