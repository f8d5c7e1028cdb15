"""Camera intrinsics from images of a planar target (OpenCV), with per-view diagnostics.

Detection per pattern:
- chessboard: ``cv2.findChessboardCorners`` (adaptive threshold, normalised image), then
  ``cv2.cornerSubPix`` with a window sized from the corner spacing in the image; falls back to
  the sector-based ``cv2.findChessboardCornersSB`` (sub-pixel by construction).
- circles / acircles: ``cv2.findCirclesGrid`` (symmetric / asymmetric; blob centres).
- charuco: ``cv2.aruco.CharucoDetector`` (markers, then interpolated sub-pixel corners);
  a view needs at least 6 corners.

Views where the target is not found are named in the result. After ``cv2.calibrateCamera``,
each view's RMS reprojection error is reported and views far above the others are flagged as
outliers (optionally dropped and the calibration rerun).
"""

from __future__ import annotations

import glob as _glob
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibration.camera import CameraError, PinholeCamera
from calibration.targets import TargetSpec, object_points


class CalibrationError(ValueError):
    """Calibration cannot run or did not work (too few views, unreadable images, ...)."""


@dataclass(frozen=True)
class Detection:
    """Target features found in one image: image points (N, 2) float32, object points (N, 3)."""

    name: str
    image_points: np.ndarray
    object_points: np.ndarray


@dataclass(frozen=True)
class IntrinsicsResult:
    """Outcome of :func:`calibrate_intrinsics`.

    Attributes:
        camera: the calibrated camera (K, distortion, image size).
        rms: overall RMS reprojection error (pixels) of the views used.
        per_view: {image name: RMS reprojection error (pixels)} of every view used.
        not_found: names of images where the target was not found.
        outliers: names of views flagged as outliers (RMS > ``outlier_factor`` x median and
            > 0.5 px); dropped from the final fit when ``drop_outliers`` was set.
        dropped: the outlier names that were dropped.
        n_views: views in the final fit.
        extrinsics: {image name: T_cam_board (4, 4) as nested lists} of the views used.
    """

    camera: PinholeCamera
    rms: float
    per_view: dict[str, float]
    not_found: list[str]
    outliers: list[str]
    dropped: list[str]
    n_views: int
    extrinsics: dict[str, list] = field(default_factory=dict)
    pattern: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """camera.json contents: the camera's own fields plus a ``calibration`` report."""
        d = self.camera.to_dict()
        d["calibration"] = {"rms_px": self.rms, "per_view_rms_px": self.per_view, "not_found": self.not_found,
                            "outliers": self.outliers, "dropped": self.dropped, "n_views": self.n_views,
                            "pattern": self.pattern, "extrinsics": self.extrinsics}
        return d

    def save_json(self, path: str | Path) -> None:
        from common.files import atomic_write_json

        atomic_write_json(path, self.to_dict())


def _to_gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise CalibrationError(f"images must be 8-bit, got {image.dtype}")
    return image


def detect_target(image: np.ndarray, spec: TargetSpec, name: str = "") -> Detection | None:
    """Find the target's features in one image (grey or BGR uint8); None if not found."""
    gray = _to_gray(image)
    obj = object_points(spec)
    if spec.pattern == "chessboard":
        size = spec.pattern_size
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCorners(gray, size, flags=flags)
        if ok:
            pts = corners.reshape(-1, 2)
            # a sub-pixel window of ~40 % of the corner spacing: big enough to average noise,
            # small enough never to reach the next corner
            d = np.linalg.norm(np.diff(pts.reshape(spec.rows, spec.cols, 2), axis=1), axis=-1).min()
            win = int(np.clip(0.4 * d, 2, 11))
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
            corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), crit)
        else:
            ok, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            return None
        return Detection(name, corners.reshape(-1, 2).astype(np.float32), obj)
    if spec.pattern in ("circles", "acircles"):
        flags = cv2.CALIB_CB_SYMMETRIC_GRID if spec.pattern == "circles" else cv2.CALIB_CB_ASYMMETRIC_GRID
        ok, centres = cv2.findCirclesGrid(gray, spec.pattern_size, flags=flags | cv2.CALIB_CB_CLUSTERING)
        if not ok:
            ok, centres = cv2.findCirclesGrid(gray, spec.pattern_size, flags=flags)
        if not ok:
            return None
        return Detection(name, centres.reshape(-1, 2).astype(np.float32), obj)
    detector = cv2.aruco.CharucoDetector(spec.charuco_board())
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    ids = ids.ravel()
    return Detection(name, corners.reshape(-1, 2).astype(np.float32), obj[ids])


def _view_rms(det: Detection, K, dist, rvec, tvec) -> float:
    proj, _ = cv2.projectPoints(det.object_points.astype(np.float64), rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.image_points) ** 2, axis=1))))


