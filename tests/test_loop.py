"""The full loop: operator model, replica, recogniser and sender, the ASAP and teleoperation
trials, the sweep's summary. Trials here use the world's truth as the robot's perception and a
fixed vision latency (fast and deterministic); the real vision runs in ``asap eval loop``."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from pipeline.link import messages as m
from pipeline.loop.trial import LoopConfig
from pipeline.operator.recognition import ScriptedRecogniser, SurgemeSender
from pipeline.operator.replica import Replica
from pipeline.operator.subjects import STYLE_RANGES, draw_subject
from synthetic import mjcf
from synthetic.peg_world import PegWorld


def _feedback_of(world: PegWorld, seq: int = 1) -> m.Feedback:
    """What a perfect robot would report of ``world`` (base frame)."""
    objs = []
    for t in world.truth():
        p = world.world_to_base(t.T_world_peg[:3, 3])
        R = world.T_world_base[:3, :3].T @ t.T_world_peg[:3, :3]
        objs.append(m.FeedbackObject(t.index + 1, "peg", tuple(p), math.atan2(R[1, 0], R[0, 0]), 1.0, t.shape))
    for k, xy in enumerate(mjcf.pole_positions(world.config)):
        objs.append(m.FeedbackObject(100 + k, "pole", tuple(world.world_to_base((xy[0], xy[1], 0.0175))), math.nan, 1.0))
    return m.Feedback(seq=seq, stamp=world.time, objects=tuple(objs))


@pytest.fixture(scope="module")
def world():
    w = PegWorld()
    yield w
    w.close()


@pytest.fixture(scope="module")
def truth_vision(world):
    from pipeline.robot.truth_vision import TruthVision

    return TruthVision(world)


def test_subjects_are_deterministic_and_train_eval_styles_do_not_overlap():
    assert draw_subject(3, 1, "eval") == draw_subject(3, 1, "eval")
    assert draw_subject(3, 1, "eval") != draw_subject(3, 2, "eval")
    for key in ("fitts_b", "hesitation_p", "tremor_m"):
        assert STYLE_RANGES["train"][key][1] < STYLE_RANGES["eval"][key][0]
    s = draw_subject(0, 0, "train")
    assert s.movement_time(0.05, 0.005) > s.movement_time(0.01, 0.005) > 0
    with pytest.raises(ValueError, match="split"):
        draw_subject(0, 0, "test")


def test_reset_to_sync_restores_the_replica(world):
    world.reset(5, turbulence=0.0)
    fb = _feedback_of(world)
    replica = Replica()
    replica.sync(fb)
    assert replica.divergence(fb).max() < 0.001
    # the replica's ring 0 is moved (the operator carried it); now it disagrees with the remote view
    truth = replica.world.truth()
    poses = [t.T_world_peg.copy() for t in truth]
    poses[0][:2, 3] += 0.04
    replica.world.place_pegs(tuple(t.shape for t in truth), poses)
    assert replica.divergence(fb).max() > 0.03
    replica.sync(fb)
    assert replica.divergence(fb).max() < 0.001
    seated = sorted(t.pole for t in replica.world.truth())
    assert seated == sorted(world.pegs_initial)     # every ring placed back on its pole
    assert {t.shape for t in replica.world.truth()} == set(world.shapes)


def test_a_seated_ring_keeps_its_reported_offset_from_the_axis_within_the_hole(world):
    # a seated ring sits up to ~1.8 mm off its pole's axis; the replica places it as reported
    # (it used to snap every seated ring onto the axis), capped at what the hole leaves
    from pipeline.geometry import RING_GEOMETRY, nearest_off_pole
    from pipeline.operator.replica import SEAT_MARGIN

    world.reset(5, turbulence=0.0)
    fb = _feedback_of(world)
    seated = [t for t in world.truth() if t.pole >= 0]
    assert len(seated) >= 3
    ring_a, ring_b, ring_c = seated[0], seated[1], seated[2]
    axis = {t.index: np.array([*mjcf.pole_positions(world.config)[t.pole], 0.0]) for t in seated}
    moved = {ring_a.index: axis[ring_a.index] + np.array([0.0010, 0.0, 0.0]),      # within the hole
             ring_b.index: axis[ring_b.index] + np.array([0.0, 0.0030, 0.0]),      # more than it allows
             # nowhere a flat ring could rest (it would stand in the pole): on it (world 39925's
             # ring 5, reported 4.1 mm off, was placed flat until the thirty-ninth session)
             ring_c.index: axis[ring_c.index] + np.array([-0.0045, 0.0, 0.0])}
    objs = []
    for o in fb.objects:
        k = o.track_id - 1
        if o.category == "peg" and k in moved:
            w = world.truth()[k].T_world_peg[:3, 3].copy()
            w[:2] = moved[k][:2]
            o = m.FeedbackObject(o.track_id, "peg", tuple(world.world_to_base(w)), o.yaw, o.confidence, o.shape)
        objs.append(o)
    replica = Replica()
    replica.sync(m.Feedback(seq=1, stamp=fb.stamp, objects=tuple(objs)))
    got = np.array([t.T_world_peg[:3, 3] for t in replica.world.truth()])
    # the replica's board is registered to the reported poles (exact here): its own world frame;
    # its rings are its own (matched to the reports by position), so look around each pole

    def offset(k):
        axis_xy = mjcf.pole_positions(replica.world.config)[world.truth()[k].pole]
        nearest = got[np.argmin(np.linalg.norm(got[:, :2] - axis_xy, axis=1))]
        return nearest[:2] - axis_xy
    assert np.allclose(offset(ring_a.index), [0.0010, 0.0], atol=2e-4)

    def room(shape):                           # the hole's inscribed radius less the pole's and the margin
        sides, _, inner = RING_GEOMETRY[shape]
        return inner * math.cos(math.pi / sides) - world.config.board.pole_radius - SEAT_MARGIN

    assert abs(np.linalg.norm(offset(ring_b.index)) - room(ring_b.shape)) < 2e-4 and offset(ring_b.index)[1] > 0
    assert np.allclose(offset(ring_c.index), [-room(ring_c.shape), 0.0], atol=2e-4)
    # a ring reported where one can lie flat beside a pole stays there
    pole = mjcf.pole_positions(replica.world.config)[0]
    beside = pole + np.array([nearest_off_pole(ring_a.shape) + 0.0005, 0.0])
    assert np.allclose(replica._seat_xy(beside, ring_a.shape), beside)


def test_replica_refuses_feedback_without_enough_poles(world):
    from pipeline.operator.replica import ReplicaError

    world.reset(5, turbulence=0.0)
    fb = _feedback_of(world)
    few = m.Feedback(seq=2, stamp=0.0, objects=tuple(o for o in fb.objects if o.category == "peg")
                     + tuple(o for o in fb.objects if o.category == "pole")[:3])
    with pytest.raises(ReplicaError, match="poles"):
        Replica().sync(few)


def test_scripted_recogniser_crosses_tau_at_its_history_fraction():
    from pipeline.operator.human import Segment

    rec = ScriptedRecogniser(np.random.default_rng(0), accuracy=1.0, history_fraction=0.5)
    seg = Segment(index=0, label=m.SurgemeLabel.LIFT, arm=0, start=10.0, expected_s=2.0, intended=("peg", 1), transfer=0)
    label, c = rec.update(10.9, seg)
    assert label is m.SurgemeLabel.LIFT and c < m.SURGEME_THRESHOLDS[label]
    _, c = rec.update(11.01, seg)
    assert c >= m.SURGEME_THRESHOLDS[label]
    wrong = ScriptedRecogniser(np.random.default_rng(0), accuracy=0.0, history_fraction=0.5, correct_at=0.8)
    assert wrong.update(10.5, seg)[0] is not m.SurgemeLabel.LIFT
    assert wrong.update(11.7, seg)[0] is m.SurgemeLabel.LIFT          # corrected later in the surgeme


def test_sender_never_sends_below_tau_and_sends_each_label_once_per_surgeme(world):
    from pipeline.operator.human import Segment
    from pipeline.operator.scene import scene_of_world

    world.reset(5, turbulence=0.0)
    sent = []

    def send(label, conf, params):
        sent.append((label, conf))
        return m.Surgeme(seq=len(sent), label=label, confidence=conf, params=params, sent_at=0.0)

    sender = SurgemeSender(send=send)
    scene = scene_of_world(world)
    seg = Segment(index=0, label=m.SurgemeLabel.APPROACH_PEG, arm=0, start=0.0, expected_s=1.0, intended=("peg", 0),
                  transfer=0)
    sender.observe(0.0, scene)
    assert sender.update(0.1, m.SurgemeLabel.APPROACH_PEG, 0.69, seg, scene) is None
    assert sender.update(0.2, m.SurgemeLabel.APPROACH_PEG, 0.71, seg, scene) is not None
    assert sender.update(0.3, m.SurgemeLabel.APPROACH_PEG, 0.9, seg, scene) is None
    assert sent == [(m.SurgemeLabel.APPROACH_PEG, 0.71)]


def test_a_learned_recognisers_sends_never_read_the_truth_and_start_afresh_after_a_reset(world):
    from pipeline.operator.human import Segment
    from pipeline.operator.scene import scene_of_world

    world.reset(5, turbulence=0.0)
    sent = []

    def send(label, conf, params):
        sent.append(label)
        return m.Surgeme(seq=len(sent), label=label, confidence=conf, params=params, sent_at=0.0)

    sender = SurgemeSender(send=send, by_truth=False)
    scene = scene_of_world(world)
    sender.observe(0.0, scene)
    L = m.SurgemeLabel
    seg = [Segment(index=i, label=L.APPROACH_PEG, arm=0, start=float(i), expected_s=1.0, intended=("peg", 0), transfer=0)
           for i in range(2)]
    assert sender.update(0.1, L.APPROACH_PEG, 0.8, None, scene) is not None      # between true surgemes: sent all the same
    assert sender.update(1.1, L.APPROACH_PEG, 0.8, seg[1], scene) is None        # a new true surgeme does not re-arm it
    rec = sender.update(1.2, L.ALIGN_GRASP, 0.8, seg[1], scene)
    assert rec is not None and not rec.right_label
    sender.restart()                                                              # a reset: the next label is new
    assert sender.update(2.0, L.ALIGN_GRASP, 0.8, seg[1], scene) is not None
    assert sent == [L.APPROACH_PEG, L.ALIGN_GRASP, L.ALIGN_GRASP]
    assert sender.sent[0].segment is None and sender.sent[0].true_label is None
    held = SurgemeSender(send=send, by_truth=False, hold=3)                      # a label must lead 3 samples
    held.observe(0.0, scene)
    assert [held.update(0.1 * i, lab, 0.8, None, scene) is not None
            for i, lab in enumerate([L.LIFT, L.LIFT, L.DROP, L.LIFT, L.LIFT, L.LIFT, L.LIFT])] == [
                False, False, False, False, False, True, False]


def test_the_learned_recogniser_restarts_from_a_fresh_state():
    from pipeline.operator.recognition import LearnedRecogniser
    from pipeline.recognition.paths import DEFAULT_WEIGHTS

    rec = LearnedRecogniser(DEFAULT_WEIGHTS, elevation=math.radians(60))
    row = (0.0, 0.2, 0.05, 0.03, 0.3, 0.4, 0.2, -0.05, 0.03, -0.3, 0.4, 0)
    first = rec.update(0.0, None, row)
    moved = (0.02, 0.21, 0.05, 0.02, 0.3, 0.1, 0.2, -0.05, 0.03, -0.3, 0.4, 0)
    for _ in range(20):
        rec.update(0.0, None, moved)
    rec.restart()
    assert rec.update(0.0, None, row) == first


def test_sender_names_a_ring_still_to_move_not_one_already_transferred(world):
    """Early in the last transfer's reach the tool is still beside the target poles, where the
    nearest ring is one already transferred: the sender must name a ring still to move."""
    import dataclasses

    from pipeline.operator.scene import scene_of_world
    from synthetic.peg_world import LEFT_POLES, RIGHT_POLES

    world.reset(5, turbulence=0.0)
    scene = scene_of_world(world)
    source = LEFT_POLES if sum(p.pole in LEFT_POLES for p in scene.pegs) * 2 >= len(scene.pegs) else RIGHT_POLES
    target = RIGHT_POLES if source is LEFT_POLES else LEFT_POLES
    done = dataclasses.replace(scene.pegs[0], pole=target[0], centre=scene.pole_tips[target[0]] - scene.up * 0.03)
    scene = dataclasses.replace(scene, pegs=(done, *scene.pegs[1:]),
                                tools=np.array([done.centre + scene.up * 0.04, scene.tools[1]]))

    def named(done_poles):
        sender = SurgemeSender(send=None, done_poles=done_poles)
        sender.observe(0.0, scene)
        return sender.params(m.SurgemeLabel.APPROACH_PEG, scene)[2]

    assert named(()) == ("peg", 0)                     # nearest to the tool: the transferred ring
    assert named(tuple(target)) not in (("peg", 0), None) and named(tuple(target))[0] == "peg"


def test_a_carry_is_aimed_at_a_free_target_pole_even_from_beside_an_emptied_start_pole(world):
    import dataclasses

    from pipeline.operator.scene import scene_of_world

    world.reset(5, turbulence=0.0)
    scene = scene_of_world(world)
    start = sorted({p.pole for p in scene.pegs if p.pole >= 0})
    targets = tuple(k for k in range(len(scene.pole_tips)) if k not in start)
    ring = scene.pegs[0]
    # tool 1 holds ring 0 right above its own (now free) start pole, not moving yet: the pole
    # nearest the carry's start is a start-group one
    above = scene.pole_tips[ring.pole] + scene.up * 0.03
    held = dataclasses.replace(ring, held_by=(1,), pole=-1, centre=above)
    tools = scene.tools.copy()
    tools[1] = above
    carrying = dataclasses.replace(scene, pegs=(held, *scene.pegs[1:]), tools=tools)
    for done, want in (((), ring.pole), (targets, None)):
        sender = SurgemeSender(send=None, done_poles=done)
        sender.observe(0.0, carrying)
        arm, _, (kind, pole) = sender.params(m.SurgemeLabel.APPROACH_POLE, carrying)
        assert arm == 1 and kind == "pole"
        if want is not None:
            assert pole == want                         # no task rule: the nearest free pole
        else:
            assert pole in targets                      # the task's rule: a target pole


def _surgeon_at_start(world):
    """(surgeon, its view, the ring it would pick first, that ring) on seed 5's board at the start."""
    from pipeline.operator.human import HumanOperator
    from pipeline.operator.scene import scene_of_world
    from pipeline.operator.subjects import draw_subject

    world.reset(5, turbulence=0.0)
    scene = scene_of_world(world)
    start = {p.pole for p in scene.pegs}
    targets = tuple(k for k in range(len(scene.pole_tips)) if k not in start)
    h = HumanOperator(draw_subject(0, 0, "eval"), np.random.default_rng(0), targets)
    first, _ = h._plan(scene)
    return h, scene, first, scene.peg(first)


