"""Intrinsics calibration on rendered target views with a known camera (exact homographies)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calibration.camera import PinholeCamera
from calibration.intrinsics import CalibrationError, calibrate_intrinsics, detect_target, estimate_target_pose
from calibration.targets import (TargetError, TargetSpec, distortion_maps, object_points, parse_grid,
                                 random_board_poses, render_view)
from calibration.transforms import rotation_angle_deg

TRUE = PinholeCamera(fx=620.0, fy=615.0, cx=322.5, cy=236.0, width=640, height=480,
                     dist=(-0.12, 0.05, 0.0005, -0.0003, 0.0))
SPECS = {"chessboard": TargetSpec("chessboard", 9, 6, 0.025), "circles": TargetSpec("circles", 7, 5, 0.03),
         "acircles": TargetSpec("acircles", 4, 9, 0.02), "charuco": TargetSpec("charuco", 8, 6, 0.03)}


@pytest.fixture(scope="module")
def maps():
    return distortion_maps(TRUE)


def views(spec, n, seed, maps):
    rng = np.random.default_rng(seed)
    poses = random_board_poses(spec, TRUE, n, rng)
    return [render_view(spec, TRUE, T, rng, maps=maps) for T in poses], poses


@pytest.mark.parametrize("pattern", list(SPECS))
def test_recovers_known_intrinsics(pattern, maps):
    spec = SPECS[pattern]
    images, _ = views(spec, 12, seed=1, maps=maps)
    result = calibrate_intrinsics(images, spec)
    c = result.camera
    for got, want in ((c.fx, TRUE.fx), (c.fy, TRUE.fy), (c.cx, TRUE.cx), (c.cy, TRUE.cy)):
        assert abs(got - want) / want < 0.005, (pattern, got, want)
    assert (c.width, c.height) == (640, 480)
    assert abs(c.dist[0] - TRUE.dist[0]) < 0.03
    assert result.rms < 0.5 and result.n_views == 12 and not result.not_found
    assert len(result.per_view) == 12 and all(0 < e < 0.5 for e in result.per_view.values())


def test_names_missing_targets_and_flags_outlier_view(maps):
    spec = SPECS["chessboard"]
    images, _ = views(spec, 10, seed=2, maps=maps)
    names = [f"good{i}.png" for i in range(10)]
    # a view of a different camera (8 % longer focal, other distortion): it cannot fit the rest
    other = PinholeCamera(fx=670.0, fy=600.0, cx=300.0, cy=250.0, width=640, height=480,
                          dist=(0.15, -0.1, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(5)
    T = random_board_poses(spec, other, 1, rng, max_tilt_deg=45)[0]
    images.append(render_view(spec, other, T, rng))
    names.append("other_camera.png")
    images.append(np.full((480, 640), 128, np.uint8))
    names.append("blank.png")
    result = calibrate_intrinsics(images, spec, names=names)
    assert result.not_found == ["blank.png"]
    assert "other_camera.png" in result.outliers
    assert set(result.outliers) <= {"other_camera.png"}
    dropped = calibrate_intrinsics(images, spec, names=names, drop_outliers=True)
    assert dropped.dropped == ["other_camera.png"] and dropped.n_views == 10
    assert abs(dropped.camera.fx - TRUE.fx) / TRUE.fx < 0.005


def test_rendered_corners_sit_where_the_homography_says():
    """The renderer's convention: chessboard corners land at K [R t] X to a small fraction of a pixel."""
    cam = PinholeCamera(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
    spec = SPECS["chessboard"]
    rng = np.random.default_rng(0)
    T = random_board_poses(spec, cam, 1, rng)[0]
    img = render_view(spec, cam, T, rng, noise_sigma=0.0)
    det = detect_target(img, spec)
    want = cam.project(object_points(spec).astype(float) @ T[:3, :3].T + T[:3, 3])
    err = np.linalg.norm(det.image_points - want, axis=1)
    if err.mean() > 1.0:  # detector enumerated the symmetric board from the other end
        err = np.linalg.norm(det.image_points[::-1] - want, axis=1)
    assert err.max() < 0.15


def test_target_pose_from_one_view(maps):
    spec = SPECS["charuco"]
    rng = np.random.default_rng(3)
    T = random_board_poses(spec, TRUE, 1, rng)[0]
    got = estimate_target_pose(render_view(spec, TRUE, T, rng, maps=maps), spec, TRUE)
    assert rotation_angle_deg(got[:3, :3], T[:3, :3]) < 0.2
    assert np.linalg.norm(got[:3, 3] - T[:3, 3]) < 0.001
    assert estimate_target_pose(np.zeros((480, 640), np.uint8), spec, TRUE) is None


def test_bad_inputs():
    with pytest.raises(TargetError):
        TargetSpec("hexagons", 9, 6, 0.02)
    with pytest.raises(TargetError):
        TargetSpec("chessboard", 9, 6, -1.0)
    with pytest.raises(TargetError):
        parse_grid("9by6")
    with pytest.raises(TargetError, match="at most 200x200"):      # 1e10 points ran a 24 GB machine out of memory
        TargetSpec("chessboard", *parse_grid("100000x100000"), 0.02)
    assert parse_grid("9x6") == (9, 6)
    blank = [np.zeros((120, 160), np.uint8)] * 5
    with pytest.raises(CalibrationError, match="found in 0 of 5"):
        calibrate_intrinsics(blank, SPECS["chessboard"])
    good, _ = views(SPECS["chessboard"], 1, seed=4, maps=None)
    with pytest.raises(CalibrationError, match="nearly one orientation"):     # 5 copies of one view
        calibrate_intrinsics(good * 5, SPECS["chessboard"])
    with pytest.raises(CalibrationError, match="one size"):
        calibrate_intrinsics([np.zeros((120, 160), np.uint8), np.zeros((100, 160), np.uint8)], SPECS["chessboard"])


def test_cli_writes_a_camera_file(tmp_path, maps, capsys):
    from pipeline.cli.main import main

    spec = SPECS["chessboard"]
    images, _ = views(spec, 8, seed=4, maps=maps)
    for i, im in enumerate(images):
        cv2.imwrite(str(tmp_path / f"view{i:02d}.png"), im)
    cv2.imwrite(str(tmp_path / "view99_empty.png"), np.full((480, 640), 200, np.uint8))
    out = tmp_path / "camera.json"
    rc = main(["calibrate", "intrinsics", "--images", str(tmp_path / "*.png"), "--pattern", "chessboard",
               "--grid", "9x6", "--spacing", "0.025", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "view99_empty.png" in text and "RMS reprojection error" in text
    cam = PinholeCamera.load_json(out)
    assert abs(cam.fx - TRUE.fx) / TRUE.fx < 0.005
    report = json.loads(out.read_text())["calibration"]
    assert report["not_found"] == ["view99_empty.png"] and len(report["per_view_rms_px"]) == 8
    assert main(["calibrate", "intrinsics", "--images", str(tmp_path / "nothing*.png"), "--pattern", "chessboard",
                 "--grid", "9x6", "--spacing", "0.025", "--out", str(out)]) == 2
    assert "no images match" in capsys.readouterr().err
    assert main(["calibrate", "intrinsics", "--images", str(tmp_path / "*.png"), "--pattern", "chessboard",
                 "--grid", "nine", "--spacing", "0.025", "--out", str(out)]) == 2
