"""Label-image colours: the 8-bit path the MCAP log uses."""

from __future__ import annotations

import numpy as np

from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.imaging.render import NODE_COLOURS, label_image_rgb, label_image_rgb8


def test_the_8_bit_colours_are_the_float_colours_scaled_to_bytes():
    probe = ConvexProbe()
    names = DEFAULT_SCHEMA.node_names
    rng = np.random.default_rng(0)
    # Labels beyond the last node (clipped to it) and the sector's outside too.
    image = rng.integers(0, len(names) + 3, (probe.rows, probe.cols)).astype(np.uint8)
    expected = (255 * np.clip(label_image_rgb(image, names, probe), 0, 1)).astype(
        np.uint8
    )
    rgb = label_image_rgb8(image, names, probe)
    assert rgb.dtype == np.uint8 and rgb.shape == (probe.rows, probe.cols, 3)
    assert np.array_equal(rgb, expected)
    # A known pixel: the gallbladder's colour inside the sector, black outside.
    inside = np.argwhere(probe.sector_mask)[0]
    outside = np.argwhere(~probe.sector_mask)[0]
    image[tuple(inside)] = image[tuple(outside)] = names.index("gallbladder") + 1
    rgb = label_image_rgb8(image, names, probe)
    gallbladder = (255 * np.array(NODE_COLOURS["gallbladder"])).astype(np.uint8)
    assert rgb[tuple(inside)].tolist() == gallbladder.tolist()
    assert rgb[tuple(outside)].tolist() == [0, 0, 0]