def test_a_ring_the_robot_refused_is_left_for_last_and_then_left_alone(world):
    h, scene, first, ring = _surgeon_at_start(world)
    h.refused_at.append(tuple(ring.centre[:2]))                 # the robot would not take it
    assert h._plan(scene)[0] != first                           # another ring first
    alone = dataclasses.replace(scene, pegs=(ring,))            # only that ring left to move
    assert h._plan(alone)[0] == first and not h.gave_up         # tried again, while refusals are few
    h.refused_at += [tuple(ring.centre[:2])] * (h.cfg.give_up_refusals - 1)
    assert h._plan(alone) is None and h.gave_up                 # then left where it is: the task ends
    assert h._plan(scene)[0] != first and not h.gave_up


def test_a_ring_the_overlay_does_not_show_waits_until_the_shown_ones_are_done(world):
    h, scene, first, ring = _surgeon_at_start(world)
    h.remote_rings = np.array([p.centre[:2] for p in scene.pegs if p.index != first])   # the robot does not see it
    assert h.unshown(ring) and h._plan(scene)[0] != first          # a ring the robot sees first
    h.remote_rings = np.array([p.centre[:2] for p in scene.pegs])
    assert not h.unshown(ring) and h._plan(scene)[0] == first
    h.remote_rings = np.zeros((0, 2))                               # shown or not, it is not given up
    alone = dataclasses.replace(scene, pegs=(ring,))
    assert h._plan(alone)[0] == first and not h.gave_up
    h.remote_rings = None                                           # teleoperation: no overlay
    assert not h.unshown(ring) and h._plan(scene)[0] == first


def test_an_unreported_ring_goes_back_to_its_last_synced_place_unless_the_remote_view_showed_it_moved(world):
    world.reset(5, turbulence=0.0)
    fb = _feedback_of(world)
    replica = Replica()
    replica.sync(fb)
    before = replica.peg_positions_base()
    truth = replica.world.truth()
    k = int(np.argmin(np.linalg.norm(before[:, :2] - np.array(fb.objects[0].position[:2]), axis=1)))
    carried = [t.T_world_peg.copy() for t in truth]
    carried[k][:2, 3] += 0.04                           # the surgeon carried ring k away in the replica
    replica.world.place_pegs(tuple(t.shape for t in truth), carried)
    moved_to = replica.peg_positions_base()[k].copy()
    # the robot refused it (it cannot see that ring at all): the feedback at the reset lacks it
    without = m.Feedback(seq=2, stamp=fb.stamp, objects=tuple(o for o in fb.objects if o is not fb.objects[0]))
    replica.observe(without)
    replica.sync(without)
    after = replica.peg_positions_base()
    assert np.linalg.norm(after[k, :2] - before[k, :2]) < 1e-3          # back where the robot last agreed
    # the same, but the remote view showed a ring where the surgeon put it (the robot did it too)
    replica.world.place_pegs(tuple(t.shape for t in truth), carried)
    shown = m.Feedback(seq=3, stamp=fb.stamp, objects=without.objects + (
        dataclasses.replace(fb.objects[0], position=tuple(moved_to)),))
    replica.observe(shown)
    replica.sync(without)
    assert np.linalg.norm(replica.peg_positions_base()[k, :2] - moved_to[:2]) < 1e-3


