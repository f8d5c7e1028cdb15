"""``asap run robot``: the robot side alone, fed the surgemes of an FLS peg transfer.

Per trial: reset the world (seed + trial), calibrate in the world (board plane, hand-eye), let
the tracker confirm the objects, then transfer the six pegs from the group they start on to
the other group, each with the mid-air hand-over: S1-S3 with tool 0, S4-S5 hand it to tool 1,
S6-S7 with tool 1. The script picks every target from the vision's own estimates at the start
of each transfer (a ring at rest on the source side nearest tool 0, one whose transfer failed
left for last; the free pole on the other
side nearest tool 1, not used before; the sides split once at the start), never from the truth,
which is read only to score: a transfer succeeds when the ring sits on the commanded pole (the
pole's axis inside the ring's inner polygon, no more than 3 mm above the board) and is at rest
1 s after release, within ``cap_s`` of world time.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.files import atomic_write_json, atomic_write_text
from common.video import Mp4Writer
from common.stats import wilson_interval
from pipeline.link import messages as m
from pipeline.robot.calibrate import CalibrationError, calibrate_in_world
from pipeline.robot.vision_service import VisionError
from pipeline.robot.executor import ACTIVITIES, Executor
from pipeline.robot.runtime import RobotRuntime

FAILURE_CLASSES = ("missed_grasp", "dropped", "misplaced", "lost_track", "refused", "timeout", "calibration")


@dataclass
class TransferRecord:
    trial: int
    index: int
    success: bool
    time_s: float
    failure: str = ""
    surgemes: list = field(default_factory=list)      # (label, status, duration, recoveries, reason)
    recovered: bool = False
    target_pole_world: int = -1
    # diagnosis, per release over a pole, from the world's truth at that instant (mm, world x-y):
    # the errors of the robot's pole and ring estimates, and the true ring centre minus the true
    # pole axis (TruthProbe)
    releases: list = field(default_factory=list)      # {pole, ring, miss: [dx, dy]}
    # per hand-over, when the partner's jaws closed: do they hold the ring, and where the grip
    # point lay in the ring's frame (mm; the wall spans apothems 4.3-9.5 mm of a hexagon, 4-6.9 of a triangle)
    handovers: list = field(default_factory=list)     # {held, grip_local}
    lifts: list = field(default_factory=list)         # per lift's hold check: is the ring in the jaws (truth)
    # per closing on a ring at rest: {held, grip_local (mm, the nearest ring's frame), shape, shape_seen,
    # centre_err_mm (x-y), yaw_err_deg (under the ring's symmetry)} of the pose the grasp was planned on
    grasps: list = field(default_factory=list)
    # world s of the transfer by activity (executor.ACTIVITIES; "other": the script's own waits
    # for a view of the rings and poles, and the tools' reset after the transfer)
    time_budget: dict = field(default_factory=dict)


@dataclass
class ProbeLog:
    """What a :class:`TruthProbe` records, for a harness without transfer records (the loop's
    trials): the same four lists as :class:`TransferRecord`'s, over a whole trial."""

    releases: list = field(default_factory=list)
    handovers: list = field(default_factory=list)
    lifts: list = field(default_factory=list)
    grasps: list = field(default_factory=list)


def _board_sides(vision) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """(centre (2,), axis (2,), source side) splitting the FLS board's two groups of six poles
    along the pole cloud's long axis (base x-y); the source side (``(xy - centre) @ axis > 0``
    or not) is the one with more rings on it. None with fewer than 2 poles seen."""
    poles = vision.usable_poses("pole")
    if len(poles) < 2:
        return None
    xy = np.array([p.position[:2] for p in poles])
    centre = xy.mean(axis=0)
    axis = np.linalg.svd(xy - centre)[2][0]
    pegs = np.array([s.position[:2] for s in vision.usable_poses("peg")]).reshape(-1, 2)
    ahead = int(((pegs - centre) @ axis > 0).sum())
    return centre, axis, ahead >= len(pegs) - ahead


