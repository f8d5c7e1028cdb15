"""Recognising surgemes while they happen, and sending them early (the paper's early recognition).

:class:`Recogniser` is the interface a frame-wise recogniser implements: at each master sample
it returns the surgeme it believes is under way and its confidence. Until the learned LSTM
exists (the recognition issue), :class:`ScriptedRecogniser` plays one from the truth:

- for each surgeme the operator performs it names the true label with probability
  ``accuracy``, otherwise another label of the seven (uniformly);
- its confidence in that label rises linearly from 0.2 at the surgeme's start and crosses tau
  after ``history_fraction`` of the surgeme's planned duration (the paper's live system: 70 %
  accuracy, 49 % of the history), then saturates at 0.95;
- a wrong first label is corrected later in the surgeme (``correct_at``, fraction of the
  planned duration; None: never), as a frame-wise recogniser's argmax changes when more of
  the motion is seen. The correction is sent too, as a new surgeme.

:class:`SurgemeSender` applies the send rule (a label is sent when its confidence first
crosses its tau, ``SURGEME_THRESHOLDS``, held for ``hold`` samples (a learned recogniser's:
``LEARNED_SEND_HOLD``), and it differs from the last label sent; for a
scripted recogniser, whose labels are the truth's by design, "last" is per true surgeme; for a
learned one it is the recogniser's own last send, the rule ``asap eval recognition`` scores,
so nothing of the operator's hidden state gates a send; after a reset both start afresh:
``restart``) and fills the
parameters from what is observable in the replica at that moment, never from the operator
model's intention: the arm that is moving or holding, and the object the motion is heading for
(the ring or free pole nearest where the movement will end, extrapolated from how far it has
come: a minimum-jerk reach is half done at its peak speed) or the one the tool holds. A ring
already seated on a target pole is done and is not named for a grasp while another ring is
left, and a ring is carried only to a free pole of that group (the task's rule, known to the
station: ``SurgemeSender.done_poles``); early in a reach that starts beside the target poles,
the nearest ring is otherwise one of those, and early in a carry from the board's centre, the
nearest free pole one of the start group's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pipeline.link import messages as m
from pipeline.link.messages import SURGEME_THRESHOLDS, SurgemeLabel
from pipeline.geometry import ring_grip
from pipeline.operator.human import HumanConfig, Segment
from pipeline.operator.scene import Scene
from pipeline.recognition.kinematics import features_of

L = SurgemeLabel
LABELS = tuple(SurgemeLabel)


def _mj(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5


_MJ_S = np.linspace(0.02, 0.98, 97)
_MJ_RATIO = _mj(_MJ_S) / (_MJ_S * (30 * _MJ_S**2 - 60 * _MJ_S**3 + 30 * _MJ_S**4))   # increasing in s

# A learned recogniser's label is sent once it has led at or above its tau for this many
# consecutive master samples (0.1 s): the held-out eval set's sent-label accuracy goes from
# 0.898 (first crossing) to 0.998, the history fraction from 0.089 to 0.063 (fewer early
# flickers), 1.33 -> 1.01 sends per surgeme (`asap eval recognition`). Scripted recognisers'
# confidences ramp without flicker: they keep the first crossing (hold 1).
LEARNED_SEND_HOLD = 5

# presets of the scripted recogniser: (accuracy, history fraction at the send, correction)
PRESETS = {"perfect": (1.0, 0.49, None), "live": (0.70, 0.49, 0.80)}


class Recogniser(Protocol):
    def update(self, now: float, segment: Segment | None, kinematics: tuple | None = None) -> tuple[SurgemeLabel | None, float]:
        """(label, confidence in [0, 1]) at ``now``; ``segment`` is the truth (scripted only);
        ``kinematics`` the master's latest sample (``HumanOperator.kinematics`` row: t, per arm
        x y z azimuth jaw, label; a learned recogniser reads it, never the label)."""

    def restart(self) -> None:
        """The replica was reset to the remote state: what came before is no longer the motion."""


class LearnedRecogniser:
    """The frame-wise LSTM (:mod:`pipeline.recognition.model`) on the master's samples, live:
    one LSTM step per sample; the most probable surgeme and its probability (None between
    surgemes). The truth (``segment``, the row's label) is never read.

    Args:
        weights: a recogniser weights file (``asap train recogniser``).
        elevation: the tools' shaft elevation (rad), for the orientation features.
    """

    by_truth = False          # the sender must not read the truth's segments for it

    def __init__(self, weights, *, elevation: float) -> None:
        from pipeline.recognition.model import Recogniser as Model

        self.model = Model.load(weights)
        self.stream = self.model.stream()
        self.elevation = float(elevation)

    def restart(self) -> None:
        """A fresh LSTM state (training windows start from one too): after a reset the tools
        jump to the remote state, and the motion before it says nothing of what comes next."""
        self.stream = self.model.stream()

    def update(self, now: float, segment: Segment | None, kinematics: tuple | None = None) -> tuple[SurgemeLabel | None, float]:
        if kinematics is None:
            return None, 0.0
        _, x, _ = features_of([kinematics], self.elevation)
        p = self.stream.push(x[0])
        c = int(np.argmax(p))
        return (SurgemeLabel(c) if c > 0 else None), float(p[c])


class ScriptedRecogniser:
    """Args:
        accuracy: probability that a surgeme's first label is right.
        history_fraction: fraction of a surgeme's planned duration at which confidence crosses tau.
        correct_at: fraction at which a wrong label gives way to the right one (None: never).
        rng: the one generator of its draws.
    """

    by_truth = True           # its labels come from the truth's segments by design

    def restart(self) -> None:
        """Nothing to forget: its plan is per true surgeme."""

    def __init__(self, rng: np.random.Generator, *, accuracy: float = 1.0, history_fraction: float = 0.49,
                 correct_at: float | None = None, tau: float = 0.7) -> None:
        if not 0.0 <= accuracy <= 1.0:
            raise ValueError(f"accuracy must be in [0, 1], got {accuracy}")
        if not 0.0 < history_fraction <= 1.0:
            raise ValueError(f"history_fraction must be in (0, 1], got {history_fraction}")
        self.rng, self.accuracy, self.h, self.correct_at, self.tau = rng, accuracy, history_fraction, correct_at, tau
        self._plan: dict[int, SurgemeLabel] = {}

    @classmethod
    def preset(cls, name: str, rng: np.random.Generator) -> "ScriptedRecogniser":
        if name not in PRESETS:
            raise ValueError(f"unknown recogniser preset {name!r}; choose from {sorted(PRESETS)}")
        acc, h, corr = PRESETS[name]
        return cls(rng, accuracy=acc, history_fraction=h, correct_at=corr)

    def update(self, now: float, segment: Segment | None, kinematics: tuple | None = None) -> tuple[SurgemeLabel | None, float]:
        if segment is None:
            return None, 0.0
        if segment.index not in self._plan:
            wrong = self.rng.random() >= self.accuracy
            others = [x for x in LABELS if x is not segment.label]
            self._plan[segment.index] = others[int(self.rng.integers(len(others)))] if wrong else segment.label
        label = self._plan[segment.index]
        frac = (now - segment.start) / segment.expected_s
        if label is not segment.label and self.correct_at is not None and frac >= self.correct_at:
            label, frac = segment.label, frac - self.correct_at + self.h
        conf = 0.2 + (self.tau - 0.2) * frac / self.h if frac < self.h else min(0.95, self.tau + (frac - self.h))
        return label, float(np.clip(conf, 0.0, 1.0))


@dataclass
class SentSurgeme:
    """One sent surgeme, with the truth it is scored against."""

    seq: int
    label: SurgemeLabel
    arm: int
    target: tuple
    sent_at: float
    segment: int | None          # the operator's segment it was sent during (None: between surgemes)
    true_label: SurgemeLabel | None
    segment_start: float | None
    right_label: bool
    right_object: bool | None    # None: the label names no object the operator meant
    named: tuple | None = None   # the object the parameters name: ("peg", ring) / ("pole", index)
    intended: tuple | None = None   # the object the operator meant (scoring only)
    outcome: str = ""
    robot_start: float | None = None
    robot_end: float | None = None
    delivered_at: float | None = None


_SEATED_M = 0.006      # a ring centre this near a pole's axis (x-y) is on it or sliding down it


@dataclass
class SurgemeSender:
    """The send rule and the parameters (see the module docstring). ``send`` is the link's
    ``send_surgeme(label, confidence, params) -> Surgeme``."""

    send: object
    sent: list = field(default_factory=list)
    _last: tuple | None = None             # (segment index, label) of the last send
    _track: list = field(default_factory=list)    # (t, tool tips (2, 3)) of the last 2 s
    _last_held: dict = field(default_factory=dict)   # tool -> the ring it held last
    _last_holder: int | None = None        # the tool that held a ring most recently
    tool: HumanConfig = field(default_factory=HumanConfig)   # the replica tools' geometry
    done_poles: tuple = ()                 # the target poles: a ring seated there is transferred
    by_truth: bool = True                  # dedup per true surgeme (scripted) or by label alone (learned)
    hold: int = 1                          # consecutive samples a label must lead at or above tau
    _run: tuple = (None, 0)                # (label, samples it has led at or above tau)

    def restart(self) -> None:
        """After a reset: the next label is new whatever was sent before."""
        self._last = None
        self._run = (None, 0)

    def observe(self, now: float, scene: Scene) -> None:
        self._track.append((now, scene.tools.copy()))
        for k in (0, 1):
            held = scene.held_by(k)
            if held is not None:
                self._last_held[k] = held.index
                if scene.held_by(1 - k) is None:        # the only holder (a hand-over has two)
                    self._last_holder = k
        while self._track and self._track[0][0] < now - 2.0:
            self._track.pop(0)

    def _motion(self, tool: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(displacement over the last 0.5 s, displacement since the current movement began,
        seconds since it began, current speed m/s) of a tool tip. A movement begins where the
        tip last stood still (under 1 mm in 0.1 s, so that tremor does not count as motion)."""
        if len(self._track) < 2:
            return np.zeros(3), np.zeros(3), 0.0, 0.0
        t_now, p_now = self._track[-1][0], self._track[-1][1][tool]
        recent = next((p[tool] for t, p in self._track if t >= t_now - 0.5), p_now)
        before = next((p[tool] for t, p in reversed(self._track) if t <= t_now - 0.1), self._track[0][1][tool])
        start, t_start, later, t_ref = self._track[0][1][tool], self._track[0][0], p_now, t_now
        for t, p in reversed(self._track):              # back in 0.1 s steps
            if t <= t_ref - 0.1:
                if np.linalg.norm(p[tool] - later) < 0.001:
                    start, t_start = later, t_ref
                    break
                later, t_ref = p[tool], t
        return p_now - recent, p_now - start, t_now - t_start, float(np.linalg.norm(p_now - before)) / 0.1

    def _moving_arm(self) -> int:
        return int(np.argmax([np.linalg.norm(self._motion(k)[0]) for k in (0, 1)]))

    def _landing(self, tool: int, origin: np.ndarray) -> np.ndarray:
        """Where the current movement of ``tool`` will end, carried to ``origin`` (the tip, or a
        held ring). A minimum-jerk reach x(s) = 10s^3 - 15s^4 + 6s^5 travelled d in time t at
        speed v satisfies d / (v t) = x(s) / (s x'(s)), which fixes the phase s and so the
        whole distance D = d / x(s)."""
        _, since, t, v = self._motion(tool)
        d = float(np.linalg.norm(since))
        if d < 0.003 or t <= 0:
            return origin
        ratio = d / max(v * t, 1e-9)
        s = float(np.interp(ratio, _MJ_RATIO, _MJ_S))
        total = d / max(_mj(s), 1e-3)
        return origin + since / d * (total - d)

    def _approach_point(self, peg, tip: np.ndarray, up: np.ndarray) -> np.ndarray:
        """Where a tool at ``tip`` goes to grasp ``peg``: above the grip pivot at the vertex facing it."""
        pivot, _, _ = ring_grip(peg.centre, peg.R, peg.shape, tip - peg.centre, elevation=self.tool.elevation,
                                grip_depth=self.tool.grip_depth)
        return pivot + up * self.tool.approach_height

    def _transferred(self, peg, scene: Scene) -> bool:
        """``peg`` sits on a target pole, or is sliding down one (just let go: not yet seated)."""
        if not self.done_poles:
            return False
        tips = scene.pole_tips[list(self.done_poles)]
        return peg.pole in self.done_poles or float(np.min(np.linalg.norm(tips[:, :2] - peg.centre[:2], axis=1))) < _SEATED_M

    def params(self, label: SurgemeLabel, scene: Scene) -> tuple[int, np.ndarray, tuple]:
        """(arm, target (3,), object named ("peg", index) / ("pole", index)) from the replica's view."""
        holders = [k for k in (0, 1) if scene.held_by(k) is not None]
        free_pegs = [p for p in scene.pegs if not p.held_by]
        free_pegs = [p for p in free_pegs if not self._transferred(p, scene)] or free_pegs
        if label in (L.APPROACH_PEG, L.ALIGN_GRASP):
            arm = self._moving_arm() if label is L.APPROACH_PEG else int(np.argmin(
                [min((np.linalg.norm(p.centre - scene.tools[k]) for p in free_pegs), default=9.0) for k in (0, 1)]))
            pegs = free_pegs or list(scene.pegs)
            if label is L.APPROACH_PEG:      # the tool heads for a ring's grip point, not its centre
                aim = self._landing(arm, scene.tools[arm])
                pts = np.array([self._approach_point(p, scene.tools[arm], scene.up) for p in pegs])
            else:
                aim, pts = scene.tools[arm], np.array([p.centre for p in pegs])
            i = int(np.argmin(np.linalg.norm(pts[:, :2] - aim[:2], axis=1)))
            return arm, pegs[i].centre, ("peg", pegs[i].index)
        if label in (L.LIFT, L.BRING_TOGETHER, L.TRANSFER):
            if label is L.TRANSFER:
                # the giver: the tool brought together with the ring (S4), whoever holds it now.
                # Mid hand-over both hold it; a recogniser's correction, late in the step, comes
                # after the giver has let go, and the one holder left is the receiver (the paper's
                # live figures, dev world 38880: three hand-overs refused, three resets)
                arm = next((s.arm for s in reversed(self.sent) if s.label is L.BRING_TOGETHER),
                           holders[0] if holders else self._moving_arm())
            else:
                arm = holders[0] if holders else self._moving_arm()
            handed = scene.held_by(1 - arm) if label is L.TRANSFER else None     # the ring the receiver took
            peg = scene.held_by(arm) or handed or min(scene.pegs, key=lambda p: float(np.linalg.norm(p.centre - scene.tools[arm])))
            return arm, peg.centre, ("peg", peg.index)
        # the holder; once it has let go (a DROP sent after the release), the tool that held last
        arm = holders[-1] if holders else (self._last_holder if self._last_holder is not None else self._moving_arm())
        held = scene.held_by(arm)
        if held is None and label is L.DROP and arm in self._last_held:   # just released: the ring it let go
            held = scene.peg(self._last_held[arm])
        origin = held.centre if held is not None else scene.tools[arm]
        free = [k for k in range(len(scene.pole_tips)) if scene.free_pole(k, ignore=held.index if held else None)]
        # rings go to the target group (the task's rule): a free pole of the start group, emptied
        # by an earlier pick, is never where a ring is carried, however near the tool is to it as
        # an early send's movement begins (seen: a learned recogniser's S6 sent as the holder
        # starts from the board's centre named start-group pole 1 four times in one trial)
        free = [k for k in free if k in self.done_poles] or free
        pts = scene.pole_tips[free]
        aim = self._landing(arm, origin) if label is L.APPROACH_POLE else origin
        i = int(np.argmin(np.linalg.norm(pts[:, :2] - aim[:2], axis=1)))
        k = free[i]
        return arm, scene.pole_tips[k], ("pole", k)

    def update(self, now: float, label: SurgemeLabel | None, confidence: float, segment: Segment | None,
               scene: Scene) -> SentSurgeme | None:
        """Send ``label`` if its confidence has just crossed its tau (and it is new).

        ``segment`` (the truth) gates and keys the send only when ``by_truth``; otherwise it is
        read for scoring alone (right label, right object)."""
        if label is None or confidence < SURGEME_THRESHOLDS[label]:
            self._run = (None, 0)
            return None
        self._run = (label, self._run[1] + 1 if self._run[0] is label else 1)
        if self._run[1] < self.hold:
            return None
        if self.by_truth and segment is None:
            return None
        key = (segment.index, label) if self.by_truth else label
        if self._last == key:
            return None
        arm, target, obj = self.params(label, scene)
        s = self.send(label, float(confidence), m.SurgemeParams(target=tuple(float(v) for v in target), arm=arm))
        self._last = key
        right_object = None
        if segment is not None and label is segment.label and segment.intended:
            right_object = obj == segment.intended
        rec = SentSurgeme(seq=s.seq, label=label, arm=arm, target=tuple(target), sent_at=now,
                          segment=None if segment is None else segment.index,
                          true_label=None if segment is None else segment.label,
                          segment_start=None if segment is None else segment.start,
                          right_label=segment is not None and label is segment.label,
                          right_object=right_object, named=obj, intended=None if segment is None else segment.intended)
        self.sent.append(rec)
        return rec