def _reported_at(fb: m.Feedback, obj: m.FeedbackObject, xy_base: np.ndarray, *, seq: int, stamp: float) -> m.Feedback:
    """``fb`` with ``obj`` reported at ``xy_base`` (x-y, base frame), as feedback ``seq`` at ``stamp``."""
    moved = dataclasses.replace(obj, position=(float(xy_base[0]), float(xy_base[1]), obj.position[2]))
    return m.Feedback(seq=seq, stamp=stamp, objects=tuple(moved if o is obj else o for o in fb.objects))


def test_a_ring_the_surgeon_left_alone_follows_where_the_robot_reports_it_once_the_report_stands(world):
    # world 38958: the first sync placed a ring 9.5 mm off (a track's first pose); the robot
    # later saw it right, but the replica kept it off until the grasp the robot refused
    world.reset(5, turbulence=0.0)
    fb = _feedback_of(world)
    replica = Replica()
    replica.sync(fb)
    rings = [o for o in fb.objects if o.category == "peg"]
    mine = replica.peg_positions_base()

    def index_of(o):
        return int(np.argmin(np.linalg.norm(mine[:, :2] - np.array(o.position[:2]), axis=1)))

    centre = mine[:, :2].mean(axis=0)
    a, far, held = rings[0], rings[1], rings[2]

    def outward(o, dist):
        xy = np.array(o.position[:2])
        return xy + dist * (xy - centre) / np.linalg.norm(xy - centre)

    w = replica.world
    k_held = index_of(held)
    # the surgeon has held ring `held` in the replica (a tool's weld on it, as the world's grasp
    # rule makes it: seen by the replica's step) and let go
    w.scene.data.eq_active[w.scene.weld[(0, k_held)]] = 1
    replica.step(0.0)
    w.scene.data.eq_active[w.scene.weld[(0, k_held)]] = 0
    a_at, far_at, held_at = outward(a, 0.016), outward(far, 0.04), outward(held, 0.016)
    t0 = fb.stamp

    def report(seq, stamp):
        out = _reported_at(fb, a, a_at, seq=seq, stamp=stamp)
        out = _reported_at(out, next(o for o in out.objects if o.track_id == far.track_id), far_at, seq=seq, stamp=stamp)
        return _reported_at(out, next(o for o in out.objects if o.track_id == held.track_id), held_at, seq=seq,
                            stamp=stamp)

    assert replica.follow_resting(report(2, t0 + 0.1)) == []           # first seen
    assert replica.follow_resting(report(3, t0 + 0.6)) == []           # not yet standing 1 s
    assert replica.follow_resting(report(4, t0 + 1.2)) == [index_of(a)]
    now = replica.peg_positions_base()
    assert np.linalg.norm(now[index_of(a), :2] - a_at) < 1e-4          # where the robot sees it
    assert np.linalg.norm(now[index_of(far), :2] - mine[index_of(far), :2]) < 1e-4   # 40 mm: not that ring
    assert np.linalg.norm(now[k_held, :2] - mine[k_held, :2]) < 1e-3    # the surgeon has handled it since the sync
    # a report that jumps about never stands
    assert replica.follow_resting(report(5, t0 + 1.3)) == []
    jumpy = []
    for i, d in enumerate((0.010, 0.016, 0.010, 0.016)):
        f = report(6 + i, t0 + 2 + 0.5 * i)
        jumpy.append(_reported_at(f, next(o for o in f.objects if o.track_id == rings[3].track_id),
                                  outward(rings[3], d), seq=f.seq, stamp=f.stamp))
    assert all(replica.follow_resting(f) == [] for f in jumpy)
    # after a sync every ring may follow again
    replica.sync(fb)
    assert replica.follow_resting(report(10, t0 + 5)) == []
    assert index_of(held) in replica.follow_resting(report(11, t0 + 6.1))


def _lag_sampled(world, *, lag_s: float, drift_m_s: float) -> float:
    """The person's first lag sample of one 30 mm submovement of tool 0 when the view shows the
    tool ``lag_s`` behind the hand, plus a drift the hand's way that was already there."""
    from pipeline.operator.human import HumanOperator
    from pipeline.operator.scene import scene_of_world

    world.reset(5, turbulence=0.0)
    scene = scene_of_world(world)
    h = HumanOperator(draw_subject(0, 0, "eval"), np.random.default_rng(0), (0,))
    tick, p0, way = h.cfg.tick_s, scene.tools[0].copy(), np.array([1.0, 0.0, 0.0])
    hand = []                                                   # (time, hand position) as commanded

    def show(t: float) -> None:                                 # the view of the tool at t
        moved = [pos for when, pos in hand if when <= t - lag_s + 1e-9]
        tool = (moved[-1] if moved else p0) + way * drift_m_s * t
        h.see(dataclasses.replace(scene, time=t, tools=np.array([tool, scene.tools[1]])), t)

    t = 0.0
    for _ in range(30):                                         # a still view for a reaction time and more
        h.now = t
        show(t)
        hand.append((t, h.hands[0].pos.copy()))
        t += tick
    move = h._submove(0, p0 + 0.03 * way, h.cfg.reach_width)
    look = h._wait_until(lambda: False, timeout_s=3.0)
    for step in (move, look):
        for _ in step:
            h.now = t
            hand.append((t, h.hands[0].pos.copy()))
            show(t)
            if h.stats.lag_samples:
                return h.stats.lag_samples[0]
            t += tick
    raise AssertionError("no lag sample in 3 s")


@pytest.mark.parametrize("lag_s", [0.0, 0.5])
def test_the_lag_a_person_reads_off_the_view_is_the_views_lag_even_with_a_tool_drifting_its_way(world, lag_s):
    # teleop worlds 38880 and 38884 at 0.25 s (eighteenth session): a tool still drifting the hand's
    # way at 6 mm/s (still enough to count as at rest) read as an instant response at the motion's
    # onset, the lag locked at 0 and crossover homing at full gain ran off through a 0.5 s round trip
    assert _lag_sampled(world, lag_s=lag_s, drift_m_s=0.0) == pytest.approx(lag_s, abs=0.05)
    assert _lag_sampled(world, lag_s=lag_s, drift_m_s=0.006) == pytest.approx(lag_s, abs=0.08)


def test_a_drop_sent_after_the_release_names_the_tool_that_held_the_ring(world):
    import dataclasses

    from pipeline.operator.scene import scene_of_world

    world.reset(5, turbulence=0.0)
    scene = scene_of_world(world)
    held = dataclasses.replace(scene.pegs[0], held_by=(1,))
    holding = dataclasses.replace(scene, pegs=(held, *scene.pegs[1:]))
    sender = SurgemeSender(send=None)
    sender.observe(0.0, holding)                       # tool 1 holds the ring
    sender.observe(0.1, scene)                         # ... and has let go
    arm, _, obj = sender.params(m.SurgemeLabel.DROP, scene)
    assert arm == 1 and obj[0] == "pole"


def test_a_transfer_sent_after_the_release_names_the_giver_not_the_receiver(world):
    import types

    from pipeline.operator.scene import scene_of_world

    world.reset(5, turbulence=0.0)
    scene = scene_of_world(world)
    sender = SurgemeSender(send=None)
    sender.sent = [types.SimpleNamespace(label=m.SurgemeLabel.BRING_TOGETHER, arm=0)]
    for holders in ((0, 1), (1,)):                     # mid hand-over, then the giver has let go
        held = dataclasses.replace(scene.pegs[0], held_by=holders)
        arm, _, obj = sender.params(m.SurgemeLabel.TRANSFER, dataclasses.replace(scene, pegs=(held, *scene.pegs[1:])))
        assert arm == 0 and obj == ("peg", scene.pegs[0].index), holders


def _trial(world, vision, **kw):
    from pipeline.loop.sweep import run_one

    cfg = LoopConfig(**{"transfers": 1, "vision_latency_s": 0.5, "cap_s": 120.0, **kw})
    return run_one(cfg, seed=40, trial=0, world=world, vision=vision, want_artefacts=True)


def test_the_surgeon_starts_on_a_view_of_every_ring_or_after_see_all_s(world):
    # a ring the robot has not yet reported would keep the replica's made-up place (worlds 38804,
    # 38815: the first grasp went to such places and was refused)
    from pipeline.operator.station import OperatorStation

    world.reset(5, turbulence=0.0)
    full = _feedback_of(world)
    short = [dataclasses.replace(full, objects=tuple(o for o in full.objects if o.track_id != 1))]
    started = []
    station = OperatorStation(Replica(), lambda targets: started.append(targets) or _Idle(), None,
                              send_surgeme=None, send_reset=None)
    station._start_human = lambda now: None
    for seq, t in enumerate((0.0, 9.0), 1):
        _show(station, short[0], seq, t)
        assert station.state == "waiting" and not started
    _show(station, full, 4, 9.5)                    # every ring reported (after SETTLE_S of views): start
    assert station.state == "working" and station.stats.start_wait_s == pytest.approx(9.5)
    late = OperatorStation(Replica(), lambda targets: _Idle(), None, send_surgeme=None, send_reset=None)
    late._start_human = lambda now: None
    for seq, t in enumerate((0.0, 5.0, 10.0), 1):
        _show(late, short[0], seq, t)
    assert late.state == "working" and late.stats.start_wait_s == pytest.approx(10.0)   # see_all_s: start anyway


