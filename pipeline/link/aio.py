"""Live transports: the same sessions over real asyncio TCP and UDP sockets, on the wall clock.

:class:`LiveRobot` listens for the operator's command connection and sends feedback datagrams
to the operator's UDP address; :class:`LiveOperator` connects (and reconnects) to the robot and
receives feedback. Both run their session's timers every ``tick_s`` and hand every event to the
``on_event`` callback (default: a list you can drain with ``events()``). Run them in two
processes or machines, optionally with ``asap link relay`` between them.
"""

from __future__ import annotations

import asyncio
import itertools
import socket
from typing import Callable

from pipeline.link import messages as m
from pipeline.link import records as r
from pipeline.link.session import Event, OperatorSession, RobotSession, wall_clock


async def _ticks(period: float, clock: Callable[[], float]):
    """Yield ``clock()`` every ``period`` seconds on an absolute schedule (no drift from the work
    done in between; after a stall, the schedule restarts from now instead of bunching up)."""
    loop = asyncio.get_running_loop()
    next_t = loop.time()
    while True:
        yield clock()
        next_t += period
        wait = next_t - loop.time()
        if wait < 0:
            next_t, wait = loop.time(), 0.0
        await asyncio.sleep(wait)


class _EventSink:
    def __init__(self, on_event: Callable[[Event], None] | None) -> None:
        self._on_event = on_event
        self._events: list[Event] = []

    def emit(self, events: list[Event]) -> None:
        for e in events:
            if self._on_event is not None:
                self._on_event(e)
            else:
                self._events.append(e)

    def events(self) -> list[Event]:
        out, self._events = self._events, []
        return out


