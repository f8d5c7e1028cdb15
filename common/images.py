"""Reading and checking RGB images: one clear error per kind of bad image (every layer reads
images: the dataset reader, the vision models, the evaluations)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class ImageError(ValueError):
    """An image is missing, corrupt, empty or of the wrong shape/dtype; the message says which."""


def check_rgb(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Validate an RGB uint8 (H, W, 3) array and return it C-contiguous."""
    if not isinstance(image, np.ndarray):
        raise ImageError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ImageError(f"{name} must be uint8 RGB, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"{name} must have shape (H, W, 3), got {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ImageError(f"{name} is empty: shape {image.shape}")
    return np.ascontiguousarray(image)


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as RGB uint8 (H, W, 3); ImageError if it is missing or corrupt."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"no image file at {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError(f"cannot decode {path} (corrupt or not an image)")
    return check_rgb(np.ascontiguousarray(bgr[..., ::-1]), str(path))