def _show(station, fb, seq: int, t: float) -> None:
    """Deliver ``fb`` to a waiting ``station`` as view ``seq`` stamped (and received) at ``t``,
    and tick it (once it has started, its stand-in surgeon cannot work: the test is over)."""
    from pipeline.link.session import FeedbackReceived

    assert station.state == "waiting", f"started before the view at {t} s"
    station.on_events([FeedbackReceived(dataclasses.replace(fb, seq=seq, stamp=t), t, t)])
    station.tick(t)


def _moved_ring(fb, track_id: int, dx_m: float):
    """``fb`` with ring ``track_id`` reported ``dx_m`` further along base x."""
    return dataclasses.replace(fb, objects=tuple(
        dataclasses.replace(o, position=(o.position[0] + dx_m, *o.position[1:])) if o.track_id == track_id else o
        for o in fb.objects))


def test_the_first_sync_waits_for_the_rings_reports_to_stand(world):
    # a track's first fixes move: the replica synced on the first view kept the ring where the
    # first fix put it (the start waited 3.1-10.1 s on 8 of the 20 fresh worlds 39940-39959)
    from pipeline.operator.station import SETTLE_S, OperatorStation

    world.reset(5, turbulence=0.0)
    full = _feedback_of(world)
    true_x = next(o.position[0] for o in full.objects if o.track_id == 5)
    off = _moved_ring(full, 5, 0.0035)
    hidden = dataclasses.replace(full, objects=tuple(o for o in full.objects if o.track_id != 2))

    def station():
        st = OperatorStation(Replica(), lambda targets: _Idle(), None, send_surgeme=None, send_reset=None)
        st._start_human = lambda now: None
        return st

    def replica_x(st):
        return min(st.replica.peg_positions_base()[:, 0], key=lambda x: abs(x - true_x))

    # off for 1.2 s, a view missing a ring (passed over), then standing: the start waits for
    # SETTLE_S of agreeing views, on the true place
    settling = station()
    views = [(off, 0.0), (off, 0.6), (off, 1.2), (full, 1.8), (hidden, 2.4), (full, 3.0), (full, 3.6)]
    for seq, (fb, t) in enumerate(views, 1):
        _show(settling, fb, seq, t)
        if t < 1.2 + SETTLE_S:
            assert settling.state == "waiting", t
    assert settling.state == "working" and settling.stats.start_wait_s == pytest.approx(3.6)
    assert abs(replica_x(settling) - true_x) < 1e-4
    # a ring that never stands: after see_all_s, the newest view of every ring (not a later one missing a ring)
    jumpy = station()
    hidden_off = dataclasses.replace(off, objects=tuple(o for o in off.objects if o.track_id != 2))
    views = [(off if k % 2 == 0 else full, 0.6 * k) for k in range(16)] + [(hidden_off, 9.5), (hidden_off, 10.1)]
    for seq, (fb, t) in enumerate(views, 1):
        _show(jumpy, fb, seq, t)
    assert jumpy.state == "working" and jumpy.stats.start_wait_s == pytest.approx(10.1)
    assert abs(replica_x(jumpy) - true_x) < 1e-4          # on the view at 9.0 s (full), not the one at 10.1


class _Idle:
    """A surgeon stand-in for the station's start (the station only starts it)."""


@pytest.mark.slow
def test_asap_trial_succeeds_at_0_and_5_s_and_pays_the_delay_once(world, truth_vision):
    r0, art0 = _trial(world, truth_vision, delay_s=0.0)
    r5, art5 = _trial(world, truth_vision, delay_s=5.0)
    assert r0["success"] and r5["success"], (r0["failure"], r5["failure"])
    shift = r5["completion_time_s"] - r0["completion_time_s"]
    assert 4.0 < shift < 7.0, shift
    # every sent surgeme crossed tau and was executed in order, none refused
    for art in (art0, art5):
        sent = art["station"].sender.sent
        assert [s.seq for s in sent] == list(range(1, len(sent) + 1))
        assert all(s.outcome == "SUCCESS" for s in sent)
        assert [s.label.short for s in sent] == ["S1", "S2", "S3", "S4", "S5", "S6", "S7"]
    assert r5["details"]["table_v"]["wait_s"] > 5.0 > r0["details"]["table_v"]["wait_s"]
    # the robot's truth probe saw the one transfer: the lift held, the hand-over held, one release
    probe = r0["details"]["truth_probe"]
    assert probe["lifts"] == [True] and [h["held"] for h in probe["handovers"]] == [True]
    assert len(probe["releases"]) == 1 and math.hypot(*probe["releases"][0]["miss"]) < 2.5


@pytest.mark.slow
def test_a_live_trial_over_real_sockets_matches_the_in_process_one(world, truth_vision, tmp_path):
    # through the sweep's command line (`asap eval loop --live`), which runs its trials that way
    from common.files import read_json
    from pipeline.cli.main import main

    out = tmp_path / "live"
    assert main(["eval", "loop", "--live", "--rate", "1", "--delays", "0.5", "--modes", "asap", "--trials", "1",
                 "--seed", "40", "--transfers", "1", "--vision-latency", "0.5", "--cap", "120", "--truth-poses",
                 "--out", str(out)]) == 0
    summary = read_json(out / "summary.json")
    assert summary["live_rate"] == 1.0 and "live, two processes over real sockets" in (out / "report.md").read_text()
    live = json.loads((out / "trials.jsonl").read_text().splitlines()[0])
    sim, _ = _trial(world, truth_vision, delay_s=0.5)
    assert live["success"] and sim["success"], (live["failure"], sim["failure"])
    assert [c[1:3] for c in live["details"]["commands"]] == [[f"S{k}", "SUCCESS"] for k in range(1, 8)]
    assert abs(live["completion_time_s"] - sim["completion_time_s"]) < 1.5
    info = live["details"]["live"]
    assert info["relay"]["connections"] >= 1 and info["relay"]["datagrams_out"] > 50    # feedback through the relay
    assert info["relay"]["stream_bytes"]["up"] == live["bytes_up"] > 0                    # every surgeme byte crossed it
    assert info["robot_lag"]["ticks"] > 500


def test_the_live_link_runs_the_configured_delays_in_wall_seconds():
    from pipeline.loop.live import SharedClock, wall_link_model

    cfg = LoopConfig(delay_s=1.0, jitter_s=0.1, loss=0.2, outages=((10.0, 2.0),))
    model = wall_link_model(cfg, rate=0.5)                 # half speed: every world second lasts two
    assert model.up.delay_s == model.down.delay_s == 2.0 and model.up.jitter_s == 0.2 and model.down.loss == 0.2
    assert (model.outages[0].start_s, model.outages[0].duration_s) == (20.0, 4.0)
    clock = SharedClock(rate=0.5, t_start=30.0)
    assert clock() == 30.0                                 # stands still before the go
    clock.wall_start = 1000.0
    assert clock.wall_due(31.0) == 1002.0


def _robot_on_truth(world, truth_vision):
    """(runtime, executor) of a robot on seed 3's calm board, perceiving the truth, 0.5 s in."""
    from pipeline.robot.executor import Executor
    from pipeline.robot.runtime import RobotRuntime

    world.reset(3, turbulence=0.0)
    truth_vision.reset()
    truth_vision.calibrate_from_truth()
    rt = RobotRuntime(world, truth_vision, latency_s=0.0)
    ex = Executor(world, rt, truth_vision)
    rt.advance(0.5)
    return rt, ex


def test_robot_halts_at_a_failure_and_drops_what_followed_until_the_reset(world, truth_vision):
    """Under delay the operator sends the rest of a transfer before it learns a step failed: the
    robot must not execute (or refuse, hiding the failure) what follows, only the reset. A
    refusal does not halt (the robot did not move): the next surgeme is judged on its own."""
    import dataclasses

    from pipeline.link.session import CommandDelivered
    from pipeline.loop.robot_side import RobotSide

    rt, ex = _robot_on_truth(world, truth_vision)
    robot = RobotSide(world, rt, truth_vision, ex)
    params = m.SurgemeParams(target=(0.2, 0.0, 0.0), arm=0)

    def deliver(*cmds):
        robot.on_events([CommandDelivered(c, 0.0, rt.now) for c in cmds])

    def surgeme(seq, label):
        return m.Surgeme(seq=seq, label=label, confidence=0.9, params=params, sent_at=0.0)

    deliver(surgeme(1, m.SurgemeLabel.BRING_TOGETHER), surgeme(2, m.SurgemeLabel.TRANSFER))
    robot.step()
    robot.step()                                   # a refusal does not halt: 2 is judged (and refused) too
    assert [robot.log[k].status for k in (1, 2)] == ["REFUSED", "REFUSED"]
    assert robot.status().state is m.ExecutorState.IDLE
    real = robot.ex.execute                        # the third surgeme FAILS (as a grasp that slipped)
    robot.ex.execute = lambda cmd: dataclasses.replace(real(cmd), status=m.Outcome.FAILED, failure="dropped")
    deliver(surgeme(3, m.SurgemeLabel.LIFT), surgeme(4, m.SurgemeLabel.BRING_TOGETHER), surgeme(5, m.SurgemeLabel.TRANSFER))
    robot.step()
    robot.ex.execute = real
    robot.step()
    robot.step()
    st = robot.status()
    assert [robot.log[k].status for k in (3, 4, 5)] == ["FAILED", "dropped", "dropped"]
    assert "halted after surgeme 3" in robot.log[4].reason
    assert st.state is m.ExecutorState.STOPPED and (st.last_seq, st.last_outcome) == (3, m.Outcome.FAILED)
    deliver(m.Reset(seq=6, reason=m.ResetReason.RESYNC, sent_at=0.0), surgeme(7, m.SurgemeLabel.DROP))
    robot.step()
    st = robot.status()
    assert st.state is m.ExecutorState.IDLE and (st.last_seq, st.last_outcome) == (6, m.Outcome.SUCCESS)
    robot.step()                                   # after the reset, surgemes run again (this one is refused)
    assert robot.log[7].status == "REFUSED" and robot.status().last_seq == 7
    # the feedback names the outcomes before the last too; a dropped surgeme has none
    O = m.Outcome
    assert robot.status().outcomes() == {7: O.REFUSED, 6: O.SUCCESS, 3: O.FAILED, 2: O.REFUSED, 1: O.REFUSED}