def _on_side(p: np.ndarray, sides, source: bool) -> bool:
    centre, axis, src = sides
    return bool(((np.asarray(p)[:2] - centre) @ axis > 0) == (src if source else not src))


def _true_pole(world, p_base: np.ndarray) -> int:
    """The world's pole nearest a base-frame point (scoring only)."""
    from synthetic import mjcf

    xy = world.base_to_world(p_base)[:2]
    return int(np.argmin(np.linalg.norm(mjcf.pole_positions(world.config) - xy, axis=1)))


def _held_ring(world, tool: int):
    """The world's truth (``PegTruth``) of the ring ``tool`` holds, or None (diagnosis only)."""
    return next((p for p in world.truth() if tool in p.held_by), None)


class TruthProbe:
    """Records the truth at the executor's events (``Executor.on_event``) into the current
    transfer's record: at each grasp, whether the jaws closed on the wall and where they gripped
    in the nearest ring's frame; at each lift check, whether the ring is in the jaws; at each hand-over,
    whether the partner's jaws hold it and where they grip; at each release over a pole, where
    the ring really was against the pole, and why.

    The robot's estimates are compared with the truth as its calibration sees it: the hand-eye
    calibration absorbs the arm's actuation bias, so a base-frame estimate ``p`` means the world
    point ``base_to_world(p) + bias``. The release misses by (pole error - ring error) plus what
    the release itself does."""

    def __init__(self, world, record=None) -> None:
        self.world = world
        self.record = record    # where to record: a TransferRecord or a ProbeLog (None: nowhere)

    def _error_mm(self, p_base: np.ndarray, truth_world: np.ndarray) -> list[float]:
        e = self.world.base_to_world(p_base) + self.world.bias_world - truth_world
        return [round(1000 * float(v), 2) for v in e[:2]]

    def __call__(self, name: str, fields: dict) -> None:
        if self.record is not None:
            getattr(self, f"_{name}")(fields)

    def _local_mm(self, ring, p_world: np.ndarray) -> list[float]:
        T = ring.T_world_peg
        return [round(1000 * float(v), 2) for v in T[:3, :3].T @ (p_world - T[:3, 3])]

    def _grasp(self, fields: dict) -> None:
        from pipeline.geometry import RING_GEOMETRY
        from vision.prism_fit import yaw_error

        tool = fields["tool"]
        g = self.world.grip_point(tool)
        ring = min(self.world.truth(), key=lambda p: float(np.linalg.norm(p.T_world_peg[:3, 3] - g)))
        rec = {"held": tool in ring.held_by, "grip_local": self._local_mm(ring, g),
               "shape": ring.shape, "shape_seen": fields.get("shape")}
        if "centre" in fields:      # the pose the grasp was planned on, against the truth
            rec["centre_err_mm"] = self._error_mm(fields["centre"], ring.T_world_peg[:3, 3])
            if fields.get("shape") == ring.shape:      # a triangle seen on a hexagon has no yaw error to speak of
                R_world = self.world.T_world_base[:3, :3] @ fields["R"]
                seen, true = (math.atan2(R[1, 0], R[0, 0]) for R in (R_world, ring.T_world_peg[:3, :3]))
                rec["yaw_err_deg"] = round(math.degrees(yaw_error(seen, true, RING_GEOMETRY[ring.shape][0])), 1)
        self.record.grasps.append(rec)

    def _lift(self, fields: dict) -> None:
        self.record.lifts.append(_held_ring(self.world, fields["tool"]) is not None)

    def _handover(self, fields: dict) -> None:
        holder, partner = fields["tool"], fields["partner"]
        ring = _held_ring(self.world, holder)
        if ring is None:                    # the holder had lost it already
            self.record.handovers.append({"held": False, "grip_local": None})
            return
        self.record.handovers.append({"held": partner in ring.held_by,
                                      "grip_local": self._local_mm(ring, self.world.grip_point(partner))})

    def _release(self, fields: dict) -> None:
        from synthetic import mjcf

        held = _held_ring(self.world, fields["tool"])
        if held is None:
            return
        ring = held.T_world_peg[:3, 3]
        pole = np.array([*mjcf.pole_positions(self.world.config)[_true_pole(self.world, fields["pole"])], ring[2]])
        self.record.releases.append({"pole": self._error_mm(fields["pole"], pole),
                                     "ring": self._error_mm(fields["ring"], ring),
                                     "miss": [round(1000 * float(v), 2) for v in (ring - pole)[:2]]})


