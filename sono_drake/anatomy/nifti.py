"""Load real label maps (NIfTI) into a LabelVolume; save label maps.

Accepted inputs
- a multi-label NIfTI file (TotalSegmentator v2 `total`, CADS global ids, or any
  ids a label-map YAML describes);
- a folder of per-class binary masks (TotalSegmentator's default output:
  ``<class>.nii.gz``), grouped into nodes by the label map's ``classes``.

Every file is reoriented to RAS+ with nibabel's closest canonical orientation (a pure
axis permutation / flip of the voxel array with the matching affine, so world
coordinates stay exact), and the affine is converted from millimetres to metres.

The body (skin) mask, in order of preference:
1. body labels named by the label map (``body.ids`` in a multi-label file, or a
   ``body.nii.gz`` class file in a folder, e.g. TotalSegmentator's `body` task), or
   a body-mask file given explicitly (``body=``);
2. the CT image, when given (on the label map's grid, or on a larger grid with the
   same axes and spacing that holds it, e.g. more slices): voxels above -500 HU,
   the largest connected component, holes filled slice by slice (axial);
3. otherwise the filled hull of all labelled tissue: every non-zero label (nodes and
   non-node classes alike, e.g. CADS subcutaneous tissue), closed with a 3-voxel
   structuring element twice (a 5-voxel box), holes filled axially.  With maps that
   label the subcutaneous layer (CADS, the synthetic cohort) this is the skin; with
   organ-only maps it under-estimates the body and a CT or body mask should be given.

In rule 3 each axial slice's edges are closed where the body is cut by them
(between the body's outermost points on that edge) before its holes are filled: a
scan cut at the side cuts the torso open, and the unlabelled tissue behind the cut
face would otherwise count as outside.  A CT's body (rule 2) keeps that tissue by
its threshold, and is filled without closing its edges (closing them would enclose
the air between the table and the body where both reach an edge).

Filling every axial slice's holes leaves none in 3-D: a background voxel left
unfilled is connected within its slice to the slice's edge, which lies on the
volume's border, so a 3-D fill after it changes nothing and is not run.

A load peaks at about 5 bytes per voxel, the file's own array included
(scripts/bench_label_load.py): ids keep their on-disk integer type (uint8 for
TotalSegmentator and CADS files, not int32), and the ids present and the node
labels are found slab by slab.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage

from sono_drake.anatomy.label_maps import (
    LabelMap,
    detect_label_map,
    load_label_map,
)
from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.atomic import atomic_write
from sono_drake.errors import SonoDrakeError

NIFTI_SUFFIXES = (".nii", ".nii.gz")
# Files of a per-class mask folder that are no class's mask (by stem, lower case).
NOT_MASKS = frozenset({"ct", "image", "img", "volume"})
# The name (without .nii/.nii.gz) of the CT image a mask folder may hold.
FOLDER_CT = "ct"
# A CT's body: voxels above this (HU), rule 2 of the module docstring.
CT_BODY_THRESHOLD_HU = -500.0


class AnatomyInputError(SonoDrakeError, ValueError):
    """Bad label-map input: the message is meant for the user, one line."""


def _is_nifti(path: Path) -> bool:
    return path.name.lower().endswith(NIFTI_SUFFIXES)


def mask_files(folder: Path) -> list[Path]:
    """A per-class mask folder's NIfTI files, sorted, in any case (LIVER.NII.GZ);
    hidden files (a copy's ._liver.nii.gz resource forks) are no masks."""
    return sorted(
        f
        for f in Path(folder).iterdir()
        if f.is_file() and _is_nifti(f) and not f.name.startswith(".")
    )


def _read_canonical(path: Path, unscaled: bool = False):
    """(array, affine_mm, orientation_on_disk) of a NIfTI file, reoriented to RAS+.

    ``unscaled``: the array as stored, without the header's scl_slope / scl_inter
    (a CT's int16 with intercept -1024 would come back as float64, 8 bytes a voxel),
    and the (slope, intercept) that map it to its values as a fourth item.
    """
    import nibabel as nib
    from nibabel.orientations import apply_orientation, inv_ornt_aff, io_orientation

    if not path.exists():
        raise AnatomyInputError(f"file not found: {path}")
    if not _is_nifti(path):
        raise AnatomyInputError(f"not a NIfTI file (.nii / .nii.gz): {path}")
    try:
        image = nib.load(str(path))
        header = image.header
        codes = (int(header["qform_code"]), int(header["sform_code"]))
    except Exception as error:  # nibabel raises many types on corrupt files
        raise AnatomyInputError(f"cannot read NIfTI file {path}: {error}") from None
    if codes == (0, 0):
        # nibabel then builds an affine from the voxel sizes alone, with x
        # flipped: a guess, under which a patient may come out mirrored.
        raise AnatomyInputError(
            f"{path}: neither qform nor sform is set (both codes 0), so its "
            "orientation is unknown; write the file with its scanner affine"
        )
    try:
        orientation = "".join(nib.aff2axcodes(image.affine))
        if unscaled:
            # As nib.as_closest_canonical reorients, on the stored values.
            proxy = image.dataobj
            raw = (
                proxy.get_unscaled()
                if hasattr(proxy, "get_unscaled")
                else np.asanyarray(proxy)
            )
            scaling = _scaling(proxy)
            ornt = io_orientation(image.affine)
            data = apply_orientation(raw, ornt)
            affine = image.affine @ inv_ornt_aff(ornt, image.shape)
        else:
            canonical = nib.as_closest_canonical(image)
            data = np.asanyarray(canonical.dataobj)
            affine = canonical.affine
    except Exception as error:  # nibabel raises many types on corrupt files
        raise AnatomyInputError(f"cannot read NIfTI file {path}: {error}") from None
    if data.dtype.fields is not None or np.issubdtype(data.dtype, np.complexfloating):
        raise AnatomyInputError(
            f"{path}: unsupported voxel type {data.dtype} (RGB or complex); a label "
            "map holds integer ids"
        )
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise AnatomyInputError(
            f"{path}: expected a 3-D volume, got shape {data.shape}"
        )
    affine = np.asarray(affine, dtype=np.float64)
    return (data, affine, orientation) + ((scaling,) if unscaled else ())


def _scaling(proxy) -> tuple[float, float]:
    """(slope, intercept) of a NIfTI array proxy (1, 0 when unset or unusable, as
    nibabel reads such a file)."""
    slope = float(getattr(proxy, "slope", 1.0) or 1.0)
    inter = float(getattr(proxy, "inter", 0.0) or 0.0)
    if not np.isfinite(slope) or slope == 0.0:
        slope = 1.0
    return slope, inter if np.isfinite(inter) else 0.0


# Voxels per slab of the slab-wise passes over a label array (8 M: 64 MB of index
# temporaries at most).
SLAB_VOXELS = 1 << 23


# Ids up to this value index their lookup tables directly; a map with larger ids
# (sparse ids, e.g. 10^6) is indexed by each id's rank among the ids present, so no
# table grows with the largest id.
MAX_TABLE_ID = (1 << 16) - 1


def _slabs(shape: tuple) -> tuple[range, int]:
    """(start rows along axis 0, rows per slab) of slabs of <= SLAB_VOXELS voxels."""
    rows = max(1, SLAB_VOXELS // max(1, int(np.prod(shape[1:]))))
    return range(0, shape[0], rows), rows


def _as_integer_labels(data: np.ndarray, path: Path) -> np.ndarray:
    """Integer ids of a label array: integer data as it is (no copy), bool as
    uint8, float data rounded into the smallest type that holds it (checked and
    rounded slab by slab: no whole-array float temporaries)."""
    if data.dtype == bool:
        return data.view(np.uint8)
    if np.issubdtype(data.dtype, np.integer):
        return data
    starts, rows = _slabs(data.shape)
    low, high = np.inf, -np.inf
    for start in starts:
        block = data[start : start + rows]
        if not np.all(np.isfinite(block)):
            raise AnatomyInputError(f"{path}: labels contain NaN or inf")
        rounded = np.rint(block)
        # Ids written through float32 (or a scale slope) carry round-off: 1e-3
        # of an id is still that id, a fraction beyond it is no label map.
        bad = np.abs(block - rounded) > 1e-3
        if bad.any():
            example = float(block[bad].flat[0])
            raise AnatomyInputError(
                f"{path}: non-integer labels (e.g. {example!r}); a label map holds "
                "integer ids"
            )
        if rounded.size:
            low, high = min(low, float(rounded.min())), max(high, float(rounded.max()))
    if low > high:  # no voxels
        low = high = 0.0
    for dtype in (np.uint8, np.uint16, np.int32):
        info = np.iinfo(dtype)
        if info.min <= low and high <= info.max:
            out = np.empty(data.shape, dtype)
            for start in starts:
                out[start : start + rows] = np.rint(data[start : start + rows])
            return out
    raise AnatomyInputError(f"{path}: label ids beyond the int32 range")


def _id_extent_mm(ids: np.ndarray, value: int, affine_mm: np.ndarray) -> np.ndarray:
    """(3,) extent (mm) along the RAS+ voxel axes of the voxels holding ``value``
    (zeros when none), slab by slab."""
    low = np.full(3, np.iinfo(np.int64).max)
    high = np.full(3, -1)
    starts, rows = _slabs(ids.shape)
    for start in starts:
        where = np.nonzero(ids[start : start + rows] == value)
        if len(where[0]):
            index = [w.min() for w in where], [w.max() for w in where]
            low = np.minimum(low, np.array(index[0]) + (start, 0, 0))
            high = np.maximum(high, np.array(index[1]) + (start, 0, 0))
    if high[0] < 0:
        return np.zeros(3)
    spacing = np.linalg.norm(affine_mm[:3, :3], axis=0)
    return (high - low + 1) * spacing


def present_ids(ids: np.ndarray) -> np.ndarray:
    """Sorted distinct values of an integer array (``np.unique``), slab by slab:
    temporaries of one slab, not a sorted copy of the whole array."""
    starts, rows = _slabs(ids.shape)
    found = [np.unique(ids[start : start + rows]) for start in starts]
    return np.unique(np.concatenate(found)) if found else np.zeros(0, ids.dtype)


def _take_slabs(table: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``table[index]`` slab by slab (a wide id type's index temporaries stay
    small)."""
    out = np.empty(index.shape, dtype=table.dtype)
    starts, rows = _slabs(index.shape)
    for start in starts:
        np.take(table, index[start : start + rows], out=out[start : start + rows])
    return out


def _id_tables(
    ids: np.ndarray, present: np.ndarray, mapping: LabelMap
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(index, node table, body table): ``node_table[index]`` is the node label of
    every voxel and ``body_table[index]`` whether its id is a body id.  The index
    is ``ids`` itself, or for ids above MAX_TABLE_ID each id's rank in
    ``present`` (computed slab by slab)."""
    max_id = int(present.max())
    if max_id <= MAX_TABLE_ID:
        table = mapping.lookup_table(max_id)
        body_table = np.zeros(len(table), dtype=bool)
        body_table[list(mapping.body_ids)] = True
        return ids, table, body_table
    rank_type = np.uint16 if len(present) <= 1 << 16 else np.int64
    index = np.empty(ids.shape, dtype=rank_type)
    starts, rows = _slabs(ids.shape)
    for start in starts:
        index[start : start + rows] = np.searchsorted(
            present, ids[start : start + rows]
        )
    own = mapping.lookup_table(0)  # sized by the map's own largest id
    known = present < len(own)
    table = np.where(known, own[np.where(known, present, 0)], 0).astype(np.uint8)
    return index, table, np.isin(present, list(mapping.body_ids))


def _fill_axial(mask: np.ndarray, close_cut_edges: bool = False) -> np.ndarray:
    """Holes of every axial slice filled (see the module docstring: no 3-D holes
    remain after it); with ``close_cut_edges`` each slice's edges are closed where
    the body is cut by them first."""
    filled = mask.copy()
    for k in range(mask.shape[2]):
        if filled[:, :, k].any():
            filled[:, :, k] = (
                _fill_slice(filled[:, :, k])
                if close_cut_edges
                else ndimage.binary_fill_holes(filled[:, :, k])
            )
    return filled


def _fill_slice(image: np.ndarray) -> np.ndarray:
    """Holes of one axial slice filled, with each edge the body touches closed
    between the body's outermost points on it: a scan cut at the side cuts the
    torso open, and the unlabelled cavity behind the cut face (fat, bowel) would
    otherwise count as outside the body."""
    padded = np.zeros((image.shape[0] + 2, image.shape[1] + 2), bool)
    padded[1:-1, 1:-1] = image
    for edge, border in (
        (image[0, :], padded[0, 1:-1]),
        (image[-1, :], padded[-1, 1:-1]),
        (image[:, 0], padded[1:-1, 0]),
        (image[:, -1], padded[1:-1, -1]),
    ):
        touching = np.flatnonzero(edge)
        if len(touching):
            border[touching[0] : touching[-1] + 1] = True
    return ndimage.binary_fill_holes(padded)[1:-1, 1:-1]


def body_from_ct(
    ct_hu: np.ndarray, threshold_hu: float = CT_BODY_THRESHOLD_HU
) -> np.ndarray:
    """Body mask from a CT in HU: threshold, largest component, holes filled."""
    return body_from_ct_mask(ct_hu > threshold_hu)


def body_from_ct_mask(mask: np.ndarray) -> np.ndarray:
    """``body_from_ct`` of the CT's voxels above the threshold (bool): the largest
    component, holes filled axially."""
    components, count = ndimage.label(mask)
    if count == 0:
        return mask
    sizes = np.bincount(components.reshape(-1))
    sizes[0] = 0
    mask = components == int(np.argmax(sizes))
    return _fill_axial(mask)


def body_from_labels(any_label: np.ndarray) -> np.ndarray:
    """Filled hull of all labelled tissue (see module docstring, rule 3)."""
    if not any_label.any():
        return any_label.copy()
    # binary_closing with a 3x3x3 box, twice, is a closing with a 5-voxel box: a
    # separable maximum then minimum filter (zero outside the volume, as
    # binary_closing's border), the same mask in a fifth of the time.
    closed = ndimage.minimum_filter(
        ndimage.maximum_filter(any_label, size=5, mode="constant", cval=0),
        size=5,
        mode="constant",
        cval=0,
    )
    closed |= any_label
    # Unlabelled tissue (fat, bowel) behind a face where the scan cuts the torso
    # is inside the body.  Not for a CT's body: its threshold keeps that tissue
    # already, and closing its edges would enclose the air between the table
    # and the body where both reach the edge.
    return _fill_axial(closed, close_cut_edges=True)


def _volume(
    labels: np.ndarray,
    affine_mm: np.ndarray,
    label_map: LabelMap,
    body: np.ndarray,
    meta: dict,
) -> LabelVolume:
    affine = affine_mm.copy()
    affine[:3, :] *= 1e-3  # mm -> m
    if not labels.any():
        raise AnatomyInputError(f"{meta['source']}: no schema node is labelled")
    try:
        return LabelVolume(
            labels=labels,
            affine=affine,
            node_names=label_map.node_names,
            body=body,
            meta=meta,
        )
    except ValueError as error:  # e.g. a singular or non-finite affine on disk
        raise AnatomyInputError(f"{meta['source']}: {error}") from None


def _on_label_grid(
    data: np.ndarray, affine_mm: np.ndarray, shape: tuple, label_affine_mm: np.ndarray
) -> np.ndarray | None:
    """``data`` resampled to the label grid when it is the same grid or a larger one
    (same axes and spacing, the label grid's voxels at integer offsets inside it);
    None otherwise."""
    if not np.allclose(affine_mm[:3, :3], label_affine_mm[:3, :3], atol=1e-4):
        return None
    offset = np.linalg.solve(
        affine_mm[:3, :3], label_affine_mm[:3, 3] - affine_mm[:3, 3]
    )
    start = np.rint(offset)
    if not np.allclose(offset, start, atol=1e-3):
        return None
    start = start.astype(int)
    stop = start + np.asarray(shape)
    if np.any(start < 0) or np.any(stop > np.asarray(data.shape)):
        return None
    return data[tuple(slice(a, b) for a, b in zip(start, stop, strict=True))]


def _load_ct_body(ct: str | Path, shape: tuple, affine_mm: np.ndarray) -> np.ndarray:
    """Body mask from a CT on the label map's grid, or on a larger grid that holds
    it (e.g. a CT with more slices than its segmentation)."""
    stored, ct_affine, _, (slope, inter) = _read_canonical(Path(ct), unscaled=True)
    ct_shape = tuple(stored.shape)
    stored = _on_label_grid(stored, ct_affine, shape, affine_mm)
    if stored is None:
        raise AnatomyInputError(
            f"CT {ct} does not share the label map's grid ({ct_shape} vs "
            f"{tuple(shape)}) nor hold it at an integer voxel offset with the same "
            "spacing"
        )
    if stored.dtype.kind not in "iuf":
        raise AnatomyInputError(f"CT {ct}: unsupported voxel type {stored.dtype}")
    # slope x stored + intercept > threshold, on the stored values (no scaled
    # float copy of the volume; numpy compares in buffered blocks).
    level = (CT_BODY_THRESHOLD_HU - inter) / slope
    return body_from_ct_mask(stored > level if slope > 0 else stored < level)


def _load_body_mask(
    body: str | Path, shape: tuple, affine_mm: np.ndarray
) -> np.ndarray:
    """A body (skin) mask file on the label grid (or a larger one holding it)."""
    data, body_affine, _ = _read_canonical(Path(body))
    mask = _on_label_grid(
        _as_integer_labels(data, Path(body)) > 0, body_affine, shape, affine_mm
    )
    if mask is None:
        raise AnatomyInputError(f"body mask {body} does not share the label map's grid")
    if not mask.any():
        raise AnatomyInputError(f"body mask {body} is empty")
    return mask


def load_label_volume(
    path: str | Path,
    label_map: str = "auto",
    ct: str | Path | None = None,
    body: str | Path | None = None,
    *,
    ct_required: bool = True,
) -> LabelVolume:
    """Load a label map (file or per-class folder) as a LabelVolume in B (metres).

    Args:
        path: a multi-label .nii/.nii.gz file, or a folder of <class>.nii.gz masks
            (files whose names start with "." are not read).
        label_map: 'auto', 'totalsegmentator', 'cads' or a path to a YAML file.
        ct: optional CT image (HU) on the same grid (or a larger grid holding it,
            e.g. more slices), used for the body mask (rule 2); for a folder, its
            own ct.nii.gz when not given.
        body: optional body-mask file (e.g. TotalSegmentator's `body` task) on the
            same grid; it takes precedence over the CT (rule 1).
        ct_required: False for a CT that was found beside the labels rather than
            asked for: one that does not fit the label grid (or cannot be read)
            leaves the body to the hull of the labels, and the volume's
            ``meta["ignored_files"]`` says why, instead of failing the load.
    Raises:
        AnatomyInputError / LabelMapError with a one-line message on bad input.
    """
    path = Path(path)
    if not path.exists():
        raise AnatomyInputError(f"file not found: {path}")
    if path.is_dir():
        return _load_folder(path, label_map, ct, body, ct_required)
    data, affine_mm, orientation = _read_canonical(path)
    ids = _as_integer_labels(data, path)
    if ids.size == 0 or not ids.any():
        raise AnatomyInputError(f"{path}: empty volume (no labels)")
    if ids.min() < 0:
        raise AnatomyInputError(f"{path}: negative label ids")
    present = present_ids(ids)
    mapping = (
        detect_label_map(present, lambda i: _id_extent_mm(ids, i, affine_mm))
        if label_map == "auto"
        else load_label_map(label_map)
    )
    node_ids_present = sorted(set(present.tolist()) & mapping.all_node_ids())
    if not node_ids_present:
        raise AnatomyInputError(
            f"{path}: none of its ids ({_id_summary(present)}) matches a node of the "
            f"{mapping.name} label map"
        )
    index, table, body_table = _id_tables(ids, present, mapping)
    labels = _take_slabs(table, index)
    ignored: list[str] = []  # a found CT left out, with the reason
    if set(mapping.body_ids) & set(present.tolist()):
        body = _take_slabs(body_table, index)
        body |= labels > 0
        body_source = "body labels"
    elif body is not None:
        body = _load_body_mask(body, ids.shape, affine_mm) | (labels > 0)
        body_source = "body mask file"
    elif (
        ct is not None
        and (ct_body := _ct_body(ct, ids.shape, affine_mm, ct_required, ignored))
        is not None
    ):
        body = ct_body | (labels > 0)
        body_source = "ct threshold"
    else:
        body = body_from_labels(ids > 0)
        body_source = "hull of labelled tissue"
    meta = {
        "source": str(path),
        "label_map": mapping.name,
        "orientation_on_disk": orientation,
        "body_source": body_source,
    }
    if ignored:
        meta["ignored_files"] = ignored
    return _volume(labels, affine_mm, mapping, body, meta)


def _ct_body(ct, shape, affine_mm, required: bool, ignored: list) -> np.ndarray | None:
    """The CT's body mask; for a CT not asked for (``required`` False) None when it
    does not fit or cannot be read, the reason appended to ``ignored``."""
    try:
        return _load_ct_body(ct, shape, affine_mm)
    except AnatomyInputError as error:
        if required:
            raise
        ignored.append(f"{Path(ct).name}: {error}")
        return None


def _id_summary(present: np.ndarray) -> str:
    ids = [int(i) for i in present if i > 0]
    text = ", ".join(str(i) for i in ids[:8])
    return text + (", ..." if len(ids) > 8 else "")


def _load_folder(
    folder: Path, label_map: str, ct, body_file=None, ct_required: bool = True
) -> LabelVolume:
    mapping = load_label_map("totalsegmentator" if label_map == "auto" else label_map)
    # Class names in any case (LIVER.NII.GZ is liver's mask).
    files = {f.name.lower().split(".nii")[0]: f for f in mask_files(folder)}
    if not files:
        raise AnatomyInputError(f"{folder}: folder holds no .nii/.nii.gz masks")
    if ct is None and FOLDER_CT in files:
        # The CT kept among the masks: found, not asked for.
        ct, ct_required = files[FOLDER_CT], False
    labels = None
    any_tissue = None
    reference_affine = None
    orientations: list[str] = []  # of the masks read, in order
    matched = []
    for n, name in enumerate(mapping.node_names):
        for cls in mapping.node_classes[name]:
            cls = cls.lower()
            if cls not in files:
                continue
            data, affine_mm, orientation = _read_canonical(files[cls])
            orientations.append(orientation)
            mask = _as_integer_labels(data, files[cls]) > 0
            if labels is None:
                labels = np.zeros(mask.shape, dtype=np.uint8)
                any_tissue = np.zeros(mask.shape, dtype=bool)
                reference_affine = affine_mm
            elif mask.shape != labels.shape or not np.allclose(
                affine_mm, reference_affine, atol=1e-3
            ):
                raise AnatomyInputError(f"{files[cls]}: grid differs from the others")
            labels[mask & (labels == 0)] = n + 1
            any_tissue |= mask
            matched.append(cls)
    if labels is None:
        raise AnatomyInputError(
            f"{folder}: no mask file matches a class of the {mapping.name} label map "
            f"(e.g. liver.nii.gz)"
        )
    body = None
    body_source = "hull of labelled tissue"
    ignored: list[str] = []  # files left out of the hull, with the reason
    if body_file is not None:
        body = _load_body_mask(body_file, labels.shape, reference_affine)
        body_source = "body mask file"
    for cls in (c.lower() for c in mapping.body_classes) if body is None else ():
        if cls in files:
            body = _load_body_mask(files[cls], labels.shape, reference_affine)
            body_source = f"{cls} mask"
            break
    if body is None and ct is not None:
        # A CT not asked for by name that does not fit the masks' grid leaves
        # the hull, with the reason, rather than failing the patient.
        body = _ct_body(ct, labels.shape, reference_affine, ct_required, ignored)
        if body is not None:
            body_source = "ct threshold"
    if body is None:
        # Non-node classes in the folder (muscles, ribs, ...) widen the hull; not
        # a CT image kept beside the masks, nor a file on another grid.
        # A file that is no mask (a probability map, a 4-D series, a corrupt
        # copy) is left out of the hull and named in the volume's meta.
        for stem, file in files.items():
            if stem in matched or stem in NOT_MASKS:
                continue
            try:
                data, affine_mm, _ = _read_canonical(file)
                if data.shape == labels.shape and np.allclose(
                    affine_mm, reference_affine, atol=1e-3
                ):
                    any_tissue |= _as_integer_labels(data, file) > 0
                else:
                    ignored.append(f"{file.name}: grid differs from the masks'")
            except AnatomyInputError as error:
                ignored.append(f"{file.name}: {error}")
        body = body_from_labels(any_tissue)
    meta = {
        "source": str(folder),
        "label_map": mapping.name,
        # The masks' own orientation, or each one they use when they differ.
        "orientation_on_disk": "/".join(dict.fromkeys(orientations)),
        "body_source": body_source,
    }
    if ignored:
        meta["ignored_files"] = ignored
    return _volume(labels, reference_affine, mapping, body | (labels > 0), meta)


def save_label_map(
    path: str | Path, ids: np.ndarray, affine_mm: np.ndarray, dtype=np.uint8
) -> None:
    """Write an integer label array with a voxel->RAS (mm) affine as NIfTI.

    Written atomically (``sono_drake.atomic``): a crash never leaves a half-written
    file under the final name.
    """
    import nibabel as nib

    image = nib.Nifti1Image(np.asarray(ids, dtype=dtype), np.asarray(affine_mm, float))
    image.header.set_data_dtype(dtype)
    image.header.set_xyzt_units("mm")
    image.set_qform(np.asarray(affine_mm, float), code=1)
    image.set_sform(np.asarray(affine_mm, float), code=1)
    atomic_write(path, lambda tmp: nib.save(image, str(tmp)))
