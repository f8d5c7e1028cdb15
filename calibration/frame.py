"""The one record every stage passes along: an RGB-D frame with its camera and pose."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.camera import PinholeCamera


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One RGB-D observation.

    Attributes:
        rgb: uint8 (H, W, 3), RGB order.
        depth: float32 (H, W) metres along the optical axis; 0 = no reading.
        camera: intrinsics (OpenCV convention), same size as the images.
        T_world_cam: float64 (4, 4), OpenCV camera frame to world.
        timestamp: seconds.
        index: frame number within its source.
    """

    rgb: np.ndarray
    depth: np.ndarray
    camera: PinholeCamera
    T_world_cam: np.ndarray
    timestamp: float = 0.0
    index: int = 0

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        if not isinstance(self.rgb, np.ndarray) or self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise ValueError(f"rgb must be uint8 ({h}, {w}, 3), got "
                             f"{getattr(self.rgb, 'dtype', type(self.rgb))} {getattr(self.rgb, 'shape', '')}")
        if not isinstance(self.depth, np.ndarray) or self.depth.dtype != np.float32 or self.depth.shape != (h, w):
            raise ValueError(f"depth must be float32 ({h}, {w}) metres, got "
                             f"{getattr(self.depth, 'dtype', type(self.depth))} {getattr(self.depth, 'shape', '')}")
        T = np.asarray(self.T_world_cam)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite (4, 4) matrix, got shape {T.shape}")

    @property
    def valid_depth(self) -> np.ndarray:
        """bool (H, W): pixels with a depth reading."""
        return self.depth > 0