def calibrate_for_trial(world, vision) -> dict:
    """Calibrate the robot in ``world`` (board plane, hand-eye); the calibration's record.

    A ground-truth vision (``--truth-poses``, diagnosis) calibrates from the truth instead.

    Raises:
        CalibrationError, VisionError: the robot cannot calibrate (it then refuses to work).
    """
    if hasattr(vision, "calibrate_from_truth"):          # diagnosis: perfect perception
        vision.calibrate_from_truth()
        return {"stations": 0, "used": 0, "residual_rms_mm": 0.0, "residual_max_mm": 0.0, "truth": True}
    return calibrate_in_world(world, vision).to_dict()


def place_pole_layout(world, vision) -> dict:
    """Fit the FLS board's pole layout (its design, ``synthetic.mjcf.pole_positions``: a
    standard object, like the rings' dimensions) to the poles the vision sees now."""
    from synthetic import mjcf

    return vision.fit_pole_layout(mjcf.pole_positions(world.config))


def run_trial(world, vision, *, trial: int, seed: int, turbulence: float, cap_s: float = 30.0,
              latency_s: float | None = None, on_frame=None, transfers: int = 6) -> tuple[list[TransferRecord], dict]:
    """One trial of ``transfers`` transfers; (records, trial info)."""
    world.reset(seed, turbulence=turbulence)
    vision.reset()
    try:
        calib = calibrate_for_trial(world, vision)
    except (CalibrationError, VisionError) as exc:
        # the robot refuses to work uncalibrated: every transfer of the trial fails, said so
        info = {"trial": trial, "seed": seed, "turbulence": turbulence, "calibration": {"error": str(exc),
                "residual_rms_mm": None}, "wall_s": 0.0, "world_s": world.time, "frames_processed": 0,
                "frames_dropped": 0, "vision_latency_s": 0.0, "vision_compute_s": None, "vision_reused_share": None}
        return [TransferRecord(trial=trial, index=k, success=False, time_s=0.0, failure="calibration")
                for k in range(transfers)], info
    rt = RobotRuntime(world, vision, latency_s=latency_s, on_frame=on_frame)
    ex = Executor(world, rt, vision)
    probe = TruthProbe(world)
    ex.on_event = probe
    rt.advance(3.0)                                     # the tracker confirms every object
    layout = place_pole_layout(world, vision)
    sides = _board_sides(vision)         # once, at the start: which group the rings leave
    info = {"trial": trial, "seed": seed, "turbulence": turbulence, "calibration": calib, "pole_layout": layout}
    records: list[TransferRecord] = []
    seq = 0
    used_targets: list[np.ndarray] = []
    failed_at: list[np.ndarray] = []    # where the rings of failed transfers lay when picked
    wall0 = time.perf_counter()
    for k in range(transfers):
        t0 = world.time
        rec = TransferRecord(trial=trial, index=k, success=False, time_s=0.0)
        probe.record = rec
        rt.wait_for_view(newer_than=world.time - 0.5)
        tip0, tip1 = world.tool_reading(0)[0], world.tool_reading(1)[0]
        src_pegs, dst = [], []
        for _ in range(4):              # a ring or pole under turbulent blood may miss a frame
            if sides is not None:
                src_pegs = [s for s in vision.usable_poses("peg") if _on_side(s.position, sides, True)
                            and vision.resting(s) is not None and vision.graspable(s)]
                dst = [p for p in vision.free_poles() if _on_side(p.position, sides, False)
                       and all(np.linalg.norm(p.position[:2] - q[:2]) > 0.01 for q in used_targets)]
            if src_pegs and dst:
                break
            rt.wait_for_view(newer_than=world.time)
            sides = sides or _board_sides(vision)
        if not src_pegs or not dst:
            rec.failure = "lost_track"
            rec.time_s = world.time - t0
            records.append(rec)
            continue
        # a ring whose transfer failed is left for last (as the loop's simulated surgeon does,
        # pipeline/operator/human.py): one ring the robot cannot take (seed 38672: a triangle
        # read as a hexagon in every view) cost every remaining transfer of its trial
        peg = min(src_pegs, key=lambda s: (_failures_near(s.position, failed_at),
                                           float(np.linalg.norm(s.position[:2] - tip0[:2]))))
        pole_target = min(dst, key=lambda p: float(np.linalg.norm(p.position[:2] - tip1[:2]))).position.copy()
        plan = [(m.SurgemeLabel.APPROACH_PEG, 0, peg.position), (m.SurgemeLabel.ALIGN_GRASP, 0, peg.position),
                (m.SurgemeLabel.LIFT, 0, peg.position), (m.SurgemeLabel.BRING_TOGETHER, 0, peg.position),
                (m.SurgemeLabel.TRANSFER, 0, peg.position), (m.SurgemeLabel.APPROACH_POLE, 1, pole_target),
                (m.SurgemeLabel.DROP, 1, pole_target)]
        failed = False
        for label, arm, target in plan:
            seq += 1
            s = m.Surgeme(seq=seq, label=label, confidence=0.9, sent_at=world.time,
                          params=m.SurgemeParams(target=tuple(float(v) for v in target), arm=arm))
            out = ex.execute(s)
            rec.surgemes.append((label.short, out.status.name, round(out.duration, 3), out.recoveries, out.reason))
            for a, v in out.spent.items():
                rec.time_budget[a] = round(rec.time_budget.get(a, 0.0) + v, 3)
            rec.recovered |= out.recoveries > 0 and out.status is m.Outcome.SUCCESS
            if out.status is not m.Outcome.SUCCESS:
                rec.failure, failed = out.failure or "refused", True
                break
            if world.time - t0 > cap_s:
                rec.failure, failed = "timeout", True
                break
        _reset_tools(world, rt, ex)
        rec.time_s = world.time - t0
        rec.time_budget["other"] = round(rec.time_s - sum(rec.time_budget.get(a, 0.0) for a in ACTIVITIES), 3)
        rec.target_pole_world = _true_pole(world, pole_target)
        truth = world.truth()
        seated = [p for p in truth if p.pole == rec.target_pole_world and p.speed < 0.01]
        rec.success = bool(seated) and not failed
        if not failed and not seated:
            rec.failure = "misplaced"
        used_targets.append(pole_target)
        if not rec.success:
            failed_at.append(peg.position.copy())
        records.append(rec)
    info["wall_s"] = time.perf_counter() - wall0
    info["world_s"] = world.time
    info["frames_processed"] = rt.stats.frames_processed
    info["frames_dropped"] = rt.stats.frames_dropped
    info["vision_latency_s"] = float(np.mean(rt.stats.latencies_s)) if rt.stats.latencies_s else 0.0
    info["vision_compute_s"] = rt.stats.vision_compute_s
    info["vision_reused_share"] = rt.stats.reused_share
    return records, info


