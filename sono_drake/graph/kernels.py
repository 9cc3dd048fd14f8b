"""numba kernels of graph extraction (sector label image -> graph arrays).

One pass over each image's in-sector pixels turns every row into runs (maximal
horizontal intervals of one non-zero label; inside long runs the scan compares
eight pixels at a time as uint64 words).  Everything else works on runs, which are
~100x fewer than pixels for organ-sized blobs:
- per-node area, pixel-coordinate sums and bbox accumulate per run (closed forms);
- connected components (8-connectivity) are a union-find over runs: a run joins the
  runs of the same label in the previous row whose column ranges, widened by one,
  overlap it (two-pointer sweep, the classic run-based two-pass labelling);
- the minimum boundary distance between two nodes is the minimum pixel-centre
  distance between their pixel sets (the nearest pixel of a set to any outside pixel
  is always on its 4-boundary, so this is the boundary distance).  Between a run
  [a0, a1] in row ra and a run [b0, b1] in row rb it is
  hypot(max(0, b0 - a1, a0 - b1) * col_mm, (ra - rb) * row_mm); the search visits
  rows outward from each run and stops once the row offset alone exceeds the best
  distance so far, and never looks past the adjacency range (nothing beyond it
  changes a feature).

``params`` (float64) carries the extraction config and probe geometry; its layout is
the ``PARAM_*`` indices below, filled by ``sono_drake.graph.extract``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sono_drake.imaging.slicing import gather_sector_image

PARAM_PRESENCE_MIN_PIXELS = 0
PARAM_COMPONENT_MIN_PIXELS = 1
PARAM_ADJACENT_MAX_MM = 2
PARAM_ADJACENCY_RANGE_MM = 3
PARAM_LEFT_OF_MARGIN_MM = 4
PARAM_SUPERFICIAL_MARGIN_MM = 5
PARAM_COL_PITCH_MM = 6
PARAM_ROW_PITCH_MM = 7
PARAM_SECTOR_PIXELS = 8
PARAM_IMAGE_WIDTH_MM = 9
PARAM_IMAGE_HEIGHT_MM = 10
NUM_PARAMS = 11

# Predicate codes (index in schema.KNOWN_PREDICATES).
PREDICATE_ADJACENT_TO = 0
PREDICATE_LEFT_OF = 1
PREDICATE_SUPERFICIAL_TO = 2


@njit(cache=True, nogil=True)
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@njit(cache=True, nogil=True)
def _union(parent, a, b):
    root_a = _find(parent, a)
    root_b = _find(parent, b)
    if root_a < root_b:
        parent[root_b] = root_a
    elif root_b < root_a:
        parent[root_a] = root_b


@njit(cache=True, nogil=True, inline="always")
def _run_end(flat, words, use_words, position, stop, label):
    """First flat position in [position, stop) whose byte differs from ``label``
    (``stop`` if none).  With ``use_words`` (8-byte aligned rows of the image) it
    compares eight pixels at a time inside long runs (organ interiors, background)."""
    if use_words:
        while position < stop and (position & 7) != 0:
            if flat[position] != label:
                return position
            position += 1
        pattern = np.uint64(label) * np.uint64(0x0101010101010101)
        while position + 8 <= stop and words[position >> 3] == pattern:
            position += 8
    while position < stop and flat[position] == label:
        position += 1
    return position


@njit(cache=True, nogil=True)
def new_workspace(rows, cols, num_labels):
    """Scratch arrays for images of (rows, cols) with labels 0..num_labels - 1."""
    max_runs = rows * cols
    run_start = np.empty(max_runs, np.int32)
    run_stop = np.empty(max_runs, np.int32)
    run_row = np.empty(max_runs, np.int32)
    run_label = np.empty(max_runs, np.int32)
    parent = np.empty(max_runs, np.int32)
    component_size = np.empty(max_runs, np.int32)
    row_first = np.empty(rows + 1, np.int32)
    label_row_offset = np.empty(num_labels * rows + 1, np.int32)
    runs_by_label_row = np.empty(max_runs, np.int32)
    fill = np.empty(num_labels * rows, np.int32)
    area = np.empty(num_labels, np.int64)
    sum_col = np.empty(num_labels, np.float64)
    sum_row = np.empty(num_labels, np.float64)
    bbox = np.empty((num_labels, 4), np.int32)  # min col, max col, min row, max row
    components = np.empty(num_labels, np.int32)
    return (
        run_start,
        run_stop,
        run_row,
        run_label,
        parent,
        component_size,
        row_first,
        label_row_offset,
        runs_by_label_row,
        fill,
        area,
        sum_col,
        sum_row,
        bbox,
        components,
    )


@njit(cache=True, nogil=True)
def _min_distance_sq(
    label_a,
    label_b,
    rows,
    bbox,
    label_row_offset,
    runs_by_label_row,
    run_start,
    run_stop,
    col_mm,
    row_mm,
    cutoff_sq,
):
    """Squared minimum pixel-centre distance (mm^2) between two labels, or
    ``cutoff_sq`` when none is closer."""
    best = cutoff_sq
    floor_sq = min(col_mm, row_mm) ** 2  # two distinct pixels are never closer
    max_row_offset = int(np.sqrt(cutoff_sq) / row_mm) + 1
    min_row_b = bbox[label_b, 2]
    max_row_b = bbox[label_b, 3]
    row_lo = max(bbox[label_a, 2], min_row_b - max_row_offset)
    row_hi = min(bbox[label_a, 3], max_row_b + max_row_offset)
    base_a = label_a * rows
    base_b = label_b * rows
    for row_a in range(row_lo, row_hi + 1):
        a_begin = label_row_offset[base_a + row_a]
        a_end = label_row_offset[base_a + row_a + 1]
        if a_begin == a_end:
            continue
        for offset in range(max_row_offset + 1):
            dz_sq = (offset * row_mm) ** 2
            if dz_sq >= best:
                break
            for side in range(2):
                if side == 1 and offset == 0:
                    break
                row_b = row_a - offset if side == 0 else row_a + offset
                if row_b < min_row_b or row_b > max_row_b:
                    continue
                b_begin = label_row_offset[base_b + row_b]
                b_end = label_row_offset[base_b + row_b + 1]
                for ia in range(a_begin, a_end):
                    run_a = runs_by_label_row[ia]
                    a0 = run_start[run_a]
                    a1 = run_stop[run_a] - 1
                    for ib in range(b_begin, b_end):
                        run_b = runs_by_label_row[ib]
                        gap = max(0, run_start[run_b] - a1, a0 - (run_stop[run_b] - 1))
                        d_sq = (gap * col_mm) ** 2 + dz_sq
                        if d_sq < best:
                            best = d_sq
        if best <= floor_sq * (1.0 + 1e-9):
            return best
    return best


@njit(cache=True, nogil=True)
def graph_from_image(
    image,
    use_words,
    spans,
    num_nodes,
    params,
    pair_i,
    pair_j,
    triplet_subject,
    triplet_predicate,
    triplet_object,
    workspace,
    presence_out,
    attributes_out,
    pair_features_out,
    relations_out,
):
    """Graph arrays of one (rows, cols) label image (labels 0..num_nodes).

    ``use_words``: the image is C-contiguous, 8-byte aligned and rows * cols is a
    multiple of 8, so its bytes may be read as uint64 words.

    Writes presence_out (N,), attributes_out (N, 8), pair_features_out (P, 4) and
    relations_out (R,) (float32).  Only pixels inside ``spans`` are read.
    """
    (
        run_start,
        run_stop,
        run_row,
        run_label,
        parent,
        component_size,
        row_first,
        label_row_offset,
        runs_by_label_row,
        fill,
        area,
        sum_col,
        sum_row,
        bbox,
        components,
    ) = workspace
    rows = image.shape[0]
    cols = image.shape[1]
    num_labels = num_nodes + 1
    for label in range(num_labels):
        area[label] = 0
        sum_col[label] = 0.0
        sum_row[label] = 0.0
        bbox[label, 0] = cols
        bbox[label, 1] = -1
        bbox[label, 2] = rows
        bbox[label, 3] = -1
        components[label] = 0

    # ---- runs + per-label sums + union with the previous row's runs ----------------
    flat = image.reshape(-1)
    words = flat[: (flat.size // 8) * 8].view(np.uint64)
    n_runs = 0
    for row in range(rows):
        row_first[row] = n_runs
        row_offset = row * cols
        for span in range(2):
            col = spans[row, span, 0]
            stop = spans[row, span, 1]
            while col < stop:
                label = image[row, col]
                end = (
                    _run_end(
                        flat,
                        words,
                        use_words,
                        row_offset + col + 1,
                        row_offset + stop,
                        label,
                    )
                    - row_offset
                )
                if label == 0:
                    col = end
                    continue
                start = col
                col = end
                run_start[n_runs] = start
                run_stop[n_runs] = col
                run_row[n_runs] = row
                run_label[n_runs] = label
                parent[n_runs] = n_runs
                n_runs += 1
                length = col - start
                area[label] += length
                sum_col[label] += 0.5 * (start + col - 1) * length
                sum_row[label] += row * length
                if start < bbox[label, 0]:
                    bbox[label, 0] = start
                if col - 1 > bbox[label, 1]:
                    bbox[label, 1] = col - 1
                if row < bbox[label, 2]:
                    bbox[label, 2] = row
                bbox[label, 3] = row
        if row > 0:
            # 8-connectivity: runs touch when their column ranges, widened by one,
            # overlap.  Both rows' runs are sorted by start.
            previous = row_first[row - 1]
            previous_end = row_first[row]
            for current in range(row_first[row], n_runs):
                while (
                    previous < previous_end and run_stop[previous] < run_start[current]
                ):
                    previous += 1
                k = previous
                while k < previous_end and run_start[k] <= run_stop[current]:
                    if run_label[k] == run_label[current]:
                        _union(parent, k, current)
                    k += 1
    row_first[rows] = n_runs

    # ---- components ---------------------------------------------------------------
    for k in range(n_runs):
        component_size[k] = 0
    for k in range(n_runs):
        component_size[_find(parent, k)] += run_stop[k] - run_start[k]
    min_component = params[PARAM_COMPONENT_MIN_PIXELS]
    for k in range(n_runs):
        if parent[k] == k and component_size[k] >= min_component:
            components[run_label[k]] += 1

    # ---- runs grouped by (label, row), row order kept (counting sort) --------------
    for key in range(num_labels * rows + 1):
        label_row_offset[key] = 0
    for k in range(n_runs):
        label_row_offset[run_label[k] * rows + run_row[k] + 1] += 1
    for key in range(num_labels * rows):
        label_row_offset[key + 1] += label_row_offset[key]
    for key in range(num_labels * rows):
        fill[key] = label_row_offset[key]
    for k in range(n_runs):
        key = run_label[k] * rows + run_row[k]
        runs_by_label_row[fill[key]] = k
        fill[key] += 1

    # ---- node presence + attributes ------------------------------------------------
    sector_pixels = params[PARAM_SECTOR_PIXELS]
    presence_min = params[PARAM_PRESENCE_MIN_PIXELS]
    for n in range(num_nodes):
        label = n + 1
        for k in range(attributes_out.shape[1]):
            attributes_out[n, k] = 0.0
        if area[label] == 0 or area[label] < presence_min:
            presence_out[n] = 0.0
            continue
        presence_out[n] = 1.0
        count = area[label]
        attributes_out[n, 0] = max(1, components[label])
        attributes_out[n, 1] = bbox[label, 0] / cols
        attributes_out[n, 2] = bbox[label, 2] / rows
        attributes_out[n, 3] = (bbox[label, 1] - bbox[label, 0] + 1) / cols
        attributes_out[n, 4] = (bbox[label, 3] - bbox[label, 2] + 1) / rows
        attributes_out[n, 5] = (sum_col[label] / count + 0.5) / cols
        attributes_out[n, 6] = (sum_row[label] / count + 0.5) / rows
        attributes_out[n, 7] = count / sector_pixels

    # ---- pair features (+ boundary distances for adjacency) ------------------------
    col_mm = params[PARAM_COL_PITCH_MM]
    row_mm = params[PARAM_ROW_PITCH_MM]
    width_mm = params[PARAM_IMAGE_WIDTH_MM]
    height_mm = params[PARAM_IMAGE_HEIGHT_MM]
    diagonal_mm = np.sqrt(width_mm * width_mm + height_mm * height_mm)
    adjacency_range = params[PARAM_ADJACENCY_RANGE_MM]
    # Slightly past the range, so "nothing closer" never equals a real distance.
    cutoff_sq = (adjacency_range * (1.0 + 1e-9)) ** 2
    num_pairs = pair_i.shape[0]
    boundary_mm = np.empty(num_pairs, np.float64)
    for p in range(num_pairs):
        i = pair_i[p]
        j = pair_j[p]
        for k in range(pair_features_out.shape[1]):
            pair_features_out[p, k] = 0.0
        boundary_mm[p] = np.inf
        if presence_out[i] == 0.0 or presence_out[j] == 0.0:
            continue
        du = attributes_out[j, 5] - attributes_out[i, 5]
        dv = attributes_out[j, 6] - attributes_out[i, 6]
        pair_features_out[p, 0] = du
        pair_features_out[p, 1] = dv
        pair_features_out[p, 2] = (
            np.sqrt((du * width_mm) ** 2 + (dv * height_mm) ** 2) / diagonal_mm
        )
        # Lower bound from the bboxes: skip pairs that cannot be within range.
        label_i = i + 1
        label_j = j + 1
        gap_cols = max(
            0, bbox[label_j, 0] - bbox[label_i, 1], bbox[label_i, 0] - bbox[label_j, 1]
        )
        gap_rows = max(
            0, bbox[label_j, 2] - bbox[label_i, 3], bbox[label_i, 2] - bbox[label_j, 3]
        )
        if (gap_cols * col_mm) ** 2 + (gap_rows * row_mm) ** 2 >= cutoff_sq:
            continue
        d_sq = _min_distance_sq(
            label_i,
            label_j,
            rows,
            bbox,
            label_row_offset,
            runs_by_label_row,
            run_start,
            run_stop,
            col_mm,
            row_mm,
            cutoff_sq,
        )
        if d_sq < cutoff_sq:
            distance = np.sqrt(d_sq)
            boundary_mm[p] = distance
            pair_features_out[p, 3] = max(0.0, 1.0 - distance / adjacency_range)

    # ---- relations -------------------------------------------------------------------
    adjacent_max = params[PARAM_ADJACENT_MAX_MM]
    left_margin = params[PARAM_LEFT_OF_MARGIN_MM]
    superficial_margin = params[PARAM_SUPERFICIAL_MARGIN_MM]
    n = num_nodes
    for r in range(triplet_subject.shape[0]):
        s = triplet_subject[r]
        o = triplet_object[r]
        predicate = triplet_predicate[r]
        relations_out[r] = 0.0
        if presence_out[s] == 0.0 or presence_out[o] == 0.0:
            continue
        if predicate == PREDICATE_ADJACENT_TO:
            a = min(s, o)
            b = max(s, o)
            # pair index of (a, b), a < b, in (0,1), (0,2), ... order
            p = a * n - a * (a + 1) // 2 + (b - a - 1)
            if boundary_mm[p] <= adjacent_max:
                relations_out[r] = 1.0
        elif predicate == PREDICATE_LEFT_OF:
            if (attributes_out[o, 5] - attributes_out[s, 5]) * width_mm > left_margin:
                relations_out[r] = 1.0
        elif predicate == PREDICATE_SUPERFICIAL_TO:
            if (
                attributes_out[o, 6] - attributes_out[s, 6]
            ) * height_mm > superficial_margin:
                relations_out[r] = 1.0


@njit(cache=True, nogil=True)
def graphs_from_images(
    images,
    use_words,
    spans,
    num_nodes,
    params,
    pair_i,
    pair_j,
    triplet_subject,
    triplet_predicate,
    triplet_object,
    presence,
    attributes,
    pair_features,
    relations,
):
    """Batched :func:`graph_from_image` over images (n, rows, cols)."""
    workspace = new_workspace(images.shape[1], images.shape[2], num_nodes + 1)
    for k in range(images.shape[0]):
        graph_from_image(
            images[k],
            use_words,
            spans,
            num_nodes,
            params,
            pair_i,
            pair_j,
            triplet_subject,
            triplet_predicate,
            triplet_object,
            workspace,
            presence[k],
            attributes[k],
            pair_features[k],
            relations[k],
        )


@njit(cache=True, nogil=True)
def graphs_at_poses(
    labels,
    table,
    voxel_from_P,
    spans,
    grid,
    images,
    keep_images,
    use_words,
    num_nodes,
    params,
    pair_i,
    pair_j,
    triplet_subject,
    triplet_predicate,
    triplet_object,
    presence,
    attributes,
    pair_features,
    relations,
):
    """Slice + extract for poses voxel_from_P (n, 3, 4).  ``images`` is (n, rows,
    cols) when ``keep_images`` else a (1, rows, cols) scratch image."""
    workspace = new_workspace(images.shape[1], images.shape[2], num_nodes + 1)
    for k in range(voxel_from_P.shape[0]):
        slot = k if keep_images else 0
        gather_sector_image(labels, table, voxel_from_P[k], spans, grid, images[slot])
        graph_from_image(
            images[slot],
            use_words,
            spans,
            num_nodes,
            params,
            pair_i,
            pair_j,
            triplet_subject,
            triplet_predicate,
            triplet_object,
            workspace,
            presence[k],
            attributes[k],
            pair_features[k],
            relations[k],
        )
