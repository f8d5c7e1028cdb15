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
from dataclasses import asdict, dataclass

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


@dataclass
class RobotReport:
    """What the robot's end knows when a trial ends, as JSON-able fields (a live robot process
    sends it to the operator's at the end): its command log, its link statistics and, for
    scoring only, the world's truth."""

    world_s: float
    seated: int                                # rings on target poles (the world's truth)
    last_end: float | None                     # end of the robot's last executed surgeme (world s)
    log: dict                                  # seq -> :class:`Executed` fields
    rings_at_end: list
    link: dict                                 # the robot session's statistics
    bytes_sent: int
    frames_processed: int
    vision_latency_s: float | None
    truth_probe: dict
    calibration_rms_mm: float | None
    rgbd_frame_bytes: int
    # who ran the detector network ("onnxruntime (int8)", "torch", ...; None: the world's truth):
    # "auto" picks by machine, and a trial's numbers can depend on it
    detector_backend: str | None = None
    # what the segmenter's mask head ran in on boxes ("bfloat16", "float32"; None: the world's
    # truth; its whole-model instances, VisionConfig.masks "instances" and the tools', are float32)
    segmenter_precision: str | None = None
    # share of the tracked objects whose mask and pose were their last view's (VisionConfig.
    # reuse_static_frames; None: no tracked object, or the world's truth)
    vision_reused_share: float | None = None

    @classmethod
    def from_dict(cls, d: dict) -> "RobotReport":
        return cls(**{**d, "log": {int(k): v for k, v in d["log"].items()}})


@dataclass
class RobotEnd:
    """The robot's end of a trial, calibrated and ready for commands (:func:`prepare_robot`)."""

    world: object
    rt: RobotRuntime
    robot: RobotSide
    probe_log: ProbeLog
    calib: dict
    frame_bytes: dict                          # {"n": bytes of the first compressed RGB-D frame}

    def report(self, session: RobotSession) -> RobotReport:
        seated, _ = seated_on_targets(self.world)
        rt = self.rt
        return RobotReport(
            world_s=float(self.world.time), seated=seated, last_end=self.robot.last_end_at(self.world.time),
            log={seq: asdict(r) for seq, r in self.robot.log.items()}, rings_at_end=rings_at_end(self.world),
            link=session.stats.as_dict(), bytes_sent=int(sum(session.stats.bytes_sent.values())),
            frames_processed=rt.stats.frames_processed,
            vision_reused_share=None if rt.stats.reused_share is None else round(rt.stats.reused_share, 4),
            vision_latency_s=float(np.mean(rt.stats.latencies_s)) if rt.stats.latencies_s else None,
            truth_probe=asdict(self.probe_log), calibration_rms_mm=self.calib.get("residual_rms_mm"),
            rgbd_frame_bytes=self.frame_bytes["n"],
            detector_backend=getattr(getattr(rt.vision, "detector", None), "backend_in_use", None),
            segmenter_precision=getattr(getattr(rt.vision, "segmenter", None), "precision", None))


def prepare_robot(world, vision, cfg: LoopConfig, *, seed: int, on_frame=None) -> RobotEnd:
    """Reset the world to ``seed``, calibrate in it (board plane, hand-eye), let the tracker
    confirm the objects (3 s), place the pole layout: the robot's end, before the link starts.
    Raises CalibrationError or VisionError when calibration fails.

    ``on_frame(frame, observation)`` sees every remote frame the robot processes."""
    world.reset(seed, turbulence=cfg.turbulence)
    vision.reset()
    frame_bytes = {"n": 0}

    def first_frame(frame, obs):
        if not frame_bytes["n"]:
            frame_bytes["n"] = encoded_rgbd_bytes(frame)
        if on_frame is not None:
            on_frame(frame, obs)

    calib = calibrate_for_trial(world, vision)
    rt = RobotRuntime(world, vision, latency_s=cfg.vision_latency_s, on_frame=first_frame)
    ex = Executor(world, rt, vision)
    probe_log = ProbeLog()              # the truth at the executor's grasps, lifts, hand-overs, releases (diagnosis)
    ex.on_event = TruthProbe(world, probe_log)
    rt.advance(3.0)
    place_pole_layout(world, vision)
    return RobotEnd(world=world, rt=rt, robot=RobotSide(world, rt, vision, ex), probe_log=probe_log, calib=calib,
                    frame_bytes=frame_bytes)


