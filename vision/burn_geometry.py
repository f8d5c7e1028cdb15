"""3D geometry of a burn (or any thin surface patch) from its mask and the depth image: the
centroid and the boundary the executor's cut path follows.

The mask's depth holes are filled first (:func:`vision.depth_fill.fill_depth_holes`: active
stereo loses the edges of a dark patch), then every mask pixel with depth is back-projected.
The centroid weights each pixel by z^2, the area it covers on the surface (so a patch seen
obliquely is not biased towards its near side); the boundary is the mask's outer contour,
back-projected at its own (filled) depth, in order along the contour.

Where something nearer hides part of the patch (the grasper holding a lifted burn), the visible
mask's contour runs along the occluder's edge instead of the patch's: those contour points are
flagged (``PatchGeometry.occluded``: the sensor sees a surface at least ``occluder_margin_m``
nearer just outside the mask, or the image ends there). :class:`OutlineMemory` completes such an
outline from the last one seen whole: that outline is fitted rigidly (ICP) to the contour points
that are the patch's own, and its part the occluder hides replaces the flagged points.
"""

from __future__ import annotations

import dataclasses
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
        occluded: (K,) bool per boundary point: it borders a nearer surface (an occluder) or the
            image's edge, so it is not the patch's own outline.
    """

    centroid: np.ndarray
    normal: np.ndarray
    boundary: np.ndarray
    points: int
    valid: bool
    occluded: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))

    @property
    def whole(self) -> bool:
        """True when no boundary point is occluded: the outline is the patch's own."""
        return self.valid and not self.occluded.any()


def patch_geometry(mask: np.ndarray, depth: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray, *,
                   fill_kernel: int = 5, contour_step_px: int = 2, min_points: int = 20,
                   occluder_radius_px: int = 8, occluder_margin_m: float = 0.004) -> PatchGeometry:
    """The patch of ``mask`` (bool (H, W)) in ``depth`` (float32 (H, W) m, 0 = none).

    A boundary point is ``occluded`` when a pixel outside the mask within
    ``occluder_radius_px`` reads at least ``occluder_margin_m`` nearer than the point's own
    depth, or the point lies on the image's edge. The radius reaches past the band of missing
    depth the sensor leaves along a nearer object's edge and past a predicted mask's standoff
    from it (8 px: lifted burns' chamfer median 2.69 -> 1.92 mm with true masks, 2.73 -> 1.90
    with the segmenter's on dev seed 2404; 4 px missed them, 10 px flags too much)."""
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
    occluded = _occluded_edge(contour[ok], cz[ok], mask, depth, occluder_radius_px, occluder_margin_m)
    return PatchGeometry(centroid, normal, boundary, len(ys), True, occluded)


def _occluded_edge(contour: np.ndarray, z: np.ndarray, mask: np.ndarray, depth: np.ndarray,
                   radius_px: int, margin_m: float) -> np.ndarray:
    """(K,) bool: contour pixels (K, 2) x, y at depth ``z`` (m) that have a surface nearer by
    ``margin_m`` outside ``mask`` within ``radius_px``, or that touch the image's edge."""
    outside = np.where(mask | ~(depth > 0), np.float32(np.inf), depth.astype(np.float32))
    k = 2 * int(radius_px) + 1
    nearest = cv2.erode(outside, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))   # a min filter
    h, w = mask.shape
    x, y = contour[:, 0], contour[:, 1]
    edge = (x <= 0) | (y <= 0) | (x >= w - 1) | (y >= h - 1)
    return edge | (nearest[y, x] < z - margin_m)


class OutlineMemory:
    """One patch's outline across frames (one per tracked burn): the last outline seen whole
    completes the ones an occluder hides in part.

    ``complete(g)`` returns ``g.boundary`` when it is whole (and remembers it), or when nothing
    whole was seen yet, or too few of its points are the patch's own to place the memory
    (``min_own`` of them); otherwise the remembered outline, fitted rigidly to the own points
    (trimmed ICP; or left as it was when the own points sit on it better: the patch has not
    moved), supplies the part farther than ``gap_m`` from every own point, and the flagged
    points are dropped. The memory is not updated from completed outlines (that drifts). Points are returned in order around the centroid in the
    patch's plane (burn outlines are star-shaped about it).
    """

    def __init__(self, *, min_own: int = 12, gap_m: float = 0.0015, icp_iterations: int = 20):
        self.min_own, self.gap_m, self.icp_iterations = min_own, gap_m, icp_iterations
        self.outline: np.ndarray | None = None      # (M, 3) world m, the last whole outline

    def complete(self, g: PatchGeometry) -> np.ndarray:
        """(K', 3) world m: the outline of ``g`` completed where an occluder hides it."""
        if not g.valid:
            return g.boundary
        if g.whole:
            self.outline = g.boundary.copy()
            return g.boundary
        own = g.boundary[~g.occluded]
        if self.outline is None or len(own) < self.min_own:
            return g.boundary
        from scipy.spatial import cKDTree

        fitted = _fit_rigid(self.outline, own, self.icp_iterations)
        # the memory as it was, if the own points sit on it better (the patch has not moved)
        if np.median(cKDTree(self.outline).query(own)[0]) <= np.median(cKDTree(fitted).query(own)[0]):
            fitted = self.outline
        gap, _ = cKDTree(own).query(fitted)
        merged = np.concatenate([own, fitted[gap > self.gap_m]])
        return _order_around(merged, g.normal)


def _fit_rigid(source: np.ndarray, target: np.ndarray, iterations: int) -> np.ndarray:
    """``source`` (M, 3) moved rigidly onto the partial ``target`` (K, 3): trimmed point-to-point
    ICP, each target point paired to its nearest source point (the target is the partial set),
    the 70 % closest pairs fitted (Kabsch) each round, started from the mean offset of the
    nearest pairs."""
    from scipy.spatial import cKDTree

    src = source.copy()
    _, idx = cKDTree(src).query(target)
    src += (target - src[idx]).mean(axis=0)
    for _ in range(iterations):
        dist, idx = cKDTree(src).query(target)
        keep = dist <= np.quantile(dist, 0.7)        # trimmed: the unflagged chord points stay out
        a, b = src[idx[keep]], target[keep]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        src = (src - ca) @ rot.T + cb
    return src


def _order_around(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``points`` (N, 3) sorted by angle about their mean in the plane normal to ``normal``."""
    n = normal / np.linalg.norm(normal)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    d = points - points.mean(axis=0)
    return points[np.argsort(np.arctan2(d @ e2, d @ e1), kind="stable")]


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
