"""The compact surgeme executor: one short primitive per surgeme, parameters resolved by vision.

A surgeme's parameter says *which* object (a point near it, robot base frame); the robot's own
vision says *where* it is now. Every call returns an :class:`Outcome`; nothing raises for a bad
surgeme. Refused (and reported, never executed): confidence below the surgeme's tau (the shared
``SURGEME_THRESHOLDS``), a label outside the repertoire, an order the executor's state makes
impossible (a DROP with nothing held, a TRANSFER before BRING_TOGETHER, ...), one out of the
task's order (a DROP during the carry: :mod:`pipeline.robot.task_order`), a target outside
the workspace, no fresh pose of the object meant, a grasp the vision cannot confirm.

Primitives (``tool`` is ``params.arm``; the other tool is the hand-over partner):

- S1 APPROACH_PEG: the ring at rest nearest the target (usable pose, at its resting height;
  none: look again in up to 3 fresh views before refusing); pick the ring vertex and shaft
  azimuth that put the jaws across the wall; go above the grip point.
- S2 ALIGN_GRASP: if its target names another ring at rest than S1's (more than 15 mm apart: S1
  is named early, from where the operator's reach was heading), approach that one first; then
  the ring's latest pose (a refreshed pose not at rest, or off the planned one by more than
  10 mm, is the jaws above it: S1's pose stands); descend to the grip point; close.
- S3 LIFT: lift to the safe height (the ring's track told where it went: ``VisionService.moved``);
  confirm with vision that the peg rose with the jaws (if unseen, the other tool clears the
  camera's sight of it, then the ring is carried to the hand-over point, S4's goal, and looked
  for there); if not, open and grasp again from a fresh view (up to ``max_regrasps``), from
  then on deeper there (``deeper_after_miss_m``), and from the second re-grasp on with the
  ring's yaw turned ``regrasp_yaw`` one way, then the other.
- S4 BRING_TOGETHER: the holding tool to the hand-over point; the partner beside it.
- S5 TRANSFER: the partner grasps the opposite vertex; the holder opens and backs off; confirm
  (a ring seen in depth in the partner's jaws); a ring that fell is picked up off the board by
  the partner (``_dropped_ring``, ``_pick_up``); the holder, free, heads back toward the seat it
  picked from while the partner works (``_park``).
- S6 APPROACH_POLE: the free pole nearest the target; the held ring above it.
- (S7 first: if its target names another free pole than S6's, more than 15 mm apart, the ring
  goes above that one: S6 is named early, from where the carry was heading.)
- S7 DROP: descend until the ring is just above the pole's tip (placement by the in-workspace
  calibration; no visual servo on the held ring yet); release; rise out of it and back off;
  confirm it sits on the pole (a ring at rest within 6 mm of its axis, up to 5 views; if unseen,
  the free tools clear the camera's sight of it, planned in the image, and 4 more); otherwise
  pick it up where it fell (within 3 cm of the pole, or lying loose on the board, on no pole,
  within ``fall_radius_m``: ``_fallen_ring``) and try again (``max_redrops``). Seated, the tool
  heads for its place beside the hand-over point (``_park``), ready for the next S4.

The executor tells the vision where its tools acted (``VisionService.disturb``/``forget_ring``):
a ring's pose taken before a tool acted near it no longer says where the ring is.

Units: metres, seconds, radians; all positions in the robot base frame.
"""

from __future__ import annotations

import math
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from calibration.transforms import rotation_about_z
from pipeline.geometry import nearest_off_pole, ring_grip, robust_grip_radius, shaft_direction
from pipeline.link import messages as m
from pipeline.link.messages import SURGEME_THRESHOLDS, SurgemeLabel
from pipeline.robot.task_order import TaskOrder


@dataclass(frozen=True)
class ExecutorConfig:
    peg_height: float = 0.012
    pole_height: float = 0.035
    grip_below_top: float = 0.002       # the jaw pivot sits this far below the ring's top
    # where a lift left a ring behind, every later grasp there goes this much deeper: the jaws
    # closed above the wall (seed 38765: the calibration's height error at one corner put the
    # grip point 0.9 mm over the ring's top, 27 grasps in a row; elsewhere it runs +-1 mm). No
    # deeper than that: the jaws' lowest corners sit 1.3 mm over the board at the nominal grip
    # (7.8 mm down the shaft from the grip point, 0.9 mm more for the jaw's thickness), 0.3 here
    deeper_after_miss_m: float = 0.0010
    # the partner's grip at the hand-over sits this far below the held ring's top: deeper than on
    # the board (nothing below the ring in the air), as deep as keeps the jaw tips within the
    # ring's height. The held ring's height is the grasp-time offset's, and a calibration's
    # height error at the seat carries into it (seed 38869: the partner's grip point 0.5-0.9 mm
    # over the ring's top, two rings dropped, at 2 mm below it)
    handover_below_top: float = 0.004
    grip_depth: float = 0.004           # grip point below the pivot along the shaft (the world's)
    elevation: float = math.radians(60.0)
    approach_height: float = 0.03       # above the grip point before descending
    safe_height: float = 0.065          # ring centre above the board while carrying
    handover_xy_board: tuple = (0.0, 0.0)
    target_match_m: float = 0.015       # an object must lie this close to the surgeme's target
    regrasp_match_m: float = 0.010      # a refreshed pose this far from the planned one is another object
    back_off_m: float = 0.03            # after letting go, the jaws back away this far along the shaft
    fall_radius_m: float = 0.06          # a ring dropped at the hand-over may land and bounce this far
    # from each hand-over on, no ring lies this close to the hand-over point (board x-y) unless
    # one is seen to fall there (VisionService.keep_clear; the nearest pole is 60 mm away)
    clear_radius_m: float = 0.03
    # a box over the held ring's image whose pose puts its ring this far under it is another
    # ring (_could_be_held): the held ones read 2-16 mm over it, fallen ones 50 mm under
    held_below_m: float = 0.02
    # ring centre to pole axis, seen, for the drop's check: a flat ring at rest nearer a pole than
    # a ring beside it can be (geometry.nearest_off_pole: 9.4 mm for a triangle, 12.0 for a
    # hexagon) can only be on it; less ``seated_margin_m`` for the pose's error, and never under
    # ``seated_tolerance_m`` (the clearance is 2.5 mm). A seated hexagon under the blood was seen
    # 7.8 mm off the axis (world 39289: released 1.3 mm off, called "not seated" at 6 mm, then
    # lifted off its pole by the re-drop and released 7.7 mm off)
    seated_tolerance_m: float = 0.006
    seated_margin_m: float = 0.002
    settle_s: float = 0.3               # after a release, before looking: a ring slides down a pole in ~0.1 s
    # an S2 with no S1 since the transfer began is a missed short approach (not a mislabel of
    # the reach) when the tool tip is already this near the ring it names, in x-y (task_order)
    short_approach_m: float = 0.03
    # clearing the camera's sight of a ring before a second look (_clear_sight): its image is
    # its rim at this radius (the triangle's 13.75 mm circumradius and a margin), a tool's image
    # must keep this far from it, and a tool moved for it stays this high over the board
    sight_ring_m: float = 0.016
    sight_clear_px: float = 8.0
    sight_floor_m: float = 0.045
    # fresh views S1 (or an S2 standing in for it) waits for a ring at rest near its target
    # before refusing "no fresh peg" (_find_peg_looking)
    look_before_refusing: int = 3
    max_regrasps: int = 3
    regrasp_yaw: float = math.radians(12.0)
    max_redrops: int = 2
    # a tool set free moves on, while the other works, toward where its next surgeme will
    # start: ``ready_gap_m`` from the hand-over point toward the seat it picked from (after the
    # hand-over, at safe height) or toward its own side (after a drop, at a partner's approach
    # height) (_park). Off, the next S1 (S4) starts from where the last surgeme left the tool
    park_free_tool: bool = True
    ready_gap_m: float = 0.04
    # a move through a corner (out of a ring, then aside) turns within this of it (_move_through)
    blend_m: float = 0.005
    jaw_open: float = math.radians(25.0)
    jaw_closed: float = math.radians(2.0)
    # the workspace: a box in the base frame (min, max), from the robot's set-up (the board
    # lies 0.1-0.3 m in front of the base, 5 cm below it)
    workspace_min: tuple = (0.05, -0.15, -0.10)
    workspace_max: tuple = (0.35, 0.15, 0.15)


