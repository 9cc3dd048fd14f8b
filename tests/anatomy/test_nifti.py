"""NIfTI loading: round trips, orientation handling and bad-input errors."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

from sono_drake.anatomy import nifti
from sono_drake.anatomy.nifti import (
    AnatomyInputError,
    body_from_labels,
    load_label_volume,
    present_ids,
    save_label_map,
)
from sono_drake.cli import main

SPACING_MM = 2.0


def _hand_map() -> np.ndarray:
    """CADS ids: liver box on the patient's right (+x), stomach box on the left."""
    ids = np.zeros((40, 30, 20), dtype=np.uint8)
    ids[25:35, 10:20, 5:15] = 5  # liver, voxel centre mean (29.5, 14.5, 9.5)
    ids[5:12, 12:18, 8:12] = 6  # stomach, mean (8.5, 14.5, 9.5)
    ids[18:22, 5:9, 2:18] = 7  # aorta -> vessel
    return ids


def _ras_affine() -> np.ndarray:
    affine = np.diag([SPACING_MM, SPACING_MM, SPACING_MM, 1.0])
    affine[:3, 3] = [-40.0, -30.0, -20.0]
    return affine


def test_round_trip_keeps_ids_affine_and_orientation(tmp_path):
    ids = _hand_map()
    path = tmp_path / "labels.nii.gz"
    save_label_map(path, ids, _ras_affine())
    image = nib.load(path)
    assert np.array_equal(np.asarray(image.dataobj), ids)
    assert np.allclose(image.affine, _ras_affine())
    volume = load_label_volume(path, "cads")
    assert volume.meta["orientation_on_disk"] == "RAS"
    assert np.allclose(volume.affine[:3, :3], np.eye(3) * SPACING_MM * 1e-3)
    assert volume.node_voxel_counts()["liver"] == 10 * 10 * 10


def test_las_and_ras_copies_give_identical_centroids(tmp_path):
    ids = _hand_map()
    ras = tmp_path / "ras.nii.gz"
    save_label_map(ras, ids, _ras_affine())
    # The same anatomy stored with the first axis flipped (LAS): the array is
    # reversed along i and the affine's x column negated, origin at the old far end.
    las_affine = _ras_affine().copy()
    las_affine[0, 0] = -SPACING_MM
    las_affine[0, 3] = -40.0 + SPACING_MM * (ids.shape[0] - 1)
    las = tmp_path / "las.nii.gz"
    save_label_map(las, ids[::-1], las_affine)
    assert "".join(nib.aff2axcodes(nib.load(las).affine)) == "LAS"
    a = load_label_volume(ras, "cads")
    b = load_label_volume(las, "cads")
    assert b.meta["orientation_on_disk"] == "LAS"
    for name in ("liver", "stomach", "vessel"):
        assert np.allclose(a.node_centroid_B(name), b.node_centroid_B(name), atol=1e-12)
    # Independently: liver voxel centres average i = 29.5 -> x = -40 + 2 * 29.5 mm.
    assert np.allclose(a.node_centroid_B("liver") * 1e3, [19.0, -1.0, -1.0])


def _mask_folder(tmp_path, ids, names, suffix):
    """tmp_path/segmentations holding one mask per class of _hand_map (liver 5,
    stomach 6, aorta 7), each named names[k] + "." + suffix."""
    folder = tmp_path / "segmentations"
    folder.mkdir()
    for name, value in zip(names, (5, 6, 7), strict=True):
        mask = (ids == value).astype(np.uint8)
        save_label_map(folder / f"{name}.{suffix}", mask, _ras_affine())
    return folder


def test_per_class_folder_matches_multilabel_file(tmp_path):
    ids = _hand_map()
    folder = _mask_folder(tmp_path, ids, ("liver", "stomach", "aorta"), "nii.gz")
    save_label_map(tmp_path / "multi.nii.gz", ids, _ras_affine())
    from_folder = load_label_volume(folder, "totalsegmentator")
    from_file = load_label_volume(tmp_path / "multi.nii.gz", "cads")
    assert from_folder.node_voxel_counts() == from_file.node_voxel_counts()


