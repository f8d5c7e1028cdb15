"""The robot's end of the loop: commands from the link into the executor, feedback back out.

Commands arrive in order (the link guarantees it) into a queue; the executor runs one surgeme
at a time (its primitives advance the world, and with it the link and the operator, through
the runtime's hooks). A surgeme that ends FAILED **halts** the robot (state STOPPED): the
surgemes behind it were planned by an operator who did not yet know (under a 5 s delay, the
rest of the transfer), so they are dropped unexecuted, and the failure stays the reported last
outcome until the operator's reset arrives; otherwise the refusals of the surgemes that
followed would overwrite it before the operator saw it. A REFUSED surgeme does not halt: the
robot did not move, and each later surgeme is checked against the real state on its own (a
mislabelled surgeme followed by its correction costs nothing). A RESYNC reset jumps the
queue: the surgemes queued before it are dropped (the operator re-plans them), the tools let
go of what they hold and rise, the executor forgets its plan, and once a fresh view has been
processed the reset is reported as done (``last_seq`` = the reset's seq). Feedback goes out
at ``feedback_hz`` from the vision service's fresh poses, the tools' own readings and the
executor's status, which names the outcomes of the 8 commands before the last too (a refusal
that a later one followed within one feedback period is not lost).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from pipeline.link import messages as m
from pipeline.link.session import CommandDelivered


@dataclass
class Executed:
    """What the robot did with one command (robot clock = world time)."""

    seq: int
    kind: str                 # "surgeme" / "reset"
    label: str
    delivered_at: float
    start: float | None = None
    end: float | None = None
    status: str = "queued"    # queued / SUCCESS / FAILED / REFUSED / dropped
    reason: str = ""
    failure: str = ""


class RobotSide:
    """Args:
        world: the :class:`~synthetic.peg_world.PegWorld` (its tools; never its truth).
        runtime: the :class:`~pipeline.robot.runtime.RobotRuntime`.
        vision: the ``VisionService``.
        executor: the :class:`~pipeline.robot.executor.Executor`.
        clock: what the command log's start and end times read (default: the world's clock;
            a live run passes the shared wall-paced clock, on which the world may fall behind).
    """

    def __init__(self, world, runtime, vision, executor, clock=None) -> None:
        self.world, self.rt, self.vision, self.ex = world, runtime, vision, executor
        self.clock = clock if clock is not None else (lambda: self.rt.now)
        self.queue: deque = deque()
        self.log: dict[int, Executed] = {}
        self._last_seq, self._last_outcome = 0, m.Outcome.NONE
        self._finished: dict[int, m.Outcome] = {}    # seq -> outcome of every command executed
        self._busy: m.Command | None = None
        self.halted_after: int | None = None    # seq of the FAILED surgeme the robot stopped at

    def on_events(self, events) -> None:
        for ev in events:
            if not isinstance(ev, CommandDelivered):
                continue
            cmd = ev.command
            kind = "reset" if isinstance(cmd, m.Reset) else "surgeme"
            label = cmd.reason.name if kind == "reset" else cmd.label.short
            self.log[cmd.seq] = Executed(seq=cmd.seq, kind=kind, label=label, delivered_at=ev.rx_time)
            if kind == "reset":
                for old in self.queue:
                    self.log[old.seq].status = "dropped"
                self.queue.clear()
            self.queue.append(cmd)

    def status(self) -> m.ExecutorStatus:
        cur = self._busy
        executing = cur is not None
        idle = m.ExecutorState.IDLE if self.halted_after is None else m.ExecutorState.STOPPED
        return m.ExecutorStatus(state=m.ExecutorState.EXECUTING if executing else idle,
                                current_seq=cur.seq if executing else 0,
                                current_label=cur.label if executing and isinstance(cur, m.Surgeme) else None,
                                last_seq=self._last_seq, last_outcome=self._last_outcome,
                                earlier=m.ExecutorStatus.earlier_of(self._finished, self._last_seq))

    def feedback_fields(self, now: float) -> dict:
        tools = []
        for k in (0, 1):
            tip, _, jaw, _ = self.world.tool_reading(k)
            tools.append(m.ToolState(tip=tuple(float(v) for v in tip), jaw=float(jaw)))
        return {**self.vision.feedback_fields(now, tools=tuple(tools), holding=self.ex.holding()),
                "executor": self.status()}

    def step(self) -> None:
        """Execute the next queued command, or advance one tick when there is none."""
        if not self.queue:
            self.rt.advance(self.rt.tick_s)
            return
        cmd = self.queue.popleft()
        rec = self.log[cmd.seq]
        if self.halted_after is not None and not isinstance(cmd, m.Reset):
            rec.status, rec.reason = "dropped", f"halted after surgeme {self.halted_after} (waiting for a reset)"
            return
        rec.start = self.clock()
        self._busy = cmd
        if isinstance(cmd, m.Reset):
            self._reset()
            rec.status, outcome = "SUCCESS", m.Outcome.SUCCESS
            self.halted_after = None
        else:
            out = self.ex.execute(cmd)
            rec.status, rec.reason, rec.failure, outcome = out.status.name, out.reason, out.failure, out.status
            if outcome is m.Outcome.FAILED:
                self.halted_after = cmd.seq
        rec.end = self.clock()
        self._busy = None
        self._last_seq, self._last_outcome = cmd.seq, outcome
        self._finished[cmd.seq] = outcome

    def _reset(self) -> None:
        """Let go, rise 2 cm, forget the plan, look again."""
        for k in (0, 1):
            self.world.command(k, jaw=math.radians(25.0))
        self.rt.advance(0.3)
        for k in (0, 1):
            tip = self.world.tool_reading(k)[0]
            self.world.command(k, tip=tip + self.ex.up * 0.02)
        self.ex.forget()
        self.rt.settle(1.0)
        self.rt.wait_for_view(newer_than=self.rt.now)

    @property
    def last_end(self) -> float | None:
        ends = [r.end for r in self.log.values() if r.kind == "surgeme" and r.end is not None and r.status != "REFUSED"]
        return max(ends) if ends else None

    def last_end_at(self, now: float) -> float | None:
        """:attr:`last_end`, or ``now`` (world s) when a surgeme is still running: a trial stopped
        in the middle of one (``--live``, at the cap) may already have its last ring seated by it,
        and the previous surgeme's end would put the completion too early."""
        if self._busy is not None and not isinstance(self._busy, m.Reset):
            return float(now)
        return self.last_end

    def surgeme_durations(self) -> np.ndarray:
        return np.array([r.end - r.start for r in self.log.values()
                         if r.kind == "surgeme" and r.end is not None and r.status == "SUCCESS"])
