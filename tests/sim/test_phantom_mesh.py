"""Phantom tet mesh from a body mask, checked against an analytic elliptic cylinder."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.errors import SetupError
from sono_drake.sim import phantom_mesh
from sono_drake.sim.phantom_mesh import (
    PhantomMeshConfig,
    build_tet_mesh,
    phantom_cache_key,
    phantom_mesh_files,
)

from .conftest import ELLIPSE_A, ELLIPSE_B, ELLIPSE_LENGTH

CONFIG = PhantomMeshConfig(voxel_size=0.010)


@pytest.fixture(scope="module")
def mesh(elliptic_volume):
    return build_tet_mesh(elliptic_volume, CONFIG)


def test_every_tet_has_positive_volume(mesh):
    a, b, c, d = (mesh.vertices[mesh.tetrahedra[:, i]] for i in range(4))
    volumes = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0
    assert volumes.min() > 0.0


def test_mesh_volume_matches_the_elliptic_cylinder(mesh):
    expected = np.pi * ELLIPSE_A * ELLIPSE_B * ELLIPSE_LENGTH
    assert mesh.tet_volumes().sum() == pytest.approx(expected, rel=0.04)


def _side_skin_distances(mesh) -> np.ndarray:
    """Distances (m) of the side skin's vertices to the analytic ellipse."""
    skin = mesh.vertices[mesh.surface_vertex_indices()]
    side = skin[np.abs(skin[:, 2]) < ELLIPSE_LENGTH / 2 - 0.012]
    assert len(side) > 50
    # Radial distance to the ellipse, to first order: (r - 1) / |grad r|.
    x, y = side[:, 0], side[:, 1]
    r = np.sqrt((x / ELLIPSE_A) ** 2 + (y / ELLIPSE_B) ** 2)
    grad = np.hypot(x / ELLIPSE_A**2, y / ELLIPSE_B**2) / r
    return np.abs(r - 1.0) / grad


def test_side_skin_lies_on_the_ellipse(mesh):
    distance = _side_skin_distances(mesh)
    assert np.percentile(distance, 95) < 0.0015
    assert distance.max() < 0.004


def test_surface_is_closed_and_faces_outward(mesh):
    faces = mesh.surface_triangles
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    # Divergence theorem: sum of centroid . area-normal / 3 = +volume if outward.
    a, b, c = (mesh.vertices[faces[:, i]] for i in range(3))
    area_normals = 0.5 * np.cross(b - a, c - a)
    enclosed = np.einsum("ij,ij->", (a + b + c) / 3.0, area_normals) / 3.0
    assert enclosed == pytest.approx(mesh.tet_volumes().sum(), rel=1e-9)


def test_files_are_cached_by_mask_and_parameters(
    elliptic_volume, tmp_path, monkeypatch
):
    first = phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path)
    assert first.vtk_path.is_file() and first.obj_path.is_file()

    def fail(*args, **kwargs):
        raise AssertionError("the cached mesh was rebuilt")

    monkeypatch.setattr(phantom_mesh, "build_tet_mesh", fail)
    second = phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path)
    assert second.vtk_path == first.vtk_path
    assert len(second.mesh.tetrahedra) == first.meta["num_tetrahedra"]
    other = PhantomMeshConfig(voxel_size=0.012)
    assert phantom_cache_key(elliptic_volume, other) != first.meta["cache_key"]
    body = elliptic_volume.body.copy()
    body[tuple(np.argwhere(body)[0])] = False
    changed = LabelVolume(
        elliptic_volume.labels, elliptic_volume.affine, elliptic_volume.node_names, body
    )
    assert phantom_cache_key(changed, CONFIG) != first.meta["cache_key"]


def test_a_cache_that_cannot_take_the_mesh_is_one_clear_error(
    elliptic_volume, tmp_path, monkeypatch
):
    """Drake reads the phantom from its file: a cache that refuses it (read-only,
    full) is an OutputPathError naming the folder, not a raw OSError; a cache
    that already holds the mesh needs no writing."""
    from sono_drake.errors import OutputPathError

    built = phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path / "full")

    def refuse(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(phantom_mesh, "atomic_write", refuse)
    monkeypatch.setattr(phantom_mesh, "atomic_write_json", refuse)
    with pytest.raises(OutputPathError, match="cannot write the phantom mesh into"):
        phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path / "empty")
    again = phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path / "full")
    assert again.vtk_path == built.vtk_path


def test_obj_visual_has_the_surface_triangles(elliptic_volume, tmp_path):
    files = phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path)
    lines = files.obj_path.read_text().splitlines()
    assert sum(line.startswith("f ") for line in lines) == len(
        files.mesh.surface_triangles
    )


