"""Soft phantom from a patient's body mask: hydroelastic tet .vtk + .obj visual.

Drake's compliant hydroelastic geometry needs a tetrahedral volume mesh (.vtk; a
compliant .obj silently becomes its convex hull), every tet with positive volume in
Drake's orientation.  This module builds one from ``LabelVolume.body``:

1. a smoothed signed distance ``phi`` of the body mask (metres, < 0 inside) on the
   label grid (a grid finer than about 1.5 mm pooled by whole voxels first, so that
   memory follows the body's size: ``SDF_SPACING_M``); the Gaussian
   (``surface_smoothing``) removes the label map's voxel staircase;
2. a coarse grid of ``voxel_size`` cubes, axis-aligned in B, keeps the cubes whose
   centre has ``phi < 0`` (largest 6-connected component, holes filled);
3. each kept cube is split into the 6 Kuhn tets around its main diagonal, which
   gives a conforming mesh;
4. the boundary vertices are projected onto the smooth surface ``phi = 0`` (Newton
   steps along grad phi); tets that collapse (flat "slivers" whose 4 vertices all lie
   on the surface) are dropped and any tet left too flat has its vertices' moves
   halved until every tet keeps at least ``min_volume_ratio`` of its cube share.

Without step 4 the skin would be a staircase of ``voxel_size`` steps, and a probe
sliding over it sees force jumps; with it the skin is a smooth triangulated surface
within about a millimetre of the mask's.

Files (cached, see ``phantom_mesh_files``): ``phantom.vtk`` (legacy binary VTK,
tetrahedra, vertex coordinates in B metres), ``phantom.obj`` (the boundary surface,
outward faces, for Meshcat, which does not draw .vtk), ``phantom.json`` (counts and
parameters).  The cache key hashes the body mask, its affine and the parameters, so
the same patient and settings never regenerate.
"""

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.atomic import atomic_write, atomic_write_json
from sono_drake.errors import SetupError, cache_write_error

# Bump when the meshing algorithm changes, so cached meshes are rebuilt.
MESH_FORMAT_VERSION = 2