def calibrate_intrinsics(images, spec: TargetSpec, *, names=None, fix_k3: bool = False, zero_tangent: bool = False,
                         outlier_factor: float = 3.0, drop_outliers: bool = False,
                         min_views: int = 4, min_tilt_deg: float = 10.0) -> IntrinsicsResult:
    """Calibrate K and distortion (k1, k2, p1, p2, k3) from images of one planar target.

    Args:
        images: sequence of uint8 images (grey or BGR), all the same size.
        spec: the target.
        names: one name per image for the report (default "view000", ...).
        fix_k3: keep k3 = 0 (advisable with few views or a narrow field of view).
        zero_tangent: keep p1 = p2 = 0.
        outlier_factor: a view with RMS above this times the median RMS (and above 0.5 px)
            is an outlier.
        drop_outliers: rerun the calibration without the outlier views.
        min_views: fewer views with the target found raises :class:`CalibrationError`.
        min_tilt_deg: the views' target orientations must span at least this angle.
    Raises:
        CalibrationError: mixed image sizes, too few views with the target, views that
            hardly differ in orientation (degenerate).
    """
    images = list(images)
    names = list(names) if names is not None else [f"view{i:03d}" for i in range(len(images))]
    if len(names) != len(images):
        raise CalibrationError(f"{len(images)} images but {len(names)} names")
    if not images:
        raise CalibrationError("no images given")
    sizes = {np.asarray(im).shape[:2] for im in images}
    if len(sizes) != 1:
        raise CalibrationError(f"all images must have one size, got {sorted(sizes)}")
    h, w = sizes.pop()
    found, not_found = [], []
    for im, name in zip(images, names):
        det = detect_target(im, spec, name)
        (found.append(det) if det is not None else not_found.append(name))
    if len(found) < min_views:
        raise CalibrationError(f"the target was found in {len(found)} of {len(images)} images (need {min_views}); "
                               f"not found: {', '.join(not_found) or '-'}")
    flags = (cv2.CALIB_FIX_K3 if fix_k3 else 0) | (cv2.CALIB_ZERO_TANGENT_DIST if zero_tangent else 0)

    def run(dets):
        obj = [d.object_points.astype(np.float32) for d in dets]
        img = [d.image_points.reshape(-1, 1, 2) for d in dets]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        return cv2.calibrateCamera(obj, img, (w, h), None, None, flags=flags, criteria=crit)

    rms, K, dist, rvecs, tvecs = run(found)
    R0 = cv2.Rodrigues(rvecs[0])[0]
    tilt = max(float(np.degrees(np.arccos(np.clip((np.trace(R0.T @ cv2.Rodrigues(r)[0]) - 1) / 2, -1, 1))))
               for r in rvecs)
    if tilt < min_tilt_deg:
        # a planar target seen at one orientation leaves the focal length undetermined (Zhang
        # 2000): copies of one view, or a target only slid about, give a camera that looks fine
        raise CalibrationError(f"the {len(found)} views show the target at nearly one orientation (at most "
                               f"{tilt:.1f} deg apart, need {min_tilt_deg:g}): tilt it between views, "
                               "about both axes")
    per = [_view_rms(d, K, dist, r, t) for d, r, t in zip(found, rvecs, tvecs)]
    med = float(np.median(per))
    outliers = [d.name for d, e in zip(found, per) if e > outlier_factor * med and e > 0.5]
    dropped: list[str] = []
    if drop_outliers and outliers and len(found) - len(outliers) >= min_views:
        found = [d for d in found if d.name not in outliers]
        dropped = list(outliers)
        rms, K, dist, rvecs, tvecs = run(found)
        per = [_view_rms(d, K, dist, r, t) for d, r, t in zip(found, rvecs, tvecs)]
    try:
        camera = PinholeCamera.from_matrix(K, w, h, dist.ravel()[:5])
    except CameraError as exc:
        raise CalibrationError(f"calibration gave an invalid camera: {exc}") from exc
    extr = {}
    for d, r, t in zip(found, rvecs, tvecs):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(r)[0]
        T[:3, 3] = t.ravel()
        extr[d.name] = T.round(9).tolist()
    pattern = {"pattern": spec.pattern, "grid": [spec.cols, spec.rows], "spacing": spec.spacing}
    if spec.pattern == "charuco":
        pattern.update(marker=spec.marker_size, dictionary=spec.dictionary)
    return IntrinsicsResult(camera=camera, rms=float(rms), per_view={d.name: e for d, e in zip(found, per)},
                            not_found=not_found, outliers=outliers, dropped=dropped, n_views=len(found),
                            extrinsics=extr, pattern=pattern)


def read_images(pattern: str) -> tuple[list[np.ndarray], list[str]]:
    """Images matching a glob (sorted by name) as grey uint8 arrays, and their file names.

    Raises:
        CalibrationError: nothing matches, or a file cannot be read as an image.
    """
    paths = sorted(_glob.glob(pattern))
    if not paths:
        raise CalibrationError(f"no images match {pattern!r}")
    images, names = [], []
    for p in paths:
        im = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise CalibrationError(f"cannot read image {p}")
        images.append(im)
        names.append(Path(p).name)
    return images, names


def estimate_target_pose(image: np.ndarray, spec: TargetSpec, camera: PinholeCamera) -> np.ndarray | None:
    """T_cam_board (4, 4) of the target in one image via ``cv2.solvePnP``; None if not found."""
    det = detect_target(image, spec)
    if det is None:
        return None
    ok, rvec, tvec = cv2.solvePnP(det.object_points.astype(np.float64), det.image_points.astype(np.float64),
                                  camera.K, np.asarray(camera.dist), flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T
