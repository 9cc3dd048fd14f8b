"""Synthetic abdominal cohort: the embedded default, written as real label maps.

Each patient is a CADS-style multi-label NIfTI map (CADS global ids, RAS+, 1.5 mm by
default), so everything downstream reads it exactly like a user's CADS file:

- torso: a superelliptic cross-section, posterior side flatter, slightly varying
  with height, with a subcutaneous fat layer (CADS 158) and an abdominal-wall muscle
  layer (159) reaching the skin; paraspinal muscles (159);
- spine: vertebral bodies L5..T10 (CADS 18..25) with 1 cm discs, plus the posterior
  arch and spinous process of each vertebra;
- aorta (7, left of midline, anterior to the vertebral bodies), IVC (8, right of the
  aorta, turning anteriorly into the liver), portal + splenic vein (9);
- liver (5): right lobe filling the right upper quadrant, left lobe across the
  midline anterior to the stomach; gallbladder (4) in the fossa under the right
  lobe near the mid-clavicular line, fundus antero-inferior;
- pancreas (10): head right of midline inside the duodenal C-loop (duodenum 56),
  body anterior to the aorta at L1-L2, tail toward the splenic hilum (left, higher);
- kidneys (2 right, 3 left) beside the spine at T12-L3, right one lower, hilum medial;
- stomach (6) in the left upper quadrant; spleen (1) left posterior-superior.

Every organ is an implicit shape (ellipsoids, tubes along curves) warped by a smooth
random displacement field (a few low-frequency sinusoids, 2-5 mm), so no two
patients look alike.  Sizes and positions are drawn within typical adult ranges
(listed in docs/architecture.md, "Synthetic cohort").  Organs are painted in a
priority order (vessels, spine, kidneys, pancreas, gallbladder, ...) into free voxels
only, so no voxel has two organs; the fraction of each organ's shape that survived
painting is kept in the ground truth (``kept``) and tested, so an organ is never
silently carved away.

Coordinates: B (RAS+, metres), z = 0 at the L1/L2 disc, x = 0 on the midline, y = 0
on the torso's widest coronal line.  Randomness: ``numpy.random.default_rng((seed,
index))`` per patient, so a patient does not depend on how many others are made or
in which process.

Resuming: each patient folder gets ``record.json`` last, keyed by the seed, the
index, the spacing and the generator's own source; a later ``write_cohort`` into
the same folder reuses a patient whose key matches and whose files are there, and
writes the rest (an interrupted cohort goes on where it stopped, with the same
bytes a fresh one would have).
"""

from __future__ import annotations

import functools
import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sono_drake.anatomy.label_maps import load_label_map
from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.atomic import atomic_write_text
from sono_drake.parallel import map_with_progress

# CADS global ids used by the generator (docs/architecture.md, "Label maps").
CADS_IDS = {
    "spleen": 1,
    "kidney_right": 2,
    "kidney_left": 3,
    "gallbladder": 4,
    "liver": 5,
    "stomach": 6,
    "aorta": 7,
    "inferior_vena_cava": 8,
    "portal_vein_and_splenic_vein": 9,
    "pancreas": 10,
    "duodenum": 56,
    "subcutaneous_tissue": 158,
    "muscle": 159,
}
# Voxel sizes the generator supports (mm): finer is slow, coarser loses the
# gallbladder wall and the discs.
MIN_SPACING_MM = 0.75
MAX_SPACING_MM = 5.0

# Vertebrae L5..T10 (CADS 18..25), bottom to top.
VERTEBRA_IDS = {
    "L5": 18,
    "L4": 19,
    "L3": 20,
    "L2": 21,
    "L1": 22,
    "T12": 23,
    "T11": 24,
    "T10": 25,
}

# Adult volume ranges (ml) per schema node, derived from the typical adult dimensions
# of docs/architecture.md ("Synthetic cohort") with the ellipsoid volume
# pi/6 * L * W * D (and cylinder pi r^2 L for vessels over the imaged length); the
# cohort test asserts every patient lies inside them.
ADULT_VOLUME_RANGES_ML = {
    "liver": (900.0, 2400.0),  # 15-20 x 13-17 x 10-13 cm
    "gallbladder": (15.0, 90.0),  # 7-10 cm long, 2.5-4 cm wide
    "pancreas": (35.0, 140.0),  # 12-15 cm long, 1.5-3.5 cm thick
    "kidney": (150.0, 380.0),  # both: 10-12 x 5-7 x 3-4 cm each
    "vessel": (120.0, 450.0),  # aorta + IVC 2-2.5 cm over ~30 cm, portal/splenic
    "spine": (150.0, 700.0),  # 7-8 vertebrae, bodies 4-5 x 3-3.5 x 3 cm + arches
    "stomach": (100.0, 1100.0),  # empty to moderately filled
}


