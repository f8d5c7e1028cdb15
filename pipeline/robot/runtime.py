"""The robot side's clock: the world, its camera and the vision's latency on one world clock.

``advance(dt)`` steps the world in ticks. When the camera has a frame due and the vision is
idle, the frame is rendered and processed now (wall time), and its result is published
(``VisionService.commit``) only when it would exist on the world clock: at the frame's time +
the compute time it took on this machine (or a fixed latency, for reproducible tests). Frames
due while the vision is busy are dropped, never queued. Hooks run every tick (the link, a
recorder).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from synthetic.peg_world import PegWorld


@dataclass
class RuntimeStats:
    frames_processed: int = 0
    frames_dropped: int = 0
    vision_wall_s: float = 0.0
    render_wall_s: float = 0.0
    latencies_s: list = field(default_factory=list)
    objects_tracked: int = 0        # tracked detections over the processed frames
    objects_reused: int = 0         # ... of which the vision reused the last view (VisionConfig.reuse_static_frames)

    @property
    def reused_share(self) -> float | None:
        """Share of the tracked objects whose mask and pose were their last view's, or None."""
        return self.objects_reused / self.objects_tracked if self.objects_tracked else None

    @property
    def vision_compute_s(self) -> float | None:
        """Mean wall seconds the vision took per processed frame on this machine (whatever
        latency was applied: with a fixed one, this says how conservative it was), or None."""
        return self.vision_wall_s / self.frames_processed if self.frames_processed else None


class RobotRuntime:
    """Args:
        world: the :class:`PegWorld`.
        vision: a ``VisionService``.
        tick_s: world seconds per control tick.
        latency_s: None applies each frame's measured compute time as its latency; a number
            uses that fixed latency (deterministic runs).
        on_frame: called with (frame, observation) for each processed frame (recording).
    """

    def __init__(self, world: PegWorld, vision, *, tick_s: float = 0.02, latency_s: float | None = None,
                 on_frame: Callable | None = None) -> None:
        import time as _time

        self.world, self.vision = world, vision
        self.tick_s, self.latency_s = tick_s, latency_s
        self.on_frame = on_frame
        self.hooks: list[Callable[[float], None]] = []
        self._pending = None            # (release time, observation)
        self._wall = _time.perf_counter
        self.stats = RuntimeStats()

    @property
    def now(self) -> float:
        return self.world.time

    @property
    def vision_busy(self) -> bool:
        return self._pending is not None

    def advance(self, dt: float) -> None:
        """Advance the world by ``dt`` seconds (rounded up to whole ticks)."""
        n = max(1, int(round(dt / self.tick_s)))
        for _ in range(n):
            self._camera()
            self.world.step(self.tick_s)
            if self._pending is not None and self.world.time + 1e-9 >= self._pending[0]:
                self.vision.commit(self._pending[1])
                self._pending = None
            for hook in self.hooks:
                hook(self.world.time)

    def _camera(self) -> None:
        if not self.world.frame_due():
            return
        if self._pending is not None:
            self.world.skip_frame()
            self.stats.frames_dropped += 1
            return
        t0 = self._wall()
        frame = self.world.render()
        t1 = self._wall()
        obs = self.vision.process(frame)
        t2 = self._wall()
        self.stats.render_wall_s += t1 - t0
        self.stats.vision_wall_s += t2 - t1
        self.stats.frames_processed += 1
        self.stats.objects_tracked += int((obs.tracks[:, 7] >= 0).sum()) if len(obs.tracks) else 0
        self.stats.objects_reused += len(getattr(obs, "reused", ()))
        latency = (t2 - t1) if self.latency_s is None else self.latency_s
        self.stats.latencies_s.append(latency)
        self._pending = (frame.timestamp + latency, obs)
        if self.on_frame is not None:
            self.on_frame(frame, obs)

    def wait_for_view(self, *, newer_than: float, timeout_s: float = 5.0) -> bool:
        """Advance until the vision has published a frame taken after ``newer_than`` (world s)."""
        end = self.world.time + timeout_s
        while self.world.time < end:
            last = self.vision.last
            if last is not None and last.frame_time > newer_than:
                return True
            self.advance(self.tick_s)
        return False

    def settle(self, seconds: float) -> None:
        self.advance(seconds)
