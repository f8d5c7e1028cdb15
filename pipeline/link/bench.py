"""``asap link bench``: the link's goals, measured (docs/link.md lists them with the figures).

1. compactness: bytes of a surgeme and of a 12-object feedback, before and after sealing;
   codec and AEAD speed;
2. loopback, no injected delay: surgeme one-way latency percentiles (real sockets, one
   process, the same clock at both ends);
3. feedback at 100 Hz: CPU of both ends, against the same ends idle, in the same process;
4. injected delay d through the live relay: measured one-way delay minus d;
5. exactly once: N surgemes on the simulated link at 5 s delay, 30 % feedback loss, 5 outages;
   feedback freshness there and on a loss-free link;
6. optionally, the fuzz run (``--fuzz N`` inputs in all, spread over the targets).
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import subprocess
import sys
import time
import timeit

import numpy as np

from pipeline.link import messages as m
from pipeline.link import records as r
from pipeline.link.aio import LiveOperator, LiveRobot
from pipeline.link.emulator import LinkModel, Outage, PathModel
from pipeline.link.keys import LinkKey
from pipeline.link.selftest import demo_feedback, spawn_robot, stop_robot
from pipeline.link.session import CommandDelivered, FeedbackReceived, OperatorSession, RobotSession
from pipeline.link.simlink import SimulatedLink

LOCALHOST = "127.0.0.1"


def _pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _sample_surgeme() -> m.Surgeme:
    return m.Surgeme(seq=123, label=m.SurgemeLabel.APPROACH_POLE, confidence=0.83,
                     params=m.SurgemeParams(target=(0.05, -0.12, 0.02), object_class="pole", object_id=7,
                                            gripper=0.6, arm=1), sent_at=1.7e9)


def _sample_feedback(n_objects: int = 12) -> m.Feedback:
    return m.Feedback(seq=99, stamp=1.7e9, **demo_feedback(n_objects),
                      executor=m.ExecutorStatus(m.ExecutorState.EXECUTING, 12, m.SurgemeLabel.LIFT, 11, m.Outcome.SUCCESS))


def compactness() -> dict:
    key = LinkKey.generate()
    s, fb = _sample_surgeme(), _sample_feedback()
    sp, fp = m.encode(s), m.encode(fb)
    sealer = r.StreamSealer(bytes(32), r.Direction.CLIENT_TO_SERVER)
    opener = r.StreamOpener(bytes(32), r.Direction.CLIENT_TO_SERVER)
    dg = r.DatagramSealer(key, bytes(16))
    dgo = r.DatagramOpener(key)
    n = 20_000

    def us(stmt) -> float:
        return min(timeit.repeat(stmt, number=n, repeat=3)) / n * 1e6

    def seal_open() -> None:
        opener.open(sealer.seal(1.0, 1, sp))
    return {
        "surgeme_payload_bytes": len(sp), "feedback12_payload_bytes": len(fp),
        "surgeme_on_wire_bytes": len(r.frame(r.StreamSealer(bytes(32), r.Direction.CLIENT_TO_SERVER).seal(1.0, 1, sp))),
        "feedback12_datagram_bytes": len(dg.seal(1.0, 5, fp)),
        "encode_surgeme_us": us(lambda: m.encode(s)), "decode_surgeme_us": us(lambda: m.decode(1, sp)),
        "encode_feedback12_us": us(lambda: m.encode(fb)), "decode_feedback12_us": us(lambda: m.decode(5, fp)),
        "seal_and_open_surgeme_us": us(seal_open),
        "seal_and_open_feedback12_us": us(lambda: dgo.open(dg.seal(1.0, 5, fp))),
    }


def _spawn_relay(target_port: int, delay_s: float) -> tuple[subprocess.Popen, int]:
    """``asap link relay`` in its own process (as a user runs it), TCP only; (process, its port)."""
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "link", "relay", "--listen", f"{LOCALHOST}:0",
                             "--to", f"{LOCALHOST}:{target_port}", "--delay", str(delay_s)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = proc.stdout.readline()
    match = re.search(r"tcp [\d.]+:(\d+) ->", line)
    if match is None:
        proc.kill()
        raise RuntimeError(f"the relay did not start: {line!r}")
    return proc, int(match.group(1))


async def _live_pair(key: LinkKey, *, relay_delay_s: float | None = None):
    """A live operator and robot on loopback, connected directly or through a relay process
    adding ``relay_delay_s``; returns (op, robot, relay process or None)."""
    robot = LiveRobot(RobotSession(key), listen=(LOCALHOST, 0), feedback_to=(LOCALHOST, 9))
    await robot.start()
    relay, port = None, robot.port
    if relay_delay_s is not None:
        relay, port = await asyncio.get_running_loop().run_in_executor(None, _spawn_relay, robot.port, relay_delay_s)
    op = LiveOperator(OperatorSession(key), connect=(LOCALHOST, port), feedback_bind=(LOCALHOST, 0))
    await op.start()
    return op, robot, relay


async def _wait_connected(op: LiveOperator, robot: LiveRobot, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (op.session.connected and robot.session.connected) and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    if not op.session.connected:
        raise RuntimeError(f"the live pair did not connect within {timeout_s} s")


async def _close(*ends) -> None:
    for e in ends:
        if e is not None:
            await e.close()


async def _latencies(n: int, rate_hz: float, relay_delay_s: float | None) -> list[float]:
    """One-way delays (s) of ``n`` surgemes, direct or through a relay process adding a delay."""
    op, robot, relay = await _live_pair(LinkKey.generate(), relay_delay_s=relay_delay_s)
    try:
        await _wait_connected(op, robot)
        params = m.SurgemeParams(target=(0.1, 0.0, 0.05))
        for i in range(n):
            op.send_surgeme(m.SurgemeLabel(1 + i % 7), 0.9, params)
            await asyncio.sleep(1.0 / rate_hz)
        deadline = time.monotonic() + 30
        while op.session.pending and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.05)
        got = [e for e in robot.events() if isinstance(e, CommandDelivered)]
    finally:
        await _close(op, robot)
        if relay is not None:
            relay.terminate()
            relay.wait(timeout=5)
    if [e.command.seq for e in got] != list(range(1, n + 1)):
        raise RuntimeError("the live pair lost or reordered surgemes")
    return [e.rx_time - e.tx_time for e in got]


def _process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) used so far by process ``pid`` (Linux /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _feedback_cpu(duration_s: float, hz: float) -> dict:
    """Each end's CPU with feedback at ``hz`` (12 objects), minus the same end idle (hz 0): the
    robot end in its own process, the operator end in this one, connected as in a live run."""
    key = LinkKey.generate()
    loop = asyncio.get_running_loop()
    op = LiveOperator(OperatorSession(key), connect=(LOCALHOST, 1), feedback_bind=(LOCALHOST, 0))
    await op.start()
    out: dict = {"hz": hz, "duration_s": duration_s, "objects": 12}
    try:
        for phase, rate in (("idle", 0.0), ("feedback", hz)):
            proc, port = await loop.run_in_executor(None, lambda r=rate: spawn_robot(key, op.feedback_port,
                                                                                    feedback_hz=r, n_objects=12))
            try:
                op.set_connect((LOCALHOST, port))
                await asyncio.sleep(1.5)          # connected, child warmed up
                op.events()
                c_op, c_rb, t0 = time.process_time(), _process_cpu_s(proc.pid), time.perf_counter()
                await asyncio.sleep(duration_s)
                wall = time.perf_counter() - t0
                out[f"operator_cpu_{phase}"] = (time.process_time() - c_op) / wall
                out[f"robot_cpu_{phase}"] = (_process_cpu_s(proc.pid) - c_rb) / wall
                out[f"received_{phase}"] = sum(isinstance(e, FeedbackReceived) for e in op.events())
            finally:
                await loop.run_in_executor(None, stop_robot, proc)
    finally:
        await op.close()
    out["operator_feedback_cpu"] = max(0.0, out["operator_cpu_feedback"] - out["operator_cpu_idle"])
    out["robot_feedback_cpu"] = max(0.0, out["robot_cpu_feedback"] - out["robot_cpu_idle"])
    return out


def exactly_once(n: int, *, seed: int, delay_s: float = 5.0, feedback_loss: float = 0.3, outages: int = 5,
                 rate_hz: float = 20.0, feedback_hz: float = 20.0) -> dict:
    """The simulated goal run: ``n`` surgemes, delay each way, lossy feedback, connection resets."""
    key = LinkKey.generate()
    span = n / rate_hz
    outs = tuple(Outage(span * (i + 1) / (outages + 1), 3.0) for i in range(outages))
    path_up = PathModel(delay_s=delay_s, jitter_s=0.05)
    path_down = PathModel(delay_s=delay_s, jitter_s=0.05, loss=feedback_loss)
    model = LinkModel(up=path_up, down=path_down, outages=outs)
    op, rb = OperatorSession(key), RobotSession(key)
    link = SimulatedLink(op, rb, model, np.random.default_rng(seed))
    params = m.SurgemeParams(target=(0.1, 0.0, 0.05))
    delivered: list[int] = []
    stamps: list[float] = []
    ages_up: list[float] = []
    w0 = time.perf_counter()
    dt = 1.0 / max(rate_hz, feedback_hz)
    t, sent = 0.0, 0
    next_fb = 0.0
    while sent < n or op.pending:
        if sent < n and t * rate_hz >= sent:
            link.send_surgeme(m.SurgemeLabel(1 + sent % 7), 0.9, params)
            sent += 1
        if t >= next_fb:
            link.send_feedback(stamp=link.now)
            next_fb += 1.0 / feedback_hz
        t += dt
        link.advance(t)
        delivered += [e.command.seq for e in link.robot_events() if isinstance(e, CommandDelivered)]
        stamps += [e.feedback.stamp for e in link.operator_events() if isinstance(e, FeedbackReceived)]
        latest = op.latest_feedback
        # the view's age, sampled while the feedback path is up: not in an outage, nor within a
        # delay (+ 0.5 s of jitter) after one, when nothing sent since its end can have arrived
        if latest is not None and t > delay_s + 0.5 and not any(
                o.start_s <= t < o.start_s + o.duration_s + delay_s + 0.5 for o in outs):
            ages_up.append(t - latest.feedback.stamp)
        if t > span + 600:
            break
    wall = time.perf_counter() - w0
    lost = n - len(set(delivered))
    dup = len(delivered) - len(set(delivered))
    bound = delay_s + 2.0 / feedback_hz
    ages = np.asarray(ages_up)
    return {"surgemes": n, "delay_s": delay_s, "feedback_loss": feedback_loss, "outages": outages,
            "lost": lost, "duplicated": dup, "in_order": delivered == list(range(1, n + 1)),
            "resent": op.stats.resent, "duplicates_suppressed": rb.stats.duplicates,
            "connections": rb.stats.connections,
            "stale_overwrites": int(np.sum(np.diff(stamps) <= 0)) if len(stamps) > 1 else 0,
            "feedback_view_age_s": _pct(ages), "feedback_age_bound_s": bound,
            "feedback_age_over_bound_fraction": float(np.mean(ages > bound + 1e-9)),
            "feedback_age_over_bound_expected": float(feedback_loss ** 2),
            "sim_s": link.now, "wall_s": wall, "speed_x_real_time": link.now / wall}


def freshness_lossless(*, seed: int, delay_s: float = 5.0, feedback_hz: float = 20.0, duration_s: float = 600.0) -> dict:
    """The view's age on a link that is up and loses nothing (constant delay)."""
    key = LinkKey.generate()
    op, rb = OperatorSession(key), RobotSession(key)
    link = SimulatedLink(op, rb, LinkModel.symmetric(delay_s=delay_s), np.random.default_rng(seed))
    ages, t = [], 0.0
    period = 1.0 / feedback_hz
    step = period / 4
    next_fb = 0.0
    while t < duration_s:
        if t >= next_fb - 1e-12:
            link.send_feedback(stamp=link.now)
            next_fb += period
        t += step
        link.advance(t)
        link.operator_events()
        if t > delay_s + period and op.latest_feedback is not None:
            ages.append(t - op.latest_feedback.feedback.stamp)
    return {"delay_s": delay_s, "feedback_hz": feedback_hz, "view_age_s": _pct(ages),
            "bound_s": delay_s + 2 * period}


