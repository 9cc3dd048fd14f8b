"""BodySurface against an analytic ellipsoid body and on a synthetic patient."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.anatomy.surface import BodySurface

SEMI = np.array([0.12, 0.09, 0.10])  # ellipsoid semi-axes (m)


@pytest.fixture(scope="module")
def ellipsoid_surface(tmp_path_factory):
    spacing = 0.002
    n = np.ceil(2 * SEMI / spacing).astype(int) + 12
    ijk = np.indices(n).reshape(3, -1).T
    affine = np.diag([spacing] * 3 + [1.0])
    affine[:3, 3] = -(n - 1) / 2 * spacing
    p = ijk * spacing + affine[:3, 3]
    inside = (((p / SEMI) ** 2).sum(1) <= 1).reshape(n)
    volume = LabelVolume(
        labels=inside.astype(np.uint8),
        affine=affine,
        node_names=("liver",) + ("x",) * 6,
        body=inside,
    )
    return BodySurface.from_volume(volume, cache_dir=tmp_path_factory.mktemp("c"))


def _ellipsoid_normal(p):
    g = p / SEMI**2
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def test_mesh_is_watertight_and_encloses_the_ellipsoid_volume(ellipsoid_surface):
    mesh = ellipsoid_surface.mesh
    assert mesh.is_watertight
    expected = 4 / 3 * np.pi * SEMI.prod()
    assert abs(mesh.volume - expected) / expected < 0.03


def test_closest_points_lie_on_mesh_and_match_the_ellipsoid(ellipsoid_surface, rng):
    directions = rng.normal(size=(300, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    on_ellipsoid = directions / np.sqrt(
        ((directions / SEMI) ** 2).sum(1, keepdims=True)
    )
    normals_true = _ellipsoid_normal(on_ellipsoid)
    queries = on_ellipsoid + 0.01 * normals_true  # 1 cm outside
    points, normals, distances = ellipsoid_surface.closest_points(queries)
    # On the mesh: trimesh's own exact proximity query finds them at distance ~0.
    import trimesh

    _, on_mesh_distance, _ = trimesh.proximity.closest_point(
        ellipsoid_surface.mesh, points
    )
    assert np.max(on_mesh_distance) < 1e-9
    # Close to the analytic answer (mesh from 2 mm voxels: within ~1.5 mm).
    assert np.max(np.abs(distances - 0.01)) < 1.5e-3
    assert np.max(np.linalg.norm(points - on_ellipsoid, axis=1)) < 2.5e-3
    # Normals point outward, along the analytic normal.
    assert np.min(np.einsum("ij,ij->i", normals, normals_true)) > 0.98


def test_signed_distance_is_negative_inside(ellipsoid_surface):
    sd = ellipsoid_surface.signed_distance(np.array([[0.0, 0, 0], [0.2, 0, 0]]))
    assert sd[0] < -0.08 and sd[1] > 0.07


def test_parameterization_round_trips_and_lands_on_skin(ellipsoid_surface, rng):
    region = ellipsoid_surface.abdomen_region(margin=0.02)
    theta = rng.uniform(*region["theta"], 200)
    height = rng.uniform(*region["height"], 200)
    points, normals = ellipsoid_surface.param_to_point(theta, height)
    theta_back, height_back = ellipsoid_surface.point_to_param(points)
    assert np.allclose(theta_back, theta, atol=1e-12)
    assert np.allclose(height_back, height, atol=1e-12)
    _, _, distance = ellipsoid_surface.closest_points(points)
    assert distance.max() < 1e-3
    # theta = 0 is anterior (+y), positive toward the patient's right (+x).
    p0, n0 = ellipsoid_surface.param_to_point(np.array([0.0, np.pi / 2]), np.zeros(2))
    assert np.allclose(p0[0], [0, SEMI[1], 0], atol=2e-3)
    assert np.allclose(p0[1], [SEMI[0], 0, 0], atol=2e-3)
    assert n0[0, 1] > 0.99 and n0[1, 0] > 0.99


def test_ray_cast_hits_the_front_of_the_body(ellipsoid_surface):
    points, hit = ellipsoid_surface.ray_cast(
        np.array([[0, 0.5, 0], [0.5, 0.5, 0]]), np.array([[0, -1.0, 0], [0, 1.0, 0]])
    )
    assert hit.tolist() == [True, False]
    assert np.allclose(points[0], [0, SEMI[1], 0], atol=2e-3)


def test_synthetic_patient_surface_is_cached_and_outward(synthetic_patient, tmp_path):
    # A cache of its own: the session's holds other tests' surfaces.
    a = BodySurface.from_volume(synthetic_patient.volume, cache_dir=tmp_path)
    files = list((tmp_path / "surfaces").glob("*.npz"))
    assert len(files) == 1
    b = BodySurface.from_volume(synthetic_patient.volume, cache_dir=tmp_path)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert a.mesh.is_watertight
    region = a.abdomen_region()
    points, normals = a.param_to_point(np.linspace(*region["theta"], 9), np.zeros(9))
    volume = synthetic_patient.volume
    assert volume.inside_body(points - 0.005 * normals).all()
    assert not volume.inside_body(points + 0.005 * normals).any()


def test_closest_points_are_the_nearest_and_do_not_depend_on_the_batch(
    ellipsoid_surface, rng
):
    # 600 queries within 2 cm of the skin: more than two blocks of the
    # vectorised search.
    directions = rng.normal(size=(600, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    on_ellipsoid = directions / np.sqrt(
        ((directions / SEMI) ** 2).sum(1, keepdims=True)
    )
    queries = on_ellipsoid + rng.uniform(-0.02, 0.02, (600, 1)) * _ellipsoid_normal(
        on_ellipsoid
    )
    points, normals, distances = ellipsoid_surface.closest_points(queries)
    # The nearest point of the whole mesh, as trimesh's proximity query finds
    # it, to within 10 micrometres (the two differ by a few, either way, where
    # neighbouring triangles are nearly as near).
    import trimesh

    _, nearest, _ = trimesh.proximity.closest_point(ellipsoid_surface.mesh, queries)
    np.testing.assert_allclose(distances, nearest, atol=1e-5)
    # A point's answer is the same queried alone as in the batch.
    for i in (0, 255, 256, 511, 512, 599):
        alone = ellipsoid_surface.closest_points(queries[i])
        for got, batch in zip(alone, (points, normals, distances), strict=True):
            np.testing.assert_array_equal(got[0], batch[i])


def test_the_mask_centroid_is_the_mean_voxel_index_without_listing_the_voxels():
    from sono_drake.anatomy.label_volume import mask_centroid_ijk

    rng = np.random.default_rng(3)
    for _ in range(20):
        mask = rng.random(tuple(rng.integers(1, 30, 3))) < rng.uniform(0.01, 0.9)
        if mask.any():
            assert np.array_equal(mask_centroid_ijk(mask), np.argwhere(mask).mean(0))
    mask = np.zeros((4, 5, 6), bool)
    mask[1, 2, 3] = mask[3, 4, 5] = True
    assert mask_centroid_ijk(mask).tolist() == [2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="empty"):
        mask_centroid_ijk(np.zeros((3, 3, 3), bool))


def test_the_in_place_blur_is_scipys_gaussian_filter(monkeypatch):
    from scipy import ndimage

    from sono_drake.anatomy import surface

    rng = np.random.default_rng(4)
    field = (rng.random((23, 17, 31)) < 0.4).astype(np.float32)
    # Blocks of a few lines, so every pass is cut into many blocks.
    monkeypatch.setattr(surface, "_BLUR_BLOCK_VOXELS", 50)
    for sigma in ((2.0, 1.0, 3.5), (1.5, 0.0, 0.7), (0.0, 0.0, 2.0)):
        blurred = field.copy()
        surface._gaussian_in_place(blurred, np.array(sigma))
        assert np.array_equal(blurred, ndimage.gaussian_filter(field, sigma))


def test_a_body_one_slice_thin_is_a_surface_error(tmp_path):
    """marching cubes used to raise a bare ValueError ("Surface level must be
    within volume data range") from deep inside a run or a dataset build."""
    from sono_drake.anatomy.surface import SurfaceError

    body = np.zeros((30, 20, 1), bool)
    body[5:25, 4:16] = True
    volume = LabelVolume(
        labels=body.astype(np.uint8),
        affine=np.diag([0.003] * 3 + [1.0]),
        node_names=("liver",) + ("x",) * 6,
        body=body,
    )
    with pytest.raises(SurfaceError, match="too thin to mesh"):
        BodySurface.from_volume(volume, cache_dir=tmp_path, use_cache=False)


def test_a_damaged_cached_surface_is_built_again(tmp_path):
    """A cache file cut short (a full disk, an older format) is rebuilt and
    written over, not an error on every later run."""
    body = np.zeros((30, 24, 20), bool)
    body[5:25, 4:20, 3:17] = True
    affine = np.diag([3e-3, 3e-3, 3e-3, 1.0])
    volume = LabelVolume(body.astype(np.uint8), affine, ("liver",), body=body)
    built = BodySurface.from_volume(volume, cache_dir=tmp_path)
    (cached,) = (tmp_path / "surfaces").glob("*.npz")
    cached.write_bytes(cached.read_bytes()[:100])
    again = BodySurface.from_volume(volume, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.mesh.vertices, built.mesh.vertices)
    np.testing.assert_array_equal(again.cut_planes, built.cut_planes)
    with np.load(cached) as data:  # written over: whole again
        np.testing.assert_array_equal(data["faces"], built.mesh.faces)


def test_a_mesh_cached_by_another_mesher_version_is_not_read(tmp_path, monkeypatch):
    """The cache key holds SURFACE_CACHE_VERSION: after a change to the mesher a
    mesh cached before it is not returned for the same mask."""
    from sono_drake.anatomy import surface as surface_module

    body = np.zeros((30, 24, 20), bool)
    body[5:25, 4:20, 3:17] = True
    affine = np.diag([3e-3, 3e-3, 3e-3, 1.0])
    volume = LabelVolume(body.astype(np.uint8), affine, ("liver",), body=body)
    monkeypatch.setattr(surface_module, "SURFACE_CACHE_VERSION", "old")
    built = BodySurface.from_volume(volume, cache_dir=tmp_path)
    (old_file,) = (tmp_path / "surfaces").glob("*.npz")
    # A stale entry: the same key holds a different (shifted) mesh.
    with np.load(old_file) as data:
        stale = {name: data[name] for name in data.files}
    stale["vertices"] = stale["vertices"] + 0.05
    np.savez_compressed(old_file, **stale)
    assert BodySurface.from_volume(volume, cache_dir=tmp_path).mesh.vertices[
        0, 0
    ] == pytest.approx(built.mesh.vertices[0, 0] + 0.05)  # read back under "old"
    monkeypatch.setattr(surface_module, "SURFACE_CACHE_VERSION", "new")
    fresh = BodySurface.from_volume(volume, cache_dir=tmp_path)
    np.testing.assert_array_equal(fresh.mesh.vertices, built.mesh.vertices)
    assert len(list((tmp_path / "surfaces").glob("*.npz"))) == 2


def test_a_cache_that_cannot_take_the_mesh_still_gives_the_surface(
    tmp_path, monkeypatch
):
    """The skin-mesh cache is only a cache: when it refuses the file (read-only,
    full) the surface is built all the same, and nothing is left there."""
    import sono_drake.atomic

    body = np.zeros((30, 24, 20), bool)
    body[5:25, 4:20, 3:17] = True
    affine = np.diag([3e-3, 3e-3, 3e-3, 1.0])
    volume = LabelVolume(body.astype(np.uint8), affine, ("liver",), body=body)
    expected = BodySurface.from_volume(volume, use_cache=False)

    def refuse(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(sono_drake.atomic, "atomic_write", refuse)
    with pytest.warns(UserWarning, match="cannot keep the mesh"):
        surface = BodySurface.from_volume(volume, cache_dir=tmp_path)
    np.testing.assert_array_equal(surface.mesh.vertices, expected.mesh.vertices)
    assert not (tmp_path / "surfaces").exists()
