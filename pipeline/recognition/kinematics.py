"""Labelled operator kinematics: the recogniser's data, recorded in the replica alone.

One trial: a simulated subject (:mod:`pipeline.operator.subjects`) performs the FLS peg
transfer in a replica world (no blood, no rendering, no robot, no link: the operator's own
side), and its master is sampled at 50 Hz with the label of the surgeme being performed.

Per frame, 14 features (float32), per arm k = 0, 1 in this order:
``x, y, z`` of the jaw pivot (m, robot base frame), the shaft's orientation as a rotation
vector ``rx, ry, rz`` (rad; the shaft at ``azimuth`` about the base z, tilted down by the
tool's elevation), and the jaw half-angle (rad). Labels: the surgeme (1-7, ``SurgemeLabel``)
or 0 between surgemes.

On disk (``write_dataset``): ``trials/NNNNN.npz`` (``t`` (T,) float64 s, ``x`` (T, 14)
float32, ``y`` (T,) int8, ``subject`` JSON, ``seed``), and ``index.json`` (format, features,
labels, per trial: file, subject, split, seed, frames, duration, completed), written last: a
folder without ``index.json`` is not a dataset.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.files import atomic_write_json
from pipeline.operator.subjects import Subject, draw_subject

FORMAT = "asap-kinematics/1"
FEATURES = tuple(f"{n}{k}" for k in (0, 1) for n in ("x", "y", "z", "rx", "ry", "rz", "jaw"))
TICK_S = 0.02


@dataclass
class KinematicsTrial:
    """One recorded trial (shapes: T frames)."""

    t: np.ndarray              # (T,) float64, s
    x: np.ndarray              # (T, 14) float32, see FEATURES
    y: np.ndarray              # (T,) int8, surgeme label (0: none)
    subject: Subject
    seed: int
    completed: bool            # the subject finished the six transfers within the cap
    segments: list = field(default_factory=list)   # (label, arm, start s, end s)


def shaft_rotvec(azimuth: np.ndarray, elevation: float) -> np.ndarray:
    """(N, 3) rotation vectors of tool shafts at ``azimuth`` (N,) rad, tilted by ``elevation`` rad.

    The rotation is R_z(azimuth) R_y(elevation): continuous in the azimuth away from the
    rotation vector's pi wrap, which the shaft's tilt keeps clear of.
    """
    az = np.asarray(azimuth, float)
    ca, sa, ce, se = np.cos(az), np.sin(az), math.cos(elevation), math.sin(elevation)
    R = np.zeros((len(az), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = ca * ce, -sa, ca * se
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sa * ce, ca, sa * se
    R[:, 2, 0], R[:, 2, 2] = -se, ce
    R[:, 2, 1] = 0.0
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = 2 * np.sin(angle)
    return np.where(s[:, None] > 1e-9, axis / np.where(s > 1e-9, s, 1)[:, None] * angle[:, None], 0.0)


def features_of(rows: list[tuple], elevation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``HumanOperator.kinematics`` rows -> (t (T,), x (T, 14) float32, y (T,) int8)."""
    a = np.asarray(rows, float)
    t = a[:, 0]
    cols = []
    for k in (0, 1):
        o = 1 + 5 * k
        cols += [a[:, o:o + 3], shaft_rotvec(a[:, o + 3], elevation), a[:, o + 4:o + 5]]
    return t, np.concatenate(cols, axis=1).astype(np.float32), a[:, -1].astype(np.int8)


def record_trial(seed: int, subject: Subject, *, cap_s: float = 300.0) -> KinematicsTrial:
    """``subject`` performs the peg transfer in a replica world laid out from ``seed``."""
    from pipeline.operator.human import HumanOperator
    from pipeline.operator.replica import Replica
    from pipeline.operator.scene import scene_of_world
    from synthetic.peg_world import LEFT_POLES, RIGHT_POLES

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x4B696E65]))     # "Kine"
    replica = Replica(seed=int(seed))
    w = replica.world
    left_start = bool(rng.random() < 0.5)
    if not left_start:
        w.reset(int(seed), turbulence=0.0, source=RIGHT_POLES)
    human = HumanOperator(subject, rng, RIGHT_POLES if left_start else LEFT_POLES)
    human.see(scene_of_world(w), 0.0)
    human.start(tuple(t.azimuth for t in w._tools))
    now = 0.0
    while not human.done and now < cap_s:
        now = round(now + TICK_S, 10)
        replica.step(TICK_S)
        human.see(scene_of_world(w), now)
        human.tick(now)
        for k in (0, 1):
            tip, az, jaw = human.command(k)
            replica.command(k, tip, az, jaw)
    w.close()
    t, x, y = features_of(human.kinematics, w.world.limits.elevation)
    segs = [(int(s.label), int(s.arm), float(s.start), float(now if s.end is None else s.end)) for s in human.segments]
    return KinematicsTrial(t=t, x=x, y=y, subject=subject, seed=int(seed), completed=bool(human.done), segments=segs)
