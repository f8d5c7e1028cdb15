"""What every loop trial shares: its settings, its scoring and its record.

Definitions (the issue's): ``delay_s`` is one-way, applied in each direction; completion time
runs on the world clock from the operator's first motion to the end of the robot's last
surgeme (teleoperation: to the moment the last ring is seen seated by the scorer); a trial is
capped at ``cap_s`` of world time after the first motion, and reaching the cap is a failure;
success = all six rings (``transfers``) on distinct poles of the target group, at rest (the robot side's
definition of a transfer, read from the world's truth, for scoring only).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.link.emulator import LinkModel, Outage, PathModel
from synthetic.peg_world import LEFT_POLES, RIGHT_POLES

MODES = ("asap", "teleop")


@dataclass(frozen=True)
class LoopConfig:
    """One trial's settings. Times in seconds of world time."""

    mode: str = "asap"
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0                  # datagram loss probability (feedback, video, teleop commands)
    outages: tuple = ()                # ((start_s, duration_s), ...) after the first motion
    turbulence: float = 1.0
    cap_s: float = 300.0
    recogniser: str = "perfect"        # ASAP: a scripted preset ("perfect", "live") or "lstm" (learned)
    recogniser_weights: str | None = None   # with "lstm": weights file (default: the shipped ones)
    feedback_hz: float = 10.0          # robot -> operator views (ASAP)
    video_hz: float = 10.0             # remote video frames rendered and sent (teleoperation)
    command_hz: float = 50.0           # teleoperation motion commands
    divergence_m: float = 0.005        # reset-to-sync bound (ASAP)
    vision_latency_s: float | None = None   # None: the vision's measured compute time
    subject_split: str = "eval"
    transfers: int = 6                 # rings the task moves (6: the FLS task; fewer for short tests)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.recogniser not in ("perfect", "live", "lstm"):
            raise ValueError(f"recogniser must be perfect, live or lstm, got {self.recogniser!r}")
        if self.recogniser == "lstm":
            from pipeline.recognition.paths import DEFAULT_WEIGHTS

            w = Path(self.recogniser_weights) if self.recogniser_weights else DEFAULT_WEIGHTS
            if not w.is_file():
                raise ValueError(f"recogniser weights {w} not found (train them with `asap train recogniser`)")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not 0.0 <= v <= 30.0:
                raise ValueError(f"{name} must be in [0, 30] s, got {v}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if not 0.0 <= self.turbulence <= 1.0:
            raise ValueError(f"turbulence must be in [0, 1], got {self.turbulence}")
        if not 0 < self.cap_s <= 3600:
            raise ValueError(f"cap_s must be in (0, 3600], got {self.cap_s}")
        if not 1 <= self.transfers <= 6:
            raise ValueError(f"transfers must be in 1..6, got {self.transfers}")
        for name in ("feedback_hz", "video_hz", "command_hz"):
            if not 0.5 <= getattr(self, name) <= 100.0:
                raise ValueError(f"{name} must be in [0.5, 100], got {getattr(self, name)}")

    def link_model(self, start_s: float = 0.0) -> LinkModel:
        """The emulated network: the same path model each way; outages counted from ``start_s``."""
        path = PathModel(delay_s=self.delay_s, jitter_s=self.jitter_s, loss=self.loss)
        return LinkModel(up=path, down=path, outages=tuple(Outage(start_s + s, d) for s, d in self.outages))


@dataclass
class TrialResult:
    """One trial's record (``trials.jsonl`` in a run's folder)."""

    mode: str
    delay_s: float
    seed: int
    subject: str
    success: bool
    completion_time_s: float | None          # None when the trial did not finish
    seated: int                               # rings on target poles at the end (of 6)
    world_s: float
    wall_s: float
    bytes_up: int
    bytes_down: int
    active_s: float                           # first motion to the end: the bytes/s denominator
    rgbd_frame_bytes: int                     # one compressed RGB-D frame (JPEG-90 RGB + PNG depth)
    failure: str = ""
    details: dict = field(default_factory=dict)

    @property
    def bytes_per_s(self) -> tuple[float, float]:
        d = max(self.active_s, 1e-9)
        return self.bytes_up / d, self.bytes_down / d

    def to_dict(self) -> dict:
        out = asdict(self)
        out["bytes_per_s"] = list(self.bytes_per_s)
        return out


def seated_on_targets(world) -> tuple[int, tuple[int, ...]]:
    """(rings seated at rest on distinct poles of the group they did not start on, target group)."""
    start = set(world.pegs_initial)
    targets = RIGHT_POLES if start <= set(LEFT_POLES) else LEFT_POLES
    poles = {t.pole for t in world.truth() if t.pole in targets and t.speed < 0.01 and not t.held_by}
    return len(poles), targets


def rings_at_end(world) -> list[dict]:
    """Scoring truth of every ring when the trial ends (for diagnosing a failure; never shown
    to the robot or the operator): the pole it is seated on (-1: none), its bottom's height
    above the board (mm), its tilt from the board normal (deg, either way up), whether it lies
    upside down, its speed, the tools holding it."""
    half_height = world.config.board.peg_height / 2
    out = []
    for t in world.truth():
        R, p = t.T_world_peg[:3, :3], t.T_world_peg[:3, 3]
        out.append({"ring": t.index, "pole": t.pole, "xy_mm": [round(1000 * float(v), 1) for v in p[:2]],
                    "bottom_mm": round(1000 * float(p[2] - half_height), 1),
                    "tilt_deg": round(math.degrees(math.acos(min(1.0, abs(float(R[2, 2]))))), 1),
                    "upside_down": bool(R[2, 2] < 0),
                    "speed_mm_s": round(1000 * t.speed, 1), "held_by": list(t.held_by)})
    return out


def encoded_rgbd_bytes(frame) -> int:
    """Bytes of one RGB-D frame as a video link would send it: JPEG quality 90 RGB + 16-bit PNG depth (mm)."""
    import cv2

    ok1, rgb = cv2.imencode(".jpg", np.ascontiguousarray(frame.rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90])
    depth = np.nan_to_num(frame.depth, nan=0.0, posinf=0.0)
    ok2, dep = cv2.imencode(".png", np.clip(depth * 1000.0, 0, 65535).astype(np.uint16))
    if not (ok1 and ok2):
        raise RuntimeError("OpenCV could not encode an RGB-D frame")
    return int(len(rgb) + len(dep))


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)