@pytest.mark.slow
@pytest.mark.parametrize("with_s1", [True, False])
def test_a_descent_onto_another_ring_than_s1_named_replans_onto_it(world, truth_vision, with_s1):
    """S1 is named early from where the reach was heading and may name a neighbour; S2, named
    from where the operator's tool descends, wins: the robot grasps that ring. With S1 refused
    (named so early that no ring lay near its target), S2 makes the approach itself."""
    rt, ex = _robot_on_truth(world, truth_vision)
    truth = world.truth()
    rings = {t.index: world.world_to_base(t.T_world_peg[:3, 3]) for t in truth}
    rings["centre"] = world.world_to_base(np.array([0.0, 0.0, truth[0].T_world_peg[2, 3]]))   # no ring there
    a, b = sorted(k for k in rings if k != "centre")[:2]

    def surgeme(seq, label, ring):
        return m.Surgeme(seq=seq, label=label, confidence=0.9, params=m.SurgemeParams(target=tuple(rings[ring]), arm=0),
                         sent_at=0.0)

    first = ex.execute(surgeme(1, m.SurgemeLabel.APPROACH_PEG, a if with_s1 else "centre"))
    assert first.status is (m.Outcome.SUCCESS if with_s1 else m.Outcome.REFUSED), first.reason
    assert ex.execute(surgeme(2, m.SurgemeLabel.ALIGN_GRASP, b)).status is m.Outcome.SUCCESS
    assert ex.execute(surgeme(3, m.SurgemeLabel.LIFT, b)).status is m.Outcome.SUCCESS
    held = [t.index for t in world.truth() if 0 in t.held_by]
    assert held == [b], held


@pytest.mark.slow
@pytest.mark.parametrize("with_s6", [True, False])
def test_a_drop_onto_another_pole_than_s6_named_replans_onto_it(world, truth_vision, with_s6):
    """The same for S6/S7: S7, named from where the held ring descends, wins over S6's guess;
    with S6 refused (named at a pole that a ring occupies), S7 makes the approach itself."""
    from synthetic.peg_world import LEFT_POLES, RIGHT_POLES

    rt, ex = _robot_on_truth(world, truth_vision)
    truth = world.truth()
    ring = truth[0]
    empty = [k for k in (RIGHT_POLES if ring.pole in LEFT_POLES else LEFT_POLES) if all(t.pole != k for t in truth)]
    tips = {k: world.world_to_base(np.array([*xy, 0.035])) for k, xy in enumerate(mjcf.pole_positions(world.config))}
    a, b = empty[0], empty[1]
    at = tuple(world.world_to_base(ring.T_world_peg[:3, 3]))
    steps = [(m.SurgemeLabel.APPROACH_PEG, 0, at), (m.SurgemeLabel.ALIGN_GRASP, 0, at), (m.SurgemeLabel.LIFT, 0, at),
             (m.SurgemeLabel.BRING_TOGETHER, 0, at), (m.SurgemeLabel.TRANSFER, 0, at),
             (m.SurgemeLabel.APPROACH_POLE, 1, tuple(tips[a])), (m.SurgemeLabel.DROP, 1, tuple(tips[b]))]
    if not with_s6:
        steps[5] = (m.SurgemeLabel.APPROACH_POLE, 1, tuple(tips[truth[1].pole]))    # taken by a ring: refused
    for seq, (label, arm, target) in enumerate(steps, start=1):
        out = ex.execute(m.Surgeme(seq=seq, label=label, confidence=0.9, params=m.SurgemeParams(target=target, arm=arm),
                                   sent_at=0.0))
        refused = not with_s6 and seq == 6
        assert out.status is (m.Outcome.REFUSED if refused else m.Outcome.SUCCESS), (label, out.reason)
    assert next(t.pole for t in world.truth() if t.index == ring.index) == b


def test_a_refusal_is_an_error_unless_a_later_surgeme_of_its_step_corrected_it():
    import types

    from pipeline.operator.station import OperatorStation

    station = OperatorStation(types.SimpleNamespace(), None, None, send_surgeme=None, send_reset=None)
    lift = m.SurgemeLabel.LIFT
    station.sender.sent = [types.SimpleNamespace(seq=1, segment=0, label=lift),
                           types.SimpleNamespace(seq=2, segment=0, label=lift),
                           types.SimpleNamespace(seq=3, segment=1, label=lift)]
    station.human = types.SimpleNamespace(current=types.SimpleNamespace(index=1))
    station._refused = {1}                 # refused, then corrected by 2 in the same step 0
    assert not station._refusal_stands() and not station._refused
    station._refused = {3}                 # refused while its step 1 goes on: a correction may still come
    assert not station._refusal_stands() and station._refused == {3}
    station.human.current = types.SimpleNamespace(index=2)
    assert station._refusal_stands()       # step 1 is over and nothing replaced 3


def test_a_refused_approach_is_judged_by_its_stand_in_not_at_its_steps_end():
    # an S1 refused (named early, from where the reach was heading): the S2 of the next step
    # makes the approach itself; a reset at the S1 step's end would undo that stand-in
    import types

    from pipeline.operator.station import OperatorStation

    L = m.SurgemeLabel
    station = OperatorStation(types.SimpleNamespace(), None, None, send_surgeme=None, send_reset=None)
    s1 = types.SimpleNamespace(seq=1, segment=0, label=L.APPROACH_PEG)
    station.sender.sent = [s1]
    station.human = types.SimpleNamespace(current=types.SimpleNamespace(index=1))
    station._refused = {1}
    assert not station._refusal_stands() and station._refused == {1}     # S2's step under way: wait for it
    station.sender.sent.append(types.SimpleNamespace(seq=2, segment=1, label=L.ALIGN_GRASP))
    assert not station._refusal_stands() and not station._refused        # S2 sent: its own outcome judges
    station.sender.sent = [s1]
    station._refused = {1}
    station.human.current = types.SimpleNamespace(index=2)
    assert station._refusal_stands() is s1                                # the next step over, no stand-in
    # an S3 refused has no stand-in: judged at its own step's end, as before
    s3 = types.SimpleNamespace(seq=3, segment=2, label=L.LIFT)
    station.sender.sent, station._refused = [s3], {3}
    station.human.current = types.SimpleNamespace(index=3)
    assert station._refusal_stands() is s3


def test_a_grasp_whose_refusal_no_view_showed_still_counts_against_its_ring():
    # while S1 looks for its ring before refusing, S2-S4 queue behind it and are refused at once:
    # the view that reaches the station names only the last refusal (S4). The ring is still the
    # one the robot would not take, so the surgeon's give-up rule counts it (world 39854 at 1 s:
    # 11 redos of a ring standing on its edge, none counted)
    import types

    from pipeline.operator.station import OperatorStation

    L = m.SurgemeLabel
    ring, meet = (0.21, 0.06, 0.01), (0.20, 0.0, 0.015)

    def station_after(outcomes):
        resets = []
        st = OperatorStation(types.SimpleNamespace(), None, None, send_surgeme=None,
                             send_reset=lambda reason: resets.append(reason) or types.SimpleNamespace(seq=6))
        st.sender.sent = [types.SimpleNamespace(seq=k, segment=k - 1, label=label, target=target)
                          for k, (label, target) in enumerate([(L.APPROACH_PEG, ring), (L.ALIGN_GRASP, ring),
                                                              (L.LIFT, ring), (L.BRING_TOGETHER, meet)], start=1)]
        st.human = types.SimpleNamespace(current=types.SimpleNamespace(index=4), refused_at=[], done=False,
                                         pause=lambda: None)
        st.state = "working"
        for k, (seq, outcome, *earlier) in enumerate(outcomes, start=1):
            st.feedback = m.Feedback(seq=k, stamp=float(k), executor=m.ExecutorStatus(
                state=m.ExecutorState.EXECUTING if k < len(outcomes) else m.ExecutorState.IDLE, last_seq=seq,
                last_outcome=outcome, earlier=earlier[0] if earlier else ()))
            st._check_feedback(float(k))
        return st, resets

    st, resets = station_after([(4, m.Outcome.REFUSED)])            # S1-S3's refusals never shown
    assert resets == [m.ResetReason.RESYNC] and st.stats.error_recoveries == 1
    assert st.human.refused_at == [ring[:2]]
    # the grasp was reported done: the S4's refusal is not the ring's (it slipped, or was dropped)
    st, resets = station_after([(2, m.Outcome.SUCCESS), (4, m.Outcome.REFUSED)])
    assert resets == [m.ResetReason.RESYNC] and st.human.refused_at == []
    # a view names the outcomes before the last too: the grasp's success (S1, S2 done, the lift
    # refused: the ring slipped) is known without a view of its own, and the ring is not blamed
    R, S = m.Outcome.REFUSED, m.Outcome.SUCCESS
    st, resets = station_after([(4, R, (R, S, S))])
    assert resets == [m.ResetReason.RESYNC] and st.human.refused_at == []
    # and the grasp's own refusal (S1 refused, then its stand-in S2) counts against the ring
    st, resets = station_after([(4, R, (R, R, R))])
    assert resets == [m.ResetReason.RESYNC] and st.human.refused_at == [ring[:2]]


