"""Depth-hole filling inside a dilated object mask."""

from __future__ import annotations

import numpy as np
import pytest

from vision.depth_fill import FILL_METHODS, DepthFillError, dilate_mask, fill_depth_holes


def plane_scene(seed=0):
    """A tilted plane 0.40-0.43 m, an object mask (disc) with 40 % of its depth knocked out."""
    H, W = 60, 80
    v, u = np.mgrid[0:H, 0:W]
    truth = (0.40 + 0.0005 * u + 0.0002 * v).astype(np.float32)
    mask = (u - 40) ** 2 + (v - 30) ** 2 <= 12 ** 2
    rng = np.random.default_rng(seed)
    depth = truth.copy()
    depth[rng.random((H, W)) < 0.4] = 0.0
    return depth, mask, truth


@pytest.mark.parametrize("method", FILL_METHODS)
def test_fills_holes_inside_the_dilated_mask_only(method):
    depth, mask, truth = plane_scene()
    res = fill_depth_holes(depth, mask, kernel=7, method=method)
    assert res.depth.dtype == np.float32 and res.depth.shape == depth.shape
    assert np.array_equal(res.region, dilate_mask(mask, 7))
    assert res.region.sum() > mask.sum()
    outside = ~res.region
    assert np.array_equal(res.depth[outside], depth[outside])       # nothing outside changes
    assert np.all(res.depth[res.region] > 0)                          # every hole inside is filled
    assert res.filled.sum() == np.count_nonzero((depth == 0) & res.region)
    err = np.abs(res.depth[res.filled] - truth[res.filled])
    assert err.max() < 0.004 and np.median(err) < 0.0015               # neighbours of a smooth plane
    assert 0.5 < res.valid_before < 0.7 and res.valid_after == 1.0
    assert res.valid_after_mask == 1.0 and res.valid_before_mask < 0.7
    assert np.all(depth[~res.filled] == res.depth[~res.filled])       # valid readings untouched


def test_kernel_zero_fills_inside_the_mask_and_max_distance_limits():
    depth, mask, _ = plane_scene(1)
    res = fill_depth_holes(depth, mask, kernel=0)
    assert np.array_equal(res.region, mask)
    depth2 = depth.copy()
    depth2[20:40, 30:50] = 0.0                                         # a 20x20 hole in the middle
    lim = fill_depth_holes(depth2, mask, kernel=3, max_distance_px=3)
    assert lim.depth[30, 40] == 0.0                                    # 10 px from any reading: left alone
    assert lim.valid_after < 1.0 and lim.valid_after > lim.valid_before


def test_no_sources_and_empty_mask_change_nothing():
    depth, mask, _ = plane_scene()
    empty = fill_depth_holes(depth, np.zeros_like(mask))
    assert empty.valid_before == 0.0 and empty.valid_after == 0.0 and empty.filled_pixels == 0
    dead = np.zeros_like(depth)
    res = fill_depth_holes(dead, mask)
    assert res.filled_pixels == 0 and res.valid_after == 0.0 and not res.depth.any()


def test_nan_is_invalid_and_bad_input_raises():
    depth, mask, _ = plane_scene()
    depth[30, 40] = np.nan
    res = fill_depth_holes(depth, mask)
    assert np.isfinite(res.depth).all() and res.depth[30, 40] > 0
    with pytest.raises(DepthFillError, match="does not match"):
        fill_depth_holes(depth, mask[:-1])
    with pytest.raises(DepthFillError, match="float metres"):
        fill_depth_holes((np.nan_to_num(depth) * 1000).astype(np.uint16), mask)
    with pytest.raises(DepthFillError, match="method"):
        fill_depth_holes(depth, mask, method="magic")
    with pytest.raises(DepthFillError, match="kernel"):
        dilate_mask(mask, -1)
