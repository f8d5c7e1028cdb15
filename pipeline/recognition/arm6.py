"""A second robot for cross-robot recognition: two 6-DOF serial arms with their own IK and limits.

The operator simulator's kinematics (:mod:`pipeline.recognition.kinematics`) are those of our
peg-world tools: a remote-centre-of-motion instrument whose shaft turns about the base z at a
fixed elevation, with an angular jaw. The paper's robot-agnostic features must carry surgeme
recognition to a robot whose kinematics really differ, so this module replays the same master
tool-tip path on another machine: per arm an elbow manipulator with a spherical wrist (six
revolute joints: base yaw, shoulder pitch, elbow pitch, wrist roll, wrist pitch, wrist roll;
link lengths 0.25 / 0.30 / 0.28 m, a 0.10 m tool), mounted beside the board and facing it.

What comes out is that robot's own motion, not an affine map of the first:

- **Inverse kinematics**: the tool tip follows the master's jaw-pivot position by damped
  least squares on MuJoCo's site Jacobian (``mj_jacSite``), four substeps per 20 ms tick; the
  six joints' redundancy for a position-only task is resolved by a null-space pull toward a
  rest posture, so the tool's *orientation* is whatever this arm's kinematics give (the
  first robot's shaft orientation is not an input);
- **Limits**: joint speed 0.8 rad/s and acceleration 4 rad/s^2 (fast master motions lag and
  round off), joint ranges (+-170 deg yaw/rolls, shoulder -10..+150 deg, elbow 5..160 deg,
  wrist pitch +-120 deg);
- **Gripper**: a parallel gripper whose opening width (m, 0-24 mm) follows the master jaw
  angle through ``2 * 12 mm * sin(jaw)`` with a 0.1 s first-order lag and a 0.1 m/s rate limit.

Recorded per arm (in that arm's own base frame: origin at its mount, x toward the board): tool
tip ``x y z`` (m), the tool frame's rotation vector ``rx ry rz`` (rad) relative to its rest
posture's (a tool pointing down is a half turn, where rotation vectors wrap), the gripper width (m):
14 features per frame in the order of :data:`pipeline.recognition.kinematics.FEATURES`, with
the first robot's labels and timing (the labels annotate the master's intention).
"""

from __future__ import annotations

import math

import numpy as np

ROBOT = "arm6"
JOINT_SPEED = 0.8          # rad/s
JOINT_ACCEL = 4.0          # rad/s^2
SUBSTEPS = 4
GRIP_HALF_SPAN = 0.012     # m: width = 2 * GRIP_HALF_SPAN * sin(jaw)
GRIP_TAU = 0.1             # s
GRIP_RATE = 0.1            # m/s
DAMPING = 0.02             # m: damped least squares
NULL_GAIN = 0.5            # 1/s: pull toward the rest posture
# Mount of each arm in the master's base frame: (x, y, z) m and the yaw (rad) that points
# the arm's x toward the board centre (0.2, 0, 0): arm 0 on the +y side, arm 1 on the -y side.
MOUNTS = (((0.20, 0.42, -0.05), -math.pi / 2), ((0.20, -0.42, -0.05), math.pi / 2))
REST = np.radians([0.0, 40.0, 90.0, 0.0, 50.0, 0.0])
RANGES_DEG = ((-170, 170), (-10, 150), (5, 160), (-170, 170), (-120, 120), (-170, 170))


def _arm_xml(k: int) -> str:
    (x, y, z), yaw = MOUNTS[k]
    ranges = [f"{lo} {hi}" for lo, hi in RANGES_DEG]
    return f"""
    <body name="base{k}" pos="{x} {y} {z}" euler="0 0 {math.degrees(yaw):.6f}">
      <joint name="a{k}j1" axis="0 0 1" range="{ranges[0]}"/>
      <geom type="cylinder" size="0.04 0.125" pos="0 0 0.125"/>
      <body pos="0 0 0.25">
        <joint name="a{k}j2" axis="0 1 0" range="{ranges[1]}"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.30" size="0.025"/>
        <body pos="0 0 0.30">
          <joint name="a{k}j3" axis="0 1 0" range="{ranges[2]}"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.28" size="0.02"/>
          <body pos="0 0 0.28">
            <joint name="a{k}j4" axis="0 0 1" range="{ranges[3]}"/>
            <joint name="a{k}j5" axis="0 1 0" range="{ranges[4]}"/>
            <joint name="a{k}j6" axis="0 0 1" range="{ranges[5]}"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.10" size="0.005"/>
            <site name="tip{k}" pos="0 0 0.10"/>
          </body>
        </body>
      </body>
    </body>"""


