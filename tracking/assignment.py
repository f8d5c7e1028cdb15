"""Detection-to-track association: class-gated IoU and an optimal (Hungarian-type) assignment.

``lap.lapjv`` is used when the ``lap`` package is installed; otherwise scipy's
``linear_sum_assignment``. Both find a maximum-IoU one-to-one assignment; pairs below the IoU
threshold are then rejected, as in the SORT paper.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

try:  # optional speed-up; the scipy solver gives the same optimum
    import lap as _lap
except ImportError:  # pragma: no cover - depends on the environment
    _lap = None

from common.boxes import iou_matrix

SOLVERS = ("lap", "scipy") if _lap is not None else ("scipy",)


def solve_assignment(cost: np.ndarray, *, solver: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost one-to-one assignment of rows to columns.

    Args:
        cost: float (A, B) cost matrix, finite.
        solver: "lap" or "scipy"; None picks lap when installed.

    Returns:
        ``(rows, cols)``: int64 (K,) each, K = min(A, B), pairs sorted by row.
    """
    solver = solver or SOLVERS[0]
    if solver not in SOLVERS:
        raise ValueError(f"unknown or unavailable assignment solver {solver!r}; available: {SOLVERS}")
    if cost.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if solver == "lap":
        _, x, _ = _lap.lapjv(cost, extend_cost=True)
        rows = np.flatnonzero(x >= 0)
        return rows.astype(np.int64), x[rows].astype(np.int64)
    rows, cols = linear_sum_assignment(cost)
    return rows.astype(np.int64), cols.astype(np.int64)


def associate(
    det_boxes: np.ndarray,
    det_classes: np.ndarray,
    track_boxes: np.ndarray,
    track_classes: np.ndarray,
    iou_threshold: float,
    *,
    solver: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match detections to predicted track boxes of the same class.

    Args:
        det_boxes: float (N, 4) ``[x1, y1, x2, y2]`` detections.
        det_classes: float or int (N,) class of each detection.
        track_boxes: float (T, 4) predicted track boxes.
        track_classes: (T,) class of each track.
        iou_threshold: a pair is accepted only with IoU >= this value (0-1).
        solver: see :func:`solve_assignment`.

    Returns:
        ``(det_idx, track_idx)``: int64 (K,) each, the accepted pairs sorted by detection.
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(det_boxes) == 0 or len(track_boxes) == 0:
        return empty, empty
    iou = iou_matrix(det_boxes, track_boxes)
    iou[det_classes[:, None] != track_classes[None, :]] = 0.0  # never match across classes
    rows, cols = solve_assignment(-iou, solver=solver)
    ok = iou[rows, cols] >= iou_threshold
    # A zero-IoU pair is never a match, even with iou_threshold = 0.
    ok &= iou[rows, cols] > 0
    return rows[ok], cols[ok]
