"""3D geometry of a burn (or any thin surface patch) from its mask and the depth image: the
centroid and the boundary the executor's cut path follows.

The mask's depth holes are filled first (:func:`vision.depth_fill.fill_depth_holes`: active
stereo loses the edges of a dark patch), then every mask pixel with depth is back-projected.
The centroid weights each pixel by z^2, the area it covers on the surface (so a patch seen
obliquely is not biased towards its near side); the boundary is the mask's outer contour,
back-projected at its own (filled) depth, in order along the contour.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera import PinholeCamera
from vision.depth_fill import fill_depth_holes


@dataclass(frozen=True)
class PatchGeometry:
    """A surface patch in the world frame (metres).

    Attributes:
        centroid: (3,) float64, area-weighted mean of the patch's visible surface.
        normal: (3,) unit normal (the points' least-variance direction, towards the camera).
        boundary: (K, 3) float64, the outer contour in order (every ``contour_step_px``-th pixel).
        points: mask pixels with depth (after filling) that went into the centroid.
        valid: False when too few pixels had depth (``centroid``/``boundary`` are then NaN/empty).
    """

    centroid: np.ndarray
    normal: np.ndarray
    boundary: np.ndarray
    points: int
    valid: bool


def patch_geometry(mask: np.ndarray, depth: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray, *,
                   fill_kernel: int = 5, contour_step_px: int = 2, min_points: int = 20) -> PatchGeometry:
    """The patch of ``mask`` (bool (H, W)) in ``depth`` (float32 (H, W) m, 0 = none)."""
    mask = np.asarray(mask, bool)
    if mask.shape != depth.shape:
        raise ValueError(f"mask shape {mask.shape} does not match depth shape {depth.shape}")
    nan3 = np.full(3, np.nan)
    if mask.sum() < min_points:
        return PatchGeometry(nan3, nan3, np.zeros((0, 3)), int(mask.sum()), False)
    # fill from the mask's own readings only (kernel 0 would too, but a thin rim of the skin
    # outside is at the same depth: a small dilation gives the edge pixels a source)
    filled = fill_depth_holes(depth, mask, kernel=fill_kernel, method="nearest").depth
    ys, xs = np.nonzero(mask & (filled > 0))
    if len(ys) < min_points:
        return PatchGeometry(nan3, nan3, np.zeros((0, 3)), len(ys), False)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    z = filled[ys, xs].astype(np.float64)
    pts = camera.backproject(np.c_[xs, ys].astype(np.float64), z) @ R.T + t
    w = z * z
    centroid = (pts * w[:, None]).sum(axis=0) / w.sum()
    _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    normal = vt[-1]
    if normal @ (t - centroid) < 0:
        normal = -normal
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea).reshape(-1, 2)[::max(1, contour_step_px)]
    cz = filled[contour[:, 1], contour[:, 0]].astype(np.float64)
    ok = cz > 0
    boundary = camera.backproject(contour[ok].astype(np.float64), cz[ok]) @ R.T + t
    return PatchGeometry(centroid, normal, boundary, len(ys), True)


def densify_polyline(points: np.ndarray, step: float, *, closed: bool = True) -> np.ndarray:
    """(N, 3) points of a polyline resampled so neighbours are at most ``step`` (m) apart."""
    pts = np.asarray(points, float)
    if len(pts) < 2:
        return pts
    ends = np.roll(pts, -1, axis=0) if closed else pts[1:]
    starts = pts if closed else pts[:-1]
    out = []
    for a, b in zip(starts, ends):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(n) / n)[:, None])
    if not closed:
        out.append(pts[-1:])
    return np.concatenate(out)


def chamfer_distance(a: np.ndarray, b: np.ndarray, *, step: float = 0.0005) -> float:
    """Symmetric mean nearest-point distance (m) between two closed boundaries (N, 3), (M, 3),
    each densified to ``step`` first (so the number of corners does not matter)."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return float("nan")
    da, db = densify_polyline(a, step), densify_polyline(b, step)
    d_ab, _ = cKDTree(db).query(da)
    d_ba, _ = cKDTree(da).query(db)
    return float(0.5 * (d_ab.mean() + d_ba.mean()))
