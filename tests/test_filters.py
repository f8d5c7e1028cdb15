"""vision/filters: each stage removes what it should and reports it."""

from __future__ import annotations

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