def test_a_ring_the_surgeon_gave_up_brings_no_resync(world):
    # once the surgeon has left a ring alone (refused there give_up_refusals times), its place in
    # the replica is no reason to resync: world 39854 at 1 s, a ring on its edge reported a few mm
    # elsewhere in each view, brought a "diverged" reset every 5 s until the cap
    import types

    from pipeline.operator.human import HumanConfig, HumanOperator
    from pipeline.operator.station import OperatorStation

    world.reset(5, turbulence=0.0)
    fb = _feedback_of(world)
    ring = next(o for o in fb.objects if o.category == "peg")
    off = dataclasses.replace(ring, position=tuple(np.add(ring.position, (0.008, 0.0, 0.0))))   # 8 mm off: > 5 mm
    view = dataclasses.replace(fb, seq=2, objects=tuple(off if o is ring else o for o in fb.objects))

    def station(refusals: int):
        replica = Replica()
        replica.sync(fb)
        h = HumanOperator(draw_subject(0, 0, "eval"), np.random.default_rng(0), (0, 1, 2, 3, 4, 5))
        h.refused_at = [tuple(ring.position[:2])] * refusals
        h.done, h.gave_up = True, refusals >= h.cfg.give_up_refusals
        st = OperatorStation(replica, None, None, send_surgeme=None,
                             send_reset=lambda reason: types.SimpleNamespace(seq=1))
        st.human, st.state, st.feedback = h, "working", view
        st._check_feedback(1.0)
        return st

    assert station(refusals=1).state == "resetting"                  # a ring still tried: resync
    given_up = station(refusals=HumanConfig().give_up_refusals)
    assert given_up.state == "done" and given_up.stats.resyncs == 0


def test_a_remote_jaw_still_closed_is_a_divergence(world):
    import types

    from pipeline.operator.scene import scene_of_world
    from pipeline.operator.station import OperatorStation

    world.reset(5, turbulence=0.0)
    station = OperatorStation(types.SimpleNamespace(world=world), None, None, send_surgeme=None, send_reset=None)
    jaws = scene_of_world(world).jaws
    tools = lambda j1: tuple(m.ToolState(tip=(0.2, 0.0, 0.05), jaw=j) for j in (float(jaws[0]), j1))  # noqa: E731
    assert not station._jaw_mismatch(m.Feedback(seq=1, stamp=0.0, tools=tools(float(jaws[1]) + 0.1)))
    assert station._jaw_mismatch(m.Feedback(seq=2, stamp=0.0, tools=tools(abs(float(jaws[1]) - 0.4))))


@pytest.mark.slow
def test_an_outage_mid_trial_loses_no_surgeme(world, truth_vision):
    r, art = _trial(world, truth_vision, delay_s=0.5, outages=((4.0, 3.0),))
    assert r["success"], r["failure"]
    robot = art["robot"]
    delivered = sorted(robot.log)
    assert delivered == [s.seq for s in art["station"].sender.sent]
    assert r["details"]["link_up"]["rejected"] == {}


@pytest.mark.slow
def test_teleoperator_sees_the_lag_and_switches_to_move_and_wait(world):
    from pipeline.loop.sweep import run_one

    cfg = LoopConfig(mode="teleop", transfers=1, delay_s=1.0, cap_s=200.0)
    r = run_one(cfg, seed=40, trial=0, world=world, vision=None)
    assert r["details"]["observed_lag_s"] == pytest.approx(2.0, abs=0.4)    # the round trip, as seen
    assert r["details"]["homing"]["move_and_wait"] > 0
    assert r["bytes_per_s"][1] > 1e6                                        # video down, real frames
    # the ring lands, then the person still has to see it through the lag: a cap in between is a
    # success (the robot-side definition), with the same completion time
    assert r["success"] and r["active_s"] > r["completion_time_s"] + 0.5
    capped = run_one(dataclasses.replace(cfg, cap_s=r["completion_time_s"] + 0.3), seed=40, trial=0, world=world,
                     vision=None)
    assert capped["success"] and capped["completion_time_s"] == pytest.approx(r["completion_time_s"])
    assert capped["active_s"] < r["active_s"]


def _trial_record(mode, delay, ok, t, seed=0):
    """A trial's result record as the sweep writes it (the fields the summary reads)."""
    return {"mode": mode, "delay_s": delay, "seed": seed, "success": ok, "completion_time_s": t if ok else None,
            "seated": 6, "world_s": 100.0, "wall_s": 90.0, "bytes_per_s": [100.0, 5000.0], "rgbd_frame_bytes": 240000,
            "failure": "" if ok else "timeout",
            "details": {"table_v": {"recognition_s": 1.0, "robot_s": 2.0, "user_s": 2.0, "wait_s": 1.0},
                        "named_object": 7, "wrong_object": 1, "surgemes_sent": 7, "wrong_label": 0,
                        "replica_error_mm": [1.0, 2.0], "observed_lag_s": delay * 2,
                        "homing": {"continuous": 3, "move_and_wait": 1}}}


def test_summary_schema_and_report(tmp_path):
    from evaluation.loop_metrics import summarise, write_report

    trial = _trial_record
    results = [trial("asap", 0.0, True, 90.0), trial("asap", 0.0, True, 94.0), trial("teleop", 0.0, True, 150.0),
               trial("teleop", 0.0, False, None), trial("asap", 5.0, True, 97.0), trial("teleop", 5.0, False, None)]
    s = summarise(results)
    keys = {"mode", "delay_s", "trials", "success_rate", "success_ci95", "completion_time_s", "bytes_per_s",
            "traffic_ratio"}
    assert all(keys <= set(e) for e in s["results"])
    a0 = next(e for e in s["results"] if e["mode"] == "asap" and e["delay_s"] == 0.0)
    assert a0["success_rate"] == 1.0 and a0["completion_time_s"]["mean"] == 92.0
    assert 0.0 <= a0["success_ci95"][0] < 1.0 == a0["success_ci95"][1]
    assert a0["traffic_ratio"] == pytest.approx(5100.0 / (240000 * 30))
    t0 = next(e for e in s["results"] if e["mode"] == "teleop" and e["delay_s"] == 0.0)
    assert t0["success_rate"] == 0.5 and t0["failures"] == {"timeout": 1}
    write_report(tmp_path, s, {"command": "asap eval loop", "seed": 1, "trials": 2})
    assert (tmp_path / "fig11_success.png").stat().st_size > 0 and (tmp_path / "fig12_time.png").exists()
    assert "| asap | 0 | 2 |" in (tmp_path / "report.md").read_text()
    assert a0["replica_error_mm_p95_ci95"] == [a0["replica_error_mm_p95"]] * 2 == [2.0, 2.0]   # two alike worlds


def test_a_success_without_a_time_and_a_t_test_of_one_trial_still_give_a_valid_summary(tmp_path):
    # a success should always have its time; one without (its last ring seated after the last
    # check) is left out of the times, not the end of the sweep; and a t-test with one side
    # empty is NaN, which JSON cannot hold: null in summary.json
    from pipeline.cli.loop import _write_sweep

    results = [_trial_record("asap", 0.0, True, 90.0), _trial_record("teleop", 0.0, True, None),
               _trial_record("asap", 1.0, True, 95.0), _trial_record("teleop", 1.0, True, 150.0)]
    for r in results:
        r["trial"] = 0
    meta = {"command": "asap eval loop", "seed": 1, "trials": 1, "turbulence": 1.0, "recogniser": "perfect",
            "perception": "vision service", "versions": {}}
    assert _write_sweep("asap eval loop", tmp_path, results, meta) == 0

    def no_nan(token):
        raise AssertionError(f"summary.json holds {token}")

    summary = json.loads((tmp_path / "summary.json").read_text(), parse_constant=no_nan)
    t0 = next(e for e in summary["results"] if e["mode"] == "teleop" and e["delay_s"] == 0.0)
    assert t0["success_rate"] == 1.0 and t0["completion_time_s"]["n"] == 0
    assert next(t for t in summary["t_tests"] if t["delay_s"] == 0.0)["p"] is None


