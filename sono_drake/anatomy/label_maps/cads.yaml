# CADS global ids (identical to TotalSegmentator v1 for 1..57), grouped into the
# sono_drake schema nodes.  Subcutaneous tissue (158) and muscle (159) are not nodes,
# but they reach the skin, so the derived body mask (hull of all labels) is the body.
name: cads
description: CADS global ids (also TotalSegmentator v1)
nodes:
  liver: {ids: [5], classes: [liver]}
  gallbladder: {ids: [4], classes: [gallbladder]}
  pancreas: {ids: [10], classes: [pancreas]}
  kidney: {ids: [2, 3], classes: [kidney_right, kidney_left]}
  vessel:
    ids: [7, 8, 9]
    classes: [aorta, inferior_vena_cava, portal_vein_and_splenic_vein]
  spine:
    ids: [18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41]
    classes: [vertebrae_L5, vertebrae_L4, vertebrae_L3, vertebrae_L2, vertebrae_L1, vertebrae_T12, vertebrae_T11, vertebrae_T10, vertebrae_T9, vertebrae_T8, vertebrae_T7, vertebrae_T6, vertebrae_T5, vertebrae_T4, vertebrae_T3, vertebrae_T2, vertebrae_T1, vertebrae_C7, vertebrae_C6, vertebrae_C5, vertebrae_C4, vertebrae_C3, vertebrae_C2, vertebrae_C1]
  stomach: {ids: [6], classes: [stomach]}
body: {ids: [], classes: [body]}
