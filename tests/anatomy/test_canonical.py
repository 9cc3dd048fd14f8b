"""The canonical frame C (anatomy.canonical): its origin and the fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy import canonical
from sono_drake.anatomy.canonical import band_mean_B, canonical_frame
from sono_drake.anatomy.label_volume import LabelVolume

NODES = ("liver", "gallbladder", "spine")


def _volume(spine=True, oblique=False) -> LabelVolume:
    """2-mm voxels; a body box, a liver and gallbladder at k = 20..29 (the
    targets' level, z = 49 mm at their centroids' mean) and a spine column."""
    labels = np.zeros((30, 24, 50), np.uint8)
    body = np.zeros(labels.shape, bool)
    body[3:27, 2:22, :] = True
    labels[16:24, 12:20, 20:30] = 1  # liver
    labels[18:21, 14:17, 22:28] = 2  # gallbladder
    if spine:
        labels[14:16, 4:6, :] = 3  # spine, every level
    affine = np.diag([2e-3, 2e-3, 2e-3, 1.0])
    affine[:3, 3] = [-0.03, 0.02, 0.01]
    if oblique:  # 10 degrees about x: heights mix j and k
        c, s = np.cos(np.deg2rad(10)), np.sin(np.deg2rad(10))
        affine[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ affine[:3, :3]
    return LabelVolume(labels, affine, NODES, body=body)


def _points_B(volume, mask):
    return volume.voxel_to_B(np.argwhere(mask).astype(float))


def _level(volume, targets):
    return np.mean([volume.node_centroid_B(t)[2] for t in targets])


def test_the_origin_is_the_spine_at_the_targets_level():
    volume = _volume()
    X_CB, source = canonical_frame(volume, ("liver", "gallbladder"), band_mm=10.0)
    assert source == "spine at the targets' level"
    spine = _points_B(volume, volume.node_mask("spine"))
    level = _level(volume, ("liver", "gallbladder"))
    expected = spine[np.abs(spine[:, 2] - level) <= 0.010].mean(0)
    np.testing.assert_allclose(-X_CB[:3, 3], expected, atol=1e-12)
    np.testing.assert_allclose(X_CB[:3, :3], np.eye(3))


@pytest.mark.parametrize("oblique", [False, True])
def test_without_a_spine_the_body_at_the_targets_level_slab_by_slab(
    monkeypatch, oblique
):
    """The body's points within the band, as a list of every body voxel would
    give them, read in slabs of a few layers (here 2 of 30)."""
    monkeypatch.setattr(canonical, "SLAB_VOXELS", 2 * 24 * 50)
    volume = _volume(spine=False, oblique=oblique)
    X_CB, source = canonical_frame(volume, ("liver", "gallbladder"), band_mm=10.0)
    assert source == "body at the targets' level"
    body = _points_B(volume, volume.body)
    level = _level(volume, ("liver", "gallbladder"))
    expected = body[np.abs(body[:, 2] - level) <= 0.010].mean(0)
    np.testing.assert_allclose(-X_CB[:3, 3], expected, atol=1e-12)
    # No target labelled: the band lies at the volume's middle height.
    _, source = canonical_frame(volume, (), band_mm=10.0)
    assert source == "body at the targets' level, no target labelled"


def test_a_band_without_voxels_falls_back_to_the_whole_body():
    volume = _volume(spine=False)
    assert band_mean_B(volume, volume.body, level=5.0, band_m=0.01) is None
    body = volume.body.copy()
    body[:, :, 10:] = False  # no body voxel near the targets' level
    far = LabelVolume(volume.labels, volume.affine, NODES, body=body)
    X_CB, source = canonical_frame(far, ("liver", "gallbladder"), band_mm=10.0)
    assert source == "body (all levels)"
    np.testing.assert_allclose(-X_CB[:3, 3], _points_B(far, body).mean(0), atol=1e-12)
    empty = LabelVolume(
        np.zeros_like(volume.labels), volume.affine, NODES, body=np.zeros_like(body)
    )
    with pytest.raises(ValueError, match="no canonical frame"):
        canonical_frame(empty, ("liver",))