def test_delay_cost_pairs_trials_by_seed_and_counts_those_within_the_budget(tmp_path):
    from evaluation.loop_metrics import report, summarise

    zero = {10: 90.0, 11: 95.0, 12: 100.0, 13: 93.0}
    five = {10: 96.0, 11: 99.0, 12: 109.0}                  # +6, +4, +9 (over 5 + 2); 13 failed at 5 s
    results = ([_trial_record("asap", 0.0, True, t, seed=k) for k, t in zero.items()]
               + [_trial_record("asap", 5.0, True, t, seed=k) for k, t in five.items()]
               + [_trial_record("asap", 5.0, False, None, seed=13), _trial_record("asap", 5.0, True, 80.0, seed=99)])
    (cost,) = summarise(results)["delay_cost"]
    assert (cost["mode"], cost["delay_s"], cost["reference_delay_s"]) == ("asap", 5.0, 0.0)
    assert cost["pairs"] == 3 and cost["unpaired"] == 2           # seed 13 failed, seed 99 has no 0 s trial
    assert cost["mean_s"] == pytest.approx(19 / 3) and cost["median_s"] == pytest.approx(6.0)
    assert cost["ci95"][0] <= cost["mean_s"] <= cost["ci95"][1] and 4.0 <= cost["ci95"][0] < cost["ci95"][1] <= 9.0
    assert cost["budget_s"] == 7.0 and cost["within_budget"] == 2
    assert summarise(results)["delay_cost"] == [cost]             # seeded: the same interval every time
    text = report(summarise(results), {"command": "asap eval loop"})
    assert "| asap | 5 | 0 | 3 | +6.3 (" in text and "2 of 3 (<= 7 s)" in text
    # a seed twice in a cell (two sweeps merged) pairs with nothing
    twice = results + [_trial_record("asap", 5.0, True, 100.0, seed=10)]
    (cost,) = summarise(twice)["delay_cost"]
    assert cost["pairs"] == 2 and cost["unpaired"] == 4


