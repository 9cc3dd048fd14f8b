"""Extraction: sector label image(s) -> AnatomyGraph / GraphBatch.

Definitions (defaults in ``ExtractionConfig``; geometry from the ConvexProbe):
- Only pixels inside the probe's sector count; labels are schema node n + 1.
- presence: the node covers at least ``presence_min_pixels`` sector pixels.
- component_count: connected components (8-connectivity) of the node's pixels with at
  least ``component_min_pixels`` pixels; at least 1 for a present node (a node made
  only of specks still counts as one structure).
- bbox (u, v, w, h): over all the node's pixels, pixel edges included:
  u = min_col / cols, w = (max_col - min_col + 1) / cols (rows likewise).
- centroid (u, v): mean pixel centre, (mean_col + 0.5) / cols, (mean_row + 0.5) / rows.
- visible_area_ratio: node pixels / sector pixels.
- boundary distance of a pair: the minimum distance in mm between pixel centres of
  the two nodes (touching nodes: one pixel pitch), measured on the probe grid's
  physical pitches (rows and cols differ, see ConvexProbe.pixel_size_mm).
- adjacency_score = clip(1 - boundary / adjacency_range_mm, 0, 1);
  adjacent_to(i, j) when boundary <= adjacent_max_distance_mm.
- left_of(s, o): centroid_x(o) - centroid_x(s) > left_of_margin_mm (image left,
  i.e. -x_P, is "left"); superficial_to(s, o): centroid depth difference
  z(o) - z(s) > superficial_margin_mm (nearer the face is "superficial").
- Relations and pair features exist only between present nodes.

Speed: the numba kernels in ``graph.kernels`` (run-length connected components,
closed-form per-run accumulation, run-based boundary distances) and the slicing
gather run in one compiled loop over all poses; see scripts/bench_graph.py.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.graph import kernels
from sono_drake.graph.anatomy_graph import AnatomyGraph, GraphBatch
from sono_drake.graph.schema import DEFAULT_SCHEMA, GraphSchema
from sono_drake.imaging.poses import as_pose_batch
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.imaging.slicing import probe_grid_parameters, voxel_from_probe


@dataclass(frozen=True)
class ExtractionConfig:
    """Thresholds of graph extraction (see module docstring for the definitions)."""

    # A node is present when it covers at least this many sector pixels (50 px of the
    # default 256 x 256 grid are about 30 mm^2).
    presence_min_pixels: int = 50
    # Components smaller than this (pixels) are specks and not counted.
    component_min_pixels: int = 20
    # adjacent_to when the boundary distance is at most this (mm).
    adjacent_max_distance_mm: float = 5.0
    # The adjacency score falls linearly from 1 (touching) to 0 at this distance (mm);
    # must be >= adjacent_max_distance_mm.
    adjacency_range_mm: float = 20.0
    # left_of(s, o) when o's centroid lies more than this (mm) to the image right.
    left_of_margin_mm: float = 5.0
    # superficial_to(s, o) when o's centroid lies more than this (mm) deeper.
    superficial_margin_mm: float = 5.0

    def __post_init__(self) -> None:
        for name in ("presence_min_pixels", "component_min_pixels"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"ExtractionConfig.{name} must be an integer >= 0")
        for name in (
            "adjacent_max_distance_mm",
            "adjacency_range_mm",
            "left_of_margin_mm",
            "superficial_margin_mm",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"ExtractionConfig.{name} must be >= 0, got {value}")
        if self.adjacency_range_mm <= 0:
            raise ValueError("ExtractionConfig.adjacency_range_mm must be > 0")
        if self.adjacency_range_mm < self.adjacent_max_distance_mm:
            raise ValueError(
                "ExtractionConfig.adjacency_range_mm must be >= "
                f"adjacent_max_distance_mm ({self.adjacency_range_mm} < "
                f"{self.adjacent_max_distance_mm})"
            )

    def to_dict(self) -> dict:
        return asdict(self)


class GraphExtractor:
    """Turns sector label images (or poses in a LabelVolume) into graphs.

    Args:
        schema: node / relation layout; image label n + 1 is ``schema.node_names[n]``.
        probe: the probe whose grid the images use.
        config: extraction thresholds.
    """

    def __init__(
        self,
        schema: GraphSchema = DEFAULT_SCHEMA,
        probe: ConvexProbe | None = None,
        config: ExtractionConfig | None = None,
    ) -> None:
        self.schema = schema
        self.probe = ConvexProbe() if probe is None else probe
        self.config = ExtractionConfig() if config is None else config
        probe, config = self.probe, self.config
        row_mm, col_mm = probe.pixel_size_mm
        height_m, width_m = probe.image_size_m
        params = np.zeros(kernels.NUM_PARAMS)
        params[kernels.PARAM_PRESENCE_MIN_PIXELS] = config.presence_min_pixels
        params[kernels.PARAM_COMPONENT_MIN_PIXELS] = config.component_min_pixels
        params[kernels.PARAM_ADJACENT_MAX_MM] = config.adjacent_max_distance_mm
        params[kernels.PARAM_ADJACENCY_RANGE_MM] = config.adjacency_range_mm
        params[kernels.PARAM_LEFT_OF_MARGIN_MM] = config.left_of_margin_mm
        params[kernels.PARAM_SUPERFICIAL_MARGIN_MM] = config.superficial_margin_mm
        params[kernels.PARAM_COL_PITCH_MM] = col_mm
        params[kernels.PARAM_ROW_PITCH_MM] = row_mm
        params[kernels.PARAM_SECTOR_PIXELS] = probe.sector_pixel_count
        params[kernels.PARAM_IMAGE_WIDTH_MM] = width_m * 1e3
        params[kernels.PARAM_IMAGE_HEIGHT_MM] = height_m * 1e3
        self._params = params
        self._spans = np.ascontiguousarray(probe.row_spans)
        self._grid = probe_grid_parameters(probe)
        pairs = np.array(schema.pairs, dtype=np.int64).reshape(-1, 2)
        self._pair_i = np.ascontiguousarray(pairs[:, 0])
        self._pair_j = np.ascontiguousarray(pairs[:, 1])
        triplets = np.array(schema.triplet_indices, dtype=np.int64).reshape(-1, 3)
        self._triplet_subject = np.ascontiguousarray(triplets[:, 0])
        self._triplet_predicate = np.ascontiguousarray(triplets[:, 1])
        self._triplet_object = np.ascontiguousarray(triplets[:, 2])
        self._tables: dict[tuple[str, ...], np.ndarray] = {}

    # ---- helpers ----------------------------------------------------------------
    def _outputs(self, n: int) -> GraphBatch:
        return GraphBatch.empty(n, self.schema)

    def _schema_args(self):
        return (
            self.schema.num_nodes,
            self._params,
            self._pair_i,
            self._pair_j,
            self._triplet_subject,
            self._triplet_predicate,
            self._triplet_object,
        )

    def label_table(self, volume_node_names: tuple[str, ...]) -> np.ndarray:
        """uint8 (256,) volume label -> schema label (by node name; others -> 0)."""
        table = self._tables.get(volume_node_names)
        if table is None:
            table = np.zeros(256, dtype=np.uint8)
            matched = 0
            for n, name in enumerate(volume_node_names):
                if name in self.schema.node_names:
                    table[n + 1] = self.schema.node_index(name) + 1
                    matched += 1
            if matched == 0:
                raise ValueError(
                    f"the volume's nodes ({', '.join(volume_node_names)}) share no "
                    f"name with the schema ({', '.join(self.schema.node_names)})"
                )
            self._tables[volume_node_names] = table
        return table

    # ---- public -------------------------------------------------------------------
    def extract_batch(self, images: np.ndarray) -> GraphBatch:
        """Graphs of label images (n, rows, cols) or (rows, cols) on the probe grid.

        Pixels outside the probe sector are ignored.
        Raises:
            ValueError: wrong grid shape, or labels above the schema's node count.
        """
        images = np.asarray(images)
        if images.ndim == 2:
            images = images[None]
        grid = (self.probe.rows, self.probe.cols)
        if images.ndim != 3 or images.shape[1:] != grid:
            raise ValueError(
                f"images must be (n, {grid[0]}, {grid[1]}) on the probe grid, "
                f"got {images.shape}"
            )
        if images.dtype != np.uint8:
            if images.size and (images.min() < 0 or images.max() > 255):
                raise ValueError("label images must hold values 0..255")
            images = images.astype(np.uint8)
        images = np.ascontiguousarray(images)
        if images.size and int(images.max()) > self.schema.num_nodes:
            raise ValueError(
                f"label {int(images.max())} exceeds the schema's "
                f"{self.schema.num_nodes} nodes"
            )
        out = self._outputs(len(images))
        if len(images):
            kernels.graphs_from_images(
                images,
                _word_readable(images),
                self._spans,
                *self._schema_args(),
                out.presence,
                out.attributes,
                out.pair_features,
                out.relations,
            )
        return out

    def extract(self, image: np.ndarray) -> AnatomyGraph:
        """The graph of one (rows, cols) label image."""
        return self.extract_batch(np.asarray(image)[None]).graph(0)

    def extract_at_poses(
        self, volume: LabelVolume, X_BP: np.ndarray, return_images: bool = False
    ) -> GraphBatch | tuple[GraphBatch, np.ndarray]:
        """Slice ``volume`` at pose(s) X_BP ((4, 4) or (n, 4, 4), metres) and extract.

        The volume's labels map to schema nodes by name.  With ``return_images`` the
        (n, rows, cols) uint8 sector images (schema labels) come back too.
        Raises:
            ValueError: a pose is non-finite or not rigid.
        """
        X_BP = as_pose_batch(X_BP)
        n = len(X_BP)
        table = self.label_table(volume.node_names)
        shape = (n if return_images else 1, self.probe.rows, self.probe.cols)
        images = np.empty(shape, dtype=np.uint8)
        out = self._outputs(n)
        if n:
            kernels.graphs_at_poses(
                volume.labels,
                table,
                voxel_from_probe(volume, X_BP),
                self._spans,
                self._grid,
                images,
                return_images,
                _word_readable(images),
                *self._schema_args(),
                out.presence,
                out.attributes,
                out.pair_features,
                out.relations,
            )
        if return_images:
            return out, images
        return out


def _word_readable(images: np.ndarray) -> bool:
    """The kernels may read each image's bytes as aligned uint64 words."""
    return (
        images.flags.c_contiguous
        and images.ctypes.data % 8 == 0
        and (images.shape[1] * images.shape[2]) % 8 == 0
    )


_DEFAULT_EXTRACTORS: dict[tuple, GraphExtractor] = {}


def extract_at_poses(
    volume: LabelVolume,
    X_BP: np.ndarray,
    probe: ConvexProbe | None = None,
    schema: GraphSchema = DEFAULT_SCHEMA,
    config: ExtractionConfig | None = None,
) -> GraphBatch:
    """One call: graphs of ``volume`` at pose(s) X_BP (metres), default geometry.

    Same as ``GraphExtractor(schema, probe, config).extract_at_poses(volume, X_BP)``
    with the extractor cached per (schema, probe, config).
    """
    probe = ConvexProbe() if probe is None else probe
    config = ExtractionConfig() if config is None else config
    key = (schema, probe, config)
    extractor = _DEFAULT_EXTRACTORS.get(key)
    if extractor is None:
        extractor = _DEFAULT_EXTRACTORS[key] = GraphExtractor(schema, probe, config)
    return extractor.extract_at_poses(volume, X_BP)
