"""Rigid registration of corresponding 3D points (hand-eye from a tool tip seen at N stations).

The eye-to-hand set-up of the robot side: the robot puts its jaw pivot at N known positions in
its base frame, the camera's vision measures the pivot at each; the rigid transform between the
two point sets is T_base_cam. Unlike AX = XB (``handeye.py``) this needs no target orientation,
only positions, which is what a detected tool tip gives. Outliers (a mis-detected tip) are
dropped by iterative trimming.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class RegistrationError(ValueError):
    """Too few or degenerate correspondences; the message says which."""


@dataclass(frozen=True)
class Registration:
    """T (4, 4) mapping points of set B onto set A; residuals (m) per used pair; which were used."""

    T: np.ndarray
    rms_m: float
    max_m: float
    used: np.ndarray       # bool (N,)


def _rigid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares rigid T with a ~= T b (point-to-point, as open3d's estimation)."""
    import open3d as o3d

    pa, pb = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    pa.points = o3d.utility.Vector3dVector(a)
    pb.points = o3d.utility.Vector3dVector(b)
    corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(a))] * 2, axis=1))
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=False)
    return np.asarray(est.compute_transformation(pb, pa, corr))


def register_points(points_a: np.ndarray, points_b: np.ndarray, *, trim_sigma: float = 3.0,
                    min_points: int = 4) -> Registration:
    """T with ``points_a ~= T @ points_b`` (both (N, 3), metres), trimming outliers.

    The worst pair is dropped and the fit repeated while its residual exceeds ``trim_sigma``
    times the median residual (and 1 mm): one at a time, so that a few gross outliers (a
    mis-detected tip) cannot drag the first fit far enough to hide among the good pairs.

    Raises:
        RegistrationError: fewer than ``min_points`` pairs, or points nearly collinear.
    """
    a, b = np.asarray(points_a, float), np.asarray(points_b, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise RegistrationError(f"need two (N, 3) point sets of the same size, got {a.shape} and {b.shape}")
    if len(a) < min_points:
        raise RegistrationError(f"need at least {min_points} point pairs, got {len(a)}")
    spread = np.linalg.svd(b - b.mean(axis=0), compute_uv=False)
    if spread[1] < 1e-3 * max(spread[0], 1e-12):
        raise RegistrationError("the stations are (nearly) on one line: spread them over the workspace")
    used = np.ones(len(a), bool)
    for _ in range(len(a)):
        T = _rigid(a[used], b[used])
        res = np.linalg.norm(a - (b @ T[:3, :3].T + T[:3, 3]), axis=1)
        limit = max(trim_sigma * float(np.median(res[used])), 0.001)
        worst = int(np.argmax(np.where(used, res, -1.0)))
        if res[worst] <= limit or used.sum() <= min_points:
            break
        used[worst] = False
    return Registration(T=T, rms_m=float(np.sqrt(np.mean(res[used] ** 2))), max_m=float(res[used].max()), used=used)