def arm_model_xml() -> str:
    """The MJCF of the two arms (kinematics only: no actuators, no contacts; the armature only keeps
    the compiler's inertia check quiet where the wrist rolls are aligned at qpos0)."""
    return ('<mujoco model="arm6_pair"><option gravity="0 0 0"/><default><joint armature="0.01"/></default>'
            f'<worldbody>{_arm_xml(0)}{_arm_xml(1)}</worldbody>'
            '<contact><exclude body1="base0" body2="base1"/></contact></mujoco>')


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Arm6Pair:
    """Two arms that follow master tool-tip paths within their own limits (stateful)."""

    def __init__(self) -> None:
        import mujoco

        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(arm_model_xml())
        self.data = mujoco.MjData(self.model)
        self.sites = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, f"tip{k}") for k in (0, 1)]
        self.lo = self.model.jnt_range[:, 0].copy()
        self.hi = self.model.jnt_range[:, 1].copy()
        self.qdot = np.zeros(12)
        self.grip = np.zeros(2)
        self.data.qpos[:] = np.concatenate([REST, REST])
        self._forward()
        # the tool frames at rest, in each arm's base frame: orientations are recorded relative to
        # them (a tool pointing down is a half turn from the base z, where rotation vectors wrap)
        self.rest_rot = [self._base_rot(k) for k in (0, 1)]

    def _base_rot(self, k: int) -> np.ndarray:
        return _yaw_matrix(MOUNTS[k][1]).T @ self.data.site_xmat[self.sites[k]].reshape(3, 3)

    def _forward(self) -> None:
        # site poses (mj_kinematics) and the joint frames mj_jacSite reads (mj_comPos)
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_comPos(self.model, self.data)

    def _tip(self, k: int) -> np.ndarray:
        return self.data.site_xpos[self.sites[k]].copy()

    def _step_arm(self, k: int, target: np.ndarray, dt: float, limited: bool) -> None:
        mj, m, d = self._mj, self.model, self.data
        jacp = np.zeros((3, m.nv))
        mj.mj_jacSite(m, d, jacp, None, self.sites[k])
        cols = slice(6 * k, 6 * k + 6)
        J = jacp[:, cols]
        err = target - self._tip(k)
        JJt = J @ J.T + DAMPING ** 2 * np.eye(3)
        pinv = J.T @ np.linalg.inv(JJt)
        q = d.qpos[cols]
        dq = pinv @ err + (np.eye(6) - pinv @ J) @ (NULL_GAIN * dt * (REST - q))
        want = dq / dt
        if limited:
            prev = self.qdot[cols]
            want = np.clip(want, prev - JOINT_ACCEL * dt, prev + JOINT_ACCEL * dt)
            want = np.clip(want, -JOINT_SPEED, JOINT_SPEED)
        q_new = np.clip(q + want * dt, self.lo[cols], self.hi[cols])
        self.qdot[cols] = (q_new - q) / dt
        d.qpos[cols] = q_new

    def settle(self, targets: np.ndarray, iterations: int = 300) -> None:
        """Converge both arms onto ``targets`` (2, 3) without limits (the start of a trial)."""
        for _ in range(iterations):
            for k in (0, 1):
                self._step_arm(k, targets[k], 0.02, limited=False)
            self._forward()
        self.qdot[:] = 0.0

    def step(self, targets: np.ndarray, jaws: np.ndarray, dt: float) -> None:
        """One master tick: tool tips toward ``targets`` (2, 3) m, grippers toward ``jaws`` (2,) rad."""
        h = dt / SUBSTEPS
        for _ in range(SUBSTEPS):
            for k in (0, 1):
                self._step_arm(k, targets[k], h, limited=True)
            self._forward()
        want = 2.0 * GRIP_HALF_SPAN * np.sin(np.clip(jaws, 0.0, math.pi / 2))
        change = (want - self.grip) * (1.0 - math.exp(-dt / GRIP_TAU))
        self.grip = self.grip + np.clip(change, -GRIP_RATE * dt, GRIP_RATE * dt)

    def observe(self) -> np.ndarray:
        """(14,) float32: per arm the tip position (m), tool rotation vector (rad), gripper width
        (m), each in that arm's own base frame."""
        from scipy.spatial.transform import Rotation

        out = []
        for k in (0, 1):
            (mx, my, mz), yaw = MOUNTS[k]
            Rb = _yaw_matrix(yaw)
            p = Rb.T @ (self._tip(k) - np.array([mx, my, mz]))
            R = self.rest_rot[k].T @ self._base_rot(k)
            out += [p, Rotation.from_matrix(R).as_rotvec(), [self.grip[k]]]
        return np.concatenate(out).astype(np.float32)


