"""Graph extraction from hand-built sector label images and simple volumes.

Expected values are derived by hand from the drawn geometry and the probe's
documented grid (46 mm, 70 deg, 160 mm, 256 x 256): rows are 0.65750 mm, columns
0.92310 mm; the sector's bounding box is 236.31 mm wide and 168.32 mm tall.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.distance import cdist

from sono_drake.anatomy.label_maps import DEFAULT_NODE_NAMES
from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.graph.anatomy_graph import AnatomyGraph
from sono_drake.graph.extract import ExtractionConfig, GraphExtractor
from sono_drake.imaging.poses import pose_looking_along
from sono_drake.imaging.probe import ConvexProbe

LIVER, GALLBLADDER, PANCREAS, KIDNEY, VESSEL, SPINE, STOMACH = range(1, 8)
ROWS = COLS = 256
TAN35 = 0.7002075382097097
WIDTH_MM = 2 * 206.0 * 0.5735764363510461  # (r + D) sin h, both sides
HEIGHT_MM = 160.0 + 46.0 * (1 - 0.8191520442889918)  # D + r (1 - cos h)
COL_MM, ROW_MM = WIDTH_MM / COLS, HEIGHT_MM / ROWS
DIAGONAL_MM = np.hypot(WIDTH_MM, HEIGHT_MM)


@pytest.fixture(scope="module")
def extractor():
    return GraphExtractor()


def blank() -> np.ndarray:
    return np.zeros((ROWS, COLS), np.uint8)


def disc(image, row, col, radius, label):
    """Paint the lattice disc (r - row)^2 + (c - col)^2 <= radius^2."""
    r, c = np.ogrid[:ROWS, :COLS]
    image[(r - row) ** 2 + (c - col) ** 2 <= radius**2] = label


def lattice_disc_count(radius: int) -> int:
    """Lattice points in a disc, row by row: sum of 2 floor(sqrt(R^2 - k^2)) + 1."""
    return sum(
        2 * int(np.floor(np.sqrt(radius**2 - k**2))) + 1
        for k in range(-radius, radius + 1)
    )


def sector_pixels() -> int:
    return ConvexProbe().sector_pixel_count


# ---- two discs side by side ----------------------------------------------------------
def test_two_discs_side_by_side(extractor):
    image = blank()
    disc(image, 120, 100, 10, LIVER)
    disc(image, 120, 125, 10, GALLBLADDER)
    graph = extractor.extract(image)

    assert graph.present_nodes() == ["liver", "gallbladder"]
    area = lattice_disc_count(10)  # 317
    expected_liver = [1, 90 / 256, 110 / 256, 21 / 256, 21 / 256, 100.5 / 256]
    expected_liver += [120.5 / 256, area / sector_pixels()]
    np.testing.assert_allclose(graph.attributes[0], expected_liver, rtol=1e-6)
    np.testing.assert_allclose(graph.attributes[1, 5], 125.5 / 256, rtol=1e-6)

    # Nearest pixels lie on row 120, cols 110 and 115: 5 columns apart.
    boundary_mm = 5 * COL_MM
    du = 25 / 256
    expected_pair = [du, 0.0, du * WIDTH_MM / DIAGONAL_MM, 1 - boundary_mm / 20.0]
    np.testing.assert_allclose(
        graph.pair_features[graph.schema.pair_index("liver", "gallbladder")],
        expected_pair,
        rtol=1e-5,
        atol=1e-7,
    )
    # 4.62 mm <= 5 mm: adjacent; 25 columns = 23.1 mm > 5 mm: left_of.
    assert graph.relation_triplets() == [
        ["liver", "adjacent_to", "gallbladder"],
        ["liver", "left_of", "gallbladder"],
    ]
    others = np.delete(np.arange(21), graph.schema.pair_index("liver", "gallbladder"))
    assert not graph.pair_features[others].any()


def test_two_discs_one_above_the_other(extractor):
    image = blank()
    disc(image, 100, 128, 8, PANCREAS)
    disc(image, 140, 128, 8, VESSEL)
    graph = extractor.extract(image)
    # 40 - 16 = 24 empty rows between them: 24 * 0.6575 = 15.8 mm, not adjacent.
    boundary_mm = 24 * ROW_MM
    dv = 40 / 256
    pair = graph.pair("pancreas", "vessel")
    assert pair["horizontal_displacement"] == pytest.approx(0.0, abs=1e-7)
    assert pair["relative_depth"] == pytest.approx(dv, rel=1e-6)
    assert pair["normalized_distance"] == pytest.approx(dv * HEIGHT_MM / DIAGONAL_MM)
    assert pair["adjacency_score"] == pytest.approx(1 - boundary_mm / 20.0, rel=1e-5)
    assert graph.relation_triplets() == [["pancreas", "superficial_to", "vessel"]]


def test_diagonal_gap_uses_physical_pitches(extractor):
    image = blank()
    image[100:110, 100:110] = LIVER
    image[112:120, 113:120] = KIDNEY
    graph = extractor.extract(image)
    # Closest pixels (109, 109) and (112, 113): 3 rows, 4 columns apart.
    boundary_mm = np.hypot(3 * ROW_MM, 4 * COL_MM)
    score = graph.pair("liver", "kidney")["adjacency_score"]
    assert score == pytest.approx(1 - boundary_mm / 20.0, rel=1e-5)
    assert graph.has_relation("liver", "adjacent_to", "kidney") == (boundary_mm <= 5.0)


# ---- a ring, cut into two components -------------------------------------------------
def _ring(image, row, col, inner, outer, label):
    r, c = np.ogrid[:ROWS, :COLS]
    d2 = (r - row) ** 2 + (c - col) ** 2
    image[(d2 >= inner**2) & (d2 <= outer**2)] = label


def test_ring_is_one_node_with_one_component(extractor):
    image = blank()
    _ring(image, 150, 128, 15, 25, KIDNEY)
    attributes = extractor.extract(image).node_attributes("kidney")
    assert attributes["component_count"] == 1
    assert attributes["bbox_u"] == pytest.approx(103 / 256)
    assert attributes["bbox_h"] == pytest.approx(51 / 256)
    assert attributes["centroid_u"] == pytest.approx(128.5 / 256)
    assert attributes["centroid_v"] == pytest.approx(150.5 / 256)


def test_ring_cut_by_a_vertical_band_has_two_components(extractor):
    image = blank()
    _ring(image, 150, 128, 15, 25, KIDNEY)
    image[:, 126:131] = 0  # remove columns 126..130 (|dc| <= 2)
    attributes = extractor.extract(image).node_attributes("kidney")
    assert attributes["component_count"] == 2
    # With |dc| >= 3 the ring reaches |dr| <= 24 (24^2 + 3^2 <= 625 < 25^2 + 3^2).
    assert attributes["bbox_v"] == pytest.approx((150 - 24) / 256)
    assert attributes["bbox_h"] == pytest.approx(49 / 256)
    assert attributes["bbox_u"] == pytest.approx(103 / 256)
    assert attributes["bbox_w"] == pytest.approx(51 / 256)
    # Symmetric about the centre pixel.
    assert attributes["centroid_u"] == pytest.approx(128.5 / 256)
    assert attributes["centroid_v"] == pytest.approx(150.5 / 256)
    area = sum(
        1
        for dr in range(-25, 26)
        for dc in range(-25, 26)
        if 225 <= dr * dr + dc * dc <= 625 and abs(dc) >= 3
    )
    assert attributes["visible_area_ratio"] == pytest.approx(area / sector_pixels())


def test_diagonal_touch_is_one_component(extractor):
    # 8-connectivity: two squares meeting at a corner are one component.
    image = blank()
    image[100:110, 100:110] = SPINE
    image[110:120, 110:120] = SPINE
    assert extractor.extract(image).node_attributes("spine")["component_count"] == 1


def test_specks_below_the_component_size_are_not_counted(extractor):
    image = blank()
    image[100:110, 100:110] = LIVER  # 100 px
    image[150:155, 100:104] = LIVER  # 20 px: counts
    image[150:153, 140:146] = LIVER  # 18 px: a speck
    assert extractor.extract(image).node_attributes("liver")["component_count"] == 2


def test_presence_threshold(extractor):
    image = blank()
    image[100:107, 100:107] = LIVER  # 49 px < 50
    image[150:155, 100:110] = STOMACH  # 50 px
    graph = extractor.extract(image)
    assert graph.present_nodes() == ["stomach"]
    assert not graph.attributes[0].any()


# ---- an organ cut by the sector's straight left edge ---------------------------------
def test_organ_touching_the_sector_edge_counts_only_in_sector_pixels(extractor):
    image = blank()
    image[150:170, 0:61] = STOMACH  # painted across the sector's left edge
    graph = extractor.extract(image)
    # Left edge: x = -(z + 46 mm) tan 35 deg.  Pixel centres: x = -118.157 +
    # (c + 0.5) 0.92310 mm, z = -8.319 + (r + 0.5) 0.65750 mm; a column is in the
    # sector when its centre is right of the edge.
    first = {}
    for r in range(150, 170):
        z = -HEIGHT_MM + 160.0 + (r + 0.5) * ROW_MM
        x_edge = -(z + 46.0) * TAN35
        first[r] = int(np.ceil((x_edge + WIDTH_MM / 2) / COL_MM - 0.5))
    area = sum(61 - first[r] for r in first)
    sum_col = sum(sum(range(first[r], 61)) for r in first)
    sum_row = sum(r * (61 - first[r]) for r in first)
    attributes = graph.node_attributes("stomach")
    assert attributes["bbox_u"] == pytest.approx(min(first.values()) / 256)
    assert attributes["bbox_w"] == pytest.approx((61 - min(first.values())) / 256)
    assert attributes["bbox_v"] == pytest.approx(150 / 256)
    assert attributes["bbox_h"] == pytest.approx(20 / 256)
    assert attributes["centroid_u"] == pytest.approx((sum_col / area + 0.5) / 256)
    assert attributes["centroid_v"] == pytest.approx((sum_row / area + 0.5) / 256)
    assert attributes["visible_area_ratio"] == pytest.approx(area / sector_pixels())


# ---- against a reference implementation (scipy labelling + brute-force distances) ----
def test_random_blobs_match_a_brute_force_reference(extractor, rng):
    probe = extractor.probe
    mask = probe.sector_mask
    r_grid, c_grid = np.mgrid[:ROWS, :COLS]
    for _ in range(3):
        image = blank()
        for label in rng.permutation(np.arange(1, 8))[:5]:
            for _ in range(rng.integers(1, 3)):
                row, col = rng.integers(40, 230), rng.integers(50, 200)
                radius_r, radius_c = rng.integers(4, 25, size=2)
                blob = ((r_grid - row) / radius_r) ** 2 + (
                    (c_grid - col) / radius_c
                ) ** 2
                image[blob <= 1] = label
        graph = extractor.extract(image)
        image = np.where(mask, image, 0)
        for n in range(7):
            node = image == n + 1
            if node.sum() < 50:
                assert not graph.presence[n]
                continue
            parts, count = ndimage.label(node, structure=np.ones((3, 3)))
            sizes = np.bincount(parts.ravel())[1:]
            assert graph.attributes[n, 0] == max(1, int((sizes >= 20).sum()))
        for p, (i, j) in enumerate(graph.schema.pairs):
            if not (graph.presence[i] and graph.presence[j]):
                continue
            a = np.argwhere(image == i + 1) * [ROW_MM, COL_MM]
            b = np.argwhere(image == j + 1) * [ROW_MM, COL_MM]
            boundary = cdist(a, b).min()
            expected = max(0.0, 1 - boundary / 20.0)
            assert graph.pair_features[p, 3] == pytest.approx(expected, abs=1e-6)
            adjacent = graph.has_relation(
                graph.schema.node_names[i], "adjacent_to", graph.schema.node_names[j]
            )
            assert adjacent == (boundary <= 5.0)


# ---- poses in a volume ---------------------------------------------------------------
SPACING = 0.002


def _two_organ_volume() -> LabelVolume:
    """Liver at x_B in [-60, -20] mm, kidney at [20, 60] mm, both 40..80 mm deep
    below y_B = 0 (the 'skin'), 20 mm thick along z_B."""
    shape = (120, 115, 11)
    affine = np.diag([SPACING, SPACING, SPACING, 1.0])
    affine[:3, 3] = [-0.119, -0.199, -0.010]
    i, j, _ = np.meshgrid(*(np.arange(s) for s in shape), indexing="ij")
    x, y = -0.119 + SPACING * i, -0.199 + SPACING * j
    labels = np.zeros(shape, np.uint8)
    band = (y < -0.040) & (y > -0.080)
    labels[band & (x > -0.060) & (x < -0.020)] = LIVER
    labels[band & (x > 0.020) & (x < 0.060)] = KIDNEY
    body = y < 0.0
    return LabelVolume(labels, affine, DEFAULT_NODE_NAMES, body=body)


def test_rotating_the_probe_half_a_turn_about_the_beam_swaps_left_of(extractor):
    volume = _two_organ_volume()
    X = pose_looking_along([0.0, 0.0, 0.0], [0, -1, 0], [1, 0, 0])
    turn = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z_P
    graphs = extractor.extract_at_poses(volume, np.stack([X, X @ turn]))
    before, after = graphs.graph(0), graphs.graph(1)
    assert before.has_relation("liver", "left_of", "kidney")
    assert not before.has_relation("kidney", "left_of", "liver")
    assert after.has_relation("kidney", "left_of", "liver")
    assert not after.has_relation("liver", "left_of", "kidney")
    # Mirror image: horizontal displacement flips sign, depth stays.
    np.testing.assert_allclose(
        after.pair("liver", "kidney")["horizontal_displacement"],
        -before.pair("liver", "kidney")["horizontal_displacement"],
        rtol=1e-6,
    )


def test_pose_outside_the_body_gives_an_empty_graph(extractor):
    volume = _two_organ_volume()
    # Face 40 mm in front of the skin, looking away from the body (+y_B).
    X = pose_looking_along([0.0, 0.040, 0.0], [0, 1, 0], [1, 0, 0])
    graph = extractor.extract_at_poses(volume, X).graph(0)
    assert graph == AnatomyGraph.empty()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_pose_raises(extractor, bad):
    X = np.eye(4)
    X[2, 2] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        extractor.extract_at_poses(_two_organ_volume(), X)


def test_images_returned_with_the_graphs_reproduce_them(extractor):
    volume = _two_organ_volume()
    X = pose_looking_along([0.005, 0.0, 0.0], [0, -1, 0.2], [1, 0, 0])
    graphs, images = extractor.extract_at_poses(volume, X, return_images=True)
    assert graphs.graph(0) == extractor.extract(images[0])
    assert set(np.unique(images[0])) == {0, LIVER, KIDNEY}


def test_labels_above_the_schema_raise(extractor):
    image = blank()
    image[100, 100] = 8
    with pytest.raises(ValueError, match="exceeds"):
        extractor.extract(image)


def test_config_validation():
    with pytest.raises(ValueError, match="adjacency_range_mm"):
        ExtractionConfig(adjacent_max_distance_mm=10.0, adjacency_range_mm=5.0)
