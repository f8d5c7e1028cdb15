"""False-positive filters of the paper: score threshold, board-ROI area filter, aspect-ratio
shape filter; and ours, the overlap filter (one box per object of the classes whose objects
cannot overlap one another: the poles). Each is configurable per class and reports what it removed.

:func:`apply_filters` takes and returns :class:`~vision.detections.Detections`; the single
filters work on its (N, 6) rows ``[x1, y1, x2, y2, score, class]`` (class 0 peg, 1 pole, 2 tool).
The board ROI is the box spanned by the poles: corners [max x, max y], [max x, min y],
[min x, min y], [min x, max y] of the pole centres, grown by a margin. It is estimated from the
frame's confident pole detections (isolated "poles" far from the others are ignored, since
real poles stand in a 2 x 6 grid), or passed in (e.g. from the previous frames).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from common.config import load_yaml
from vision.detections import Detections
from vision.detector import CLASS_NAMES

DEFAULT_CONFIG = Path(__file__).with_name("filters.yaml")


@dataclass(frozen=True)
class ClassLimits:
    min_score: float = 0.25
    in_roi: bool = True                                    # must lie inside the board ROI
    aspect: tuple[float, float] | None = None              # allowed w/h range, exclusive; None = any
    exclusive: bool = False                                # its objects never overlap one another


@dataclass(frozen=True)
class FilterConfig:
    peg: ClassLimits = field(default_factory=lambda: ClassLimits(aspect=(0.5, 1.5)))
    pole: ClassLimits = field(default_factory=lambda: ClassLimits(exclusive=True))
    tool: ClassLimits = field(default_factory=lambda: ClassLimits(in_roi=False))
    roi_min_score: float = 0.5       # poles trusted to span the ROI
    roi_min_poles: int = 4           # fewer confident poles: no ROI, the area filter passes all
    roi_margin: float = 0.12         # ROI growth, as a fraction of its larger side
    roi_isolation: float = 3.0       # pole ignored if its nearest pole is > this x the median spacing
    exclusive_iou: float = 0.3       # overlap filter: same-class boxes of an exclusive class above this IoU are one object

    def __post_init__(self) -> None:
        if not 0.0 < self.exclusive_iou <= 1.0:
            raise ValueError(f"exclusive_iou must lie in (0, 1], got {self.exclusive_iou}")

    def limits(self, cls: int) -> ClassLimits:
        return getattr(self, CLASS_NAMES[cls])

    @classmethod
    def load(cls, path: str | Path | None = None) -> "FilterConfig":
        return load_yaml(cls, path or DEFAULT_CONFIG)


@functools.lru_cache(maxsize=1)
def _default_config() -> FilterConfig:
    return FilterConfig.load()


@dataclass
class StageReport:
    """What one filter removed: per-class counts and the removed rows' indices (input order)."""

    name: str
    removed: dict[str, int]
    removed_index: np.ndarray