def realise(x: np.ndarray, tick_s: float) -> np.ndarray:
    """The first robot's (T, 14) master kinematics replayed on the arm pair -> (T, 14) float32
    of the arm pair (see the module docstring), frame for frame."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[1] != 14:
        raise ValueError(f"expected (T, 14) kinematics, got {x.shape}")
    arms = Arm6Pair()
    out = np.empty((len(x), 14), np.float32)
    if not len(x):
        return out
    arms.settle(x[0][[0, 1, 2, 7, 8, 9]].reshape(2, 3))
    arms.grip = 2.0 * GRIP_HALF_SPAN * np.sin(np.clip(x[0][[6, 13]], 0.0, math.pi / 2))
    for i, row in enumerate(x):
        if i:
            arms.step(row[[0, 1, 2, 7, 8, 9]].reshape(2, 3), row[[6, 13]], tick_s)
        out[i] = arms.observe()
    return out


def _realise_file(job: tuple) -> str:
    from pipeline.recognition.kinematics import save_npz

    src_file, out_file, tick_s = job
    with np.load(src_file) as z:
        fields = {k: z[k] for k in z.files}
    fields["x"] = realise(fields["x"], tick_s)
    save_npz(out_file, **fields)
    return out_file.name


def realise_dataset(src, out, *, workers: int = 1, progress=None) -> dict:
    """Replay every trial of the kinematics dataset ``src`` (the first robot's) on the arm pair
    into ``out``: the same trial files (labels, times, segments, subject, seed) with ``x``
    replaced, and ``index.json`` (last) with ``robot: arm6`` and ``source``. Returns the index.

    Raises:
        KinematicsDatasetError: ``src`` is not a kinematics dataset, or is already not the first
            robot's.
    """
    import json
    from pathlib import Path

    from pipeline.recognition.kinematics import KinematicsDatasetError, load_index, map_jobs, write_index

    src, out = Path(src), Path(out)
    index = load_index(src)
    if index.get("robot", "tool") != "tool":
        raise KinematicsDatasetError(f"{src} holds robot {index['robot']!r} kinematics; replay the first robot's")
    jobs = [(src / e["file"], out / e["file"], float(index["tick_s"])) for e in index["trials"]]
    map_jobs(_realise_file, jobs, workers=workers, progress=progress)
    meta = {k: v for k, v in index.items() if k not in ("format", "features", "labels", "tick_s", "trials")}
    meta.update(robot=ROBOT, source=str(src), robot_model=json.loads(json.dumps({
        "joint_speed_rad_s": JOINT_SPEED, "joint_accel_rad_s2": JOINT_ACCEL, "mounts": MOUNTS})))
    write_index(out, index["trials"], meta)
    return {**meta, "trials": index["trials"]}
