"""BodySurface: the skin as a smooth watertight mesh in B, with vectorized queries.

Construction (``BodySurface.from_volume``): the body mask is padded with empty
voxels beyond the blur's reach (so the mesh closes where the scan is cut), blurred
with a Gaussian of ``smoothing_mm``, and the 0.5 level set extracted with marching cubes
(scikit-image) every ``step_voxels`` voxels; the mesh is then Taubin-smoothed
(trimesh), which smooths without shrinking.  The result is watertight with outward
face normals.

Queries (all vectorized over many points, metres, frame B):
- ``closest_points(p_B)``: nearest point on the mesh, the outward unit normal there
  (barycentric blend of vertex normals), and the unsigned distance;
- ``signed_distance(p_B)``: negative inside the body;
- ``ray_cast(origins, directions)``: first hit along each ray.

Parameterization of the anterior/lateral abdomen: cylindrical coordinates about the
body's cranio-caudal axis (the vertical line through the body mask's centroid),
``theta`` = angle from anterior (+y) toward the patient's right (+x), radians, and
``height`` = z in B (metres).  ``param_to_point(theta, height)`` casts the ray from
the axis outward and returns the skin point and normal (pre-tabulated on a grid and
interpolated bilinearly); ``point_to_param(p_B)`` is the exact inverse for points on
that surface.  The anterior/lateral abdomen is ``ABDOMEN_THETA`` (-100..+100 deg:
anterior wall to both flanks) x the height range with at least ``margin`` from the
scan's ends.

Cut faces are not skin.  A real CT is cut at its top and bottom (and often at the
sides, by the field of view or the table); where the body mask touches a face of the
volume, the mesh closes along that face only because of the padding, and those caps
(and the skin distorted by the blur next to them) are not skin a probe can touch.  The
rule: every face of the voxel grid that a body voxel touches is a *cut plane* (in B,
at the outer boundary of the border voxels); a point is on real skin only if it lies
at least ``SurfaceSettings.cut_margin_mm`` inside every cut plane
(``on_real_skin``).  The margin covers the blur (2 sigma) and the marching-cubes
stride.  The (theta, height) map records which table cells are real skin, and
``abdomen_region`` spans only heights that have real skin; its ``margin`` applies to
ends of the mesh that are NOT cut (a scan that really ends at the body's end).

Meshes are cached as .npz under ``cache_dir`` (default ``$SONO_DRAKE_CACHE`` or
``~/.cache/sono_drake``), keyed by a hash of the mask, the affine, the settings and
``SURFACE_CACHE_VERSION`` (raised whenever the mesh a given mask yields changes, so
that stale meshes are not read back).
"""

from __future__ import annotations

import hashlib
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from sono_drake.anatomy.label_volume import LabelVolume, mask_centroid_ijk

ABDOMEN_THETA = (np.deg2rad(-100.0), np.deg2rad(100.0))
# Part of every mesh cache key: raise it when the mesh built from a mask changes.
SURFACE_CACHE_VERSION = "2026-12-25"


