"""Rigid transforms as 4x4 float64 matrices ``T_a_b`` (maps points in frame b to frame a).

Quaternions are (w, x, y, z), MuJoCo's order. The single MuJoCo/OpenGL <-> OpenCV camera
conversion of the project lives here (:func:`opengl_to_opencv_camera`).
"""

from __future__ import annotations

import numpy as np

# OpenGL/MuJoCo cameras look down -z with +y up; OpenCV looks down +z with +y down. Rotating
# the camera frame by 180 degrees about its x axis maps one to the other.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build T (4, 4) float64 from a rotation (3, 3) and a translation (3,) in metres."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4), exact (R^T, -R^T t), no general matrix inverse."""
    R = T[:3, :3]
    t = T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points (..., 3); returns float64 (..., 3)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) to rotation matrix (3, 3) float64."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotation_about_z(angle: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle`` radians about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera at ``eye`` looking at ``target``.

    The camera's +z points at the target, +x to the image right; ``up`` (world) points towards
    the top of the image where possible.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, -np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking along up: any perpendicular will do
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def opengl_to_opencv_camera(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """Convert a camera pose between the OpenGL/MuJoCo and OpenCV conventions.

    The map is its own inverse, so the same call converts OpenCV poses to OpenGL ones.

    Args:
        T_world_cam_gl: (4, 4) pose of a camera looking down its -z with +y up.
    Returns:
        (4, 4) pose of the same camera looking down +z with +y down (OpenCV).
    """
    return np.asarray(T_world_cam_gl, dtype=np.float64) @ _GL_TO_CV


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations (3, 3), in degrees."""
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