def _failures_near(p: np.ndarray, failed_at: list[np.ndarray], radius_m: float = 0.015) -> int:
    """How many failed transfers picked a ring within ``radius_m`` (x-y) of ``p``."""
    return sum(float(np.linalg.norm(np.asarray(p)[:2] - q[:2])) < radius_m for q in failed_at)


def _reset_tools(world, rt, ex) -> None:
    """After a transfer (or a failure): open both jaws and forget what is held and planned.
    Waits until both jaws are open (at most 1 s), no longer than that: after a successful
    transfer they are open already (a fixed 0.3 s wait was the script's, not the robot's,
    time), and a tool the executor parked may still be on its way (``Executor._park``)."""
    open_rad = ex.cfg.jaw_open
    for t in (0, 1):
        world.command(t, jaw=open_rad)
    ex.forget()
    end = world.time + 1.0
    while world.time < end and not all(abs(world.tool_reading(t)[2] - open_rad) < 1e-3 for t in (0, 1)):
        rt.advance(rt.tick_s)


def _quantiles(values: list[float]) -> dict | None:
    """{n, median, p90, max} of ``values`` (mm), None if empty."""
    if not values:
        return None
    v = np.asarray(values, float)
    return {"n": int(len(v)), "median": round(float(np.median(v)), 2), "p90": round(float(np.percentile(v, 90)), 2),
            "max": round(float(v.max()), 2)}


