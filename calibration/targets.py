"""Planar calibration targets: their geometry, and exact renderings of them seen by a camera.

A target is described by :class:`TargetSpec` (pattern, grid, spacing). :func:`object_points`
gives its feature points in the board frame (metres, z = 0) in the order OpenCV's detectors
report them. :func:`render_view` draws the target as a flat image and warps it into a camera
image with the exact homography ``H = K [r1 r2 t]`` (plus optional Brown-Conrady distortion
through ``cv2.remap``, blur and noise), so a calibration of the result has a known answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera import PinholeCamera

PATTERNS = ("chessboard", "circles", "acircles", "charuco")
MAX_GRID = 200     # features per side of a calibration target
ARUCO_DICTIONARIES = {"DICT_4X4_50": cv2.aruco.DICT_4X4_50, "DICT_4X4_100": cv2.aruco.DICT_4X4_100,
                      "DICT_5X5_100": cv2.aruco.DICT_5X5_100, "DICT_6X6_250": cv2.aruco.DICT_6X6_250}


class TargetError(ValueError):
    """A target description is invalid."""


@dataclass(frozen=True)
class TargetSpec:
    """A planar calibration target.

    Attributes:
        pattern: "chessboard", "circles" (symmetric grid), "acircles" (asymmetric grid) or
            "charuco".
        cols, rows: chessboard: inner corners per row / column (OpenCV ``patternSize``);
            circles / acircles: circles per row / rows (OpenCV ``patternSize``); charuco:
            squares per row / column.
        spacing: metres; square size (chessboard, charuco), centre distance (circles), and for
            acircles the distance between neighbouring rows (circles in one row are 2x apart).
        marker: charuco marker side (metres); default 0.7 x spacing.
        dictionary: charuco ArUco dictionary name (see ``ARUCO_DICTIONARIES``).
    """

    pattern: str
    cols: int
    rows: int
    spacing: float
    marker: float | None = None
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise TargetError(f"pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if self.cols < 2 or self.rows < 2:
            raise TargetError(f"grid must be at least 2x2, got {self.cols}x{self.rows}")
        if self.cols > MAX_GRID or self.rows > MAX_GRID:
            # a real target has tens of features a side; 1e5 x 1e5 built 1e10 points (OOM)
            raise TargetError(f"grid must be at most {MAX_GRID}x{MAX_GRID}, got {self.cols}x{self.rows}")
        if not self.spacing > 0:
            raise TargetError(f"spacing must be > 0 metres, got {self.spacing}")
        if self.pattern == "charuco":
            if self.dictionary not in ARUCO_DICTIONARIES:
                raise TargetError(f"dictionary must be one of {sorted(ARUCO_DICTIONARIES)}, got {self.dictionary!r}")
            if not 0 < self.marker_size < self.spacing:
                raise TargetError(f"marker size must lie in (0, spacing), got {self.marker_size}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        return self.cols, self.rows

    @property
    def marker_size(self) -> float:
        return self.marker if self.marker is not None else 0.7 * self.spacing

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.spacing, self.marker_size, d)

    def extent(self) -> tuple[float, float]:
        """(width, height) in metres of the area the features span, plus one spacing of border."""
        s = self.spacing
        if self.pattern == "chessboard":
            return (self.cols + 1) * s, (self.rows + 1) * s
        if self.pattern == "circles":
            return (self.cols + 1) * s, (self.rows + 1) * s
        if self.pattern == "acircles":
            return (2 * self.cols + 1) * s, (self.rows + 1) * s
        return self.cols * s, self.rows * s


def parse_grid(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6)."""
    try:
        a, b = text.lower().split("x")
        cols, rows = int(a), int(b)
    except ValueError:
        raise TargetError(f"grid must look like COLSxROWS (e.g. 9x6), got {text!r}") from None
    return cols, rows


