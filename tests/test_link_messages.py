"""Link messages: the vocabulary, the codec's round trip and bounds, validation of every field."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.link import messages as m
from pipeline.link.selftest import demo_feedback

P = m.SurgemeParams(target=(0.125, -0.25, 0.0625), object_class="peg", object_id=5, gripper=0.5, arm=1)


def test_vocabulary_is_the_papers_seven_surgemes_with_one_threshold_table():
    assert [l.short for l in m.SurgemeLabel] == [f"S{i}" for i in range(1, 8)]
    assert [l.name for l in m.SurgemeLabel] == ["APPROACH_PEG", "ALIGN_GRASP", "LIFT", "BRING_TOGETHER", "TRANSFER",
                                                "APPROACH_POLE", "DROP"]
    assert dict(m.SURGEME_THRESHOLDS) == {l: 0.7 for l in m.SurgemeLabel}
    with pytest.raises(TypeError):
        m.SURGEME_THRESHOLDS[m.SurgemeLabel.LIFT] = 0.1   # read-only: sender and executor share it


@pytest.mark.parametrize("msg", [
    m.Surgeme(seq=7, label=m.SurgemeLabel.DROP, confidence=0.7, params=P, sent_at=12.5),
    m.Surgeme(seq=1, label=m.SurgemeLabel.LIFT, confidence=1.0, params=m.SurgemeParams(target=(0, 0, 0)), sent_at=0.0),
    m.Reset(seq=3, reason=m.ResetReason.RESYNC, sent_at=4.0),
    m.Ack(upto=0), m.Ack(upto=2**32 - 1),
    m.Heartbeat(stamp=5.5, echo=4.25, echo_hold=0.125),
    m.Feedback(seq=9, stamp=3.5, tools=(m.ToolState((0.0, 0.125, 0.0625), 0.25), m.ToolState((0.5, -0.125, 0.0), 0.0))),
    m.Feedback(seq=9, stamp=3.5, objects=(m.FeedbackObject(2, "tool", (0.5, 0.25, 0.125), math.nan, 0.5),),
               executor=m.ExecutorStatus(m.ExecutorState.RECOVERING, 4, m.SurgemeLabel.TRANSFER, 3, m.Outcome.FAILED)),
    m.Feedback(seq=10, stamp=4.0, objects=(m.FeedbackObject(3, "peg", (0.25, 0.0, -0.03125), 1.5, 1.0, "tri"),
                                           m.FeedbackObject(4, "peg", (0.25, 0.0625, -0.03125), 0.5, 0.75, "hex"))),
], ids=lambda x: type(x).__name__)
def test_round_trip_is_exact_for_float32_values(msg):
    back = m.decode(m.message_type(msg), m.encode(msg))
    if isinstance(msg, m.Feedback) and msg.objects and math.isnan(msg.objects[0].yaw):
        assert math.isnan(back.objects[0].yaw)
        assert back.objects[0].position == msg.objects[0].position
    else:
        assert back == msg


def test_a_status_names_the_outcomes_before_the_last():
    O = m.Outcome
    e = m.ExecutorStatus(m.ExecutorState.IDLE, 0, None, 9, O.REFUSED, earlier=(O.SUCCESS, O.NONE, O.FAILED, O.NONE))
    assert e.earlier == (O.SUCCESS, O.NONE, O.FAILED)          # trailing NONEs carry nothing
    assert e.outcomes() == {9: O.REFUSED, 8: O.SUCCESS, 6: O.FAILED}
    fb = m.Feedback(seq=3, stamp=1.0, executor=e)
    assert m.decode(m.message_type(fb), m.encode(fb)) == fb
    # from the executed commands: seqs before the first are none
    finished = {1: O.SUCCESS, 2: O.REFUSED, 3: O.SUCCESS}
    assert m.ExecutorStatus(last_seq=3, last_outcome=O.SUCCESS,
                            earlier=m.ExecutorStatus.earlier_of(finished, 3)).outcomes() == finished
    full = m.ExecutorStatus(last_seq=20, last_outcome=O.SUCCESS, earlier=(O.REFUSED,) * m.EARLIER_OUTCOMES)
    assert sorted(full.outcomes()) == list(range(20 - m.EARLIER_OUTCOMES, 21))
    assert m.decode(5, m.encode(m.Feedback(seq=1, stamp=0.0, executor=full))).executor == full
    with pytest.raises(m.MessageError, match="at most 8"):
        m.ExecutorStatus(earlier=(O.SUCCESS,) * 9)
    for bad in ((7,), (True,), (1.0,), [[1]], 3):
        with pytest.raises(m.MessageError, match="earlier"):
            m.ExecutorStatus(earlier=bad)
    assert m.ExecutorStatus(earlier=[]) == m.ExecutorStatus() == m.ExecutorStatus(earlier=[O.NONE, O.NONE])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(bits=st.integers(0, 2**16 - 1), last=st.integers(0, 20))
def test_any_earlier_outcomes_field_decodes_to_what_the_checked_constructor_builds(bits, last):
    payload = struct.pack("<IdBIBIBHBB", 1, 0.0, 0, 0, 0, last, 1, bits, 0, 0)
    e = m.decode(5, payload).executor
    expected = m.ExecutorStatus(last_seq=last, last_outcome=m.Outcome.SUCCESS,
                                earlier=[m.Outcome((bits >> (2 * k)) & 3) for k in range(m.EARLIER_OUTCOMES)])
    assert e == expected and m.encode(m.Feedback(seq=1, stamp=0.0, executor=e)) == payload
    assert all(1 <= seq < last for seq in e.outcomes() if seq != last)


def test_confidence_of_exactly_tau_arrives_at_tau():
    s = m.Surgeme(seq=1, label=m.SurgemeLabel.APPROACH_PEG, confidence=0.7, params=P, sent_at=0.0)
    assert m.decode(1, m.encode(s)).confidence >= m.SURGEME_THRESHOLDS[s.label]


def test_compact_sizes_meet_the_goals():
    s = m.Surgeme(seq=1, label=m.SurgemeLabel.APPROACH_PEG, confidence=0.9, params=P, sent_at=1.7e9)
    assert len(m.encode(s)) <= 64
    fb = m.Feedback(seq=1, stamp=1.7e9, **demo_feedback(12))
    assert len(m.encode(fb)) <= 400


@pytest.mark.parametrize("build, fragment", [
    (lambda: m.SurgemeParams(target=(0, 0, 11.0)), "within 10.0 m"),
    (lambda: m.SurgemeParams(target=(0, math.nan, 0)), "finite"),
    (lambda: m.SurgemeParams(target=(0, 0)), "3 coordinates"),
    (lambda: m.SurgemeParams(target=(0, 0, 0), object_class="cup"), "object_class"),
    (lambda: m.SurgemeParams(target=(0, 0, 0), object_id=-2), "object_id"),
    (lambda: m.SurgemeParams(target=(0, 0, 0), gripper=4.0), "gripper"),
    (lambda: m.SurgemeParams(target=(0, 0, 0), arm=2), "arm"),
    (lambda: m.Surgeme(seq=0, label=1, confidence=0.9, params=P, sent_at=0.0), "seq"),
    (lambda: m.Surgeme(seq=1, label=9, confidence=0.9, params=P, sent_at=0.0), "surgeme label"),
    (lambda: m.Surgeme(seq=1, label=1, confidence=1.5, params=P, sent_at=0.0), "confidence"),
    (lambda: m.Surgeme(seq=1, label=1, confidence=math.nan, params=P, sent_at=0.0), "confidence"),
    (lambda: m.Surgeme(seq=1, label=1, confidence=0.9, params=P, sent_at=math.inf), "sent_at"),
    (lambda: m.Surgeme(seq=True, label=1, confidence=0.9, params=P, sent_at=0.0), "seq"),
    (lambda: m.Reset(seq=1, reason=7, sent_at=0.0), "reset reason"),
    (lambda: m.Heartbeat(stamp=1.0, echo_hold=-1.0), "echo_hold"),
    (lambda: m.FeedbackObject(1, "peg", (0, 0, 0), yaw=100.0), "yaw"),
    (lambda: m.FeedbackObject(1, "peg", (0, 0, 0), confidence=-0.1), "confidence"),
    (lambda: m.FeedbackObject(1, "peg", (0, 0, 0), shape="square"), "shape"),
    (lambda: m.ToolState(tip=(0, 0, 0), jaw=-0.5), "jaw"),
    (lambda: m.Feedback(seq=1, stamp=0.0, objects=(m.FeedbackObject(1, "peg", (0, 0, 0)),) * 65), "at most 64"),
    (lambda: m.ExecutorStatus(last_outcome=9), "outcome"),
])
def test_invalid_fields_are_refused_with_the_field_named(build, fragment):
    with pytest.raises(m.MessageError, match=fragment):
        build()


@pytest.mark.parametrize("kind, payload, fragment", [
    (0, b"", "unknown message type"),
    (1, b"\x00" * 10, "expected 43"),
    (3, b"\x00" * 5, "expected 4"),
    (5, b"\x00" * 3, "shorter than its header"),
    (5, struct.pack("<IdBIBIBHBB", 1, 0.0, 0, 0, 0, 0, 0, 0, 0, 200), "at most"),
    (5, struct.pack("<IdBIBIBHBB", 1, 0.0, 0, 0, 0, 0, 0, 0, 0, 1), "expected"),
])
def test_decoder_refuses_malformed_payloads(kind, payload, fragment):
    with pytest.raises(m.MessageError, match=fragment):
        m.decode(kind, payload)


_f32 = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf, 10.0, -10.0, 10.000001]))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(tid=st.integers(0, 2**32 - 1), cls=st.integers(0, 255), x=_f32, y=_f32, z=_f32, yaw=_f32, conf=_f32)
def test_feedback_fast_decode_accepts_exactly_what_the_checked_constructor_accepts(tid, cls, x, y, z, yaw, conf):
    head = struct.pack("<IdBIBIBHBB", 1, 0.0, 0, 0, 0, 0, 0, 0, 0, 1)
    payload = head + struct.pack("<IB3fff", tid, cls, x, y, z, yaw, conf)
    try:
        expected = m.FeedbackObject(tid, m.CATEGORIES[cls & 15] if cls & 15 < 3 else "?", (x, y, z), yaw, conf,
                                    m.SHAPES[cls >> 4] if cls >> 4 < 3 else "?")
    except m.MessageError:
        expected = None
    try:
        got = m.decode(5, payload).objects[0]
    except m.MessageError:
        got = None
    assert (got is None) == (expected is None)
    if got is not None:
        assert got.track_id == expected.track_id and got.category == expected.category
        assert got.position == expected.position