@dataclass
class SyntheticPatient:
    """One generated patient: CADS ids on a RAS grid, its LabelVolume, ground truth."""

    patient_id: str
    # (I, J, K) uint8 CADS global ids.
    ids: np.ndarray
    # voxel -> RAS millimetres.
    affine_mm: np.ndarray
    volume: LabelVolume
    # centres_B (node -> metres), kept (organ -> fraction), params (metres) ...
    ground_truth: dict = field(default_factory=dict)


# ---- geometry helpers ------------------------------------------------------------
def _rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A random rotation with angle <= max_deg about a random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(-max_deg, max_deg))
    return _axis_angle(axis, angle)


def _axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array(
        [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]
    )
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class _Grid:
    """The patient's voxel grid and sub-box evaluation of implicit shapes."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, spacing: float):
        self.spacing = spacing
        self.origin = lower
        self.shape = tuple(int(n) for n in np.ceil((upper - lower) / spacing) + 1)
        self.ids = np.zeros(self.shape, dtype=np.uint8)
        # Inside the abdominal wall: the only place organs are painted.
        self.cavity = np.zeros(self.shape, dtype=bool)

    def box(self, lower, upper):
        """(slices, X, Y, Z) of the grid points inside [lower, upper] (metres)."""
        lo = np.clip(
            np.floor((np.asarray(lower) - self.origin) / self.spacing), 0, None
        )
        hi = np.minimum(
            np.ceil((np.asarray(upper) - self.origin) / self.spacing) + 1, self.shape
        )
        lo, hi = lo.astype(int), hi.astype(int)
        axes = [
            (self.origin[a] + self.spacing * np.arange(lo[a], hi[a])).astype(np.float32)
            for a in range(3)
        ]
        slices = tuple(slice(lo[a], hi[a]) for a in range(3))
        X = axes[0][:, None, None]
        Y = axes[1][None, :, None]
        Z = axes[2][None, None, :]
        return slices, X, Y, Z

    def paint(self, slices, inside: np.ndarray, label: int) -> tuple[int, int]:
        """Write label into free cavity voxels where inside.

        Returns (wanted, painted): wanted counts the shape's voxels inside the cavity
        (organs conform to the abdominal wall), painted those still free, so
        painted / wanted measures how much other organs carved away.
        """
        region = self.ids[slices]
        wanted = inside & self.cavity[slices]
        take = wanted & (region == 0)
        region[take] = label
        return int(wanted.sum()), int(take.sum())


def _warp(rng, X, Y, Z, amplitude=(0.002, 0.005), wavelength=(0.06, 0.12), waves=3):
    """Smoothly displaced coordinates (X', Y', Z') = p + sum of sinusoids."""
    dx = np.zeros(np.broadcast_shapes(X.shape, Y.shape, Z.shape), np.float32)
    dy = np.zeros_like(dx)
    dz = np.zeros_like(dx)
    for _ in range(waves):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        k = 2 * np.pi / rng.uniform(*wavelength) * direction
        phase = rng.uniform(0, 2 * np.pi)
        displacement = rng.normal(size=3)
        displacement *= rng.uniform(*amplitude) / np.linalg.norm(displacement)
        wave = np.sin(k[0] * X + k[1] * Y + k[2] * Z + phase).astype(np.float32)
        dx += displacement[0] * wave
        dy += displacement[1] * wave
        dz += displacement[2] * wave
    return X + dx, Y + dy, Z + dz


def _ellipsoid(X, Y, Z, centre, semi, R=None):
    """Implicit ellipsoid: |R^T (p - c) / semi| - 1 (<= 0 inside)."""
    R = np.eye(3) if R is None else R
    px, py, pz = X - centre[0], Y - centre[1], Z - centre[2]
    local = [(R[0, a] * px + R[1, a] * py + R[2, a] * pz) / semi[a] for a in range(3)]
    return np.sqrt(local[0] ** 2 + local[1] ** 2 + local[2] ** 2) - 1.0


def _tube(X, Y, Z, points, radii):
    """Implicit tube along a polyline with linearly varying radius (metres)."""
    points = np.asarray(points, float)
    radii = np.asarray(radii, float)
    best = None
    for a, b, ra, rb in zip(
        points[:-1], points[1:], radii[:-1], radii[1:], strict=True
    ):
        ab = b - a
        length2 = float(ab @ ab)
        t = ((X - a[0]) * ab[0] + (Y - a[1]) * ab[1] + (Z - a[2]) * ab[2]) / length2
        t = np.clip(t, 0.0, 1.0)
        d = np.sqrt(
            (X - a[0] - t * ab[0]) ** 2
            + (Y - a[1] - t * ab[1]) ** 2
            + (Z - a[2] - t * ab[2]) ** 2
        )
        value = d - (ra + t * (rb - ra))
        best = value if best is None else np.minimum(best, value)
    return best


def _tube_box(points, radii, pad=0.01):
    points = np.asarray(points, float)
    r = float(np.max(radii)) + pad
    return points.min(axis=0) - r, points.max(axis=0) + r


def _ellipsoid_box(centre, semi, pad=0.01):
    r = float(np.max(semi)) + pad
    return np.asarray(centre) - r, np.asarray(centre) + r


# ---- the anatomy -----------------------------------------------------------------
def _sample_parameters(rng: np.random.Generator) -> dict:
    """All per-patient shape parameters (metres), within typical adult ranges."""
    u = rng.uniform
    p: dict = {}
    # Torso: LR 30-37 cm, AP 20-27 cm, fat 1.2-3.5 cm, wall muscle ~1 cm.
    p["half_width"] = u(0.150, 0.185)
    ap = u(0.20, 0.27)
    anterior_share = u(0.50, 0.55)
    p["half_ap_anterior"] = ap * anterior_share
    p["half_ap_posterior"] = ap * (1 - anterior_share)
    p["fat"] = u(0.012, 0.032)
    p["muscle"] = u(0.008, 0.012)
    # Vertebral body anterior surface 8-12 cm behind the anterior skin.
    p["vertebra_anterior_depth"] = float(
        np.clip(0.45 * ap + u(-0.005, 0.005), 0.08, 0.12)
    )
    p["vertebra_width"] = u(0.040, 0.050)
    p["vertebra_depth"] = u(0.030, 0.035)
    p["aorta_radius"] = u(0.010, 0.0125)
    p["ivc_radius"] = u(0.010, 0.0125)
    p["portal_radius"] = u(0.005, 0.0065)
    p["liver_semi"] = [u(0.072, 0.082), u(0.052, 0.062), u(0.068, 0.080)]
    p["liver_left_semi"] = [u(0.045, 0.060), u(0.020, 0.028), u(0.035, 0.045)]
    p["gallbladder_length"] = u(0.07, 0.095)
    p["gallbladder_width"] = u(0.025, 0.036)
    p["pancreas_head_radius"] = u(0.0125, 0.016)
    p["pancreas_body_radius"] = u(0.0080, 0.0115)
    p["pancreas_span"] = u(0.9, 1.08)
    p["kidney_semi"] = [u(0.026, 0.033), u(0.016, 0.019), u(0.050, 0.058)]
    p["kidney_offset"] = u(0.060, 0.072)
    p["right_kidney_drop"] = u(0.010, 0.020)
    p["stomach_scale"] = u(0.85, 1.1)
    return p


def _render(rng: np.random.Generator, p: dict, spacing: float):
    aw, ab_a, ab_p = p["half_width"], p["half_ap_anterior"], p["half_ap_posterior"]
    wall = p["fat"] + p["muscle"]
    cavity_anterior = ab_a - wall
    vertebra_front = ab_a - p["vertebra_anterior_depth"]
    vertebra_centre_y = vertebra_front - p["vertebra_depth"] / 2

    # Liver placement first: it sets the top of the volume (dome + margin).
    cavity_right = aw - wall
    ls = np.array(p["liver_semi"])
    ls[0] = min(ls[0], 0.5 * cavity_right + 0.008)
    liver_c = np.array(
        [
            cavity_right - ls[0] - 0.012,
            cavity_anterior - ls[1] - 0.008,
            rng.uniform(0.05, 0.065),
        ]
    )
    liver_R = _axis_angle([0, 1, 0], np.deg2rad(rng.uniform(8, 16))) @ _rotation(rng, 4)
    dome = liver_c[2] + ls[2]
    lower = np.array([-aw - 0.012, -ab_p - 0.012, -0.16])
    upper = np.array([aw + 0.012, ab_a + 0.012, dome + 0.02])
    grid = _Grid(lower, upper, spacing)
    kept: dict[str, float] = {}

    def paint(name, slices, inside, label):
        wanted, got = grid.paint(slices, inside, label)
        kept[name] = got / max(wanted, 1)

    # -- torso wall: fat shell, muscle shell (painted first: organs stay inside) --
    slices, X, Y, Z = grid.box(lower, upper)
    theta_scale = 1.0 + 0.025 * np.cos(2 * np.pi * (Z - rng.uniform(0, 0.3)) / 0.35)
    WX, WY, _ = _warp(rng, X, Y, Z, amplitude=(0.002, 0.004), wavelength=(0.15, 0.3))

    def torso_level(inset):
        a = (aw - inset) * theta_scale
        b = np.where(WY >= 0, ab_a - inset, ab_p - inset)
        exponent = np.where(WY >= 0, 2.2, 3.0)  # flatter back
        return (np.abs(WX / a) ** exponent + np.abs(WY / b) ** exponent) - 1.0

    outer = torso_level(0.0) <= 0
    fat_inner = torso_level(p["fat"]) <= 0
    cavity = torso_level(wall) <= 0
    grid.ids[slices][outer & ~fat_inner] = CADS_IDS["subcutaneous_tissue"]
    grid.ids[slices][fat_inner & ~cavity] = CADS_IDS["muscle"]
    grid.cavity[slices] = cavity
    del outer, fat_inner

    # -- vessels ------------------------------------------------------------------
    ra = p["aorta_radius"]
    aorta_x = -rng.uniform(0.010, 0.020)
    aorta_y = vertebra_front + ra + 0.002
    zs = np.linspace(lower[2], upper[2] - 0.015, 8)
    aorta = np.stack(
        [
            aorta_x + 0.003 * np.sin(zs * 20 + rng.uniform(0, 6)),
            np.full(8, aorta_y),
            zs,
        ],
        1,
    )
    sl, X, Y, Z = grid.box(*_tube_box(aorta, [ra]))
    paint("aorta", sl, _tube(X, Y, Z, aorta, np.full(8, ra)) <= 0, CADS_IDS["aorta"])

    ri = p["ivc_radius"]
    ivc_x = aorta_x + ra + ri + rng.uniform(0.006, 0.012)
    ivc_y = vertebra_front + ri + 0.004
    ivc = np.array(
        [
            [ivc_x, ivc_y, lower[2]],
            [ivc_x, ivc_y, 0.02],
            [ivc_x + 0.004, ivc_y + 0.012, liver_c[2]],
            [ivc_x + 0.004, ivc_y + 0.016, upper[2] - 0.01],
        ]
    )
    sl, X, Y, Z = grid.box(*_tube_box(ivc, [ri]))
    paint(
        "ivc",
        sl,
        _tube(X, Y, Z, ivc, np.full(4, ri)) <= 0,
        CADS_IDS["inferior_vena_cava"],
    )

    # Pancreas line: body anterior to the aorta (with the SMA's space between).
    rb, rh = p["pancreas_body_radius"], p["pancreas_head_radius"]
    pan_y = aorta_y + ra + rng.uniform(0.010, 0.015) + rb
    span = p["pancreas_span"]
    pancreas = np.array(
        [
            [0.040 * span, pan_y - 0.004, -0.040],
            [0.038 * span, pan_y - 0.002, -0.012],
            [0.012 * span, pan_y + 0.004, 0.000],
            [-0.030 * span, pan_y + 0.001, 0.008],
            [-0.085 * span, pan_y - 0.014, 0.026],
        ]
    )
    pancreas_radii = np.array([rh * 0.85, rh, rb * 1.05, rb, rb * 0.85])

    # Portal vein: confluence behind the pancreatic neck -> liver hilum; splenic vein
    # along the back of the pancreas to the left.
    rp = p["portal_radius"]
    confluence = np.array([0.012 * span, pan_y - rb - rp - 0.001, 0.006])
    hilum = np.array([liver_c[0] - 0.035, liver_c[1] - 0.010, liver_c[2] - 0.03])
    portal = np.array(
        [confluence, 0.5 * (confluence + hilum) + [0.0, 0.004, 0.0], hilum]
    )
    splenic = np.array(
        [
            confluence,
            [-0.040 * span, pan_y - rb - rp, 0.014],
            [-0.090 * span, pan_y - 0.02, 0.034],
        ]
    )
    for curve, radii in ((portal, [rp, rp, rp * 0.9]), (splenic, [rp * 0.8] * 3)):
        sl, X, Y, Z = grid.box(*_tube_box(curve, radii))
        paint(
            "portal_splenic",
            sl,
            _tube(X, Y, Z, curve, radii) <= 0,
            CADS_IDS["portal_vein_and_splenic_vein"],
        )

    # -- spine: vertebral bodies with discs, arches, spinous processes ------------
    vw, vd = p["vertebra_width"], p["vertebra_depth"]
    spine_centres = {}
    for n, (name, label) in enumerate(VERTEBRA_IDS.items()):
        zc = 0.02 + 0.04 * (n - 4)  # L1 centre 2 cm above the L1/L2 disc
        spine_centres[name] = zc
        box_lo = [-vw / 2 - 0.03, vertebra_centre_y - 0.07, zc - 0.016]
        box_hi = [vw / 2 + 0.03, vertebra_front + 0.003, zc + 0.016]
        sl, X, Y, Z = grid.box(box_lo, box_hi)
        body = (
            (X / (vw / 2)) ** 2 + ((Y - vertebra_centre_y) / (vd / 2)) ** 2 <= 1
        ) & (np.abs(Z - zc) <= 0.015)
        canal_y = vertebra_centre_y - vd / 2 - 0.009
        r_canal = np.sqrt(X**2 + (Y - canal_y) ** 2)
        arch = (
            (r_canal >= 0.009)
            & (r_canal <= 0.017)
            & (Y <= vertebra_centre_y - vd / 2 + 0.002)
        )
        spinous = (np.abs(X) <= 0.004) & (Y <= canal_y - 0.012) & (Y >= canal_y - 0.040)
        posterior = (arch | spinous) & (np.abs(Z - zc) <= 0.011)
        paint(f"vertebra_{name}", sl, body | posterior, label)
    # Paraspinal muscles behind the arches.
    canal_y = vertebra_centre_y - vd / 2 - 0.009
    sl, X, Y, Z = grid.box([-0.08, -ab_p, lower[2]], [0.08, canal_y, upper[2]])
    muscle = (
        ((np.abs(X) - 0.035) / 0.03) ** 2 + ((Y - canal_y + 0.03) / 0.025) ** 2
    ) <= 1
    grid.paint(sl, muscle, CADS_IDS["muscle"])

    # -- kidneys: beside the spine, right lower, hilum medial ---------------------
    ks = np.array(p["kidney_semi"])
    kidney_z_left = rng.uniform(-0.005, 0.012)
    kidney_centres = {}
    for side, label in (
        ("right", CADS_IDS["kidney_right"]),
        ("left", CADS_IDS["kidney_left"]),
    ):
        sign = 1.0 if side == "right" else -1.0
        zc = kidney_z_left - (p["right_kidney_drop"] if side == "right" else 0.0)
        centre = np.array(
            [
                sign * p["kidney_offset"],
                vertebra_centre_y + rng.uniform(-0.004, 0.008),
                zc,
            ]
        )
        kidney_centres[side] = centre
        # upper pole medial (about y), hilum turned antero-medially (about z)
        R = _axis_angle([0, 1, 0], sign * np.deg2rad(rng.uniform(8, 15))) @ _axis_angle(
            [0, 0, 1], -sign * np.deg2rad(rng.uniform(20, 35))
        )
        sl, X, Y, Z = grid.box(*_ellipsoid_box(centre, ks))
        WX, WY, WZ = _warp(rng, X, Y, Z, amplitude=(0.001, 0.003))
        shape = _ellipsoid(WX, WY, WZ, centre, ks, R)
        hilum_c = centre - sign * R[:, 0] * ks[0] * 0.95
        notch = _ellipsoid(X, Y, Z, hilum_c, [ks[0] * 0.45, ks[1] * 0.8, ks[2] * 0.3])
        paint(f"kidney_{side}", sl, np.maximum(shape, -notch) <= 0, label)

    # -- pancreas -------------------------------------------------------------------
    sl, X, Y, Z = grid.box(*_tube_box(pancreas, pancreas_radii))
    WX, WY, WZ = _warp(rng, X, Y, Z, amplitude=(0.001, 0.003), wavelength=(0.04, 0.08))
    paint(
        "pancreas",
        sl,
        _tube(WX, WY, WZ, pancreas, pancreas_radii) <= 0,
        CADS_IDS["pancreas"],
    )

    # -- gallbladder: in the fossa under the right lobe, fundus antero-inferior ----
    g_len, g_w = p["gallbladder_length"], p["gallbladder_width"]
    gx = rng.uniform(0.45, 0.6) * cavity_right
    gy = cavity_anterior - g_w / 2 - rng.uniform(0.012, 0.025)
    local = (np.array([gx, gy]) - liver_c[:2]) / ls[:2]
    bottom = liver_c[2] - ls[2] * np.sqrt(max(0.05, 1.0 - float(local @ local)))
    axis = np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.35, 0.6), -1.0])
    axis /= np.linalg.norm(axis)
    gb_c = np.array([gx, gy, bottom + 0.15 * g_w])
    # Rotation whose third column is the long axis (neck -> fundus).
    e1 = np.cross(axis, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    gb_R = np.stack([np.cross(e1, axis), e1, axis], 1)
    sl, X, Y, Z = grid.box(*_ellipsoid_box(gb_c, [g_w, g_w, g_len / 2]))
    WX, WY, WZ = _warp(rng, X, Y, Z, amplitude=(0.001, 0.002))
    t = (
        (WX - gb_c[0]) * axis[0] + (WY - gb_c[1]) * axis[1] + (WZ - gb_c[2]) * axis[2]
    ) / (g_len / 2)
    taper = 1.0 + 0.25 * np.clip(t, -1, 1)  # fundus wider than the neck
    semi = [g_w / 2, g_w / 2, g_len / 2]
    shape = _ellipsoid(WX, WY, WZ, gb_c, semi, gb_R)
    gb_inside = (shape + 1.0) / taper - 1.0 <= 0
    paint("gallbladder", sl, gb_inside, CADS_IDS["gallbladder"])

    # -- duodenum C-loop around the pancreatic head --------------------------------
    duodenum = np.array(
        [
            [0.020, pan_y + 0.035, 0.020],
            [0.062 * span, pan_y + 0.012, 0.004],
            [0.068 * span, pan_y, -0.035],
            [0.030 * span, pan_y - 0.004, -0.068],
            [-0.015, pan_y - 0.004, -0.060],
        ]
    )
    d_r = np.full(5, rng.uniform(0.010, 0.013))
    sl, X, Y, Z = grid.box(*_tube_box(duodenum, d_r))
    grid.paint(sl, _tube(X, Y, Z, duodenum, d_r) <= 0, CADS_IDS["duodenum"])

    # -- stomach: fundus high left, body down, antrum across to the pylorus -------
    s = p["stomach_scale"]
    cavity_left = aw - wall
    sx = -min(0.07 * s, cavity_left - 0.05)
    gap = cavity_anterior - (pan_y + rb)  # room in front of the pancreas
    mid_y = pan_y + rb + 0.5 * gap + 0.002
    stomach = np.array(
        [
            [sx, pan_y - 0.004, liver_c[2] + 0.035],
            [sx - 0.004, mid_y - 0.006, 0.045],
            [sx + 0.030, mid_y, 0.018],
            [0.000, mid_y, 0.014],
            [0.020, mid_y - 0.004, 0.020],
        ]
    )
    stomach_r = np.array([0.038, 0.034, 0.026, 0.019, 0.013]) * s
    stomach_r[1:] = np.minimum(stomach_r[1:], 0.5 * gap)
    sl, X, Y, Z = grid.box(*_tube_box(stomach, stomach_r))
    WX, WY, WZ = _warp(rng, X, Y, Z, amplitude=(0.002, 0.004))
    paint(
        "stomach", sl, _tube(WX, WY, WZ, stomach, stomach_r) <= 0, CADS_IDS["stomach"]
    )

    # -- liver: right lobe + left lobe across the midline (smooth union) ----------
    lls = np.array(p["liver_left_semi"])
    left_c = np.array(
        [
            -rng.uniform(0.015, 0.035),
            cavity_anterior - lls[1] - 0.004,
            liver_c[2] + 0.02,
        ]
    )
    box_lo = np.minimum(liver_c - ls.max(), left_c - lls.max()) - 0.01
    box_hi = np.maximum(liver_c + ls.max(), left_c + lls.max()) + 0.01
    sl, X, Y, Z = grid.box(box_lo, box_hi)
    WX, WY, WZ = _warp(rng, X, Y, Z, amplitude=(0.003, 0.006), wavelength=(0.08, 0.16))
    right = _ellipsoid(WX, WY, WZ, liver_c, ls, liver_R)
    left = _ellipsoid(WX, WY, WZ, left_c, lls, _axis_angle([0, 0, 1], np.deg2rad(-10)))
    k = 0.25  # smooth-min width (in units of the normalised implicit)
    h = np.clip(0.5 + 0.5 * (left - right) / k, 0, 1)
    liver = right * h + left * (1 - h) - k * h * (1 - h)
    paint("liver", sl, liver <= 0, CADS_IDS["liver"])

    # -- spleen: left posterior-superior -------------------------------------------
    spleen_c = np.array([-(cavity_left - 0.035), -0.015, liver_c[2] + 0.01])
    sl, X, Y, Z = grid.box(*_ellipsoid_box(spleen_c, [0.05, 0.05, 0.05]))
    spleen = _ellipsoid(
        X, Y, Z, spleen_c, [0.022, 0.05, 0.045], _axis_angle([0, 0, 1], np.deg2rad(-35))
    )
    paint("spleen", sl, spleen <= 0, CADS_IDS["spleen"])

    truth = {
        "params": {
            k: (np.asarray(v).tolist() if not np.isscalar(v) else float(v))
            for k, v in p.items()
        },
        "kept": kept,
        "vertebra_front_y": float(vertebra_front),
        "vertebra_centre_z": spine_centres,
        "gallbladder_axis_B": axis.tolist(),
        "kidney_centres_B": {k: v.tolist() for k, v in kidney_centres.items()},
        "liver_dome_z": float(dome),
    }
    return grid, truth


def generate_patient(
    seed: int, index: int, spacing_mm: float = 1.5
) -> SyntheticPatient:
    """Generate patient ``index`` of the cohort with ``seed``.

    Args:
        seed: cohort seed.
        index: patient number (0-based).
        spacing_mm: isotropic voxel size in millimetres (0.75..5).
    Returns:
        SyntheticPatient with CADS ids, the RAS affine (mm), the LabelVolume and
        ground truth (node centroids in B, fraction of each organ kept, parameters).
    """
    if not MIN_SPACING_MM <= spacing_mm <= MAX_SPACING_MM:
        raise ValueError(
            f"spacing_mm must lie in {MIN_SPACING_MM:g}..{MAX_SPACING_MM:g}, "
            f"got {spacing_mm}"
        )
    rng = np.random.default_rng((int(seed), int(index)))
    params = _sample_parameters(rng)
    grid, truth = _render(rng, params, spacing_mm * 1e-3)
    affine_mm = np.diag([spacing_mm, spacing_mm, spacing_mm, 1.0])
    affine_mm[:3, 3] = grid.origin * 1e3
    volume = volume_from_cads_ids(
        grid.ids, affine_mm, source=f"synthetic:{seed}:{index}"
    )
    truth["centres_B"] = {
        name: c.tolist()
        for name in volume.node_names
        if (c := volume.node_centroid_B(name)) is not None
    }
    return SyntheticPatient(
        patient_id=patient_id(index),
        ids=grid.ids,
        affine_mm=affine_mm,
        volume=volume,
        ground_truth=truth,
    )


def volume_from_cads_ids(
    ids: np.ndarray, affine_mm: np.ndarray, source: str
) -> LabelVolume:
    """LabelVolume of a CADS-id array, exactly as the NIfTI loader would build it."""
    from sono_drake.anatomy.nifti import body_from_labels

    mapping = load_label_map("cads")
    labels = mapping.lookup_table(int(ids.max()))[ids]
    affine = np.asarray(affine_mm, float).copy()
    affine[:3, :] *= 1e-3
    return LabelVolume(
        labels=labels,
        affine=affine,
        node_names=mapping.node_names,
        body=body_from_labels(ids > 0),
        meta={"source": source, "label_map": "cads", "orientation_on_disk": "RAS"},
    )


def node_volumes_ml(volume: LabelVolume) -> dict[str, float]:
    per_voxel_ml = volume.voxel_volume * 1e6
    return {k: v * per_voxel_ml for k, v in volume.node_voxel_counts().items()}


# ---- the cohort on disk ----------------------------------------------------------
def patient_id(index: int) -> str:
    """Patient ``index``'s id (and folder name): patient_000, patient_001, ..."""
    return f"patient_{index:03d}"


# What a patient folder holds, record.json (its key and cohort.json's entry) last.
PATIENT_FILES = ("labels.nii.gz", "ground_truth.json")
RECORD_FILE = "record.json"


@functools.cache
def _generator_digest() -> str:
    """sha256 of the generator: this module's source and the CADS map its
    volumes are counted with (read once per process)."""
    from importlib import resources

    digest = hashlib.sha256(Path(__file__).read_bytes())
    digest.update(
        resources.files("sono_drake.anatomy")
        .joinpath("label_maps", "cads.yaml")
        .read_bytes()
    )
    return digest.hexdigest()


def patient_key(seed: int, index: int, spacing_mm: float) -> str:
    """What a written patient is reused by: the draw (seed, index, spacing) and
    the generator (``_generator_digest``), so a changed generator writes its
    patients again."""
    text = json.dumps([_generator_digest(), seed, index, float(spacing_mm)])
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _written_record(folder: Path, key: str) -> dict | None:
    """cohort.json's entry of a patient already written with ``key``, or None
    (not written, another key, a file missing or a record unreadable)."""
    try:
        stored = json.loads((folder / RECORD_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(stored, dict) or stored.get("key") != key:
        return None
    if not all((folder / name).is_file() for name in PATIENT_FILES):
        return None
    return stored.get("record")


def _write_one(task: tuple[str, int, int, float]) -> tuple[dict, bool]:
    """Generate and write one patient, or reuse it when it is written already
    (a plain function: runs in any worker); (cohort.json's entry, reused)."""
    from sono_drake.anatomy.nifti import save_label_map

    out_dir, seed, index, spacing_mm = task
    key = patient_key(seed, index, spacing_mm)
    folder = Path(out_dir) / patient_id(index)
    if (record := _written_record(folder, key)) is not None:
        return record, True
    patient = generate_patient(seed, index, spacing_mm)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / RECORD_FILE).unlink(missing_ok=True)  # stale until rewritten
    save_label_map(folder / "labels.nii.gz", patient.ids, patient.affine_mm)
    atomic_write_text(
        folder / "ground_truth.json",
        json.dumps(patient.ground_truth, indent=1, sort_keys=True),
    )
    record = {
        "id": patient.patient_id,
        "labels": f"{patient.patient_id}/labels.nii.gz",
        "shape": list(patient.ids.shape),
        "volumes_ml": {
            k: round(v, 3) for k, v in node_volumes_ml(patient.volume).items()
        },
    }
    atomic_write_text(
        folder / RECORD_FILE, json.dumps({"key": key, "record": record}, indent=1)
    )
    return record, False


def write_cohort(
    out_dir: str | Path,
    patients: int,
    seed: int,
    spacing_mm: float = 1.5,
    workers: int | None = None,
    progress: bool = True,
    time_limit: float | None = None,
) -> dict:
    """Write ``patients`` synthetic label maps and DIR/cohort.json (written last).

    cohort.json is the completion marker: it is written atomically after every
    patient file exists, so a directory without it is an unfinished cohort.
    Patients already written into ``out_dir`` with the same seed, spacing and
    generator are reused (module docstring, Resuming), with a note on stderr.
    ``time_limit``: seconds one patient may take (None: no limit); a patient
    past it stops the cohort with ``TaskTimedOut`` naming it.
    """
    if patients < 1:
        raise ValueError(f"patients must be >= 1, got {patients}")
    if not MIN_SPACING_MM <= spacing_mm <= MAX_SPACING_MM:
        raise ValueError(
            f"spacing_mm must lie in {MIN_SPACING_MM:g}..{MAX_SPACING_MM:g}, "
            f"got {spacing_mm}"
        )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "cohort.json").unlink(missing_ok=True)
    tasks = [(str(out_dir), seed, i, spacing_mm) for i in range(patients)]
    written = map_with_progress(
        _write_one,
        tasks,
        workers,
        desc="cohort",
        unit="patient",
        progress=progress,
        names=[patient_id(i) for i in range(patients)],
        time_limit=time_limit,
    )
    records = [record for record, _ in written]
    if reused := sum(again for _, again in written):
        print(
            f"note: {reused} of {patients} patients were written already (same "
            f"seed, spacing and generator) and were reused",
            file=sys.stderr,
        )
    cohort = {
        "format": "sono_drake.cohort/1",
        "label_map": "cads",
        "seed": seed,
        "spacing_mm": spacing_mm,
        "patients": records,
    }
    atomic_write_text(out_dir / "cohort.json", json.dumps(cohort, indent=1))
    return cohort
