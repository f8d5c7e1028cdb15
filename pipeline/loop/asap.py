"""One ASAP trial in one process: operator station and robot on the simulated link, one clock.

The remote world's clock is the master: the robot runtime steps it in 20 ms ticks (its camera
and vision inside), and at every tick a hook moves the operator's station (replica, surgeon,
recogniser, sender), the simulated link (both sessions, delay, jitter, loss, outages) and the
robot's feedback forward to the same time. The executor's primitives advance the world
themselves, so the operator keeps working (ahead of the robot, by up to the delay and more)
while the robot executes. Deterministic for a seed when the vision latency is fixed.

Order of a trial: reset the world; calibrate in it (board plane, hand-eye); let the tracker
confirm the objects (3 s); connect the link; the first feedback builds the replica and the
surgeon starts; run until the station says done (replica and remote agree, every ring on a
target pole) or the cap.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from pipeline.link.keys import LinkKey
from pipeline.link.session import OperatorSession, RobotSession
from pipeline.link.simlink import SimulatedLink
from pipeline.loop.robot_side import RobotSide
from pipeline.loop.trial import LoopConfig, TrialResult, encoded_rgbd_bytes, rings_at_end, seated_on_targets
from pipeline.operator.human import HumanOperator
from pipeline.operator.recognition import LearnedRecogniser, ScriptedRecogniser
from pipeline.operator.replica import Replica
from pipeline.operator.station import OperatorStation
from pipeline.operator.subjects import Subject
from pipeline.robot.calibrate import CalibrationError
from pipeline.robot.executor import Executor
from pipeline.robot.run import ProbeLog, TruthProbe, calibrate_for_trial, place_pole_layout
from pipeline.robot.runtime import RobotRuntime
from pipeline.robot.vision_service import VisionError
from pipeline.recognition.paths import DEFAULT_WEIGHTS


def run_asap_trial(world, vision, cfg: LoopConfig, *, seed: int, subject: Subject, replica: Replica | None = None,
                   on_frame=None, progress=None, display=None, display_hz: float = 5.0) -> tuple[TrialResult, dict]:
    """One trial; (result, artefacts: the station, robot side and link, for recording).

    ``on_frame(frame, observation)`` sees every remote frame the robot processes;
    ``display(now, station)`` is called ``display_hz`` times a second once the operator works."""
    wall0 = time.perf_counter()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x41534150]))   # "ASAP"
    link_rng, human_rng, rec_rng = rng.spawn(3)
    world.reset(seed, turbulence=cfg.turbulence)
    vision.reset()
    frame_bytes = {"n": 0}

    def first_frame(frame, obs):
        if not frame_bytes["n"]:
            frame_bytes["n"] = encoded_rgbd_bytes(frame)
        if on_frame is not None:
            on_frame(frame, obs)

    def failed(failure: str, detail: dict) -> tuple[TrialResult, dict]:
        n, _ = seated_on_targets(world)
        return TrialResult(mode="asap", delay_s=cfg.delay_s, seed=seed, subject=subject.name, success=False,
                           completion_time_s=None, seated=n, world_s=world.time, wall_s=time.perf_counter() - wall0,
                           bytes_up=0, bytes_down=0, active_s=0.0, rgbd_frame_bytes=frame_bytes["n"],
                           failure=failure, details=detail), {}

    try:
        calib = calibrate_for_trial(world, vision)
    except (CalibrationError, VisionError) as exc:
        return failed("calibration", {"error": str(exc)})
    rt = RobotRuntime(world, vision, latency_s=cfg.vision_latency_s, on_frame=first_frame)
    ex = Executor(world, rt, vision)
    probe_log = ProbeLog()              # the truth at the executor's grasps, lifts, hand-overs, releases (diagnosis)
    ex.on_event = TruthProbe(world, probe_log)
    rt.advance(3.0)
    place_pole_layout(world, vision)
    robot = RobotSide(world, rt, vision, ex)
    key = LinkKey(bytes(rng.integers(0, 256, 32, dtype=np.uint8)))
    t_start = world.time
    link = SimulatedLink(OperatorSession(key), RobotSession(key), cfg.link_model(t_start), link_rng, start=t_start)
    own_replica = replica is None
    replica = replica or Replica()
    if cfg.recogniser == "lstm":
        recogniser = LearnedRecogniser(cfg.recogniser_weights or DEFAULT_WEIGHTS, elevation=world.world.limits.elevation)
    else:
        recogniser = ScriptedRecogniser.preset(cfg.recogniser, rec_rng)
    station = OperatorStation(replica, lambda targets: HumanOperator(subject, human_rng, targets, goal=cfg.transfers), recogniser,
                              send_surgeme=link.send_surgeme, send_reset=link.send_reset, divergence_m=cfg.divergence_m)
    replica_err: list[float] = []

    def score_replica(now: float, reason: str) -> None:           # scoring only: the truth in the base frame
        truth = np.array([world.world_to_base(t.T_world_peg[:3, 3]) for t in world.truth()])
        replica_err.extend(station.positions_error(truth).tolist())

    station.on_sync = score_replica
    next_fb, next_display = [t_start], [t_start]
    period = 1.0 / cfg.feedback_hz

    def hook(now: float) -> None:
        station.tick(now)
        link.advance(now)
        robot.on_events(link.robot_events())
        station.on_events(link.operator_events())
        if now + 1e-9 >= next_fb[0]:
            link.send_feedback(**robot.feedback_fields(now))
            next_fb[0] += period
        if display is not None and station.state != "waiting" and now + 1e-9 >= next_display[0]:
            display(now, station)
            next_display[0] += 1.0 / display_hz

    rt.hooks.append(hook)
    try:
        while station.state != "done":
            first = station.human.first_motion if station.human is not None else None
            if world.time - (first if first is not None else t_start) > cfg.cap_s:
                break
            robot.step()
            if progress is not None:
                progress(world.time - t_start)
    finally:
        rt.hooks.remove(hook)
        if own_replica:           # its GL context (if the display made one) freed now, in its own context
            replica.world.close()
    if station.human is None:
        return failed("replica", {"error": station.last_error or "no feedback reached the operator",
                                  "calibration_rms_mm": calib.get("residual_rms_mm")})
    h = station.human
    first = h.first_motion if h is not None and h.first_motion is not None else t_start
    seated, _ = seated_on_targets(world)
    done = station.state == "done"
    end = robot.last_end if done and robot.last_end is not None else None
    success = done and seated >= cfg.transfers
    completion = (end - first) if (success and end is not None) else None
    active = world.time - first
    sent = station.sender.sent
    for s in sent:
        r = robot.log.get(s.seq)
        if r is not None:
            s.outcome, s.robot_start, s.robot_end, s.delivered_at = r.status, r.start, r.end, r.delivered_at
    failure = "" if success else ("timeout" if not done else f"{cfg.transfers - seated} rings not on target poles")
    details = {
        "calibration_rms_mm": calib.get("residual_rms_mm"),
        "recogniser": cfg.recogniser,
        "surgemes_sent": len(sent),
        "surgemes_executed": sum(s.outcome == "SUCCESS" for s in sent),
        "surgemes_refused": sum(s.outcome == "REFUSED" for s in sent),
        "surgemes_failed": sum(s.outcome == "FAILED" for s in sent),
        "wrong_label": sum(not s.right_label for s in sent),
        "wrong_object": sum(s.right_object is False for s in sent),
        "wrong_objects": [[s.seq, s.label.short, list(s.named), list(s.intended)] for s in sent if s.right_object is False],
        "named_object": sum(s.right_object is not None for s in sent),
        "error_recoveries": station.stats.error_recoveries,
        "incomplete_views": station.stats.incomplete_views,
        "resyncs": station.stats.resyncs,
        "operator_wait_s": station.stats.wait_s,
        "operator_done_s": (max((sg.end or 0.0) for sg in h.segments) - first) if h and h.segments else None,
        "replica_error_mm": [round(1000 * e, 3) for e in replica_err],
        "table_v": _table_v(sent, h.segments if h else []),
        "commands": [[r.seq, r.label, r.status, round(r.end - r.start, 2) if r.end is not None else None, r.reason]
                     for r in sorted(robot.log.values(), key=lambda r: r.seq)],
        "rings_at_end": rings_at_end(world),
        "pegs_reported_at_end": sum(o.category == "peg" for o in station.feedback.objects) if station.feedback else 0,
        "link_up": link.operator.stats.as_dict(),
        "link_down": link.robot.stats.as_dict(),
        "frames_processed": rt.stats.frames_processed,
        "vision_latency_s": float(np.mean(rt.stats.latencies_s)) if rt.stats.latencies_s else None,
        "truth_probe": asdict(probe_log),
    }
    up = int(sum(link.operator.stats.bytes_sent.values()))
    down = int(sum(link.robot.stats.bytes_sent.values()))
    result = TrialResult(mode="asap", delay_s=cfg.delay_s, seed=seed, subject=subject.name, success=success,
                         completion_time_s=completion, seated=seated, world_s=world.time,
                         wall_s=time.perf_counter() - wall0, bytes_up=up, bytes_down=down, active_s=active,
                         rgbd_frame_bytes=frame_bytes["n"], failure=failure, details=details)
    return result, {"station": station, "robot": robot, "link": link}


def _table_v(sent, segments) -> dict:
    """The paper's Table V columns, means over this trial's executed surgemes (s):
    recognition (surgeme start to send), robot (execution), user (the operator's own duration),
    wait (send to robot start: the delay and the queue)."""
    by_index = {sg.index: sg for sg in segments}
    rows = [s for s in sent if s.outcome == "SUCCESS" and s.robot_end is not None]

    def mean(xs):
        xs = [x for x in xs if x is not None]
        return float(np.mean(xs)) if xs else None

    return {"surgemes": len(rows),
            "recognition_s": mean([None if s.segment_start is None else s.sent_at - s.segment_start for s in rows]),
            "robot_s": mean([s.robot_end - s.robot_start for s in rows]),
            "user_s": mean([(by_index[s.segment].end - by_index[s.segment].start)
                            if s.segment in by_index and by_index[s.segment].end is not None else None for s in rows]),
            "wait_s": mean([s.robot_start - s.sent_at for s in rows])}