def _check(dets: np.ndarray) -> np.ndarray:
    d = np.asarray(dets, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 6:
        raise ValueError(f"detections must have shape (N, 6), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError("detections contain NaN or inf")
    return d


def centres(dets: np.ndarray) -> np.ndarray:
    return np.column_stack([(dets[:, 0] + dets[:, 2]) / 2, (dets[:, 1] + dets[:, 3]) / 2])


def board_roi(dets: np.ndarray, cfg: FilterConfig) -> np.ndarray | None:
    """ROI (x1, y1, x2, y2) spanned by the confident pole detections, or None if too few."""
    d = _check(dets)
    poles = d[(d[:, 5] == 1) & (d[:, 4] >= cfg.roi_min_score)]
    poles = poles[np.argsort(-poles[:, 4])][:12]
    if len(poles) < cfg.roi_min_poles:
        return None
    c = centres(poles)
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    nearest = dist.min(axis=1)
    keep = nearest <= cfg.roi_isolation * np.median(nearest)
    c = c[keep]
    if len(c) < cfg.roi_min_poles:
        return None
    x1, y1 = c.min(axis=0)
    x2, y2 = c.max(axis=0)
    m = cfg.roi_margin * max(x2 - x1, y2 - y1)
    return np.array([x1 - m, y1 - m, x2 + m, y2 + m])


class RoiAccumulator:
    """The board ROI over a sequence: the union of the per-frame ROIs seen so far.

    The board does not move under a fixed camera, while a single frame may miss poles (submerged,
    glinting): one frame's ROI can then cut off real objects near the board's edge.
    """

    def __init__(self, cfg: FilterConfig | None = None) -> None:
        self.cfg = cfg or _default_config()
        self.roi: np.ndarray | None = None

    def update(self, dets: np.ndarray) -> np.ndarray | None:
        """Fold in one frame's detections (score-filtered); returns the ROI so far (or None)."""
        frame_roi = board_roi(dets, self.cfg)
        if frame_roi is not None:
            self.roi = frame_roi if self.roi is None else np.concatenate(
                [np.minimum(self.roi[:2], frame_roi[:2]), np.maximum(self.roi[2:], frame_roi[2:])])
        return self.roi

    def reset(self) -> None:
        self.roi = None


def _report(name: str, dets: np.ndarray, removed: np.ndarray) -> StageReport:
    counts = {n: int(np.sum(removed & (dets[:, 5] == i))) for i, n in enumerate(CLASS_NAMES)}
    return StageReport(name, counts, np.flatnonzero(removed))


def score_filter(dets: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """bool (N,): rows to remove, below their class's ``min_score``."""
    d = _check(dets)
    thr = np.array([cfg.limits(int(c)).min_score for c in d[:, 5]])
    return d[:, 4] < thr


def area_filter(dets: np.ndarray, cfg: FilterConfig, roi: np.ndarray | None) -> np.ndarray:
    """bool (N,): rows of ROI-bound classes whose box centre lies outside ``roi``."""
    d = _check(dets)
    if roi is None or len(d) == 0:
        return np.zeros(len(d), bool)
    c = centres(d)
    inside = (c[:, 0] >= roi[0]) & (c[:, 0] <= roi[2]) & (c[:, 1] >= roi[1]) & (c[:, 1] <= roi[3])
    bound = np.array([cfg.limits(int(k)).in_roi for k in d[:, 5]], bool)
    return bound & ~inside


def shape_filter(dets: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """bool (N,): rows whose aspect ratio w/h is outside their class's open range."""
    d = _check(dets)
    w = d[:, 2] - d[:, 0]
    h = np.maximum(d[:, 3] - d[:, 1], 1e-9)
    a = w / h
    out = np.zeros(len(d), bool)
    for i, (k, ratio) in enumerate(zip(d[:, 5], a)):
        rng = cfg.limits(int(k)).aspect
        if rng is not None and not (rng[0] < ratio < rng[1]):
            out[i] = True
    return out


def overlap_filter(dets: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """bool (N,): rows of an ``exclusive`` class that overlap a higher-scoring box of their
    class by IoU > ``cfg.exclusive_iou`` (greedy by score, as NMS).

    Poles are fixed 3.4 cm apart: two of them never cover the same pixels (the largest IoU
    between two true pole boxes in 1500 fresh frames is 0.000), so two pole boxes at IoU 0.3 are
    one pole seen twice. The detector's own NMS is class-wise at IoU 0.6, so such a second box
    gets through, becomes a second track and is confirmed like the first (`asap eval fp --seed
    9756`: 59 of the full stack's 363 pole false positives were such duplicates). Pegs are not
    exclusive by default: a carried ring passes over seated ones (true peg boxes reach IoU 0.41),
    and in the robot's loop suppressing one cost a transfer (world 40502 at 0 s, the fifty-first
    session); tools neither: two jaws may cross.
    """
    from common.boxes import iou_matrix

    d = _check(dets)
    drop = np.zeros(len(d), bool)
    exclusive = np.array([cfg.limits(int(k)).exclusive for k in d[:, 5]], bool)
    if exclusive.sum() < 2:
        return drop
    iou = iou_matrix(d[:, :4], d[:, :4])
    for i in np.argsort(-d[:, 4], kind="stable"):
        if drop[i] or not exclusive[i]:
            continue
        rival = exclusive & ~drop & (d[:, 5] == d[i, 5]) & (iou[i] > cfg.exclusive_iou)
        rival[i] = False
        drop |= rival           # each scores no higher than box i (visited by score)
    return drop


STAGES = ("score", "area", "shape", "overlap")


class FilterResult(NamedTuple):
    """What :func:`apply_filters` returns."""

    kept: Detections                 # the detections every stage kept, in input order
    reports: list[StageReport]       # one per stage; indices refer to the input's detections
    roi: np.ndarray | None           # the board ROI (x1, y1, x2, y2) px used, or None


def apply_filters(dets: Detections, cfg: FilterConfig | None = None, *, roi: np.ndarray | None = None,
                  roi_accumulator: RoiAccumulator | None = None,
                  stages: tuple[str, ...] = STAGES) -> FilterResult:
    """Run the filters in order.

    Args:
        dets: one image's detections.
        roi: board ROI (x1, y1, x2, y2) to use; None estimates it from the score-filtered poles,
            through ``roi_accumulator`` when given (sequences: the union over frames so far).
        stages: which filters, in order (a prefix of ``STAGES`` for the paper's cumulative stages).
    """
    if not isinstance(dets, Detections):
        raise ValueError(f"apply_filters takes a Detections record, got {type(dets).__name__}")
    cfg = cfg or _default_config()
    d = _check(dets.rows())
    alive = np.ones(len(d), bool)
    reports = []
    used_roi = roi
    for name in stages:
        cur = d[alive]
        if name == "score":
            drop = score_filter(cur, cfg)
        elif name == "area":
            if used_roi is None:
                used_roi = roi_accumulator.update(cur) if roi_accumulator is not None else board_roi(cur, cfg)
            drop = area_filter(cur, cfg, used_roi)
        elif name == "shape":
            drop = shape_filter(cur, cfg)
        elif name == "overlap":
            drop = overlap_filter(cur, cfg)
        else:
            raise ValueError(f"unknown filter stage {name!r}; stages are {', '.join(STAGES)}")
        full = np.zeros(len(d), bool)
        full[np.flatnonzero(alive)[drop]] = True
        reports.append(_report(name, d, full))
        alive &= ~full
    return FilterResult(dets.select(alive), reports, used_roi)


def suppress_fragments(rows: np.ndarray, classes: tuple[int, ...], containment: float = 0.6) -> np.ndarray:
    """Drop boxes that are fragments of a larger box of the same class: ``rows`` (N, 6)
    ``[x1, y1, x2, y2, score, class]``; a box of one of ``classes`` is dropped when at least
    ``containment`` of its area lies inside a larger box of its class.

    For objects that never overlap one another (the skin scene's burns lie >= 8 mm apart), two
    strongly nested boxes are one object: a tool across a burn splits its visible part, and the
    detector then reports the whole burn and a piece of it, which a tracker would follow as two
    tracks trading one identity. Returns the kept rows, in input order.
    """
    rows = np.asarray(rows, float).reshape(-1, 6)
    keep = np.ones(len(rows), bool)
    area = np.clip(rows[:, 2] - rows[:, 0], 0, None) * np.clip(rows[:, 3] - rows[:, 1], 0, None)
    for i in np.argsort(area):                # smallest first: a fragment goes before its whole
        if rows[i, 5] not in classes:
            continue
        for j in np.flatnonzero(keep & (rows[:, 5] == rows[i, 5]) & (area > area[i])):
            w = min(rows[i, 2], rows[j, 2]) - max(rows[i, 0], rows[j, 0])
            h = min(rows[i, 3], rows[j, 3]) - max(rows[i, 1], rows[j, 1])
            if w > 0 and h > 0 and w * h >= containment * max(area[i], 1e-9):
                keep[i] = False
                break
    return rows[keep]
