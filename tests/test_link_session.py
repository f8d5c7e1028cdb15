"""The sans-IO protocol on hand-built traces: handshake, resend after reconnect, duplicate
suppression, window edges, freshness and clock skew, restarts, feedback ordering, keys."""

from __future__ import annotations

import os

import pytest

from pipeline.link import messages as m
from pipeline.link import records as r
from pipeline.link.fuzz import NOW, connected_pair, feedback_datagram
from pipeline.link.keys import LinkKey, LinkKeyError, load_key, write_key
from pipeline.link.session import (CommandAcked, CommandDelivered, Connected, FeedbackReceived, LinkConfig,
                                   OperatorSession, Rejected, RobotSession, StreamRestarted, load_config)

KEY = LinkKey(bytes(range(32)))
P = m.SurgemeParams(target=(0.1, 0.0, 0.05))


def pump(op: OperatorSession, rb: RobotSession, cid: int, now: float, rounds: int = 4):
    """Exchange bytes both ways with no delay; the events of each side."""
    op_ev, rb_ev = [], []
    for _ in range(rounds):
        rb_ev += rb.receive_stream(cid, op.data_to_send(), now)
        op_ev += op.receive_stream(rb.data_to_send(cid), now)
    return op_ev, rb_ev


def connect(op, rb, cid, now=NOW):
    rb.connection_made(cid, now)
    op.connection_made(now)
    return pump(op, rb, cid, now)


def delivered(events):
    return [e.command.seq for e in events if isinstance(e, CommandDelivered)]


def test_handshake_gives_each_connection_its_own_keys():
    hello_c1, hello_c2 = r.client_hello(b"a" * 32, 1), r.client_hello(b"b" * 32, 1)
    hello_s = r.server_hello(b"s" * 32)
    k1, k2 = r.stream_keys(KEY, hello_c1, hello_s), r.stream_keys(KEY, hello_c2, hello_s)
    assert k1 != k2 and k1[0] != k1[1]
    assert r.stream_keys(LinkKey(bytes(32)), hello_c1, hello_s) != k1


def test_tampered_hello_breaks_the_connection_instead_of_delivering():
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    rb.connection_made(1, NOW)
    op.connection_made(NOW)
    hello = bytearray(op.data_to_send())
    hello[-1] ^= 0x01                      # the stream id, bound into the keys
    rb.receive_stream(1, bytes(hello), NOW)
    op.receive_stream(rb.data_to_send(1), NOW)
    op.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW)
    ev = rb.receive_stream(1, op.data_to_send(), NOW)
    assert delivered(ev) == [] and any(isinstance(e, Rejected) and e.reason == "auth" for e in ev)
    assert 1 in rb.connections_to_close()


def test_commands_are_delivered_in_order_and_acknowledged():
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    op_ev, rb_ev = connect(op, rb, 1)
    assert any(isinstance(e, Connected) for e in op_ev) and any(isinstance(e, Connected) for e in rb_ev)
    for _ in range(3):
        op.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW)
    op.send_reset(m.ResetReason.NEW_TRIAL, NOW)
    op_ev, rb_ev = pump(op, rb, 1, NOW + 0.1)
    assert delivered(rb_ev) == [1, 2, 3, 4]
    assert isinstance([e for e in rb_ev if isinstance(e, CommandDelivered)][-1].command, m.Reset)
    assert [e.upto for e in op_ev if isinstance(e, CommandAcked)][-1] == 4 and op.pending == ()


def test_surgemes_sent_while_down_go_out_when_the_connection_returns():
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    op.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW)           # no connection yet
    op.send_surgeme(m.SurgemeLabel.ALIGN_GRASP, 0.9, P, NOW)
    _, rb_ev = connect(op, rb, 1, NOW + 5)
    assert delivered(rb_ev) == [1, 2]
    assert [c.sent_at for c in (e.command for e in rb_ev if isinstance(e, CommandDelivered))] == [NOW, NOW]


def test_resend_after_reconnect_delivers_once_when_the_ack_was_lost():
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    connect(op, rb, 1)
    for _ in range(3):
        op.send_surgeme(m.SurgemeLabel.LIFT, 0.9, P, NOW)
    rb_ev = rb.receive_stream(1, op.data_to_send(), NOW)   # the robot gets them ...
    assert delivered(rb_ev) == [1, 2, 3]
    rb.data_to_send(1)                                      # ... but its acks die with the connection
    op.connection_lost(NOW)
    rb.connection_lost(1, NOW)
    assert [c.seq for c in op.pending] == [1, 2, 3]
    op.send_surgeme(m.SurgemeLabel.APPROACH_POLE, 0.9, P, NOW)   # queued during the outage
    assert op.wants_connection(NOW + 1)
    op_ev, rb_ev = connect(op, rb, 2, NOW + 1)
    assert delivered(rb_ev) == [4]                          # 1-3 are duplicates now: not delivered again
    assert rb.stats.duplicates == 3 and op.stats.resent == 3 and op.pending == ()


