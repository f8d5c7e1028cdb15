"""Calibration in the loop: the board plane from depth, T_base_cam from the tool tip seen at N
stations. Never from the world's ground truth (that is read only to report the error).

The robot moves tool 0's jaw pivot through a grid of stations around its start position (base
frame, from its own kinematics), the vision measures the pivot in the camera frame at each
(every tool sighting that does not stay put while the tool moves), and a rigid registration of
the stations and sightings that agree (RANSAC, trimmed least squares, then a refinement that
weighs each sighting's error up the tool's shaft less) gives T_base_cam.
The arm's constant actuation bias is
absorbed into it: calibrating the arm as it really moves is what takes a cable-driven arm from
millimetres of error to sub-millimetre (LOOP-ANCHORS: 2.96 -> 0.65 mm).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from calibration.registration import RegistrationError, refine_anisotropic, register_candidates
from pipeline.geometry import shaft_direction
from pipeline.robot.executor import ExecutorConfig

MAX_RESIDUAL_M = 0.002     # an RMS above this means mis-detected tips, not a usable calibration
# The hand-eye grid's half-width is the calibration's lever arm: the rings lie up to ~12 cm
# from tool 0's start (the poles span +-9 cm), and a rotation error fitted over a small grid
# grows with the distance from it. 7 cm instead of 5 (nineteenth session; dev worlds
# 38880-38893, the calibrated frame at the true rings against the frame commands go to): p95
# 1.9 -> 1.5 mm, mean 0.87 -> 0.70; held out, fresh seeds 9541-9556: p95 1.62 -> 0.97 mm, mean
# 0.71 -> 0.69 (`python benchmarks/bench_tool_pivot.py --seeds 9541-9556 --spans 0.05,0.07`).
STATION_SPAN_M = 0.07
# The tool over the blood can score under the detector's threshold at whole columns of the
# grid (world 39413, fresh run: seen at 5 of 18 stations, all in one column; T_base_cam came
# out 2.4 deg off, and the executor's model of a tool's shaft, near the camera, missed it by
# 80 px). A sweep is therefore seen down to LOW_TOOL_CONF; the registration takes the
# sightings at the detector's own threshold first, and the weaker ones too only when fewer
# than MIN_STATIONS_USED stations agree (39413: 5 -> 11 stations, 2.4 -> 1.3 deg; on worlds
# where the confident ones suffice they are left out: lower-scored sightings agree within the
# 3 mm inlier bound but are noisier, and dev worlds 9573-9580 calibrated from all of them were
# no better, rotation error mean 0.38 -> 0.41 deg at 0.1)
LOW_TOOL_CONF = 0.05
MIN_STATIONS_USED = 9
# How much a sighting's error up the tool's shaft counts in the registration, against across it
# (1: a plain rigid fit). The pivot is read from depth, and its error up the shaft is the
# largest (sd 0.62 mm against 0.18-0.26 across it on dev worlds 9581-9586) and changes across the
# grid (+0.41 mm on the row at -7 cm, -0.37 at +7 cm): the rigid fit reads that as a rotation.
# 0.1 chosen on dev worlds 9581-9588 (rotation error mean 0.43 -> 0.39 at 0.3 -> 0.35 deg);
# held out, fresh worlds 9589-9604: 0.66 -> 0.43 deg (paired -0.23, 95 % -0.40 to -0.09; 12 of
# 16 better), its share of a release 0.55 -> 0.43 mm, worst 1.42 -> 0.85 mm
# (`python benchmarks/bench_release_budget.py --seeds 9589-9604 --along-shaft-weight 1,0.1`).
ALONG_SHAFT_WEIGHT = 0.1
SHAFT_ELEVATION = ExecutorConfig.elevation     # the tool's shaft over the board plane (the arm's)
# The board plane from the ring and pole tops of this many frames BOARD_GAP_S apart, pooled
# (VisionService.fit_board: a pole top's reading changes from frame to frame, and one frame's
# tops set the plane's tilt to ~1 deg)
BOARD_VIEWS = 5
BOARD_GAP_S = 0.25


class CalibrationError(RuntimeError):
    """The calibration in the world did not give a usable T_base_cam; the message says why."""


@dataclass(frozen=True)
class CalibrationReport:
    T_base_cam: np.ndarray
    stations: int
    used: int
    residual_rms_m: float
    residual_max_m: float

    def to_dict(self) -> dict:
        return {"stations": self.stations, "used": self.used, "residual_rms_mm": 1000 * self.residual_rms_m,
                "residual_max_mm": 1000 * self.residual_max_m}


def station_grid(home: np.ndarray, up: np.ndarray | None = None, *, span: float = STATION_SPAN_M,
                 depths: tuple[float, ...] = (0.0, 0.02)) -> list[np.ndarray]:
    """3 x 3 x len(depths) stations (base frame) around ``home``, ``span`` (m) to each side,
    below it by ``depths``."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    out = []
    for dx, dy, dz in itertools.product((-span, 0.0, span), (-span, 0.0, span), depths):
        out.append(np.asarray(home, float) + np.array([dx, dy, 0.0]) - up * dz)
    return out


