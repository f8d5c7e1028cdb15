"""The robot's hand-eye sweep (pipeline.robot.calibrate._hand_eye) on a fake arm and camera:
which tool sightings the registration takes. The fake camera's noise is the same in every
direction, so the sweeps here fit plainly (``along_shaft_weight=1``): the shaft's weighting is
tested in tests/test_robot.py."""

from types import SimpleNamespace

import numpy as np

from calibration.transforms import invert
from pipeline.robot import calibrate
from pipeline.robot.vision_service import ToolSighting
from synthetic.randomization import rotation_about_z


class _Arm:
    """Moves at once; renders "the frame" as the tool's true pivot (base frame)."""

    def __init__(self) -> None:
        self.time, self.tip = 0.0, np.zeros(3)

    def command(self, tool, *, tip=None, azimuth=None, jaw=None):
        if tip is not None:
            self.tip = np.asarray(tip, float)

    def tool_reading(self, tool):
        return self.tip.copy(), 0.0, 0.0, True

    def step(self, duration):
        self.time += duration

    def render(self):
        return self.tip.copy()


class _Camera:
    """Sees the pivot in the camera frame with 0.2 mm noise, scored by ``score(p_base)``;
    a weak sighting reads ``weak_offset`` (m, camera frame) off."""

    def __init__(self, T_base_cam, score, weak_offset, seed=0) -> None:
        self.T_cam_base = invert(T_base_cam)
        self.score, self.weak_offset = score, np.asarray(weak_offset, float)
        self.rng = np.random.default_rng(seed)
        self.detector = SimpleNamespace(conf=0.25)
        self.asked = []

    def tool_sightings(self, p_base, *, conf=None):
        self.asked.append(conf)
        score = self.score(p_base)
        if score < (self.detector.conf if conf is None else conf):
            return []
        p = self.T_cam_base[:3, :3] @ p_base + self.T_cam_base[:3, 3] + self.rng.normal(0, 0.0002, 3)
        if score < self.detector.conf:
            p = p + self.weak_offset
        return [ToolSighting(pivot=p, centre_px=p_base[:2] * 1500.0, score=score)]


def _setup():
    T = np.eye(4)
    T[:3, :3] = rotation_about_z(0.4) @ np.diag([1.0, -1.0, -1.0])      # looking down
    T[:3, 3] = [0.25, 0.02, 0.45]
    home = np.array([0.25, 0.0, 0.08])
    return T, home, calibrate.station_grid(home)


def test_a_sweep_seen_weakly_at_most_stations_takes_the_weak_sightings_too():
    # world 39413: the tool over the blood scored under the detector's 0.25 at 12 of 18
    # stations; the 5 confident ones, one column of the grid, gave T_base_cam 2.4 deg off
    T, home, stations = _setup()
    cam = _Camera(T, lambda p: 0.5 if p[0] < home[0] - 0.01 else 0.15, weak_offset=(0.0, 0.0, 0.0))
    reg = calibrate._hand_eye(_Arm(), cam, 0, stations, settle_s=0.1, along_shaft_weight=1.0)
    assert set(cam.asked) == {calibrate.LOW_TOOL_CONF}
    assert int(reg.used.sum()) == 18              # the confident column alone: 6
    dR = T[:3, :3].T @ reg.T[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.2
    assert np.linalg.norm(reg.T[:3, 3] - T[:3, 3]) < 0.001


def test_a_sweep_seen_confidently_enough_leaves_the_weak_sightings_out():
    T, home, stations = _setup()
    # 12 confident stations; the weak ones read 1.5 mm off, inside the 3 mm inlier bound
    cam = _Camera(T, lambda p: 0.5 if p[0] < home[0] + 0.01 else 0.15, weak_offset=(0.0015, 0.0, 0.0))
    reg = calibrate._hand_eye(_Arm(), cam, 0, stations, settle_s=0.1, along_shaft_weight=1.0)
    assert int(reg.used.sum()) == 12 and reg.rms_m < 0.0006
