"""vision/filters: each stage removes what it should and reports it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vision.detections import Detections
from vision.filters import FilterConfig, apply_filters as _apply_filters, board_roi


def apply_filters(rows, **kw):
    """The filters on (N, 6) rows (the tests' form), through the Detections record."""
    return _apply_filters(Detections.from_rows(rows), **kw)


def _grid_poles(score=0.9):
    rows = []
    for gx in (100, 140, 400, 440):
        for gy in (100, 150, 200):
            rows.append([gx - 4, gy - 8, gx + 4, gy + 8, score, 1])
    return np.array(rows, float)


def test_yaml_holds_the_defaults():
    assert FilterConfig.load() == FilterConfig()


def test_roi_is_spanned_by_the_poles_and_ignores_an_isolated_one():
    poles = _grid_poles()
    far = np.array([[900, 700, 908, 716, 0.95, 1]])
    roi = board_roi(np.vstack([poles, far]), FilterConfig(roi_margin=0.0))
    np.testing.assert_allclose(roi, [100, 100, 440, 200])


def test_planted_false_positive_outside_the_roi_is_removed_by_the_area_filter():
    peg_inside = [[110, 110, 130, 130, 0.9, 0]]
    peg_outside = [[600, 400, 620, 420, 0.9, 0]]
    tool_outside = [[600, 0, 700, 300, 0.9, 2]]
    dets = np.vstack([_grid_poles(), peg_inside, peg_outside, tool_outside])
    kept, reports, roi = apply_filters(dets)
    assert roi is not None
    area = reports[1]
    assert area.name == "area" and area.removed == {"peg": 1, "pole": 0, "tool": 0}
    assert list(area.removed_index) == [13]
    assert len(kept) == len(dets) - 1       # the tool may come from outside the board


def test_sliver_is_removed_by_the_shape_filter_and_low_scores_by_the_score_filter():
    square = [120, 120, 140, 140, 0.9, 0]
    sliver = [120, 160, 160, 168, 0.9, 0]     # w/h = 5
    weak = [130, 130, 150, 150, 0.1, 0]
    dets = np.vstack([_grid_poles(), [square, sliver, weak]])
    kept, reports, _ = apply_filters(dets)
    by = {r.name: r for r in reports}
    assert by["score"].removed["peg"] == 1 and list(by["score"].removed_index) == [14]
    assert by["shape"].removed["peg"] == 1 and list(by["shape"].removed_index) == [13]
    assert len(kept) == 13


def test_too_few_poles_means_no_roi_and_no_area_removal():
    dets = np.array([[600, 400, 620, 420, 0.9, 0], [100, 100, 108, 116, 0.9, 1]])
    kept, reports, roi = apply_filters(dets)
    assert roi is None and reports[1].removed == {"peg": 0, "pole": 0, "tool": 0} and len(kept) == 2


def test_empty_and_bad_input():
    kept, reports, roi = apply_filters(np.zeros((0, 6)))
    assert len(kept) == 0 and all(sum(r.removed.values()) == 0 for r in reports)
    with pytest.raises(ValueError, match="Detections record"):
        _apply_filters(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="as many boxes"):
        Detections(np.zeros((3, 4)), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        apply_filters(np.array([[0, 0, 1, np.nan, 0.5, 0]]))
    with pytest.raises(ValueError, match="unknown filter stage"):
        apply_filters(np.zeros((0, 6)), stages=("blur",))


def test_roi_accumulates_over_a_sequence():
    from vision.filters import RoiAccumulator

    acc = RoiAccumulator(FilterConfig(roi_margin=0.0))
    left = _grid_poles()[:6]        # a frame that sees only the left group
    right = _grid_poles()[6:]       # and one that sees only the right group
    np.testing.assert_allclose(acc.update(left), [100, 100, 140, 200])
    np.testing.assert_allclose(acc.update(right), [100, 100, 440, 200])
    assert acc.update(np.zeros((0, 6))) is not None      # a frame with no poles keeps the ROI
    acc.reset()
    assert acc.roi is None


def test_a_second_box_on_one_pole_is_removed_by_the_overlap_filter_and_overlapping_pegs_and_tools_are_kept():
    pole = [96, 92, 104, 108, 0.9, 1]              # _grid_poles' first pole, again
    pole_twice = [97, 95, 105, 111, 0.6, 1]        # IoU ~0.6 with it, lower score
    peg = [200, 200, 240, 240, 0.8, 0]
    peg_over = [205, 200, 245, 240, 0.85, 0]       # IoU ~0.78: a carried ring over a seated one
    tool = [150, 150, 170, 170, 0.9, 2]
    tool_crossing = [152, 150, 172, 170, 0.8, 2]   # two jaws crossing
    dets = np.vstack([_grid_poles(), [pole, pole_twice, peg, peg_over, tool, tool_crossing]])
    kept, reports, _ = apply_filters(dets)
    overlap = {r.name: r for r in reports}["overlap"]
    assert overlap.removed == {"peg": 0, "pole": 2, "tool": 0}
    # the grid's own first pole scores 0.9 like `pole` (earlier in the input: it stays); both others go
    assert sorted(overlap.removed_index) == [12, 13]
    assert len(kept) == len(dets) - 2
    # a class made exclusive keeps its higher-scoring box only
    exclusive_pegs = FilterConfig(peg=dataclasses.replace(FilterConfig().peg, exclusive=True))
    overlap = {r.name: r for r in _apply_filters(Detections.from_rows(dets), exclusive_pegs).reports}["overlap"]
    assert overlap.removed["peg"] == 1 and 14 in overlap.removed_index


def test_the_overlap_filter_is_greedy_by_score_and_its_threshold_is_checked():
    from vision.filters import overlap_filter

    a = [0, 0, 10, 10, 0.9, 1]
    b = [5, 0, 15, 10, 0.8, 1]      # IoU 1/3 with a: removed
    c = [10, 0, 20, 10, 0.7, 1]     # IoU 1/3 with b, none with a: kept, since b went first
    other_class = [0, 0, 10, 10, 0.5, 0]
    drop = overlap_filter(np.array([c, a, b, other_class], float), FilterConfig())
    assert drop.tolist() == [False, False, True, False]
    assert not overlap_filter(np.array([a, b], float), FilterConfig(exclusive_iou=0.5)).any()
    with pytest.raises(ValueError, match="exclusive_iou"):
        FilterConfig(exclusive_iou=0.0)
