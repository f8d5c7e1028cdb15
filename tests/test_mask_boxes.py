"""Boxes of masks and label images, and COCO RLE of a mask from its column band."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.mask_boxes import box_to_coco, label_boxes, masks_in_boxes, tight_box
from common.rle import encode_rle


@settings(max_examples=300, deadline=None)
@given(arrays(np.bool_, st.tuples(st.integers(1, 30), st.integers(1, 30))), st.integers(0, 3), st.integers(0, 3))
def test_rle_from_a_column_band_is_the_whole_masks_rle(mask, pad_left, pad_right):
    box = tight_box(mask)
    if box is None:
        columns = (0, mask.shape[1])
    else:
        columns = (max(0, box[1].start - pad_left), min(mask.shape[1], box[1].stop + pad_right))
    assert encode_rle(mask, columns) == encode_rle(mask)
    assert encode_rle(np.asfortranarray(mask), columns) == encode_rle(mask)


@settings(max_examples=200, deadline=None)
@given(arrays(np.int32, st.tuples(st.integers(1, 25), st.integers(1, 25)), elements=st.integers(-3, 6)))
def test_label_boxes_and_masks_in_boxes_equal_the_whole_image_comparison(labels):
    boxes = label_boxes(labels)
    assert set(boxes) == {int(v) for v in np.unique(labels) if v > 0}
    masks = masks_in_boxes(labels, range(1, 8), boxes)
    for i in range(1, 8):
        want = labels == i
        assert np.array_equal(masks[i], want) and masks[i].flags.f_contiguous
        assert boxes.get(i) == tight_box(want)
        ys, xs = np.nonzero(want)
        assert box_to_coco(tight_box(want)) == ([float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1),
                                                 float(ys.max() - ys.min() + 1)] if len(xs) else [0.0, 0.0, 0.0, 0.0])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6))
def test_pasted_binary_masks_are_torchvisions_paste_thresholded(seed, n):
    # the segmenter's own paste (one bool array, box regions only) gives the pixels of
    # torchvision's paste_masks_in_image >= threshold; boxes inside the image as the detector's
    # are, reaching its edges (the expanded box then crosses them; torchvision itself fails on
    # a box wholly outside)
    import torch
    from torchvision.models.detection.roi_heads import paste_masks_in_image

    from vision.segmenter import _paste_binary

    rng = np.random.default_rng(seed)
    H, W = int(rng.integers(8, 60)), int(rng.integers(8, 60))
    probs = torch.from_numpy(rng.random((n, 1, 28, 28)).astype(np.float32))
    x0, y0 = rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)
    x1, y1 = np.minimum(x0 + rng.uniform(0, 30, n), W - 1), np.minimum(y0 + rng.uniform(0, 30, n), H - 1)
    boxes = torch.from_numpy(np.stack([x0, y0, x1, y1], 1).astype(np.float32))
    want = paste_masks_in_image(probs, boxes, (H, W))[:, 0].numpy() >= 0.5
    got = _paste_binary(probs, boxes, (H, W), 0.5)
    assert got.dtype == bool and got.shape == (n, H, W)
    assert np.array_equal(got, want)