@dataclass
class Outcome:
    """What happened to one surgeme."""

    seq: int
    label: SurgemeLabel
    status: m.Outcome
    reason: str = ""
    started: float = 0.0
    finished: float = 0.0
    recoveries: int = 0
    failure: str = ""        # class for the report: missed_grasp, dropped, misplaced, lost_track, refused
    # world seconds of this surgeme by activity (:data:`ACTIVITIES`): where its time went
    spent: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return self.finished - self.started


#: What the executor spends world time on: tools moving ("motion", at the arm's speed and
#: acceleration limits), jaws opening or closing ("jaw"), waiting for a processed frame taken
#: after a given moment ("view": the camera period plus the vision's latency) and letting a
#: released ring come to rest ("settle").
ACTIVITIES = ("motion", "jaw", "view", "settle")


@dataclass
class _Hold:
    track: int                # the peg's track id when grasped
    offset: np.ndarray        # peg centre minus the tool's believed pivot (base frame)
    shape: str
    R_peg: np.ndarray         # the peg's rotation when grasped (base frame)
    seat: np.ndarray | None = None      # where the ring lay when this tool took it (base frame)


class Executor:
    """Executes surgemes on the world's tools, seeing through ``vision``, timed by ``runtime``.

    Args:
        arm: the tool driver (``command(tool, tip=, azimuth=, jaw=)`` and
            ``tool_reading(tool) -> (tip, azimuth, jaw, arrived)``), robot base frame.
        runtime: the :class:`~pipeline.robot.runtime.RobotRuntime` (advance, wait_for_view).
        vision: the ``VisionService`` (store, queries, ``T_base_board``).
    """

    def __init__(self, arm, runtime, vision, *, config: ExecutorConfig | None = None) -> None:
        self.arm, self.rt, self.vision = arm, runtime, vision
        self.cfg = config or ExecutorConfig()
        self.hold: dict[int, _Hold] = {}
        self.plan: dict[int, dict] = {}         # per tool: the peg chosen by APPROACH_PEG
        self.order = TaskOrder()                # the transfer's surgeme order (task_order)
        self.missed_at: list[np.ndarray] = []   # ring centres (base frame) where a lift left the ring behind
        self.state = m.ExecutorState.IDLE
        self.current: m.Surgeme | None = None
        self.outcomes: list[Outcome] = []
        self.spent: dict[str, float] = defaultdict(float)     # world s by activity, since start
        # diagnosis only: called as on_event(name, fields) when the jaws have closed on a ring at
        # rest ("grasp"), before the lift's hold check ("lift"), when the partner's jaws have
        # closed at the hand-over ("handover") and just before the jaws open over a pole
        # ("release"), so that a harness can read the world's truth then (``run.TruthProbe``)
        self.on_event = None

    def holding(self) -> tuple[int, ...]:
        """The tools that hold a ring, or have closed on one that the lift has not yet confirmed."""
        return tuple(k for k in (0, 1) if k in self.hold or "offset" in self.plan.get(k, {}))

    # ---------------------------------------------------------------------------- frames and geometry
    @property
    def up(self) -> np.ndarray:
        """The board's normal in the base frame."""
        return self.vision.T_base_board[:3, 2]

    def _board(self, p_base: np.ndarray) -> np.ndarray:
        T = self.vision.T_base_board
        return T[:3, :3].T @ (np.asarray(p_base) - T[:3, 3])

    def _base(self, p_board: np.ndarray) -> np.ndarray:
        T = self.vision.T_base_board
        return T[:3, :3] @ np.asarray(p_board) + T[:3, 3]

    def _grip(self, centre: np.ndarray, R_peg: np.ndarray, shape: str, toward: np.ndarray, *,
              on_board: bool = False) -> tuple[np.ndarray, float, np.ndarray]:
        """(pivot, azimuth, grip point) to grasp a ring at the vertex nearest ``toward``
        (:func:`pipeline.geometry.ring_grip` with this executor's tool model): a ring at rest
        (``on_board``) ``grip_below_top`` under its top, deeper where a lift has left a ring
        behind before (:attr:`missed_at`); a ring in the air ``handover_below_top``."""
        if not on_board:
            below = self.cfg.handover_below_top
        else:
            missed = any(np.linalg.norm(np.asarray(centre)[:2] - q[:2]) <= self.cfg.target_match_m for q in self.missed_at)
            below = self.cfg.grip_below_top + (self.cfg.deeper_after_miss_m if missed else 0.0)
        # the grip point with the most room for the pose's and the arm's errors (a triangle's
        # vertex narrows: world 39065, three grasps at its mid-wall closed 2.3-3.0 mm beside the
        # vertex's axis, past the 1.7 mm the wall leaves there; 2.1 mm at robust_grip_radius)
        return ring_grip(centre, R_peg, shape, toward, elevation=self.cfg.elevation, grip_depth=self.cfg.grip_depth,
                         grip_below_top=below, peg_height=self.cfg.peg_height, radius=robust_grip_radius(shape))

    # ---------------------------------------------------------------------------- motion
    def _move(self, tool: int, tip: np.ndarray, *, azimuth: float | None = None, timeout_s: float = 6.0) -> bool:
        return self._move_both({tool: (tip, azimuth)}, timeout_s)

    @contextmanager
    def _spending(self, activity: str):
        """Count the world time the block takes as ``activity``'s (:data:`ACTIVITIES`)."""
        t0 = self.rt.now
        try:
            yield
        finally:
            self.spent[activity] += self.rt.now - t0

    def _move_both(self, targets: dict[int, tuple[np.ndarray, float | None]], timeout_s: float = 6.0) -> bool:
        """Move several tools at once ({tool: (tip, azimuth or None)}); True when all arrived."""
        for tool, (tip, az) in targets.items():
            self.arm.command(tool, tip=np.asarray(tip, float), azimuth=az)
        end = self.rt.now + timeout_s
        with self._spending("motion"):
            while self.rt.now < end:
                self.rt.advance(self.rt.tick_s)
                if all(self.arm.tool_reading(t)[3] for t in targets):
                    return True
        return False

    def _move_through(self, tool: int, waypoints: list[np.ndarray], timeout_s: float = 6.0) -> bool:
        """Move ``tool`` through ``waypoints`` (base frame) without stopping at the inner ones:
        the next is commanded once the tool is within ``blend_m`` of the current, so it turns
        the corner instead of braking to a halt and starting again (~0.1 s saved per corner at
        the arm's 0.1 m/s and 1 m/s^2). True when it arrived at the last."""
        end = self.rt.now + timeout_s
        with self._spending("motion"):
            for p in waypoints[:-1]:
                self.arm.command(tool, tip=np.asarray(p, float))
                while self.rt.now < end and np.linalg.norm(self._tip(tool) - p) > self.cfg.blend_m:
                    self.rt.advance(self.rt.tick_s)
        return self._move(tool, waypoints[-1], timeout_s=max(end - self.rt.now, 0.0))

    def _jaw(self, tool: int, angle: float) -> None:
        """Open or close ``tool``'s jaws to ``angle`` and wait (at most 1 s) until they are there;
        the tool's position is not waited for (a parked tool may still be moving: _park)."""
        self.arm.command(tool, jaw=angle)
        end = self.rt.now + 1.0
        with self._spending("jaw"):
            while self.rt.now < end and abs(self.arm.tool_reading(tool)[2] - angle) > 1e-3:
                self.rt.advance(self.rt.tick_s)

    def _park(self, tool: int, ready: np.ndarray) -> None:
        """Send the free ``tool`` to ``ready`` (base frame) without waiting: it moves while the
        other tool works, and the next surgeme's first move overrides it wherever it has got to."""
        if self.cfg.park_free_tool and tool not in self.hold and self._in_workspace(ready):
            self.arm.command(tool, tip=np.asarray(ready, float))

    def _fresh_view(self) -> bool:
        with self._spending("view"):
            return self.rt.wait_for_view(newer_than=self.rt.now, timeout_s=4.0)

    def _settle(self, seconds: float) -> None:
        """Let ``seconds`` of world time pass (none if <= 0)."""
        if seconds > 0:
            with self._spending("settle"):
                self.rt.settle(seconds)

    def _tell(self, event: str, **fields) -> None:
        """Report ``event`` to ``on_event`` (diagnosis), if a harness listens."""
        if self.on_event is not None:
            self.on_event(event, fields)

    def _tip(self, tool: int) -> np.ndarray:
        return self.arm.tool_reading(tool)[0]

    # ---------------------------------------------------------------------------- checks
    def _in_workspace(self, p: np.ndarray) -> bool:
        return bool(np.all(p >= np.array(self.cfg.workspace_min)) and np.all(p <= np.array(self.cfg.workspace_max)))

    def _refuse(self, s: m.Surgeme, reason: str, started: float) -> Outcome:
        return Outcome(s.seq, s.label, m.Outcome.REFUSED, reason, started, self.rt.now, failure="refused")

    def check(self, s: m.Surgeme) -> str:
        """Why ``s`` cannot be executed now ("" if it can)."""
        if s.label not in SURGEME_THRESHOLDS:
            return f"label {s.label!r} is not in this executor's repertoire"
        tau = SURGEME_THRESHOLDS[s.label]
        if s.confidence < tau:
            return f"confidence {s.confidence:.2f} below tau {tau:.2f}"
        if not self._in_workspace(np.asarray(s.params.target)):
            return f"target {np.round(s.params.target, 3).tolist()} outside the workspace"
        tool, other = s.params.arm, 1 - s.params.arm
        L = SurgemeLabel
        if s.label in (L.APPROACH_PEG, L.ALIGN_GRASP) and tool in self.hold:
            return f"tool {tool} already holds a peg"
        if s.label is L.LIFT and "offset" not in self.plan.get(tool, {}):
            return "LIFT with nothing grasped" if tool not in self.hold else f"tool {tool} has already lifted its peg"
        if s.label in (L.BRING_TOGETHER, L.APPROACH_POLE, L.DROP) and tool not in self.hold:
            return f"{s.label.name} with nothing held by tool {tool}"
        if s.label is L.TRANSFER and (tool not in self.hold or other in self.hold or self.order.last is not L.BRING_TOGETHER):
            return "TRANSFER needs tool {0} holding, tool {1} free and BRING_TOGETHER first".format(tool, other)
        if s.label is L.TRANSFER and "pivot" not in self.plan.get(other, {}):
            # a surgeme for the partner after BRING_TOGETHER (a wrong label) replaced its hand-over
            # plan (the paper's live recognition figures, seed 38800 at 5 s: a KeyError killed the
            # trial); the task order now refuses such a surgeme first: a last guard against a raise
            return f"TRANSFER: tool {other}'s hand-over approach was replaced since BRING_TOGETHER"
        reason = self.order.why_not(s.label)
        if reason and s.label is L.ALIGN_GRASP and float(np.linalg.norm(
                self._tip(tool)[:2] - np.asarray(s.params.target)[:2])) < self.cfg.short_approach_m:
            reason = self.order.why_not(s.label, short_approach=True)
        return reason

    def forget(self) -> None:
        """After a reset, or between scripted transfers: nothing held, planned or under way."""
        self.hold.clear()
        self.plan.clear()
        self.order.forget()

    # ---------------------------------------------------------------------------- entry point
    def execute(self, s: m.Surgeme) -> Outcome:
        """Execute ``s`` (or refuse it); the outcome is also appended to :attr:`outcomes`."""
        started, before = self.rt.now, dict(self.spent)
        reason = self.check(s)
        if reason:
            out = self._refuse(s, reason, started)
        else:
            self.state, self.current = m.ExecutorState.EXECUTING, s
            out = getattr(self, f"_{s.label.name.lower()}")(s, started)
            self.state, self.current = m.ExecutorState.IDLE, None
        if out.status is m.Outcome.SUCCESS:
            self.order.executed(s.label)
        elif out.status is m.Outcome.REFUSED:
            self.order.refused(s.label)
        out.finished = self.rt.now
        out.spent = {a: round(self.spent[a] - before.get(a, 0.0), 3) for a in ACTIVITIES}
        self.outcomes.append(out)
        return out

    def status(self) -> m.ExecutorStatus:
        last = self.outcomes[-1] if self.outcomes else None
        last_seq = last.seq if last else 0
        recent = {o.seq: o.status for o in self.outcomes[-m.EARLIER_OUTCOMES - 1:]}
        return m.ExecutorStatus(state=self.state, current_seq=self.current.seq if self.current else 0,
                                current_label=self.current.label if self.current else None,
                                last_seq=last_seq, last_outcome=last.status if last else m.Outcome.NONE,
                                earlier=m.ExecutorStatus.earlier_of(recent, last_seq))

    def _ok(self, s, started, recoveries=0) -> Outcome:
        return Outcome(s.seq, s.label, m.Outcome.SUCCESS, "", started, self.rt.now, recoveries)

    def _fail(self, s, started, reason, failure, recoveries=0) -> Outcome:
        return Outcome(s.seq, s.label, m.Outcome.FAILED, reason, started, self.rt.now, recoveries, failure)

    # ---------------------------------------------------------------------------- S1-S3
    def _find_peg(self, near: np.ndarray, exclude: set = frozenset()):
        """The usable ring at rest nearest ``near`` (within ``target_match_m``), at its resting
        height (under the blood the depth reads the surface, not the ring), or None."""
        peg = self.vision.nearest("peg", near, exclude=exclude, resting=True)
        if peg is None or not self._within_match(peg, near):
            return None
        return peg

    def _find_peg_looking(self, near: np.ndarray):
        """:meth:`_find_peg`, looking again in up to ``look_before_refusing`` fresh views while it
        finds none: a ring under the blood misses frames, and a refusal costs the operator a reset
        and a redo (world 39025 at 0 s: the first sync came from the one view that showed a
        submerged ring, whose track then jumped to a false ring on a tool; the S1 and its S2
        stand-in, sent 1 s later, found no fresh pose and were refused; seen again 3 s later)."""
        peg = self._find_peg(near)
        for _ in range(self.cfg.look_before_refusing):
            if peg is not None:
                break
            self._fresh_view()
            peg = self._find_peg(near)
        return peg

    def _approach_peg(self, s: m.Surgeme, started: float) -> Outcome:
        tool = s.params.arm
        peg = self._find_peg_looking(np.asarray(s.params.target))
        if peg is None:
            return self._refuse(s, "no fresh peg within 15 mm of the target", started)
        if not self._approach(tool, peg):
            return self._fail(s, started, "tool did not reach the approach point", "missed_grasp")
        return self._ok(s, started)

    def _approach(self, tool: int, peg) -> bool:
        """Plan the grasp of ``peg`` (a stored pose at rest) and bring ``tool`` above it, jaws open."""
        toward = self._tip(tool) - peg.position        # grasp on the side facing the tool
        pivot, az, _ = self._grip(peg.position, peg.pose.rotation, peg.pose.shape or "hex", toward, on_board=True)
        self.plan[tool] = {"track": peg.key, "toward": toward, "where": peg.position.copy(), "seen": peg}
        if not self._move(tool, pivot + self.up * self.cfg.approach_height, azimuth=az):
            return False
        self.arm.command(tool, jaw=self.cfg.jaw_open)
        return True

    def _grasp_once(self, tool: int, views: int = 3, *, look_first: bool = True, yaw_offset: float = 0.0) -> bool:
        """Refresh the planned peg's pose, descend, close. False if no usable pose of the peg
        comes in ``views`` processed frames (after a missed grasp only a pose taken since counts).
        ``look_first=False`` takes the latest view as it is (the first grasp, right after S1:
        frames came in during the approach, and waiting for another costs ~1 s)."""
        plan = self.plan[tool]
        peg = None
        for k in range(views):
            if k > 0 or look_first:
                self._fresh_view()
            # the planned track's latest pose, if it still shows that ring at rest (with the tool
            # hovering over it, a track may take in the jaws), else the ring at rest seen there
            peg = self.vision.store.get(plan["track"]) if plan["track"] is not None else None
            peg = self.vision.resting(peg) if peg is not None and self.vision.usable(peg) else None
            if peg is None or np.linalg.norm(peg.position[:2] - plan["where"][:2]) > self.cfg.regrasp_match_m:
                peg = self._find_peg(plan["where"])
            if peg is None and plan.get("seen") is not None and self.vision.usable(plan["seen"]):
                peg = plan["seen"]      # the store keeps a track's latest pose only; this one is still good
            if peg is not None:
                break
        if peg is None:
            return False
        R = peg.pose.rotation
        if yaw_offset:
            # about the board's normal: the ring's yaw taken ``yaw_offset`` further (a re-grasp)
            Tb = self.vision.T_base_board[:3, :3]
            R = Tb @ rotation_about_z(yaw_offset) @ Tb.T @ R
        pivot, az, _ = self._grip(peg.position, R, peg.pose.shape or "hex", plan["toward"], on_board=True)
        self._jaw(tool, self.cfg.jaw_open)
        self._move(tool, pivot + self.up * self.cfg.approach_height, azimuth=az)
        self.vision.disturb(peg.position, self.rt.now)      # the jaws may push the ring from here on
        self._move(tool, pivot, azimuth=az)
        self._jaw(tool, self.cfg.jaw_closed)
        # the closing jaws may have pushed it: a view taken during the descent is past too
        self.vision.disturb(peg.position, self.rt.now)
        self._tell("grasp", tool=tool, centre=peg.position.copy(), R=R.copy(),
                   shape=peg.pose.shape or "hex")
        self.plan[tool].update(track=peg.key, where=peg.position.copy(), shape=peg.pose.shape or "hex",
                               R=R.copy(), offset=peg.position - self._tip(tool), seen=None,
                               box=self.vision.track_box(peg.key))
        return True

    def _align_grasp(self, s: m.Surgeme, started: float) -> Outcome:
        # S2 is named from where the operator's tool descends, S1 from where its reach was
        # heading (early, a guess): a descent onto another ring than S1's re-plans onto that one.
        # An S2 with no S1 before it (a recogniser that missed a short approach, as after a reset
        # when the tool is already over the ring) makes the approach itself: the descent names
        # the ring, and refusing it would only make the surgeon redo the step, unrecognised again
        tool, target = s.params.arm, np.asarray(s.params.target)
        if "where" not in self.plan.get(tool, {}):
            peg = self._find_peg_looking(target)
            if peg is None:
                return self._refuse(s, "no fresh peg within 15 mm of the target (ALIGN_GRASP with no APPROACH_PEG)", started)
            if not self._approach(tool, peg):
                return self._fail(s, started, "tool did not reach the approach point", "missed_grasp")
        elif np.linalg.norm(target[:2] - self.plan[tool]["where"][:2]) > self.cfg.target_match_m:
            other = self._find_peg(target)
            if other is not None and other.key != self.plan[tool]["track"]:
                if not self._approach(tool, other):
                    return self._fail(s, started, "tool did not reach the approach point", "missed_grasp")
        if not self._grasp_once(s.params.arm, look_first=False):
            return self._fail(s, started, "the peg is no longer seen", "lost_track")
        return self._ok(s, started)

    def _held_peg_seen(self, tool: int, predicted: np.ndarray, origin: np.ndarray | None = None,
                       views: int = 3, *, behind_counts: bool = True) -> bool:
        """Is the ring in ``tool``'s jaws? In one of the next ``views`` processed frames, a peg
        box covers the image of where the held ring should be and, given ``origin`` (where it
        sat), no *other* peg box still covers the image of that seat; a box whose track's pose
        in that frame is at rest is not the held ring (seen from the camera, a point above a ring
        lying on the board can fall inside its box: the ring left on its seat at a lift, or one
        that fell straight down from the hand-over point, seed 32007). After a lift (``origin``
        given) only a ring at rest on that seat (within ``target_match_m``) is ruled out so: the
        lifted ring, 6 cm up, can overlap in the image a ring lying 3 cm further back, whose
        box then covers the held one's (seed 38636: two lifts that held called misses; the seat
        check below still catches a ring left behind). ``behind_counts=False`` rules out every
        box whose track is at rest: the lift's first looks, where a ring at rest behind is as
        likely the only box there (world 39130: a grasp that missed, its ring left on the seat
        under the jaws, unseen; a ring at rest 45 mm further back covered the lifted point and
        the lift was called held; the hand-over then had nothing to take). Nor is a box whose
        track's pose puts its ring well under the held point, and with no ``origin`` (the
        hand-over) only a box whose track was seen in depth in that view counts
        (:meth:`_could_be_held`). After a lift that carried the ring aside (S3's: 3 cm, not a
        pick-up's, straight up), a track whose pose in that view puts its ring on the seat,
        whatever its height's source, is the ring left there (world 39519 with its
        board fix off: a missed ring under the blood, its height the seated prior, 3.5 mm from
        the seat; its box covered the lifted point and the seat check found no *other* box; on
        worlds 39584-39586 every track that confirmed a held lift lay 24-35 mm from the seat)."""
        # carried aside from its seat (S3's lift, the hand-over point), not straight up (a pick-up)
        aside = origin is not None and float(np.linalg.norm(np.asarray(predicted)[:2] - np.asarray(origin)[:2])) > \
            self.cfg.target_match_m
        for _ in range(views):
            t_view = self.rt.now
            self._fresh_view()
            # the lifted ring is nearer the camera, half hidden by the jaws: a generous margin
            held = self.vision.tracks_covering("peg", predicted, margin_px=12.0)
            held = {k for k in held if not self._at_rest_since(k, t_view, near=origin if behind_counts else None)
                    and not (aside and self._seen_at(k, t_view, origin))
                    and self._could_be_held(k, t_view, predicted, in_depth_only=origin is None)}
            if not held:
                continue
            if origin is not None and self.vision.tracks_covering("peg", origin) - held:
                return False
            return True
        return False

    def _could_be_held(self, track: int, since: float, predicted: np.ndarray, *, in_depth_only: bool) -> bool:
        """Can ``track``, whose box covers the image of ``predicted`` (where the held ring should
        be), be the held ring? Not if its pose taken after ``since`` puts the ring more than
        ``held_below_m`` under that point, measured in depth (a ring still falling, or lying on
        another). Never with no pose of it since: its box alone is no proof (world 39519, its
        board plane read high, lift probe with the fix off: 5 missed lifts called held, each by
        a box whose track had no pose in that view, 0.4-1.2 s old, the ring left on its seat or a
        box on the tool; on worlds 39584-39586, 18 of 18 lifts that held were confirmed by a
        track posed in that very view, 1 mm under to 28 mm over the held point).
        ``in_depth_only``: only if such a pose, measured in depth, says so (with no depth its
        height is the seated prior). The camera
        looks down on the hand-over point almost straight, and a ring fallen from the jaws lies
        under their image, its box over it: with a partner's grip pushed 6 mm off (worlds
        39250, 39256, 39257; benchmarks/probe_handover_miss.py), 6 of 8 falls were called held, each such ring seen with no depth, 50 mm
        low, or with no pose in that view; every ring held there, 14 of 14, was seen in depth 2-12
        mm over its grip point. Where a lift rose, a held ring low over the blood may have no
        depth (seed 32021): those looks leave ``in_depth_only`` off."""
        s = self._posed_since(track, since)
        if s is None:
            return False
        if s.pose.height_source == "prior":
            return not in_depth_only
        return float(np.dot(np.asarray(predicted) - s.position, self.up)) <= self.cfg.held_below_m

    def _seen_at(self, track: int, since: float, seat: np.ndarray) -> bool:
        """Does ``track``'s pose, taken after ``since``, put its ring within ``target_match_m``
        (x-y) of ``seat``, its height measured or not? (A ring lifted 6 cm and carried 3 cm
        aside reads there only with no depth, and only where the camera's ray through it meets
        the seated height at the seat: then its image is the seat's too.)"""
        s = self._posed_since(track, since)
        return s is not None and self._within_match(s, seat)

    def _at_rest_since(self, track: int, since: float, near: np.ndarray | None = None) -> bool:
        """Does ``track``'s pose, taken after ``since``, show a ring at rest, its height measured
        (and, given ``near``, within ``target_match_m`` of it in x-y)? (A ring in the jaws with
        too little depth gets the seated height as a prior: at rest by its numbers, in the air in
        fact; seed 32021.)"""
        s = self._posed_since(track, since)
        return (s is not None and s.pose.height_source != "prior" and self.vision.resting(s) is not None
                and (near is None or self._within_match(s, near)))

    def _posed_since(self, track: int, since: float):
        """``track``'s stored pose if it was taken after ``since`` (world s), else None."""
        s = self.vision.store.get(track)
        return s if s is not None and s.pose.timestamp > since else None

    def _within_match(self, s, p: np.ndarray) -> bool:
        """Does stored pose ``s`` lie within ``target_match_m`` of base-frame point ``p`` in x-y?"""
        return float(np.linalg.norm(s.position[:2] - np.asarray(p)[:2])) <= self.cfg.target_match_m

    def _lift(self, s: m.Surgeme, started: float) -> Outcome:
        tool = s.params.arm
        for attempt in range(self.cfg.max_regrasps + 1):
            plan = self.plan[tool]
            top = self._tip(tool) + self.up * (self.cfg.safe_height - self.cfg.peg_height / 2)
            # then clear of its neighbours (seen from above it would overlap the ring it sat
            # beside), turning the corner once well above the pole (5 mm short of the top)
            aside = self._handover_point() - (top + plan["offset"])
            aside -= self.up * np.dot(aside, self.up)
            self._move_through(tool, [top, top + aside * min(1.0, 0.03 / max(np.linalg.norm(aside), 1e-6))])
            # where the ring is now, if it rose with the jaws: its track follows (VisionService.moved)
            self.vision.moved(plan["track"], plan.get("box"), plan["where"], self._tip(tool) + plan["offset"])
            self._tell("lift", tool=tool, attempt=attempt)
            if self._take_hold(tool):
                self.plan.pop(tool, None)
                return self._ok(s, started, recoveries=attempt)
            self.missed_at.append(plan["where"].copy())
            if attempt == self.cfg.max_regrasps:
                break
            # missed: the ring stayed behind; look again and grasp again, deeper (``_grip``); from
            # the second re-grasp on with the ring's yaw taken ``regrasp_yaw`` to one side, then
            # the other: a pose's yaw error stays from view to view (world 39130: a triangle 12-14
            # deg off in every view, three grasps at the same vertex closed 2.6 mm beside its
            # axis; the vertex leaves 2.1). Not at the first: most misses are not the yaw's (world
            # 39226: the deeper re-grasp alone held; turned first, it missed, and the turn that
            # then held left the held ring's yaw 9 deg off: the hand-over missed)
            turn = (0.0, 1.0, -1.0)[attempt % 3] * self.cfg.regrasp_yaw
            if not self._grasp_once(tool, yaw_offset=turn):
                break
        self._jaw(tool, self.cfg.jaw_open)
        self.plan.pop(tool, None)
        return self._fail(s, started, "the peg did not rise with the jaws", "missed_grasp", recoveries=attempt)

    def _take_hold(self, tool: int) -> bool:
        """After lifting the ring planned by the last grasp: if the vision confirms it is in the
        jaws, forget its seat and hold it (the offset measured on the seated ring holds while it
        is welded in the jaws)."""
        plan = self.plan[tool]
        centre = self._tip(tool) + plan["offset"]
        # where it rose, a box of a ring at rest behind it is no proof (_held_peg_seen): those
        # looks take only a ring that is not at rest; over the hand-over point no ring lies behind
        seen = self._held_peg_seen(tool, centre, origin=plan["where"], behind_counts=False)
        if not seen and self._clear_sight(centre, tools=(1 - tool,)):
            # the other tool's image over the lifted ring (world 38975 at 5 s: held, unseen in 3
            # views, the lift called a miss, the re-grasp found no ring at the seat: an error
            # recovery); look again with it moved aside
            seen = self._held_peg_seen(tool, centre, origin=plan["where"], behind_counts=False)
        if not seen:
            # the detector can miss a ring in the jaws against one background for every view
            # (world 39048: held, 890 px in sight, no box in 3 views, then an aspect-ratio reject;
            # the re-grasp found its seat empty, S3 failed): carry it to the hand-over point,
            # where S4 takes it anyway, and look there
            self._move(tool, self._handover_point() - plan["offset"])
            centre = self._tip(tool) + plan["offset"]
            seen = self._held_peg_seen(tool, centre, origin=plan["where"])
        if not seen:
            return False
        self._forget_seat(plan["track"], plan["where"])
        self.hold[tool] = _Hold(track=plan["track"], offset=plan["offset"].copy(), shape=plan.get("shape", "hex"),
                                R_peg=plan["R"].copy(), seat=plan["where"].copy())
        return True

    def _forget_seat(self, track: int | None, where: np.ndarray) -> None:
        """The ring is in the jaws: every pose of it at its seat is a ghost, including those of
        frames taken between the grasp's start and the lift (the ring still sat there)."""
        self.vision.forget_ring(track, where, self.rt.now)

    # ---------------------------------------------------------------------------- S4-S5
    def _shaft_image(self, tip: np.ndarray, azimuth: float):
        """(uv (M, 2) px, radius (M,) px) of a tool with its jaw pivot at ``tip`` (base frame)
        and shaft ``azimuth``: points every ~3 mm from the jaw tips (12 mm below the pivot) to
        the shaft's top (312 mm up it, the world's grasper), each with its half-width in the
        image (the shaft's 3.5 mm radius, the jaws' 5 mm); None without a camera model."""
        along = np.linspace(-0.012, 0.312, 109)
        pts = np.asarray(tip, float) + along[:, None] * shaft_direction(azimuth, self.cfg.elevation)
        seen = self.vision.image_of(pts)
        if seen is None:
            return None
        uv, z, fx = seen
        radius = np.where(along < 0.012, 0.005, 0.0035) * fx / np.maximum(z, 1e-3)
        ok = np.isfinite(uv).all(axis=1) & (z > 0)
        return uv[ok], radius[ok]

    def _sight_clearance(self, ring_uv: np.ndarray, tip: np.ndarray, azimuth: float) -> float:
        """The smallest image distance (px) from the ring's image points ``ring_uv`` to the
        tool's (shaft and jaws, their widths taken off); +inf without a camera model."""
        shaft = self._shaft_image(tip, azimuth)
        if shaft is None or not len(shaft[0]) or not len(ring_uv):
            return math.inf
        uv, radius = shaft
        d = np.linalg.norm(ring_uv[:, None, :] - uv[None, :, :], axis=2) - radius[None, :]
        return float(d.min())

    def _clear_sight(self, point: np.ndarray, tools: tuple[int, ...] = (0, 1)) -> bool:
        """Move each free tool of ``tools`` whose image covers the ring at ``point`` (base frame,
        its centre) the least distance that uncovers it by ``sight_clear_px`` in the image,
        from the hand-eye calibration and the camera's intrinsics: across its shaft, back along
        it and up, never below ``sight_floor_m`` over the board (above the poles), inside the
        workspace; the best it can if no candidate uncovers it. Both tools at once; True if any moved.

        Before the twenty-second session the tool that let go moved 4 cm up and back along its
        shaft, the idle partner 4 cm across its own: from this camera, up moves a tool's image
        over the rings beyond it (world 38957 at 5 s: the ring seated on its pole, its visible
        pixels 320 -> 130 of ~750 after the clear-out, unseen in 10 views: "not on the pole")."""
        rim = np.array([[math.cos(a), math.sin(a), 0.0] for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)])
        ring_pts = np.concatenate([point + rim @ self.vision.T_base_board[:3, :3].T * self.cfg.sight_ring_m + self.up * h
                                   for h in (0.0, self.cfg.peg_height / 2)])
        seen = self.vision.image_of(ring_pts)
        if seen is None:
            return False
        ring_uv = seen[0][np.isfinite(seen[0]).all(axis=1)]
        lo, hi = np.array(self.cfg.workspace_min), np.array(self.cfg.workspace_max)
        moves = {}
        for tool in tools:
            if tool in self.hold:
                continue
            tip, az = self.arm.tool_reading(tool)[:2]
            if self._sight_clearance(ring_uv, tip, az) >= self.cfg.sight_clear_px:
                continue
            back = shaft_direction(az, self.cfg.elevation)
            back = back - self.up * float(back @ self.up)
            back /= max(float(np.linalg.norm(back)), 1e-9)
            side = np.cross(self.up, back)
            best = None                      # (uncovered?, -distance or clearance, tip)
            for a in (0.0, 0.03, -0.03, 0.05, -0.05, 0.08, -0.08):
                for b in (0.0, 0.04, 0.08):
                    for u in (0.0, 0.03, 0.06):
                        cand = tip + side * a + back * b + self.up * u
                        cand = cand + self.up * max(0.0, self.cfg.sight_floor_m - float(self._board(cand)[2]))
                        cand = np.clip(cand, lo, hi)
                        c = self._sight_clearance(ring_uv, cand, az)
                        key = (True, -float(np.linalg.norm(cand - tip))) if c >= self.cfg.sight_clear_px else (False, c)
                        if best is None or key > best[0]:
                            best = (key, cand)
            moves[tool] = (best[1], None)
        if moves:
            self._move_both(moves)
        return bool(moves)

    def _handover_point(self) -> np.ndarray:
        x, y = self.cfg.handover_xy_board
        return self._base(np.array([x, y, self.cfg.safe_height]))

    def _ready_point(self, side: np.ndarray, height: float) -> np.ndarray:
        """Where a free tool waits (base frame): ``ready_gap_m`` (x-y) from the hand-over point
        toward ``side`` (a base-frame point), ``height`` over the board."""
        meet = self._board(self._handover_point())
        away = self._board(side)[:2] - meet[:2]
        away *= self.cfg.ready_gap_m / max(float(np.linalg.norm(away)), 1e-6)
        return self._base(np.array([*(meet[:2] + away), height]))

    def _ready_for_handover(self, tool: int) -> np.ndarray:
        """Where ``tool``, free, waits for the next hand-over: on the side it stands, at the
        height of a partner's approach (:meth:`_ready_point`)."""
        return self._ready_point(self._tip(tool), self.cfg.safe_height + self.cfg.approach_height)

    def _bring_together(self, s: m.Surgeme, started: float) -> Outcome:
        tool, other = s.params.arm, 1 - s.params.arm
        h = self.hold[tool]
        meet = self._handover_point()                   # the held ring's centre once there
        # a view of the held ring there read at the board's height is no ring at rest (world 39819)
        self.vision.keep_clear(meet, self.rt.now, radius_m=self.cfg.clear_radius_m)
        pivot, az, _ = self._grip(meet, h.R_peg, h.shape, self._tip(other) - meet)
        self.arm.command(other, jaw=self.cfg.jaw_open)
        # both tools at once: the partner's approach point is known before the holder arrives
        self._move_both({tool: (meet - h.offset, None), other: (pivot + self.up * self.cfg.approach_height, az)})
        self.plan[other] = {"pivot": pivot, "az": az}
        return self._ok(s, started)

    def _transfer(self, s: m.Surgeme, started: float) -> Outcome:
        tool, other = s.params.arm, 1 - s.params.arm
        h = self.hold[tool]
        plan = self.plan.pop(other)
        self._move(other, plan["pivot"], azimuth=plan["az"])
        self._jaw(other, self.cfg.jaw_closed)
        self._tell("handover", tool=tool, partner=other)
        self._jaw(tool, self.cfg.jaw_open)
        centre = self._tip(tool) + h.offset
        away = (self._tip(tool) - centre) / max(np.linalg.norm(self._tip(tool) - centre), 1e-6)
        self._move(tool, self._tip(tool) + away * self.cfg.back_off_m)
        del self.hold[tool]
        seen = self._held_peg_seen(other, centre)
        if not seen:
            # the two shafts over the hand-over point can hide the ring (seed 38200: in the
            # partner's jaws, no box over it in 3 views, the check failed again at each redo):
            # the partner lifts the ring 2 cm, the free tool clears the camera's sight of it, look again
            lift = self.up * 0.02
            self._move(other, self._tip(other) + lift)
            centre = centre + lift
            self._clear_sight(centre, tools=(tool,))
            seen = self._held_peg_seen(other, centre)
        if h.seat is not None:
            # back toward the side it picked from while the partner carries and drops (or picks a
            # fallen ring up: out of its way and the camera's); not over the seat itself: a tool
            # hovering over an empty pole was seen as a ring at rest on it (world 39175: a
            # 0.13-confidence ghost 22 mm up the pole, nearest the next S1's target, grasped at;
            # the real rings lie 30 mm on). The board's middle holds no pole
            self._park(tool, self._ready_point(h.seat, self.cfg.safe_height))
        recoveries = 0
        if seen:
            self.hold[other] = _Hold(track=h.track, offset=centre - self._tip(other), shape=h.shape, R_peg=h.R_peg)
        else:
            # it fell from the hand-over point: whatever it landed on may have moved. The partner,
            # free, picks it up where it lies, from its own side, as if it had taken it in the air
            side = self._tip(other) - centre
            self.vision.disturb(centre, self.rt.now, radius_m=self.cfg.fall_radius_m)
            fallen = self._dropped_ring(centre)
            picked = fallen is not None and self._pick_up(other, fallen, toward=side)
            self.plan.pop(other, None)
            if not picked:
                return self._fail(s, started, "the peg is not in the partner's jaws after the hand-over", "dropped",
                                  recoveries=int(fallen is not None))
            recoveries = 1
        return self._ok(s, started, recoveries=recoveries)

    def _dropped_ring(self, where: np.ndarray, views: int = 4):
        """The ring that fell from ``where`` (base frame, over the board's middle), or None: the
        nearest ring lying loose (:meth:`_loose_ring_near`) under it, looked for once it has had
        ``settle_s`` to land, in up to ``views`` fresh views (the middle lies under the blood)."""
        self._settle(self.cfg.settle_s)
        xy = self._board(where)[:2]
        for _ in range(views):
            self._fresh_view()
            ring = self._loose_ring_near(xy)
            if ring is not None:
                return ring
        return None

    def _loose_ring_near(self, xy_board: np.ndarray):
        """The ring at rest on no pole nearest ``xy_board`` (board frame x-y) within
        ``fall_radius_m`` of it, or None."""
        def off(r) -> float:
            return float(np.linalg.norm(self._board(r.position)[:2] - xy_board))

        loose = [r for r in map(self.vision.resting, self.vision.usable_poses("peg"))
                 if r is not None and not self.vision.on_a_pole(r.position) and off(r) <= self.cfg.fall_radius_m]
        return min(loose, key=off, default=None)

    def _pick_up(self, tool: int, ring, *, toward: np.ndarray, **keep) -> bool:
        """Grasp ``ring`` (a stored pose of a ring lying loose on the board) with ``tool`` at the
        vertex facing ``toward`` (a direction, base frame), lift it to the carrying height and
        hold it if the vision sees it rise (:meth:`_take_hold`). ``keep``: entries of the tool's
        plan to carry on (the drop's pole). False, with the jaws open, if not held."""
        self.plan[tool] = {"track": ring.key, "where": ring.position.copy(), "toward": np.asarray(toward, float), **keep}
        if not self._grasp_once(tool):
            return False
        self._move(tool, self._tip(tool) + self.up * (self.cfg.safe_height - self.cfg.peg_height / 2))
        if self._take_hold(tool):
            return True
        self.missed_at.append(ring.position.copy())
        self._jaw(tool, self.cfg.jaw_open)
        return False

    # ---------------------------------------------------------------------------- S6-S7
    def _approach_pole(self, s: m.Surgeme, started: float) -> Outcome:
        tool = s.params.arm
        pole = self._free_pole_at(np.asarray(s.params.target))
        if pole is None:
            return self._refuse(s, "no fresh free pole within 15 mm of the target", started)
        self._over_pole(tool, pole)
        return self._ok(s, started)

    def _free_pole_at(self, target: np.ndarray):
        """The free pole nearest ``target`` if it lies within ``target_match_m`` (x-y), else None."""
        pole = self.vision.free_pole_nearest(target)
        if pole is None or not self._within_match(pole, target):
            return None
        return pole

    def _over_pole(self, tool: int, pole) -> None:
        """Plan the drop onto ``pole`` (a stored pose) and bring the held ring above its tip."""
        self.plan[tool] = {"pole": pole.key, "pole_xy": self._board(pole.position)[:2]}
        above = self._base(np.array([*self.plan[tool]["pole_xy"], self.cfg.pole_height + self.cfg.peg_height / 2 + 0.015]))
        self._move(tool, above - self.hold[tool].offset)

    def _seated_seen(self, pole_xy: np.ndarray, views: int = 5, shape: str = "hex") -> bool:
        """Is a ring (a ``shape``) seen at rest on the pole at ``pole_xy`` (board frame) in one of
        the next ``views`` processed frames? (Under turbulent blood a seated ring misses some
        frames.) On it: its centre nearer the axis than a ring beside the pole can lie, less the
        pose's margin (``seated_margin_m``)."""
        within = max(self.cfg.seated_tolerance_m, nearest_off_pole(shape) - self.cfg.seated_margin_m)
        for _ in range(views):
            self._fresh_view()
            # any sighting, fair or poor, with depth or not (VisionService.graspable): world 39379
            # (fresh run, transfer 5), a triangle seated 0.2 mm off its axis was seen only in
            # 0.02-confidence views with no depth, 7.4 mm off; refused, the re-drop took it off
            # the pole and lost it
            peg = self.vision.nearest("peg", self._base(np.array([*pole_xy, self.cfg.peg_height / 2])),
                                      resting=True, graspable=False)
            if peg is not None and np.linalg.norm(self._board(peg.position)[:2] - pole_xy) < within:
                return True
        return False

    def _fallen_ring(self, pole_xy: np.ndarray):
        """The ring that missed the pole at ``pole_xy`` (board frame), or None: the ring nearest
        the pole within 3 cm (leaning on it, or at its foot), else the nearest ring at rest on no
        pole within ``fall_radius_m`` (world 39020 at 0 s: released 2.8 mm off the axis, the ring
        bounced off the pole's top and lay flat 35 mm away; the ring seated on the next pole, 32
        mm away, was the nearest, and the re-drop gave up). Not a sighting in the air: the held
        ring's own track, last seen in the jaws over the pole, is the nearest until a view
        moves it (world 39405, transfer 4: the ring flipped off the pole's top and lay 23 mm
        away, seen; the re-drop took its 60 mm high old pose, could not grasp it and gave up)."""
        def off(s) -> float:            # board-frame x-y distance from the pole's axis
            return float(np.linalg.norm(self._board(s.position)[:2] - pole_xy))

        low = [s for s in self.vision.usable_poses("peg") if not self.vision.in_the_air(s)]
        near = min(low, key=off, default=None)
        if near is not None and off(near) <= 0.03:
            return near
        return self._loose_ring_near(pole_xy)

    def _drop(self, s: m.Surgeme, started: float) -> Outcome:
        tool = s.params.arm
        # S7 is named from where the operator's held ring descends, S6 from where its carry was
        # heading (early, a guess): a descent onto another free pole than S6's re-plans onto it.
        # A DROP with no APPROACH_POLE before it (S6 refused for a pole guessed too early, or not
        # recognised) makes the approach itself, as S2 does for S1
        target = np.asarray(s.params.target)
        if "pole" not in self.plan.get(tool, {}):
            pole = self._free_pole_at(target)
            if pole is None:
                return self._refuse(s, "no fresh free pole within 15 mm of the target (DROP with no APPROACH_POLE)", started)
            self._over_pole(tool, pole)
        elif np.linalg.norm(self._board(target)[:2] - self.plan[tool]["pole_xy"]) > self.cfg.target_match_m:
            other = self._free_pole_at(target)
            if other is not None and other.key != self.plan[tool]["pole"]:
                self._over_pole(tool, other)
        pole_xy = self.plan[tool]["pole_xy"]
        for attempt in range(self.cfg.max_redrops + 1):
            h = self.hold[tool]
            release_z = self.cfg.pole_height + self.cfg.peg_height / 2 + 0.002
            pole = self.vision.store.get(self.plan[tool]["pole"])   # the pole's latest estimate
            if pole is not None:
                pole_xy = self._board(pole.position)[:2]
            target = self._base(np.array([*pole_xy, release_z]))
            self.vision.disturb(target, self.rt.now)
            self._move(tool, target - h.offset)
            self._tell("release", tool=tool, pole=target.copy(), ring=self._tip(tool) + h.offset, attempt=attempt)
            self._jaw(tool, self.cfg.jaw_open)
            released = self.rt.now
            # straight up out of the ring (moving sideways, the open jaws would drag it off the
            # pole), then back along the shaft: from above, the jaws would hide it from the camera
            out_of_ring = self._tip(tool) + self.up * 0.02
            back = -h.offset - self.up * np.dot(-h.offset, self.up)
            away = back * self.cfg.back_off_m / max(np.linalg.norm(back), 1e-6)
            # the corner is turned 5 mm short of the 2 cm rise: the jaw tips are then ~7 mm over the ring
            self._move_through(tool, [out_of_ring, out_of_ring + away])
            del self.hold[tool]
            # the rise and the back-off (~0.7 s) already gave the ring its settle time, mostly
            self._settle(released + self.cfg.settle_s - self.rt.now)
            seated = self._seated_seen(pole_xy, shape=h.shape)
            if not seated:
                # the jaws and shaft, a few cm from the ring, may hide it from the camera (seed
                # 32022: seated, yet no box over it in 5 views), or the idle partner's shaft may
                # (seed 38541): both clear the camera's sight of the seat, and look again
                self._clear_sight(self._base(np.array([*pole_xy, self.cfg.peg_height / 2])))
                seated = self._seated_seen(pole_xy, views=4, shape=h.shape)
            if seated:
                self.plan.pop(tool, None)
                self._park(tool, self._ready_for_handover(tool))
                return self._ok(s, started, recoveries=attempt)
            if attempt == self.cfg.max_redrops:
                break
            # misplaced: pick the ring up where it lies and try again
            fallen = self._fallen_ring(pole_xy)
            if fallen is None:
                break
            if not self._pick_up(tool, fallen, toward=self._tip(tool) - fallen.position,
                                 pole=self.plan[tool]["pole"], pole_xy=pole_xy):
                break
        self.plan.pop(tool, None)
        # the ring is lost, and may have fallen anywhere on its way: at the hand-over too, where a
        # ring seen at rest is taken for none (keep_clear). World 40315 at 0 s (before 48d9633): S5
        # called a ring held that had fallen there, this drop found nothing, and the ring, never
        # reported again, stayed on its pole in the replica: the operator called the task done
        self.vision.disturb(self._handover_point(), self.rt.now, radius_m=self.cfg.fall_radius_m)
        return self._fail(s, started, "the ring is not on the pole", "misplaced", recoveries=attempt)