def trial_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator, LinkKey]:
    """(link, operator, recogniser generators, the link key) of trial ``seed``: one seeded root."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x41534150]))   # "ASAP"
    link_rng, human_rng, rec_rng = rng.spawn(3)
    return link_rng, human_rng, rec_rng, LinkKey(bytes(rng.integers(0, 256, 32, dtype=np.uint8)))


def make_station(cfg: LoopConfig, subject: Subject, replica: Replica, *, elevation: float, human_rng, rec_rng,
                 send_surgeme, send_reset) -> OperatorStation:
    """The operator's station (replica, simulated surgeon, recogniser, sender) on a link end's
    calls; ``elevation``: the remote tools' elevation (rad), which the learned recogniser needs."""
    if cfg.recogniser == "lstm":
        recogniser = LearnedRecogniser(cfg.recogniser_weights or DEFAULT_WEIGHTS, elevation=elevation)
    else:
        recogniser = ScriptedRecogniser.preset(cfg.recogniser, rec_rng)
    return OperatorStation(replica, lambda targets: HumanOperator(subject, human_rng, targets, goal=cfg.transfers),
                           recogniser, send_surgeme=send_surgeme, send_reset=send_reset, divergence_m=cfg.divergence_m)


def failed_result(cfg: LoopConfig, *, seed: int, subject: Subject, failure: str, detail: dict, seated: int,
                  world_s: float, wall0: float, rgbd_frame_bytes: int) -> TrialResult:
    """A trial that ended before the operator could work (calibration, no usable feedback)."""
    return TrialResult(mode="asap", delay_s=cfg.delay_s, seed=seed, subject=subject.name, success=False,
                       completion_time_s=None, seated=seated, world_s=world_s, wall_s=time.perf_counter() - wall0,
                       bytes_up=0, bytes_down=0, active_s=0.0, rgbd_frame_bytes=rgbd_frame_bytes,
                       failure=failure, details=detail)


def rings_in_robot_frame(world) -> np.ndarray:
    """(N, 3) the remote rings' true centres in the robot's base frame as the robot acts in it
    (scoring only): the frame its hand-eye calibration gives, where commanding a point puts the
    tool there: the world's base frame shifted by the arm's actuation bias, which the
    calibration absorbs (``run.TruthProbe``'s convention). The replica lives in that frame (it
    is built from the robot's reports, and the operator's targets go back in it); scored against
    the unshifted base frame, the per-trial 1-2 mm bias, which nothing in the loop can see or
    needs to, counted as replica error (fourteenth session and before)."""
    return in_robot_frame(world, np.array([t.T_world_peg[:3, 3] for t in world.truth()]))


def rings_through_calibration(world, T_base_cam: np.ndarray) -> np.ndarray:
    """(N, 3) the remote rings' true centres carried into the base frame through a calibrated
    ``T_base_cam`` (scoring only): where a perfect pose estimate would put them for the robot;
    against :func:`rings_in_robot_frame`, the calibration's own error at the rings."""
    return through_calibration(world, T_base_cam, np.array([t.T_world_peg[:3, 3] for t in world.truth()]))


def poles_in_robot_frame(world) -> np.ndarray:
    """(12, 3) the true pole centres in the frame the robot acts in (scoring only; as
    :func:`rings_in_robot_frame`)."""
    return in_robot_frame(world, pole_centres_world(world))


def pole_centres_world(world) -> np.ndarray:
    """(12, 3) the true pole centres, world frame (m; scoring only)."""
    from pipeline.geometry import POLE_HEIGHT
    from synthetic import mjcf

    return np.column_stack([mjcf.pole_positions(world.config), np.full(mjcf.N_POLES, POLE_HEIGHT / 2)])


