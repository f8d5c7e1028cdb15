"""The batched Kalman bank equals one filterpy KalmanFilter per track; assignment; IoU."""

from __future__ import annotations

import numpy as np
import pytest

from tracking import Sort
from tracking.assignment import SOLVERS, associate, solve_assignment
from common.boxes import iou_matrix, xyxy_to_z, z_to_xyxy
from tracking.kalman import FilterpyBoxFilters, VectorisedBoxFilters, box_model


def _random_z(rng, n):
    return np.column_stack([rng.uniform(0, 600, n), rng.uniform(0, 400, n),
                            rng.uniform(500, 20000, n), rng.uniform(0.3, 2.0, n)])


def test_vectorised_bank_matches_filterpy_filters():
    rng = np.random.default_rng(0)
    model = box_model()
    banks = [VectorisedBoxFilters(model), FilterpyBoxFilters(model)]
    for bank in banks:
        bank.add(_random_z(np.random.default_rng(1), 6))
    for step in range(25):
        rows = np.sort(rng.choice(6, size=int(rng.integers(0, 7)), replace=False))
        z = _random_z(rng, len(rows))
        for bank in banks:
            bank.predict()
            bank.update(rows, z)
        if step == 10:
            for bank in banks:
                bank.keep(np.array([True, False, True, True, False, True]))
                bank.add(_random_z(np.random.default_rng(2), 2))
    v, f = banks
    assert len(v) == len(f) == 6
    np.testing.assert_allclose(v.x, f.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(v.P, f.P, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(v.P, v.P.transpose(0, 2, 1), atol=1e-9)  # stays symmetric


def test_area_guard_keeps_predicted_area_positive():
    bank = VectorisedBoxFilters(box_model())
    bank.add(np.array([[100.0, 100.0, 400.0, 1.0]]))
    bank.x[0, 6] = -1000.0  # shrinking faster than the area allows
    bank.predict()
    assert bank.x[0, 2] > 0 and bank.x[0, 6] == 0.0


def test_trackers_with_both_banks_give_identical_tracks():
    rng = np.random.default_rng(3)
    starts = rng.uniform(0, 500, (8, 2))
    vel = rng.uniform(-4, 4, (8, 2))
    frames = []
    for t in range(40):
        seen = rng.random(8) > 0.15
        xy = starts + vel * t + rng.normal(0, 1.0, (8, 2))
        frames.append(np.array([[x, y, x + 40, y + 70, 0.9, i % 2] for i, (x, y) in enumerate(xy) if seen[i]]).reshape(-1, 6))
    a, b = Sort(kalman="vectorised"), Sort(kalman="filterpy")
    n = 0
    for f in frames:
        ra, rb = a.update(f), b.update(f)
        np.testing.assert_allclose(ra.tracks, rb.tracks, rtol=1e-9, atol=1e-7)
        np.testing.assert_array_equal(ra.coasting, rb.coasting)
        n += len(ra)
    assert n > 200


def test_box_conversion_round_trip():
    boxes = np.array([[10.0, 20.0, 50.0, 100.0], [0.5, 0.5, 1.5, 3.5]])
    z = xyxy_to_z(boxes)
    np.testing.assert_allclose(z[0], [30.0, 60.0, 3200.0, 0.5])
    np.testing.assert_allclose(z_to_xyxy(z), boxes)
    assert np.isfinite(z_to_xyxy(np.array([[5.0, 5.0, -3.0, 0.0]]))).all()


def test_iou_matrix_known_values():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0], [0.0, 0.0, 5.0, 5.0]])
    np.testing.assert_allclose(iou_matrix(a, b), [[1.0, 50 / 150, 0.0, 0.25]])
    assert iou_matrix(a, np.zeros((0, 4))).shape == (1, 0)


@pytest.mark.parametrize("solver", SOLVERS)
def test_solvers_find_the_optimum(solver):
    rng = np.random.default_rng(4)
    for shape in [(5, 5), (3, 7), (7, 3), (1, 1), (0, 4)]:
        cost = rng.random(shape)
        rows, cols = solve_assignment(cost, solver=solver)
        r_ref, c_ref = solve_assignment(cost, solver="scipy")
        assert cost[rows, cols].sum() == pytest.approx(cost[r_ref, c_ref].sum())
        assert len(rows) == min(shape)


def test_associate_rejects_low_iou_and_other_classes():
    dets = np.array([[0.0, 0.0, 10.0, 10.0], [100.0, 0.0, 110.0, 10.0], [200.0, 0.0, 210.0, 10.0]])
    tracks = np.array([[1.0, 0.0, 11.0, 10.0], [106.0, 0.0, 116.0, 10.0], [200.0, 0.0, 210.0, 10.0]])
    d, t = associate(dets, np.array([0, 0, 0]), tracks, np.array([0, 0, 1]), 0.3)
    # pair 1 has IoU 4/16 = 0.25 < 0.3; pair 2 is a perfect overlap of different classes.
    assert d.tolist() == [0] and t.tolist() == [0]
    with pytest.raises(ValueError, match="solver"):
        solve_assignment(np.ones((2, 2)), solver="hungarian")
