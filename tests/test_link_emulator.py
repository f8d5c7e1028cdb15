"""The impairment model, the simulated link on a virtual clock, and the live link over real
sockets (two processes through the relay), with the same deliveries in both."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np
import pytest

from pipeline.link import messages as m
from pipeline.link.aio import LiveOperator, LiveRobot
from pipeline.link.emulator import (Impairment, LinkModel, Outage, PathModel, Relay, parse_outage,
                                    read_delay_trace)
from pipeline.link.keys import LinkKey
from pipeline.link.session import CommandDelivered, FeedbackReceived, OperatorSession, RobotSession
from pipeline.link.simlink import SimulatedLink

P = m.SurgemeParams(target=(0.1, 0.0, 0.05))


def test_delay_distributions():
    rng = np.random.default_rng(0)
    normal = Impairment(PathModel(delay_s=0.5, jitter_s=0.05), rng)
    d = np.array([normal.datagram(0.0)[0] for _ in range(20_000)])
    assert d.mean() == pytest.approx(0.5, abs=0.002) and d.std() == pytest.approx(0.05, rel=0.03)
    const = Impairment(PathModel(delay_s=0.25), rng)
    assert {const.datagram(1.0)[0] for _ in range(50)} == {1.25}
    trace = Impairment(PathModel(trace_s=(0.1, 0.3, 0.2)), rng)
    assert [round(trace.datagram(0.0)[0], 9) for _ in range(4)] == [0.1, 0.3, 0.2, 0.1]


def test_loss_duplication_and_in_order_streams():
    rng = np.random.default_rng(1)
    lossy = Impairment(PathModel(delay_s=0.1, loss=0.3, duplicate=0.1), rng)
    fates = [len(lossy.datagram(0.0)) for _ in range(20_000)]
    assert fates.count(0) / len(fates) == pytest.approx(0.3, abs=0.01)
    assert fates.count(2) / len(fates) == pytest.approx(0.7 * 0.1, abs=0.01)
    stream = Impairment(PathModel(delay_s=0.1, jitter_s=0.05, stream_loss=0.2), rng)
    times = [stream.stream(i * 0.001) for i in range(2000)]
    assert all(b >= a for a, b in zip(times, times[1:]))          # never reordered
    assert max(times) > 2000 * 0.001 + 0.3                          # a retransmission shows


def test_same_parameters_other_loss_same_delays():
    a = Impairment(PathModel(delay_s=0.2, jitter_s=0.05), np.random.default_rng(3))
    b = Impairment(PathModel(delay_s=0.2, jitter_s=0.05, loss=0.5), np.random.default_rng(3))
    da = [a.datagram(0.0) for _ in range(200)]
    db = [b.datagram(0.0) for _ in range(200)]
    assert all(not y or x == y for x, y in zip(da, db))


@pytest.mark.parametrize("build, fragment", [
    (lambda: PathModel(delay_s=-1), "delay_s"),
    (lambda: PathModel(loss=1.0), "loss"),
    (lambda: PathModel(jitter_s=float("nan")), "jitter_s"),
    (lambda: parse_outage("10"), "START:DURATION"),
    (lambda: parse_outage("10:0"), "duration > 0"),
])
def test_bad_impairments_are_refused(build, fragment):
    with pytest.raises(ValueError, match=fragment):
        build()


def test_delay_trace_file(tmp_path):
    f = tmp_path / "trace.txt"
    f.write_text("# one-way delays\n0.05\n0.07  # spike\n\n0.06\n")
    assert read_delay_trace(f) == (0.05, 0.07, 0.06)
    f.write_text("fast\n")
    with pytest.raises(ValueError, match="trace.txt:1"):
        read_delay_trace(f)


def _run_sim(n: int, model: LinkModel, *, seed: int, rate_hz: float = 20.0, key=None):
    key = key or LinkKey.generate()
    op, rb = OperatorSession(key), RobotSession(key)
    link = SimulatedLink(op, rb, model, np.random.default_rng(seed))
    got, t = [], 0.0
    for i in range(n):
        link.send_surgeme(m.SurgemeLabel(1 + i % 7), 0.9, P)
        link.send_feedback(stamp=link.now)
        t += 1.0 / rate_hz
        link.advance(t)
        got += [(e.command.seq, round(e.rx_time, 9)) for e in link.robot_events() if isinstance(e, CommandDelivered)]
    while op.pending and t < 1000:
        t += 0.5
        link.advance(t)
        got += [(e.command.seq, round(e.rx_time, 9)) for e in link.robot_events() if isinstance(e, CommandDelivered)]
    return got, op, rb, link


def test_simulated_link_exactly_once_through_5s_delay_and_outages():
    model = LinkModel(up=PathModel(delay_s=5.0, jitter_s=0.05), down=PathModel(delay_s=5.0, jitter_s=0.05, loss=0.3),
                      outages=(Outage(20, 3), Outage(45, 2), Outage(70, 3)))
    got, op, rb, link = _run_sim(2000, model, seed=0)
    assert [s for s, _ in got] == list(range(1, 2001))
    assert rb.stats.connections == 4 and op.stats.resent > 0 and rb.stats.duplicates > 0
    first = got[0][1]
    assert first == pytest.approx(3 * 5.0, abs=0.5)          # connect: hello, reply, then the surgeme


def test_simulated_link_is_deterministic_for_a_seed():
    model = LinkModel.symmetric(delay_s=1.0, jitter_s=0.2, loss=0.2, outages=(Outage(5, 1),))
    key = LinkKey.generate()
    a = _run_sim(200, model, seed=7, key=key)[0]
    b = _run_sim(200, model, seed=7, key=LinkKey.generate())[0]   # keys change bytes, not deliveries
    c = _run_sim(200, model, seed=8, key=key)[0]
    assert a == b and a != c


def test_feedback_view_age_on_an_up_link_stays_within_delay_plus_two_periods():
    key = LinkKey.generate()
    op, rb = OperatorSession(key), RobotSession(key)
    link = SimulatedLink(op, rb, LinkModel.symmetric(delay_s=5.0), np.random.default_rng(0))
    period, t, ages = 0.05, 0.0, []
    for i in range(2400):
        if i % 4 == 0:
            link.send_feedback(stamp=link.now)
        t += period / 4
        link.advance(t)
        if t > 5.1:
            ages.append(t - op.latest_feedback.feedback.stamp)
    assert max(ages) <= 5.0 + 2 * period


def test_advance_cannot_go_back():
    key = LinkKey.generate()
    link = SimulatedLink(OperatorSession(key), RobotSession(key), LinkModel(), np.random.default_rng(0))
    link.advance(1.0)
    with pytest.raises(ValueError, match="back in time"):
        link.advance(0.5)


async def _live_trace(n: int, delay_s: float) -> list[int]:
    key = LinkKey.generate()
    robot = LiveRobot(RobotSession(key), listen=("127.0.0.1", 0), feedback_to=("127.0.0.1", 9))
    await robot.start()
    relay = Relay(LinkModel.symmetric(delay_s=delay_s), np.random.default_rng(0), listen=("127.0.0.1", 0),
                  target=("127.0.0.1", robot.port))
    await relay.start()
    op = LiveOperator(OperatorSession(key), connect=("127.0.0.1", relay.tcp_port), feedback_bind=("127.0.0.1", 0))
    await op.start()
    for i in range(n):
        op.send_surgeme(m.SurgemeLabel(1 + i % 7), 0.9, P)
        await asyncio.sleep(0.005)
    for _ in range(400):
        if not op.session.pending:
            break
        await asyncio.sleep(0.01)
    got = [e.command.seq for e in robot.events() if isinstance(e, CommandDelivered)]
    await op.close()
    await robot.close()
    await relay.close()
    return got


def test_one_trace_through_the_simulated_and_the_live_link_gives_the_same_deliveries():
    n = 40
    sim = [s for s, _ in _run_sim(n, LinkModel.symmetric(delay_s=0.05), seed=0, rate_hz=200.0)[0]]
    live = asyncio.run(_live_trace(n, 0.05))
    assert sim == live == list(range(1, n + 1))


def test_selftest_two_processes_through_the_relay_with_an_outage(tmp_path):
    # the outage comes 2 s in, while surgemes still flow (200 at 60 Hz), so that a robot process
    # slow to start on a loaded machine is connected by then (at 0.4 s it sometimes was not)
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "link", "selftest", "--surgemes", "200",
                          "--rate", "60", "--delay", "0.05", "--jitter", "0.01", "--loss", "0.3",
                          "--outage", "2.0:0.3", "--json", str(tmp_path / "st.json")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "PASS" in out.stdout and "1 reset" in out.stdout
    import json
    res = json.loads((tmp_path / "st.json").read_text())
    # whether any surgeme was in flight at the reset depends on the machine's load; exactly once
    # through one reset is the property (resends are covered by the sans-IO and simulated tests)
    assert res["lost"] == res["duplicated"] == res["out_of_order"] == 0 and res["relay"]["resets"] == 1
    assert res["delivered"] == 200


@pytest.mark.parametrize("args, fragment", [
    (["selftest", "--delay", "-1"], "delay_s"),
    (["selftest", "--outage", "abc"], "START:DURATION"),
    (["selftest", "--surgemes", "0"], "positive"),
    (["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--udp-to", "127.0.0.1:9"], "go together"),
    (["relay", "--listen", "nonsense", "--to", "127.0.0.1:9"], "HOST:PORT"),
])
def test_link_cli_bad_input_exit_code_2(args, fragment):
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "link", *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and fragment in out.stderr


def test_keygen_writes_a_private_key_once(tmp_path):
    path = tmp_path / "k.hex"
    run = lambda: subprocess.run([sys.executable, "-m", "pipeline.cli", "link", "keygen", "--out", str(path)],
                                 capture_output=True, text=True, timeout=60)
    first, second = run(), run()
    assert first.returncode == 0 and (path.stat().st_mode & 0o777) == 0o600
    assert second.returncode == 2 and "exists" in second.stderr
    assert path.read_text().strip() not in first.stdout


def test_fuzz_every_bad_input_is_rejected_and_nothing_escapes():
    from pipeline.link.fuzz import TARGETS, run_fuzz

    rep = run_fuzz(120)
    assert rep.escaped == []
    assert set(rep.inputs) == set(TARGETS) and rep.all_rejected
    assert sum(rep.inputs.values()) >= 800


def test_feedback_reaches_the_operator_over_real_udp():
    async def go():
        key = LinkKey.generate()
        op = LiveOperator(OperatorSession(key), connect=("127.0.0.1", 9), feedback_bind=("127.0.0.1", 0))
        await op.start()
        robot = LiveRobot(RobotSession(key), listen=("127.0.0.1", 0), feedback_to=("127.0.0.1", op.feedback_port),
                          feedback=lambda: {"stamp": 1.0, "tools": (m.ToolState((0.0, 0.0, 0.125), 0.25),)},
                          feedback_hz=50)
        await robot.start()
        await asyncio.sleep(0.3)
        got = [e for e in op.events() if isinstance(e, FeedbackReceived)]
        await op.close()
        await robot.close()
        return got
    got = asyncio.run(go())
    assert len(got) >= 8 and got[-1].feedback.tools[0].jaw == 0.25
