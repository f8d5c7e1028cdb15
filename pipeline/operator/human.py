"""A simulated human performing the FLS peg transfer with two tools, through what it sees.

One model serves both sides of the experiment: the ASAP operator working in the local replica
(it sees its own tools at once) and the teleoperator driving the remote robot through video
(it sees the world only as a delayed video frame, and its hand motion reaches the robot after
the link delay). Nothing in the model reads a configured delay; it reacts to what it sees.

**Motor control** (parameters from :class:`~pipeline.operator.subjects.Subject`):

- Every reach starts with a *primary submovement*: minimum-jerk (Flash and Hogan 1985), timed
  by Fitts' law for the seen distance and the target's width, aimed with endpoint scatter
  W / 4.133, a curved path, physiological tremor on top. It is planned from the view the
  person has *now*, which is the view of one reaction time ago (``reaction_s``).
- Then the person homes in, in one of two ways, chosen from the lag it has *observed* between
  its own hand motion and the tool's motion in the view (``lag_s``, sampled at each submovement
  that starts from a tool seen at rest: the time from its hand passing half the way to the view
  showing the tool past half the way, less its own reaction time; the mid-point, not the onset,
  so that a tool still drifting the hand's way, or an arm slower than the hand, is not read as
  an instant response):

  - **continuous (crossover model, McRuer and Jex 1967)**: hand velocity = omega * seen
    error, on the reaction-delayed view. With an extra lag L the person lowers its gain to keep
    the phase margin it has at no lag: ``omega = omega_0 * tau / (tau + L)`` (omega_0 from the
    Fitts slope, tau the reaction time), so it stays stable but homes in more slowly;
  - **move-and-wait (Ferrell 1965)**: once the observed lag exceeds its own reaction time
    (where that gain has halved), it stops after each submovement until the view shows the
    tool at rest, then corrects with another submovement, so each correction costs one lag.

- A grasp or a release is a jaw motion followed by a look: the person waits until the view
  shows the jaw closed (open) and whether the ring came with it, and tries again if not.

**Task**: the FLS peg transfer as the seven surgemes S1-S7 (labels of
:class:`~pipeline.link.messages.SurgemeLabel`), picking with the subject's ``hand`` tool and
handing over mid-air to the other, placing on a free pole of the target group. Every tick's
hand state (two arms: pivot position, shaft orientation, jaw) is recorded with the true label
of what the person is doing (0 while it waits): the recognition issue's training data.

Units: metres, seconds, radians; positions in the robot base frame (the master's frame).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import PEG_HEIGHT, POLE_HEIGHT, ring_grip
from pipeline.link.messages import SurgemeLabel
from pipeline.operator.scene import Scene
from pipeline.operator.subjects import Subject

L = SurgemeLabel
JAW_OPEN = math.radians(25.0)
JAW_CLOSED = math.radians(2.0)


def _near(centre, points, radius: float) -> int:
    """How many of ``points`` (x, y each, m) lie within ``radius`` (x-y) of ``centre`` (x, y[, z], m)."""
    centre = np.asarray(centre, float)[:2]
    return sum(float(np.linalg.norm(centre - np.asarray(xy))) < radius for xy in points)


@dataclass(frozen=True)
class HumanConfig:
    tick_s: float = 0.02              # the master device's sample period (50 Hz)
    elevation: float = math.radians(60.0)   # the tools' shaft elevation (the world's)
    grip_depth: float = 0.004         # grip point below the jaw pivot (the world's)
    approach_height: float = 0.03     # above the grip point before descending
    safe_height: float = 0.065        # ring centre above the board while carrying
    jaw_speed: float = 3.0            # rad/s of a human closing or opening the jaws
    max_hand_speed: float = 0.15      # m/s a hand moves at most while homing
    reach_width: float = 0.006        # m: target width of a free-space move (above a peg, the meeting point)
    grasp_width: float = 0.003        # m: the jaws must land on the wall (6 mm wide) with margin
    drop_width: float = 0.002         # m: the ring over the pole (1.5-1.8 mm radial clearance)
    max_tries: int = 3                # grasps / drops a person attempts before re-planning
    refused_m: float = 0.015          # a ring this near (x-y) a spot where the robot refused a grasp is that ring
    give_up_refusals: int = 3         # a ring the robot refused this often is left where it is
    shown_m: float = 0.015            # a remote ring this near (x-y) a replica ring is that ring in the overlay
    give_up_s: float = 60.0           # a look that never comes (a frozen view) ends the step


@dataclass
class Segment:
    """One surgeme as the person performs it (the truth the recogniser is scored against)."""

    index: int
    label: SurgemeLabel
    arm: int
    start: float
    expected_s: float                 # the person's own planned duration (Fitts times of its moves)
    intended: tuple                   # ("peg", ring index) or ("pole", pole index)
    transfer: int
    end: float | None = None


@dataclass
class _Hand:
    pos: np.ndarray
    azimuth: float
    jaw: float
    jaw_target: float


@dataclass
class HumanStats:
    submovements: int = 0
    corrections: int = 0
    regrasps: int = 0
    redrops: int = 0
    hesitations: int = 0
    lag_samples: list = field(default_factory=list)
    modes: dict = field(default_factory=lambda: {"continuous": 0, "move_and_wait": 0})


class HumanOperator:
    """Args:
        subject: the person's parameters.
        rng: the one generator of this person's noise (tremor phases, scatter, pauses).
        target_poles: indices of the poles the rings go to (the group they do not start on).
        config: :class:`HumanConfig`.
        handover: True: the FLS transfer (S1-S7, handed over mid-air); False: the unilateral
            variant (Hwang et al. 2020's one-arm peg transfer), S1-S3 then S6-S7 by one tool.
    """

    def __init__(self, subject: Subject, rng: np.random.Generator, target_poles: tuple[int, ...], *,
                 goal: int = 6, config: HumanConfig | None = None, handover: bool = True) -> None:
        self.subject, self.rng, self.cfg = subject, rng, config or HumanConfig()
        self.handover = bool(handover)   # False: the unilateral variant (one tool picks and places)
        self.goal = int(goal)            # the task ends when this many rings sit on target poles
        self.targets = tuple(int(p) for p in target_poles)
        self.hands: list[_Hand] = []
        self.now = 0.0
        self.lag_s = 0.0                 # the observed lag beyond the person's own reaction time
        self._views: deque = deque()     # (time it reached the eye, Scene) not yet perceived
        self._seen: deque = deque(maxlen=32)   # perceived views, newest last
        self._watch = None               # (tool, seen position, direction, half way (m), time the hand passed it): a lag sample in progress
        self._last_move: dict = {0: (np.zeros(3),) * 3, 1: (np.zeros(3),) * 3}
        self._script = None
        self.segments: list[Segment] = []
        self.current: Segment | None = None
        self.stats = HumanStats()
        self.kinematics: list[tuple] = []    # (t, x0, y0, z0, az0, jaw0, x1, y1, z1, az1, jaw1, label)
        self.done = False
        self.gave_up = False             # the last plan found only rings the robot would not take (set by _plan)
        self.refused_at: list = []       # (x, y) where the robot refused a grasp, once per refusal (station)
        # (N, 2) x-y of the rings the remote view shows (the ASAP display's overlay, set by the
        # station on each feedback), or None where the view is the remote world (teleoperation)
        self.remote_rings: np.ndarray | None = None
        self.waiting = False             # paused by its station (a reset in progress)
        self.first_motion: float | None = None
        self._transfers = 0
        ph = rng.uniform(0, 2 * math.pi, (2, 3, 2))
        self._tremor_phase, self._tremor_f2 = ph, subject.tremor_hz * rng.uniform(0.8, 1.2)

    # ---------------------------------------------------------------------------- the station's calls
    def see(self, scene: Scene, now: float) -> None:
        """A view reaches the person's eyes at ``now`` (it is acted on one reaction time later)."""
        self._views.append((now, scene))
        if not self.hands:
            self.hands = [_Hand(pos=scene.tools[k].copy(), azimuth=0.0, jaw=float(scene.jaws[k]),
                                jaw_target=float(scene.jaws[k])) for k in range(2)]

    def start(self, tool_azimuths: tuple[float, float], *, view: Scene | None = None, now: float | None = None) -> None:
        """Begin (or begin again after a reset) from the current view; the hands are where they are.

        ``view`` (with ``now``): the scene as it is now (after a reset: the replica just set to the
        remote state); what was seen before it is forgotten, so the person plans from this view,
        one reaction time later, not from the world as it was before the reset."""
        if view is not None:
            self._views.clear()
            self._seen.clear()
            self.see(view, self.now if now is None else now)
        for h, az in zip(self.hands, tool_azimuths):
            h.azimuth = float(az)
        self._end_segment()
        self._script = self._task()
        self.done, self.waiting = False, False

    def pause(self) -> None:
        """Stop whatever the person is doing (its station resets the replica); hands stay put."""
        self._end_segment()
        self._script = None
        self.waiting = True

    def tick(self, now: float) -> None:
        """Advance the person by one master sample to world time ``now``."""
        self.now = now
        if self._script is not None and self._view() is not None:
            try:
                next(self._script)
            except StopIteration:
                self._script = None
                self._end_segment()
                self.done = True
        for h in self.hands:
            d = self.cfg.jaw_speed * self.cfg.tick_s
            h.jaw += float(np.clip(h.jaw_target - h.jaw, -d, d))
        label = int(self.current.label) if self.current is not None else 0
        a, b = self.command(0), self.command(1)
        self.kinematics.append((now, *a[0], a[1], a[2], *b[0], b[1], b[2], label))

    def command(self, tool: int) -> tuple[np.ndarray, float, float]:
        """The master's output for ``tool`` now: (pivot (3,) with tremor, azimuth, jaw)."""
        h = self.hands[tool]
        t = self.now
        ph = self._tremor_phase[tool]
        # two sinusoids per axis of amplitude tremor_m / 2: RMS tremor_m / 2 per axis, 0.87 tremor_m in 3-D
        amp = self.subject.tremor_m / 2.0
        tremor = np.array([amp * (math.sin(2 * math.pi * self.subject.tremor_hz * t + ph[i, 0])
                                  + math.sin(2 * math.pi * self._tremor_f2 * t + ph[i, 1])) for i in range(3)])
        return h.pos + tremor, h.azimuth, h.jaw

    # ---------------------------------------------------------------------------- perception
    def _view(self) -> Scene | None:
        """The newest view that has been in the eyes for a reaction time."""
        ready = self.now - self.subject.reaction_s + 1e-9
        while self._views and self._views[0][0] <= ready:
            self._seen.append(self._views.popleft())
        return self._seen[-1][1] if self._seen else None

    def _watch_lag(self) -> None:
        """Sample the lag: the time from the hand passing half a submovement's way to the view
        showing the tool past half of it (beyond the person's own reaction time, which it knows).
        The mid-point is where the seen motion is unmistakably this submovement's: at its onset a
        tool still drifting the same way, or arriving from the previous command, would read as an
        instant response and lock the lag at 0 (teleop worlds 38880 and 38884 at 0.25 s, eighteenth
        session); an arm slower than the hand shows as the lag it adds. While no response shows, the
        lag is known to be at least the time waited so far: a person who moved and still sees
        nothing knows the picture is late, whatever an earlier sample said."""
        if self._watch is None:
            return
        tool, seen_from, direction, half, hand_half_at = self._watch
        v = self._view()
        waited = self.now - hand_half_at - self.subject.reaction_s
        if v is not None and float(np.dot(v.tools[tool] - seen_from, direction)) >= half:
            sample = max(0.0, waited)
            self.lag_s = sample if not self.stats.lag_samples else 0.5 * self.lag_s + 0.5 * sample
            self.stats.lag_samples.append(sample)
            self._watch = None
        elif waited > self.lag_s:
            self.lag_s = waited
            if waited > self.cfg.give_up_s:          # the motion never showed (blocked): stop watching it
                self._watch = None

    @property
    def mode(self) -> str:
        """How the person homes in at the lag it has observed (see the module's docstring)."""
        return "continuous" if self.lag_s < self.subject.reaction_s else "move_and_wait"

    def _settled(self, tool: int) -> bool:
        """The view shows ``tool`` at rest: its views of the last 0.15 s within 1 mm (tremor passes)."""
        recent = [s.tools[tool] for t, s in self._seen if t >= self._seen[-1][0] - 0.15]
        return len(recent) >= 2 and max(float(np.linalg.norm(p - recent[-1])) for p in recent) < 0.001

    def _responded(self, tool: int) -> bool:
        """The view shows the last submovement: the tool displaced by most of the hand's displacement."""
        seen_from, start, end = self._last_move[tool]
        D = float(np.linalg.norm(end - start))
        return D < 0.002 or float(np.linalg.norm(self._view().tools[tool] - seen_from)) >= 0.7 * D

    # ---------------------------------------------------------------------------- labels
    def _begin(self, label: SurgemeLabel, arm: int, intended: tuple, expected_s: float) -> None:
        self._end_segment()
        self.current = Segment(index=len(self.segments), label=label, arm=arm, start=self.now,
                               expected_s=max(expected_s, 0.2), intended=intended, transfer=self._transfers)
        self.segments.append(self.current)

    def _end_segment(self) -> None:
        if self.current is not None:
            self.current.end = self.now
            self.current = None

    # ---------------------------------------------------------------------------- motor primitives
    def _pause(self, seconds: float):
        for _ in range(int(round(seconds / self.cfg.tick_s))):
            yield

    def _hesitate(self):
        if self.rng.random() < self.subject.hesitation_p:
            self.stats.hesitations += 1
            yield from self._pause(self.rng.exponential(self.subject.hesitation_s))

    def _submove(self, tool: int, aim: np.ndarray, width: float, *, azimuth: float | None = None,
                 miss: bool = False):
        """One minimum-jerk submovement of the hand to ``aim`` (scatter from ``width``)."""
        h = self.hands[tool]
        start, az0 = h.pos.copy(), h.azimuth
        delta = np.asarray(aim) - start
        D = float(np.linalg.norm(delta))
        sd = width / 4.133 * (4.0 if miss else 1.0)
        end = np.asarray(aim) + self.rng.normal(0.0, sd, 3) * np.array([1.0, 1.0, 0.5])
        side = np.cross(delta, [0.0, 0.0, 1.0])
        n_side = float(np.linalg.norm(side))
        bump = side / n_side * self.rng.normal(0.0, self.subject.path_dev * D) if n_side > 1e-9 else np.zeros(3)
        T = self.subject.movement_time(D, width)
        n = max(1, int(round(T / self.cfg.tick_s)))
        self.stats.submovements += 1
        if self.first_motion is None:
            self.first_motion = self.now
        seen_from = self._view().tools[tool].copy()
        self._last_move[tool] = (seen_from, start, end)
        # a lag sample needs a tool seen at rest, so that the motion that shows is this one
        direction = delta / D if D > 1e-9 else np.zeros(3)
        half = 0.5 * float(np.dot(end - start, direction))       # half the way the hand will go
        watching = self._watch is None and D > 0.003 and half > 0.001 and self._settled(tool)
        for i in range(1, n + 1):
            s = i / n
            mj = 10 * s**3 - 15 * s**4 + 6 * s**5
            h.pos = start + (end - start) * mj + bump * math.sin(math.pi * s)
            if azimuth is not None:
                h.azimuth = az0 + (azimuth - az0) * mj
            if watching and float(np.dot(h.pos - start, direction)) >= half:
                self._watch, watching = (tool, seen_from, direction, half, self.now), False
            self._watch_lag()
            yield

    def _wait_until(self, cond, timeout_s: float | None = None):
        """Yield until ``cond()`` holds on the current view (True) or the look times out (False)."""
        end = self.now + (timeout_s if timeout_s is not None else self.cfg.give_up_s)
        while self.now < end:
            self._watch_lag()
            if cond():
                return True
            yield
        return False

    def _reach(self, tool: int, goal_fn, width: float, *, azimuth_fn=None, miss: bool = False):
        """Bring ``tool``'s seen pivot within ``width`` / 2 of ``goal_fn(view)``; True when it is there."""
        v = self._view()
        err = goal_fn(v) - v.tools[tool]
        if np.linalg.norm(err) <= width / 2 and self._settled(tool):
            return True
        az = azimuth_fn(v) if azimuth_fn is not None else None
        yield from self._submove(tool, self.hands[tool].pos + err, width, azimuth=az, miss=miss)   # primary
        for _ in range(6):
            if self.mode == "continuous":
                self.stats.modes["continuous"] += 1
                yield from self._pause(self.subject.reaction_s)
                outcome = yield from self._home(tool, goal_fn, width)
                if outcome != "lag":
                    return outcome == "there"
                continue                                  # the lag it just saw calls for move-and-wait
            self.stats.modes["move_and_wait"] += 1
            if not (yield from self._wait_until(lambda: self._settled(tool) and self._responded(tool))):
                return False
            v = self._view()
            err = goal_fn(v) - v.tools[tool]
            if np.linalg.norm(err) <= width / 2:
                return True
            self.stats.corrections += 1
            yield from self._submove(tool, self.hands[tool].pos + err, width)
        return False

    def _home(self, tool: int, goal_fn, width: float):
        """Crossover homing: hand velocity = omega * seen error, omega lowered for the observed lag.
        Returns "there", "lag" (the lag seen meanwhile calls for move-and-wait) or "timeout"."""
        tau = self.subject.reaction_s
        inside_since, end = None, self.now + self.cfg.give_up_s
        cap = self.cfg.max_hand_speed * self.cfg.tick_s
        while self.now < end:
            if self.mode != "continuous":
                return "lag"
            omega = self.subject.crossover_rad_s * tau / (tau + self.lag_s)
            v = self._view()
            e = goal_fn(v) - v.tools[tool]
            if np.linalg.norm(e) <= width / 2:
                inside_since = self.now if inside_since is None else inside_since
                if self.now - inside_since >= 0.2:
                    return "there"
            else:
                inside_since = None
            step = omega * e * self.cfg.tick_s
            n = float(np.linalg.norm(step))
            self.hands[tool].pos = self.hands[tool].pos + (step * cap / n if n > cap else step)
            self._watch_lag()
            yield
        return "timeout"

    def _grasp(self, tool: int, grip_fn, above_fn, held_fn, *, miss_p: float | None = None):
        """Descend onto the wall (``grip_fn``), close, look (``held_fn``); when it did not hold,
        open, go back above (``above_fn``) and try again, ``max_tries`` in all. True when held.
        ``miss_p``: the chance that an attempt is misaimed (drawn per attempt; None: never)."""
        for _ in range(self.cfg.max_tries):
            miss = miss_p is not None and self.rng.random() < miss_p
            if not (yield from self._reach(tool, grip_fn, self.cfg.grasp_width, miss=miss)):
                return False
            yield from self._set_jaw(tool, JAW_CLOSED)
            if (yield from self._wait_until(held_fn, timeout_s=self.subject.reaction_s + 1.0)):
                return True
            self.stats.regrasps += 1
            yield from self._set_jaw(tool, JAW_OPEN)
            yield from self._reach(tool, above_fn, self.cfg.reach_width)
        return False

    def _set_jaw(self, tool: int, angle: float):
        self.hands[tool].jaw_target = angle
        yield from self._wait_until(lambda: abs(self._view().jaws[tool] - angle) < math.radians(2.0))

    # ---------------------------------------------------------------------------- geometry
    def _grip(self, v: Scene, peg_index: int, toward: np.ndarray):
        """(pivot, azimuth, grip point) on ring ``peg_index`` at the vertex facing ``toward``
        (chosen once per grasp: a vertex that changed under a moving tool would turn the jaws)."""
        p = v.peg(peg_index)
        return ring_grip(p.centre, p.R, p.shape, toward, elevation=self.cfg.elevation, grip_depth=self.cfg.grip_depth)

    # ---------------------------------------------------------------------------- the task
    def refusals(self, peg) -> int:
        """How often the robot refused to grasp the ring ``peg`` is (by where it lies)."""
        return _near(peg.centre, self.refused_at, self.cfg.refused_m)

    def left_alone(self, position) -> bool:
        """Has the person given up a ring at ``position`` (x, y[, z], m): refused there
        ``give_up_refusals`` times?"""
        return _near(position, self.refused_at, self.cfg.refused_m) >= self.cfg.give_up_refusals

    def unshown(self, peg) -> bool:
        """Does the remote view (the overlay) show no ring where the replica has ``peg``? (False
        without an overlay.)"""
        if self.remote_rings is None:
            return False
        return _near(peg.centre, self.remote_rings, self.cfg.shown_m) == 0

    def _plan(self, v: Scene):
        # a ring the robot has refused to grasp (it cannot see it at rest: fallen against a pole,
        # tilted) is left for last, and left alone after give_up_refusals, as an FLS trainee
        # leaves a ring dropped out of reach: trying it again and again only repeats the refusal.
        # Before that, a ring the overlay does not show (the robot has not seen it: under the
        # blood) waits until the rings it shows are done: the robot would refuse it now, and at a
        # 5 s delay each refusal costs two round trips (world 38900: +48 s, nineteenth session)
        self.gave_up = False
        todo = [p for p in v.pegs if p.pole not in self.targets]
        reachable = [p for p in todo if not self.left_alone(p.centre)]
        free = [k for k in self.targets if v.free_pole(k)]
        if not reachable or not free or len(v.pegs) - len(todo) >= self.goal:
            self.gave_up = bool(free) and len(reachable) < len(todo) and len(v.pegs) - len(todo) < self.goal
            return None
        hand = self.subject.hand
        peg = min(reachable, key=lambda p: (self.refusals(p), self.unshown(p), float(np.linalg.norm(p.centre - v.tools[hand]))))
        placer = 1 - hand if self.handover else hand
        pole = min(free, key=lambda k: float(np.linalg.norm(v.pole_tips[k] - v.tools[placer])))
        return peg.index, pole

    def _task(self):
        # look first: a still picture of both tools (and, with it, the first move's lag sample)
        yield from self._wait_until(lambda: self._settled(0) and self._settled(1), timeout_s=5.0)
        while True:
            v = self._view()
            for h in (0, 1):                          # nothing held at a (re)start
                if v.held_by(h) is not None or self.hands[h].jaw_target < JAW_OPEN:
                    yield from self._set_jaw(h, JAW_OPEN)
            job = self._plan(self._view())
            if job is None:
                return
            yield from self._transfer(*job)
            self._transfers += 1

    def _hand_over(self, ring: int, p: int, q: int):
        """S4 and S5: tool ``p`` holding ``ring`` meets tool ``q``, which takes it; False: re-plan."""
        c, S = self.cfg, self.subject
        # S4 bring the tools together: the ring to the meeting point, the partner above its far vertex
        v = self._view()
        offset = v.held_by(p).centre - v.tools[p]
        meet = v.pole_tips.mean(axis=0) + v.up * (c.safe_height - POLE_HEIGHT)   # above the board's centre
        self._begin(L.BRING_TOGETHER, p, ("peg", ring), 2 * S.reaction_s + S.movement_time(
            float(np.linalg.norm(meet - v.held_by(p).centre)), c.reach_width) + S.movement_time(0.05, c.reach_width))
        yield from self._reach(p, lambda w: meet - offset, c.reach_width)
        v = self._view()
        side_q = v.tools[q] - v.peg(ring).centre
        partner_above = lambda w: self._grip(w, ring, side_q)[0] + w.up * c.approach_height  # noqa: E731
        self.hands[q].jaw_target = JAW_OPEN
        yield from self._reach(q, partner_above, c.reach_width, azimuth_fn=lambda w: self._grip(w, ring, side_q)[1])
        # S5 transfer: the partner grasps, the holder lets go and backs off
        self._begin(L.TRANSFER, p, ("peg", ring), 3 * S.reaction_s + S.movement_time(c.approach_height, c.grasp_width) + 1.2)
        if not (yield from self._grasp(q, lambda w: self._grip(w, ring, side_q)[0], partner_above,
                                       lambda: q in self._view().peg(ring).held_by)):
            return False
        yield from self._set_jaw(p, JAW_OPEN)
        v = self._view()
        away = v.tools[p] - v.peg(ring).centre
        away = v.tools[p] + away / max(float(np.linalg.norm(away)), 1e-6) * 0.03
        yield from self._reach(p, lambda w: away, c.reach_width)
        return self._view().held_by(q) is not None

    def _transfer(self, ring: int, pole: int):
        c, S = self.cfg, self.subject
        p, q = S.hand, 1 - S.hand
        v = self._view()
        if v.peg(ring) is None:
            return
        # S1 approach the peg: above its grip point, jaws open
        yield from self._hesitate()
        v = self._view()
        side_p = v.tools[p] - v.peg(ring).centre         # grasp on the side facing the tool
        above = lambda w: self._grip(w, ring, side_p)[0] + w.up * c.approach_height  # noqa: E731
        self._begin(L.APPROACH_PEG, p, ("peg", ring), S.reaction_s + S.movement_time(
            float(np.linalg.norm(above(v) - v.tools[p])), c.reach_width) + 0.3)
        self.hands[p].jaw_target = JAW_OPEN
        if not (yield from self._reach(p, above, c.reach_width, azimuth_fn=lambda w: self._grip(w, ring, side_p)[1])):
            return
        # S2 align and grasp: descend onto the wall, close, look
        self._begin(L.ALIGN_GRASP, p, ("peg", ring), S.reaction_s + S.movement_time(c.approach_height, c.grasp_width) + 0.6)
        if not (yield from self._grasp(p, lambda w: self._grip(w, ring, side_p)[0], above,
                                       lambda: self._view().held_by(p) is not None, miss_p=S.miss_p)):
            return
        # S3 lift to the safe height
        v = self._view()
        lift = v.tools[p] + v.up * (c.safe_height - PEG_HEIGHT / 2)
        self._begin(L.LIFT, p, ("peg", ring), S.reaction_s + S.movement_time(c.safe_height, c.reach_width) + 0.2)
        yield from self._reach(p, lambda w: lift, c.reach_width)
        if self._view().held_by(p) is None:
            return                                    # it slipped: re-plan from the view
        if self.handover and not (yield from self._hand_over(ring, p, q)):
            return
        q = q if self.handover else p                 # unilateral: the picking tool places it
        # S6 approach the pole: the ring above the pole tip
        v = self._view()
        offset = v.held_by(q).centre - v.tools[q]
        over = lambda w: w.pole_tips[pole] + w.up * (PEG_HEIGHT / 2 + 0.015) - offset  # noqa: E731
        self._begin(L.APPROACH_POLE, q, ("pole", pole), S.reaction_s + S.movement_time(
            float(np.linalg.norm(over(v) - v.tools[q])), c.reach_width))
        yield from self._reach(q, over, c.reach_width)
        # S7 drop: lower until the ring's bottom is 2 mm above the tip, open, back off, look
        self._begin(L.DROP, q, ("pole", pole), 2 * S.reaction_s + S.movement_time(0.015, c.drop_width) + 1.5)
        for attempt in range(c.max_tries):
            v = self._view()
            held = v.held_by(q)
            if held is None:
                return
            offset = held.centre - v.tools[q]
            release = lambda w: w.pole_tips[pole] + w.up * (PEG_HEIGHT / 2 + 0.002) - offset  # noqa: E731
            # the ring must be over the pole within the clearance: home on the ring, not the hand
            if not (yield from self._reach(q, release, c.drop_width)):
                return
            yield from self._set_jaw(q, JAW_OPEN)
            v = self._view()
            up_from = v.tools[q] + v.up * 0.02
            yield from self._reach(q, lambda w: up_from, c.reach_width)
            yield from self._wait_until(lambda: not self._view().peg(ring).moving, timeout_s=2.0)
            if self._view().peg(ring).pole == pole:
                return
            self.stats.redrops += 1
            return                                   # it fell beside the pole: re-plan picks it up
