"""The link's protocol as two sans-IO state machines: bytes and times in, bytes and events out.

:class:`OperatorSession` (the TCP client; sends commands, receives feedback) and
:class:`RobotSession` (the TCP server; delivers commands exactly once and in order, sends
feedback). Neither touches a socket or a clock: the transport (``pipeline/link/aio.py`` for
real sockets, ``pipeline/link/simlink.py`` for the simulated link on a virtual clock) feeds
them bytes with the current time, sends what ``data_to_send`` returns, closes a connection when
``must_close`` says so, and calls ``tick`` every few milliseconds. Same code, both transports.

Reliability (ROS 2 QoS terms): commands are *reliable, ordered*: the operator keeps every
command until the robot acknowledges it (cumulative :class:`Ack`), and resends all
unacknowledged ones, in order, in fresh transmissions, each time a connection is established;
the robot delivers each sequence number once (duplicates are re-acknowledged, not delivered).
Feedback is *best effort, keep-last-1*: a datagram older than the newest accepted one, or
older than the freshness bound, is dropped.

Rejections: a stream record that fails (forged, modified, replayed, out of order, stale or
from the future) is counted and closes the connection, as TLS does: the operator reconnects
and resends, so nothing is lost and nothing bad is executed. A bad datagram is counted and
dropped. Nothing a peer sends raises out of these classes.
"""

from __future__ import annotations

import os
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Union

from common.config import from_dict, load_yaml
from pipeline.link import messages as m
from pipeline.link import records as r
from pipeline.link.keys import LinkKey

DEFAULT_CONFIG_PATH = Path(__file__).with_name("link.yaml")


@dataclass(frozen=True)
class LinkConfig:
    """Timers and bounds of a session (``pipeline/link/link.yaml``). Seconds on the session's clock."""

    heartbeat_s: float = 0.5         # heartbeat period on an established connection
    peer_timeout_s: float = 15.0     # close a connection silent this long (> round trip + heartbeat)
    max_age_s: float = 30.0          # freshness bound: drop records transmitted longer ago (> max one-way delay)
    max_skew_s: float = 1.0          # drop records stamped further than this in the future
    reconnect_min_s: float = 0.1     # first reconnect delay; doubles per failure up to reconnect_max_s
    reconnect_max_s: float = 2.0
    max_pending: int = 4096          # unacknowledged commands the operator may hold

    def __post_init__(self) -> None:
        for name in ("heartbeat_s", "peer_timeout_s", "max_age_s", "max_skew_s", "reconnect_min_s", "reconnect_max_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"link config {name} must be > 0, got {getattr(self, name)!r}")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("link config reconnect_max_s must be >= reconnect_min_s")
        if self.peer_timeout_s <= self.heartbeat_s:
            raise ValueError("link config peer_timeout_s must exceed heartbeat_s")
        if self.max_pending < 1:
            raise ValueError(f"link config max_pending must be >= 1, got {self.max_pending}")


def load_config(path: str | Path | None = None, **overrides: object) -> LinkConfig:
    """The link config from ``path`` (default ``link.yaml`` beside this module), then ``overrides``."""
    base = load_yaml(LinkConfig, path or DEFAULT_CONFIG_PATH)
    values = {**{f: getattr(base, f) for f in base.__dataclass_fields__}, **overrides}
    return from_dict(LinkConfig, values)


# ---- events -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Connected:
    at: float


@dataclass(frozen=True)
class Disconnected:
    at: float
    reason: str


@dataclass(frozen=True)
class CommandDelivered:
    """A command reached the robot for the first time (robot side).

    ``tx_time`` is when this transmission left the operator (a resend is a new transmission);
    ``command.sent_at`` when the command was first sent; ``rx_time`` when it arrived.
    """

    command: m.Command
    tx_time: float
    rx_time: float


@dataclass(frozen=True)
class CommandAcked:
    """The robot acknowledged every command up to ``upto`` (operator side)."""

    upto: int
    at: float


@dataclass(frozen=True)
class FeedbackReceived:
    feedback: m.Feedback
    tx_time: float
    rx_time: float


@dataclass(frozen=True)
class Rejected:
    """An input was dropped: ``channel`` "stream" or "datagram", ``reason`` a short code."""

    channel: str
    reason: str
    detail: str
    at: float


@dataclass(frozen=True)
class StreamRestarted:
    """The robot sees a new command stream (the operator restarted): sequence numbers start over."""

    stream_id: int
    at: float


Event = Union[Connected, Disconnected, CommandDelivered, CommandAcked, FeedbackReceived, Rejected, StreamRestarted]


@dataclass
class LinkStats:
    """Counters of one end. ``rejected`` maps a reason to a count."""

    sent: Counter = field(default_factory=Counter)        # message type name -> count
    received: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)
    bytes_sent: Counter = field(default_factory=Counter)  # "stream" / "datagram" -> bytes
    bytes_received: Counter = field(default_factory=Counter)
    resent: int = 0                 # command transmissions after the first
    duplicates: int = 0             # commands received again and not delivered
    connections: int = 0            # connections established

    def as_dict(self) -> dict:
        return {"sent": dict(self.sent), "received": dict(self.received), "rejected": dict(self.rejected),
                "bytes_sent": dict(self.bytes_sent), "bytes_received": dict(self.bytes_received),
                "resent": self.resent, "duplicates": self.duplicates, "connections": self.connections}