def test_a_folder_of_masks_in_upper_case_with_its_ct_loads_as_the_file(tmp_path):
    """Class files in any case; a float CT kept among the masks (ct.nii.gz) is no
    mask, and it gives the body as a CT given beside the multi-label file does
    (it was ignored: the skin came from the organs' hull, far inside the body)."""
    ids = _hand_map()
    folder = _mask_folder(tmp_path, ids, ("LIVER", "Stomach", "aorta"), "NII.GZ")
    # Soft tissue (40 HU) in a box wider than the organs, air (-1000) around it.
    ct = np.full(ids.shape, -1000.0, np.float32)
    ct[2:38, 2:28, 1:19] = 40.0
    nib.save(nib.Nifti1Image(ct, _ras_affine()), folder / "ct.nii.gz")
    save_label_map(tmp_path / "multi.nii.gz", ids, _ras_affine())
    from_folder = load_label_volume(folder, "totalsegmentator")
    from_file = load_label_volume(
        tmp_path / "multi.nii.gz", "cads", ct=folder / "ct.nii.gz"
    )
    assert from_folder.node_voxel_counts() == from_file.node_voxel_counts()
    assert from_folder.meta["body_source"] == "ct threshold"
    assert np.array_equal(from_folder.body, from_file.body)
    hull = load_label_volume(tmp_path / "multi.nii.gz", "cads").body
    assert from_folder.body.sum() > hull.sum()


def test_hidden_and_unreadable_files_among_the_masks_do_not_fail_the_load(tmp_path):
    """A copy's ._liver.nii.gz resource fork, or a probability map beside the
    masks, failed the patient; the hidden file is not read, the stray one is left
    out of the hull and named."""
    ids = _hand_map()
    folder = _mask_folder(tmp_path, ids, ("liver", "stomach", "aorta"), "nii.gz")
    clean = load_label_volume(folder, "totalsegmentator")
    (folder / "._liver.nii.gz").write_bytes(b"\x00\x05\x16\x07 resource fork")
    probability = np.full(ids.shape, 0.25, np.float32)
    nib.save(nib.Nifti1Image(probability, _ras_affine()), folder / "muscle_p.nii.gz")
    volume = load_label_volume(folder, "totalsegmentator")
    assert volume.node_voxel_counts() == clean.node_voxel_counts()
    assert np.array_equal(volume.body, clean.body)
    (ignored,) = volume.meta["ignored_files"]
    assert ignored.startswith("muscle_p.nii.gz: ") and "non-integer" in ignored
    # A CT among the masks on another grid leaves the hull too, with its reason.
    coarse = np.diag([2 * SPACING_MM] * 3 + [1.0])
    nib.save(
        nib.Nifti1Image(np.zeros((20, 15, 10), np.int16), coarse), folder / "ct.nii.gz"
    )
    volume = load_label_volume(folder, "totalsegmentator")
    assert np.array_equal(volume.body, clean.body)
    assert volume.meta["body_source"] == "hull of labelled tissue"
    assert any(
        line.startswith("ct.nii.gz: ") and "grid" in line
        for line in volume.meta["ignored_files"]
    )
    # Given by name, the same CT is an error (the user asked for it).
    with pytest.raises(AnatomyInputError, match="grid"):
        load_label_volume(folder, "totalsegmentator", ct=folder / "ct.nii.gz")
    # A non-node mask on another grid (a rib resampled apart) stays out of the
    # hull, named; it was left out silently.
    save_label_map(
        folder / "rib_left_1.nii.gz", np.ones((20, 15, 10), np.uint8), coarse
    )
    volume = load_label_volume(folder, "totalsegmentator")
    assert np.array_equal(volume.body, clean.body)
    assert (
        "rib_left_1.nii.gz: grid differs from the masks'"
        in (volume.meta["ignored_files"])
    )


def test_a_folder_of_masks_in_two_orientations_names_both(tmp_path):
    """It named the orientation of the last mask read only."""
    ids = _hand_map()
    folder = tmp_path / "segmentations"
    folder.mkdir()
    save_label_map(folder / "liver.nii.gz", (ids == 5).astype(np.uint8), _ras_affine())
    las = _ras_affine().copy()
    las[0, 0] = -SPACING_MM
    las[0, 3] = _ras_affine()[0, 3] + (ids.shape[0] - 1) * SPACING_MM
    stomach = (ids == 6).astype(np.uint8)[::-1]
    save_label_map(folder / "stomach.nii.gz", stomach, las)
    volume = load_label_volume(folder, "totalsegmentator")
    assert volume.meta["orientation_on_disk"] == "RAS/LAS"
    assert volume.node_voxel_counts()["stomach"] == int((ids == 6).sum())


