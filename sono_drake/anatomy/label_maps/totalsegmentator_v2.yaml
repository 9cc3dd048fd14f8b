# TotalSegmentator v2, task `total` (ids from totalsegmentator/map_to_binary.py),
# grouped into the sono_drake schema nodes.  `classes` names the per-class mask
# files of a TotalSegmentator output folder (<class>.nii.gz).
name: totalsegmentator_v2
description: TotalSegmentator v2 `total` task (multi-label file or per-class folder)
nodes:
  liver: {ids: [5], classes: [liver]}
  gallbladder: {ids: [4], classes: [gallbladder]}
  pancreas: {ids: [7], classes: [pancreas]}
  kidney: {ids: [2, 3], classes: [kidney_right, kidney_left]}
  vessel:
    ids: [52, 63, 64]
    classes: [aorta, inferior_vena_cava, portal_vein_and_splenic_vein]
  spine:
    ids: [25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50]
    classes: [sacrum, vertebrae_S1, vertebrae_L5, vertebrae_L4, vertebrae_L3, vertebrae_L2, vertebrae_L1, vertebrae_T12, vertebrae_T11, vertebrae_T10, vertebrae_T9, vertebrae_T8, vertebrae_T7, vertebrae_T6, vertebrae_T5, vertebrae_T4, vertebrae_T3, vertebrae_T2, vertebrae_T1, vertebrae_C7, vertebrae_C6, vertebrae_C5, vertebrae_C4, vertebrae_C3, vertebrae_C2, vertebrae_C1]
  stomach: {ids: [6], classes: [stomach]}
# Ids (or class files) that mark the body itself; TotalSegmentator's `body` task
# writes body.nii.gz into the folder.  None in the `total` multi-label file.
body: {ids: [], classes: [body, body_trunc]}