class _Rejection(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def _check_fresh(config: LinkConfig, tx_time: float, now: float) -> None:
    age = now - tx_time
    if age > config.max_age_s:
        raise _Rejection("expired", f"transmitted {age:.3f} s ago, bound {config.max_age_s} s")
    if -age > config.max_skew_s:
        raise _Rejection("future", f"stamped {-age:.3f} s in the future, bound {config.max_skew_s} s")


def _decode(opened: r.Opened) -> m.Message:
    try:
        return m.decode(opened.kind, opened.payload)
    except m.MessageError as exc:
        raise _Rejection("invalid", str(exc)) from None


class _Heartbeats:
    """When to send the next heartbeat, and the echo fields that give the peer its round trip."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.next_at = 0.0
        self._peer: tuple[float, float] | None = None   # (peer's stamp, when we got it)
        self.rtt: float | None = None

    def received(self, hb: m.Heartbeat, now: float) -> None:
        self._peer = (hb.stamp, now)
        if hb.echo > 0:
            self.rtt = max(0.0, now - hb.echo - hb.echo_hold)

    def make(self, now: float) -> m.Heartbeat:
        self.next_at = now + self.period
        if self._peer is None:
            return m.Heartbeat(stamp=now)
        return m.Heartbeat(stamp=now, echo=self._peer[0], echo_hold=max(0.0, now - self._peer[1]))


class _Conn:
    """One stream connection's record state (either end)."""

    def __init__(self, opened_at: float) -> None:
        self.deframer = r.StreamDeframer()
        self.out = bytearray()
        self.sealer: r.StreamSealer | None = None
        self.opener: r.StreamOpener | None = None
        self.opened_at = opened_at
        self.last_rx = opened_at
        self.hello_c = b""
        self.stream_id = 0               # the operator's command stream (server side)
        self.authenticated = False
        self.close_reason: str | None = None

    def take_out(self) -> bytes:
        """The queued bytes, and an empty queue."""
        out = bytes(self.out)
        self.out.clear()
        return out

    def reject(self, exc: "r.RecordError | _Rejection", now: float, stats: LinkStats) -> Rejected:
        """A stream record failed: count it and mark the connection for closing (as TLS does)."""
        stats.rejected[exc.reason] += 1
        self.close_reason = f"rejected stream record ({exc.reason})"
        return Rejected(channel="stream", reason=exc.reason, detail=str(exc), at=now)

    def send(self, msg: m.Message, now: float, stats: LinkStats) -> None:
        assert self.sealer is not None
        rec = r.frame(self.sealer.seal(now, m.message_type(msg), m.encode(msg)))
        self.out += rec
        stats.sent[type(msg).__name__] += 1
        stats.bytes_sent["stream"] += len(rec)


# ---- the operator (client) ----------------------------------------------------------------------
class OperatorSession:
    """The operator's end: sends surgemes and resets reliably, receives feedback.

    Args:
        key: the pre-shared :class:`LinkKey`.
        config: :class:`LinkConfig`.
        random_bytes: n -> n random bytes for handshakes and the stream id (default
            ``os.urandom``; tests pass a seeded one). Randomness here is for keys, not for
            experiments: it changes ciphertext bytes, never what is delivered or when.
    """

    def __init__(self, key: LinkKey, *, config: LinkConfig | None = None,
                 random_bytes: Callable[[int], bytes] = os.urandom) -> None:
        self.config = config or LinkConfig()
        self._key = key
        self._random = random_bytes
        self.stream_id = int.from_bytes(random_bytes(8), "little")
        self._next_seq = 1
        self._unacked: OrderedDict[int, m.Command] = OrderedDict()
        self._transmitted: set[int] = set()   # unacked commands already sent at least once
        self._conn: _Conn | None = None
        self._established = False
        self._retry_at = 0.0
        self._backoff = self.config.reconnect_min_s
        self._hb = _Heartbeats(self.config.heartbeat_s)
        self._fb_opener = r.DatagramOpener(key)
        self._latest: tuple[float, bytes, int] | None = None   # (tx_time, epoch, counter) of the newest feedback
        self.latest_feedback: FeedbackReceived | None = None
        self.acked = 0
        self.stats = LinkStats()

    # -- state ----------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """A connection is established (keys agreed): commands flow now."""
        return self._established

    @property
    def pending(self) -> tuple[m.Command, ...]:
        """Commands sent but not yet acknowledged, oldest first."""
        return tuple(self._unacked.values())

    @property
    def rtt(self) -> float | None:
        """Round-trip time (s) from the last heartbeat echo, or None."""
        return self._hb.rtt

    @property
    def must_close(self) -> bool:
        """The transport must close the current connection (then call :meth:`connection_lost`)."""
        return self._conn is not None and self._conn.close_reason is not None

    def wants_connection(self, now: float) -> bool:
        """True when no connection exists and the reconnect back-off has elapsed."""
        return self._conn is None and now >= self._retry_at

    # -- transport hooks ------------------------------------------------------------------------
    def connection_made(self, now: float) -> None:
        """A TCP connection is open: queue the client hello."""
        self._conn = _Conn(now)
        self._established = False
        self._conn.hello_c = r.client_hello(self._random(r.RANDOM_BYTES), self.stream_id)
        self._conn.out += r.frame(self._conn.hello_c)
        self.stats.bytes_sent["stream"] += len(self._conn.hello_c) + 2

    def connection_failed(self, now: float) -> None:
        """A connect attempt failed: retry after the back-off."""
        self._retry_at = now + self._backoff
        self._backoff = min(2 * self._backoff, self.config.reconnect_max_s)

    def connection_lost(self, now: float) -> list[Event]:
        """The connection closed (either side, or the transport on :attr:`must_close`)."""
        if self._conn is None:
            return []
        reason = self._conn.close_reason or "connection lost"
        self._conn = None
        was = self._established
        self._established = False
        self.connection_failed(now)
        return [Disconnected(at=now, reason=reason)] if was else []

    def data_to_send(self) -> bytes:
        """Bytes queued for the current connection (and clears the queue)."""
        return self._conn.take_out() if self._conn is not None else b""

    def receive_stream(self, data: bytes, now: float) -> list[Event]:
        """Bytes from the connection. Never raises for anything the peer sends."""
        conn = self._conn
        if conn is None or conn.close_reason is not None:
            return []
        events: list[Event] = []
        self.stats.bytes_received["stream"] += len(data)
        try:
            for rec in conn.deframer.feed(data):
                events += self._record(conn, rec, now)
        except (r.RecordError, _Rejection) as exc:
            events.append(conn.reject(exc, now, self.stats))
        return events

    def _record(self, conn: _Conn, rec: bytes, now: float) -> list[Event]:
        conn.last_rx = now
        if conn.opener is None:  # handshake: the first record must be the server hello
            r.parse_server_hello(rec)
            k_c2s, k_s2c = r.stream_keys(self._key, conn.hello_c, rec)
            conn.sealer = r.StreamSealer(k_c2s, r.Direction.CLIENT_TO_SERVER)
            conn.opener = r.StreamOpener(k_s2c, r.Direction.SERVER_TO_CLIENT)
            self._established = True
            self._backoff = self.config.reconnect_min_s
            self.stats.connections += 1
            conn.send(self._hb.make(now), now, self.stats)
            for cmd in self._unacked.values():  # resend, in order, in fresh transmissions
                self._transmit(conn, cmd, now)
            return [Connected(at=now)]
        opened = conn.opener.open(rec)
        _check_fresh(self.config, opened.tx_time, now)
        msg = _decode(opened)
        conn.authenticated = True
        self.stats.received[type(msg).__name__] += 1
        if isinstance(msg, m.Heartbeat):
            self._hb.received(msg, now)
            return []
        if isinstance(msg, m.Ack):
            if msg.upto >= self._next_seq:
                raise _Rejection("invalid", f"ack of {msg.upto}, beyond the last command sent ({self._next_seq - 1})")
            events: list[Event] = []
            if msg.upto > self.acked:
                self.acked = msg.upto
                while self._unacked and next(iter(self._unacked)) <= msg.upto:
                    seq, _ = self._unacked.popitem(last=False)
                    self._transmitted.discard(seq)
                events.append(CommandAcked(upto=msg.upto, at=now))
            return events
        raise _Rejection("invalid", f"{type(msg).__name__} is not valid robot -> operator on the stream")

    def receive_datagram(self, data: bytes, now: float) -> list[Event]:
        """One feedback datagram. Never raises for anything a peer (or anyone) sends."""
        self.stats.bytes_received["datagram"] += len(data)
        try:
            opened = self._fb_opener.open(data)
            _check_fresh(self.config, opened.tx_time, now)
            msg = _decode(opened)
            if not isinstance(msg, m.Feedback):
                raise _Rejection("invalid", f"{type(msg).__name__} is not valid in a datagram")
            newest = self._latest
            if newest is not None:
                # One sender's counter orders its datagrams; across sender restarts (epochs) the
                # transmission time does. Equal is stale too: that is how a replay looks.
                if (opened.counter <= newest[2]) if opened.epoch == newest[1] else (opened.tx_time <= newest[0]):
                    raise _Rejection("stale", "not newer than the newest feedback accepted")
        except (r.RecordError, _Rejection) as exc:
            self.stats.rejected[exc.reason] += 1
            return [Rejected(channel="datagram", reason=exc.reason, detail=str(exc), at=now)]
        self._latest = (opened.tx_time, opened.epoch, opened.counter)
        self.stats.received["Feedback"] += 1
        self.latest_feedback = FeedbackReceived(feedback=msg, tx_time=opened.tx_time, rx_time=now)
        return [self.latest_feedback]

    def tick(self, now: float) -> list[Event]:
        """Timers: heartbeats, and closing a silent connection."""
        conn = self._conn
        if conn is None or conn.close_reason is not None:
            return []
        if now - conn.last_rx > self.config.peer_timeout_s:
            conn.close_reason = f"peer silent for {now - conn.last_rx:.1f} s"
        elif self._established and now >= self._hb.next_at:
            conn.send(self._hb.make(now), now, self.stats)
        return []

    # -- application ----------------------------------------------------------------------------
    def _transmit(self, conn: _Conn, cmd: m.Command, now: float) -> None:
        if cmd.seq in self._transmitted:
            self.stats.resent += 1
        self._transmitted.add(cmd.seq)
        conn.send(cmd, now, self.stats)

    def _queue(self, cmd: m.Command, now: float) -> None:
        self._unacked[cmd.seq] = cmd
        self._next_seq += 1
        if self._established and self._conn is not None and self._conn.close_reason is None:
            self._transmit(self._conn, cmd, now)

    def _check_room(self) -> None:
        if len(self._unacked) >= self.config.max_pending:
            raise RuntimeError(f"{len(self._unacked)} commands unacknowledged (max_pending): the link is down too long")

    def send_surgeme(self, label: m.SurgemeLabel, confidence: float, params: m.SurgemeParams, now: float) -> m.Surgeme:
        """Queue a surgeme (sent now if connected, else when the connection returns)."""
        self._check_room()
        s = m.Surgeme(seq=self._next_seq, label=label, confidence=confidence, params=params, sent_at=now)
        self._queue(s, now)
        return s

    def send_reset(self, reason: m.ResetReason, now: float) -> m.Reset:
        """Queue a reset of the robot's task state, ordered with the surgemes."""
        self._check_room()
        cmd = m.Reset(seq=self._next_seq, reason=reason, sent_at=now)
        self._queue(cmd, now)
        return cmd


# ---- the robot (server) -------------------------------------------------------------------------
class RobotSession:
    """The robot's end: delivers commands exactly once and in order, sends feedback datagrams.

    Connections are named by the transport (any hashable id). The newest authenticated
    connection is the active one; older ones are closed (a reconnect after an outage the robot
    had not noticed yet).

    Args:
        key, config, random_bytes: as :class:`OperatorSession`.
    """

    def __init__(self, key: LinkKey, *, config: LinkConfig | None = None,
                 random_bytes: Callable[[int], bytes] = os.urandom) -> None:
        self.config = config or LinkConfig()
        self._key = key
        self._random = random_bytes
        self._conns: dict[object, _Conn] = {}
        self._active: object | None = None
        self._hb = _Heartbeats(self.config.heartbeat_s)
        self.stream_id: int | None = None
        self.delivered = 0          # highest command seq delivered on the current stream
        self._fb_sealer = r.DatagramSealer(key, random_bytes(r.EPOCH_BYTES))
        self._fb_seq = 0
        self.stats = LinkStats()

    @property
    def connected(self) -> bool:
        return self._active is not None

    def connections_to_close(self) -> list[object]:
        """Connections the transport must close (then call :meth:`connection_lost` for each)."""
        return [cid for cid, c in self._conns.items() if c.close_reason is not None]

    def connection_made(self, conn_id: object, now: float) -> None:
        self._conns[conn_id] = _Conn(now)

    def connection_lost(self, conn_id: object, now: float) -> list[Event]:
        conn = self._conns.pop(conn_id, None)
        if conn is None or conn_id != self._active:
            return []
        self._active = None
        return [Disconnected(at=now, reason=conn.close_reason or "connection lost")]

    def data_to_send(self, conn_id: object) -> bytes:
        conn = self._conns.get(conn_id)
        return conn.take_out() if conn is not None else b""

    def receive_stream(self, conn_id: object, data: bytes, now: float) -> list[Event]:
        """Bytes from connection ``conn_id``. Never raises for anything the peer sends."""
        conn = self._conns.get(conn_id)
        if conn is None or conn.close_reason is not None:
            return []
        self.stats.bytes_received["stream"] += len(data)
        events: list[Event] = []
        ack_due = False
        try:
            for rec in conn.deframer.feed(data):
                got, ack = self._record(conn_id, conn, rec, now)
                events += got
                ack_due |= ack
        except (r.RecordError, _Rejection) as exc:
            events.append(conn.reject(exc, now, self.stats))
        if ack_due and conn.close_reason is None:
            conn.send(m.Ack(upto=self.delivered), now, self.stats)
        return events

    def _record(self, conn_id: object, conn: _Conn, rec: bytes, now: float) -> tuple[list[Event], bool]:
        conn.last_rx = now
        if conn.opener is None:  # handshake: answer the client hello, derive this connection's keys
            _, stream_id = r.parse_client_hello(rec)
            conn.hello_c = rec
            hello_s = r.server_hello(self._random(r.RANDOM_BYTES))
            k_c2s, k_s2c = r.stream_keys(self._key, rec, hello_s)
            conn.opener = r.StreamOpener(k_c2s, r.Direction.CLIENT_TO_SERVER)
            conn.sealer = r.StreamSealer(k_s2c, r.Direction.SERVER_TO_CLIENT)
            conn.out += r.frame(hello_s)
            self.stats.bytes_sent["stream"] += len(hello_s) + 2
            conn.stream_id = stream_id
            conn.send(self._hb.make(now), now, self.stats)
            return [], False
        opened = conn.opener.open(rec)
        _check_fresh(self.config, opened.tx_time, now)
        msg = _decode(opened)
        events: list[Event] = []
        if not conn.authenticated:  # the first authenticated record: this is now the connection
            conn.authenticated = True
            self.stats.connections += 1
            for cid, other in self._conns.items():
                if cid != conn_id and other.close_reason is None:
                    other.close_reason = "superseded by a newer connection"
            self._active = conn_id
            events.append(Connected(at=now))
            if conn.stream_id != self.stream_id:
                if self.stream_id is not None:
                    events.append(StreamRestarted(stream_id=conn.stream_id, at=now))
                self.stream_id = conn.stream_id
                self.delivered = -1   # unknown: the stream's first command sets it
        self.stats.received[type(msg).__name__] += 1
        if isinstance(msg, m.Heartbeat):
            self._hb.received(msg, now)
            return events, False
        if not isinstance(msg, (m.Surgeme, m.Reset)):
            raise _Rejection("invalid", f"{type(msg).__name__} is not valid operator -> robot on the stream")
        if self.delivered < 0:
            # A stream this robot has not seen (it, or the operator, restarted): earlier commands
            # were acknowledged to someone else, so the first one that arrives is the next one.
            self.delivered = msg.seq - 1
        if msg.seq <= self.delivered:
            self.stats.duplicates += 1
            return events, True
        if msg.seq != self.delivered + 1:
            raise _Rejection("gap", f"command {msg.seq} after {self.delivered}: the stream skipped commands")
        self.delivered = msg.seq
        events.append(CommandDelivered(command=msg, tx_time=opened.tx_time, rx_time=now))
        return events, True

    def tick(self, now: float) -> list[Event]:
        """Timers: heartbeats on the active connection; close silent connections."""
        for conn in self._conns.values():
            if conn.close_reason is None and now - conn.last_rx > self.config.peer_timeout_s:
                conn.close_reason = f"peer silent for {now - conn.last_rx:.1f} s"
        conn = self._conns.get(self._active) if self._active is not None else None
        if conn is not None and conn.close_reason is None and now >= self._hb.next_at:
            conn.send(self._hb.make(now), now, self.stats)
        return []

    def feedback_datagram(self, now: float, *, stamp: float, objects: tuple[m.FeedbackObject, ...] = (),
                          tools: tuple[m.ToolState, ...] = (),
                          executor: m.ExecutorStatus | None = None) -> tuple[m.Feedback, bytes]:
        """A sealed feedback datagram for the operator (the transport sends it over UDP).

        Objects past the message's ``MAX_OBJECTS`` or that would take it past one datagram
        (``DatagramSealer.MAX_PAYLOAD``; ~50 at 21 bytes each) are left out, the least confident
        first, the rest in their order: a view that crowded (ghosts) once raised here and ended
        the trial (forty-ninth session)."""
        self._fb_seq += 1
        objects = tuple(objects)
        while True:
            if len(objects) <= m.MAX_OBJECTS:
                fb = m.Feedback(seq=self._fb_seq, stamp=stamp, objects=objects, tools=tuple(tools),
                                executor=executor or m.ExecutorStatus())
                payload = m.encode(fb)
                if len(payload) <= r.DatagramSealer.MAX_PAYLOAD or not objects:
                    break
            weakest = min(range(len(objects)), key=lambda i: (objects[i].confidence, -i))
            objects = objects[:weakest] + objects[weakest + 1:]
        data = self._fb_sealer.seal(now, m.MessageType.FEEDBACK, payload)
        self.stats.sent["Feedback"] += 1
        self.stats.bytes_sent["datagram"] += len(data)
        return fb, data


def wall_clock() -> float:
    """The clock of live runs: wall time in seconds (synchronised across machines by NTP)."""
    return time.time()