def object_points(spec: TargetSpec) -> np.ndarray:
    """Feature points (N, 3) float32 in the board frame (metres, z = 0), detector order.

    Chessboard / circles: row-major over ``rows`` x ``cols``; acircles: OpenCV's asymmetric
    layout ``((2 j + i % 2) s, i s)``; charuco: the board's inner chessboard corners (ids 0..).
    """
    s = spec.spacing
    if spec.pattern == "charuco":
        return np.asarray(spec.charuco_board().getChessboardCorners(), dtype=np.float32).reshape(-1, 3)
    pts = []
    for i in range(spec.rows):
        for j in range(spec.cols):
            x = (2 * j + i % 2) * s if spec.pattern == "acircles" else j * s
            pts.append((x, i * s, 0.0))
    return np.asarray(pts, dtype=np.float32)


def target_image(spec: TargetSpec, px_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The flat target as a uint8 (h, w) image and the 3x3 map from board metres to its pixels.

    The map ``A`` takes homogeneous board coordinates (X, Y, 1) to image pixel coordinates in
    the OpenCV convention (centre of the top-left pixel at (0, 0)).
    """
    s = spec.spacing
    if spec.pattern == "charuco":
        sq = int(round(s * px_per_m))
        margin = sq // 2
        w, h = spec.cols * sq + 2 * margin, spec.rows * sq + 2 * margin
        img = spec.charuco_board().generateImage((w, h), marginSize=margin, borderBits=1)
        scale = sq / s
        # board corner (0, 0) is the outer corner of the squares, at the pixel edge ``margin``
        A = np.array([[scale, 0, margin - 0.5], [0, scale, margin - 0.5], [0, 0, 1.0]])
        return img, A
    ppm = px_per_m
    width_m, height_m = spec.extent()
    w, h = int(np.ceil(width_m * ppm)) + 1, int(np.ceil(height_m * ppm)) + 1
    img = np.full((h, w), 255, np.uint8)
    # features start one spacing in from the top-left corner of the image
    A = np.array([[ppm, 0, s * ppm - 0.5], [0, ppm, s * ppm - 0.5], [0, 0, 1.0]])
    if spec.pattern == "chessboard":
        for i in range(-1, spec.rows):
            for j in range(-1, spec.cols):
                if (i + j) % 2:
                    continue
                x0, y0 = (j + 1) * s * ppm, (i + 1) * s * ppm       # pixel-edge coordinates
                img[int(round(y0)):int(round(y0 + s * ppm)), int(round(x0)):int(round(x0 + s * ppm))] = 0
        # snap the squares' edges to whole pixels: corners then sit exactly where A says
        if abs(s * ppm - round(s * ppm)) > 1e-9:
            raise TargetError("chessboard rendering needs spacing * px_per_m to be a whole number")
    else:
        radius = 0.3 * s if spec.pattern == "circles" else 0.35 * s
        shift = 4
        for X, Y, _ in object_points(spec):
            u, v, _ = A @ np.array([X, Y, 1.0])
            cv2.circle(img, (int(round(u * (1 << shift))), int(round(v * (1 << shift)))),
                       int(round(radius * ppm * (1 << shift))), 0, -1, cv2.LINE_AA, shift)
    return img, A


def distortion_maps(camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps turning an ideal pinhole image into one with ``camera.dist``.

    For every pixel of the distorted image: the ideal-image pixel it shows (float32 (H, W) x2).
    """
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], axis=1)
    n = camera.normalized_rays(pts)
    mx = (camera.fx * n[:, 0] + camera.cx).reshape(camera.height, camera.width).astype(np.float32)
    my = (camera.fy * n[:, 1] + camera.cy).reshape(camera.height, camera.width).astype(np.float32)
    return mx, my


