"""Rigid registration of corresponding 3D points (hand-eye from a tool tip seen at N stations).

The eye-to-hand set-up of the robot side: the robot puts its jaw pivot at N known positions in
its base frame, the camera's vision measures the pivot at each; the rigid transform between the
two point sets is T_base_cam. Unlike AX = XB (``handeye.py``) this needs no target orientation,
only positions, which is what a detected tool tip gives. Outliers (a mis-detected tip) are
dropped by iterative trimming; where each station has several candidate sightings and many
are wrong, :func:`register_candidates` first finds the ones that agree (open3d's RANSAC over
every station-candidate pair).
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


def refine_anisotropic(points_a: np.ndarray, points_b: np.ndarray, directions_a: np.ndarray, *, along_weight: float,
                       T0: np.ndarray) -> np.ndarray:
    """T (4, 4) minimising sum_i |W_i (a_i - T b_i)|^2, where W_i = I - (1 - sqrt(w)) d_i d_i^T:
    each pair's residual along its direction ``d_i`` counts ``along_weight`` (w, 0-1) as much as
    across it. For pairs measured less well along a known axis (a tool's jaw pivot, read from
    depth, errs most up the shaft). ``points_a``, ``points_b`` (N, 3) m, ``directions_a`` (N, 3)
    unit vectors in a's frame; ``T0`` the start (the isotropic fit). scipy's least squares over
    a rotation vector and a translation, from ``T0``."""
    import cv2
    from scipy.optimize import least_squares

    a, b = np.asarray(points_a, float), np.asarray(points_b, float)
    d = np.asarray(directions_a, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    shrink = 1.0 - np.sqrt(float(along_weight))
    R0, t0 = np.asarray(T0, float)[:3, :3], np.asarray(T0, float)[:3, 3]

    def transform(x):
        return cv2.Rodrigues(x[:3])[0] @ R0, t0 + x[3:]

    def residuals(x):
        R, t = transform(x)
        r = a - (b @ R.T + t)
        return (r - shrink * np.sum(r * d, axis=1, keepdims=True) * d).ravel()

    R, t = transform(least_squares(residuals, np.zeros(6), x_scale=np.array([1e-2] * 3 + [1e-3] * 3)).x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def register_candidates(points_a: np.ndarray, candidates_b: list[list[np.ndarray]], *, inlier_m: float = 0.003,
                        min_points: int = 4, seed: int = 0) -> tuple[Registration, list[int]]:
    """:func:`register_points` when station ``i`` (``points_a[i]``, (3,), m) has several
    candidate matches ``candidates_b[i]`` (each (3,), m; possibly none), of which at most one
    is right: open3d's RANSAC over every (station, candidate) pair finds the rigid transform
    most of them agree with (within ``inlier_m``), each station then takes its candidate
    nearest that transform's prediction if it is an inlier, and :func:`register_points` fits
    those. Returns (the registration, per station the index of the candidate used or -1).
    ``seed`` fixes open3d's RANSAC sampling (deterministic results).

    Raises:
        RegistrationError: fewer than ``min_points`` stations agree, or the points are degenerate.
    """
    import open3d as o3d

    a = np.asarray(points_a, float).reshape(-1, 3)
    pairs = [(i, j) for i, cands in enumerate(candidates_b) for j in range(len(cands))]
    if len({i for i, _ in pairs}) < min_points:
        raise RegistrationError(f"need at least {min_points} stations with a candidate, got {len({i for i, _ in pairs})}")
    flat = np.array([np.asarray(candidates_b[i][j], float) for i, j in pairs])
    source, target = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    source.points = o3d.utility.Vector3dVector(flat)
    target.points = o3d.utility.Vector3dVector(a)
    corr = o3d.utility.Vector2iVector(np.array([[k, i] for k, (i, _) in enumerate(pairs)], dtype=np.int32))
    o3d.utility.random.seed(seed)
    reg = o3d.pipelines.registration
    result = reg.registration_ransac_based_on_correspondence(
        source, target, corr, inlier_m, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(100000, 0.9999))
    T = np.asarray(result.transformation)
    choice = []
    for i, cands in enumerate(candidates_b):
        if not cands:
            choice.append(-1)
            continue
        res = [float(np.linalg.norm(a[i] - (T[:3, :3] @ np.asarray(c, float) + T[:3, 3]))) for c in cands]
        j = int(np.argmin(res))
        choice.append(j if res[j] <= inlier_m else -1)
    used = [i for i, j in enumerate(choice) if j >= 0]
    if len(used) < min_points:
        raise RegistrationError(f"only {len(used)} stations agree on one transform within {1000 * inlier_m:.0f} mm "
                                f"(need {min_points})")
    fit = register_points(a[used], np.array([candidates_b[i][choice[i]] for i in used]), min_points=min_points)
    for k, i in enumerate(used):
        if not fit.used[k]:
            choice[i] = -1
    return fit, choice
