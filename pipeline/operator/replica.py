"""The operator's replica: the same MuJoCo peg world, without blood, built from the robot's feedback.

The surgeon works in this local copy of the remote scene with no delay. It is the robot's
world class (:class:`~synthetic.peg_world.PegWorld`: the same board, rings, physics and grasp
rule) with the robot-only imperfections switched off: no actuation bias (the tools are the
master's hands) and fast tool limits (a hand is not a cable-driven arm).

Its objects come from the robot's reports, never from the remote world's truth:

- the board is registered to the poles the robot reports (their nominal layout fitted to the
  reported centres, rigid, trimmed: ``calibration.registration.register_points``), which puts
  the replica's world frame where the robot's base frame says the board is;
- each reported ring is placed at its reported position and yaw with the reported shape: flat
  on the board, or, nearer a pole than a ring lying beside it can be (``geometry.nearest_off_pole``:
  9.4 mm for a triangle, 12.0 for a hexagon) less ``SEAT_POSE_MARGIN_M`` for the pose's error
  (the executor's rule for "seated"), around that pole at the reported offset from its axis,
  capped at what the hole leaves (a seated ring is off its pole's axis by up to ~1.8 mm;
  placing every seated ring on the axis made that offset replica error, fifteenth session).
  Until the thirty-ninth session only within 4 mm: a ring reported 4.1 mm off its pole (world
  39925, ring 5 under the blood) was placed flat, standing in the pole, and scored so at the sync;
  a ring the robot did not report keeps its place in the replica (the operator's memory) if
  the remote view has shown a ring there since the last sync (:meth:`Replica.observe`: the
  robot did it too, e.g. a transfer, and has lost sight of it since); otherwise it goes back
  to where the last sync put it, the last remote state known for it: what the surgeon did to
  it was not done remotely (keeping the surgeon's place left a ring where they had carried it
  before a refusal, to be grasped there and refused again: world 38900 at 5 s, nineteenth
  session). At the first sync, an unreported ring keeps its place (the task's start: a ring
  on each source pole);
- between syncs, a ring the surgeon has left alone follows the remote view
  (:meth:`Replica.follow_resting`): one that no replica tool has held since the last sync,
  resting on the board with no tool near it, is moved to where the robot reports a resting
  ring, when that report has stood ``FOLLOW_HOLD_S`` (within ``FOLLOW_AGREE_M``) more than
  ``FOLLOW_MIN_M`` and less than ``FOLLOW_MAX_M`` from it and is nearer to it than to any other
  replica ring (a held ring counted at its place of the last sync too, where the robot may not
  yet have moved it). What the robot sees of a ring nobody is working on is the remote state,
  the delay notwithstanding: a ring placed 9.5 mm off by the first sync (a track's first pose)
  and nudged to 16 mm off had the robot refuse its grasp 80 s later (world 38958, twenty-first
  session).

:meth:`Replica.sync` does the first two (the first feedback, and every reset-to-sync);
:meth:`Replica.divergence` measures how far the replica's rings are from a feedback's.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from calibration.registration import RegistrationError, register_points
from calibration.transforms import make_transform, rotation_about_z
from pipeline.geometry import PEG_HEIGHT, POLE_HEIGHT, RING_GEOMETRY, nearest_off_pole
from pipeline.link import messages as m
from synthetic import mjcf
from synthetic.peg_world import PegWorld, ToolLimits, WorldConfig

SEAT_POSE_MARGIN_M = 0.002   # a reported ring nearer a pole than nearest_off_pole less this (xy) is placed on it
SEAT_MARGIN = 0.0003         # ... its centre at most the hole's inscribed radius less the pole's and this off the axis
SHOWN_M = 0.005              # a remote ring seen this near (x-y) a replica ring's place showed a ring there
FOLLOW_MIN_M = 0.005         # an untouched resting ring this far (x-y) from its remote report is moved there ...
FOLLOW_MAX_M = 0.03          # ... unless farther than this (then the report is not that ring)
FOLLOW_HOLD_S = 1.0          # ... once the report has stood this long (feedback time) ...
FOLLOW_AGREE_M = 0.003       # ... within this (x-y) of where it was first seen
FOLLOW_TOOL_CLEAR_M = 0.025  # ... and with no replica tool's pivot this near the ring (3D)
FOLLOW_REST_DZ = 0.005       # resting: the ring centre at most this above its height lying on the board


class ReplicaError(RuntimeError):
    """The feedback cannot place the replica (too few poles reported, ...)."""


@dataclass
class SyncReport:
    poles_used: int
    pegs_placed: int
    pegs_kept: int
    registration_rms_mm: float | None


class Replica:
    """Args:
        world_config: the remote world's nominal set-up (image size, camera rate, base pose);
            bias and tool limits are replaced as described above.
    """

    def __init__(self, world_config: WorldConfig | None = None, *, seed: int = 0) -> None:
        base = world_config or WorldConfig()
        cfg = WorldConfig(width=base.width, height=base.height, physics_dt=base.physics_dt, camera_hz=base.camera_hz,
                          bias_mm=(0.0, 0.0), grip_depth=base.grip_depth, wall_tolerance=base.wall_tolerance,
                          limits=ToolLimits(max_speed=1.0, max_accel=40.0, jaw_speed=10.0, azimuth_speed=20.0,
                                            close_below=base.limits.close_below, open_above=base.limits.open_above,
                                            elevation=base.limits.elevation),
                          base_xyz=base.base_xyz, base_yaw=base.base_yaw)
        self.world = PegWorld(world=cfg)
        self.world.reset(seed, turbulence=0.0)
        self.synced = False
        self.syncs = 0
        self._synced_poses: list[np.ndarray] | None = None   # each ring's (4, 4) world pose as the last sync placed it
        self._shown: set[tuple[int, int]] = set()     # x-y cells (base frame, SHOWN_M) where feedback showed a ring since
        self._held_since_sync: set[int] = set()        # rings a replica tool has held since the last sync
        self._follow: dict[int, tuple[np.ndarray, float]] = {}   # ring -> (report x-y base, feedback stamp first seen)
        self.followed = 0                               # rings moved by follow_resting (all syncs)

    # ---------------------------------------------------------------------------- the master's side
    def command(self, tool: int, tip: np.ndarray, azimuth: float, jaw: float) -> None:
        self.world.command(tool, tip=tip, azimuth=azimuth, jaw=float(np.clip(jaw, 0.0, math.radians(45))))

    def step(self, dt: float) -> None:
        self.world.step(dt)
        self._held_since_sync.update(i for i in range(len(self.world.shapes)) if self.world.held_by(i))

    def peg_positions_base(self) -> np.ndarray:
        """(6, 3) ring centres in the base frame."""
        return np.array([self.world.world_to_base(t.T_world_peg[:3, 3]) for t in self.world.truth()])

    # ---------------------------------------------------------------------------- synchronisation
    def _register_board(self, poles: list[m.FeedbackObject]) -> tuple[int, float]:
        nominal = np.column_stack([mjcf.pole_positions(self.world.config), np.full(mjcf.N_POLES, POLE_HEIGHT / 2)])
        reported = np.array([o.position for o in poles])
        guess = np.array([self.world.base_to_world(p) for p in reported])
        pairs = []
        for i, g in enumerate(guess):
            d = np.linalg.norm(nominal[:, :2] - g[:2], axis=1)
            j = int(np.argmin(d))
            if d[j] < 0.02:
                pairs.append((j, i))
        if len(pairs) < 4:
            raise ReplicaError(f"the feedback reports {len(pairs)} poles near the board's layout; need 4 to place the board")
        a = nominal[[j for j, _ in pairs]]
        b = reported[[i for _, i in pairs]]
        try:
            reg = register_points(a, b)
        except RegistrationError as exc:
            raise ReplicaError(f"cannot place the board from the reported poles: {exc}") from None
        self.world.T_world_base = reg.T
        return int(reg.used.sum()), float(reg.rms_m) * 1000.0

    def _seat_xy(self, xy: np.ndarray, shape: str) -> np.ndarray:
        """Where a ring of ``shape`` reported at ``xy`` (replica world, m) goes: there, unless it
        is nearer a pole than a flat ring beside it can be (``nearest_off_pole`` less
        ``SEAT_POSE_MARGIN_M``: it can only be on it); then around that pole, at the reported
        offset from its axis capped at the room the hole leaves (its inscribed radius less the
        pole's and ``SEAT_MARGIN``), so that the ring never stands in the pole."""
        poles = mjcf.pole_positions(self.world.config)
        d = np.linalg.norm(poles - xy, axis=1)
        k = int(np.argmin(d))
        if d[k] >= nearest_off_pole(shape) - SEAT_POSE_MARGIN_M:
            return np.asarray(xy, float)
        sides, _, inner = RING_GEOMETRY[shape]
        room = max(inner * math.cos(math.pi / sides) - self.world.config.board.pole_radius - SEAT_MARGIN, 0.0)
        return poles[k] + (xy - poles[k]) * min(1.0, room / max(d[k], 1e-9))

    def observe(self, fb: m.Feedback) -> None:
        """Note where ``fb`` shows rings (between syncs: see the module docstring)."""
        for o in fb.objects:
            if o.category == "peg":
                self._shown.add((round(o.position[0] / SHOWN_M), round(o.position[1] / SHOWN_M)))

    def _shown_near(self, p_base: np.ndarray) -> bool:
        """Has feedback shown a ring within ~``SHOWN_M`` (x-y) of ``p_base`` since the last sync?"""
        cx, cy = round(p_base[0] / SHOWN_M), round(p_base[1] / SHOWN_M)
        return any((cx + i, cy + j) in self._shown for i in (-1, 0, 1) for j in (-1, 0, 1))

    def sync(self, fb: m.Feedback) -> SyncReport:
        """Place the board and the rings as ``fb`` reports them (see the module docstring)."""
        poles = [o for o in fb.objects if o.category == "pole"]
        pegs = [o for o in fb.objects if o.category == "peg"]
        used, rms = (0, None)
        if not self.synced:
            used, rms = self._register_board(poles)
        truth = self.world.truth()
        n = len(truth)
        shapes = [s for s in (o.shape for o in pegs) if s]
        shape = Counter(shapes).most_common(1)[0][0] if shapes else truth[0].shape
        current = np.array([t.T_world_peg for t in truth])
        # rings are matched to the reports where they are now; an unreported one goes back to
        # its last synced place unless the remote view has shown a ring where it is
        poses = [T.copy() if self._synced_poses is None or self._shown_near(self.world.world_to_base(T[:3, 3]))
                 else self._synced_poses[i].copy() for i, T in enumerate(current)]
        placed = 0
        if pegs:
            rep = np.array([self.world.base_to_world(o.position) for o in pegs])
            cost = np.linalg.norm(current[:, None, :2, 3] - rep[None, :, :2], axis=2)
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols):
                xy = self._seat_xy(rep[j][:2], shape)
                yaw_base = pegs[j].yaw if math.isfinite(pegs[j].yaw) else 0.0
                yaw = yaw_base + math.atan2(self.world.T_world_base[1, 0], self.world.T_world_base[0, 0])
                poses[i] = make_transform(rotation_about_z(yaw), np.array([xy[0], xy[1], PEG_HEIGHT / 2 + 1e-4]))
                placed += 1
        self.world.place_pegs((shape,) * n, poses)
        self._synced_poses = [T.copy() for T in poses]
        self._shown.clear()
        self._held_since_sync.clear()
        self._follow.clear()
        self.synced = True
        self.syncs += 1
        return SyncReport(poles_used=used, pegs_placed=placed, pegs_kept=n - placed, registration_rms_mm=rms)

    def follow_resting(self, fb: m.Feedback) -> list[int]:
        """Move each ring the surgeon has left alone to where ``fb`` has stood reporting it
        (see the module docstring); the indices of the rings moved."""
        if not self.synced:
            return []
        w = self.world
        rest_z = PEG_HEIGHT / 2 + FOLLOW_REST_DZ
        reports = [o for o in fb.objects if o.category == "peg"]
        rep_w = np.array([w.base_to_world(o.position) for o in reports]).reshape(-1, 3)
        resting = rep_w[:, 2] < rest_z
        truth = w.truth()
        now_xy = np.array([t.T_world_peg[:2, 3] for t in truth])
        # where each ring may be in the remote view: its place now, and a held one's synced place too
        places = [(i, now_xy[i]) for i in range(len(truth))]
        places += [(i, self._synced_poses[i][:2, 3]) for i in sorted(self._held_since_sync)]
        tools = np.array([w._tool_pose_world(t)[0] for t in w._tools])
        moved: list[int] = []
        for i, t in enumerate(truth):
            p = t.T_world_peg[:3, 3]
            if (i in self._held_since_sync or t.held_by or p[2] > rest_z or not len(rep_w)
                    or np.linalg.norm(tools - p, axis=1).min() < FOLLOW_TOOL_CLEAR_M):
                self._follow.pop(i, None)
                continue
            d = np.where(resting, np.linalg.norm(rep_w[:, :2] - p[:2], axis=1), np.inf)
            j = int(np.argmin(d))
            nearest = min(places, key=lambda ip: float(np.linalg.norm(ip[1] - rep_w[j, :2])))[0]
            if not FOLLOW_MIN_M < d[j] < FOLLOW_MAX_M or nearest != i:
                self._follow.pop(i, None)
                continue
            seen = self._follow.get(i)
            if seen is None or np.linalg.norm(seen[0] - rep_w[j, :2]) > FOLLOW_AGREE_M:
                self._follow[i] = (rep_w[j, :2].copy(), fb.stamp)
                continue
            if fb.stamp - seen[1] < FOLLOW_HOLD_S:
                continue
            xy = self._seat_xy(rep_w[j, :2], t.shape)
            yaw = math.atan2(t.T_world_peg[1, 0], t.T_world_peg[0, 0])
            if math.isfinite(reports[j].yaw):
                yaw = reports[j].yaw + math.atan2(w.T_world_base[1, 0], w.T_world_base[0, 0])
            T = make_transform(rotation_about_z(yaw), np.array([xy[0], xy[1], PEG_HEIGHT / 2 + 1e-4]))
            w.move_peg(i, T)
            self._synced_poses[i] = T.copy()
            self._follow.pop(i, None)
            moved.append(i)
        self.followed += len(moved)
        return moved

    def distances_to(self, points_base: np.ndarray) -> np.ndarray:
        """Distances (m) from each of ``points_base`` ((N, 3), base frame) to a distinct replica
        ring (the assignment that minimises their sum); empty for no points."""
        pts = np.asarray(points_base, float).reshape(-1, 3)
        if not len(pts):
            return np.zeros(0)
        return matched_distances(self.peg_positions_base(), pts)

    def divergence(self, fb: m.Feedback, *, ignore=None) -> np.ndarray:
        """Distances (m) from each reported ring to a distinct replica ring (:meth:`distances_to`);
        ``ignore``: an optional ``position -> bool`` naming reported rings to leave out."""
        return self.distances_to(np.array([o.position for o in fb.objects
                                           if o.category == "peg" and not (ignore and ignore(o.position))]))


def matched_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (m) between the points of ``a`` ((N, D)) and ``b`` ((M, D)) paired one to one
    so that their sum is least: min(N, M) of them, the points beyond the other's count left out."""
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    return cost[rows, cols]