def run_bench(*, surgemes: int = 10_000, fuzz: int = 0, quick: bool = False, seed: int = 0) -> dict:
    """Run every measurement, print a table, return the results with ``goals`` (name, value, target, met)."""
    res: dict = {"seed": seed}
    print("link bench: compactness and speed ...", flush=True)
    res["compactness"] = c = compactness()
    print("link bench: loopback latency ...", flush=True)
    lat = asyncio.run(_latencies(300 if quick else 2000, 200.0, None))
    res["loopback_latency_s"] = _pct(lat)
    print("link bench: feedback CPU at 100 Hz ...", flush=True)
    res["feedback_cpu"] = cpu = asyncio.run(_feedback_cpu(2.0 if quick else 10.0, 100.0))
    res["injected_delay"] = []
    for d in ((0.1,) if quick else (0.1, 0.5, 1.0)):
        print(f"link bench: injected delay {d} s through the relay ...", flush=True)
        errs = np.asarray(asyncio.run(_latencies(100 if quick else 300, 50.0, d))) - d
        res["injected_delay"].append({"delay_s": d, "error_s": _pct(np.abs(errs)), "mean_error_s": float(errs.mean())})
    print(f"link bench: {surgemes} surgemes on the simulated link (5 s delay, 30 % feedback loss, 5 outages) ...", flush=True)
    res["exactly_once"] = eo = exactly_once(surgemes, seed=seed)
    res["freshness_lossless"] = fr = freshness_lossless(seed=seed)
    if fuzz:
        from pipeline.link.fuzz import TARGETS, run_fuzz

        print(f"link bench: fuzz, {fuzz} inputs over {len(TARGETS)} targets ...", flush=True)
        t0 = time.perf_counter()
        rep = run_fuzz(math.ceil(fuzz / len(TARGETS)))
        res["fuzz"] = {"inputs": rep.inputs, "rejected": rep.rejected, "escaped": rep.escaped[:20],
                       "total_inputs": sum(rep.inputs.values()), "wall_s": time.perf_counter() - t0}

    worst_delay_err = max(abs(x["mean_error_s"]) for x in res["injected_delay"])
    goals = [
        ("surgeme bytes before encryption", c["surgeme_payload_bytes"], "<= 64", c["surgeme_payload_bytes"] <= 64),
        ("12-object feedback bytes", c["feedback12_payload_bytes"], "<= 400", c["feedback12_payload_bytes"] <= 400),
        ("loopback surgeme one-way p99 (s)", round(res["loopback_latency_s"]["p99"], 6), "<= 0.001",
         res["loopback_latency_s"]["p99"] <= 0.001),
        ("feedback 100 Hz CPU, robot end (fraction of a core)", round(cpu["robot_feedback_cpu"], 4), "< 0.01",
         cpu["robot_feedback_cpu"] < 0.01),
        ("feedback 100 Hz CPU, operator end (fraction of a core)", round(cpu["operator_feedback_cpu"], 4), "< 0.01",
         cpu["operator_feedback_cpu"] < 0.01),
        ("|mean measured - injected delay|, worst of the delays (s)", round(worst_delay_err, 6), "<= 0.001",
         worst_delay_err <= 0.001),
        (f"surgemes lost / duplicated / out of order of {surgemes}", f"{eo['lost']} / {eo['duplicated']} / {0 if eo['in_order'] else 'yes'}",
         "0 / 0 / 0", eo["lost"] == 0 and eo["duplicated"] == 0 and eo["in_order"]),
        ("stale feedback overwrote newer", eo["stale_overwrites"], "0", eo["stale_overwrites"] == 0),
        ("feedback view age max, link up, no loss (s)", round(fr["view_age_s"]["max"], 4), f"<= {fr['bound_s']:.2f}",
         fr["view_age_s"]["max"] <= fr["bound_s"] + 1e-9),
    ]
    if fuzz:
        f = res["fuzz"]
        goals.append(("fuzz inputs rejected / escaped exceptions", f"{sum(f['rejected'].values())}/{f['total_inputs']}, {len(rep.escaped)}",
                      f">= {fuzz} all rejected, 0", rep.all_rejected and f["total_inputs"] >= fuzz))
    res["goals"] = [{"name": n, "value": v, "target": t, "met": bool(ok)} for n, v, t, ok in goals]
    _print(res)
    return res