def calibrate_in_world(world, vision, *, tool: int = 0, stations: list[np.ndarray] | None = None,
                       span: float = STATION_SPAN_M, settle_s: float = 0.3, attempts: int = 3,
                       along_shaft_weight: float = ALONG_SHAFT_WEIGHT, board_views: int = BOARD_VIEWS) -> CalibrationReport:
    """Fit the board plane, then T_base_cam; sets both on ``vision``.

    ``world`` is used as the robot sees it: ``command``/``tool_reading`` (its arm) and
    ``render`` (its camera). Each step is tried up to ``attempts`` times (the blood moves: a
    frame with too few dry ring tops, or a sweep with mis-detected tips, is followed by another
    a second later); the last failure is raised. ``along_shaft_weight``: the registration's
    weight of a sighting's error up the shaft (``ALONG_SHAFT_WEIGHT``); ``board_views``: the
    frames whose ring and pole tops are pooled for the board plane (``BOARD_VIEWS``).

    Raises:
        CalibrationError: the hand-eye sweep failed ``attempts`` times.
        VisionError: no frame of ``attempts`` gave a board plane.
    """
    from pipeline.robot.vision_service import VisionError
    other = 1 - tool
    home_other = world.tool_reading(other)[0]
    world.command(other, tip=home_other + np.array([0.0, 0.0, 0.25]))   # out of the view
    _wait(world, other)
    home = world.tool_reading(tool)[0]
    world.command(tool, tip=home + np.array([0.0, 0.0, 0.25]))
    _wait(world, tool)
    for attempt in range(attempts):
        try:
            vision.fit_board(board_frames(world, frames=board_views))
            break
        except VisionError:
            if attempt == attempts - 1:
                raise
            world.step(1.0)
    stations = stations or station_grid(home, span=span)
    for attempt in range(attempts):
        try:
            reg = _hand_eye(world, vision, tool, stations, settle_s, along_shaft_weight=along_shaft_weight)
            break
        except CalibrationError:
            if attempt == attempts - 1:
                raise
    vision.set_extrinsics(reg.T)
    world.command(tool, tip=home)
    world.command(other, tip=home_other)
    _wait(world, tool)
    _wait(world, other)
    return CalibrationReport(T_base_cam=reg.T, stations=len(stations), used=int(reg.used.sum()),
                             residual_rms_m=reg.rms_m, residual_max_m=reg.max_m)