def in_robot_frame(world, points_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points in the robot's base frame shifted by the arm's bias (scoring only:
    :func:`rings_in_robot_frame`'s convention)."""
    return np.array([world.world_to_base(p - world.bias_world) for p in np.asarray(points_world, float)])


def through_calibration(world, T_base_cam: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points seen perfectly by the camera and carried into the base frame through
    ``T_base_cam`` (scoring only); against :func:`in_robot_frame`, the calibration's own error there."""
    T_cam_world = np.linalg.inv(world._state.T_world_cam)
    cam = np.asarray(points_world, float) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    return cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]


def trial_result(cfg: LoopConfig, *, seed: int, subject: Subject, station: OperatorStation, report: RobotReport,
                 operator_link: dict, bytes_up: int, t_start: float, end_s: float, wall0: float,
                 replica_err: list[float]) -> TrialResult:
    """The trial's record from the operator's station and the robot's report (the sent surgemes
    get the robot's outcome and times); ``end_s``: when the trial stopped, on the operator's
    clock (the bytes/s denominator runs from the first motion to it)."""
    h = station.human
    first = h.first_motion if h is not None and h.first_motion is not None else t_start
    done = station.state == "done"
    # the robot-side definition (the issue's), as teleoperation's: every ring on a target pole
    # when the trial ends, whether or not the operator's station has seen the last one land yet
    success = report.seated >= cfg.transfers
    end = report.last_end
    completion = (end - first) if (success and end is not None) else None
    sent = station.sender.sent
    for s in sent:
        r = report.log.get(s.seq)
        if r is not None:
            s.outcome, s.robot_start, s.robot_end, s.delivered_at = r["status"], r["start"], r["end"], r["delivered_at"]
    failure = "" if success else ("timeout" if not done else f"{cfg.transfers - report.seated} rings not on target poles")
    details = {
        "calibration_rms_mm": report.calibration_rms_mm,
        "detector_backend": report.detector_backend,
        "segmenter_precision": report.segmenter_precision,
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
        "start_wait_s": round(station.stats.start_wait_s, 3),
        "resyncs": station.stats.resyncs,
        "replica_followed": station.stats.followed,
        "operator_wait_s": station.stats.wait_s,
        "operator_done_s": (max((sg.end or 0.0) for sg in h.segments) - first) if h and h.segments else None,
        "replica_error_mm": [round(1000 * e, 3) for e in replica_err],
        "table_v": _table_v(sent, h.segments if h else []),
        "commands": [[r["seq"], r["label"], r["status"], round(r["end"] - r["start"], 2) if r["end"] is not None else None,
                      r["reason"]] for _, r in sorted(report.log.items())],
        "rings_at_end": report.rings_at_end,
        "pegs_reported_at_end": sum(o.category == "peg" for o in station.feedback.objects) if station.feedback else 0,
        "link_up": operator_link,
        "link_down": report.link,
        "frames_processed": report.frames_processed,
        "vision_latency_s": report.vision_latency_s,
        "vision_reused_share": report.vision_reused_share,
        "truth_probe": report.truth_probe,
    }
    return TrialResult(mode="asap", delay_s=cfg.delay_s, seed=seed, subject=subject.name, success=success,
                       completion_time_s=completion, seated=report.seated, world_s=report.world_s,
                       wall_s=time.perf_counter() - wall0, bytes_up=bytes_up, bytes_down=report.bytes_sent,
                       active_s=end_s - first, rgbd_frame_bytes=report.rgbd_frame_bytes, failure=failure,
                       details=details)


def run_asap_trial(world, vision, cfg: LoopConfig, *, seed: int, subject: Subject, replica: Replica | None = None,
                   on_frame=None, progress=None, display=None, display_hz: float = 5.0) -> tuple[TrialResult, dict]:
    """One trial; (result, artefacts: the station, robot side and link, for recording).

    ``on_frame(frame, observation)`` sees every remote frame the robot processes;
    ``display(now, station)`` is called ``display_hz`` times a second once the operator works."""
    wall0 = time.perf_counter()
    link_rng, human_rng, rec_rng, key = trial_rngs(seed)
    try:
        end = prepare_robot(world, vision, cfg, seed=seed, on_frame=on_frame)
    except (CalibrationError, VisionError) as exc:
        return failed_result(cfg, seed=seed, subject=subject, failure="calibration", detail={"error": str(exc)},
                             seated=seated_on_targets(world)[0], world_s=world.time, wall0=wall0,
                             rgbd_frame_bytes=0), {}
    rt, robot = end.rt, end.robot
    t_start = world.time
    link = SimulatedLink(OperatorSession(key), RobotSession(key), cfg.link_model(t_start), link_rng, start=t_start)
    own_replica = replica is None
    replica = replica or Replica()
    station = make_station(cfg, subject, replica, elevation=world.world.limits.elevation, human_rng=human_rng,
                           rec_rng=rec_rng, send_surgeme=link.send_surgeme, send_reset=link.send_reset)
    replica_err: list[float] = []

    def score_replica(now: float, reason: str) -> None:           # scoring only
        replica_err.extend(station.positions_error(rings_in_robot_frame(world)).tolist())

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
        return failed_result(cfg, seed=seed, subject=subject, failure="replica",
                             detail={"error": station.last_error or "no feedback reached the operator",
                                     "calibration_rms_mm": end.calib.get("residual_rms_mm")},
                             seated=seated_on_targets(world)[0], world_s=world.time, wall0=wall0,
                             rgbd_frame_bytes=end.frame_bytes["n"]), {}
    result = trial_result(cfg, seed=seed, subject=subject, station=station, report=end.report(link.robot),
                          operator_link=link.operator.stats.as_dict(),
                          bytes_up=int(sum(link.operator.stats.bytes_sent.values())), t_start=t_start,
                          end_s=world.time, wall0=wall0, replica_err=replica_err)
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
