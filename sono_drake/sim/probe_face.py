"""The curved transducer face as a closed triangle mesh: the probe's rigid
hydroelastic contact geometry.

The face of a convex array (``sono_drake.imaging.probe.ConvexProbe``) is the arc of
radius R about the virtual apex c = (0, 0, -R) of the probe frame P, spanning the
sector angle along x_P, about ``face_elevation_m`` wide along y_P.  The contact
solid is that arc with a rounded elevation profile: a tube of radius
r = face_elevation_m / 2 swept along the arc of radius R - r about c, closed by
hemispherical caps, so that

- its lowest point (deepest along +z_P) is P's origin, and a vertex sits there;
- its overall length along x_P is the face chord 2 R sin(h) (h the half sector
  angle): the sweep stops at the angle h' where the caps reach the chord's ends;
- every surface point has curvature radius R (along the array, at the centre
  line) and r (in elevation), so the contact patch on soft tissue grows like a
  real face's: centred, and shorter than the chord at scanning forces.

Resolution: ``resolution_hint`` (m) is the target edge length around the elevation
profile: rings have ``ceil(2 pi r / hint)`` vertices (a multiple of 4, at least 8).
The sweep along the array (radius R) gets the fewest segments (even, so a ring lies
at the centre) whose sagitta stays within the ring's, r (1 - cos(pi / n_ring)).
Vertices lie on the true surface and the flat facets inside it, by at most the two
sagittas together: the indentation bias (``indentation_bias``; 0.91 mm at the
default 5 mm hint, 0.41 mm at 4 mm, 0.15 mm at 2 mm; docs/station.md).
``MAX_TRIANGLES`` is the polygon budget (the default mesh has 112 triangles, 264 at
4 mm): contact cost grows with the face triangles inside the contact patch.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from sono_drake.atomic import atomic_write_text
from sono_drake.imaging.probe import ConvexProbe

# Polygon budget of the face mesh (triangles); a finer hint raises ValueError.
MAX_TRIANGLES = 4000
# Bump when the mesh layout changes, so cached files are rebuilt.
FACE_FORMAT_VERSION = 2


def face_sweep_half_angle(probe: ConvexProbe) -> float:
    """Half angle h' (rad) of the tube's sweep: the caps end at the face chord."""
    R, h = probe.radius_m, probe.half_angle_rad
    r = 0.5 * probe.face_elevation_m
    if not r < R:
        raise ValueError(
            f"face_elevation_m / 2 ({r} m) must be below the radius ({R} m)"
        )
    # (R - r) sin h' + r = R sin h: the cap's outermost point at x = chord / 2.
    return math.asin((R * math.sin(h) - r) / (R - r))


def sagitta(radius: float, angle: float) -> float:
    """Deviation (m) of a chord spanning ``angle`` (rad) from its arc."""
    return radius * (1.0 - math.cos(0.5 * angle))


def ring_counts(probe: ConvexProbe, resolution_hint: float) -> tuple[int, int, int]:
    """(vertices per ring, sweep segments, cap rings) for a resolution hint.

    The ring (elevation profile, radius r) gets edges of about the hint; the sweep
    (radius R along the array, 7-8x flatter) only as many segments as keep its
    sagitta within the ring's, so both directions share one indentation bias and
    the contact patch holds few triangles.
    """
    if not resolution_hint > 0:
        raise ValueError(f"resolution_hint must be > 0, got {resolution_hint}")
    R = probe.radius_m
    r = 0.5 * probe.face_elevation_m
    ring = max(8, 4 * math.ceil(2.0 * math.pi * r / resolution_hint / 4.0))
    bias = sagitta(r, 2.0 * math.pi / ring)
    step = 2.0 * math.acos(1.0 - bias / R)
    sweep = 2.0 * face_sweep_half_angle(probe)
    segments = max(2, 2 * math.ceil(sweep / step / 2.0))
    cap_rings = max(2, ring // 4)
    return ring, segments, cap_rings


def indentation_bias(probe: ConvexProbe, resolution_hint: float) -> float:
    """Bound (m) on how deep the faceted face lies inside the true one: the ring's
    sagitta plus the larger of the sweep's and the caps' meridian sagitta (a facet
    deviates in both directions at once)."""
    ring, segments, cap_rings = ring_counts(probe, resolution_hint)
    r = 0.5 * probe.face_elevation_m
    sweep = 2.0 * face_sweep_half_angle(probe) / segments
    meridian = max(
        sagitta(probe.radius_m, sweep), sagitta(r, 0.5 * math.pi / cap_rings)
    )
    return sagitta(r, 2.0 * math.pi / ring) + meridian


def face_mesh(
    probe: ConvexProbe, resolution_hint: float
) -> tuple[np.ndarray, np.ndarray]:
    """The face solid's surface (module docstring).

    Returns:
        vertices (V, 3) in P (m) and triangles (T, 3) vertex indices, outward
        (counter-clockwise seen from outside), forming a closed 2-manifold.
    Raises:
        ValueError: a hint so fine that the mesh exceeds MAX_TRIANGLES.
    """
    ring, segments, cap_rings = ring_counts(probe, resolution_hint)
    # Rings: cap_rings - 1 per cap and segments + 1 along the sweep; two
    # triangles per ring edge between neighbours, and a fan at each pole.
    triangles = 2 * ring * (segments + 2 * cap_rings - 2) + 2 * ring
    if triangles > MAX_TRIANGLES:
        raise ValueError(
            f"resolution_hint {resolution_hint} m gives {triangles} face triangles, "
            f"over the budget of {MAX_TRIANGLES}"
        )
    R = probe.radius_m
    r = 0.5 * probe.face_elevation_m
    h_sweep = face_sweep_half_angle(probe)
    apex = np.array([0.0, 0.0, -R])
    y_axis = np.array([0.0, 1.0, 0.0])
    # beta = 0 points along the radial direction (the face's lowest line).
    beta = 2.0 * np.pi * np.arange(ring) / ring

    def radial(phi):
        return np.array([math.sin(phi), 0.0, math.cos(phi)])

    def tangent(phi):  # d radial / d phi: toward +x at phi = 0
        return np.array([math.cos(phi), 0.0, -math.sin(phi)])

    def ring_points(centre, u, scale):
        # Circle of radius r * scale about centre in the plane spanned by u and y.
        return centre + r * scale * (
            np.cos(beta)[:, None] * u[None, :] + np.sin(beta)[:, None] * y_axis
        )

    rings = []
    # -x cap (from its pole toward the sweep), sweep, +x cap (toward its pole).
    phis = np.linspace(-h_sweep, h_sweep, segments + 1)
    gammas = np.linspace(0.0, 0.5 * np.pi, cap_rings + 1)[1:-1]  # exclude ends
    c_minus = apex + (R - r) * radial(phis[0])
    for gamma in gammas[::-1]:
        offset = -r * math.sin(gamma) * tangent(phis[0])
        rings.append(ring_points(c_minus + offset, radial(phis[0]), math.cos(gamma)))
    for phi in phis:
        rings.append(ring_points(apex + (R - r) * radial(phi), radial(phi), 1.0))
    c_plus = apex + (R - r) * radial(phis[-1])
    for gamma in gammas:
        offset = r * math.sin(gamma) * tangent(phis[-1])
        rings.append(ring_points(c_plus + offset, radial(phis[-1]), math.cos(gamma)))
    pole_minus = c_minus - r * tangent(phis[0])
    pole_plus = c_plus + r * tangent(phis[-1])
    vertices = np.vstack([*rings, pole_minus, pole_plus])
    n_rings = len(rings)
    i_minus, i_plus = n_rings * ring, n_rings * ring + 1

    faces = []
    k = np.arange(ring)
    k1 = (k + 1) % ring
    for i in range(n_rings - 1):
        a, b = i * ring + k, i * ring + k1
        c, d = (i + 1) * ring + k, (i + 1) * ring + k1
        faces.append(np.stack([a, c, d], axis=1))
        faces.append(np.stack([a, d, b], axis=1))
    first, last = k, (n_rings - 1) * ring + k
    faces.append(np.stack([np.full(ring, i_minus), first, k1], axis=1))
    faces.append(
        np.stack([np.full(ring, i_plus), (n_rings - 1) * ring + k1, last], axis=1)
    )
    triangles_array = np.vstack(faces).astype(np.int64)
    triangles_array = _orient_outward(vertices, triangles_array)
    # The lowest vertex exactly at P's origin (it is, up to rounding).
    vertices[np.argmax(vertices[:, 2])] = 0.0
    return vertices, triangles_array


def _orient_outward(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Flip all triangles if the enclosed signed volume is negative."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    return triangles if volume > 0 else triangles[:, ::-1].copy()


def face_obj_text(vertices: np.ndarray, triangles: np.ndarray) -> str:
    lines = ["# sono_drake curved probe face (sim/probe_face.py), metres, frame P"]
    lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in triangles]
    return "\n".join(lines) + "\n"


def face_obj_file(
    probe: ConvexProbe, resolution_hint: float, cache_dir: str | Path
) -> Path:
    """The face mesh as ``<cache_dir>/probe_faces/<key>.obj`` (built once)."""
    key_text = (
        f"{FACE_FORMAT_VERSION}:{probe.radius_m!r}:{probe.sector_angle_deg!r}:"
        f"{probe.face_elevation_m!r}:{resolution_hint!r}"
    )
    key = hashlib.sha256(key_text.encode()).hexdigest()[:16]
    path = Path(cache_dir) / "probe_faces" / f"face_{key}.obj"
    if not path.is_file():
        try:
            atomic_write_text(path, face_obj_text(*face_mesh(probe, resolution_hint)))
        except OSError as error:  # Drake reads the face from its file
            from sono_drake.errors import cache_write_error

            raise cache_write_error("probe face mesh", path.parent, error) from None
    return path
