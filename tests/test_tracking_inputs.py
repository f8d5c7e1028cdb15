"""Bad input to Sort.update: a ValueError naming the problem, and no change to the tracker."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from tracking import Sort

GOOD = np.array([[10.0, 10.0, 50.0, 70.0, 0.9, 0.0], [200.0, 40.0, 240.0, 100.0, 0.8, 1.0]])


def _with(row: int, col: int, value: float) -> np.ndarray:
    d = GOOD.copy()
    d[row, col] = value
    return d


BAD_ROWS = {
    "nan": (_with(1, 0, np.nan), "NaN or infinite"),
    "inf": (_with(0, 3, np.inf), "NaN or infinite"),
    "nan score": (_with(0, 4, np.nan), "NaN or infinite"),
    "negative width": (_with(1, 2, 150.0), "non-positive width"),
    "zero height": (_with(0, 3, 10.0), "non-positive height"),
    "negative class": (_with(0, 5, -1.0), "class must be a non-negative integer"),
    "fractional class": (_with(1, 5, 0.5), "class must be a non-negative integer"),
}

BAD_ARRAYS = {
    "five columns": (GOOD[:, :5], r"shape \(N, 6\).*\(2, 5\)"),
    "1-d": (GOOD[0], r"shape \(N, 6\).*\(6,\)"),
    "3-d": (GOOD[None], r"shape \(N, 6\)"),
    "old empty": (np.empty((0, 5)), r"np.empty\(\(0, 6\)\)"),
    "list": (GOOD.tolist(), "numpy array.*list"),
    "None": (None, "numpy array.*NoneType"),
    "object": (GOOD.astype(object), "dtype.*object"),
    "bool": (GOOD.astype(bool), "dtype.*bool"),
    "complex": (GOOD.astype(complex), "dtype.*complex"),
    "string": (GOOD.astype(str), "dtype"),
}


def _warm_tracker(**kw) -> Sort:
    tracker = Sort(max_age=3, min_hits=1, **kw)
    for t in range(6):
        tracker.update(GOOD + [t, 0, t, 0, 0, 0])
    return tracker


def _state(tracker: Sort) -> dict:
    return copy.deepcopy({k: v for k, v in vars(tracker).items() if k not in ("_filters", "_model")}) | {
        "x": tracker._filters.x.copy(), "P": tracker._filters.P.copy()}


def _assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k] == b[k], k


@pytest.mark.parametrize("name", list(BAD_ROWS) + list(BAD_ARRAYS))
def test_bad_input_raises_and_leaves_state_unchanged(name):
    dets, message = (BAD_ROWS | BAD_ARRAYS)[name]
    tracker = _warm_tracker()
    control = _warm_tracker()
    before = _state(tracker)
    with pytest.raises(ValueError, match=message):
        tracker.update(dets)
    _assert_same_state(before, _state(tracker))
    # And it goes on exactly like a tracker that never saw the bad frame.
    for t in range(6, 10):
        a = tracker.update(GOOD + [t, 0, t, 0, 0, 0])
        b = control.update(GOOD + [t, 0, t, 0, 0, 0])
        np.testing.assert_array_equal(a.tracks, b.tracks)
        np.testing.assert_array_equal(a.presence, b.presence)


@pytest.mark.parametrize("name", list(BAD_ROWS))
def test_bad_row_message_names_the_row(name):
    dets, _ = BAD_ROWS[name]
    bad_row = int(np.flatnonzero(~(dets == GOOD).all(axis=1) | np.isnan(dets).any(axis=1))[0])
    with pytest.raises(ValueError, match=f"detection row {bad_row} is invalid"):
        Sort().update(dets)


def test_caller_array_is_not_modified_or_aliased():
    dets = GOOD.copy()
    tracker = Sort(min_hits=1, presence=False)
    tracker.update(dets)
    dets[:] = -5  # mutating the caller's array afterwards must not reach the tracker
    out = tracker.update(GOOD)
    assert len(out) == 2
    np.testing.assert_array_equal(dets, -5)


def test_drop_mode_skips_and_counts_bad_rows_keeping_input_row_indices():
    tracker = Sort(on_invalid="drop", min_hits=1, presence=False)
    dets = np.vstack([_with(0, 0, np.nan)[0], GOOD[1], _with(0, 2, 0.0)[0]])
    out = tracker.update(dets)
    assert tracker.dropped_rows == 2
    assert out.det_index.tolist() == [1]  # the index of the row in the caller's array
    np.testing.assert_allclose(out.boxes[0], GOOD[1, :4])
    # Wrong shapes are never "dropped": there are no rows to drop.
    with pytest.raises(ValueError, match="shape"):
        tracker.update(GOOD[:, :4])
    tracker.reset()
    assert tracker.dropped_rows == 0


def test_fast_row_check_agrees_with_row_problems():
    from common.boxes import check_detections, row_problems

    rng = np.random.default_rng(0)
    d = rng.uniform(-5, 5, (500, 6))
    d[rng.random((500, 6)) < 0.05] = np.nan
    d[rng.random((500, 6)) < 0.05] = np.inf
    d[:, 5] = rng.integers(-1, 3, 500) + (rng.random(500) < 0.1) * 0.5
    checked, ok = check_detections(d)
    assert 0 < ok.sum() < 500
    np.testing.assert_array_equal(ok, row_problems(checked) == "")
