"""Pinhole camera with Brown-Conrady distortion, in the OpenCV convention.

+z forward, +x right, +y down; the centre of the top-left pixel is (0, 0). Distortion is
OpenCV's (k1, k2, p1, p2, k3). All functions are vectorised over points or whole depth maps.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CameraError(ValueError):
    """A camera file or parameter is invalid."""


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of one camera.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (OpenCV: top-left pixel centre is (0, 0)).
        width, height: image size in pixels.
        dist: distortion (k1, k2, p1, p2, k3); all zero for the renderer.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise CameraError(f"image size must be positive, got {self.width}x{self.height}")
        values = (self.fx, self.fy, self.cx, self.cy, *self.dist)
        if not all(math.isfinite(v) for v in values):
            raise CameraError(f"camera parameters must be finite, got {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if len(self.dist) != 5:
            raise CameraError(f"dist must hold 5 values (k1, k2, p1, p2, k3), got {len(self.dist)}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int) -> "PinholeCamera":
        """Intrinsics of a MuJoCo camera: vertical field of view (degrees) and image size.

        fx = fy = (H / 2) / tan(fovy / 2), cx = (W - 1) / 2, cy = (H - 1) / 2 (square pixels;
        measured back-projection error < 0.1 mm against MuJoCo's depth).
        """
        if not 0.0 < fovy_deg < 180.0:
            raise CameraError(f"fovy must lie in (0, 180) degrees, got {fovy_deg}")
        f = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int, dist=None) -> "PinholeCamera":
        """From a 3x3 matrix K and optional distortion (any length-5 sequence)."""
        K = np.asarray(K, dtype=np.float64)
        d = tuple(float(v) for v in (np.zeros(5) if dist is None else np.ravel(dist)[:5]))
        return cls(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                   width=int(width), height=int(height), dist=d)

    # ------------------------------------------------------------------ properties
    @property
    def K(self) -> np.ndarray:
        """Camera matrix (3, 3) float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in self.dist)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    # ------------------------------------------------------------------ geometry
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points (..., 3) in metres to pixels (..., 2) float64.

        Points with z <= 0 project to NaN (they are behind the camera).
        """
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, p[..., 0] / z, np.nan)
            y = np.where(z > 0, p[..., 1] / z, np.nan)
        if self.has_distortion:
            x, y = self._distort(x, y)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=-1)

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def normalized_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) to normalised image coordinates (..., 2) (x/z, y/z), undistorted."""
        px = np.asarray(pixels, dtype=np.float64)
        x = (px[..., 0] - self.cx) / self.fx
        y = (px[..., 1] - self.cy) / self.fy
        if self.has_distortion:
            import cv2  # only needed for the iterative undistortion

            pts = np.stack([px[..., 0].ravel(), px[..., 1].ravel()], axis=-1).reshape(-1, 1, 2)
            # OpenCV's default is a fixed 5 iterations; iterate to convergence instead.
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            und = cv2.undistortPoints(pts, self.K, np.asarray(self.dist), criteria=criteria)
            und = und.reshape(px.shape)
            x, y = und[..., 0], und[..., 1]
        return np.stack([x, y], axis=-1)

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) with z-depth (...) in metres to camera-frame points (..., 3) float64.

        Depth is along the optical axis (what RGB-D sensors and MuJoCo report), not the ray.
        """
        rays = self.normalized_rays(pixels)
        z = np.asarray(depth, dtype=np.float64)
        return np.stack([rays[..., 0] * z, rays[..., 1] * z, z], axis=-1)

    def backproject_depth(self, depth: np.ndarray) -> np.ndarray:
        """A whole depth map (H, W) float metres to points (H, W, 3) float64; 0 depth gives 0s."""
        depth = np.asarray(depth)
        if depth.shape != (self.height, self.width):
            raise CameraError(f"depth map is {depth.shape[::-1]} (WxH) but the camera is "
                              f"{self.width}x{self.height}")
        v, u = np.mgrid[0:self.height, 0:self.width]
        return self.backproject(np.stack([u, v], axis=-1), depth)

    def crop(self, x0: int, y0: int, width: int, height: int) -> "PinholeCamera":
        """The camera of the window [x0, x0 + width) x [y0, y0 + height) of its image (pixels):
        the principal point moves, focal lengths and distortion stay (distortion acts on
        normalised coordinates, before the principal point is added)."""
        return PinholeCamera(fx=self.fx, fy=self.fy, cx=self.cx - x0, cy=self.cy - y0, width=int(width),
                             height=int(height), dist=self.dist)

    # ------------------------------------------------------------------ I/O
    def to_dict(self) -> dict:
        return {"model": "pinhole_brown_conrady", "convention": "opencv", "width": self.width,
                "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "dist": list(self.dist), "K": self.K.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        try:
            return cls(fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                       width=int(d["width"]), height=int(d["height"]),
                       dist=tuple(float(v) for v in d.get("dist", (0.0,) * 5)))
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraError(f"camera dict is missing or has a bad field: {exc}") from exc

    def save_json(self, path: str | Path) -> None:
        from common.files import atomic_write_json

        atomic_write_json(path, self.to_dict())

    @classmethod
    def load_json(cls, path: str | Path) -> "PinholeCamera":
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CameraError(f"cannot read camera file {path}: {exc}") from exc
        if not isinstance(d, dict):
            raise CameraError(f"camera file {path} must hold a JSON object")
        return cls.from_dict(d)
