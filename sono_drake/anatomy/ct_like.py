"""Synthetic patients that look like real CT label maps (for tests and benchmarks).

Real TotalSegmentator / CADS label maps differ from the clean synthetic cohort in the
ways that break naive pipelines:
- the scan is cut at its top and bottom (a CT covers a slab of the trunk) and often
  at the sides (the reconstruction field of view, the table);
- voxels are coarse (3 mm), and the file is stored in another orientation (LAS is
  common: the first voxel axis runs to the patient's left);
- ids follow TotalSegmentator v2 `total` (no skin or subcutaneous-fat label, so the
  body mask must come from a CT or a `body.nii.gz`);
- the CT itself may cover more slices than the label map.

``ct_like_patient`` turns a synthetic patient into such a case;
``write_ct_like_patient``
writes it as a patient folder (``labels.nii.gz`` + optional ``ct.nii.gz`` /
``body.nii.gz``) that ``sono-drake dataset`` reads like a real cohort.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sono_drake.anatomy.synthetic import CADS_IDS, VERTEBRA_IDS, generate_patient

# CADS global id -> TotalSegmentator v2 `total` id (public class lists).  Vertebra
# CADS 18 (L5) .. 25 (T10) -> TotalSegmentator 27 (L5) .. 34 (T10).  Subcutaneous
# tissue and muscle have no TotalSegmentator `total` id: they become background.
CADS_TO_TOTALSEGMENTATOR = {
    CADS_IDS["spleen"]: 1,
    CADS_IDS["kidney_right"]: 2,
    CADS_IDS["kidney_left"]: 3,
    CADS_IDS["gallbladder"]: 4,
    CADS_IDS["liver"]: 5,
    CADS_IDS["stomach"]: 6,
    CADS_IDS["pancreas"]: 7,
    CADS_IDS["duodenum"]: 19,
    CADS_IDS["aorta"]: 52,
    CADS_IDS["inferior_vena_cava"]: 63,
    CADS_IDS["portal_vein_and_splenic_vein"]: 64,
    **{cads: 27 + (cads - VERTEBRA_IDS["L5"]) for cads in VERTEBRA_IDS.values()},
}

# Hounsfield units of the synthetic CT per CADS id (soft tissue ~40, fat ~-100, bone
# ~400, air -1000); any other labelled voxel is soft tissue.
_HU = {
    CADS_IDS["subcutaneous_tissue"]: -100.0,
    CADS_IDS["muscle"]: 50.0,
    CADS_IDS["liver"]: 60.0,
    CADS_IDS["gallbladder"]: 10.0,
    **{cads: 400.0 for cads in VERTEBRA_IDS.values()},
}


@dataclass
class CTLikePatient:
    """A CT-like case: TotalSegmentator ids on the stored (possibly LAS) grid."""

    # (I, J, K) TotalSegmentator v2 ids as stored on disk.
    ids: np.ndarray
    # voxel -> RAS millimetres of the stored grid.
    affine_mm: np.ndarray
    # (I, J, K) bool body mask on the same grid.
    body: np.ndarray
    # (I, J, K + extra) float32 CT in HU on a grid with the same affine, more slices.
    ct_hu: np.ndarray


def ct_like_patient(
    seed: int,
    index: int,
    slab_mm: float = 90.0,
    spacing_mm: float = 3.0,
    lateral_fov_mm: float | None = None,
    orientation: str = "LAS",
    ct_extra_slices: int = 4,
    centre_on: str = "pancreas",
) -> CTLikePatient:
    """Synthetic patient ``index`` of cohort ``seed`` as a cropped CT-like label map.

    Args:
        slab_mm: cranio-caudal extent kept, centred on ``centre_on``'s centroid.
        spacing_mm: isotropic voxel size of the generated patient.
        lateral_fov_mm: if given, keep only this left-right extent about the body's
            centre (the flanks are cut, as by a small reconstruction field of view).
        orientation: "RAS" or "LAS" (the first voxel axis reversed).
        ct_extra_slices: slices the CT has above the label map's top (the CT grid
            shares the label map's affine and extends it superiorly).
        centre_on: node whose centroid the slab is centred on.
    """
    if orientation not in ("RAS", "LAS"):
        raise ValueError(f"orientation must be RAS or LAS, got {orientation!r}")
    patient = generate_patient(seed, index, spacing_mm)
    cads = patient.ids
    centre_B = patient.volume.node_centroid_B(centre_on)
    if centre_B is None:
        raise ValueError(f"patient {index} has no {centre_on}")
    # Voxel index of the centre along z (RAS grid: axis 2 is superior).
    k_centre = int(round((centre_B[2] * 1e3 - patient.affine_mm[2, 3]) / spacing_mm))
    half = int(round(slab_mm / spacing_mm / 2))
    k0 = max(0, k_centre - half)
    k1 = min(cads.shape[2], k_centre + half + 1)
    i0, i1 = 0, cads.shape[0]
    if lateral_fov_mm is not None:
        columns = np.flatnonzero(cads.any(axis=(1, 2)))
        i_mid = int(round((columns[0] + columns[-1]) / 2))
        half_i = int(round(lateral_fov_mm / spacing_mm / 2))
        i0, i1 = max(0, i_mid - half_i), min(cads.shape[0], i_mid + half_i + 1)
    k1_ct = min(cads.shape[2], k1 + ct_extra_slices)
    from sono_drake.anatomy.nifti import body_from_labels

    body_full = body_from_labels(cads > 0)
    hu_table = np.full(256, 40.0, np.float32)
    hu_table[0] = -1000.0
    for cads_id, hu in _HU.items():
        hu_table[cads_id] = hu
    ct_full = np.where(body_full, hu_table[cads], -1000.0).astype(np.float32)

    lookup = np.zeros(256, np.uint8)
    for cads_id, ts_id in CADS_TO_TOTALSEGMENTATOR.items():
        lookup[cads_id] = ts_id
    ids = lookup[cads[i0:i1, :, k0:k1]]
    body = body_full[i0:i1, :, k0:k1]
    ct = ct_full[i0:i1, :, k0:k1_ct]
    affine = patient.affine_mm.copy()
    affine[:3, 3] += affine[:3, :3] @ np.array([i0, 0, k0], float)
    if orientation == "LAS":
        ids, body, ct = ids[::-1], body[::-1], ct[::-1]
        flip = np.eye(4)
        flip[0, 0] = -1.0
        flip[0, 3] = ids.shape[0] - 1
        affine = affine @ flip
    return CTLikePatient(
        ids=np.ascontiguousarray(ids),
        affine_mm=affine,
        body=np.ascontiguousarray(body),
        ct_hu=np.ascontiguousarray(ct),
    )


def write_ct_like_patient(
    folder: str | Path,
    case: CTLikePatient,
    with_ct: bool = True,
    with_body: bool = False,
) -> Path:
    """Write ``labels.nii.gz`` (+ ``ct.nii.gz`` / ``body.nii.gz``) into ``folder``."""
    from sono_drake.anatomy.nifti import save_label_map

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_label_map(folder / "labels.nii.gz", case.ids, case.affine_mm)
    if with_ct:
        save_label_map(folder / "ct.nii.gz", case.ct_hu, case.affine_mm, dtype=np.int16)
    if with_body:
        save_label_map(folder / "body.nii.gz", case.body, case.affine_mm)
    return folder