# Corners of the unit cube by bit index c = dx + 2 dy + 4 dz; the Kuhn split uses the
# six monotone paths 0 -> 7 (one per permutation of the axes).
_CUBE_CORNERS = np.array(
    [[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64
)
_KUHN_TETS = np.array(
    [
        [0, 1, 3, 7],
        [0, 1, 5, 7],
        [0, 2, 3, 7],
        [0, 2, 6, 7],
        [0, 4, 5, 7],
        [0, 4, 6, 7],
    ],
    dtype=np.int64,
)
# Faces of a tet (a, b, c, d) as vertex positions, each opposite the listed vertex.
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


@dataclass
class PhantomMeshConfig:
    """How the body mask becomes a tetrahedral mesh."""

    # Edge of the coarse cubes (metres).  Sets the tet count (6 per cube) and the
    # size of the skin triangles: 12 mm gives ~65k tets for an adult torso segment
    # 30 cm long, and skin facets that deviate from a 25 cm radius by ~0.1 mm.
    voxel_size: float = 0.012
    # Gaussian sigma applied to the signed distance before meshing (metres): rounds
    # the label map's voxel staircase; the skin moves by well under this.
    surface_smoothing: float = 0.003
    # Smallest tet volume kept after projecting the skin, as a fraction of a Kuhn
    # tet's volume (voxel_size^3 / 6).
    min_volume_ratio: float = 0.05

    def __post_init__(self) -> None:
        if not (0.002 <= self.voxel_size <= 0.05):
            raise ValueError(
                f"voxel_size must lie in [0.002, 0.05] m, got {self.voxel_size}"
            )
        if not (0.0 <= self.surface_smoothing <= 0.02):
            raise ValueError(
                "surface_smoothing must lie in [0, 0.02] m, got "
                f"{self.surface_smoothing}"
            )
        if not (0.0 < self.min_volume_ratio < 1.0):
            raise ValueError(
                f"min_volume_ratio must lie in (0, 1), got {self.min_volume_ratio}"
            )


@dataclass(frozen=True)
class TetMesh:
    """A tetrahedral mesh in B (metres) with its outward boundary triangles."""

    # (V, 3) float64 vertex positions in B.
    vertices: np.ndarray
    # (T, 4) int64 vertex indices, positive volume ((b-a) . ((c-a) x (d-a)) > 0).
    tetrahedra: np.ndarray
    # (F, 3) int64 boundary triangles, counter-clockwise seen from outside.
    surface_triangles: np.ndarray

    def tet_volumes(self) -> np.ndarray:
        return _tet_volumes(self.vertices, self.tetrahedra)

    def surface_vertex_indices(self) -> np.ndarray:
        return np.unique(self.surface_triangles)


@dataclass(frozen=True)
class PhantomMesh:
    """Cached phantom files and the mesh they hold."""

    mesh: TetMesh
    # Files: tet mesh (Drake compliant hydroelastic), surface .obj (visual).
    vtk_path: Path
    obj_path: Path
    # Counts, parameters, cache key, bounds ...
    meta: dict


# ---- meshing ------------------------------------------------------------------------
def _tet_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


# The signed distance is computed on a grid of about this spacing: a finer label
# map (a CT's native 0.7-0.9 mm) is pooled by whole voxels first (``pool_factors``),
# so its memory follows the body's size, not the scan's resolution (scipy's exact
# distance transform needs about 80 bytes per voxel: 6 GB for a 0.75-mm torso).
# The phantom's cubes are ``voxel_size`` (12 mm); label maps coarser than 1 mm
# are used as they are.
SDF_SPACING_M = 1.5e-3


def pool_factors(spacing: np.ndarray) -> np.ndarray:
    """Whole label voxels pooled per signed-distance voxel, per axis (>= 1)."""
    return np.maximum(1, np.round(SDF_SPACING_M / np.asarray(spacing))).astype(int)


def _signed_distance(volume: LabelVolume, smoothing: float):
    """Smoothed signed distance of the body mask on (a crop of) the label grid,
    pooled by ``pool_factors`` (block majority) where the grid is finer.

    Returns (phi, shift, scale): phi[I] in metres (< 0 inside) at the label voxel
    coordinates shift + scale * I (per axis; scale 1 and an integer shift unpooled).
    """
    body = volume.body
    if not body.any():
        raise SetupError("the body mask is empty: no phantom can be built")
    factors = pool_factors(volume.spacing)
    spacing = volume.spacing * factors
    # Crop to the body with a margin of a few voxels (the EDT is the costly part);
    # its extent a whole number of pooled voxels.
    occupied = [np.flatnonzero(np.any(body, axis=_others(a))) for a in range(3)]
    lower = np.array([index[0] for index in occupied])
    last = np.array([index[-1] for index in occupied])
    pad = factors * (4 + int(np.ceil(3 * smoothing / spacing.min())))
    lower = lower - pad
    upper = lower + factors * -(-(last + pad + 1 - lower) // factors)
    crop = np.zeros(tuple(upper - lower), dtype=bool)
    src_lo = np.maximum(lower, 0)
    src_hi = np.minimum(upper, body.shape)
    crop[
        tuple(
            slice(a - o, b - o) for a, b, o in zip(src_lo, src_hi, lower, strict=True)
        )
    ] = body[tuple(slice(a, b) for a, b in zip(src_lo, src_hi, strict=True))]
    if (factors > 1).any():
        blocks = crop.reshape(
            [
                n
                for pair in zip(crop.shape // factors, factors, strict=True)
                for n in pair
            ]
        ).sum(axis=(1, 3, 5), dtype=np.int32)
        crop = 2 * blocks >= int(np.prod(factors))
        del blocks
    # Voxel-centre distances to the other class overshoot the boundary (half-way
    # between the centres) by half a voxel.  In place, one class at a time: the
    # same values as np.where(crop, -(inside - half), outside - half) in float64,
    # rounded to float32, with less memory.
    half = 0.5 * float(spacing.mean())
    phi = np.empty(crop.shape, dtype=np.float32)
    distance = ndimage.distance_transform_edt(~crop, sampling=spacing)
    np.subtract(distance, half, out=distance)
    phi[...] = distance
    del distance
    distance = ndimage.distance_transform_edt(crop, sampling=spacing)
    np.subtract(distance, half, out=distance)
    np.negative(distance, out=distance)
    np.copyto(phi, distance, casting="same_kind", where=crop)
    del distance
    if smoothing > 0:
        phi = ndimage.gaussian_filter(phi, sigma=smoothing / spacing, mode="nearest")
    return phi, lower + 0.5 * (factors - 1), factors.astype(np.float64)


def _others(axis: int) -> tuple[int, int]:
    return tuple(a for a in range(3) if a != axis)


class _Field:
    """Trilinear phi and its gradient at points in B."""

    def __init__(
        self,
        volume: LabelVolume,
        phi: np.ndarray,
        shift: np.ndarray,
        scale: np.ndarray,
    ):
        self._volume = volume
        self._phi = phi
        self._shift = np.asarray(shift, dtype=np.float64)
        self._scale = np.asarray(scale, dtype=np.float64)
        self._grad = [np.gradient(phi, axis=a) for a in range(3)]
        # d I / d p_B (phi's index per metre), to turn index-space gradients into B
        # gradients.
        self._inv = np.linalg.inv(volume.affine[:3, :3]) / self._scale[:, None]

    def _coords(self, p_B: np.ndarray) -> np.ndarray:
        return ((self._volume.B_to_voxel(p_B) - self._shift) / self._scale).T

    def value(self, p_B: np.ndarray) -> np.ndarray:
        return ndimage.map_coordinates(
            self._phi, self._coords(p_B), order=1, mode="nearest"
        )

    def gradient(self, p_B: np.ndarray) -> np.ndarray:
        coords = self._coords(p_B)
        g_ijk = np.stack(
            [
                ndimage.map_coordinates(g, coords, order=1, mode="nearest")
                for g in self._grad
            ],
            axis=1,
        )
        return g_ijk @ self._inv  # (n, 3): d phi / d p_B


def _kuhn_mesh(inside: np.ndarray, origin: np.ndarray, h: float):
    """Six Kuhn tets per True cube of ``inside``; cube (i, j, k) spans
    origin + h * [i, i+1] x [j, j+1] x [k, k+1]."""
    cubes = np.argwhere(inside)  # (C, 3)
    corner_ijk = cubes[:, None, :] + _CUBE_CORNERS[None, :, :]  # (C, 8, 3)
    dims = np.array(inside.shape) + 1
    corner_flat = (corner_ijk[..., 0] * dims[1] + corner_ijk[..., 1]) * dims[
        2
    ] + corner_ijk[..., 2]  # (C, 8)
    tets_flat = corner_flat[:, _KUHN_TETS].reshape(-1, 4)  # (6C, 4)
    used, tets = np.unique(tets_flat, return_inverse=True)
    tets = tets.reshape(-1, 4)
    i, rest = np.divmod(used, dims[1] * dims[2])
    j, k = np.divmod(rest, dims[2])
    vertices = origin + h * np.stack([i, j, k], axis=1).astype(np.float64)
    return vertices, tets


def _orient_positive(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    tets = tets.copy()
    negative = _tet_volumes(vertices, tets) < 0
    tets[negative, 1], tets[negative, 2] = tets[negative, 2], tets[negative, 1].copy()
    return tets


def _boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Faces used by exactly one tet, oriented outward (tets of positive volume)."""
    faces = tets[:, _TET_FACES].reshape(-1, 3)  # (4T, 3), outward for each tet
    key = np.sort(faces, axis=1)
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    return faces[first[counts == 1]]


def build_tet_mesh(volume: LabelVolume, config: PhantomMeshConfig) -> TetMesh:
    """The phantom's tetrahedral mesh of ``volume.body`` in B (see module docstring).

    Args:
        volume: any LabelVolume; only its body mask and affine are used.
        config: meshing parameters.
    Returns:
        TetMesh with positive-volume tets and outward boundary triangles.
    """
    h = float(config.voxel_size)
    phi, shift, scale = _signed_distance(volume, config.surface_smoothing)
    field = _Field(volume, phi, shift, scale)

    # Coarse cube grid over the body's bounds in B.
    lower_vox = shift
    upper_vox = shift + scale * (np.array(phi.shape) - 1.0)
    corners = np.array(
        [[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float
    )
    box = volume.voxel_to_B(lower_vox + corners * (upper_vox - lower_vox))
    lo, hi = box.min(axis=0), box.max(axis=0)
    counts = np.maximum(np.ceil((hi - lo) / h).astype(int), 1)
    origin = 0.5 * (lo + hi) - 0.5 * h * counts
    centres = [origin[a] + h * (np.arange(counts[a]) + 0.5) for a in range(3)]
    grid = np.stack(np.meshgrid(*centres, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = (field.value(grid) < 0).reshape(tuple(counts))
    labels, n = ndimage.label(inside)
    if n == 0:
        raise SetupError(
            f"the body mask is thinner than voxel_size={h} m: no phantom cube is inside"
        )
    sizes = np.bincount(labels.reshape(-1))[1:]
    inside = ndimage.binary_fill_holes(labels == 1 + int(np.argmax(sizes)))

    vertices, tets = _kuhn_mesh(inside, origin, h)
    tets = _orient_positive(vertices, tets)
    original = vertices.copy()

    # Project the boundary vertices onto phi = 0.
    surface = np.unique(_boundary_faces(tets))
    p = vertices[surface]
    for _ in range(4):
        g = field.gradient(p)
        value = field.value(p)
        norm2 = np.maximum(np.einsum("ij,ij->i", g, g), 1e-12)
        step = (value / norm2)[:, None] * g
        # A vertex never travels more than one cube edge.
        length = np.linalg.norm(step, axis=1)
        step *= np.minimum(1.0, h / np.maximum(length, 1e-12))[:, None]
        p = p - step
        move = p - original[surface]
        dist = np.linalg.norm(move, axis=1)
        p = (
            original[surface]
            + move * np.minimum(1.0, h / np.maximum(dist, 1e-12))[:, None]
        )
    vertices[surface] = p

    # Drop collapsed surface slivers, then back off whatever is still too flat.
    min_volume = config.min_volume_ratio * h**3 / 6.0
    is_surface = np.zeros(len(vertices), dtype=bool)
    is_surface[surface] = True
    for _ in range(3):
        volumes = _tet_volumes(vertices, tets)
        sliver = is_surface[tets].all(axis=1) & (volumes < min_volume)
        if not sliver.any():
            break
        tets = tets[~sliver]
    for _ in range(30):
        volumes = _tet_volumes(vertices, tets)
        bad = volumes < min_volume
        if not bad.any():
            break
        moved = np.unique(tets[bad])
        vertices[moved] = 0.5 * (vertices[moved] + original[moved])
    else:
        bad = _tet_volumes(vertices, tets) < min_volume
        moved = np.unique(tets[bad])
        vertices[moved] = original[moved]
    # Remove vertices no tet uses any more and re-index.
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    vertices = vertices[used]
    if (_tet_volumes(vertices, tets) <= 0).any():  # pragma: no cover - guarded above
        raise RuntimeError("phantom meshing produced a non-positive tet")
    return TetMesh(
        vertices=vertices, tetrahedra=tets, surface_triangles=_boundary_faces(tets)
    )


# ---- files and cache ----------------------------------------------------------------
def default_cache_dir() -> Path:
    """$SONO_DRAKE_CACHE, else ~/.cache/sono_drake."""
    env = os.environ.get("SONO_DRAKE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "sono_drake"


def phantom_cache_key(volume: LabelVolume, config: PhantomMeshConfig) -> str:
    """Hash of the body mask, its affine, the parameters and the algorithm version."""
    digest = hashlib.sha256()
    digest.update(f"phantom-mesh-v{MESH_FORMAT_VERSION}".encode())
    digest.update(np.asarray(volume.shape, dtype=np.int64).tobytes())
    digest.update(np.round(volume.affine, 12).astype(np.float64).tobytes())
    digest.update(np.packbits(volume.body, axis=None).tobytes())
    digest.update(json.dumps(asdict(config), sort_keys=True).encode())
    return digest.hexdigest()[:20]


def write_vtk(path: Path, mesh: TetMesh) -> None:
    """Legacy binary VTK unstructured grid of tetrahedra (what Drake reads)."""
    import meshio

    meshio.write(
        str(path),
        meshio.Mesh(mesh.vertices, [("tetra", mesh.tetrahedra)]),
        file_format="vtk",
        binary=True,
    )


def write_obj(path: Path, mesh: TetMesh) -> None:
    """The boundary surface as a Wavefront .obj (1-based faces, outward)."""
    used, faces = np.unique(mesh.surface_triangles, return_inverse=True)
    faces = faces.reshape(-1, 3) + 1
    with open(path, "w") as f:
        f.write("# sono_drake phantom skin (B frame, metres)\n")
        np.savetxt(f, mesh.vertices[used], fmt="v %.6f %.6f %.6f")
        np.savetxt(f, faces, fmt="f %d %d %d")


def read_vtk(path: Path) -> TetMesh:
    import meshio

    data = meshio.read(str(path))
    tets = np.asarray(data.cells_dict["tetra"], dtype=np.int64)
    vertices = np.asarray(data.points, dtype=np.float64)
    return TetMesh(vertices, tets, _boundary_faces(tets))


def phantom_mesh_files(
    volume: LabelVolume,
    config: PhantomMeshConfig | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> PhantomMesh:
    """The phantom's .vtk/.obj for ``volume``, built once and cached.

    Args:
        volume: the patient's LabelVolume (its body mask is meshed).
        config: meshing parameters (default PhantomMeshConfig()).
        cache_dir: cache root (default ``default_cache_dir()``); files go to
            ``<cache_dir>/phantoms/<key>/``.
    Returns:
        PhantomMesh with the mesh, file paths and metadata.
    """
    config = config or PhantomMeshConfig()
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = phantom_cache_key(volume, config)
    folder = root / "phantoms" / key
    vtk_path, obj_path, meta_path = (
        folder / "phantom.vtk",
        folder / "phantom.obj",
        folder / "phantom.json",
    )
    if meta_path.is_file() and vtk_path.is_file() and obj_path.is_file():
        meta = json.loads(meta_path.read_text())
        return PhantomMesh(read_vtk(vtk_path), vtk_path, obj_path, meta)

    mesh = build_tet_mesh(volume, config)
    volumes = mesh.tet_volumes()
    meta = {
        "cache_key": key,
        "format_version": MESH_FORMAT_VERSION,
        "config": asdict(config),
        "num_vertices": int(len(mesh.vertices)),
        "num_tetrahedra": int(len(mesh.tetrahedra)),
        "num_surface_triangles": int(len(mesh.surface_triangles)),
        "volume_m3": float(volumes.sum()),
        "min_tet_volume_m3": float(volumes.min()),
        "bounds_B": [
            mesh.vertices.min(axis=0).tolist(),
            mesh.vertices.max(axis=0).tolist(),
        ],
        "source": str(volume.meta.get("source", "")),
    }
    # Each file is written atomically (sono_drake.atomic) and phantom.json, the
    # marker the cache looks for, last: an interrupted build leaves no marker and
    # is rebuilt; two processes building the same key write identical files.
    # Drake reads the phantom from its file, so the cache must take it.
    try:
        atomic_write(vtk_path, lambda tmp: write_vtk(tmp, mesh))
        atomic_write(obj_path, lambda tmp: write_obj(tmp, mesh))
        atomic_write_json(meta_path, meta, indent=2)
    except OSError as error:
        raise cache_write_error("phantom mesh", folder, error) from None
    return PhantomMesh(mesh, vtk_path, obj_path, meta)
