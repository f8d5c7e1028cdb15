"""Tight boxes of masks and label images, and masks built inside them.

Ground truth for a 640x480 frame has ~40 instance masks, most a few hundred pixels; comparing,
counting and encoding each over the whole image costs more than rendering it. One pass over the
label image (scipy.ndimage.find_objects) gives every instance's box, and the rest works inside it.
"""

from __future__ import annotations

import numpy as np


def tight_box(mask: np.ndarray) -> tuple[slice, slice] | None:
    """(rows, columns) slices of the smallest box holding every True pixel of ``mask``; None if empty."""
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    if len(xs) == 0:
        return None
    return slice(int(ys[0]), int(ys[-1]) + 1), slice(int(xs[0]), int(xs[-1]) + 1)


def box_to_coco(box: tuple[slice, slice] | None) -> list[float]:
    """COCO box [x, y, w, h] in pixels (pixel edges) of a tight box; [0, 0, 0, 0] for None."""
    if box is None:
        return [0.0, 0.0, 0.0, 0.0]
    rows, cols = box
    return [float(cols.start), float(rows.start), float(cols.stop - cols.start), float(rows.stop - rows.start)]


def label_boxes(labels: np.ndarray) -> dict[int, tuple[slice, slice]]:
    """Tight (rows, columns) box of every positive label value present in an int (H, W) label
    image, in one pass (scipy.ndimage.find_objects)."""
    from scipy import ndimage

    found = ndimage.find_objects(np.maximum(labels, 0))
    return {k + 1: sl for k, sl in enumerate(found) if sl is not None}


def masks_in_boxes(labels: np.ndarray, ids, boxes: dict[int, tuple[slice, slice]]) -> dict[int, np.ndarray]:
    """``labels == i`` for each ``i`` of ``ids`` as Fortran-ordered bool (H, W) masks (ready for
    pycocotools), compared only inside its box from :func:`label_boxes` (all False elsewhere)."""
    out = {}
    for i in ids:
        mask = np.zeros(labels.shape, dtype=bool, order="F")
        box = boxes.get(i)
        if box is not None:
            mask[box] = labels[box] == i
        out[i] = mask
    return out
