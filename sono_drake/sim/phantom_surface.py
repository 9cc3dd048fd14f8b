"""Skin queries on the phantom's own surface mesh (what Drake's contact sees).

PhantomSurface holds the boundary triangles of the phantom tet mesh in B and answers
ray casts: the first surface point hit, with a smooth normal (area-weighted vertex
normals interpolated barycentrically, optionally averaged over a disc the size of the
probe's footprint).  ``anterior_point_B(x, z)`` casts straight down the body's
antero-posterior axis (-y_B) onto the anterior skin (the top of the supine phantom);
``surface_point_W`` does the same from above in the world frame, given X_WB.

All numpy; no Drake.
"""

from __future__ import annotations

import numpy as np

from sono_drake.errors import SetupError
from sono_drake.sim.phantom_mesh import TetMesh


class PhantomSurface:
    """Ray casts and normals on a closed triangle mesh (outward faces), in B."""

    def __init__(self, vertices_B: np.ndarray, triangles: np.ndarray):
        vertices_B = np.asarray(vertices_B, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64)
        if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
            raise ValueError("PhantomSurface needs (F, 3) triangles, F > 0")
        self.vertices_B = vertices_B
        self.triangles = triangles
        a, b, c = (vertices_B[triangles[:, i]] for i in range(3))
        self._a = a
        self._e1 = b - a
        self._e2 = c - a
        area_normals = 0.5 * np.cross(self._e1, self._e2)  # (F, 3), |.| = area
        vertex_normals = np.zeros_like(vertices_B)
        for i in range(3):
            np.add.at(vertex_normals, triangles[:, i], area_normals)
        norms = np.linalg.norm(vertex_normals, axis=1, keepdims=True)
        self.vertex_normals = vertex_normals / np.maximum(norms, 1e-15)
        self.lower_B = vertices_B.min(axis=0)
        self.upper_B = vertices_B.max(axis=0)
        self._tri_lo = np.minimum(np.minimum(a, b), c)
        self._tri_hi = np.maximum(np.maximum(a, b), c)

    @classmethod
    def from_mesh(cls, mesh: TetMesh) -> PhantomSurface:
        return cls(mesh.vertices, mesh.surface_triangles)

    # ---- ray casting --------------------------------------------------------------
    def raycast_B(
        self, origins_B: np.ndarray, directions_B: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First intersection of each ray with the surface.

        Args:
            origins_B: (N, 3) ray origins in B (metres).
            directions_B: (N, 3) or (3,) ray directions (normalised here).
        Returns:
            points_B (N, 3), outward unit normals_B (N, 3) and hit (N,) bool; rows
            that miss are NaN.
        """
        origins = np.atleast_2d(np.asarray(origins_B, dtype=np.float64))
        directions = np.broadcast_to(
            np.asarray(directions_B, dtype=np.float64), origins.shape
        )
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        points = np.full(origins.shape, np.nan)
        normals = np.full(origins.shape, np.nan)
        hit = np.zeros(len(origins), dtype=bool)
        for r, (o, d) in enumerate(zip(origins, directions, strict=True)):
            found = self._first_hit(o, d)
            if found is None:
                continue
            t, tri, u, v = found
            points[r] = o + t * d
            n = self.vertex_normals[self.triangles[tri]]
            n = (1 - u - v) * n[0] + u * n[1] + v * n[2]
            normals[r] = n / np.linalg.norm(n)
            hit[r] = True
        return points, normals, hit

    def _first_hit(self, o: np.ndarray, d: np.ndarray):
        # Candidate triangles: those whose bounding box meets the ray's line
        # (a cheap slab test in the two coordinates the ray varies least in).
        axis = int(np.argmax(np.abs(d)))
        others = [i for i in range(3) if i != axis]
        # Project the ray onto the other two axes at the triangle's extent along
        # the main axis: bound the ray's coordinates over that extent.
        t_lo = (self._tri_lo[:, axis] - o[axis]) / d[axis]
        t_hi = (self._tri_hi[:, axis] - o[axis]) / d[axis]
        t0 = np.minimum(t_lo, t_hi)
        t1 = np.maximum(t_lo, t_hi)
        keep = t1 >= 0
        for i in others:
            c0 = o[i] + t0 * d[i]
            c1 = o[i] + t1 * d[i]
            keep &= np.maximum(c0, c1) >= self._tri_lo[:, i] - 1e-12
            keep &= np.minimum(c0, c1) <= self._tri_hi[:, i] + 1e-12
        index = np.flatnonzero(keep)
        if len(index) == 0:
            return None
        # Moller-Trumbore on the candidates.
        e1, e2, a = self._e1[index], self._e2[index], self._a[index]
        pvec = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o - a
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ d) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        eps = 1e-9
        ok &= (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t > 0)
        if not ok.any():
            return None
        best = np.flatnonzero(ok)[np.argmin(t[ok])]
        return float(t[best]), int(index[best]), float(u[best]), float(v[best])

    # ---- the anterior skin -----------------------------------------------------------
    def anterior_point_B(
        self, x_B: float, z_B: float, smoothing_radius: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Anterior skin point above (x_B, z_B) and its outward normal, in B.

        Casts a ray along -y_B from above the body.  With ``smoothing_radius`` > 0 the
        normal is the mean of the normals at the centre and at 8 points on a circle
        of that radius (x-z plane), a footprint-scale normal for probe orientations.

        Raises:
            ValueError: the ray misses the body (the point lies outside it).
        """
        start_y = self.upper_B[1] + 0.05
        offsets = [(0.0, 0.0)]
        if smoothing_radius > 0:
            angles = np.arange(8) * (np.pi / 4)
            offsets += [
                (smoothing_radius * np.cos(a), smoothing_radius * np.sin(a))
                for a in angles
            ]
        origins = np.array([[x_B + dx, start_y, z_B + dz] for dx, dz in offsets])
        points, normals, hit = self.raycast_B(origins, np.array([0.0, -1.0, 0.0]))
        if not hit[0]:
            raise SetupError(
                f"no anterior skin above (x_B, z_B) = ({x_B:.3f}, {z_B:.3f}) m: the "
                f"body spans x_B {self.lower_B[0]:.3f}..{self.upper_B[0]:.3f}, z_B "
                f"{self.lower_B[2]:.3f}..{self.upper_B[2]:.3f}"
            )
        normal = normals[hit].mean(axis=0)
        return points[0], normal / np.linalg.norm(normal)

    def surface_point_W(
        self, X_WB: np.ndarray, x_W: float, y_W: float, smoothing_radius: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """The top surface point below (x_W, y_W) and its outward normal, in W.

        Args:
            X_WB: 4x4 pose of the body frame in the world.
            x_W, y_W: world position to cast down from (along -z_W).
            smoothing_radius: as in ``anterior_point_B`` (in the W x-y plane).
        """
        X_WB = np.asarray(X_WB, dtype=np.float64)
        R_WB, p_WB = X_WB[:3, :3], X_WB[:3, 3]
        top = (R_WB @ np.array([self.lower_B, self.upper_B]).T).T + p_WB
        start_z = float(top[:, 2].max()) + 0.05
        offsets = [(0.0, 0.0)]
        if smoothing_radius > 0:
            angles = np.arange(8) * (np.pi / 4)
            offsets += [
                (smoothing_radius * np.cos(a), smoothing_radius * np.sin(a))
                for a in angles
            ]
        origins_W = np.array([[x_W + dx, y_W + dy, start_z] for dx, dy in offsets])
        origins_B = (origins_W - p_WB) @ R_WB
        direction_B = R_WB.T @ np.array([0.0, 0.0, -1.0])
        points, normals, hit = self.raycast_B(origins_B, direction_B)
        if not hit[0]:
            raise SetupError(
                f"no phantom surface below (x_W, y_W) = ({x_W:.3f}, {y_W:.3f}) m"
            )
        normal = normals[hit].mean(axis=0)
        normal /= np.linalg.norm(normal)
        return R_WB @ points[0] + p_WB, R_WB @ normal


def probe_rotation(normal_out: np.ndarray, array_direction: np.ndarray) -> np.ndarray:
    """R (3x3) of a probe frame on the skin: z = -normal_out (into the body), x along
    ``array_direction`` projected onto the tangent plane, y = z x x.

    Raises:
        ValueError: array_direction is (nearly) parallel to the normal.
    """
    z = -np.asarray(normal_out, dtype=np.float64)
    z /= np.linalg.norm(z)
    a = np.asarray(array_direction, dtype=np.float64)
    x = a - (a @ z) * z
    length = np.linalg.norm(x)
    if length < 1e-6 * max(np.linalg.norm(a), 1e-300):
        raise SetupError(
            f"array direction {a.tolist()} is parallel to the skin normal; choose a "
            "direction along the skin"
        )
    x /= length
    y = np.cross(z, x)
    return np.column_stack([x, y, z])
