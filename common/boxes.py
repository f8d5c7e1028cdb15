"""Box geometry shared by vision, tracking and evaluation: validation, IoU, and SORT's box <-> measurement conversion.

All boxes are pixel coordinates ``[x1, y1, x2, y2]`` (top-left, bottom-right corners, OpenCV
pixel convention). Arrays are float64 unless stated otherwise.
"""

from __future__ import annotations

import numpy as np

#: Columns of a detection row: ``[x1, y1, x2, y2, score, class]``.
DET_COLUMNS = 6

# Smallest area (px^2) and aspect ratio a state may be turned back into a box with. A Kalman
# prediction can drift an area towards zero; clamping keeps the box finite instead of NaN.
_MIN_AREA = 1e-6
_MIN_RATIO = 1e-6


def check_detections(dets: object) -> tuple[np.ndarray, np.ndarray]:
    """Check one frame of detections and say which rows are valid.

    Args:
        dets: array (N, 6) ``[x1, y1, x2, y2, score, class]``, any real float or integer dtype;
            N may be 0.

    Returns:
        ``(dets, row_ok)``: the detections as float64 (N, 6) (a copy, never a view of the
        caller's array) and a bool (N,) mask of the rows that are finite, have positive width
        and height, and an integer-valued non-negative class.

    Raises:
        ValueError: ``dets`` is not a numeric array of shape (N, 6) (naming the shape/dtype).
    """
    if not isinstance(dets, np.ndarray):
        raise ValueError(f"detections must be a numpy array of shape (N, 6), got {type(dets).__name__}")
    if dets.dtype == np.bool_ or not (np.issubdtype(dets.dtype, np.floating) or np.issubdtype(dets.dtype, np.integer)):
        raise ValueError(f"detections must have a real float or integer dtype, got {dets.dtype}")
    if dets.ndim != 2 or dets.shape[1] != DET_COLUMNS:
        raise ValueError(
            f"detections must have shape (N, 6) [x1, y1, x2, y2, score, class], got {dets.shape}"
            + (" (pass np.empty((0, 6)) for a frame without detections)" if dets.size == 0 else "")
        )
    out = np.array(dets, dtype=np.float64, copy=True)
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(out).all(axis=1) & (out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1])
              & (out[:, 5] >= 0) & (out[:, 5] == np.round(out[:, 5])))
    return out, ok


def row_problems(dets: np.ndarray) -> np.ndarray:
    """A short description of what is wrong with each row ("" when the row is valid).

    Args:
        dets: float64 (N, 6) detections.

    Returns:
        object array (N,) of str.
    """
    problems = np.full(len(dets), "", dtype=object)
    if len(dets) == 0:
        return problems
    finite = np.isfinite(dets).all(axis=1)
    with np.errstate(invalid="ignore"):
        width_ok = dets[:, 2] > dets[:, 0]
        height_ok = dets[:, 3] > dets[:, 1]
        cls = dets[:, 5]
        cls_ok = (cls >= 0) & (cls == np.round(cls))
    problems[~cls_ok] = "class must be a non-negative integer"
    problems[~height_ok] = "non-positive height (y2 <= y1)"
    problems[~width_ok] = "non-positive width (x2 <= x1)"
    problems[~finite] = "NaN or infinite value"
    return problems


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of every box in ``a`` with every box in ``b``.

    Args:
        a: float (A, 4) ``[x1, y1, x2, y2]`` boxes, positive size.
        b: float (B, 4) boxes.

    Returns:
        float64 (A, B) IoU in [0, 1].
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ix1 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy1 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix2 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix2 - ix1, 0.0, None) * np.clip(iy2 - iy1, 0.0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def xywh_to_xyxy(boxes) -> np.ndarray:
    """COCO / MOTChallenge ``[x, y, w, h]`` (N, 4) to ``[x1, y1, x2, y2]`` float64 (N, 4)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)


def xyxy_to_z(boxes: np.ndarray) -> np.ndarray:
    """Boxes to SORT's measurement ``[u, v, s, r]``.

    Args:
        boxes: float (N, 4) ``[x1, y1, x2, y2]`` pixels.

    Returns:
        float64 (N, 4): centre ``u, v`` (px), area ``s = w * h`` (px^2), aspect ``r = w / h``.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    return np.stack([boxes[:, 0] + w / 2, boxes[:, 1] + h / 2, w * h, w / h], axis=1)


def z_to_xyxy(z: np.ndarray) -> np.ndarray:
    """SORT's ``[u, v, s, r, ...]`` (first four columns used) back to ``[x1, y1, x2, y2]``.

    Args:
        z: float (N, >=4) centre (px), area (px^2), aspect ratio (w / h).

    Returns:
        float64 (N, 4) boxes; area and ratio are clamped to tiny positive values first so a
        degenerate state still gives a finite box.
    """
    z = np.asarray(z, dtype=np.float64)
    s = np.maximum(z[:, 2], _MIN_AREA)
    r = np.maximum(z[:, 3], _MIN_RATIO)
    w = np.sqrt(s * r)
    h = s / w
    return np.stack([z[:, 0] - w / 2, z[:, 1] - h / 2, z[:, 0] + w / 2, z[:, 1] + h / 2], axis=1)