def test_merge_combines_sweeps_run_apart_and_refuses_what_does_not_belong_together(tmp_path, capsys):
    import json

    from pipeline.cli.main import main

    def sweep(name, mode, seeds, recogniser="perfect", torch="2.14.1"):
        d = tmp_path / name
        d.mkdir()
        rows = [_trial_record(mode, 0.5, True, 90.0 + s % 7, seed=s) for s in seeds]
        (d / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (d / "summary.json").write_text(json.dumps({"command": f"asap eval loop --modes {mode}", "seed": seeds[0],
                                                    "trials": len(seeds), "turbulence": 1.0, "recogniser": recogniser,
                                                    "perception": "vision service", "code": f"code-{mode}",
                                                    "versions": {"torch": torch, "python": "3.11.7"}}))
        return d

    a, t = sweep("a", "asap", [10, 11]), sweep("t", "teleop", [10, 11], torch="2.13.0")
    assert main(["eval", "loop", "--merge", str(a), str(t), "--out", str(tmp_path / "m")]) == 0
    s = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert {(e["mode"], e["trials"]) for e in s["results"]} == {("asap", 2), ("teleop", 2)}
    assert "--modes asap" in s["command"] and "--modes teleop" in s["command"]
    assert s["codes"] == ["code-asap", "code-teleop"]          # the merge says it spans two codes
    assert s["versions"] == {"python": "3.11.7", "torch": "2.14.1 / 2.13.0"}      # and two stacks
    assert len((tmp_path / "m" / "trials.jsonl").read_text().splitlines()) == 4
    capsys.readouterr()
    assert main(["eval", "loop", "--merge", str(a), str(a), "--out", str(tmp_path / "m2")]) == 2
    assert "in two sweeps" in capsys.readouterr().err
    live = sweep("l", "teleop", [12], recogniser="live")
    assert main(["eval", "loop", "--merge", str(a), str(live), "--out", str(tmp_path / "m3")]) == 2
    assert "differ in recogniser" in capsys.readouterr().err
    assert main(["eval", "loop", "--merge", str(tmp_path), "--out", str(tmp_path / "m4")]) == 2
    assert "not a finished sweep" in capsys.readouterr().err
    # the trial settings that sweep.json records (cap, vision latency...) must agree as well
    shared = {"seed": 10, "cap_s": 300.0, "vision_latency_s": 0.6, "turbulence": 1.0}
    (a / "sweep.json").write_text(json.dumps({"settings": shared}))
    (t / "sweep.json").write_text(json.dumps({"settings": {**shared, "seed": 99}}))   # seeds may differ
    assert main(["eval", "loop", "--merge", str(a), str(t), "--out", str(tmp_path / "m5")]) == 0
    (t / "sweep.json").write_text(json.dumps({"settings": {**shared, "cap_s": 200.0, "vision_latency_s": 0.3}}))
    assert main(["eval", "loop", "--merge", str(a), str(t), "--out", str(tmp_path / "m6")]) == 2
    err = capsys.readouterr().err
    assert "differ in --cap (a: 300.0, t: 200.0)" in err and "differ in --vision-latency" in err
    (t / "sweep.json").write_text("{not json")
    assert main(["eval", "loop", "--merge", str(a), str(t), "--out", str(tmp_path / "m7")]) == 2
    assert "sweep.json is unreadable" in capsys.readouterr().err
    for name in ("m2", "m3", "m6", "m7"):
        assert not (tmp_path / name).exists()


def test_loop_commands_refuse_an_output_folder_that_is_not_theirs(tmp_path, capsys):
    from pipeline.cli.main import main

    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["run", "loop", "--out", str(tmp_path)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "mine.txt").read_text() == "keep me"
    assert main(["run", "loop", "--live", "--mode", "teleop", "--rate", "0", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "ASAP mode only" in err and "--rate must be > 0" in err and not (tmp_path / "x").exists()
    assert main(["eval", "loop", "--live", "--modes", "asap,teleop", "--rate", "-1", "--workers", "2",
                 "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "ASAP mode only" in err and "--rate must be > 0" in err and "--workers 1" in err
    assert not (tmp_path / "y").exists()


def test_an_interrupted_run_or_sweep_is_theirs_to_overwrite(tmp_path, capsys):
    # an interrupted sweep (or robot run) leaves trials.partial.jsonl and no summary: a rerun
    # with --overwrite may replace it (it was refused as "not a loop sweep"); without, it says so
    from pipeline.cli.main import main

    for cmd, partial in ((["eval", "loop"], "trials.partial.jsonl"), (["run", "robot"], "transfers.partial.jsonl")):
        out = tmp_path / partial
        out.mkdir()
        (out / partial).write_text('{"trial": 0}\n')
        assert main([*cmd, "--trials", "0", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "pass --overwrite" in err and "not empty" not in err
        assert main([*cmd, "--trials", "0", "--out", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert "--trials" in err and str(out) not in err
        assert (out / partial).exists()         # bad input: nothing touched


def test_the_replica_is_scored_in_the_frame_the_robot_acts_in(world):
    # the arm's actuation bias (1-2 mm, unknown to the robot) is absorbed by its hand-eye
    # calibration: the true rings, scored against the replica, are where a commanded point of
    # the robot's base frame puts the tool (TruthProbe's convention), not the unshifted frame
    from pipeline.loop.asap import rings_in_robot_frame

    world.reset(38799, turbulence=0.0)
    truth = np.array([t.T_world_peg[:3, 3] for t in world.truth()])
    got = rings_in_robot_frame(world)
    assert got.shape == (6, 3)
    np.testing.assert_allclose(np.array([world.base_to_world(p) for p in got]) + world.bias_world, truth, atol=1e-9)
    plain = np.array([world.world_to_base(p) for p in truth])
    assert np.allclose(np.linalg.norm(plain - got, axis=1), np.linalg.norm(world.bias_world)) and np.linalg.norm(world.bias_world) >= 0.001


def test_wilson_intervals_hold_the_proportion_with_exact_ends():
    # 6/6 once gave an upper end of 0.9999999999999999, and the sweep's plot rejected the
    # negative error bar after a 78-minute sweep
    from common.stats import wilson_interval

    for n in range(1, 61):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0
    lo, hi = wilson_interval(6, 6)
    assert hi == 1.0 and abs(lo - 0.6097) < 1e-3


def test_a_pooled_percentiles_interval_resamples_whole_worlds():
    # one world of 20 holds every large error: resampled ring by ring the pooled p95 looks sure
    # of itself; resampled world by world (the independent units) it may be that world or not
    from common.stats import pooled_percentile_ci95

    worlds = [[0.5] * 6 for _ in range(19)] + [[3.0] * 6]
    lo, hi = pooled_percentile_ci95(worlds, resamples=2000)
    assert lo == 0.5 and hi == 3.0
    assert pooled_percentile_ci95(worlds, resamples=2000) == (lo, hi)      # seeded
    lo, hi = pooled_percentile_ci95([[1.0, 2.0, 3.0]])
    assert lo == hi == pytest.approx(2.9)
    assert all(math.isnan(v) for v in pooled_percentile_ci95([[], []]))


def test_reports_record_the_command_as_typed_also_under_python_m(monkeypatch):
    from pipeline.cli.loop import invoked_command

    monkeypatch.setattr("sys.argv", ["/repo/pipeline/cli/__main__.py", "eval", "loop", "--out", "a b"])
    assert invoked_command() == "asap eval loop --out 'a b'"
    monkeypatch.setattr("sys.argv", ["/venv/bin/asap", "run", "loop"])
    assert invoked_command() == "asap run loop"
    monkeypatch.setattr("sys.argv", ["/repo/pipeline/cli/main.py", "eval", "loop"])       # python -m pipeline.cli.main
    assert invoked_command() == "asap eval loop"
    monkeypatch.setattr("sys.argv", ["/venv/bin/pytest", "-q"])          # a test calling main: not pytest's arguments
    assert invoked_command("asap run robot") == "asap run robot"


def test_a_sweep_killed_outright_keeps_its_runs_time_up_to_its_last_finished_trial(tmp_path, monkeypatch):
    # a lost session kills the sweep with no ``finally``: sweep.json must already hold this run's
    # trials and wall time after each finished trial, or the published sweep's wall time is lost
    from pipeline.cli.main import main
    from pipeline.loop import resume

    out = tmp_path / "sweep"
    seen = []

    def killed_after_one(tasks, *, on_result, **kw):
        cfg, seed, trial = tasks[0]
        on_result(0, {"mode": cfg.mode, "delay_s": cfg.delay_s, "trial": trial, "success": True})
        seen.append(json.loads((out / resume.SWEEP_FILE).read_text())["runs"])    # what a kill now leaves
        raise KeyboardInterrupt

    monkeypatch.setattr("pipeline.loop.sweep.run_sweep", killed_after_one)
    assert main(["eval", "loop", "--delays", "0", "--modes", "teleop", "--trials", "2", "--truth-poses",
                 "--out", str(out)]) != 0                        # interrupted, said so
    (runs,) = seen
    assert [(r["trials_run"], r["complete"]) for r in runs] == [(1, False)] and runs[0]["wall_s"] >= 0
    assert len((out / resume.PARTIAL_FILE).read_text().splitlines()) == 1


def test_a_sweep_goes_on_where_it_stopped_and_refuses_to_mix_settings_or_code(tmp_path, capsys):
    # real (short) teleoperated trials: a sweep of two, then left as a sweep interrupted after
    # its first trial leaves its folder, then resumed: the resumed sweep's records are the
    # uninterrupted one's (wall times aside), and only the missing trial ran again
    from pipeline.cli.main import main
    from pipeline.loop import resume

    flags = ["--delays", "0", "--modes", "teleop", "--transfers", "1", "--cap", "1.5", "--seed", "39620",
             "--truth-poses"]
    part = tmp_path / "part"
    assert main(["eval", "loop", *flags, "--trials", "2", "--out", str(part)]) == 0

    def records(d):
        rows = [json.loads(line) for line in (d / "trials.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]

    whole = records(part)
    # what an interrupted sweep leaves: sweep.json, the finished trials in trials.partial.jsonl, no summary
    first = (part / "trials.jsonl").read_text().splitlines()[0]
    (part / resume.PARTIAL_FILE).write_text(first + "\n" + '{"mode": "teleop", "del')   # the second torn by a kill
    (part / "trials.jsonl").unlink()
    (part / "summary.json").unlink()
    capsys.readouterr()
    # what it has so far can be reported (--merge reads an interrupted sweep's finished trials)
    assert main(["eval", "loop", "--merge", str(part), "--out", str(tmp_path / "so_far")]) == 0
    so_far = json.loads((tmp_path / "so_far" / "summary.json").read_text())
    assert [e["trials"] for e in so_far["results"]] == [1] and "interrupted: 1 of 2 trials finished" in so_far["command"]
    assert main(["eval", "loop", *flags, "--trials", "2", "--out", str(part)]) == 2   # not without --resume
    assert "pass --overwrite" in capsys.readouterr().err
    for extra, said in ((["--cap", "2"], "--cap = 1.5, this command asks for 2.0"),
                        (["--trials", "1", "--modes", "asap"], "does not ask for (e.g. teleop at 0 s, trial 0)"),
                        (["--overwrite"], "choose one")):
        assert main(["eval", "loop", *flags, "--trials", "2", *extra, "--out", str(part), "--resume"]) == 2
        assert said in capsys.readouterr().err
    assert main(["eval", "loop", *flags, "--trials", "2", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", "loop", *flags, "--trials", "2", "--out", str(part), "--resume"]) == 0
    assert records(part) == whole and len(whole) == 2
    header = json.loads((part / resume.SWEEP_FILE).read_text())
    assert [r["trials_run"] for r in header["runs"]] == [2, 1] and all(r["complete"] for r in header["runs"])
    summary = json.loads((part / "summary.json").read_text())
    assert summary["runs"] == 2 and summary["code"] == header["code"] and summary["sweep_wall_s"] > 0
    assert "kept 1 trials finished by earlier runs" in summary["command"]
    assert not (part / resume.PARTIAL_FILE).exists()
    # each run says where it ran; a folder another run holds is refused, and so is another stack
    assert all(r["machine"]["cores"] == os.cpu_count() and r["machine"]["cpu"] for r in header["runs"])
    held = resume.hold(part)
    try:
        assert main(["eval", "loop", *flags, "--trials", "3", "--out", str(part), "--resume"]) == 2
        assert "another run of this sweep is using it" in capsys.readouterr().err
        # held first, read after: the folder is not read while another run may still write it
        assert main(["eval", "loop", *flags, "--trials", "3", "--cap", "2", "--out", str(part), "--resume"]) == 2
        err = capsys.readouterr().err
        assert "another run of this sweep is using it" in err and "--cap" not in err
    finally:
        held.close()
    stack = json.loads(json.dumps(header))
    stack["versions"]["numpy"] = "0.0"
    (part / resume.SWEEP_FILE).write_text(json.dumps(stack))
    assert main(["eval", "loop", *flags, "--trials", "3", "--out", str(part), "--resume"]) == 2
    assert "ran on numpy 0.0" in capsys.readouterr().err
    # a finished sweep can be extended, but not on other code
    header["code"] = "0" * 16
    (part / resume.SWEEP_FILE).write_text(json.dumps(header))
    assert main(["eval", "loop", *flags, "--trials", "3", "--out", str(part), "--resume"]) == 2
    assert "ran on other code or weights" in capsys.readouterr().err
    assert len(records(part)) == 2 and (part / "summary.json").exists()     # refused: nothing touched


def test_teleoperation_is_set_against_the_same_subjects_own_time_on_the_same_boards():
    from evaluation.loop_metrics import report, summarise

    def asap(seed, own):
        r = _trial_record("asap", 0.0, True, own + 1.0, seed=seed)
        r["details"]["operator_done_s"] = own
        return r

    results = [asap(1, 100.0), asap(2, 110.0), asap(3, 90.0),
               _trial_record("teleop", 0.0, True, 120.0, seed=1), _trial_record("teleop", 0.0, True, 121.0, seed=2),
               _trial_record("teleop", 0.0, False, None, seed=3),            # failed: no pair
               _trial_record("teleop", 0.0, True, 500.0, seed=4),            # no ASAP trial of that board
               _trial_record("teleop", 5.0, True, 300.0, seed=1)]            # another delay: not the reference
    own = summarise(results)["teleop_vs_own_time"]
    assert own["delay_s"] == 0.0 and own["pairs"] == 2
    assert own["teleop_mean_s"] == pytest.approx(120.5) and own["own_mean_s"] == pytest.approx(105.0)
    assert own["ratio"] == pytest.approx(120.5 / 105.0)
    assert "120.5 s vs 105.0 s, +15% over 2 pairs" in report(summarise(results), {"command": "asap eval loop"})
    assert summarise([r for r in results if r["mode"] == "teleop"])["teleop_vs_own_time"] is None


def test_a_trial_stopped_in_a_surgeme_ends_when_it_stopped_not_at_the_surgeme_before():
    # --live stops the robot at the cap in the middle of a surgeme, which may already have seated
    # the last ring: the completion then runs to the stop, not to the previous surgeme's end
    from pipeline.link import messages as m
    from pipeline.loop.robot_side import Executed, RobotSide

    robot = RobotSide.__new__(RobotSide)          # its log and command in hand are all this reads
    robot.log = {1: Executed(seq=1, kind="surgeme", label="S1", delivered_at=0.0, start=1.0, end=2.0,
                             status="SUCCESS"),
                 2: Executed(seq=2, kind="surgeme", label="S2", delivered_at=0.5, start=2.0)}
    robot._busy = None
    assert robot.last_end == 2.0 and robot.last_end_at(9.0) == 2.0
    robot._busy = m.Surgeme(seq=2, label=m.SurgemeLabel.LIFT, confidence=1.0,
                            params=m.SurgemeParams(target=(0, 0, 0)), sent_at=0.0)
    assert robot.last_end_at(9.0) == 9.0
    robot._busy = m.Reset(seq=3, reason=m.ResetReason.RESYNC, sent_at=0.0)   # a reset seats nothing
    assert robot.last_end_at(9.0) == 2.0