def test_float_labels_with_integer_values_are_accepted(tmp_path):
    path = tmp_path / "float_int.nii.gz"
    save_label_map(
        path, _hand_map().astype(np.float32), _ras_affine(), dtype=np.float32
    )
    volume = load_label_volume(path, "cads")
    assert volume.node_voxel_counts()["liver"] == 1000


def _bad_inputs(tmp_path):
    not_nifti = tmp_path / "notes.txt"
    not_nifti.write_text("hello")
    corrupt = tmp_path / "corrupt.nii.gz"
    corrupt.write_bytes(b"\x1f\x8b garbage")
    floats = tmp_path / "float.nii.gz"
    save_label_map(floats, _hand_map() * 0.37, _ras_affine(), dtype=np.float32)
    empty = tmp_path / "empty.nii.gz"
    save_label_map(empty, np.zeros((8, 8, 8)), _ras_affine())
    no_nodes = tmp_path / "no_nodes.nii.gz"
    save_label_map(no_nodes, np.full((8, 8, 8), 99), _ras_affine())
    good = tmp_path / "good.nii.gz"
    save_label_map(good, _hand_map(), _ras_affine())
    return {
        "missing": ([str(tmp_path / "absent.nii.gz")], "file not found"),
        "not_nifti": ([str(not_nifti)], "not a NIfTI file"),
        "corrupt": ([str(corrupt)], "cannot read NIfTI"),
        "float": ([str(floats)], "non-integer labels"),
        "empty": ([str(empty)], "empty volume"),
        "no_nodes": ([str(no_nodes)], "matches a node"),
        "unknown_map": ([str(good), "--label-map", "nonsense"], "unknown label map"),
    }


@pytest.mark.parametrize(
    "case",
    ["missing", "not_nifti", "corrupt", "float", "empty", "no_nodes", "unknown_map"],
)
def test_bad_input_gives_one_clear_line(tmp_path, capsys, case):
    arguments, expected = _bad_inputs(tmp_path)[case]
    code = main(["anatomy-info", *arguments])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert expected in lines[0]
    assert "Traceback" not in captured.err


def test_a_torso_cut_at_the_side_keeps_its_cavity_inside_the_body():
    """A scan cut through the torso's side: the unlabelled cavity behind the cut
    face used to count as outside the body (a hollow phantom)."""
    grid = np.indices((40, 30, 6)).transpose(1, 2, 3, 0)[..., :2] - (20, 15)
    r = np.linalg.norm(grid, axis=-1)
    wall = (r > 9) & (r < 12)  # a labelled body wall around an unlabelled cavity
    body = body_from_labels(wall)
    assert body[20, 15].all()  # uncut: the cavity is inside
    cut = wall[14:]  # the cut face crosses the wall and the cavity
    body_cut = body_from_labels(cut)
    np.testing.assert_array_equal(body_cut, body[14:])
    # Air beside a body that merely touches an edge stays outside.
    notch = np.zeros((20, 20, 3), bool)
    notch[0:10, 5:15] = True
    notch[0:6, 9:11] = False  # a notch open to the edge between two touching runs
    notch[8:10, 9:11] = False  # ... and its inner end, still open through it
    filled = body_from_labels(notch)
    assert filled[0:6, 9:11].all()  # the edge is closed between the runs
    assert not filled[12:, :].any() and not filled[:, :4].any()


def test_a_file_without_qform_and_sform_is_refused(tmp_path):
    path = tmp_path / "no_orientation.nii.gz"
    image = nib.Nifti1Image(_hand_map(), _ras_affine())
    image.set_qform(None, code=0)
    image.set_sform(None, code=0)
    nib.save(image, path)
    with pytest.raises(AnatomyInputError, match="neither qform nor sform"):
        load_label_volume(path, "cads")