def default_cache_dir() -> Path:
    """$SONO_DRAKE_CACHE, else ~/.cache/sono_drake (never inside the repository)."""
    root = os.environ.get("SONO_DRAKE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "sono_drake"


@dataclass(frozen=True)
class SurfaceSettings:
    # Gaussian blur of the mask before marching cubes (mm): smooths voxel steps.
    smoothing_mm: float = 3.0
    # Marching-cubes stride (voxels): larger = coarser, faster mesh.
    step_voxels: int = 2
    # Taubin smoothing iterations on the mesh.
    taubin_iterations: int = 10
    # Parameterization table resolution (deg, mm).
    theta_step_deg: float = 1.0
    height_step_mm: float = 2.0
    # Skin closer than this (mm) to a cut face of the volume is not real skin (see
    # module docstring): 2 sigma of the 3 mm blur plus a 6 mm marching-cubes stride.
    cut_margin_mm: float = 12.0

    def __post_init__(self) -> None:
        if self.smoothing_mm < 0:
            raise ValueError(f"smoothing_mm must be >= 0, got {self.smoothing_mm}")
        if self.step_voxels < 1:
            raise ValueError(f"step_voxels must be >= 1, got {self.step_voxels}")
        if self.cut_margin_mm < 0:
            raise ValueError(f"cut_margin_mm must be >= 0, got {self.cut_margin_mm}")


# Points per vectorised closest-point call (BodySurface.closest_points).
_CLOSEST_BLOCK = 256


def _point_triangle_closest(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (n, 3); returns
    (points, barycentric (n, 3)).  Ericson, Real-Time Collision Detection, 5.1.5."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    n = len(p)
    bary = np.zeros((n, 3))
    done = np.zeros(n, dtype=bool)

    def assign(mask, weights):
        nonlocal done
        mask = mask & ~done
        bary[mask] = weights[mask] if weights.ndim == 2 else weights
        done |= mask

    with np.errstate(divide="ignore", invalid="ignore"):
        assign((d1 <= 0) & (d2 <= 0), np.array([1.0, 0, 0]))
        assign((d3 >= 0) & (d4 <= d3), np.array([0, 1.0, 0]))
        v = d1 / (d1 - d3)
        assign((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - v, v, 0 * v], 1))
        assign((d6 >= 0) & (d5 <= d6), np.array([0, 0, 1.0]))
        w = d2 / (d2 - d6)
        assign((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - w, 0 * w, w], 1))
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        assign(
            (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
            np.stack([0 * w, 1 - w, w], 1),
        )
        denom = 1.0 / (va + vb + vc)
        v = vb * denom
        w = vc * denom
        assign(np.ones(n, dtype=bool), np.stack([1 - v - w, v, w], 1))
    points = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return points, bary


class BodySurface:
    """The skin mesh of one volume with closest-point, ray and (theta, height) maps."""

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        axis_xy: np.ndarray,
        height_range: tuple[float, float],
        settings: SurfaceSettings = SurfaceSettings(),
        cut_planes: np.ndarray | None = None,
    ):
        import trimesh

        self.mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        self.settings = settings
        self.axis_xy = np.asarray(axis_xy, dtype=float)
        self.height_range = (float(height_range[0]), float(height_range[1]))
        self._vertex_normals = np.asarray(self.mesh.vertex_normals, dtype=float)
        self._triangles = np.asarray(self.mesh.triangles, dtype=float)
        self._centroid_tree = cKDTree(self._triangles.mean(axis=1))
        self._radius_table = None
        # (F, 4) cut planes [n_B, c]: n . p + c = depth inside the volume (metres).
        self.cut_planes = (
            np.zeros((0, 4)) if cut_planes is None else np.asarray(cut_planes, float)
        )

    # ---- construction ---------------------------------------------------------
    @classmethod
    def from_volume(
        cls,
        volume: LabelVolume,
        settings: SurfaceSettings = SurfaceSettings(),
        cache_dir: str | Path | None = None,
        use_cache: bool = True,
    ) -> BodySurface:
        """Skin mesh of ``volume.body`` (cached; see module docstring)."""
        key = hashlib.sha256()
        key.update(SURFACE_CACHE_VERSION.encode())
        key.update(np.packbits(volume.body).tobytes())
        key.update(np.asarray(volume.shape).tobytes())
        key.update(volume.affine.tobytes())
        key.update(repr(settings).encode())
        cache_path = Path(cache_dir or default_cache_dir()) / "surfaces"
        cache_file = cache_path / f"{key.hexdigest()[:24]}.npz"
        if use_cache and cache_file.exists():
            try:
                with np.load(cache_file) as data:
                    return cls(
                        data["vertices"],
                        data["faces"],
                        data["axis_xy"],
                        tuple(data["height_range"]),
                        settings,
                        data["cut_planes"],
                    )
            except (
                OSError,
                ValueError,
                KeyError,
                EOFError,
                zipfile.BadZipFile,
                zlib.error,
            ):
                pass  # damaged: built again and written over
        vertices, faces = _skin_mesh(volume, settings)
        centroid = volume.voxel_to_B(mask_centroid_ijk(volume.body)[None])[0]
        z_values = vertices[:, 2]
        surface = cls(
            vertices,
            faces,
            centroid[:2],
            (float(z_values.min()), float(z_values.max())),
            settings,
            cut_planes_of(volume),
        )
        if use_cache:
            from sono_drake.atomic import atomic_write

            try:
                atomic_write(
                    cache_file,
                    lambda tmp: np.savez_compressed(
                        tmp,
                        vertices=vertices,
                        faces=faces,
                        axis_xy=surface.axis_xy,
                        height_range=np.array(surface.height_range),
                        cut_planes=surface.cut_planes,
                    ),
                )
            except OSError as error:  # a read-only or full cache
                import warnings

                warnings.warn(
                    f"skin-mesh cache {cache_path} cannot keep the mesh "
                    f"({error.strerror or error}): it is built on every run",
                    stacklevel=2,
                )
        return surface

    # ---- real skin --------------------------------------------------------------
    def cut_depth(self, p_B: np.ndarray) -> np.ndarray:
        """Distance (m) of points (..., 3) inside the nearest cut plane (inf: none)."""
        p = np.asarray(p_B, float)
        if len(self.cut_planes) == 0:
            return np.full(p.shape[:-1], np.inf)
        depth = p @ self.cut_planes[:, :3].T + self.cut_planes[:, 3]
        return depth.min(axis=-1)

    def on_real_skin(self, p_B: np.ndarray) -> np.ndarray:
        """True where points (..., 3) are at least the cut margin inside every cut
        plane of the volume (module docstring): skin a probe may touch."""
        return self.cut_depth(p_B) >= self.settings.cut_margin_mm * 1e-3

    # ---- closest points -------------------------------------------------------
    def closest_points(self, p_B: np.ndarray, candidates: int = 12):
        """Closest skin points, outward normals and distances for points (n, 3).

        Exact among the ``candidates`` triangles with the nearest centroids (on this
        smooth, fine mesh, for points within a few centimetres of the skin, the
        nearest point to within micrometres: trimesh's proximity query agrees to
        4 um on a 2-mm ellipsoid, tests/anatomy/test_surface.py).
        Returns:
            points_B (n, 3), normals_B (n, 3) unit outward, distances (n,) metres.
        """
        p = np.asarray(p_B, dtype=float).reshape(-1, 3)
        n, k = len(p), min(candidates, len(self._triangles))
        _, index = self._centroid_tree.query(p, k=k)
        index = index.reshape(n, k)
        best_points, best_bary = np.zeros((n, 3)), np.zeros((n, 3))
        best_dist, best_face = np.zeros(n), np.zeros(n, dtype=int)
        # All (point, candidate) pairs of a block of points in one call: the
        # probe's per-frame projection queries single points, where one call per
        # candidate cost 6x more; blocks keep large queries in cache.
        for start in range(0, n, _CLOSEST_BLOCK):
            block = slice(start, min(n, start + _CLOSEST_BLOCK))
            faces = index[block].ravel()  # point-major: (point, candidate)
            tri = self._triangles[faces]
            q = np.repeat(p[block], k, axis=0)
            points, bary = _point_triangle_closest(q, tri[:, 0], tri[:, 1], tri[:, 2])
            dist = np.linalg.norm(points - q, axis=1).reshape(-1, k)
            # The nearest candidate; among equals the first (nearest centroid).
            pick = np.arange(len(dist)) * k + dist.argmin(axis=1)
            best_points[block], best_bary[block] = points[pick], bary[pick]
            best_dist[block], best_face[block] = dist.ravel()[pick], faces[pick]
        corners = self.mesh.faces[best_face]
        normals = np.einsum("ni,nij->nj", best_bary, self._vertex_normals[corners])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return best_points, normals, best_dist

    def signed_distance(self, p_B: np.ndarray) -> np.ndarray:
        """Distance to the skin (metres), negative inside the body."""
        p = np.asarray(p_B, dtype=float).reshape(-1, 3)
        points, normals, dist = self.closest_points(p)
        side = np.sign(np.einsum("ij,ij->i", p - points, normals))
        return np.where(side == 0, 0.0, side * dist)

    # ---- rays -----------------------------------------------------------------
    def ray_cast(self, origins: np.ndarray, directions: np.ndarray):
        """First hits of rays (n, 3) with the skin: (points (n, 3), hit (n,) bool).

        Rays that miss give NaN points and hit = False.
        """
        origins = np.asarray(origins, float).reshape(-1, 3)
        directions = np.asarray(directions, float).reshape(-1, 3)
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        locations, ray_index, _ = self.mesh.ray.intersects_location(
            origins, directions, multiple_hits=True
        )
        points = np.full(origins.shape, np.nan)
        best = np.full(len(origins), np.inf)
        locations = np.asarray(locations, float).reshape(-1, 3)
        ray_index = np.asarray(ray_index, np.int64)
        t = np.einsum("ij,ij->i", locations - origins[ray_index], directions[ray_index])
        ahead = t >= 0
        t, rays, locations = t[ahead], ray_index[ahead], locations[ahead]
        if len(t):
            # Nearest hit per ray: sort by (ray, t) and keep each ray's first.
            order = np.lexsort((t, rays))
            first = order[np.r_[True, rays[order][1:] != rays[order][:-1]]]
            best[rays[first]] = t[first]
            points[rays[first]] = locations[first]
        return points, np.isfinite(best)

    # ---- (theta, height) parameterization -------------------------------------
    def _radius_grid(self):
        if self._radius_table is None:
            s = self.settings
            thetas = np.deg2rad(np.arange(-180.0, 180.0 + 1e-9, s.theta_step_deg))
            lo, hi = self.height_range
            heights = np.arange(lo + 1e-3, hi - 1e-3, s.height_step_mm * 1e-3)
            radius = np.full((len(thetas), len(heights)), np.nan)
            directions = np.stack([np.sin(thetas), np.cos(thetas)], -1)  # (T, 2)
            for j, height in enumerate(heights):
                radius[:, j] = self._section_radii(height, directions)
            T, H = np.meshgrid(thetas, heights, indexing="ij")
            points = np.stack(
                [
                    self.axis_xy[0] + radius * np.sin(T),
                    self.axis_xy[1] + radius * np.cos(T),
                    H,
                ],
                -1,
            )
            real = np.isfinite(radius) & self.on_real_skin(points)
            self._radius_table = (thetas, heights, radius, real)
        return self._radius_table

    def _section_radii(self, height: float, directions: np.ndarray) -> np.ndarray:
        """Outermost crossing radius of rays from the axis in the plane z = height."""
        import trimesh

        segments = trimesh.intersections.mesh_plane(
            self.mesh, plane_normal=[0, 0, 1], plane_origin=[0, 0, height]
        )
        if len(segments) == 0:
            return np.full(len(directions), np.nan)
        a = segments[:, 0, :2] - self.axis_xy  # (S, 2)
        e = segments[:, 1, :2] - segments[:, 0, :2]
        # Solve t d = a + s e for every (ray, segment): 2x2 systems by Cramer's rule.
        d = directions[:, None, :]  # (T, 1, 2)
        det = e[None, :, 0] * d[..., 1] - e[None, :, 1] * d[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (e[None, :, 0] * a[None, :, 1] - e[None, :, 1] * a[None, :, 0]) / det
            s = (d[..., 0] * a[None, :, 1] - d[..., 1] * a[None, :, 0]) / det
        valid = (np.abs(det) > 1e-15) & (s >= 0) & (s <= 1) & (t > 0)
        t = np.where(valid, t, -np.inf).max(axis=1)
        return np.where(np.isfinite(t), t, np.nan)

    def param_to_point(self, theta: np.ndarray, height: np.ndarray, clip: bool = False):
        """Skin points and outward normals at (theta (rad), height (m)) arrays.

        Heights outside the tabulated range raise ValueError, or with ``clip`` are
        clamped to it (the point then lies at the mesh's end, which is never real
        skin where the scan is cut: callers' real-skin checks reject it).
        """
        thetas, heights, radius, _ = self._radius_grid()
        theta = np.asarray(theta, float)
        height = np.asarray(height, float)
        wrapped = (theta + np.pi) % (2 * np.pi) - np.pi
        ti = np.clip(
            (wrapped - thetas[0]) / (thetas[1] - thetas[0]), 0, len(thetas) - 1.000001
        )
        if clip:
            height = np.clip(height, heights[0], heights[-1])
        hi = (height - heights[0]) / (heights[1] - heights[0])
        if np.any((hi < 0) | (hi > len(heights) - 1)):
            raise ValueError(
                "height outside the surface's range "
                f"{heights[0]:.3f}..{heights[-1]:.3f} m"
            )
        hi = np.clip(hi, 0, len(heights) - 1.000001)
        t0, h0 = np.floor(ti).astype(int), np.floor(hi).astype(int)
        ft, fh = ti - t0, hi - h0
        r = (
            radius[t0, h0] * (1 - ft) * (1 - fh)
            + radius[t0 + 1, h0] * ft * (1 - fh)
            + radius[t0, h0 + 1] * (1 - ft) * fh
            + radius[t0 + 1, h0 + 1] * ft * fh
        )
        if not np.all(np.isfinite(r)):
            raise SurfaceError(
                "the skin has no point along some directions from the body's axis "
                "(a body mask that is no closed torso, e.g. the hull of an "
                "organ-only label map): give the patient's CT or a body mask"
            )
        points = np.stack(
            [
                self.axis_xy[0] + r * np.sin(wrapped),
                self.axis_xy[1] + r * np.cos(wrapped),
                height,
            ],
            -1,
        )
        _, normals, _ = self.closest_points(points.reshape(-1, 3))
        return points, normals.reshape(points.shape)

    def point_to_param(self, p_B: np.ndarray):
        """(theta (rad), height (m)) of points (..., 3): the exact inverse map."""
        p = np.asarray(p_B, float)
        theta = np.arctan2(p[..., 0] - self.axis_xy[0], p[..., 1] - self.axis_xy[1])
        return theta, p[..., 2].copy()

    def abdomen_region(self, margin: float = 0.03) -> dict:
        """The anterior/lateral abdomen in (theta, height): rad and metres.

        Heights span the real skin of the abdomen window (cut faces excluded, see the
        module docstring); ``margin`` (m) is kept from mesh ends that are not cut.
        Raises SurfaceError when no real skin is left (a slab thinner than twice the
        cut margin).
        """
        thetas, heights, _, real = self._radius_grid()
        window = (thetas >= ABDOMEN_THETA[0]) & (thetas <= ABDOMEN_THETA[1])
        rows = real[window].any(axis=0)
        if not rows.any():
            raise SurfaceError(
                "no real skin in the abdomen window: the scan's cut faces leave "
                f"nothing (height range {1e3 * (heights[-1] - heights[0]):.0f} mm, "
                f"cut margin {self.settings.cut_margin_mm:g} mm)"
            )
        lo, hi = float(heights[rows][0]), float(heights[rows][-1])
        bottom_cut, top_cut = self._cut_ends()
        if not bottom_cut:
            lo = max(lo, float(heights[0] + margin))
        if not top_cut:
            hi = min(hi, float(heights[-1] - margin))
        if hi <= lo:
            raise SurfaceError(
                f"the real skin band is {1e3 * max(hi - lo, 0):.0f} mm tall, too thin "
                f"to scan (cut margin {self.settings.cut_margin_mm:g} mm at each cut "
                "end of the scan)"
            )
        return {"theta": ABDOMEN_THETA, "height": (lo, hi)}

    def _cut_ends(self) -> tuple[bool, bool]:
        """Whether the mesh's lower / upper end (in z_B) lies on a cut plane."""
        if len(self.cut_planes) == 0:
            return False, False
        normals_z = self.cut_planes[:, 2]
        return bool((normals_z > 0.5).any()), bool((normals_z < -0.5).any())

    def real_skin_fraction(self) -> float:
        """Fraction of the abdomen window's table cells that are real skin."""
        thetas, _, radius, real = self._radius_grid()
        window = (thetas >= ABDOMEN_THETA[0]) & (thetas <= ABDOMEN_THETA[1])
        finite = np.isfinite(radius[window])
        return float(real[window].sum() / max(finite.sum(), 1))


class SurfaceError(ValueError):
    """A volume whose skin cannot serve as a scanning surface."""


def cut_planes_of(volume: LabelVolume) -> np.ndarray:
    """Cut planes of a volume: one per grid face that a body voxel touches.

    Returns (F, 4) rows [n_B, c] with n the unit normal pointing into the volume, so
    that n . p_B + c is the depth (m) of p_B inside that face; the plane lies on the
    outer boundary of the border voxels (index -0.5 or n - 0.5).
    """
    body = volume.body
    affine = np.asarray(volume.affine, float)
    rows = []
    for axis in range(3):
        size = body.shape[axis]
        for side, index, boundary in ((+1, 0, -0.5), (-1, size - 1, size - 0.5)):
            if not body.take(index, axis=axis).any():
                continue
            # Plane normal in B: the gradient of the voxel coordinate along ``axis``
            # (a row of the inverse affine), pointing into the volume.
            gradient = np.linalg.inv(affine[:3, :3])[axis]
            norm = np.linalg.norm(gradient)
            n = side * gradient / norm
            # A point on the plane: any voxel centre with that coordinate at boundary.
            ijk = np.zeros(3)
            ijk[axis] = boundary
            p = affine[:3, :3] @ ijk + affine[:3, 3]
            rows.append(np.concatenate([n, [-float(n @ p)]]))
    return np.array(rows, float).reshape(-1, 4)


# Voxels per block of the in-place blur's passes.
_BLUR_BLOCK_VOXELS = 1 << 22


def _gaussian_in_place(field: np.ndarray, sigma: np.ndarray) -> None:
    """``ndimage.gaussian_filter(field, sigma)`` written back into ``field``
    (float32, 3-D), without a second volume: the same 1-D passes along axes 0, 1,
    2 in turn (reflecting edges, truncated at 4 sigma), each pass over blocks cut
    along another axis, whose lines it does not mix.  Bit-identical to
    ``gaussian_filter``, which keeps the input and its output both."""
    for axis, axis_sigma in enumerate(sigma):
        if axis_sigma <= 1e-15:  # gaussian_filter skips such axes too
            continue
        across = (axis + 1) % 3
        rows = max(1, _BLUR_BLOCK_VOXELS * field.shape[across] // field.size)
        for start in range(0, field.shape[across], rows):
            index = [slice(None)] * 3
            index[across] = slice(start, start + rows)
            block = field[tuple(index)]
            block[...] = ndimage.gaussian_filter1d(block, float(axis_sigma), axis)


def _skin_mesh(volume: LabelVolume, settings: SurfaceSettings):
    import trimesh
    from skimage.measure import marching_cubes

    sigma = settings.smoothing_mm * 1e-3 / volume.spacing
    # Pad beyond the blur's reach so the level set closes where the scan is cut.
    pad = int(np.ceil(3 * sigma.max())) + 2
    # One float32 volume, padded, blurred in place (4 bytes per voxel, not 12).
    smooth = np.zeros(tuple(n + 2 * pad for n in volume.shape), dtype=np.float32)
    smooth[tuple(slice(pad, pad + n) for n in volume.shape)] = volume.body
    if settings.smoothing_mm > 0:
        _gaussian_in_place(smooth, sigma)
    if not smooth.max() > 0.5:  # marching cubes would raise a bare ValueError
        raise SurfaceError(
            f"the body mask (shape {tuple(volume.shape)}) is too thin to mesh a skin "
            f"from: smoothed by {settings.smoothing_mm} mm it nowhere reaches half "
            "occupancy"
        )
    verts, faces, _, _ = marching_cubes(
        smooth, level=0.5, step_size=settings.step_voxels, allow_degenerate=False
    )
    verts_B = volume.voxel_to_B(verts - pad)  # undo the padding
    mesh = trimesh.Trimesh(verts_B, faces, process=True)
    mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:  # marching cubes winding depends on the affine's handedness
        mesh.invert()
    trimesh.smoothing.filter_taubin(mesh, iterations=settings.taubin_iterations)
    if not mesh.is_watertight:
        mesh.fill_holes()
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
