"""``asap link selftest``: the robot end in a second process, the relay and the operator end in
this one, real loopback sockets, delay/jitter/loss and an outage injected; passes when every
surgeme arrived exactly once and in order.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.link import messages as m
from pipeline.link.aio import LiveOperator, LiveRobot
from pipeline.link.emulator import LinkModel, Relay
from pipeline.link.keys import KEY_ENV, LinkKey, load_key
from pipeline.link.session import CommandDelivered, FeedbackReceived, OperatorSession, RobotSession

LOCALHOST = "127.0.0.1"


def demo_feedback(n_objects: int) -> dict:
    """Feedback fields of a plausible board view: ``n_objects`` pegs/poles and two tools."""
    objs = tuple(m.FeedbackObject(track_id=i + 1, category="peg" if i < 6 else "pole",
                                  position=(0.01 * i, -0.02 * i, 0.01), yaw=0.1 * i, confidence=0.9)
                 for i in range(n_objects))
    tools = (m.ToolState(tip=(0.0, 0.1, 0.05), jaw=0.3), m.ToolState(tip=(0.0, -0.1, 0.05), jaw=0.0))
    return {"objects": objs, "tools": tools}


def _robot_child(feedback_port: int, feedback_hz: float, n_objects: int) -> None:
    """The child process (``python -m pipeline.link.selftest PORT HZ OBJECTS``, key in
    $ASAP_LINK_KEY): a live robot end that prints its port, sends feedback at HZ (0: none) until a
    line arrives on stdin, then prints its deliveries as JSON."""
    async def run() -> None:
        delivered: list[tuple[int, int, float, float, float]] = []   # seq, label, sent_at, tx, rx

        def on_event(e) -> None:
            if isinstance(e, CommandDelivered):
                label = int(e.command.label) if isinstance(e.command, m.Surgeme) else 0
                delivered.append((e.command.seq, label, e.command.sent_at, e.tx_time, e.rx_time))

        fields = demo_feedback(n_objects)

        def feedback() -> dict:
            return {**fields, "stamp": robot.clock(),
                    "executor": m.ExecutorStatus(last_seq=max(robot.session.delivered, 0))}

        robot = LiveRobot(RobotSession(load_key()), listen=(LOCALHOST, 0), feedback_to=(LOCALHOST, feedback_port),
                          feedback=feedback if feedback_hz > 0 else None, feedback_hz=feedback_hz or 1.0,
                          on_event=on_event)
        await robot.start()
        print(robot.port, flush=True)
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)
        print(json.dumps({"delivered": delivered, "stats": robot.session.stats.as_dict()}), flush=True)
        await robot.close()

    asyncio.run(run())


def spawn_robot(key: LinkKey, feedback_port: int, *, feedback_hz: float, n_objects: int = 0) -> tuple[subprocess.Popen, int]:
    """Start the robot end in its own interpreter; returns (process, its command port).
    The key travels in the child's environment, not on its command line."""
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.link.selftest", str(feedback_port), str(feedback_hz),
                             str(n_objects)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, KEY_ENV: key.hex()})
    line = proc.stdout.readline()
    if not line.strip().isdigit():
        proc.kill()
        raise RuntimeError(f"the robot process did not start (it printed {line!r})")
    return proc, int(line)


def stop_robot(proc: subprocess.Popen) -> dict:
    """Ask the child to stop; its report (deliveries and stats)."""
    try:
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())
    finally:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()


@dataclass
class SelftestResult:
    passed: bool
    sent: int
    delivered: int
    lost: int
    duplicated: int
    out_of_order: int
    latency_s: dict = field(default_factory=dict)          # first send -> delivery, percentiles
    transmission_s: dict = field(default_factory=dict)     # this transmission -> delivery
    feedback_received: int = 0
    feedback_age_s: dict = field(default_factory=dict)
    relay: dict = field(default_factory=dict)
    operator_stats: dict = field(default_factory=dict)
    robot_stats: dict = field(default_factory=dict)
    wall_s: float = 0.0


def _pct(values: list[float]) -> dict:
    if not values:
        return {}
    a = np.asarray(values)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


async def _operator_side(model: LinkModel, seed: int, n: int, rate_hz: float, feedback_hz: float,
                         settle_s: float) -> SelftestResult:
    key = LinkKey.generate()
    t_wall = time.perf_counter()
    received: list[FeedbackReceived] = []
    op = LiveOperator(OperatorSession(key), connect=(LOCALHOST, 0), feedback_bind=(LOCALHOST, 0),
                      on_event=lambda e: received.append(e) if isinstance(e, FeedbackReceived) else None)
    await op.start()
    # The relay's UDP port must exist before the robot starts sending to it: bind it first.
    relay = Relay(model, np.random.default_rng(seed), listen=(LOCALHOST, 0), target=(LOCALHOST, 0),
                  udp_listen=(LOCALHOST, 0), udp_target=(LOCALHOST, op.feedback_port))
    await relay.start()
    loop = asyncio.get_running_loop()
    proc, robot_port = await loop.run_in_executor(
        None, lambda: spawn_robot(key, relay.udp_port, feedback_hz=feedback_hz, n_objects=12))
    relay.set_target((LOCALHOST, robot_port))
    op.set_connect((LOCALHOST, relay.tcp_port))
    relay.restart_clock()   # outage times count from the first surgeme
    try:
        for i in range(n):
            op.send_surgeme(m.SurgemeLabel(1 + i % len(m.SurgemeLabel)), 0.9,
                            m.SurgemeParams(target=(0.01 * (i % 10), 0.0, 0.05), arm=i % 2))
            await asyncio.sleep(1.0 / rate_hz)
        deadline = time.monotonic() + settle_s
        while op.session.pending and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)
        report = await loop.run_in_executor(None, stop_robot, proc)
    finally:
        if proc.poll() is None:
            proc.kill()
        await op.close()
        await relay.close()
    seqs = [d[0] for d in report["delivered"]]
    unique = set(seqs)
    out_of_order = sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
    lost = n - len(unique & set(range(1, n + 1)))
    dup = len(seqs) - len(unique)
    ages = [e.rx_time - e.feedback.stamp for e in received]
    res = SelftestResult(
        passed=(lost == 0 and dup == 0 and out_of_order == 0 and seqs == list(range(1, n + 1))),
        sent=n, delivered=len(seqs), lost=lost, duplicated=dup, out_of_order=out_of_order,
        latency_s=_pct([rx - sent for _, _, sent, _, rx in report["delivered"]]),
        transmission_s=_pct([rx - tx for _, _, _, tx, rx in report["delivered"]]),
        feedback_received=len(received), feedback_age_s=_pct(ages),
        relay={"connections": relay.stats.connections, "refused": relay.stats.refused, "resets": relay.stats.resets,
               "datagrams_in": relay.stats.datagrams_in, "datagrams_lost": relay.stats.datagrams_lost},
        operator_stats=op.session.stats.as_dict(), robot_stats=report["stats"],
        wall_s=time.perf_counter() - t_wall)
    return res


def run_selftest(model: LinkModel, *, seed: int = 0, surgemes: int = 200, rate_hz: float = 50.0,
                 feedback_hz: float = 20.0, settle_s: float = 30.0) -> SelftestResult:
    """Run the two-process loopback test; see the module docstring."""
    if surgemes < 1 or rate_hz <= 0 or feedback_hz <= 0:
        raise ValueError("surgemes, rate and feedback rate must be positive")
    return asyncio.run(_operator_side(model, seed, surgemes, rate_hz, feedback_hz, settle_s))


if __name__ == "__main__":
    _robot_child(int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]))
