"""The record that carries one image's detections from the detector and the segmenter through
the filters to the tracker and the evaluations.

Class ids index :data:`common.classes.CATEGORIES` (0 peg, 1 pole, 2 tool tip). The tracker
(``tracking/``, a layer below) and the MOTChallenge files take the (N, 6) row form
:meth:`Detections.rows` gives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.boxes import iou_matrix


@dataclass(frozen=True)
class Detections:
    """Detections of one image.

    Attributes:
        boxes: (N, 4) float32 ``[x1, y1, x2, y2]`` in pixels of the input image.
        scores: (N,) float32 in [0, 1].
        classes: (N,) int64 class ids.
        masks: (N, H, W) bool instance masks (the segmenter), or None (the detector).
    """

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    masks: np.ndarray | None = None

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 4)
        scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
        classes = np.asarray(self.classes).reshape(-1).astype(np.int64)
        if not len(boxes) == len(scores) == len(classes):
            raise ValueError(f"detections need as many boxes, scores and classes, got {len(boxes)}, "
                             f"{len(scores)} and {len(classes)}")
        if self.masks is not None:
            masks = np.asarray(self.masks, dtype=bool)
            if masks.ndim != 3 or len(masks) != len(boxes):
                raise ValueError(f"masks must be (N, H, W) with N = {len(boxes)}, got shape {masks.shape}")
            object.__setattr__(self, "masks", masks)
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "classes", classes)

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0))

    @classmethod
    def from_rows(cls, rows: np.ndarray) -> "Detections":
        """From (N, 6) ``[x1, y1, x2, y2, score, class]`` rows (MOTChallenge-style detections)."""
        r = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
        return cls(r[:, :4], r[:, 4], np.round(r[:, 5]))

    def rows(self) -> np.ndarray:
        """(N, 6) float32 ``[x1, y1, x2, y2, score, class]``: the tracker's input form."""
        return np.column_stack([self.boxes, self.scores, self.classes.astype(np.float32)]).astype(np.float32)

    def __len__(self) -> int:
        return len(self.scores)

    def select(self, keep: np.ndarray) -> "Detections":
        """The detections at ``keep`` (a bool mask or indices), in that order."""
        return Detections(self.boxes[keep], self.scores[keep], self.classes[keep],
                          None if self.masks is None else self.masks[keep])

    def owners(self, dets: "Detections", min_iou: float = 0.3) -> np.ndarray:
        """int (M,): the detection of ``self`` paired with each of ``dets``, or -1.

        Same class only, one to one, best box IoU first; pairs under ``min_iou`` are left out
        (how the segmenter's instances give the detector's boxes their masks).
        """
        owner = np.full(len(dets), -1)
        if len(dets) == 0 or len(self) == 0:
            return owner
        iou = iou_matrix(dets.boxes.astype(np.float64), self.boxes)
        iou[dets.classes[:, None] != self.classes[None, :]] = 0.0
        taken = np.zeros(len(self), bool)
        for flat in np.argsort(-iou, axis=None, kind="stable"):
            i, j = divmod(int(flat), iou.shape[1])
            if iou[i, j] < min_iou:
                break
            if owner[i] < 0 and not taken[j]:
                owner[i], taken[j] = j, True
        return owner