def test_rgb_voxels_are_refused_in_one_line(tmp_path):
    path = tmp_path / "rgb.nii.gz"
    rgb = np.zeros((8, 8, 8), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    nib.save(nib.Nifti1Image(rgb, _ras_affine()), path)
    with pytest.raises(AnatomyInputError, match="unsupported voxel type"):
        load_label_volume(path, "cads")


def test_float_ids_with_round_off_are_those_ids(tmp_path):
    path = tmp_path / "roundoff.nii.gz"
    ids = _hand_map().astype(np.float32) * np.float32(1 + 1e-6)
    assert (ids != np.rint(ids)).any()
    save_label_map(path, ids, _ras_affine(), dtype=np.float32)
    assert load_label_volume(path, "cads").node_voxel_counts()["liver"] == 1000


def test_id_7_is_told_apart_by_its_shape_in_organ_only_maps(tmp_path):
    """Id 7 is CADS's aorta and TotalSegmentator v2's pancreas; an organ-only
    TotalSegmentator map (ids 2..7) used to be read as CADS, its pancreas as a
    vessel."""
    ts = np.zeros((40, 30, 30), dtype=np.uint8)
    ts[25:35, 10:20, 5:20] = 5  # liver
    ts[8:30, 14:18, 12:16] = 7  # pancreas: across the abdomen
    path = tmp_path / "ts_roi.nii.gz"
    save_label_map(path, ts, _ras_affine())
    volume = load_label_volume(path)
    assert volume.meta["label_map"] == "totalsegmentator_v2"
    assert volume.node_voxel_counts()["pancreas"] == 22 * 4 * 4
    cads = np.zeros((40, 30, 30), dtype=np.uint8)
    cads[25:35, 10:20, 5:20] = 5
    cads[18:21, 8:11, 0:30] = 7  # aorta: a vertical vessel
    cads[8:30, 14:18, 12:16] = 10  # pancreas
    path = tmp_path / "cads_organs.nii.gz"
    save_label_map(path, cads, _ras_affine())
    volume = load_label_volume(path)
    assert volume.meta["label_map"] == "cads"
    assert volume.node_voxel_counts()["vessel"] == 3 * 3 * 30


def test_loader_raises_typed_error(tmp_path):
    with pytest.raises(AnatomyInputError):
        load_label_volume(tmp_path / "absent.nii.gz")


def _outside_of_slice(image: np.ndarray) -> np.ndarray:
    """Background of one axial slice reachable from beyond its edges, where each
    edge is closed between the first and last body pixel on it: the background
    components (4-connected, as binary_fill_holes) touching the open part of a
    one-pixel frame around the slice."""
    frame = np.zeros((image.shape[0] + 2, image.shape[1] + 2), bool)
    frame[1:-1, 1:-1] = image
    for edge, index in (
        (image[0, :], (0, slice(1, -1))),
        (image[-1, :], (-1, slice(1, -1))),
        (image[:, 0], (slice(1, -1), 0)),
        (image[:, -1], (slice(1, -1), -1)),
    ):
        on = np.flatnonzero(edge)
        if len(on):
            line = frame[index]
            line[on[0] : on[-1] + 1] = True
    components, _ = ndimage.label(~frame)
    border = np.zeros_like(frame)
    border[[0, -1], :] = border[:, [0, -1]] = True
    open_labels = np.unique(components[border & ~frame])
    outside = np.isin(components, open_labels[open_labels > 0])
    return outside[1:-1, 1:-1]


def _reference_hull(any_label: np.ndarray) -> np.ndarray:
    """The documented body-hull rule, written with scipy's binary operators and
    a flood fill from outside: a closing with a 3x3x3 box twice, each axial slice
    filled but for the background reachable past its edges (closed where the
    body is cut by them), then holes filled in 3-D."""
    closed = ndimage.binary_closing(
        any_label, structure=np.ones((3, 3, 3)), iterations=2
    )
    filled = closed | any_label
    for k in range(filled.shape[2]):
        if filled[:, :, k].any():
            filled[:, :, k] = ~_outside_of_slice(filled[:, :, k])
    return ndimage.binary_fill_holes(filled)


def test_the_body_hull_is_the_documented_closing_and_fill():
    rng = np.random.default_rng(5)
    grid = np.indices((30, 26, 22)).transpose(1, 2, 3, 0) - np.array([15, 13, 11])
    radius = np.linalg.norm(grid, axis=-1)
    shell = (radius > 7) & (radius < 9.5)  # a hollow ball: a 3-D cavity
    shell[15, :, :] &= radius[15] > 8.5  # thinner in one plane
    shell[:, 13, 14:] = False  # a slit through the shell
    cut = np.zeros((30, 26, 22), bool)
    cut[3:27, 2:24, :] = True  # reaches both axial ends: a scan cut there
    cut[8:20, 8:16, 5:9] = False  # an enclosed pocket
    masks = [shell, cut, rng.random((30, 26, 22)) < 0.05]
    masks += [rng.random((30, 26, 22)) < 0.3, np.zeros((30, 26, 22), bool)]
    for mask in masks:
        assert np.array_equal(body_from_labels(mask), _reference_hull(mask))


def test_the_ct_body_is_the_largest_component_with_its_holes_filled():
    rng = np.random.default_rng(7)
    ct = np.full((28, 24, 20), -1000.0, dtype=np.float32)
    ct[4:24, 3:21, :] = 40.0  # the body, cut at both axial ends
    ct[10:16, 11:16, 6:12] = -900.0  # air inside (bowel gas): a hole
    ct[9:13, 0:9, :] = -950.0  # a groove open to the outside: not a hole
    ct[0:2, 0:2, 0:2] = 300.0  # a table fragment: a smaller component
    ct += rng.normal(0.0, 20.0, ct.shape).astype(np.float32)
    mask = ct > -500.0
    components, _ = ndimage.label(mask)
    largest = components == np.argmax(np.bincount(components.ravel())[1:]) + 1
    filled = largest.copy()
    for k in range(filled.shape[2]):
        filled[:, :, k] = ndimage.binary_fill_holes(filled[:, :, k])
    reference = ndimage.binary_fill_holes(filled)
    body = nifti.body_from_ct(ct)
    assert np.array_equal(body, reference)
    assert body[12, 13, 8] and not body[10, 6, 8] and not body[0, 0, 0]


def test_the_air_between_a_ct_body_and_its_table_stays_outside():
    """A CT cut at the sides: the body and the table under it both reach the
    edges.  Closing the edges (as for a label hull) would enclose the air between
    them; the CT's body keeps its own tissue by the threshold and is not closed."""
    ct = np.full((30, 30, 4), -1000.0, dtype=np.float32)
    ct[:, 12:28, :] = 40.0  # the body, cut at both sides
    ct[:, 4:6, :] = 200.0  # the table, cut at both sides
    ct[5:25, 6:12, :] = 200.0  # joined to the body in the middle (one component)
    body = nifti.body_from_ct(ct)
    assert not body[1, 8].any() and not body[28, 8].any()  # air under the flanks
    assert body[15, 20].all() and body[15, 5].all()


def test_ids_present_are_found_slab_by_slab(monkeypatch):
    rng = np.random.default_rng(6)
    monkeypatch.setattr(nifti, "SLAB_VOXELS", 37)  # slabs of one row of 5 x 7
    for dtype in (np.uint8, np.int16, np.uint32):
        ids = rng.choice(np.array([0, 3, 9, 250], dtype), size=(11, 5, 7))
        assert np.array_equal(present_ids(ids), np.unique(ids))


@pytest.mark.parametrize("dtype", [np.int16, np.uint16, np.int32, np.uint32])
def test_wide_and_sparse_ids_give_the_uint8_maps_volume(tmp_path, dtype):
    """The same map stored with a wider id type, or with a non-node tissue id far
    above the node ids (4 * 10^9 in uint32: no table as long as the largest id)."""
    ids = _hand_map()
    ids[2:38, 1:29, 0:20][ids[2:38, 1:29, 0:20] == 0] = 158  # tissue reaching the skin
    save_label_map(tmp_path / "u8.nii.gz", ids, _ras_affine())
    reference = load_label_volume(tmp_path / "u8.nii.gz", "cads")
    wide = ids.astype(dtype)
    if dtype == np.uint32:
        wide[ids == 158] = 4_000_000_000
    elif dtype == np.int32:
        wide[ids == 158] = 70_000  # above the direct-table bound
    save_label_map(tmp_path / "wide.nii.gz", wide, _ras_affine(), dtype=dtype)
    tracemalloc.start()
    try:
        volume = load_label_volume(tmp_path / "wide.nii.gz", "cads")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # 24,000 voxels: a few MB, not a table indexed by the largest id (4 GB).
    assert peak < 50e6
    assert volume.labels.dtype == np.uint8
    assert np.array_equal(volume.labels, reference.labels)
    assert np.array_equal(volume.body, reference.body)
    # Independently: the liver box of _hand_map, and a body bigger than the nodes.
    assert volume.node_voxel_counts()["liver"] == 1000
    assert volume.body.sum() > (volume.labels > 0).sum()


def test_body_ids_of_a_label_map_mark_the_body(tmp_path):
    text = (Path(nifti.__file__).parent / "label_maps" / "cads.yaml").read_text()
    yaml_path = tmp_path / "with_body.yaml"
    yaml_path.write_text(
        text.replace("name: cads", "name: with_body").replace(
            "body: {ids: [], classes: [body]}", "body: {ids: [200], classes: [body]}"
        )
    )
    ids = _hand_map()
    ids[1:39, 1:29, 1:19][ids[1:39, 1:29, 1:19] == 0] = 200
    save_label_map(tmp_path / "labels.nii.gz", ids, _ras_affine())
    volume = load_label_volume(tmp_path / "labels.nii.gz", str(yaml_path))
    assert volume.meta["body_source"] == "body labels"
    # The body is exactly the body-id voxels plus the node voxels.
    assert np.array_equal(volume.body, ids > 0)
    assert volume.node_voxel_counts()["liver"] == 1000


def test_the_preview_of_an_oblique_scan_is_drawn_along_its_voxel_axes(tmp_path):
    """Its slices are cut along the voxel axes: they used to be drawn over B's
    bounding box with world x / y / z labels, organs off their true place."""
    from sono_drake.anatomy.preview import panel_frame

    path = tmp_path / "straight.nii.gz"
    save_label_map(path, _hand_map(), _ras_affine())
    aligned, lower, upper, names = panel_frame(load_label_volume(path, "cads"))
    assert aligned and names[0].startswith("x (mm")
    np.testing.assert_allclose(lower, [-41.0, -31.0, -21.0])
    tilt = np.radians(20.0)
    rotation = np.array(
        [[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]]
    )
    oblique = _ras_affine()
    oblique[:3, :3] = rotation * SPACING_MM
    path = tmp_path / "oblique.nii.gz"
    save_label_map(path, _hand_map(), oblique)
    aligned, lower, upper, names = panel_frame(load_label_volume(path, "cads"))
    assert not aligned and names[2].startswith("k (mm, voxel axis ~z")
    np.testing.assert_allclose(upper - lower, np.array([40, 30, 20]) * SPACING_MM)


@pytest.mark.parametrize(
    "slope, inter, codes",
    [(1.0, -1024.0, "PIL"), (0.5, -1000.0, "LAS"), (-1.0, 24.0, "RAS")],
)
def test_a_scaled_ct_gives_its_body_from_the_stored_values(
    tmp_path, slope, inter, codes
):
    """A CT stored as int16 with scl_slope / scl_inter (as most CTs are), in any
    axis order: the body is that of its HU values on the label grid, found on the
    stored integers (no float64 copy of the volume)."""
    from nibabel.orientations import axcodes2ornt, ornt_transform

    rng = np.random.default_rng(3)
    labels = tmp_path / "labels.nii.gz"
    save_label_map(labels, _hand_map(), _ras_affine())
    hu = np.full(_hand_map().shape, -1000.0)
    hu[2:38, 3:27, :] = 40.0  # the body, cut at both axial ends
    hu[14:20, 12:16, 6:12] = -900.0  # gas inside: a hole, filled
    hu[0:2, 0:2, 0:2] = 300.0  # a table fragment: a smaller component
    hu[2:38, 3, :] = rng.choice([-500.0, -499.0], size=(36, 20))  # at the threshold
    stored = np.rint((hu - inter) / slope).astype(np.int16)
    assert np.array_equal(stored * slope + inter, hu)  # exact in int16
    ras = nib.Nifti1Image(stored, _ras_affine())
    on_disk = ras.as_reoriented(
        ornt_transform(axcodes2ornt("RAS"), axcodes2ornt(codes))
    )
    image = nib.Nifti1Image(np.asarray(on_disk.dataobj), on_disk.affine)
    image.header.set_slope_inter(slope, inter)
    path = tmp_path / "ct.nii.gz"
    nib.save(image, path)
    assert "".join(nib.aff2axcodes(nib.load(path).affine)) == codes

    raw, affine_mm, _, scaling = nifti._read_canonical(path, unscaled=True)
    assert raw.dtype == np.int16 and scaling == (slope, inter)
    np.testing.assert_allclose(affine_mm, _ras_affine())
    np.testing.assert_array_equal(raw * slope + inter, hu)
    volume = load_label_volume(labels, "cads", ct=path)
    expected = nifti.body_from_ct(hu)
    assert np.array_equal(volume.body, expected)
    assert volume.body[16, 14, 8] and not volume.body[0, 0, 0]
    assert np.array_equal(volume.body[:, 3, 5], hu[:, 3, 5] > -500.0)