def test_drake_accepts_the_vtk_as_compliant_hydroelastic(elliptic_volume, tmp_path):
    from pydrake.geometry import (
        AddCompliantHydroelasticProperties,
        AddRigidHydroelasticProperties,
        HydroelasticContactRepresentation,
        Mesh,
        ProximityProperties,
        Sphere,
    )
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.multibody.tree import SpatialInertia
    from pydrake.systems.framework import DiagramBuilder

    files = phantom_mesh_files(elliptic_volume, CONFIG, cache_dir=tmp_path)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.001)
    soft = ProximityProperties()
    AddCompliantHydroelasticProperties(0.01, 1e5, soft)
    plant.RegisterCollisionGeometry(
        plant.world_body(), RigidTransform(), Mesh(str(files.vtk_path)), "body", soft
    )
    rigid = ProximityProperties()
    AddRigidHydroelasticProperties(0.005, rigid)
    ball = plant.AddRigidBody("ball", SpatialInertia.SolidSphereWithMass(0.1, 0.02))
    plant.RegisterCollisionGeometry(ball, RigidTransform(), Sphere(0.02), "ball", rigid)
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    # The ball 3 mm into the top of the body (y = ELLIPSE_B at x = z = 0).
    plant.SetFreeBodyPose(
        plant.GetMyMutableContextFromRoot(context),
        ball,
        RigidTransform([0.0, ELLIPSE_B + 0.02 - 0.003, 0.0]),
    )
    query = scene_graph.get_query_output_port().Eval(
        scene_graph.GetMyContextFromRoot(context)
    )
    surfaces = query.ComputeContactSurfaces(HydroelasticContactRepresentation.kPolygon)
    assert len(surfaces) == 1


def test_empty_body_mask_is_an_error(elliptic_volume):
    empty = LabelVolume(
        elliptic_volume.labels,
        elliptic_volume.affine,
        elliptic_volume.node_names,
        np.zeros_like(elliptic_volume.body),
    )
    with pytest.raises(SetupError, match="empty"):
        build_tet_mesh(empty, CONFIG)


def test_a_body_thinner_than_a_phantom_voxel_is_a_setup_error(elliptic_volume):
    thin = np.zeros_like(elliptic_volume.body)
    middle = thin.shape[1] // 2
    thin[:, middle, :] = elliptic_volume.body[:, middle, :]  # one voxel thick
    volume = LabelVolume(
        elliptic_volume.labels * thin,
        elliptic_volume.affine,
        elliptic_volume.node_names,
        thin,
    )
    with pytest.raises(SetupError, match="thinner than voxel_size"):
        build_tet_mesh(volume, CONFIG)


def test_bad_voxel_size_names_the_field():
    with pytest.raises(ValueError, match="voxel_size"):
        PhantomMeshConfig(voxel_size=0.5)


def test_pool_factors_bring_fine_grids_to_the_working_spacing():
    from sono_drake.sim.phantom_mesh import pool_factors

    assert pool_factors(np.array([0.0015, 0.003, 0.005])).tolist() == [1, 1, 1]
    assert pool_factors(np.array([0.00075, 0.0008, 0.0012])).tolist() == [2, 2, 1]
    assert pool_factors(np.array([0.0005, 0.0007, 0.0025])).tolist() == [3, 2, 1]


def _upsampled(volume: LabelVolume, factor: int) -> LabelVolume:
    """The same body on a grid ``factor`` times finer (each voxel repeated)."""
    body = volume.body
    for axis in range(3):
        body = np.repeat(body, factor, axis=axis)
    spacing = volume.spacing / factor
    affine = np.diag([*spacing, 1.0])
    # Fine voxel centres around each coarse centre, symmetrically.
    affine[:3, 3] = volume.affine[:3, 3] - 0.5 * (volume.spacing - spacing)
    return LabelVolume(
        labels=np.zeros(body.shape, dtype=np.uint8),
        affine=affine,
        node_names=volume.node_names,
        body=body,
        meta={"source": "test:upsampled"},
    )


def test_a_fine_label_map_is_pooled_and_meshes_the_body_of_its_coarse_source():
    # A 0.75-mm copy of a 1.5-mm mask: its signed distance is computed on the
    # 1.5-mm grid (an eighth of the voxels: memory follows the body's size), and
    # the phantom is the coarse source's.
    from sono_drake.sim.phantom_mesh import _signed_distance

    from .conftest import elliptic_cylinder_volume

    coarse = elliptic_cylinder_volume(spacing=0.0015)
    fine = _upsampled(coarse, 2)
    phi_coarse, shift_coarse, scale_coarse = _signed_distance(coarse, 0.003)
    phi_fine, shift_fine, scale_fine = _signed_distance(fine, 0.003)
    assert scale_coarse.tolist() == [1, 1, 1] and scale_fine.tolist() == [2, 2, 2]
    assert phi_fine.shape == phi_coarse.shape
    np.testing.assert_allclose(phi_fine, phi_coarse, atol=1e-7)
    a, b = build_tet_mesh(coarse, CONFIG), build_tet_mesh(fine, CONFIG)
    assert np.array_equal(a.tetrahedra, b.tetrahedra)
    np.testing.assert_allclose(b.vertices, a.vertices, atol=1e-6)


def test_a_fine_label_maps_skin_still_lies_on_the_ellipse():
    from .conftest import elliptic_cylinder_volume

    mesh = build_tet_mesh(elliptic_cylinder_volume(spacing=0.00075), CONFIG)
    distance = _side_skin_distances(mesh)
    assert np.percentile(distance, 95) < 0.0015
    assert distance.max() < 0.004
