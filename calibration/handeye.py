"""Hand-eye calibration through ``cv2.calibrateHandEye``, and the frames it connects.

Two set-ups:
- ``eye_in_hand``: the camera rides on the gripper. Inputs per station: the robot's
  ``T_base_gripper`` and the target's ``T_cam_target``; result ``T_gripper_cam`` (and the fixed
  target in the base frame, ``T_base_target``).
- ``eye_to_hand``: the camera is fixed and looks at a target held by the gripper. Same inputs;
  result ``T_base_cam`` (and the target in the gripper frame, ``T_gripper_target``). OpenCV's
  function is reused by passing the inverted robot poses (``T_gripper_base``), as its
  documentation prescribes.

The consistency of the fixed transform across stations (rotation in degrees, translation in
metres) is reported as the residual. :func:`camera_in_world` turns a result into the
``T_world_cam`` that :class:`vision.pose.PoseEstimator` needs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.transforms import invert, rotation_angle_deg

SETUPS = ("eye_in_hand", "eye_to_hand")
METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
           "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


class HandEyeError(ValueError):
    """Bad hand-eye input (too few or degenerate stations, malformed poses, bad file)."""


@dataclass(frozen=True)
class HandEyeResult:
    """Outcome of :func:`calibrate_hand_eye`.

    Attributes:
        setup: "eye_in_hand" or "eye_to_hand".
        method: OpenCV method name.
        T: (4, 4) the calibrated transform: ``T_gripper_cam`` (eye in hand) or ``T_base_cam``
            (eye to hand).
        T_target: (4, 4) the other fixed transform: ``T_base_target`` (eye in hand) or
            ``T_gripper_target`` (eye to hand), averaged over stations.
        rotation_residual_deg, translation_residual_m: RMS spread of ``T_target`` over the
            stations (0 for perfect data).
        n_stations: robot stations used.
    """

    setup: str
    method: str
    T: np.ndarray
    T_target: np.ndarray
    rotation_residual_deg: float
    translation_residual_m: float
    n_stations: int

    @property
    def name(self) -> str:
        return "T_gripper_cam" if self.setup == "eye_in_hand" else "T_base_cam"

    def to_dict(self) -> dict:
        other = "T_base_target" if self.setup == "eye_in_hand" else "T_gripper_target"
        return {"setup": self.setup, "method": self.method, self.name: self.T.round(9).tolist(),
                other: self.T_target.round(9).tolist(), "rotation_residual_deg": self.rotation_residual_deg,
                "translation_residual_m": self.translation_residual_m, "n_stations": self.n_stations,
                "convention": "T_a_b maps points in frame b to frame a; metres"}

    def save_json(self, path: str | Path) -> None:
        from common.files import atomic_write_json

        atomic_write_json(path, self.to_dict())

    @classmethod
    def load_json(cls, path: str | Path) -> "HandEyeResult":
        try:
            d = json.loads(Path(path).read_text())
            setup = d["setup"]
            name = "T_gripper_cam" if setup == "eye_in_hand" else "T_base_cam"
            other = "T_base_target" if setup == "eye_in_hand" else "T_gripper_target"
            return cls(setup=setup, method=d["method"], T=_as_transform(d[name], name),
                       T_target=_as_transform(d[other], other),
                       rotation_residual_deg=float(d["rotation_residual_deg"]),
                       translation_residual_m=float(d["translation_residual_m"]), n_stations=int(d["n_stations"]))
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise HandEyeError(f"cannot read hand-eye result {path}: {exc}") from exc


def _as_transform(value, what: str) -> np.ndarray:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise HandEyeError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0.999:
        raise HandEyeError(f"{what} does not hold a rotation (R R^T != I or det != 1)")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise HandEyeError(f"{what}: last row must be 0 0 0 1")
    return T


def _average_transform(Ts: list[np.ndarray]) -> tuple[np.ndarray, float, float]:
    """Mean rigid transform (chordal rotation mean) and RMS rotation (deg) / translation (m) spread."""
    R_sum = sum(T[:3, :3] for T in Ts)
    U, _, Vt = np.linalg.svd(R_sum)
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t = np.mean([T[:3, 3] for T in Ts], axis=0)
    rot = float(np.sqrt(np.mean([rotation_angle_deg(R, T[:3, :3]) ** 2 for T in Ts])))
    tr = float(np.sqrt(np.mean([np.sum((T[:3, 3] - t) ** 2) for T in Ts])))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M, rot, tr


def calibrate_hand_eye(T_base_gripper, T_cam_target, *, setup: str = "eye_in_hand",
                       method: str = "park", max_rotation_residual_deg: float = 2.0,
                       max_translation_residual_m: float = 0.01) -> HandEyeResult:
    """Solve the hand-eye problem AX = XB with OpenCV.

    Args:
        T_base_gripper: N (4, 4) robot poses (gripper to base), metres.
        T_cam_target: N (4, 4) target poses in the camera (target to camera), e.g. from
            :func:`calibration.intrinsics.estimate_target_pose`.
        setup: "eye_in_hand" (camera on the gripper) or "eye_to_hand" (fixed camera).
        method: one of ``METHODS`` (tsai, park, horaud, andreff, daniilidis).
        max_rotation_residual_deg, max_translation_residual_m: bounds on the residual (the
            spread of the other fixed transform over the stations) above which the stations
            are taken to disagree and nothing is returned.
    Returns:
        :class:`HandEyeResult`.
    Raises:
        HandEyeError: fewer than 3 stations, mismatched counts, non-rigid matrices, too
            little rotation between stations (the problem is then degenerate), a residual
            above its bound (unrelated or mis-paired poses).
    """
    if setup not in SETUPS:
        raise HandEyeError(f"setup must be one of {SETUPS}, got {setup!r}")
    if method not in METHODS:
        raise HandEyeError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    A = [_as_transform(T, f"T_base_gripper[{i}]") for i, T in enumerate(T_base_gripper)]
    B = [_as_transform(T, f"T_cam_target[{i}]") for i, T in enumerate(T_cam_target)]
    if len(A) != len(B):
        raise HandEyeError(f"{len(A)} robot poses but {len(B)} target poses")
    if len(A) < 3:
        raise HandEyeError(f"hand-eye needs at least 3 stations (better 10+), got {len(A)}")
    spread = max(rotation_angle_deg(A[0][:3, :3], T[:3, :3]) for T in A[1:])
    if spread < 2.0:
        raise HandEyeError(f"the robot poses rotate by at most {spread:.2f} deg from the first: the problem "
                           "is degenerate; rotate the gripper about at least two different axes")
    robot = A if setup == "eye_in_hand" else [invert(T) for T in A]
    R_x, t_x = cv2.calibrateHandEye([T[:3, :3] for T in robot], [T[:3, 3] for T in robot],
                                    [T[:3, :3] for T in B], [T[:3, 3] for T in B], method=METHODS[method])
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R_x, np.ravel(t_x)
    # the other fixed transform, once per station: robot * X * target
    T_other, rot, tr = _average_transform([Tr @ X @ Tb for Tr, Tb in zip(robot, B)])
    if rot > max_rotation_residual_deg or tr > max_translation_residual_m:
        # a good PnP at 0.4 m gives ~0.1 deg / 0.5 mm; unrelated or mis-paired poses give tens of
        # degrees / hundreds of mm, and a result that looks like any other
        raise HandEyeError(f"the stations disagree: the fixed transform varies by {rot:.2f} deg / {1000 * tr:.1f} mm "
                           f"RMS across them (bounds {max_rotation_residual_deg:g} deg / "
                           f"{1000 * max_translation_residual_m:g} mm): are the robot and target poses of the same "
                           "moments, in the same order and units (metres)?")
    return HandEyeResult(setup=setup, method=method, T=X, T_target=T_other, rotation_residual_deg=rot,
                         translation_residual_m=tr, n_stations=len(A))


def camera_in_world(result: HandEyeResult, T_world_base: np.ndarray,
                    T_base_gripper: np.ndarray | None = None) -> np.ndarray:
    """T_world_cam (4, 4) from a hand-eye result and the robot base in the world.

    Eye to hand: ``T_world_base @ T_base_cam``. Eye in hand: ``T_world_base @ T_base_gripper @
    T_gripper_cam`` with the gripper pose at the moment of the image (required).
    """
    Tw = _as_transform(T_world_base, "T_world_base")
    if result.setup == "eye_to_hand":
        return Tw @ result.T
    if T_base_gripper is None:
        raise HandEyeError("an eye-in-hand camera needs the gripper pose T_base_gripper of the image")
    return Tw @ _as_transform(T_base_gripper, "T_base_gripper") @ result.T


def load_stations(path: str | Path) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
    """Read robot (and optionally target) poses from JSON.

    Accepted shapes: ``{"T_base_gripper": [4x4, ...], "T_cam_target": [4x4, ...]}`` or a list
    of ``{"T_base_gripper": 4x4, "T_cam_target": 4x4}``; ``T_cam_target`` may be left out when
    it comes from images instead. Returns (robot poses, target poses or None).
    """
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise HandEyeError(f"cannot read poses file {path}: {exc}") from exc
    if isinstance(d, list):
        if not all(isinstance(s, dict) and "T_base_gripper" in s for s in d):
            raise HandEyeError(f"{path}: every station needs a T_base_gripper")
        robot = [s["T_base_gripper"] for s in d]
        target = [s["T_cam_target"] for s in d] if all("T_cam_target" in s for s in d) else None
    elif isinstance(d, dict) and "T_base_gripper" in d:
        robot, target = d["T_base_gripper"], d.get("T_cam_target")
    else:
        raise HandEyeError(f"{path}: expected a T_base_gripper list (see `asap calibrate handeye --help`)")
    robot = [_as_transform(T, f"{path}: T_base_gripper[{i}]") for i, T in enumerate(robot)]
    if target is not None:
        target = [_as_transform(T, f"{path}: T_cam_target[{i}]") for i, T in enumerate(target)]
    return robot, target


def synthetic_stations(n: int, rng: np.random.Generator, *, setup: str = "eye_in_hand",
                       rot_noise_deg: float = 0.0, trans_noise_m: float = 0.0):
    """Random consistent stations for tests and demos.

    Returns (T_base_gripper list, T_cam_target list, true X, true other transform), X being
    ``T_gripper_cam`` (eye in hand) or ``T_base_cam`` (eye to hand). Noise is added to the
    target poses (rotation about a random axis, Gaussian translation).
    """
    from calibration.transforms import make_transform

    def rand_rot(max_deg):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        return cv2.Rodrigues(axis * np.radians(rng.uniform(0, max_deg)))[0]

    X = make_transform(rand_rot(60), rng.uniform(-0.1, 0.1, 3))
    other = make_transform(rand_rot(60), rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.5])
    robot, target = [], []
    for _ in range(n):
        Tg = make_transform(rand_rot(45), rng.uniform(-0.3, 0.3, 3) + [0.0, 0.0, 0.4])
        if setup == "eye_in_hand":
            Tct = invert(X) @ invert(Tg) @ other       # target fixed in the base frame
        else:
            Tct = invert(X) @ Tg @ other               # target fixed on the gripper; X = T_base_cam
        if rot_noise_deg > 0 or trans_noise_m > 0:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            dR = cv2.Rodrigues(axis * np.radians(rng.normal(0, rot_noise_deg)))[0]
            Tct = make_transform(dR @ Tct[:3, :3], Tct[:3, 3] + rng.normal(0, trans_noise_m, 3))
        robot.append(Tg)
        target.append(Tct)
    return robot, target, X, other