def _hand_eye(world, vision, tool: int, stations: list[np.ndarray], settle_s: float, *,
              along_shaft_weight: float = ALONG_SHAFT_WEIGHT):
    """One sweep of ``stations``: the registration of the believed pivots to the seen ones
    (every tool sighting at each station that is not :func:`static_sightings`; the stations
    and sightings that agree: ``register_candidates``), from the confident sightings, or from
    every one down to ``LOW_TOOL_CONF`` when that makes more than the confident ones, which
    are fewer than ``MIN_STATIONS_USED``; below weight 1, refined with each sighting's error up
    the shaft (the arm's own azimuth, ``SHAFT_ELEVATION``) weighted ``along_shaft_weight``."""
    believed, shafts, sightings = [], [], []
    for p in stations:
        world.command(tool, tip=p, jaw=np.radians(10))
        _wait(world, tool)
        world.step(settle_s)
        tip, azimuth, _, _ = world.tool_reading(tool)
        believed.append(tip)
        shafts.append(shaft_direction(azimuth, SHAFT_ELEVATION))
        sightings.append(vision.tool_sightings(world.render(), conf=LOW_TOOL_CONF))
    static = static_sightings(believed, [[s.centre_px for s in seen] for seen in sightings])
    moving = [[s for s, st in zip(seen, still) if not st] for seen, still in zip(sightings, static)]
    tiers = [[[s.pivot for s in seen if s.score >= vision.detector.conf] for seen in moving],
             [[s.pivot for s in seen] for seen in moving]]
    reg, error = None, None
    for candidates in tiers:
        try:
            fit, choice = register_candidates(np.array(believed), candidates)
        except RegistrationError as exc:
            error = error or CalibrationError(f"hand-eye: {exc} ({sum(map(bool, candidates))} of {len(stations)} "
                                              "stations saw the tool)")
            continue
        if reg is None or fit.used.sum() > reg.used.sum():
            reg, pairs = fit, [(i, candidates[i][j]) for i, j in enumerate(choice) if j >= 0]
        if reg.used.sum() >= MIN_STATIONS_USED:
            break
    if reg is None:
        raise error
    if along_shaft_weight < 1.0:
        a = np.array([believed[i] for i, _ in pairs])
        b = np.array([seen for _, seen in pairs])
        T = refine_anisotropic(a, b, np.array([shafts[i] for i, _ in pairs]), along_weight=along_shaft_weight, T0=reg.T)
        res = np.linalg.norm(a - (b @ T[:3, :3].T + T[:3, 3]), axis=1)
        reg = replace(reg, T=T, rms_m=float(np.sqrt(np.mean(res ** 2))), max_m=float(res.max()))
    if reg.rms_m > MAX_RESIDUAL_M:
        raise CalibrationError(f"hand-eye residual {1000 * reg.rms_m:.1f} mm RMS over {int(reg.used.sum())} stations "
                               f"(bound {1000 * MAX_RESIDUAL_M:.0f} mm): the tool tip was mis-detected")
    return reg


def static_sightings(believed: list[np.ndarray], centres: list[list[np.ndarray]], *, px: float = 5.0,
                     apart_m: float = 0.03, repeats: int = 3) -> list[list[bool]]:
    """Which tool sightings cannot be the tool the robot moves: per station (``believed``
    pivot, base frame, m) and sighting (its image box ``centres``, px), True when a sighting
    within ``px`` of it comes at ``repeats`` or more other stations ``apart_m`` or more away
    from this one. The calibrated tool's image moves ~40 px per 3 cm there; something that
    only looks like a jaw tip stays put (seed 38723: two such detections at fixed pixels, more
    confident than the tool at half the stations: 62 mm RMS, the trial refused)."""
    believed = [np.asarray(p, float) for p in believed]
    out = []
    for i, mine in enumerate(centres):
        far = [j for j in range(len(centres)) if j != i and np.linalg.norm(believed[j] - believed[i]) >= apart_m]
        out.append([sum(any(np.linalg.norm(np.asarray(o) - np.asarray(c)) <= px for o in centres[j]) for j in far) >= repeats
                    for c in mine])
    return out


def board_frames(world, *, frames: int = BOARD_VIEWS, gap_s: float = BOARD_GAP_S) -> list:
    """``frames`` camera frames of ``world`` ``gap_s`` of world time apart (the first now)."""
    out = []
    for k in range(frames):
        if k:
            world.step(gap_s)
        out.append(world.render())
    return out


def _wait(world, tool: int, timeout_s: float = 10.0) -> None:
    end = world.time + timeout_s
    while world.time < end and not world.tool_reading(tool)[3]:
        world.step(0.02)
