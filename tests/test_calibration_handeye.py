"""Hand-eye calibration (cv2.calibrateHandEye) on synthetic consistent robot/target poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.handeye import (HandEyeError, HandEyeResult, calibrate_hand_eye, camera_in_world,
                                 synthetic_stations)
from calibration.transforms import invert, make_transform, rotation_angle_deg


@pytest.mark.parametrize("setup", ["eye_in_hand", "eye_to_hand"])
@pytest.mark.parametrize("method", ["tsai", "park", "daniilidis"])
def test_exact_without_noise(setup, method):
    A, B, X, other = synthetic_stations(12, np.random.default_rng(0), setup=setup)
    r = calibrate_hand_eye(A, B, setup=setup, method=method)
    assert rotation_angle_deg(r.T[:3, :3], X[:3, :3]) < 0.1
    assert np.linalg.norm(r.T[:3, 3] - X[:3, 3]) < 0.001
    assert np.linalg.norm(r.T_target[:3, 3] - other[:3, 3]) < 0.001
    assert r.rotation_residual_deg < 0.01 and r.translation_residual_m < 1e-4


@pytest.mark.parametrize("setup", ["eye_in_hand", "eye_to_hand"])
def test_with_noise_error_is_bounded_and_reported(setup):
    # 0.1 deg / 0.5 mm noise on the target poses (a good PnP at 0.4 m)
    errs = []
    for seed in range(5):
        A, B, X, _ = synthetic_stations(15, np.random.default_rng(seed), setup=setup, rot_noise_deg=0.1,
                                        trans_noise_m=0.0005)
        r = calibrate_hand_eye(A, B, setup=setup, method="park")
        errs.append((rotation_angle_deg(r.T[:3, :3], X[:3, :3]), np.linalg.norm(r.T[:3, 3] - X[:3, 3])))
        assert r.rotation_residual_deg > 0.01  # the noise shows up in the consistency residual
    rot, tr = np.max(errs, axis=0)
    print(f"{setup}: worst of 5 seeds, 0.1 deg / 0.5 mm noise: {rot:.3f} deg, {1000 * tr:.2f} mm")
    assert rot < 0.5 and tr < 0.005


def test_degenerate_and_bad_inputs():
    A, B, _, _ = synthetic_stations(6, np.random.default_rng(1))
    with pytest.raises(HandEyeError, match="at least 3"):
        calibrate_hand_eye(A[:2], B[:2])
    with pytest.raises(HandEyeError, match="robot poses but"):
        calibrate_hand_eye(A, B[:5])
    bad = [T.copy() for T in A]
    bad[2][:3, :3] *= 2.0
    with pytest.raises(HandEyeError, match="rotation"):
        calibrate_hand_eye(bad, B)
    pure_translation = [make_transform(np.eye(3), [0.1 * i, 0, 0.4]) for i in range(5)]
    with pytest.raises(HandEyeError, match="degenerate"):
        calibrate_hand_eye(pure_translation, B[:5])
    with pytest.raises(HandEyeError, match="setup"):
        calibrate_hand_eye(A, B, setup="eye_on_head")
    unrelated, _, _, _ = synthetic_stations(6, np.random.default_rng(7))    # robot poses of another session
    with pytest.raises(HandEyeError, match="the stations disagree"):
        calibrate_hand_eye(unrelated, B)


def test_camera_in_world_chains_the_frames():
    A, B, X, _ = synthetic_stations(8, np.random.default_rng(2), setup="eye_to_hand")
    r = calibrate_hand_eye(A, B, setup="eye_to_hand")
    T_world_base = make_transform(np.eye(3), [0.5, 0.0, 0.0])
    assert np.allclose(camera_in_world(r, T_world_base), T_world_base @ X, atol=1e-6)
    A, B, X, _ = synthetic_stations(8, np.random.default_rng(2), setup="eye_in_hand")
    r = calibrate_hand_eye(A, B)
    assert np.allclose(camera_in_world(r, T_world_base, A[0]), T_world_base @ A[0] @ X, atol=1e-6)
    with pytest.raises(HandEyeError, match="gripper pose"):
        camera_in_world(r, T_world_base)


def test_cli_and_json_round_trip(tmp_path, capsys):
    from pipeline.cli.main import main

    A, B, X, _ = synthetic_stations(10, np.random.default_rng(3))
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps([{"T_base_gripper": a.tolist(), "T_cam_target": b.tolist()} for a, b in zip(A, B)]))
    out = tmp_path / "handeye.json"
    assert main(["calibrate", "handeye", "--poses", str(poses), "--out", str(out)]) == 0
    assert "T_gripper_cam" in capsys.readouterr().out
    r = HandEyeResult.load_json(out)
    assert r.setup == "eye_in_hand" and np.allclose(r.T, X, atol=1e-6)
    assert np.allclose(invert(invert(r.T)), r.T)
    robot_only = tmp_path / "robot.json"
    robot_only.write_text(json.dumps({"T_base_gripper": [a.tolist() for a in A]}))
    assert main(["calibrate", "handeye", "--poses", str(robot_only), "--out", str(out)]) == 2
    assert "no T_cam_target" in capsys.readouterr().err
    (tmp_path / "broken.json").write_text("{not json")
    assert main(["calibrate", "handeye", "--poses", str(tmp_path / "broken.json"), "--out", str(out)]) == 2
