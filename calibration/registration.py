"""Rigid registration of corresponding 3D points (hand-eye from a tool tip seen at N stations).

The eye-to-hand set-up of the robot side: the robot puts its jaw pivot at N known positions in
its base frame, the camera's vision measures the pivot at each; the rigid transform between the
two point sets is T_base_cam. Unlike AX = XB (``handeye.py``) this needs no target orientation,
only positions, which is what a detected tool tip gives. Outliers (a mis-detected tip) are
dropped by iterative trimming; where each station has several candidate sightings and many
are wrong, :func:`register_candidates` first finds the ones that agree (a consensus search over
triples of station-candidate pairs: every triple when they are few, a seeded sample otherwise).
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


MAX_HYPOTHESES = 60_000     # triples scored by register_candidates before it samples instead


def register_candidates(points_a: np.ndarray, candidates_b: list[list[np.ndarray]], *, inlier_m: float = 0.003,
                        min_points: int = 4, seed: int = 0) -> tuple[Registration, list[int]]:
    """:func:`register_points` when station ``i`` (``points_a[i]``, (3,), m) has several
    candidate matches ``candidates_b[i]`` (each (3,), m; possibly none), of which at most one
    is right: a consensus search over triples of (station, candidate) pairs from three stations
    finds the rigid transform the most stations agree with (one candidate within ``inlier_m``;
    ties: the smaller truncated residual), each station then takes its candidate nearest that
    transform's prediction if it is an inlier, and :func:`register_points` fits those. Returns
    (the registration, per station the index of the candidate used or -1).

    Every triple is tried when there are at most ``MAX_HYPOTHESES``, else that many drawn with
    ``seed``: the result is a function of the arguments only. (open3d's
    ``registration_ransac_based_on_correspondence``, used here before, is not: seeded or not,
    the same call gives different transforms from one call to the next, open3d issues #6169 and
    #7475; a robot's hand-eye and every trial after it depended on what ran before.)

    Raises:
        RegistrationError: fewer than ``min_points`` stations agree, or the points are degenerate.
    """
    a = np.asarray(points_a, float).reshape(-1, 3)
    pairs = [(i, j) for i, cands in enumerate(candidates_b) for j in range(len(cands))]
    if len({i for i, _ in pairs}) < min_points:
        raise RegistrationError(f"need at least {min_points} stations with a candidate, got {len({i for i, _ in pairs})}")
    station = np.array([i for i, _ in pairs])
    flat = np.array([np.asarray(candidates_b[i][j], float) for i, j in pairs])
    T = _consensus_transform(a[station], flat, station, inlier_m=inlier_m, seed=seed)
    if T is None:
        raise RegistrationError("no three stations' candidates are consistent with one rigid transform")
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


def _consensus_transform(a: np.ndarray, b: np.ndarray, station: np.ndarray, *, inlier_m: float, seed: int,
                         chunk: int = 8192) -> np.ndarray | None:
    """The rigid T (4, 4) with ``a ~= T b`` that the most stations agree with, from triples of
    pairs (``a``, ``b`` (P, 3) m, pair k from station ``station[k]``); None when no triple of
    three stations is rigid-consistent and spread out. A triple is fitted only when its three
    edge lengths agree in both sets within 2 ``inlier_m`` (a rigid motion keeps them)."""
    triples = _station_triples(station, seed=seed)
    best, best_key = None, None
    for lo in range(0, len(triples), chunk):
        tri = triples[lo:lo + chunk]
        ta, tb = a[tri], b[tri]                                           # (K, 3, 3)
        ok = np.ones(len(tri), bool)
        for u, v in ((0, 1), (1, 2), (0, 2)):
            ok &= np.abs(np.linalg.norm(ta[:, u] - ta[:, v], axis=1) - np.linalg.norm(tb[:, u] - tb[:, v], axis=1)) \
                <= 2 * inlier_m
        # a spread triple: its points do not lie (nearly) on one line (the rotation about it is free)
        cb = tb - tb.mean(axis=1, keepdims=True)
        sv = np.linalg.svd(cb, compute_uv=False)
        ok &= sv[:, 1] >= np.maximum(inlier_m, 1e-3 * sv[:, 0])
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        R, t = _rigid_triples(ta[idx], tb[idx])
        res = np.linalg.norm(a[None] - (np.einsum("kij,pj->kpi", R, b) + t[:, None]), axis=2)   # (K, P)
        inlier = res <= inlier_m
        agree = np.zeros((len(idx), int(station.max()) + 1), bool)
        np.logical_or.at(agree, (slice(None), station), inlier)          # a station agrees by any candidate
        count = agree.sum(axis=1)
        cost = np.minimum(res, inlier_m).sum(axis=1)                    # truncated: an outlier costs inlier_m
        k = int(np.lexsort((cost, -count))[0])
        key = (-int(count[k]), float(cost[k]))
        if best_key is None or key < best_key:
            best_key = key
            best = np.eye(4)
            best[:3, :3], best[:3, 3] = R[k], t[k]
    return best


def _station_triples(station: np.ndarray, *, seed: int) -> np.ndarray:
    """(K, 3) int indices of pair triples from three different stations: all of them (in order)
    when at most ``MAX_HYPOTHESES``, else ``MAX_HYPOTHESES`` drawn with ``seed``."""
    from itertools import combinations
    from math import comb

    n = len(station)
    if comb(n, 3) <= MAX_HYPOTHESES:
        tri = np.array(list(combinations(range(n), 3)), dtype=np.int64).reshape(-1, 3)
    else:
        tri = np.random.default_rng(seed).integers(0, n, (MAX_HYPOTHESES, 3))   # a repeated pair: its station repeats
    s = station[tri]
    return tri[(s[:, 0] != s[:, 1]) & (s[:, 1] != s[:, 2]) & (s[:, 0] != s[:, 2])]


def _rigid_triples(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid (R (K, 3, 3), t (K, 3)) with ``a[k] ~= R[k] b[k] + t[k]`` for point
    sets ``a``, ``b`` (K, n, 3) (Kabsch, batched; a reflection is turned into a rotation)."""
    ca, cb = a.mean(axis=1), b.mean(axis=1)
    H = np.einsum("kni,knj->kij", b - cb[:, None], a - ca[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    V[:, :, 2] *= np.where(d == 0, 1.0, d)[:, None]
    R = V @ np.swapaxes(U, 1, 2)
    return R, ca - np.einsum("kij,kj->ki", R, cb)
