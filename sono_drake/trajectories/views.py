"""Target views: M clinically meaningful probe poses per patient and target organ.

The paper picked them by hand; here the criteria are explicit (``ViewCriteria``):

1. candidates: skin points on a (theta, height) grid around the organ's projection
   onto the abdominal skin (``search_theta_deg`` x ``search_height_mm``), the beam
   aimed at the organ's centroid, with the array at each of ``psi_deg``;
2. contact: the beam within ``max_tilt_deg`` of the inward skin normal (candidates
   that would need more tilt are dropped), and the caller's contact check (the
   trajectories' feasibility: face ends on the skin);
3. the target is present with a visible-area ratio >= ``min_area_ratio``;
4. not clipped by the sector: none of the target's pixels lies on the sector's
   border (its arcs and lateral edges);
5. laterally centred: |centroid u - 0.5| <= ``max_lateral_offset``;
6. score = visible-area ratio x (1 - |u - 0.5|); views are taken best first, each
   distinct from those already taken: face centres at least ``min_separation_mm``
   apart, or array directions differing by at least ``min_psi_separation_deg``.

Each chosen view keeps its pose X_BP, its skin parameters q and its reference SG.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.anatomy.surface import BodySurface
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.extract import GraphExtractor
from sono_drake.trajectories.skin_poses import aim_tilts, poses_from_q


@dataclass(frozen=True)
class ViewCriteria:
    """Target-view rules (see module docstring)."""

    # Views per target organ (the goal set size M).
    views_per_target: int = 3
    # Search window around the organ's projection on the skin.
    search_theta_deg: float = 40.0
    search_height_mm: float = 90.0
    search_steps: tuple[int, int] = (17, 15)
    # Array directions tried (deg; 0 transverse, 90 longitudinal).
    psi_deg: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 120.0, 150.0)
    # Beam within this angle of the inward skin normal (deg).
    max_tilt_deg: float = 25.0
    # Target visible area / sector area at least this.
    min_area_ratio: float = 0.01
    # |centroid u - 0.5| at most this.
    max_lateral_offset: float = 0.2
    # Distinct views: face centres this far apart (mm) ...
    min_separation_mm: float = 15.0
    # ... or array directions this different (deg).
    min_psi_separation_deg: float = 30.0

    def __post_init__(self) -> None:
        if self.views_per_target < 1:
            raise ValueError(
                f"views_per_target must be >= 1, got {self.views_per_target}"
            )
        if not 0 < self.max_tilt_deg < 80:
            raise ValueError(
                f"max_tilt_deg must lie in (0, 80), got {self.max_tilt_deg}"
            )
        if not 0 <= self.min_area_ratio < 1:
            raise ValueError(
                f"min_area_ratio must lie in [0, 1), got {self.min_area_ratio}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TargetViews:
    """The chosen views of one patient and organ."""

    organ: str
    # (V, 4, 4) X_BP, metres.
    poses: np.ndarray
    # (V, 5) skin parameters.
    q: np.ndarray
    # Their reference SGs.
    graphs: GraphBatch
    # (V,) scores and the number of candidates that passed every criterion.
    scores: np.ndarray
    qualifying: int


def sector_border_mask(extractor: GraphExtractor) -> np.ndarray:
    """(rows, cols) bool: sector pixels with a neighbour outside the sector."""
    sector = extractor.probe.sector_mask
    inner = ndimage.binary_erosion(sector, structure=np.ones((3, 3)), border_value=0)
    return sector & ~inner


def find_target_views(
    volume: LabelVolume,
    surface: BodySurface,
    extractor: GraphExtractor,
    organ: str,
    criteria: ViewCriteria = ViewCriteria(),
    chunk: int = 256,
    contact_filter=None,
) -> TargetViews:
    """Search the skin around ``organ`` for its M target views (module docstring).

    ``contact_filter(q, X_BP) -> bool mask`` drops candidates whose probe contact
    is not valid (data.build passes the trajectories' feasibility check, so every
    target view is a valid end pose of a path).
    """
    schema = extractor.schema
    node = schema.node_index(organ)
    centre = volume.node_centroid_B(organ)
    if centre is None:
        raise ValueError(f"{volume.meta.get('source', 'volume')}: no {organ} to view")
    theta_c, height_c = surface.point_to_param(centre)
    region = surface.abdomen_region(margin=0.01)
    half_theta = np.deg2rad(criteria.search_theta_deg)
    half_height = criteria.search_height_mm * 1e-3
    thetas = np.linspace(
        theta_c - half_theta, theta_c + half_theta, criteria.search_steps[0]
    )
    heights = np.linspace(
        max(height_c - half_height, region["height"][0]),
        min(height_c + half_height, region["height"][1]),
        criteria.search_steps[1],
    )
    T, H = np.meshgrid(thetas, heights, indexing="ij")
    T, H = T.ravel(), H.ravel()
    keep = (T >= region["theta"][0]) & (T <= region["theta"][1])
    T, H = T[keep], H[keep]
    points, normals = surface.param_to_point(T, H)
    tilt_a, tilt_b, tilt = aim_tilts(normals, points, centre)
    ok = tilt <= np.deg2rad(criteria.max_tilt_deg)
    T, H, tilt_a, tilt_b = T[ok], H[ok], tilt_a[ok], tilt_b[ok]
    psis = np.deg2rad(np.asarray(criteria.psi_deg))
    q = np.stack(
        [
            np.repeat(T, len(psis)),
            np.repeat(H, len(psis)),
            np.tile(psis, len(T)),
            np.repeat(tilt_a, len(psis)),
            np.repeat(tilt_b, len(psis)),
        ],
        1,
    )
    border = sector_border_mask(extractor)
    label = node + 1
    candidates_X, _, _ = poses_from_q(surface, q)
    if contact_filter is not None and len(q):
        valid = contact_filter(q, candidates_X)
        q, candidates_X = q[valid], candidates_X[valid]
    batches, clipped = [], []
    for start in range(0, len(q), chunk):
        graphs, images = extractor.extract_at_poses(
            volume, candidates_X[start : start + chunk], return_images=True
        )
        batches.append(graphs)
        clipped.append((images[:, border] == label).any(axis=1))
    if batches:
        graphs = GraphBatch.concatenate(batches)
        clipped = np.concatenate(clipped)
    else:
        graphs = GraphBatch.empty(0, schema)
        clipped = np.zeros(0, bool)
    attributes = graphs.attributes[:, node]
    present = graphs.presence[:, node] > 0.5
    area = attributes[:, schema.attribute_names.index("visible_area_ratio")]
    centroid_u = attributes[:, schema.attribute_names.index("centroid_u")]
    offset = np.abs(centroid_u - 0.5)
    qualifies = (
        present
        & (area >= criteria.min_area_ratio)
        & ~clipped
        & (offset <= criteria.max_lateral_offset)
    )
    score = np.where(qualifies, area * (1 - offset), -np.inf)
    chosen: list[int] = []
    for index in np.argsort(-score, kind="stable"):
        if not np.isfinite(score[index]) or len(chosen) == criteria.views_per_target:
            break
        if all(_distinct(candidates_X, q, index, j, criteria) for j in chosen):
            chosen.append(int(index))
    chosen_index = np.array(chosen, dtype=int)
    return TargetViews(
        organ=organ,
        poses=candidates_X[chosen_index],
        q=q[chosen_index],
        graphs=graphs[chosen_index],
        scores=score[chosen_index],
        qualifying=int(qualifies.sum()),
    )


def _distinct(X, q, i: int, j: int, criteria: ViewCriteria) -> bool:
    separation = np.linalg.norm(X[i, :3, 3] - X[j, :3, 3]) * 1e3
    dpsi = np.rad2deg(np.abs((q[i, 2] - q[j, 2] + np.pi / 2) % np.pi - np.pi / 2))
    return (
        separation >= criteria.min_separation_mm
        or dpsi >= criteria.min_psi_separation_deg
    )