def _print(res: dict) -> None:
    c, eo = res["compactness"], res["exactly_once"]
    print()
    print(f"surgeme {c['surgeme_payload_bytes']} B payload, {c['surgeme_on_wire_bytes']} B on the wire; "
          f"12-object feedback {c['feedback12_payload_bytes']} B payload, {c['feedback12_datagram_bytes']} B datagram")
    print(f"codec: surgeme encode {c['encode_surgeme_us']:.1f} us, decode {c['decode_surgeme_us']:.1f} us, "
          f"seal+open {c['seal_and_open_surgeme_us']:.1f} us; feedback encode {c['encode_feedback12_us']:.1f} us, "
          f"decode {c['decode_feedback12_us']:.1f} us, seal+open {c['seal_and_open_feedback12_us']:.1f} us")
    lat = res["loopback_latency_s"]
    print(f"loopback one-way: p50 {lat['p50'] * 1e3:.3f} ms, p99 {lat['p99'] * 1e3:.3f} ms, max {lat['max'] * 1e3:.3f} ms (n {lat['n']})")
    cpu = res["feedback_cpu"]
    print(f"feedback {cpu['hz']:g} Hz, 12 objects: robot end {cpu['robot_cpu_feedback']:.2%} of a core vs idle "
          f"{cpu['robot_cpu_idle']:.2%}; operator end {cpu['operator_cpu_feedback']:.2%} vs idle {cpu['operator_cpu_idle']:.2%}; "
          f"{cpu['received_feedback']} received in {cpu['duration_s']:g} s")
    for x in res["injected_delay"]:
        print(f"injected {x['delay_s']:g} s: |error| p50 {x['error_s']['p50'] * 1e3:.3f} ms, p99 {x['error_s']['p99'] * 1e3:.3f} ms, "
              f"mean signed {x['mean_error_s'] * 1e3:+.3f} ms")
    a = eo["feedback_view_age_s"]
    print(f"simulated: {eo['surgemes']} surgemes, {eo['lost']} lost, {eo['duplicated']} duplicated, in order {eo['in_order']}; "
          f"{eo['resent']} resent, {eo['duplicates_suppressed']} duplicates suppressed, {eo['connections']} connections; "
          f"{eo['speed_x_real_time']:.0f}x real time")
    print(f"  feedback view age with {eo['feedback_loss']:.0%} loss: p50 {a['p50']:.3f} s, p99 {a['p99']:.3f} s, max {a['max']:.3f} s; "
          f"over delay + 2 periods ({eo['feedback_age_bound_s']:.2f} s) {eo['feedback_age_over_bound_fraction']:.1%} of the time "
          f"(two losses in a row: {eo['feedback_age_over_bound_expected']:.1%} expected)")
    fr = res["freshness_lossless"]
    print(f"  no loss: view age max {fr['view_age_s']['max']:.3f} s (bound {fr['bound_s']:.3f} s)")
    if "fuzz" in res:
        f = res["fuzz"]
        print(f"fuzz: {f['total_inputs']} inputs, {sum(f['rejected'].values())} rejected, {len(f['escaped'])} escaped, {f['wall_s']:.0f} s")
    print()
    w = max(len(g["name"]) for g in res["goals"])
    for g in res["goals"]:
        print(f"  {'MET ' if g['met'] else 'MISS'}  {g['name']:<{w}}  {g['value']!s:>14}  (goal {g['target']})")