def _norms(records: list[TransferRecord], key: str) -> dict | None:
    """Quantiles of the x-y norms (mm) of every release's ``key`` vector in ``records``."""
    return _quantiles([math.hypot(*x[key]) for r in records for x in r.releases])


def summarise(records: list[TransferRecord], infos: list[dict], *, seed: int, turbulence: float) -> dict:
    n = len(records)
    ok = [r for r in records if r.success]
    failures = {c: sum(r.failure == c for r in records if not r.success) for c in FAILURE_CLASSES}
    lo, hi = wilson_interval(len(ok), n)
    first_fail = [r for r in records if any(x[3] > 0 for x in r.surgemes) or not r.success]
    return {"transfers": n, "success_rate": len(ok) / n if n else 0.0, "success_ci95": [lo, hi],
            "time_per_transfer_s": float(np.mean([r.time_s for r in ok])) if ok else None,
            "time_per_transfer_all_s": float(np.mean([r.time_s for r in records])) if records else None,
            # where a successful transfer's time goes (mean world s per activity; they sum to the mean time)
            "time_budget_s": {a: round(float(np.mean([r.time_budget.get(a, 0.0) for r in ok])), 3)
                              for a in (*ACTIVITIES, "other")} if ok else None,
            "failures": failures, "recovered": sum(r.recovered for r in ok),
            "first_attempt_failures": len(first_fail),
            "seed": seed, "turbulence": turbulence, "trials": len(infos),
            "world_s": float(sum(i["world_s"] for i in infos)), "wall_s": float(sum(i["wall_s"] for i in infos)),
            "speed_x_real_time": float(sum(i["world_s"] for i in infos) / max(sum(i["wall_s"] for i in infos), 1e-9)),
            "release_miss_mm": _norms(records, "miss"), "release_pole_error_mm": _norms(records, "pole"),
            "release_ring_error_mm": _norms(records, "ring"),
            "release_miss_of_misplaced_mm": _norms([r for r in records if r.failure == "misplaced"], "miss"),
            "handovers_held": [sum(h["held"] for r in records for h in r.handovers), sum(len(r.handovers) for r in records)],
            "lifts_held": [sum(sum(r.lifts) for r in records), sum(len(r.lifts) for r in records)],
            "grasps_held": [sum(g["held"] for r in records for g in r.grasps), sum(len(r.grasps) for r in records)],
            "grasp_centre_error_mm": _quantiles([math.hypot(*g["centre_err_mm"]) for r in records for g in r.grasps
                                                 if "centre_err_mm" in g]),
            "grasp_yaw_error_deg": _quantiles([g["yaw_err_deg"] for r in records for g in r.grasps if "yaw_err_deg" in g]),
            "calibration_rms_mm": [i["calibration"].get("residual_rms_mm") for i in infos],
            "vision_latency_s": float(np.mean([i["vision_latency_s"] for i in infos])) if infos else 0.0,
            "vision_compute_s": _mean_or_none([i.get("vision_compute_s") for i in infos])}


