"""Behaviour of tracking.Sort against known answers (synthetic boxes, fixed seeds)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from common.config import ConfigError, load_yaml
from tracking import Sort, SortConfig, TrackResult, load_config
from tracking.sort import DEFAULT_CONFIG_PATH

SORT_SETTINGS = dict(max_age=1, min_hits=3, iou_threshold=0.3, presence=False)
EMPTY = np.empty((0, 6))


def box(x: float, y: float, w: float = 40, h: float = 60, score: float = 0.9, cls: int = 0) -> list[float]:
    return [x, y, x + w, y + h, score, cls]


def frame(*rows: list[float]) -> np.ndarray:
    return np.array(rows, dtype=np.float64).reshape(-1, 6)


def run(tracker: Sort, frames: list[np.ndarray]) -> list[TrackResult]:
    return [tracker.update(f) for f in frames]


def test_result_contract():
    out = Sort().update(frame(box(10, 10)))
    assert isinstance(out, TrackResult)
    assert out.tracks.shape == (len(out), 8) and out.tracks.dtype == np.float64
    assert out.presence.shape == (len(out),) and out.coasting.dtype == np.bool_
    empty = Sort().update(EMPTY)
    assert empty.tracks.shape == (0, 8) and empty.presence.shape == (0,) and empty.coasting.shape == (0,)
    assert empty.ids.dtype == np.int64 and empty.det_index.dtype == np.int64


@pytest.mark.parametrize("presence", [False, True])
def test_constant_velocity_box_keeps_one_id(presence):
    tracker = Sort(max_age=1, min_hits=3, presence=presence, presence_rule="count")
    outs = run(tracker, [frame(box(100 + 5 * t, 50 + 2 * t)) for t in range(40)])
    ids = np.concatenate([o.ids for o in outs])
    assert set(ids.tolist()) == {1}
    # SORT reports from the first frame (warm-up); the count rule needs presence_min matches first.
    first = next(t for t, o in enumerate(outs) if len(o))
    assert first == (4 if presence else 0)
    assert all(len(o) == 1 for o in outs[first:])
    last = outs[-1]
    np.testing.assert_allclose(last.boxes[0], box(100 + 5 * 39, 50 + 2 * 39)[:4], atol=0.5)
    assert last.det_index[0] == 0 and not last.coasting[0]
    assert last.presence[0] == 1.0
    # the score rule (the default) confirms a 0.9 detection at once
    outs = run(Sort(max_age=1), [frame(box(100 + 5 * t, 50 + 2 * t)) for t in range(10)])
    assert all(len(o) == 1 for o in outs) and outs[-1].presence[0] == pytest.approx(1.0, abs=1e-6)


def test_score_rule_confirms_by_evidence_and_reports_the_matched_box():
    frames = [frame(box(100 + 5 * t, 50, score=s)) for t, s in enumerate([0.5] * 8)]
    outs = run(Sort(presence_rule="score", presence_evidence=2.3, report_box="detection"), frames)
    # -ln(0.5) = 0.69 a frame: 2.3 is reached at the fourth
    assert [len(o) for o in outs[:5]] == [0, 0, 0, 1, 1]
    assert outs[3].presence[0] == pytest.approx(1 - 0.5 ** 4)
    # the default 1.6 at the third
    assert [len(o) for o in run(Sort(), frames)[:4]] == [0, 0, 1, 1]
    # a matched track carries its detection's box (report_box: detection), not the lagging state
    np.testing.assert_array_equal(outs[7].boxes[0], box(100 + 5 * 7, 50)[:4])
    lag = run(Sort(presence_rule="score", report_box="filter"), frames)[7].boxes[0]
    assert not np.array_equal(lag, outs[7].boxes[0])


def test_two_crossing_boxes_keep_their_ids():
    # A moves right, B moves left, 20 px apart vertically; they overlap for several frames.
    frames = [frame(box(0 + 10 * t, 100), box(300 - 10 * t, 120)) for t in range(31)]
    outs = run(Sort(**SORT_SETTINGS), frames)
    overlap = [t for t in range(31) if abs((0 + 10 * t) - (300 - 10 * t)) < 40]
    assert len(overlap) >= 3
    for o in outs:
        assert len(o) == 2
        by_row = dict(zip(o.det_index.tolist(), o.ids.tolist()))
        assert by_row == {0: 1, 1: 2}


@pytest.mark.parametrize("gap", [1, 3, 4])
def test_gap_shorter_than_max_age_keeps_id(gap):
    max_age = 5
    frames = [frame(box(100 + 4 * t, 80)) for t in range(10)] + [EMPTY] * gap
    frames += [frame(box(100 + 4 * t, 80)) for t in range(10 + gap, 25)]
    for presence in (False, True):
        outs = run(Sort(max_age=max_age, min_hits=3, presence=presence, presence_rule="count", coast_report=max_age),
                   frames)
        ids = {i for o in outs for i in o.ids.tolist()}
        assert ids == {1}, (presence, ids)
        assert len(outs[-1]) == 1
        gap_outs = outs[10:10 + gap]
        if presence:
            # Coasting through the gap: reported, flagged, det_index -1, presence decaying.
            assert all(len(o) == 1 and o.coasting[0] and o.det_index[0] == -1 for o in gap_outs)
            assert [o.presence[0] for o in gap_outs] == pytest.approx([1 - 0.1 * (k + 1) for k in range(gap)])
            assert not outs[10 + gap].coasting[0]  # re-found: reported at once with its id
        else:
            assert all(len(o) == 0 for o in gap_outs)  # SORT never reports coasting tracks
    # the defaults keep the id through the gap without reporting the coasting track
    outs = run(Sort(max_age=max_age), frames)
    assert {i for o in outs for i in o.ids.tolist()} == {1}
    assert all(len(o) == 0 for o in outs[10:10 + gap]) and len(outs[10 + gap]) == 1


def test_coast_report_limits_how_long_a_coasting_track_is_reported():
    frames = [frame(box(100, 80)) for _ in range(10)] + [EMPTY] * 6 + [frame(box(100, 80))]
    # after 6 misses the window still holds 4 x 2.3 - 6 x 0.5 >= 1.6: only coast_report limits
    for coast_report, shown in ((0, 0), (2, 2), (4, 4), (20, 6)):
        outs = run(Sort(max_age=10, coast_report=coast_report), frames)
        assert [len(o) for o in outs[10:16]] == [1] * shown + [0] * (6 - shown), coast_report
        assert all(o.coasting.all() and (o.det_index == -1).all() for o in outs[10:16])
        assert outs[-1].ids.tolist() == [1] and not outs[-1].coasting[0]
    with pytest.raises(ConfigError, match="coast_report must be >= 0"):
        Sort(coast_report=-1)


def test_gap_longer_than_max_age_loses_id():
    frames = [frame(box(100, 80)) for _ in range(10)] + [EMPTY] * 3 + [frame(box(100, 80)) for _ in range(10)]
    outs = run(Sort(max_age=2, min_hits=3, presence=False), frames)
    assert outs[9].ids.tolist() == [1] and outs[-1].ids.tolist() == [2]


def test_low_score_detections_carry_a_confirmed_track_but_start_none():
    # ByteTrack's second round: a burn carried by the grasper scores 0.1-0.25 for 10-16 frames
    moving = [frame(box(100 + 3 * k, 80, score=0.9 if k < 8 or k >= 28 else 0.15)) for k in range(40)]
    plain = run(Sort(max_age=10), [f[f[:, 4] >= 0.25] for f in moving])        # the detector at 0.25: lost
    assert plain[7].ids.tolist() == [1] and plain[-1].ids.tolist() == [2]
    byte = run(Sort(max_age=10, low_below=0.25), moving)
    assert byte[7].ids.tolist() == [1] and byte[-1].ids.tolist() == [1]
    assert all(not o.coasting.any() for o in byte[8:28] if len(o))           # matched, not coasting
    # low detections alone never make a track; one far from the track does not join it
    assert all(len(o) == 0 for o in run(Sort(low_below=0.25), [frame(box(50, 50, score=0.2))] * 20))
    away = run(Sort(max_age=3, low_below=0.25), [frame(box(100, 80))] * 5 + [frame(box(300, 80, score=0.2))] * 5
               + [frame(box(100, 80))])
    assert away[-1].ids.tolist() == [2]
    # off (0): the same as before for every detection
    frames = [frame(box(100 + 2 * k, 80, score=0.3 + 0.01 * k), box(300, 200 - k, score=0.5)) for k in range(30)]
    assert all((a.tracks == b.tracks).all() for a, b in zip(run(Sort(), frames), run(Sort(low_below=0.0), frames)))


def test_a_box_that_speeds_up_keeps_its_id_with_a_filter_that_allows_it():
    # a burn carried away by the grasper: 4 px/frame^2 on a 40 px box (tracking/burns.yaml)
    def ids(accel):
        tracker, y, v, seen = Sort(centre_accel_px=accel), 100.0, 0.0, set()
        for k in range(25):
            v += 4.0 if k >= 10 else 0.0
            y += v
            seen |= set(tracker.update(frame(box(100, y, w=40, h=40))).ids.tolist())
        return seen

    assert len(ids(0.5)) > 5            # SORT's slow filter falls behind: a new id every few frames
    assert ids(3.0) == {1}


def test_coasting_stops_being_reported_when_presence_falls():
    frames = [frame(box(100, 80)) for _ in range(12)] + [EMPTY] * 8
    outs = run(Sort(max_age=20, presence=True, presence_rule="count", presence_window=10, presence_min=5,
                    coast_report=20), frames)
    reported = [len(o) for o in outs[12:]]
    # Presence after k misses is (10 - k) / 10; reported while >= 5/10.
    assert reported == [1, 1, 1, 1, 1, 0, 0, 0]
    # the score rule: after k misses the window holds 10 - k matches of -ln(0.1) and k misses of 2.0
    outs = run(Sort(max_age=20, presence_rule="score", presence_evidence=2.3, presence_miss_cost=2.0, coast_report=20),
               frames)
    expected = [int((10 - k) * -np.log(0.1) - 2.0 * k >= 2.3) for k in range(1, 9)]
    assert [len(o) for o in outs[12:]] == expected == [1, 1, 1, 1, 0, 0, 0, 0]


def _flicker_frames(n: int = 60, score: float = 0.6) -> list[np.ndarray]:
    # A steady object plus a false positive present in frames t % 10 in {2, 3, 4}: three
    # consecutive hits, so exactly 3 of any 10 consecutive frames.
    frames = []
    for t in range(n):
        rows = [box(50 + t, 50)]
        if t >= 10 and t % 10 in (2, 3, 4):
            rows.append(box(400, 300, score=score))
        frames.append(frame(*rows))
    return frames


def test_flickering_detection_never_becomes_a_track_with_presence():
    outs = run(Sort(max_age=10, min_hits=3, presence=True, presence_rule="count", presence_window=10, presence_min=5),
               _flicker_frames())
    assert {i for o in outs for i in o.ids.tolist()} == {1}
    assert all(np.all(o.boxes[:, 0] < 300) for o in outs)
    # the score rule: a 0.3 flicker in 3 of every 10 frames gathers 3 x 0.36 - 7 x 0.5 < 1.6
    outs = run(Sort(presence_rule="score"), _flicker_frames(score=0.3))
    assert {i for o in outs for i in o.ids.tolist()} == {1}


def test_flickering_detection_does_become_a_track_without_presence():
    # The contrast case: plain SORT confirms three consecutive hits.
    outs = run(Sort(max_age=10, min_hits=3, presence=False), _flicker_frames())
    assert len({i for o in outs for i in o.ids.tolist()}) > 1


def test_association_is_class_aware():
    same = [box(100, 100, cls=0), box(100, 100, cls=1)]
    tracker = Sort(max_age=3, min_hits=1, presence=False)
    for _ in range(4):
        out = tracker.update(frame(*same))
    assert len(out) == 2
    assert dict(zip(out.det_index.tolist(), out.tracks[:, 6].tolist())) == {0: 0.0, 1: 1.0}
    ids_by_class = dict(zip(out.tracks[:, 6].tolist(), out.ids.tolist()))
    # Only the class-1 box is seen: it goes to the class-1 track, never to the class-0 one.
    out = tracker.update(frame(box(100, 100, cls=1)))
    assert out.ids.tolist() == [ids_by_class[1.0]] and out.det_index.tolist() == [0]
    # A box of a new class at the same place starts a new track.
    tracker.update(frame(box(100, 100, cls=2)))
    assert tracker.num_tracks == 3


def test_empty_frames():
    tracker = Sort(**SORT_SETTINGS)
    for _ in range(3):
        assert len(tracker.update(EMPTY)) == 0
    assert tracker.frame_count == 3 and tracker.num_tracks == 0
    # Integer arrays and an empty integer frame are accepted too.
    assert len(tracker.update(np.array([[10, 10, 50, 70, 1, 0]]))) == 0  # streak 1 < min_hits
    assert len(tracker.update(np.zeros((0, 6), dtype=np.int32))) == 0
    assert tracker.num_tracks == 1


def test_reset_restarts_ids_and_instances_are_independent():
    frames = [frame(box(10 + t, 10), box(300 - t, 200)) for t in range(5)]
    a = Sort(**SORT_SETTINGS)
    assert sorted(run(a, frames)[-1].ids.tolist()) == [1, 2]
    b = Sort(**SORT_SETTINGS)  # a second tracker does not continue a's numbering
    assert sorted(run(b, frames[:1])[-1].ids.tolist()) == [1, 2]
    a.reset()
    assert a.frame_count == 0 and a.num_tracks == 0
    assert sorted(run(a, frames)[-1].ids.tolist()) == [1, 2]


def test_ids_are_assigned_at_confirmation_only():
    # Tentative tracks that die unconfirmed do not use up ids.
    frames = [frame(box(10, 10))] * 4 + [frame(box(10, 10), box(500, 500))] + [frame(box(10, 10))] * 3
    frames += [frame(box(10, 10), box(300, 300))] * 4
    outs = run(Sort(max_age=1, min_hits=3, presence=False), frames)
    assert sorted({i for o in outs for i in o.ids.tolist()}) == [1, 2]


def test_presence_rises_by_one_window_step_per_match():
    tracker = Sort(presence=False, presence_window=10, min_hits=0)
    presence = [tracker.update(frame(box(5, 5))).presence[0] for _ in range(12)]
    assert presence == pytest.approx([0.1 * min(k + 1, 10) for k in range(12)])


def test_outputs_are_deterministic():
    rng = np.random.default_rng(0)
    frames = [frame(*[box(*rng.uniform(0, 500, 2)) for _ in range(int(rng.integers(0, 6)))]) for _ in range(30)]
    a = run(Sort(), frames)
    b = run(Sort(), frames)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.tracks, y.tracks)
        np.testing.assert_array_equal(x.presence, y.presence)


def test_yaml_defaults_equal_dataclass_defaults():
    assert load_yaml(SortConfig, DEFAULT_CONFIG_PATH) == SortConfig()
    text = DEFAULT_CONFIG_PATH.read_text()
    for line in text.splitlines():
        if line and not line.startswith("#"):
            assert "# (" in line, f"key without a typed comment: {line}"


def test_config_errors_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'max_age'"):
        Sort(max_agee=3)
    with pytest.raises(ConfigError, match="iou_threshold"):
        Sort(iou_threshold=1.5)
    with pytest.raises(ConfigError, match="presence_min"):
        Sort(presence_window=5, presence_min=6)
    with pytest.raises(ConfigError, match="presence_window"):
        Sort(presence_window=65, presence_min=1)
    with pytest.raises(ConfigError, match="kalman"):
        Sort(kalman="ukf")
    with pytest.raises(ConfigError, match="max_age"):
        Sort(max_age=1.5)
    with pytest.raises(ConfigError, match="low_below"):
        Sort(low_below=-0.1)
    with pytest.raises(ConfigError, match="centre_accel_px"):
        Sort(centre_accel_px=0)
    bad = tmp_path / "t.yaml"
    bad.write_text("max_age: 2\nmin_hit: 3\n")
    with pytest.raises(ConfigError, match="min_hit.*did you mean 'min_hits'"):
        load_config(bad)
    good = tmp_path / "g.yaml"
    good.write_text("max_age: 2\n")
    assert load_config(good, min_hits=1) == SortConfig(max_age=2, min_hits=1)
    assert Sort.from_yaml(good).config.max_age == 2


def test_import_has_no_side_effects():
    code = ("import sys, numpy; s0 = numpy.random.get_state()[1][:3].tolist(); import tracking; "
            "assert 'matplotlib' not in sys.modules and 'trackeval' not in sys.modules; "
            "assert numpy.random.get_state()[1][:3].tolist() == s0")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("kalman", ["vectorised", "filterpy"])
def test_a_track_moved_by_a_known_amount_keeps_its_id_at_once(kalman):
    # the robot lifts a ring: its image jumps 60 px. Told where it went, the track matches the
    # next detection (same id, reported that frame); untold, a new track starts, reported only
    # once it is confirmed (min_hits), and the old one coasts
    def confirmed(tracker):
        for _ in range(3):
            out = tracker.update(frame(box(100, 100)))
        return int(out.ids[0])

    told = Sort(max_age=3, min_hits=2, presence=False, kalman=kalman)
    tid = confirmed(told)
    np.testing.assert_allclose(told.track_box(tid), box(100, 100)[:4], atol=0.5)
    assert told.move_track(tid, np.array(box(100, 40, 44, 66)[:4]))
    out = told.update(frame(box(101, 41, 44, 66)))
    assert out.ids.tolist() == [tid] and not out.coasting[0]
    untold = Sort(max_age=3, min_hits=2, presence=False, kalman=kalman)
    tid = confirmed(untold)
    out = untold.update(frame(box(101, 41, 44, 66)))
    assert out.ids.tolist() == [] or tid not in out.ids[~out.coasting].tolist()
    assert not untold.move_track(99, np.array([0.0, 0.0, 1.0, 1.0])) and untold.track_box(99) is None


@pytest.mark.parametrize("kalman", ["vectorised", "filterpy"])
def test_recovery_by_last_observation_keeps_the_id_of_an_object_hidden_after_it_stopped(kalman):
    # a burn the grasper lifts: it moved right at 4 px/frame, stopped where the grasper hid it,
    # and comes back 30 frames later where it was last seen. The coasting prediction ran on
    # 120 px, so SORT's round starts a new id; recovery against the last seen box keeps id 1
    frames = ([frame(box(100 + 4 * k, 80)) for k in range(12)] + [EMPTY] * 30
              + [frame(box(146, 82)) for _ in range(5)])

    def last_ids(**kw):
        return run(Sort(max_age=40, kalman=kalman, **kw), frames)[-1].ids.tolist()

    assert last_ids() == [2]
    assert last_ids(recover_iou=0.3) == [1]
    # a leftover detection elsewhere is not taken, nor one of another class
    far = frames[:42] + [frame(box(400, 300))] * 5
    assert run(Sort(max_age=40, recover_iou=0.3, kalman=kalman), far)[-1].ids.tolist() == [2]
    other = frames[:42] + [frame(box(146, 82, cls=1))] * 5
    assert run(Sort(max_age=40, recover_iou=0.3, kalman=kalman), other)[-1].ids.tolist() == [2]
    # a detection the first round matched is not taken twice: two objects keep their ids
    two = [frame(box(100, 80), box(300, 80)) for _ in range(10)]
    assert run(Sort(recover_iou=0.3, kalman=kalman), two)[-1].ids.tolist() == [1, 2]
