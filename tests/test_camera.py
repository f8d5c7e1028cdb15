"""calibration/: camera model, transforms, frame record; contract and known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibration import PinholeCamera, RGBDFrame
from calibration.camera import CameraError
from calibration.transforms import (invert, look_at, make_transform, matrix_to_quat,
                                    opengl_to_opencv_camera, quat_to_matrix, transform_points)


def test_from_fovy_matches_mujoco_formula():
    cam = PinholeCamera.from_fovy(42.0, 640, 480)
    f = 240 / math.tan(math.radians(21.0))
    assert cam.fx == pytest.approx(f) and cam.fy == pytest.approx(f)
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    assert cam.K.shape == (3, 3) and cam.K[2, 2] == 1.0


@pytest.mark.parametrize("dist", [(0, 0, 0, 0, 0), (0.12, -0.08, 0.001, -0.002, 0.02)])
def test_project_backproject_round_trip(dist):
    cam = PinholeCamera(610.0, 605.0, 322.0, 241.0, 640, 480, tuple(float(d) for d in dist))
    pts = np.random.default_rng(0).uniform([-0.15, -0.1, 0.25], [0.15, 0.1, 0.6], (500, 3))
    uv = cam.project(pts)
    assert uv.shape == (500, 2)
    back = cam.backproject(uv, pts[:, 2])
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_projection_known_pixel_and_behind_camera():
    cam = PinholeCamera(500.0, 500.0, 100.0, 50.0, 200, 100)
    np.testing.assert_allclose(cam.project([[0.0, 0.0, 1.0], [0.1, -0.05, 0.5]]), [[100, 50], [200, 0]])
    assert np.isnan(cam.project([0.0, 0.0, -1.0])).all()


@pytest.mark.parametrize("dist", [(0.0,) * 5, (-0.2, 0.05, 0.001, -0.002, 0.0)])
def test_cropped_camera_sees_the_same_rays(dist):
    cam = PinholeCamera(fx=600, fy=590, cx=321.5, cy=238.0, width=640, height=480, dist=dist)
    win = cam.crop(100, 40, 200, 150)
    pts = np.array([[0.01, -0.02, 0.4], [-0.05, 0.03, 0.6]])
    np.testing.assert_allclose(win.project(pts), cam.project(pts) - [100, 40], atol=1e-9)
    px = np.array([[10.0, 20.0], [150.0, 90.0]])
    np.testing.assert_allclose(win.normalized_rays(px), cam.normalized_rays(px + [100, 40]), atol=1e-12)
    assert win.size == (200, 150)


def test_backproject_depth_map_shape_and_zero():
    cam = PinholeCamera.from_fovy(60.0, 8, 6)
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, 0] = 0.0
    pts = cam.backproject_depth(depth)
    assert pts.shape == (6, 8, 3) and pts.dtype == np.float64
    np.testing.assert_array_equal(pts[0, 0], [0, 0, 0])
    np.testing.assert_allclose(pts[..., 2][depth > 0], 2.0)
    with pytest.raises(CameraError, match="8x6"):
        cam.backproject_depth(np.zeros((5, 8)))


def test_json_round_trip(tmp_path):
    cam = PinholeCamera(600.0, 601.0, 320.5, 240.5, 640, 480, (0.1, 0.0, 0.0, 0.0, 0.0))
    cam.save_json(tmp_path / "camera.json")
    assert PinholeCamera.load_json(tmp_path / "camera.json") == cam
    d = json.loads((tmp_path / "camera.json").read_text())
    assert d["convention"] == "opencv" and d["K"][0][0] == 600.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(fx=-1.0, fy=1.0, cx=0.0, cy=0.0, width=10, height=10), "focal"),
    (dict(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=0, height=10), "size"),
    (dict(fx=float("nan"), fy=1.0, cx=0.0, cy=0.0, width=10, height=10), "finite"),
])
def test_bad_camera_parameters(kwargs, match):
    with pytest.raises(CameraError, match=match):
        PinholeCamera(**kwargs)


def test_bad_camera_files(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CameraError, match="cannot read"):
        PinholeCamera.load_json(tmp_path / "bad.json")
    (tmp_path / "missing.json").write_text('{"fx": 1}')
    with pytest.raises(CameraError, match="missing"):
        PinholeCamera.load_json(tmp_path / "missing.json")
    with pytest.raises(CameraError, match="fovy"):
        PinholeCamera.from_fovy(0.0, 10, 10)


def test_transforms_round_trip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-12)
    T = make_transform(R, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-12)


def test_opengl_opencv_conversion_is_an_involution_and_flips_view_axis():
    T_cv = look_at([0.0, -0.1, 0.4], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    T_gl = opengl_to_opencv_camera(T_cv)
    np.testing.assert_allclose(opengl_to_opencv_camera(T_gl), T_cv)
    # OpenCV looks along +z, OpenGL along -z: the same world direction
    np.testing.assert_allclose(T_cv[:3, 2], -T_gl[:3, 2])
    # the look-at target lies straight ahead on the optical axis
    target_cam = transform_points(invert(T_cv), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(target_cam[:2], 0.0, atol=1e-12)
    assert target_cam[2] > 0


def test_rgbd_frame_validates():
    cam = PinholeCamera.from_fovy(42.0, 8, 6)
    ok = RGBDFrame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.float32), cam, np.eye(4))
    assert ok.valid_depth.shape == (6, 8)
    with pytest.raises(ValueError, match="rgb must be uint8"):
        RGBDFrame(np.zeros((6, 8, 3), np.float32), np.zeros((6, 8), np.float32), cam, np.eye(4))
    with pytest.raises(ValueError, match="depth must be float32"):
        RGBDFrame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 7), np.float32), cam, np.eye(4))
    with pytest.raises(ValueError, match="T_world_cam"):
        RGBDFrame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.float32), cam, np.eye(3))
