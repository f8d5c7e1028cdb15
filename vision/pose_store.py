"""What the executor asks vision: the latest pose of a track (or the best of a class), with its
confidence and age."""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from vision.pose import CATEGORIES, ObjectPose


@dataclass(frozen=True)
class StoredPose:
    """A pose as the executor sees it: the pose, when it was stored, and how old it is now.

    Attributes:
        pose: the :class:`ObjectPose`.
        key: the track id it was stored under (None for class-only entries).
        age: seconds since the pose's timestamp (now - pose.timestamp).
        stale: age > the store's ``max_age``.
    """

    pose: ObjectPose
    key: int | None
    age: float
    stale: bool

    @property
    def confidence(self) -> float:
        return self.pose.confidence

    @property
    def position(self) -> np.ndarray:
        return self.pose.position


class PoseStore:
    """Latest valid pose per track id, queried by id or by class. Thread-safe.

    Invalid poses never replace a valid one (the executor wants the last good estimate and its
    age, not a NaN); they are counted in ``rejected``. Timestamps are the poses' own
    (``ObjectPose.timestamp``, seconds) on the clock passed in (default ``time.monotonic``).

    Args:
        max_age: seconds after which a pose is reported ``stale`` (still returned).
        clock: () -> seconds, the same clock the frames' timestamps use.
    """

    def __init__(self, max_age: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        if not max_age > 0:
            raise ValueError(f"max_age must be > 0, got {max_age}")
        self.max_age = float(max_age)
        self._clock = clock
        self._by_id: dict[int, ObjectPose] = {}
        self._untracked: dict[str, ObjectPose] = {}
        self._lock = threading.Lock()
        self.rejected = 0

    def update(self, pose: ObjectPose, track_id: int | None = None) -> bool:
        """Store ``pose`` under ``track_id`` (default ``pose.track_id``); False if it was rejected."""
        key = pose.track_id if track_id is None else int(track_id)
        with self._lock:
            if not pose.valid:
                self.rejected += 1
                return False
            if key is None:
                old = self._untracked.get(pose.category)
                if old is None or pose.timestamp >= old.timestamp:
                    self._untracked[pose.category] = pose
            else:
                old = self._by_id.get(key)
                if old is not None and pose.timestamp < old.timestamp:
                    return False  # out of order: keep the newer one
                self._by_id[key] = dataclasses.replace(pose, track_id=key)
            return True

    def update_many(self, poses) -> int:
        """Store several poses; returns how many were accepted."""
        return sum(self.update(p) for p in poses)

    def _wrap(self, pose: ObjectPose, key: int | None, now: float) -> StoredPose:
        age = max(0.0, now - pose.timestamp)
        return StoredPose(pose=pose, key=key, age=age, stale=age > self.max_age)

    def get(self, track_id: int, *, now: float | None = None) -> StoredPose | None:
        """The latest pose of ``track_id``, or None if it was never seen."""
        now = self._clock() if now is None else now
        with self._lock:
            pose = self._by_id.get(int(track_id))
        return None if pose is None else self._wrap(pose, int(track_id), now)

    def best(self, category: str, *, now: float | None = None, include_stale: bool = False) -> StoredPose | None:
        """The most confident fresh pose of a class ("peg", "pole", "tool"); None if there is none.

        Stale poses are only considered with ``include_stale`` (then the newest wins).
        """
        if category not in CATEGORIES:
            raise ValueError(f"category must be one of {CATEGORIES}, got {category!r}")
        now = self._clock() if now is None else now
        items = self.all(now=now)
        items = [s for s in items if s.pose.category == category]
        fresh = [s for s in items if not s.stale]
        if fresh:
            return max(fresh, key=lambda s: (s.pose.confidence, -s.age))
        if include_stale and items:
            return min(items, key=lambda s: s.age)
        return None

    def all(self, *, now: float | None = None) -> list[StoredPose]:
        """Every stored pose (tracked ones by id, then untracked ones by class)."""
        now = self._clock() if now is None else now
        with self._lock:
            tracked = sorted(self._by_id.items())
            untracked = list(self._untracked.values())
        return [self._wrap(p, k, now) for k, p in tracked] + [self._wrap(p, None, now) for p in untracked]

    def shapes(self, track_ids) -> list[str | None]:
        """The recognised peg shape ("hex", "tri") of each track id; None where unknown.

        For :meth:`vision.pose.PoseEstimator.estimate_frame`'s ``shapes``: a peg's shape does
        not change, and fitting only the known shape skips the other shape's coarse stage and,
        for ambiguous masks, its refinement (5.7 instead of 7.0 ms per peg,
        ``benchmarks/bench_pose.py`` mode ``known_shape``)."""
        with self._lock:
            poses = [self._by_id.get(int(k)) for k in track_ids]
        return [p.shape if p is not None and p.category == "peg" and p.shape else None for p in poses]

    def forget(self, track_id: int) -> None:
        with self._lock:
            self._by_id.pop(int(track_id), None)

    def clear(self) -> None:
        with self._lock:
            self._by_id.clear()
            self._untracked.clear()
            self.rejected = 0


__all__ = ["PoseStore", "StoredPose"]
