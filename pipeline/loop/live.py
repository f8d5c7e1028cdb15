"""``asap run loop --live``: one ASAP trial as separate processes over real sockets.

The in-process trial (``asap.py``) runs both ends on the simulated link and one virtual clock.
Here the two ends are what they would be in a deployment:

- **the robot's end** is a child process (``python -m pipeline.loop.live``): the blood-covered
  world, its camera, the vision stack and the executor behind a :class:`LiveRobot` (commands
  over TCP, feedback out over UDP);
- **the operator's end** is this process: the replica, the simulated surgeon, the recogniser
  and the sender behind a :class:`LiveOperator`;
- between them the impairing :class:`~pipeline.link.emulator.Relay` (the one ``asap link
  relay`` runs) in this process's event loop adds the delay, jitter, loss and outages, on
  loopback sockets.

**One clock.** Both ends run on world time paced to the wall clock: world seconds =
``t_start + rate * (wall - wall_start)``, ``t_start`` being the robot's world time once it is
calibrated (calibration runs before the link, as fast as it can) and ``wall_start`` the wall
instant the parent gives the go at. ``rate`` 1 is real time; below 1 everything (the delay the
relay adds, in wall seconds ``delay / rate``, included) is slowed down by the same factor, for
a machine on which the world and its vision cannot keep up with real time. A tick that comes
due late is run late, never skipped: how far each end fell behind its schedule is reported
(``details.live``). The robot's vision runs in the world's thread, so the world stands still
while a frame is processed and then catches up; the robot's command log (start, end, and so the
completion time) is kept on the shared clock, so a robot that fell behind shows as a slower one.
The link sessions of both ends run on the shared clock too (on the world's, a lagging robot would
read the operator's stamps as coming from the future and drop the connection).

Not deterministic (the operating system schedules the processes), unlike the in-process mode:
a live run checks that the loop works over real sockets and gives the same success and times
within noise. The replica's error against the remote truth is not scored (the operator's
process never sees the robot world's truth); the in-process mode measures it.

Child protocol (JSON lines starting with ``asap-live ``; the child writes them on a private
copy of its stdout and sends everything else written to fd 1 to stderr): parent -> child ``{"job": ...}``; child ->
parent ``{"ready": ...}`` once calibrated; parent -> child ``{"go": wall_start}``; parent ->
child ``stop`` (or end of input); child -> parent ``{"report": RobotReport}``. The link key
travels in the child's environment, never on a command line.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from pipeline.link.aio import LiveOperator, LiveRobot
from pipeline.link.emulator import LinkModel, Outage, PathModel, Relay
from pipeline.link.keys import KEY_ENV
from pipeline.link.session import OperatorSession, RobotSession
from pipeline.loop.trial import LoopConfig, TrialResult

LOCALHOST = "127.0.0.1"
PREFIX = "asap-live "
DEFAULT_RATE = 0.5       # on 2 shared cores the robot keeps up at 0.5 (mean lag 0.09 s), not at 1 (1.1 s)
GO_AHEAD_S = 0.2          # the go is given this long before the shared clock starts
READY_TIMEOUT_S = 900.0   # how long the robot may take to load its models and calibrate
STOP_TIMEOUT_S = 120.0    # how long the robot may take to report after the stop


class LiveError(RuntimeError):
    """The robot process failed or broke the protocol (the message says how)."""


@dataclass
class Lag:
    """How far one end ran behind its schedule (wall seconds), over its ticks."""

    ticks: int = 0
    late: int = 0                     # ticks run more than 0.1 s late
    max_s: float = 0.0
    total_s: float = 0.0

    def add(self, behind_s: float) -> None:
        self.ticks += 1
        if behind_s > 0:
            self.total_s += behind_s
            self.max_s = max(self.max_s, behind_s)
            self.late += behind_s > 0.1

    def summary(self) -> dict:
        return {"ticks": self.ticks, "late_over_0.1s": self.late, "max_s": round(self.max_s, 3),
                "mean_s": round(self.total_s / max(self.ticks, 1), 4)}


@dataclass
class SharedClock:
    """World seconds on the wall clock: ``t_start + rate * (time.time() - wall_start)``; before
    the go (``wall_start`` None) it stands at ``t_start``."""

    rate: float
    t_start: float = 0.0
    wall_start: float | None = None

    def __call__(self) -> float:
        if self.wall_start is None:
            return self.t_start
        return self.t_start + self.rate * (time.time() - self.wall_start)

    def wall_due(self, t: float) -> float:
        """The wall instant at which world time ``t`` comes due."""
        return self.wall_start + (t - self.t_start) / self.rate


def wall_link_model(cfg: LoopConfig, rate: float) -> LinkModel:
    """``cfg.link_model()`` in wall seconds for the relay (every delay, jitter and outage time
    divided by ``rate``; outages counted from the go)."""
    world = cfg.link_model(0.0)

    def path(p: PathModel) -> PathModel:
        return dataclasses.replace(p, delay_s=p.delay_s / rate, jitter_s=p.jitter_s / rate,
                                   trace_s=tuple(t / rate for t in p.trace_s))
    return LinkModel(up=path(world.up), down=path(world.down),
                     outages=tuple(Outage(o.start_s / rate, o.duration_s / rate) for o in world.outages))


def _send(proc: subprocess.Popen, msg) -> None:
    try:
        proc.stdin.write((msg if isinstance(msg, str) else json.dumps(msg)) + "\n")
        proc.stdin.flush()
    except OSError as exc:          # BrokenPipeError: it died between our checks
        raise LiveError(f"the robot process stopped listening ({exc}); its error is above") from exc


def _read(proc: subprocess.Popen) -> dict:
    """The child's next protocol line (blocking)."""
    while True:
        line = proc.stdout.readline()
        if not line:
            code = proc.wait()
            raise LiveError(f"the robot process exited (code {code}) before it answered; its error is above")
        if line.startswith(PREFIX):
            try:
                return json.loads(line[len(PREFIX):])
            except ValueError as exc:
                raise LiveError(f"the robot process sent a malformed protocol line: {line[:200]!r}") from exc


