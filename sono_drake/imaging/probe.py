"""ConvexProbe: curved-array geometry, the image sector and its sampling grid.

Probe frame P (docs/architecture.md, "Frames and units"): origin at the centre of
the transducer face (the skin contact point), +z along the central beam into the
body, +x lateral along the array (image left -> right), +y = z x x (elevation,
normal to the image plane).  The image plane is the x-z plane of P.

Geometry of a convex (curved) array of radius of curvature r, sector angle 2h and
imaging depth D: the face is the arc of radius r about the virtual apex
c = (0, 0, -r) spanning angles [-h, h] from +z; a scan line at angle phi starts on the
face and runs D into the tissue, so the image sector is the annular sector

    {c + rho (sin phi, 0, cos phi) : r <= rho <= r + D, |phi| <= h}.

Its axis-aligned bounding box in P is x in [-(r + D) sin h, (r + D) sin h],
z in [r cos h - r, D]: the top edge is the level of the face's two ends (slightly
behind the face centre, z < 0), the bottom edge is the deepest point of the central
line.  Image coordinates (u, v) in [0, 1] span this box: u = 0 at the -x edge,
v = 0 at the top edge (the face), v = 1 at the maximum depth.

The sampling grid (default 256 x 256, rows = v / depth, cols = u / lateral) puts pixel
centres at u = (col + 0.5) / cols, v = (row + 0.5) / rows; the box is not square, so
pixels are not either (``pixel_size_mm`` gives both edges).  A pixel belongs to the
sector when its centre does.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class ConvexProbe:
    """A curved-array probe and its image sector grid (see module docstring)."""

    # Radius of curvature of the face (metres).  46 mm: a stand-in for the paper's
    # curved array, whose own figures are not public (docs/architecture.md, "Probe").
    radius_m: float = 0.046
    # Full opening angle of the image sector (degrees).
    sector_angle_deg: float = 70.0
    # Imaging depth along each scan line, from the face (metres); the paper's 16 cm.
    depth_m: float = 0.160
    # Sampling grid (rows, cols) over the sector's bounding box: rows run with depth
    # (v), cols laterally (u).
    grid_size: tuple[int, int] = (256, 256)
    # Elevation extent of the face (metres, along y_P): the short side of the contact
    # footprint.  The long side is the face arc (``face_lateral_m``).
    face_elevation_m: float = 0.012

    def __post_init__(self) -> None:
        for name in ("radius_m", "depth_m", "face_elevation_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"ConvexProbe.{name} must be > 0, got {value}")
        if not (0.0 < self.sector_angle_deg < 180.0):
            raise ValueError(
                f"ConvexProbe.sector_angle_deg must lie in (0, 180), "
                f"got {self.sector_angle_deg}"
            )
        grid = tuple(int(g) for g in self.grid_size)
        if len(grid) != 2 or min(grid) < 2:
            raise ValueError(
                f"ConvexProbe.grid_size must be (rows, cols) >= 2, got {self.grid_size}"
            )
        object.__setattr__(self, "grid_size", grid)

    # ---- scalar geometry --------------------------------------------------------
    @property
    def half_angle_rad(self) -> float:
        return float(np.deg2rad(self.sector_angle_deg) / 2.0)

    @property
    def rows(self) -> int:
        return self.grid_size[0]

    @property
    def cols(self) -> int:
        return self.grid_size[1]

    @property
    def face_lateral_m(self) -> float:
        """Chord of the face arc (metres, along x_P): the long side of the footprint."""
        return float(2.0 * self.radius_m * np.sin(self.half_angle_rad))

    @property
    def face_sag_m(self) -> float:
        """How far the face's ends lie behind its centre (metres, along -z_P)."""
        return float(self.radius_m * (1.0 - np.cos(self.half_angle_rad)))

    @property
    def bounds_P(self) -> tuple[float, float, float, float]:
        """Sector bounding box (x_min, x_max, z_min, z_max) in P, metres."""
        x_max = (self.radius_m + self.depth_m) * np.sin(self.half_angle_rad)
        return (-float(x_max), float(x_max), -self.face_sag_m, float(self.depth_m))

    @property
    def image_size_m(self) -> tuple[float, float]:
        """(height along z_P, width along x_P) of the bounding box, metres."""
        x_min, x_max, z_min, z_max = self.bounds_P
        return (z_max - z_min, x_max - x_min)

    @property
    def pixel_size_m(self) -> tuple[float, float]:
        """(row pitch along z_P, col pitch along x_P), metres."""
        height, width = self.image_size_m
        return (height / self.rows, width / self.cols)

    @property
    def pixel_size_mm(self) -> tuple[float, float]:
        """(row pitch along z_P, col pitch along x_P), millimetres."""
        dz, dx = self.pixel_size_m
        return (dz * 1e3, dx * 1e3)

    @property
    def image_diagonal_mm(self) -> float:
        height, width = self.image_size_m
        return float(np.hypot(height, width) * 1e3)

    # ---- coordinates ------------------------------------------------------------
    def uv_to_P(self, uv: np.ndarray) -> np.ndarray:
        """Image coordinates (..., 2) as (u, v) -> points (..., 3) in P, metres."""
        uv = np.asarray(uv, dtype=np.float64)
        x_min, x_max, z_min, z_max = self.bounds_P
        x = x_min + uv[..., 0] * (x_max - x_min)
        z = z_min + uv[..., 1] * (z_max - z_min)
        return np.stack([x, np.zeros_like(x), z], axis=-1)

    def P_to_uv(self, p_P: np.ndarray) -> np.ndarray:
        """Points (..., 3) in P (metres) -> (u, v) (..., 2), ignoring y_P."""
        p_P = np.asarray(p_P, dtype=np.float64)
        x_min, x_max, z_min, z_max = self.bounds_P
        u = (p_P[..., 0] - x_min) / (x_max - x_min)
        v = (p_P[..., 2] - z_min) / (z_max - z_min)
        return np.stack([u, v], axis=-1)

    @cached_property
    def pixel_uv(self) -> np.ndarray:
        """(rows, cols, 2) image coordinates (u, v) of the pixel centres."""
        u = (np.arange(self.cols) + 0.5) / self.cols
        v = (np.arange(self.rows) + 0.5) / self.rows
        uu, vv = np.meshgrid(u, v)
        uv = np.stack([uu, vv], axis=-1)
        uv.setflags(write=False)
        return uv

    @cached_property
    def grid_points_P(self) -> np.ndarray:
        """(rows, cols, 3) pixel-centre points in P, metres (y_P = 0)."""
        points = self.uv_to_P(self.pixel_uv)
        points.setflags(write=False)
        return points

    def polar_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel (rows, cols): scan-line angle phi (rad, + toward +x_P) and range
        from the face along that line (metres; in [0, depth_m] inside the sector)."""
        points = self.grid_points_P
        x = points[..., 0]
        z_apex = points[..., 2] + self.radius_m
        return np.arctan2(x, z_apex), np.hypot(x, z_apex) - self.radius_m

    @cached_property
    def sector_mask(self) -> np.ndarray:
        """(rows, cols) bool: pixel centre inside the image sector."""
        phi, range_m = self.polar_coordinates()
        mask = (np.abs(phi) <= self.half_angle_rad) & (range_m >= 0.0)
        mask &= range_m <= self.depth_m
        mask.setflags(write=False)
        return mask

    @property
    def sector_pixel_count(self) -> int:
        return int(self.sector_mask.sum())

    @cached_property
    def row_spans(self) -> np.ndarray:
        """(rows, 2, 2) int32: per row up to two [start, stop) column intervals of the
        sector (rows that cross the face arc have two; unused spans are [0, 0))."""
        spans = np.zeros((self.rows, 2, 2), dtype=np.int32)
        for row in range(self.rows):
            mask = self.sector_mask[row].astype(np.int8)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], mask, [0]])))
            starts, stops = edges[0::2], edges[1::2]
            if len(starts) > 2:  # cannot happen for an annular sector; guard anyway
                raise AssertionError("sector row with more than two intervals")
            for k, (start, stop) in enumerate(zip(starts, stops, strict=True)):
                spans[row, k] = (start, stop)
        spans.setflags(write=False)
        return spans

    def face_points_P(self, count: int = 9) -> np.ndarray:
        """(count, 3) points along the face arc (y_P = 0), metres; for contact."""
        phi = np.linspace(-self.half_angle_rad, self.half_angle_rad, count)
        return np.stack(
            [
                self.radius_m * np.sin(phi),
                np.zeros(count),
                self.radius_m * (np.cos(phi) - 1.0),
            ],
            axis=-1,
        )

    # ---- config -----------------------------------------------------------------
    def with_grid(self, rows: int, cols: int) -> ConvexProbe:
        return replace(self, grid_size=(rows, cols))

    def to_dict(self) -> dict:
        data = asdict(self)
        data["grid_size"] = list(self.grid_size)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> ConvexProbe:
        data = dict(data)
        if "grid_size" in data:
            data["grid_size"] = tuple(data["grid_size"])
        return cls(**data)
