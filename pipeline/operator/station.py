"""The operator's station: replica, simulated surgeon, recogniser and sender around one link end.

Per master sample (:meth:`OperatorStation.tick`): the surgeon's hands move the replica's tools,
the replica steps, the surgeon sees the replica, the recogniser labels the motion and the
sender sends a surgeme when its confidence first crosses tau. Feedback from the robot
(:meth:`on_events`) keeps the latest remote view and drives the two recoveries of the paper:

- **error recovery**: the robot reports a FAILED surgeme (it has halted, dropping what the
  surgeon sent after it), or a REFUSED one that no later surgeme of the same step replaced
  (a mislabel corrected by the recogniser is not an error; a refused S1 or S6 whose stand-in,
  the next step's S2 or S7, was sent is judged by that one's outcome): the surgeon stops, the station
  sends a RESYNC reset (the robot drops its queue, releases what it holds and reports back), and
  once the robot reports the reset done the replica is reset to the remote state and the
  surgeon carries on from there (re-planning: the ring that fell is picked up again);
- the replica is first built from a view that reports enough of the board (4 poles) and every
  ring, once the reports have **stood**: every complete view of the last ``SETTLE_S`` (feedback
  stamps) puts each ring within ``SETTLE_AGREE_M`` of where the newest does (a track's first
  fixes move: on 8 of the 20 fresh worlds 39940-39959 the start waited 3.1-10.1 s instead of
  2.5, a ring's report moving more than 1 mm or a ring unreported). Until
  then the surgeon waits; after ``see_all_s`` they start on the newest complete view, or on a
  view without every ring when there is none (a ring the robot has not reported would keep the
  replica's own made-up place, and the surgeon's grasp there is refused; completion time runs
  from the first motion);
- between syncs, a ring the surgeon has left alone follows the remote view (the replica's
  ``follow_resting``: resting, unheld since the last sync, no tool near, the report standing
  1 s): a ring the first sync placed off no longer waits for the end to be corrected;
- **reset-to-sync**: once the surgeon is done and the robot has caught up (idle, every sent
  command finished) the replica is compared with the remote view (the rings the surgeon has
  moved can only be checked then); a ring more than ``divergence_m`` away from where the robot
  sees it, or a jaw closed in one and open in the other (a ring still held that the robot does
  not see), triggers the same reset. When they agree and every ring is on a target pole in the
  replica, the task is done (after waiting up to 10 s for a view that shows all six rings: a
  ring the robot does not see would otherwise keep its replica place unchecked).

The station never reads the remote world: only feedback.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.link import messages as m
from pipeline.link.session import FeedbackReceived
from pipeline.operator.human import HumanOperator
from pipeline.operator.recognition import LEARNED_SEND_HOLD, SurgemeSender
from pipeline.operator.replica import Replica, ReplicaError, matched_distances
from pipeline.operator.scene import scene_of_world
from pipeline.robot.task_order import STANDS_IN_FOR
from synthetic.peg_world import LEFT_POLES, RIGHT_POLES

#: the first sync waits until the complete views of this long (s, feedback stamps) agree ...
SETTLE_S = 2.0
#: ... with the newest to within this (m, x-y, each ring)
SETTLE_AGREE_M = 0.001
JAW_MISMATCH_RAD = 0.175        # 10 deg: a jaw open in one view and closed in the other
#: a transfer's grasp (S1, S2) and the steps that need what it grasped (S3-S5) (:meth:`OperatorStation._failed_grasp`)
GRASP_LABELS = (m.SurgemeLabel.APPROACH_PEG, m.SurgemeLabel.ALIGN_GRASP)
HOLDING_LABELS = (m.SurgemeLabel.LIFT, m.SurgemeLabel.BRING_TOGETHER, m.SurgemeLabel.TRANSFER)


@dataclass
class StationStats:
    error_recoveries: int = 0
    resyncs: int = 0
    wait_s: float = 0.0            # the surgeon idle, waiting for the robot (resets, the final check)
    incomplete_views: int = 0      # first feedbacks that could not place the replica (waited for the next)
    start_wait_s: float = 0.0      # from the first feedback to the replica's first sync (rings unreported or unsettled)
    followed: int = 0              # untouched resting rings moved to the remote view between syncs
    syncs: list = field(default_factory=list)   # (time, reason, max divergence m before)


class OperatorStation:
    """Args:
        replica: the :class:`Replica` (built, not yet synced).
        make_human: ``target_poles -> HumanOperator`` (called once, at the first feedback).
        recogniser: a :class:`~pipeline.operator.recognition.Recogniser`.
        send_surgeme, send_reset: the link end's calls.
        divergence_m: the reset-to-sync bound.
        tick_s: the master's sample period.
    """

    def __init__(self, replica: Replica, make_human, recogniser, *, send_surgeme, send_reset,
                 divergence_m: float = 0.005, tick_s: float = 0.02) -> None:
        self.replica, self.make_human, self.recogniser = replica, make_human, recogniser
        by_truth = getattr(recogniser, "by_truth", True)
        self.sender = SurgemeSender(send=send_surgeme, by_truth=by_truth, hold=1 if by_truth else LEARNED_SEND_HOLD)
        self.send_reset = send_reset
        self.divergence_m, self.tick_s = divergence_m, tick_s
        self.human: HumanOperator | None = None
        self.feedback: m.Feedback | None = None
        self.state = "waiting"              # waiting -> working -> (resetting) -> done
        self.reset_seq: int | None = None
        self.handled_seq = 0                # outcomes up to this seq have been acted on
        self.stats = StationStats()
        self.done_at: float | None = None
        self.on_sync = None                 # optional callback(time, reason) for scoring the replica
        self._tried_seq = -1
        self._shown_seq = -1
        self._caught_up_since: float | None = None
        self._first_feedback_at: float | None = None
        self._first_stamp: float | None = None
        self._complete_views: list[m.Feedback] = []     # views of every ring, while waiting (last SETTLE_S)
        self._refused: set[int] = set()     # refused surgemes not yet judged (see _refusal_stands)
        self._succeeded: set[int] = set()   # surgemes a feedback reported done (its last outcome)
        self.see_all_s = 10.0
        self.last_error = ""

    # ---------------------------------------------------------------------------- link events
    def on_events(self, events) -> None:
        for ev in events:
            if isinstance(ev, FeedbackReceived):
                if self.feedback is None or ev.feedback.seq > self.feedback.seq:
                    self.feedback = ev.feedback

    # ---------------------------------------------------------------------------- per master sample
    def tick(self, now: float) -> None:
        if self.state == "waiting":
            if self.feedback is not None and self.feedback.seq != self._tried_seq:
                self._tried_seq = self.feedback.seq
                view = self._view_to_start_on(self.feedback, now)
                if view is None:
                    return
                self.stats.start_wait_s = now - self._first_feedback_at
                try:
                    self._first_sync(now, view)
                except ReplicaError as exc:       # an incomplete view (poles not yet tracked): wait for the next
                    self.stats.incomplete_views += 1
                    self.last_error = str(exc)
            return
        w = self.replica.world
        if now > w.time:
            self.replica.step(now - w.time)
        scene = scene_of_world(w)
        h = self.human
        if self.feedback.seq != self._shown_seq:          # the overlay the surgeon sees
            self._shown_seq = self.feedback.seq
            h.remote_rings = _ring_xy(self.feedback)
            self.replica.observe(self.feedback)
            if self.state == "working":
                self.stats.followed += len(self.replica.follow_resting(self.feedback))
        h.see(scene, now)
        h.tick(now)
        for k in (0, 1):
            tip, az, jaw = h.command(k)
            self.replica.command(k, tip, az, jaw)
        self.sender.observe(now, scene)
        if self.state == "working" and not h.waiting:
            label, conf = self.recogniser.update(now, h.current, h.kinematics[-1])
            self.sender.update(now, label, conf, h.current, scene)
        if self.state in ("resetting", "done") or (h.done and self.state == "working"):
            self.stats.wait_s += self.tick_s
        self._check_feedback(now)

    def _view_to_start_on(self, fb: m.Feedback, now: float) -> m.Feedback | None:
        """The view to build the replica from, now that ``fb`` came in, or None to wait for more.

        Within ``see_all_s`` of the first feedback: ``fb`` itself, once it reports every ring
        and the views stand (:meth:`_views_stand`); after it: the newest view of every ring,
        else ``fb``."""
        if self._first_feedback_at is None:
            self._first_feedback_at, self._first_stamp = now, fb.stamp
        complete = self._reports_every_ring(fb)
        if complete:
            self._complete_views.append(fb)
            self._complete_views = [v for v in self._complete_views if v.stamp >= fb.stamp - SETTLE_S]
        if now - self._first_feedback_at >= self.see_all_s:
            return self._complete_views[-1] if self._complete_views else fb
        if complete and self._views_stand():
            return fb
        return None

    def _views_stand(self) -> bool:
        """Have the ring reports stood for ``SETTLE_S``: feedback has come in for that long (by
        its stamps) and every complete view of that span puts each ring within
        ``SETTLE_AGREE_M`` (x-y) of where the newest does? Rings are matched one to one by
        distance; a ring one view has beyond the other's count is left out."""
        newest = self._complete_views[-1]
        if newest.stamp - self._first_stamp < SETTLE_S:
            return False
        ref = _ring_xy(newest)
        for view in self._complete_views[:-1]:
            d = matched_distances(ref, _ring_xy(view))
            if len(d) and d.max() > SETTLE_AGREE_M:
                return False
        return True

    def _reports_every_ring(self, fb: m.Feedback) -> bool:
        """Does ``fb`` report as many rings as the replica has?"""
        return len(_ring_xy(fb)) >= len(self.replica.world.truth())

    def _first_sync(self, now: float, view: m.Feedback) -> None:
        self.replica.sync(view)
        seated = [t.pole for t in self.replica.world.truth() if t.pole >= 0]
        left = sum(p in LEFT_POLES for p in seated)
        targets = RIGHT_POLES if left >= len(seated) - left else LEFT_POLES
        self.sender.done_poles = tuple(targets)
        self.human = self.make_human(targets)
        self._start_human(now)
        self.state = "working"
        self.stats.syncs.append((now, "first", 0.0))
        if self.on_sync is not None:
            self.on_sync(now, "first")

    def _caught_up(self, fb: m.Feedback) -> bool:
        last_sent = max([s.seq for s in self.sender.sent] + [self.reset_seq or 0])
        e = fb.executor
        return e.state is m.ExecutorState.IDLE and e.last_seq >= last_sent

    def _check_feedback(self, now: float) -> None:
        fb = self.feedback
        if fb is None or self.state == "done":
            return
        e = fb.executor
        if self.state == "working":
            # every outcome the view names (the last command's and the 8 before it): one that
            # another followed within a feedback period would be lost with the last alone
            finished = {seq: o for seq, o in e.outcomes().items() if seq > self.handled_seq}
            if m.Outcome.FAILED in finished.values():
                self.stats.error_recoveries += 1
                self._reset(now, "error")
                return
            for seq, outcome in finished.items():
                if outcome is m.Outcome.REFUSED:
                    self._refused.add(seq)
                elif outcome is m.Outcome.SUCCESS:
                    self._succeeded.add(seq)
            refused = self._refusal_stands()
            if refused is not None:
                grasp = self._failed_grasp(refused)
                if grasp is not None:
                    self.human.refused_at.append(tuple(float(v) for v in grasp.target[:2]))
                self.stats.error_recoveries += 1
                self._reset(now, "error")
                return
            if self.human.done and self._caught_up(fb):
                # before calling it done, wait (up to see_all_s) for a view that shows every ring
                self._caught_up_since = now if self._caught_up_since is None else self._caught_up_since
                if self._still_looking(fb, since=self._caught_up_since, now=now):
                    return
                # a ring the surgeon gave up is left where it is: where the replica has it is no
                # reason to resync (world 39854 at 1 s: a ring on its edge, reported a few mm
                # elsewhere in each view, brought a resync every 5 s until the cap)
                div = self.replica.divergence(fb, ignore=self.human.left_alone if self.human.gave_up else None)
                worst = float(div.max()) if len(div) else 0.0
                if worst > self.divergence_m or self._jaw_mismatch(fb):
                    self.stats.resyncs += 1
                    self._reset(now, "diverged")
                elif not self._all_on_targets() and not self.human.gave_up:
                    # the surgeon stopped, yet a ring is off the target poles in the replica: they
                    # look again (a plan made from a view of before the last reset)
                    self._caught_up_since = None
                    self._start_human(now)
                else:
                    self.state, self.done_at = "done", now
        elif self.state == "resetting" and e.last_seq >= self.reset_seq and e.state is m.ExecutorState.IDLE:
            worst = self.replica.divergence(fb)
            self.replica.sync(fb)
            self.stats.syncs.append((now, self._reset_reason, float(worst.max()) if len(worst) else 0.0))
            if self.on_sync is not None:
                self.on_sync(now, self._reset_reason)
            self.handled_seq = e.last_seq
            self._start_human(now)
            self.recogniser.restart()
            self.sender.restart()
            self.state = "working"

    def _still_looking(self, fb: m.Feedback, *, since: float, now: float) -> bool:
        """Does ``fb`` report fewer rings than the replica has, with less than ``see_all_s`` spent
        looking since ``since``? (A ring the robot does not report keeps its replica place unchecked.)"""
        return not self._reports_every_ring(fb) and now - since < self.see_all_s

    def _start_human(self, now: float) -> None:
        """The surgeon (re)starts from the replica as it is now, forgetting earlier views."""
        self.human.start(tuple(t.azimuth for t in self.replica.world._tools), view=scene_of_world(self.replica.world),
                         now=now)

    def _all_on_targets(self) -> bool:
        """As many replica rings seated on target poles as the task asks (``human.goal``: six for
        the FLS task): its end as the surgeon sees it."""
        return sum(t.pole in self.sender.done_poles for t in self.replica.world.truth()) >= self.human.goal

    def _jaw_mismatch(self, fb: m.Feedback) -> bool:
        """A remote jaw closed where the replica's is open, or the reverse (by more than 10 deg):
        e.g. the robot still holds a ring it does not see, which the surgeon has put down."""
        replica_jaws = scene_of_world(self.replica.world).jaws
        return any(abs(t.jaw - float(j)) > JAW_MISMATCH_RAD for t, j in zip(fb.tools, replica_jaws))

    def _failed_grasp(self, refused):
        """The grasp (a sent S1 or S2, :class:`SentSurgeme`) that the standing refusal
        ``refused`` says never happened, or None: ``refused`` itself when it is one; for the
        transfer's later steps (S3-S5: "nothing grasped", "nothing held"), the transfer's last S1
        or S2 before it, unless a feedback reported that one done.

        While S1 looks for the ring before refusing it, the surgeon's S2-S4 queue behind it and
        are refused at once. When feedback carried only the executor's last outcome, the view
        that reached the station could name only the last of them (world 39854 at 1 s: the S4's
        refusals stood, the ring was never counted as refused and the surgeon tried it 11
        times); a view now names the 8 outcomes before the last too, and this still covers the
        grasp's refusal when more than that went by unseen (feedback lost)."""
        if refused.label in GRASP_LABELS:
            return refused
        if refused.label not in HOLDING_LABELS:
            return None
        for s in reversed(self.sender.sent):
            if s.seq >= refused.seq or s.seq <= self.handled_seq:
                continue
            if s.label in GRASP_LABELS:
                return None if s.seq in self._succeeded else s
            if s.label not in HOLDING_LABELS:
                return None         # another step between: not this transfer's grasp
        return None

    def _refusal_stands(self):
        """A refused surgeme (its :class:`SentSurgeme`) whose step is over and that no later
        surgeme of that step replaced (a corrected mislabel is no error; while the step goes on,
        a correction may still come), or None.

        A refused S1 or S6 may have a stand-in (``task_order.STANDS_IN_FOR``: the S2 or S7 of
        the next step, which makes the approach itself): it is judged only once the next step is
        over too, and a stand-in sent after it settles it (that surgeme's own outcome is judged
        in turn): a reset then would undo a stand-in the robot executed."""
        for seq in sorted(self._refused):
            rec = next((s for s in self.sender.sent if s.seq == seq), None)
            step = None if rec is None else rec.segment
            now_at = None if self.human.current is None else self.human.current.index
            if seq <= self.handled_seq or step is None:
                # handled, or sent while the surgeon was between steps: a refusal of nothing they
                # did (the robot did nothing either), so nothing to redo
                self._refused.discard(seq)
                continue
            if any(s.seq > seq and STANDS_IN_FOR.get(s.label) is rec.label for s in self.sender.sent):   # a stand-in sent
                self._refused.discard(seq)
            elif now_at != step and not (rec.label in STANDS_IN_FOR.values() and now_at == step + 1):
                self._refused.discard(seq)
                if not any(s.seq > seq and s.segment == step for s in self.sender.sent):
                    return rec
        return None

    def _reset(self, now: float, reason: str) -> None:
        self._caught_up_since = None
        self.human.pause()
        cmd = self.send_reset(m.ResetReason.RESYNC)
        self.reset_seq, self._reset_reason = cmd.seq, reason
        self.handled_seq = max(self.handled_seq, cmd.seq - 1)
        self.state = "resetting"

    def positions_error(self, truth_base: np.ndarray) -> np.ndarray:
        """Distances (m) from each true ring (base frame, scoring only) to a distinct replica ring."""
        return self.replica.distances_to(truth_base)


def _ring_xy(fb: m.Feedback) -> np.ndarray:
    """(K, 2) float: the x-y (m, base) of every ring ``fb`` reports."""
    return np.array([o.position[:2] for o in fb.objects if o.category == "peg"], dtype=float).reshape(-1, 2)