def test_reconnect_waits_for_the_back_off():
    op = OperatorSession(KEY, config=LinkConfig(reconnect_min_s=0.5, reconnect_max_s=2.0))
    op.connection_failed(NOW)
    assert not op.wants_connection(NOW + 0.4) and op.wants_connection(NOW + 0.5)
    op.connection_failed(NOW + 0.5)                         # doubles
    assert not op.wants_connection(NOW + 1.4) and op.wants_connection(NOW + 1.5)


def test_operator_restart_starts_a_new_stream_at_seq_one():
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    connect(op, rb, 1)
    op.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW)
    pump(op, rb, 1, NOW)
    rb.connection_lost(1, NOW)
    op2 = OperatorSession(KEY)                              # a restarted operator: new stream id
    _, rb_ev = connect(op2, rb, 2, NOW + 1)
    op2.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW + 1)
    _, rb_ev2 = pump(op2, rb, 2, NOW + 1)
    assert any(isinstance(e, StreamRestarted) for e in rb_ev) and delivered(rb_ev2) == [1]


def test_robot_restart_takes_the_first_unacknowledged_command_as_next():
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    connect(op, rb, 1)
    for _ in range(4):
        op.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW)
    pump(op, rb, 1, NOW)                                    # 1-4 delivered and acknowledged
    for _ in range(2):
        op.send_surgeme(m.SurgemeLabel.LIFT, 0.9, P, NOW)  # 5, 6 never reach the old robot
    op.data_to_send()
    op.connection_lost(NOW)
    fresh = RobotSession(KEY)
    _, ev = connect(op, fresh, 1, NOW + 1)
    assert delivered(ev) == [5, 6]


@pytest.mark.parametrize("offset, accepted, reason", [
    (-29.0, True, None),          # 29 s in transit: within max_age 30
    (-31.0, False, "expired"),
    (0.9, True, None),            # from 0.9 s in the future: within max_skew 1
    (1.5, False, "future"),
])
def test_freshness_and_clock_skew_bounds(offset, accepted, reason):
    op, rb = OperatorSession(KEY), RobotSession(KEY)
    connect(op, rb, 1)
    t_sender = NOW + offset
    op.send_surgeme(m.SurgemeLabel.DROP, 0.9, P, t_sender)
    ev = rb.receive_stream(1, op.data_to_send(), NOW)
    assert bool(delivered(ev)) == accepted
    if reason:
        assert [e.reason for e in ev if isinstance(e, Rejected)] == [reason] and 1 in rb.connections_to_close()


def test_ack_beyond_what_was_sent_is_rejected():
    op, rb = connected_pair()
    conn = rb._conns[1]
    conn.send(m.Ack(upto=5), NOW, rb.stats)
    ev = op.receive_stream(rb.data_to_send(1), NOW)
    assert [e.reason for e in ev if isinstance(e, Rejected)] == ["invalid"] and op.must_close


def test_a_replayed_record_closes_the_connection_and_is_not_delivered_twice():
    op, rb = connected_pair()
    op.send_surgeme(m.SurgemeLabel.APPROACH_PEG, 0.9, P, NOW)
    rec = op.data_to_send()
    assert delivered(rb.receive_stream(1, rec, NOW)) == [1]
    ev = rb.receive_stream(1, rec, NOW)
    assert delivered(ev) == [] and [e.reason for e in ev if isinstance(e, Rejected)] == ["replay"]


def test_a_silent_peer_is_disconnected():
    op, rb = connected_pair()
    cfg = op.config
    op.tick(NOW + cfg.peer_timeout_s - 0.1)
    assert not op.must_close
    op.tick(NOW + cfg.peer_timeout_s + 0.1)
    assert op.must_close and rb.tick(NOW + cfg.peer_timeout_s + 0.1) == [] and rb.connections_to_close() == [1]


def test_heartbeats_give_a_round_trip_estimate():
    op, rb = connected_pair()
    t = NOW
    for _ in range(4):
        t += 0.6
        op.tick(t)
        rb.receive_stream(1, op.data_to_send(), t + 0.05)   # 50 ms each way
        rb.tick(t + 0.05)
        op.receive_stream(rb.data_to_send(1), t + 0.1)
    assert op.rtt == pytest.approx(0.1, abs=1e-6)