def _mean_or_none(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


class VideoRecorder:
    """Processed frames with the tracked boxes drawn, to an MP4 (``common.video.Mp4Writer``).
    ``obs`` may be None (a frame nobody tracked: drawn as it is)."""

    def __init__(self, path: Path, fps: float = 5.0, *, label: str = "t") -> None:
        self.path, self.label = Path(path), label
        self._writer = Mp4Writer(self.path, fps)

    def __call__(self, frame, obs) -> None:
        import cv2

        img = frame.rgb[:, :, ::-1].copy()
        colours = {0: (60, 220, 60), 1: (220, 160, 40), 2: (40, 200, 240)}
        for row in (obs.tracks if obs is not None else ()):
            x1, y1, x2, y2, tid, _, cls = row[:7]
            c = colours.get(int(cls), (255, 255, 255))
            cv2.rectangle(img, (int(x1), int(y1)), (int(x2), int(y2)), c, 1)
            cv2.putText(img, str(int(tid)), (int(x1), int(y1) - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, c, 1)
        cv2.putText(img, f"{self.label}={frame.timestamp:6.2f}s", (8, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1)
        self._writer.write(img)

    def close(self) -> None:
        self._writer.close()


def write_outputs(out: Path, records: list[TransferRecord], infos: list[dict], summary: dict, command: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "transfers.jsonl", "".join(json.dumps(asdict(r)) + "\n" for r in records))
    atomic_write_json(out / "trials.json", infos)
    lines = ["# asap run robot", "", f"Command: `{command}`", "",
             f"- transfers: {summary['transfers']}, success rate {summary['success_rate']:.3f} "
             f"(95 % CI {summary['success_ci95'][0]:.3f}-{summary['success_ci95'][1]:.3f})",
             f"- time per successful transfer: {summary['time_per_transfer_s']} s of world time"
             + (", of which " + ", ".join(f"{a} {v:.2f} s" for a, v in summary["time_budget_s"].items())
                if summary.get("time_budget_s") else ""),
             f"- failures: {summary['failures']}",
             f"- recovered by re-grasp/re-drop: {summary['recovered']} of {summary['first_attempt_failures']} "
             "transfers with a first-attempt failure",
             f"- releases over a pole, true ring centre to true pole axis (mm): {summary['release_miss_mm']}; "
             f"of the misplaced transfers: {summary['release_miss_of_misplaced_mm']}; error of the robot's pole "
             f"estimate {summary['release_pole_error_mm']}, of its held-ring estimate {summary['release_ring_error_mm']}",
             f"- hand-overs where the partner's closed jaws held the ring (truth): {summary['handovers_held'][0]} of "
             f"{summary['handovers_held'][1]}; lift checks with the ring in the jaws (truth): "
             f"{summary['lifts_held'][0]} of {summary['lifts_held'][1]}; grasps that closed on the wall: "
             f"{summary['grasps_held'][0]} of {summary['grasps_held'][1]}; error of the ring pose each grasp was "
             f"planned on: centre (mm) {summary['grasp_centre_error_mm']}, yaw (deg) {summary['grasp_yaw_error_deg']}",
             f"- speed: {summary['speed_x_real_time']:.2f}x real time (world s per wall s); vision latency "
             f"{summary['vision_latency_s']:.2f} s per frame"
             + (f" (its measured compute here: {summary['vision_compute_s']:.2f} s per frame)"
                if summary.get("vision_compute_s") is not None else ""), "",
             "| trial | transfer | success | time s | failure | surgemes (label status duration recoveries) |",
             "|---|---|---|---|---|---|"]
    for r in records:
        sm = "; ".join(f"{a} {b} {c:.1f}s" + (f" r{d}" if d else "") for a, b, c, d, _ in r.surgemes)
        lines.append(f"| {r.trial} | {r.index} | {'yes' if r.success else 'no'} | {r.time_s:.1f} | {r.failure} | {sm} |")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    atomic_write_json(out / "summary.json", summary)
