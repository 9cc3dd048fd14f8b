"""Anatomy layer: label maps in the body frame B, synthetic cohort, skin surface."""

from sono_drake.anatomy.label_maps import DEFAULT_NODE_NAMES, LabelMap, load_label_map
from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.anatomy.nifti import AnatomyInputError, load_label_volume

__all__ = [
    "DEFAULT_NODE_NAMES",
    "AnatomyInputError",
    "LabelMap",
    "LabelVolume",
    "load_label_map",
    "load_label_volume",
]
