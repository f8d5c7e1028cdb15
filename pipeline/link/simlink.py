"""The in-process simulated link: both sessions, the emulated network, one virtual clock.

Deterministic for a seed and much faster than real time, for experiments: the operator and
robot sides call :meth:`SimulatedLink.send_surgeme` / :meth:`send_feedback` at the current
virtual time, :meth:`advance` moves the clock, and the events each side received come back
from :meth:`operator_events` / :meth:`robot_events`. The sessions are the same objects the live
transports drive (``aio.py``); only bytes and time come from here.

Connections follow the same rules as the live relay (``emulator.py``): a connect is answered at
once unless an outage is on (refused, retried after the session's back-off); an outage resets
every connection at its start (both ends see it close); a close by one end reaches the other
after the path delay, behind the data already in flight.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Callable

import numpy as np

from pipeline.link import messages as m
from pipeline.link.emulator import LinkModel, impairments
from pipeline.link.session import Event, OperatorSession, RobotSession


class SimulatedLink:
    """Operator and robot sessions over an emulated network on a virtual clock.

    Args:
        operator, robot: the two sessions.
        model: :class:`LinkModel`; outage times count from ``start``.
        rng: the one generator the impairments draw from.
        start: the virtual clock's start (s).
        tick_s: how often both sessions' timers run (s of virtual time).
    """

    def __init__(self, operator: OperatorSession, robot: RobotSession, model: LinkModel, rng: np.random.Generator,
                 *, start: float = 0.0, tick_s: float = 0.01) -> None:
        if not tick_s > 0:
            raise ValueError(f"tick_s must be > 0, got {tick_s}")
        self.operator, self.robot, self.model = operator, robot, model
        self._up, self._down, self._dg = impairments(model, rng)
        self.t0 = self.now = float(start)
        self.tick_s = float(tick_s)
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()
        self._conn_ids = itertools.count(1)
        self._op_cid: int | None = None
        self._robot_cids: set[int] = set()
        self._op_events: list[Event] = []
        self._robot_events: list[Event] = []
        self._next_tick = self.now
        self._outage_i = 0
        self._outage_starts = sorted(o.start_s for o in model.outages)

    # -- the two sides' calls ------------------------------------------------------------------
    def send_surgeme(self, label: m.SurgemeLabel, confidence: float, params: m.SurgemeParams) -> m.Surgeme:
        s = self.operator.send_surgeme(label, confidence, params, self.now)
        self._flush()
        return s

    def send_reset(self, reason: m.ResetReason) -> m.Reset:
        cmd = self.operator.send_reset(reason, self.now)
        self._flush()
        return cmd

    def send_feedback(self, **fields) -> m.Feedback:
        """Robot side: a feedback datagram now (fields as :meth:`RobotSession.feedback_datagram`)."""
        fb, data = self.robot.feedback_datagram(self.now, **fields)
        for t in self._dg.datagram(self.now, blocked=self.model.in_outage(self.now - self.t0)):
            self._at(t, lambda: self._op_events.extend(self.operator.receive_datagram(data, self.now)))
        return fb

    def operator_events(self) -> list[Event]:
        """Events the operator side received since the last call."""
        out, self._op_events = self._op_events, []
        return out

    def robot_events(self) -> list[Event]:
        out, self._robot_events = self._robot_events, []
        return out

    # -- time ----------------------------------------------------------------------------------
    def advance(self, until: float) -> None:
        """Run every network event and timer up to virtual time ``until`` (s), then stop there."""
        if until < self.now:
            raise ValueError(f"cannot advance back in time ({until} < {self.now})")
        while True:
            t_event = self._heap[0][0] if self._heap else np.inf
            t_outage = (self.t0 + self._outage_starts[self._outage_i]
                        if self._outage_i < len(self._outage_starts) else np.inf)
            t = min(t_event, self._next_tick, t_outage)
            if t > until:
                break
            self.now = max(self.now, t)
            if t == t_outage:
                self._outage_i += 1
                self._reset_connection()
            elif t == t_event:
                heapq.heappop(self._heap)[2]()
            else:
                self._next_tick += self.tick_s
                self._timers()
            self._flush()
        self.now = until

    def _at(self, t: float, fn: Callable[[], None]) -> None:
        heapq.heappush(self._heap, (t, next(self._order), fn))

    def _timers(self) -> None:
        self._op_events += self.operator.tick(self.now)
        self._robot_events += self.robot.tick(self.now)
        if self.operator.wants_connection(self.now):
            if self.model.in_outage(self.now - self.t0):
                self.operator.connection_failed(self.now)
            else:
                self._open_connection()

    # -- connections ---------------------------------------------------------------------------
    # Each end has its own view: the operator holds at most one connection (``_op_cid``), the
    # robot any it has not seen close (``_robot_cids``); a close reaches the other end later.
    def _open_connection(self) -> None:
        cid = next(self._conn_ids)
        self._op_cid = cid
        self._robot_cids.add(cid)
        self._up.reset_stream()
        self._down.reset_stream()
        self.robot.connection_made(cid, self.now)
        self.operator.connection_made(self.now)

    def _reset_connection(self) -> None:
        if self._op_cid is not None:
            self._op_cid = None
            self._op_events += self.operator.connection_lost(self.now)
        for cid in sorted(self._robot_cids):
            self._robot_events += self.robot.connection_lost(cid, self.now)
        self._robot_cids.clear()

    def _flush(self) -> None:
        """Move what the sessions queued onto the network; carry out the closes they asked for."""
        cid = self._op_cid
        if cid is not None:
            up = self.operator.data_to_send()
            if up:
                self._at(self._up.stream(self.now), lambda: self._deliver_up(cid, up))
            if self.operator.must_close:   # the operator closes: it knows now, the robot after the delay
                self._op_cid = None
                self._op_events += self.operator.connection_lost(self.now)
                self._at(self._up.stream(self.now), lambda: self._robot_lost(cid))
        for rcid in sorted(self._robot_cids):
            down = self.robot.data_to_send(rcid)
            if down:
                self._at(self._down.stream(self.now), lambda c=rcid, d=down: self._deliver_down(c, d))
        for rcid in self.robot.connections_to_close():
            if rcid in self._robot_cids:
                self._robot_cids.discard(rcid)
                self._robot_events += self.robot.connection_lost(rcid, self.now)
                self._at(self._down.stream(self.now), lambda c=rcid: self._operator_lost(c))

    def _operator_lost(self, cid: int) -> None:
        if self._op_cid == cid:
            self._op_cid = None
            self._op_events += self.operator.connection_lost(self.now)

    def _robot_lost(self, cid: int) -> None:
        if cid in self._robot_cids:
            self._robot_cids.discard(cid)
            self._robot_events += self.robot.connection_lost(cid, self.now)

    def _deliver_up(self, cid: int, data: bytes) -> None:
        if cid in self._robot_cids:
            self._robot_events += self.robot.receive_stream(cid, data, self.now)

    def _deliver_down(self, cid: int, data: bytes) -> None:
        if cid == self._op_cid:
            self._op_events += self.operator.receive_stream(data, self.now)