def test_a_crowded_feedback_leaves_out_its_least_confident_objects_and_still_fits_one_datagram():
    """80 objects (21 bytes each) do not fit a 1200-byte datagram: the least confident are left
    out, the rest keep their order, and the operator receives it (it used to raise and end the
    trial)."""
    from pipeline.link.records import MAX_RECORD

    op, rb = connected_pair()
    objects = tuple(m.FeedbackObject(k + 1, "peg", (0.01 * k, 0.0, 0.0), 0.0, ((k * 37) % 80) / 80)
                    for k in range(80))
    fb, data = rb.feedback_datagram(NOW, stamp=NOW, objects=objects, tools=(m.ToolState((0.0, 0.0, 0.125), 0.25),))
    assert len(data) <= MAX_RECORD and 40 <= len(fb.objects) < 80
    kept = [o.track_id for o in fb.objects]
    assert kept == sorted(kept)                                  # in their order
    assert min(o.confidence for o in fb.objects) >= max(o.confidence for o in objects if o.track_id not in kept)
    ev = op.receive_datagram(data, NOW + 0.1)
    assert isinstance(ev[0], FeedbackReceived) and len(ev[0].feedback.objects) == len(fb.objects)
    few, _ = rb.feedback_datagram(NOW, stamp=NOW, objects=objects[:5])
    assert few.objects == objects[:5]                            # nothing left out when it fits


def test_feedback_latest_wins_and_stale_never_overwrites():
    op, rb = connected_pair()
    d1, d2, d3 = (feedback_datagram(rb, now=NOW + i) for i in range(3))
    assert isinstance(op.receive_datagram(d1, NOW + 0.1)[0], FeedbackReceived)
    assert isinstance(op.receive_datagram(d3, NOW + 2.1)[0], FeedbackReceived)
    ev = op.receive_datagram(d2, NOW + 2.2)                 # reordered: older than the newest
    assert ev[0].reason == "stale" and op.latest_feedback.feedback.seq == 3
    assert op.receive_datagram(d3, NOW + 2.3)[0].reason == "stale"   # replay


def test_a_restarted_robot_is_heard_when_its_feedback_is_newer():
    op, rb = connected_pair()
    op.receive_datagram(feedback_datagram(rb, now=NOW), NOW)
    rb2 = RobotSession(KEY)                                 # new epoch, counter back at 0
    ev = op.receive_datagram(feedback_datagram(rb2, now=NOW + 1), NOW + 1)
    assert isinstance(ev[0], FeedbackReceived)
    ev = op.receive_datagram(feedback_datagram(rb, now=NOW + 0.5), NOW + 1.1)   # the old epoch, older
    assert ev[0].reason == "stale"


def test_feedback_under_another_key_is_rejected():
    op, _ = connected_pair()
    other = RobotSession(LinkKey(bytes(32)))
    assert op.receive_datagram(feedback_datagram(other), NOW)[0].reason == "auth"


def test_max_pending_refuses_new_commands_when_the_link_is_down_too_long():
    op = OperatorSession(KEY, config=LinkConfig(max_pending=2))
    op.send_surgeme(m.SurgemeLabel.LIFT, 0.9, P, NOW)
    op.send_surgeme(m.SurgemeLabel.LIFT, 0.9, P, NOW)
    with pytest.raises(RuntimeError, match="max_pending"):
        op.send_surgeme(m.SurgemeLabel.LIFT, 0.9, P, NOW)


def test_config_loads_from_yaml_and_rejects_typos(tmp_path):
    assert load_config() == LinkConfig()
    bad = tmp_path / "l.yaml"
    bad.write_text("heartbeat: 1\n")
    with pytest.raises(ValueError, match="heartbeat_s"):
        load_config(bad)
    with pytest.raises(ValueError, match="peer_timeout_s"):
        LinkConfig(peer_timeout_s=0.1, heartbeat_s=0.5)


def test_key_file_must_be_private_and_is_never_shown(tmp_path, monkeypatch):
    path = tmp_path / "link.key"
    key = LinkKey.generate()
    write_key(path, key)
    assert (path.stat().st_mode & 0o777) == 0o600
    assert load_key(path).secret == key.secret
    assert key.hex() not in repr(key) and key.hex() not in str(load_key(path))
    with pytest.raises(FileExistsError):
        write_key(path, key)
    os.chmod(path, 0o644)
    with pytest.raises(LinkKeyError, match="chmod 600"):
        load_key(path)
    monkeypatch.setenv("ASAP_LINK_KEY", key.hex())
    assert load_key().secret == key.secret
    monkeypatch.setenv("ASAP_LINK_KEY", "abc")
    with pytest.raises(LinkKeyError, match="64 hex digits"):
        load_key()
    monkeypatch.delenv("ASAP_LINK_KEY")
    with pytest.raises(LinkKeyError, match="asap link keygen"):
        load_key()


def test_deframer_refuses_oversized_records():
    d = r.StreamDeframer()
    with pytest.raises(r.RecordError, match="length"):
        d.feed((r.MAX_RECORD + 1).to_bytes(2, "little") + b"x")
    assert r.StreamDeframer().feed(r.frame(b"ab")[:3]) == []
