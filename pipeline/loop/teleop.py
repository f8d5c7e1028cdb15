"""The teleoperation baseline: the same robot world driven by a person through delayed video.

No surgemes, no robot autonomy, no robot vision: the simulated teleoperator
(:class:`~pipeline.operator.human.HumanOperator`, the same person model as the ASAP surgeon)
watches the remote camera's video and moves the master; its hand poses go to the robot's
tools as motion commands at ``command_hz`` (50 Hz). Both directions pass the same emulated
network as the ASAP link (one-way delay each way, jitter, datagram loss, outages):

- **video down**: every 1 / ``video_hz`` of world time the remote camera's frame is rendered
  (blood, turbulence, depth-sensor model) and encoded as a video link would carry it (JPEG-90
  RGB + 16-bit PNG depth; the bytes are counted); it reaches the person after the path's delay,
  or never when lost. What the person reads off the frame is the scene at the frame's capture
  (rings, poles, tools, jaws, what is held, with a 0.3 mm reading error per position: about
  a pixel at the board), since a simulated human's eyes are not our detector;
- **commands up**: ``<I d 2x(3f f f)>`` datagrams (seq, send time, per tool pivot, azimuth,
  jaw; 52 bytes), applied in order of arrival, older ones dropped (keep-last).

The person adapts to the lag it observes in the video (its own hand moved, when did the tool
move in the picture?), never to the configured delay: with no lag it homes in continuously
(crossover model), beyond its own reaction time it switches to move-and-wait (Ferrell).
"""

from __future__ import annotations

import heapq
import itertools
import struct
import time

import numpy as np

from pipeline.link.emulator import Impairment
from pipeline.loop.trial import LoopConfig, TrialResult, encoded_rgbd_bytes, rings_at_end, seated_on_targets
from pipeline.operator.human import HumanOperator
from pipeline.operator.scene import scene_of_world
from pipeline.operator.subjects import Subject

COMMAND = struct.Struct("<Id" + "3fff" * 2)
READING_NOISE_M = 0.0003


def run_teleop_trial(world, cfg: LoopConfig, *, seed: int, subject: Subject, on_frame=None,
                     progress=None) -> tuple[TrialResult, dict]:
    """One teleoperated trial; (result, artefacts)."""
    wall0 = time.perf_counter()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x54454C45]))   # "TELE"
    up_rng, down_rng, human_rng, eye_rng = rng.spawn(4)
    world.reset(seed, turbulence=cfg.turbulence)
    t_start = world.time
    model = cfg.link_model(t_start)
    up, down = Impairment(model.up, up_rng), Impairment(model.down, down_rng)
    _, targets = seated_on_targets(world)
    human = HumanOperator(subject, human_rng, targets, goal=cfg.transfers)
    heap: list = []
    order = itertools.count()
    tick = 1.0 / cfg.command_hz
    next_video, next_cmd, cmd_seq = t_start, t_start, 0
    last_applied = 0
    bytes_up = bytes_down = frames = frame_bytes = 0
    seated_at = None
    started = False
    while True:
        now = world.time
        first = human.first_motion
        if first is not None and now - first > cfg.cap_s:
            break
        if human.done:
            break
        blocked = model.in_outage(now - t_start)
        if now + 1e-9 >= next_video:                    # the remote camera: render, encode, send
            frame = world.render()
            size = encoded_rgbd_bytes(frame)
            frame_bytes = frame_bytes or size
            frames += 1
            scene = scene_of_world(world, noise_m=READING_NOISE_M, rng=eye_rng)
            for t in down.datagram(now, blocked=blocked):
                heapq.heappush(heap, (t, next(order), "video", scene, size))
            if on_frame is not None:
                on_frame(frame, None)
            next_video += 1.0 / cfg.video_hz
        while heap and heap[0][0] <= now + 1e-9:       # arrivals at either end
            _, _, kind, payload, size = heapq.heappop(heap)
            if kind == "video":
                human.see(payload, now)
                bytes_down += size
                if not started:
                    human.start((world._tools[0].azimuth, world._tools[1].azimuth))
                    started = True
            elif payload[0] > last_applied:
                last_applied = payload[0]
                for k, (tip, az, jaw) in enumerate(payload[1]):
                    world.command(k, tip=tip, azimuth=az, jaw=float(np.clip(jaw, 0.0, np.radians(45))))
                bytes_up += size
        if started:
            human.tick(now)
            if now + 1e-9 >= next_cmd:                  # the master's sample goes up
                cmd_seq += 1
                poses = [human.command(k) for k in (0, 1)]
                for t in up.datagram(now, blocked=blocked):
                    heapq.heappush(heap, (t, next(order), "command", (cmd_seq, poses), COMMAND.size))
                next_cmd += tick
        world.step(tick)
        if seated_at is None and int(round(world.time / tick)) % 25 == 0 and seated_on_targets(world)[0] >= cfg.transfers:
            seated_at = world.time
        if progress is not None:
            progress(world.time - t_start)
    first = human.first_motion if human.first_motion is not None else t_start
    seated, _ = seated_on_targets(world)
    # the robot-side definition (the issue's): every ring on a target pole when the trial ends,
    # whether or not the person has seen the last one land yet (the cap can come in between)
    success = seated >= cfg.transfers
    if success and seated_at is None:
        # the last ring came to rest after the last 25-tick check: the end of the trial bounds
        # it, at most 0.5 s late
        seated_at = world.time
    completion = (seated_at - first) if success and seated_at is not None else None
    active = world.time - first
    hs = human.stats
    details = {"frames_rendered": frames, "video_hz": cfg.video_hz, "command_hz": cfg.command_hz,
               "observed_lag_s": float(np.median(hs.lag_samples)) if hs.lag_samples else None,
               "homing": dict(hs.modes), "submovements": hs.submovements, "corrections": hs.corrections,
               "regrasps": hs.regrasps, "redrops": hs.redrops, "operator_done_s": None,
               "rings_at_end": rings_at_end(world)}
    failure = "" if success else ("timeout" if not human.done else f"{cfg.transfers - seated} rings not on target poles")
    result = TrialResult(mode="teleop", delay_s=cfg.delay_s, seed=seed, subject=subject.name, success=success,
                         completion_time_s=completion, seated=seated, world_s=world.time,
                         wall_s=time.perf_counter() - wall0, bytes_up=bytes_up, bytes_down=bytes_down,
                         active_s=active, rgbd_frame_bytes=frame_bytes, failure=failure, details=details)
    return result, {"human": human}