def render_view(spec: TargetSpec, camera: PinholeCamera, T_cam_board: np.ndarray, rng: np.random.Generator, *,
                blur_sigma: float = 0.7, noise_sigma: float = 2.0, background: int = 110,
                px_per_m: float | None = None, maps: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """One grey uint8 (H, W) camera image of the target at pose ``T_cam_board``.

    The flat target is warped with ``K [r1 r2 t] A^-1`` (exact for an ideal pinhole), then
    distorted with ``camera.dist`` (``cv2.remap``), blurred and given Gaussian noise.

    Args:
        spec: the target.
        camera: intrinsics (and distortion) to render with.
        T_cam_board: (4, 4) board frame (z = 0 plane) to camera.
        rng: source of the noise.
        blur_sigma, noise_sigma: Gaussian blur (pixels) and noise (grey levels) after warping.
        background: grey level around the target.
        px_per_m: resolution of the flat target (default: about 4x the camera's sampling).
        maps: precomputed :func:`distortion_maps` (saves time over many views).
    """
    ss = 2  # supersampling: warp into a 2x image, then average 2x2 blocks (cv2.INTER_AREA)
    if px_per_m is None:
        z = max(float(T_cam_board[2, 3]), 1e-3)
        px_per_m = 2.0 * ss * camera.fx / z
        if spec.pattern == "chessboard":
            px_per_m = round(spec.spacing * px_per_m) / spec.spacing
    img, A = target_image(spec, px_per_m)
    Rt = np.asarray(T_cam_board, dtype=np.float64)[:3][:, [0, 1, 3]]
    # small-image pixel x is big-image pixel ss * x + (ss - 1) / 2 (pixel centres line up)
    S = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1.0]])
    H = S @ camera.K @ Rt @ np.linalg.inv(A)
    big = (camera.width * ss, camera.height * ss)
    warped = cv2.warpPerspective(img, H, big, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=background)
    warped = cv2.resize(warped, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if camera.has_distortion:
        mx, my = maps if maps is not None else distortion_maps(camera)
        warped = cv2.remap(warped, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    out = warped.astype(np.float32)
    if blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma)
    if noise_sigma > 0:
        out += rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def random_board_poses(spec: TargetSpec, camera: PinholeCamera, n: int, rng: np.random.Generator, *,
                       distance: tuple[float, float] = (0.25, 0.45), max_tilt_deg: float = 40.0,
                       margin_px: float = 20.0, max_tries: int = 2000) -> list[np.ndarray]:
    """``n`` random T_cam_board (4, 4) with the whole target inside the image.

    Board centre at a random distance in front of the camera, tilted up to ``max_tilt_deg``
    about a random in-plane axis, rotated about its normal by up to 30 degrees.
    """
    from calibration.transforms import make_transform, rotation_about_z

    w_m, h_m = spec.extent()
    pts = object_points(spec).astype(np.float64)
    centre = np.array([pts[:, 0].mean(), pts[:, 1].mean(), 0.0])
    # the flat image starts one spacing before the first feature (charuco: at the board corner)
    o = 0.0 if spec.pattern == "charuco" else spec.spacing
    corners = np.array([[-o, -o, 0], [w_m - o, -o, 0], [-o, h_m - o, 0], [w_m - o, h_m - o, 0]], float)
    poses: list[np.ndarray] = []
    for _ in range(max_tries):
        if len(poses) == n:
            break
        axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(5.0, max_tilt_deg))
        k = np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
        rvec = k * tilt
        R = cv2.Rodrigues(rvec)[0] @ rotation_about_z(np.radians(rng.uniform(-30, 30)))
        # board normal (+z) points away from the camera: the camera sees the printed side
        z = rng.uniform(*distance)
        off = rng.uniform(-0.25, 0.25, 2) * z
        t = np.array([off[0], off[1], z]) - R @ centre
        T = make_transform(R, t)
        uv = camera.project(corners @ R.T + t)
        if np.all(np.isfinite(uv)) and uv[:, 0].min() > margin_px and uv[:, 1].min() > margin_px and \
                uv[:, 0].max() < camera.width - margin_px and uv[:, 1].max() < camera.height - margin_px:
            poses.append(T)
    if len(poses) < n:
        raise TargetError(f"could only place {len(poses)} of {n} target views inside the image")
    return poses