class LiveOperator(_EventSink):
    MAX_DATAGRAMS_PER_TICK = 256   # a flood cannot starve the loop
    """The operator's end over sockets.

    Args:
        session: an :class:`OperatorSession`.
        connect: (host, port) of the robot's command port (or a relay's).
        feedback_bind: (host, port) to receive feedback datagrams on (port 0: any free port,
            see :attr:`feedback_port`).
        clock: seconds; the wall clock (the stamps cross machines).
        tick_s: timer period.
        on_event: called with every event; None keeps them for :meth:`events`.
    """

    def __init__(self, session: OperatorSession, *, connect: tuple[str, int], feedback_bind: tuple[str, int],
                 clock: Callable[[], float] = wall_clock, tick_s: float = 0.01,
                 on_event: Callable[[Event], None] | None = None) -> None:
        super().__init__(on_event)
        self.session, self._connect, self._bind = session, connect, feedback_bind
        self.clock, self.tick_s = clock, tick_s
        self._transport: asyncio.Transport | None = None
        self._sock: socket.socket | None = None
        self._tasks: list[asyncio.Task] = []
        self._connecting = False
        self.feedback_port: int | None = None

    def set_connect(self, connect: tuple[str, int]) -> None:
        """Where the next connection attempt goes."""
        self._connect = connect

    async def start(self) -> None:
        # Feedback is read on the timer, not on arrival: keep-last-1 data gains nothing from
        # waking the loop per datagram (at 100 Hz that alone costs ~1 % of a core), and a datagram
        # waits at most one tick.
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._sock.bind(self._bind)
        self.feedback_port = self._sock.getsockname()[1]
        self._tasks.append(asyncio.create_task(self._timers()))

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        if self._transport is not None:
            self._transport.abort()
        if self._sock is not None:
            self._sock.close()

    def send_surgeme(self, label: m.SurgemeLabel, confidence: float, params: m.SurgemeParams) -> m.Surgeme:
        s = self.session.send_surgeme(label, confidence, params, self.clock())
        self.flush()
        return s

    def send_reset(self, reason: m.ResetReason) -> m.Reset:
        cmd = self.session.send_reset(reason, self.clock())
        self.flush()
        return cmd

    def flush(self) -> None:
        if self._transport is None:
            return
        data = self.session.data_to_send()
        if data:
            self._transport.write(data)
        if self.session.must_close:
            self._transport.abort()   # connection_lost follows from the protocol

    async def _timers(self) -> None:
        async for now in _ticks(self.tick_s, self.clock):
            self._read_feedback()
            self.emit(self.session.tick(now))
            if self.session.wants_connection(now) and not self._connecting:
                self._connecting = True
                asyncio.create_task(self._open())
            self.flush()

    def _read_feedback(self) -> None:
        for _ in range(self.MAX_DATAGRAMS_PER_TICK):
            try:
                data = self._sock.recv(r.MAX_RECORD + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:      # e.g. ICMP errors surfacing on the socket: best effort
                return
            self.emit(self.session.receive_datagram(data, self.clock()))

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            await loop.create_connection(lambda: _OperatorTcp(self), *self._connect)
        except OSError:
            self.session.connection_failed(self.clock())
        finally:
            self._connecting = False


class _OperatorTcp(asyncio.Protocol):
    def __init__(self, end: LiveOperator) -> None:
        self.end = end

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.end._transport = transport  # type: ignore[assignment]
        self.end.session.connection_made(self.end.clock())
        self.end.flush()

    def data_received(self, data: bytes) -> None:
        self.end.emit(self.end.session.receive_stream(data, self.end.clock()))
        self.end.flush()

    def connection_lost(self, exc: Exception | None) -> None:
        self.end._transport = None
        self.end.emit(self.end.session.connection_lost(self.end.clock()))


class LiveRobot(_EventSink):
    """The robot's end over sockets.

    Args:
        session: a :class:`RobotSession`.
        listen: (host, port) for the command connection (port 0: any, see :attr:`port`).
        feedback_to: (host, port) the feedback datagrams go to (the operator's, or a relay's).
        feedback: () -> dict of :meth:`RobotSession.feedback_datagram` fields (``stamp``,
            ``objects``, ...), called on the timer at ``feedback_hz``; None: send only by
            :meth:`send_feedback`. Sending from the timer costs no wake-ups of its own.
        feedback_hz: the rate of ``feedback`` (at most 1 / ``tick_s``).
        clock, tick_s, on_event: as :class:`LiveOperator`.
    """

    def __init__(self, session: RobotSession, *, listen: tuple[str, int], feedback_to: tuple[str, int],
                 feedback: Callable[[], dict] | None = None, feedback_hz: float = 20.0,
                 clock: Callable[[], float] = wall_clock, tick_s: float = 0.01,
                 on_event: Callable[[Event], None] | None = None) -> None:
        super().__init__(on_event)
        if feedback is not None and not 0 < feedback_hz <= 1.0 / tick_s + 1e-9:
            raise ValueError(f"feedback_hz must be in (0, {1.0 / tick_s:g}] (the timer rate), got {feedback_hz}")
        self._feedback, self._feedback_period = feedback, 1.0 / feedback_hz
        self._next_feedback = 0.0
        self.session, self._listen, self.feedback_to = session, listen, feedback_to
        self.clock, self.tick_s = clock, tick_s
        self._ids = itertools.count(1)
        self._transports: dict[int, asyncio.Transport] = {}
        self._server: asyncio.base_events.Server | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._tasks: list[asyncio.Task] = []
        self.port: int | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _RobotTcp(self), *self._listen)
        self.port = self._server.sockets[0].getsockname()[1]
        self._udp, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=self.feedback_to)
        self._tasks.append(asyncio.create_task(self._timers()))

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for tr in list(self._transports.values()):
            tr.abort()
        if self._server is not None:
            self._server.close()
        if self._udp is not None:
            self._udp.close()

    def send_feedback(self, **fields) -> m.Feedback:
        """A feedback datagram now (fields as :meth:`RobotSession.feedback_datagram`)."""
        fb, data = self.session.feedback_datagram(self.clock(), **fields)
        if self._udp is not None:
            try:
                self._udp.sendto(data)
            except OSError:   # nobody listening yet (ICMP port unreachable): best effort
                pass
        return fb

    def flush(self) -> None:
        for cid, tr in list(self._transports.items()):
            data = self.session.data_to_send(cid)
            if data:
                tr.write(data)
        for cid in self.session.connections_to_close():
            tr = self._transports.get(cid)
            if tr is not None:
                tr.abort()

    async def _timers(self) -> None:
        async for now in _ticks(self.tick_s, self.clock):
            self.emit(self.session.tick(now))
            if self._feedback is not None and now >= self._next_feedback:
                # keep the rate: advance by whole periods, never bunch up after a stall
                self._next_feedback = max(self._next_feedback + self._feedback_period, now)
                self.send_feedback(**self._feedback())
            self.flush()


class _RobotTcp(asyncio.Protocol):
    def __init__(self, end: LiveRobot) -> None:
        self.end = end
        self.cid = next(end._ids)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.end._transports[self.cid] = transport  # type: ignore[assignment]
        self.end.session.connection_made(self.cid, self.end.clock())

    def data_received(self, data: bytes) -> None:
        self.end.emit(self.end.session.receive_stream(self.cid, data, self.end.clock()))
        self.end.flush()

    def connection_lost(self, exc: Exception | None) -> None:
        self.end._transports.pop(self.cid, None)
        self.end.emit(self.end.session.connection_lost(self.cid, self.end.clock()))