async def _answer(proc: subprocess.Popen, timeout_s: float, what: str) -> dict:
    """The child's next protocol line within ``timeout_s`` (a hung child is a LiveError)."""
    try:
        return await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(None, _read, proc), timeout_s)
    except (TimeoutError, asyncio.TimeoutError):
        raise LiveError(f"the robot process did not {what} within {timeout_s:.0f} s") from None


async def _reap(proc: subprocess.Popen) -> None:
    """End the child: close its input (it reports and exits), wait, kill it if it will not go."""
    try:
        if proc.poll() is None:
            try:
                proc.stdin.close()
            except OSError:
                pass
            await asyncio.get_running_loop().run_in_executor(None, proc.wait, 10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    except BaseException:           # Ctrl-C while waiting: never leave it running
        proc.kill()
        proc.wait()
        raise


def run_live_trial(cfg: LoopConfig, *, seed: int, subject, rate: float = DEFAULT_RATE,
                   perception: str = "vision", progress=None) -> tuple[TrialResult, dict]:
    """One ASAP trial over real sockets (see the module docstring); (result, {}).

    ``seed`` is the world seed (as :func:`~pipeline.loop.asap.run_asap_trial`), ``subject`` the
    simulated operator; ``progress(world_s_since_start)`` is called every tick."""
    if cfg.mode != "asap":
        raise ValueError("--live runs the ASAP mode only (teleoperation runs in one process)")
    if not rate > 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    return asyncio.run(_operator_end(cfg, seed, subject, rate, perception, progress)), {}


async def _operator_end(cfg: LoopConfig, seed: int, subject, rate: float, perception: str, progress) -> TrialResult:
    from pipeline.loop.asap import RobotReport, failed_result, make_station, trial_result, trial_rngs
    from pipeline.operator.replica import Replica

    wall0 = time.perf_counter()
    link_rng, human_rng, rec_rng, key = trial_rngs(seed)
    relay = Relay(wall_link_model(cfg, rate), link_rng, listen=(LOCALHOST, 0), target=(LOCALHOST, 0),
                  udp_listen=(LOCALHOST, 0), udp_target=None)
    await relay.start()
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.loop.live"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env={**os.environ, KEY_ENV: key.hex()})
    op: LiveOperator | None = None
    replica = None
    try:
        _send(proc, {"job": {"cfg": asdict(cfg), "seed": seed, "perception": perception, "rate": rate,
                             "feedback_to": [LOCALHOST, relay.udp_port]}})
        ready = await _answer(proc, READY_TIMEOUT_S, "load its models and calibrate")
        if not ready["ready"]:
            return failed_result(cfg, seed=seed, subject=subject, failure=ready["failure"],
                                 detail={"error": ready["error"]}, seated=ready["seated"], world_s=ready["world_s"],
                                 wall0=wall0, rgbd_frame_bytes=0)
        clock = SharedClock(rate=rate, t_start=ready["t_start"])
        relay.set_target((LOCALHOST, ready["port"]))
        op = LiveOperator(OperatorSession(key), connect=(LOCALHOST, relay.tcp_port), feedback_bind=(LOCALHOST, 0),
                          clock=clock)
        replica = Replica()
        # the replica's first sync registers the board with open3d: imported during the trial, it
        # stalled the operator's clock by 1.3 s (its worst lag); import it before the go
        import open3d  # noqa: F401

        station = make_station(cfg, subject, replica, elevation=ready["elevation"], human_rng=human_rng,
                               rec_rng=rec_rng, send_surgeme=op.send_surgeme, send_reset=op.send_reset)
        clock.wall_start = time.time() + GO_AHEAD_S
        _send(proc, {"go": clock.wall_start})
        await asyncio.sleep(max(0.0, clock.wall_start - time.time()))
        relay.restart_clock()                         # outages count from the go
        await op.start()                              # binds the feedback port; connects on its timer
        relay.set_udp_target((LOCALHOST, op.feedback_port))
        lag, now, tick = Lag(), clock.t_start, station.tick_s
        while station.state != "done":
            first = station.human.first_motion if station.human is not None else None
            if now - (first if first is not None else clock.t_start) > cfg.cap_s:
                break
            if proc.poll() is not None:
                raise LiveError(f"the robot process exited (code {proc.returncode}) mid-trial; its error is above")
            now += tick
            wait = clock.wall_due(now) - time.time()
            await asyncio.sleep(max(0.0, wait))
            lag.add(-wait)
            station.on_events(op.events())
            station.tick(now)
            if progress is not None:
                progress(now - clock.t_start)
        _send(proc, "stop")
        answer = await _answer(proc, STOP_TIMEOUT_S, "report after the stop")
    finally:
        if op is not None:
            await op.close()
        await relay.close()
        await _reap(proc)
        if replica is not None:
            replica.world.close()
    live = {"rate": rate, "operator_lag": lag.summary(), "robot_lag": answer["lag"], "relay": asdict(relay.stats),
            "replica_error": "not scored live (no remote truth)"}
    report = RobotReport.from_dict(answer["report"])
    if station.human is None:
        return failed_result(cfg, seed=seed, subject=subject, failure="replica",
                             detail={"error": station.last_error or "no feedback reached the operator",
                                     "calibration_rms_mm": report.calibration_rms_mm, "live": live},
                             seated=report.seated, world_s=report.world_s, wall0=wall0,
                             rgbd_frame_bytes=report.rgbd_frame_bytes)
    result = trial_result(cfg, seed=seed, subject=subject, station=station, report=report,
                          operator_link=op.session.stats.as_dict(), bytes_up=int(sum(op.session.stats.bytes_sent.values())),
                          t_start=clock.t_start, end_s=now, wall0=wall0, replica_err=[])
    result.details["live"] = live
    return result


# ------------------------------------------------------------------------------ the robot's end
class _Stopped(Exception):
    """The parent said stop: unwind the executor's primitive in progress."""


@dataclass
class _Pump:
    """Runs an event loop that nobody runs forever: :meth:`wait` lets it work (sockets, the live
    end's timers) for ``s`` wall seconds, from inside the world's synchronous ticks."""

    loop: asyncio.AbstractEventLoop = field(default_factory=asyncio.new_event_loop)

    def wait(self, s: float) -> None:
        self.loop.run_until_complete(asyncio.sleep(max(0.0, s)))


_PROTOCOL = None      # the robot process's private copy of its stdout (see robot_child)


def _say(msg: dict) -> None:
    _PROTOCOL.write(PREFIX + json.dumps(msg, default=_jsonable) + "\n")
    _PROTOCOL.flush()


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def robot_child() -> int:
    """The robot process's main (``python -m pipeline.loop.live``; see the module docstring)."""
    from pipeline.link.keys import load_key
    from pipeline.loop.asap import prepare_robot
    from pipeline.loop.trial import seated_on_targets
    from pipeline.robot.assemble import world_and_vision
    from pipeline.robot.calibrate import CalibrationError
    from pipeline.robot.vision_service import VisionError

    global _PROTOCOL
    # the protocol gets a private copy of stdout; everything else written to fd 1 (a library's
    # C code included) goes to stderr, so it can neither garble a protocol line nor fill a pipe
    # nobody reads during the trial
    _PROTOCOL = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    job = json.loads(sys.stdin.readline())["job"]
    c = job["cfg"]
    cfg = LoopConfig(**{**c, "outages": tuple(tuple(o) for o in c["outages"])})
    seed = int(job["seed"])
    key = load_key()
    world, vision = world_and_vision(job["perception"])
    try:
        end = prepare_robot(world, vision, cfg, seed=seed)
    except (CalibrationError, VisionError) as exc:
        _say({"ready": False, "failure": "calibration", "error": str(exc), "seated": seated_on_targets(world)[0],
              "world_s": world.time})
        return 0
    pump = _Pump()
    clock = SharedClock(rate=float(job["rate"]), t_start=world.time)
    # the session runs on the shared clock, not on the world's: when the world falls behind its
    # schedule (a frame's vision computed in the world's thread), the operator's stamps would
    # read as coming from the future and the session would reject them (max_skew_s)
    live = LiveRobot(RobotSession(key), listen=(LOCALHOST, 0), feedback_to=tuple(job["feedback_to"]), clock=clock)
    pump.loop.run_until_complete(live.start())
    _say({"ready": True, "port": live.port, "t_start": clock.t_start, "elevation": world.world.limits.elevation})
    msg = sys.stdin.readline()
    if not msg:
        return 0                                       # the parent went away before the go
    clock.wall_start = float(json.loads(msg)["go"])
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
    rt, robot = end.rt, end.robot
    robot.clock = clock          # the command log on the shared clock: a robot that fell behind took longer
    lag = Lag()
    next_fb, period = [clock.t_start], 1.0 / cfg.feedback_hz

    def hook(now: float) -> None:
        wait = clock.wall_due(now) - time.time()
        pump.wait(wait)
        lag.add(-wait)
        robot.on_events(live.events())
        if now + 1e-9 >= next_fb[0]:
            live.send_feedback(**robot.feedback_fields(now))
            live.flush()
            next_fb[0] += period
        if stop.is_set():
            raise _Stopped

    rt.hooks.append(hook)
    try:
        while True:
            robot.step()
    except _Stopped:
        pass
    finally:
        rt.hooks.remove(hook)
    report = end.report(live.session)
    pump.loop.run_until_complete(live.close())
    pump.wait(0.0)                     # let the cancelled timer and the aborted transports finish
    pump.loop.close()
    _say({"report": asdict(report), "lag": lag.summary()})
    return 0


if __name__ == "__main__":
    sys.exit(robot_child())
